"""The stamp rules of a conversion on synthetic logs: late drops, reordering, duplicates and
gaps are counted, and warned once per rule per topic (docs/dataset.md, "Time, alignment")."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.shared_logs import SHARED_LOGS
from virtualskin.data import convert_log, load_dataset
from virtualskin.data.topicmap import TopicMap
from virtualskin.models.robot import RobotModel
from virtualskin.pipeline.experiments.synthetic_log import T0_NS, write_synthetic_log

MS = 1_000_000


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def _on(topic: str, warnings: tuple[str, ...]) -> list[str]:
    return [w for w in warnings if w.startswith(topic + " ") or w.startswith(topic + ":")]


def test_a_joint_message_stamped_2_s_back_is_dropped_as_late(g1: RobotModel,
                                                             tmp_path: Path) -> None:
    """The 0.5 s late-drop rule holds between the reader's chunks too: the message is
    dropped and counted, and it makes no gap before t = 0."""
    def mutate(topic: str, i: int, msg: dict[str, Any]) -> dict[str, Any]:
        if topic == "/joint_states" and i == 1000:
            msg["header"]["stamp"] = _stamp(T0_NS + (i - 2000) * MS)  # 2 s back: -1 s
        return msg

    log = write_synthetic_log(tmp_path / "back.mcap", g1.joint_names, seconds=3.0,
                              truth=False, mutate=mutate)
    result = convert_log(log, g1, tmp_path / "ds")
    joints = result.meta["streams"]["joints"]
    assert (joints["late_dropped"], joints["kept"], joints["reordered"]) == (1, 2999, 0)
    assert joints["gap_count"] == 1  # the hole the dropped sample leaves at 1 s
    assert all(gap["start_t"] >= 0 for gap in result.meta["gaps"])
    assert joints["first_t"] == 0.0
    late = _on("/joint_states", result.warnings)
    assert len(late) == 2  # one per rule: the late drop and the gap
    assert any("1 message stamped more than 0.5 s before the newest" in w for w in late)
    assert result.rows == 3000  # the clock is filled across the hole (align.fill_gaps)
    assert result.meta["clock"]["filled_rows"] == 1


def test_a_log_whose_stamps_all_run_backwards_keeps_the_window_and_says_so(
        g1: RobotModel, tmp_path: Path) -> None:
    """Every stamp older than its predecessor: the rules keep the first 0.5 s of stamps
    (sorted back), drop the rest as late, and warn with both counts per topic."""
    count = 1000

    def mutate(topic: str, i: int, msg: dict[str, Any]) -> dict[str, Any]:
        if "header" in msg:
            msg["header"]["stamp"] = _stamp(T0_NS + (count - 1 - i) * MS)
        return msg

    log = write_synthetic_log(tmp_path / "rev.mcap", g1.joint_names, seconds=1.0,
                              truth=False, mutate=mutate)
    result = convert_log(log, g1, tmp_path / "ds")
    for key, stream in result.meta["streams"].items():
        assert (stream["kept"], stream["reordered"], stream["late_dropped"]) == (
            501, 500, 499), key
    ds = load_dataset(result.path)
    assert len(ds.signals) == 501 and np.all(np.diff(ds.stamp_ns) > 0)
    assert ds.stamp_ns[0] == T0_NS + 499 * MS
    for topic in ("/joint_states", "/imu", "/ft/left_foot", "/ft/right_foot", "/odom"):
        notes = _on(topic, result.warnings)
        assert len(notes) == 2, notes
        assert any("499 messages stamped more than 0.5 s before the newest" in w
                   for w in notes)
        assert any("500 messages arrived out of stamp order and were sorted" in w
                   for w in notes)


def test_duplicated_stamps_keep_the_first_and_are_warned(g1: RobotModel,
                                                        tmp_path: Path) -> None:
    def mutate(topic: str, i: int, msg: dict[str, Any]) -> dict[str, Any]:
        if topic == "/imu" and i in (200, 201):
            msg["header"]["stamp"] = _stamp(T0_NS + 199 * MS)  # same stamp as sample 199
            msg["angular_velocity"] = {"x": 9.0, "y": 9.0, "z": 9.0}
        return msg

    log = write_synthetic_log(tmp_path / "dup.mcap", g1.joint_names, seconds=0.5,
                              truth=False, mutate=mutate)
    result = convert_log(log, g1, tmp_path / "ds")
    assert result.meta["streams"]["imu"]["duplicates"] == 2
    ds = load_dataset(result.path)
    row = int(np.flatnonzero(ds.stamp_ns == T0_NS + 199 * MS)[0])
    assert ds.signals["imu.wz"].iloc[row] == 0.3  # the first of the equal stamps
    assert [w for w in _on("/imu", result.warnings) if "duplicated stamps" in w] == [
        "/imu (imu): 2 duplicated stamps dropped (the first of equal stamps is kept)"]


def test_a_gap_on_a_topic_shared_by_streams_is_warned_once_naming_them(
        g1: RobotModel, tmp_path: Path) -> None:
    def mutate(topic: str, i: int, msg: dict[str, Any]) -> dict[str, Any] | None:
        return None if topic == "/ft/left_foot" and 300 <= i < 310 else msg

    log = write_synthetic_log(tmp_path / "gap.mcap", g1.joint_names, seconds=1.0,
                              truth=False, mutate=mutate)
    shared = TopicMap({"ft.right_foot": {"topic": "/ft/left_foot"}})
    result = convert_log(log, g1, tmp_path / "ds", topic_map=shared)
    assert result.meta["streams"]["ft.right_foot"]["gap_count"] == 1
    gaps = [w for w in result.warnings if "gap" in w]
    assert gaps == ["/ft/left_foot (ft.left_foot, ft.right_foot): 1 gap, about 10 samples "
                    "missing (see meta.json gaps)"]
    assert len(result.meta["gaps"]) == 2  # meta.json still lists each stream's gap


@pytest.mark.parametrize(("window_s", "reordered", "late"), [(0.5, 1, 0), (0.01, 0, 1)])
def test_the_sort_window_decides_between_sorting_and_dropping(
        g1: RobotModel, tmp_path: Path, window_s: float, reordered: int, late: int) -> None:
    """A joint message stamped 18.5 ms behind its predecessor is sorted back into place
    within a 0.5 s window and dropped as late with a 0.01 s one."""
    def mutate(topic: str, i: int, msg: dict[str, Any]) -> dict[str, Any]:
        if topic == "/joint_states" and i == 400:
            msg["header"]["stamp"] = _stamp(T0_NS + 380 * MS + MS // 2)
        return msg

    log = write_synthetic_log(tmp_path / "w.mcap", g1.joint_names, seconds=1.0, truth=False,
                              mutate=mutate)
    result = convert_log(log, g1, tmp_path / "ds", sort_window_s=window_s)
    joints = result.meta["streams"]["joints"]
    assert (joints["reordered"], joints["late_dropped"]) == (reordered, late)
    ds = load_dataset(result.path)
    assert (T0_NS + 380 * MS + MS // 2 in set(ds.stamp_ns)) == bool(reordered)
    notes = _on("/joint_states", result.warnings)
    assert any(("1 message arrived out of stamp order" if reordered else
                f"1 message stamped more than {window_s:g} s before the newest") in w
               for w in notes), notes


REAL_LOG = SHARED_LOGS / "fake_joint_state_1khz.bag"
"""A JointState log recorded by another project (PlotJuggler's test data): one gap."""


@pytest.mark.skipif(not REAL_LOG.is_file(), reason="the shared real logs are absent")
def test_the_gap_of_a_real_log_is_warned_once_for_the_streams_of_its_topic() -> None:
    """Two streams ([joints] and an [ft.left] of its positions) read one real topic: one
    gap warning names both, with the count an independent reader (rosbags) finds."""
    from rosbags.highlevel import AnyReader

    from virtualskin.data.align import StreamBuffer, stamp_notes
    from virtualskin.data.convert import per_topic_warnings
    from virtualskin.data.logs import open_log
    from virtualskin.data.topicmap import build_extractor, parse_topic_map, stream_specs
    from virtualskin.models.config import ContactConfig, FTSensorConfig, RobotConfig

    topic, joints = "/fake_joints_state", tuple(f"joint_{i}" for i in range(6))
    config = RobotConfig(name="probe", urdf=Path("probe.urdf"), base_link="base",
                         imu_frame="imu", contacts=(ContactConfig("foot", "f"),),
                         ft_sensors=(FTSensorConfig("left", "f", "foot", "/ft/left"),))
    tmap = parse_topic_map({"joints": {"topic": topic}, "ft": {"left": {
        "topic": topic, "force": "position[0:3]", "torque": "position[3:6]"}}})
    specs = [s for s in stream_specs(config, joints, tmap) if s.topic == topic]
    assert [s.key for s in specs] == ["joints", "ft.left"]
    notes = []
    with open_log(REAL_LOG) as reader:
        extractors = [build_extractor(s, reader.topics[topic], reader, joints) for s in specs]
        buffers = [StreamBuffer(s.key, e.width, 500 * MS) for s, e in zip(specs, extractors,
                                                                              strict=True)]
        for raw in reader.messages([topic]):
            for extractor, buffer in zip(extractors, buffers, strict=True):
                stamp, row = extractor(raw)
                buffer.add(stamp if stamp else raw.log_time_ns, row)
    for spec, buffer in zip(specs, buffers, strict=True):
        buffer.finalize(final=True)
        notes.extend((topic, spec.key, rule, text)
                     for rule, text in stamp_notes(buffer.stats, buffer.window_ns).items())

    with AnyReader([REAL_LOG]) as bag:  # the independent count of the gap
        connections = [c for c in bag.connections if c.topic == topic]
        stamps = np.array([(m := bag.deserialize(raw, c.msgtype)).header.stamp.sec * 10**9
                           + m.header.stamp.nanosec
                           for c, _, raw in bag.messages(connections=connections)])
    steps = np.diff(stamps)
    period = np.median(steps[:1000])
    big = steps[steps > 1.5 * period]
    missing = sum(max(1, round(step / period) - 1) for step in big)
    assert len(big) == 1
    gap = "gap" if len(big) == 1 else "gaps"
    sample = "sample" if missing == 1 else "samples"
    assert per_topic_warnings(notes) == [
        f"{topic} (joints, ft.left): {len(big)} {gap}, about {missing} {sample} missing "
        "(see meta.json gaps)"]
