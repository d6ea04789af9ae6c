"""LogWriter (atomic output) and the readers (format detection, truncation, salvage)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tests.data.helpers import leftovers, truncate
from virtualskin.data.logreader import TruncatedLogError, detect_format, open_log
from virtualskin.data.logwriter import LogWriter
from virtualskin.errors import DataError

POINT = {"header": {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": "w"}, "point": (1, 2, 3)}


# --------------------------------------------------------------------------- writer
@pytest.mark.parametrize("name,fmt", [("a.mcap", "mcap"), ("a", "rosbag2"), ("a.bag", "bag")])
@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_writer_leaves_nothing_on_error(tmp_path: Path, name: str, fmt: str,
                                        error: type[BaseException]) -> None:
    target = tmp_path / name
    with pytest.raises(error), LogWriter(target, fmt) as log:  # type: ignore[arg-type]
        log.write("/p", "geometry_msgs/msg/PointStamped", 1, POINT)
        raise error()
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []


def test_writer_output_appears_on_close_only(tmp_path: Path) -> None:
    target = tmp_path / "a.mcap"
    with LogWriter(target) as log:
        log.write("/p", "geometry_msgs/msg/PointStamped", 1, POINT)
        assert not target.exists()
        assert len(leftovers(tmp_path)) == 1
    assert target.is_file() and leftovers(tmp_path) == []


def test_writer_refuses_existing_target_and_type_change(tmp_path: Path) -> None:
    target = tmp_path / "a.mcap"
    target.write_bytes(b"x")
    with pytest.raises(DataError, match="exists already"):
        LogWriter(target).open()
    with LogWriter(target, overwrite=True) as log:
        log.write("/p", "geometry_msgs/msg/PointStamped", 1, POINT)
        with pytest.raises(DataError, match="carries geometry_msgs/msg/PointStamped"):
            log.write("/p", "std_msgs/msg/String", 2, {"data": "x"})
    assert detect_format(target) == "mcap"
    with pytest.raises(DataError, match="cannot tell the log format"):
        LogWriter(tmp_path / "a.txt")
    with pytest.raises(DataError, match="not open"):
        LogWriter(tmp_path / "b.mcap").write("/p", "geometry_msgs/msg/PointStamped", 1, POINT)


def test_writer_encodes_other_known_types_generically(tmp_path: Path) -> None:
    target = tmp_path / "a.mcap"
    with LogWriter(target) as log:
        log.write("/twist", "geometry_msgs/msg/Twist", 5, {"linear": {"x": 1.5}})
    with open_log(target) as reader:
        (msg,) = list(reader.decoded())
    assert msg.msgtype == "geometry_msgs/msg/Twist" and msg.message.linear.x == 1.5
    assert msg.message.angular.z == 0.0


# --------------------------------------------------------------------------- readers
def test_format_is_detected_from_content(tmp_path: Path, logs: dict[str, Path]) -> None:
    disguised = tmp_path / "really_mcap.bag"
    shutil.copy(logs["mcap"], disguised)
    assert detect_format(disguised) == "mcap"
    bag = tmp_path / "bag.dat"
    shutil.copy(logs["bag"], bag)
    assert detect_format(bag) == "bag"
    assert detect_format(logs["rosbag2"]) == "rosbag2"
    assert detect_format(logs["rosbag2"] / "metadata.yaml") == "rosbag2"
    (tmp_path / "empty.mcap").write_bytes(b"")
    (tmp_path / "text.mcap").write_text("hello world")
    with pytest.raises(DataError, match="is empty"):
        detect_format(tmp_path / "empty.mcap")
    with pytest.raises(DataError, match="not a log"):
        detect_format(tmp_path / "text.mcap")
    with pytest.raises(DataError, match="does not exist"):
        detect_format(tmp_path / "missing.mcap")
    with pytest.raises(DataError, match=r"no metadata\.yaml"):
        detect_format(tmp_path)


@pytest.mark.parametrize("key", ["mcap", "mcap-ros1", "rosbag2", "rosbag2-sqlite3", "bag"])
def test_summary_of_every_format(logs: dict[str, Path], key: str) -> None:
    with open_log(logs[key]) as reader:
        summary = reader.summary()
        info = reader.topics["/joint_states"]
    assert info.msgtype == "sensor_msgs/msg/JointState"
    assert info.encoding == ("ros1" if key in ("bag", "mcap-ros1") else "cdr")
    assert summary.truncation is None
    joints = summary.stats["/joint_states"]
    assert joints.count == 2500 and joints.rate_hz == pytest.approx(1000.0)
    assert summary.stats["/truth/payload"].count == 1
    assert summary.message_count == 2500 * 9 + 1
    assert summary.duration_s == pytest.approx(2.499)


def test_decoded_messages_agree_across_formats(logs: dict[str, Path]) -> None:
    firsts = {}
    for key, path in logs.items():
        with open_log(path) as reader:
            msg = next(iter(reader.decoded(["/imu"])))
        firsts[key] = (msg.log_time_ns, msg.message.orientation.w,
                       msg.message.linear_acceleration.z)
    assert len(set(firsts.values())) == 1


@pytest.mark.parametrize("key,fraction", [("mcap", 0.6), ("bag", 0.7), ("rosbag2", 0.6)])
def test_truncated_log_says_how_far_it_is_readable(tmp_path: Path, logs: dict[str, Path],
                                                    key: str, fraction: float) -> None:
    source = logs[key]
    if source.is_dir():
        cut = tmp_path / "cut"
        shutil.copytree(source, cut)
        storage = cut / f"{source.name}.mcap"
        truncate(storage, fraction, storage)
    else:
        cut = truncate(source, fraction, tmp_path / source.name)
    with pytest.raises(TruncatedLogError, match=r"readable: \d+ messages, [\d.]+ s") as err:
        open_log(cut)
    truncation = err.value.truncation
    assert 0 < truncation.messages < 2500 * 9
    assert 0.0 < truncation.readable_s < 2.5
    with open_log(cut, salvage=True) as reader:
        count = sum(1 for _ in reader.messages())
        assert reader.truncation is not None
    assert count == truncation.messages


def test_bag_scanner_reads_an_intact_bag_like_the_index(logs: dict[str, Path]) -> None:
    from virtualskin.data.logreader import _BagScanBackend

    with open_log(logs["bag"]) as reader:
        indexed = sorted((m.topic, m.log_time_ns, bytes(m.data)) for m in reader.messages())
        topics = reader.topics
    scanner = _BagScanBackend(logs["bag"], salvage=False)
    assert scanner.truncation is None
    scanned = sorted((m.topic, m.log_time_ns, bytes(m.data)) for m in scanner.messages(None))
    assert scanned == indexed
    assert {t: i.msgtype for t, i in scanner.topics.items()} == {
        t: i.msgtype for t, i in topics.items()}
