"""The batch (vectorized) decoding of convert against the independent paths: rosbags' deserializer
for whole datasets in every format, rosbags' messages on real logs, and the per-message
decoders where the layout varies and the batch falls back."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.shared_logs import SHARED_LOGS
from virtualskin.data import topicmap
from virtualskin.data.align import StreamBuffer
from virtualskin.data.convert import ConvertResult, convert_log
from virtualskin.data.logs import open_log
from virtualskin.data.logs.fastdecode import JointBatch, VectorBatch, batch_decoder
from virtualskin.data.messages import FAST_FIELDS
from virtualskin.models.robot import RobotModel
from virtualskin.pipeline.experiments.synthetic_log import write_synthetic_log

BATCHED_TOPICS = 9
"""Topics of a synthetic log decoded in batches (all but /truth/payload, read once)."""


def _rosbags_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every stream decoded by rosbags' deserializer (the generic path), not the fast ones."""
    monkeypatch.setattr(topicmap, "_is_standard", lambda *args: False)
    monkeypatch.setattr(topicmap, "_layout_plan", lambda *args: None)


def _table(result: ConvertResult) -> Any:
    import pyarrow.parquet as pq

    return pq.read_table(result.path / "signals.parquet")


def _assert_same_dataset(a: ConvertResult, b: ConvertResult) -> None:
    """Equal columns, bitwise (NaN where NaN), and equal stream statistics."""
    ta, tb = _table(a), _table(b)
    assert ta.column_names == tb.column_names and ta.num_rows == tb.num_rows > 0
    for name in ta.column_names:
        x, y = ta[name].to_numpy(zero_copy_only=False), tb[name].to_numpy(zero_copy_only=False)
        if x.dtype == object:
            assert list(x) == list(y), name
        else:
            assert np.array_equal(x, y, equal_nan=True), name
    for key, stream in a.meta["streams"].items():
        how = {"decoder": None, "fields": None}  # which decoder, and the fields it names
        assert {**stream, **how} == {**b.meta["streams"][key], **how}, key
    assert a.meta["clock"] == b.meta["clock"] and a.warnings == b.warnings


@pytest.mark.parametrize("fmt", ["mcap", "mcap-ros1", "rosbag2", "rosbag2-sqlite3", "bag"])
def test_batch_conversion_equals_the_rosbags_path(fmt: str, logs: dict[str, Path], g1: RobotModel,
                                                  tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    fast = convert_log(logs[fmt], g1, tmp_path / "fast")
    assert fast.batched == BATCHED_TOPICS * fast.meta["streams"]["joints"]["received"]
    with monkeypatch.context() as patch:
        _rosbags_path(patch)
        reference = convert_log(logs[fmt], g1, tmp_path / "rosbags")
    assert reference.batched == 0
    assert {s["decoder"] for s in reference.meta["streams"].values()} == {"generic"}
    _assert_same_dataset(fast, reference)
    assert fast.warnings == ()  # a ROS 2 bag's counts match its metadata.yaml, read in groups


def _varying(g1: RobotModel) -> Any:
    """A mutator: layouts that vary (a longer frame id on every 5th left-foot wrench, the
    joint names reversed for 200 messages), zero stamps, and odometry out of order, late and
    duplicated."""
    def mutate(topic: str, i: int, msg: dict[str, Any]) -> dict[str, Any]:
        if topic == "/ft/left_foot" and i % 5 == 0:
            msg["header"] = {**msg["header"], "frame_id": "left_ankle_roll_link"}
        if topic == "/joint_states" and 1000 <= i < 1200:
            msg = {**msg, "name": msg["name"][::-1], "position": msg["position"][::-1],
                   "velocity": msg["velocity"][::-1], "effort": msg["effort"][::-1]}
        if topic == "/imu" and 10 <= i < 20:
            msg["header"] = {**msg["header"], "stamp": {"sec": 0, "nanosec": 0}}
        if topic == "/odom" and i % 100 == 50:  # 2.5 ms behind (reordered), or a duplicate
            stamp = msg["header"]["stamp"]
            back = 2_500_000 if i % 200 == 50 else 1_000_000
            ns = stamp["sec"] * 1_000_000_000 + stamp["nanosec"] - back
            msg["header"] = {**msg["header"], "stamp": {"sec": ns // 1_000_000_000,
                                                        "nanosec": ns % 1_000_000_000}}
        if topic == "/odom" and i == 1400:  # a second behind: dropped as late
            stamp = msg["header"]["stamp"]
            msg["header"] = {**msg["header"], "stamp": {**stamp, "sec": stamp["sec"] - 1}}
        return msg
    return mutate


@pytest.mark.parametrize("fmt", ["mcap", "bag"])
def test_varying_layouts_fall_back_and_give_the_same_dataset(
        fmt: str, g1: RobotModel, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    log = write_synthetic_log(tmp_path / f"varying.{fmt}", g1.joint_names, seconds=1.5,
                              format=fmt, mutate=_varying(g1))  # type: ignore[arg-type]
    every = 1000  # the rows computable are written every 1000 messages: batches of ~110
    fast = convert_log(log, g1, tmp_path / "fast", chunk_messages=every)
    per_message = convert_log(log, g1, tmp_path / "message", decode="message",
                              chunk_messages=every)
    with monkeypatch.context() as patch:
        _rosbags_path(patch)
        reference = convert_log(log, g1, tmp_path / "rosbags", chunk_messages=every)
    messages = fast.meta["streams"]["joints"]["received"]
    # the left foot falls back in every batch, the joint states in those holding 1000-1199
    assert (BATCHED_TOPICS - 2) * messages < fast.batched < (BATCHED_TOPICS - 1) * messages
    assert per_message.batched == 0
    odom = fast.meta["streams"]["base"]
    assert odom["late_dropped"] == 1 and odom["reordered"] > 0 and odom["duplicates"] > 0
    assert fast.meta["streams"]["imu"]["zero_stamps"] == 10
    _assert_same_dataset(fast, per_message)
    _assert_same_dataset(fast, reference)


def test_add_many_is_that_many_adds() -> None:
    """Jittered, reordered, late and duplicated stamps: the buffers and their counts agree."""
    rng = np.random.default_rng(7)
    stamps = np.arange(5000, dtype=np.int64) * 1_000_000 + rng.integers(-4, 5, 5000) * 400_000
    stamps[[100, 2000, 3500]] -= 700_000_000  # late beyond the 0.5 s window
    stamps[[10, 11]] = stamps[9]  # duplicates
    rows = rng.standard_normal((5000, 3))
    one, many = (StreamBuffer("s", 3, 500_000_000) for _ in range(2))
    for block in np.array_split(np.arange(5000), 7):
        for k in block[:5]:  # a few one at a time between the blocks
            one.add(int(stamps[k]), tuple(rows[k]))
            many.add(int(stamps[k]), tuple(rows[k]))
        for k in block[5:]:
            one.add(int(stamps[k]), tuple(rows[k]))
        many.add_many(stamps[block[5:]], rows[block[5:]])
        one.finalize(False)
        many.finalize(False)
    one.finalize(True)
    many.finalize(True)
    assert np.array_equal(one.t, many.t) and np.array_equal(one.v, many.v)
    assert one.stats == many.stats and one.stats.late >= 3 and one.stats.duplicates >= 2


def _leaf(msg: Any, name: str) -> float:
    """One value of a rosbags message by its ``FAST_FIELDS`` name (``a.b[i]``)."""
    for part in name.split("."):
        index = None
        if part.endswith("]"):
            part, index = part[:-1].split("[")
        msg = getattr(msg, part)
        if index is not None:
            msg = msg[int(index)]
    return float(msg)


REAL_LOGS = [("jackal_imu_odom.bag", "/imu/data"),
             ("jackal_imu_odom.bag", "/jackal_velocity_controller/odom"),
             ("fake_joint_state_1khz.bag", "/fake_joints_state"),
             ("rosbag2_sqlite3_imu_pose", "/imu")]


@pytest.mark.skipif(not SHARED_LOGS.is_dir(), reason="the shared real logs are absent")
@pytest.mark.parametrize(("name", "topic"), REAL_LOGS)
def test_batches_of_real_logs_equal_rosbags(name: str, topic: str) -> None:
    """Real logs recorded by others: every number and stamp of a batch is rosbags'."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path = SHARED_LOGS / name
    with open_log(path) as reader:
        info = reader.topics[topic]
        datas = [bytes(raw.data) for raw in reader.messages([topic])]
    decode = batch_decoder(info.msgtype, "cdr" if info.encoding == "cdr" else "ros1")
    assert decode is not None
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as any_reader:
        connections = [c for c in any_reader.connections if c.topic == topic]
        msgs: list[Any] = [any_reader.deserialize(raw, c.msgtype)
                           for c, _, raw in any_reader.messages(connections=connections)]
    assert len(msgs) == len(datas) > 1000
    batch = decode(datas)
    assert batch is not None  # these logs keep one layout per topic
    stamps = [int(m.header.stamp.sec) * 1_000_000_000 + int(m.header.stamp.nanosec)
              for m in msgs]
    assert batch.stamps_ns.tolist() == stamps
    if isinstance(batch, JointBatch):
        assert batch.names == tuple(msgs[0].name)
        for field in ("position", "velocity", "effort"):
            np.testing.assert_array_equal(getattr(batch, field),
                                          np.array([getattr(m, field) for m in msgs]))
    else:
        assert isinstance(batch, VectorBatch)
        expected = np.array([[_leaf(m, leaf) for leaf in FAST_FIELDS[info.msgtype]]
                             for m in msgs])
        np.testing.assert_array_equal(batch.values, expected)
    # one message of another length in the batch: the batch declines, whatever its place
    assert decode([*datas[:50], datas[50] + b"\0", *datas[51:100]]) is None


def _bag_groups(path: Path, salvage: bool, reference: bool) -> tuple[Any, Any]:
    """A ROS 1 bag's ``message_groups`` (or ``message_groups_reference``) as plain lists,
    and the truncation it reported (or the TruncatedLogError's text)."""
    from virtualskin.data.logs import TruncatedLogError
    from virtualskin.data.logs.bag import BagIndexedSource, open_bag

    source = open_bag(path, salvage)
    assert isinstance(source, BagIndexedSource)
    read = source.message_groups_reference if reference else source.message_groups
    out: list[Any] = []
    try:
        for count, groups in read(None):
            out.append((count, [(topic, group[0], group[1], list(group[2]), list(group[3]))
                                for topic, group in groups.items()]))
    except TruncatedLogError as err:
        return out, f"error: {err}"
    finally:
        source.close()
    return out, source.truncation


def _damaged_bag(source: Path, out: Path, chunk: int, at: int) -> Path:
    """A copy of ``source`` with byte ``at`` of its ``chunk``-th chunk's content changed
    (the bag uncompressed: a record header or data there), its index intact."""
    from rosbags.rosbag1 import Reader

    with Reader(source) as reader:
        pos = sorted(reader.chunks)[chunk]
    data = bytearray(source.read_bytes())
    (hlen,) = np.frombuffer(bytes(data[pos:pos + 4]), "<u4")
    content = pos + 4 + int(hlen) + 4  # the chunk record's data: its records
    data[content + at] ^= 0x55
    out.write_bytes(bytes(data))
    return out


def test_bag_groups_equal_the_one_message_at_a_time_reference(logs: dict[str, Path],
                                                              tmp_path: Path) -> None:
    """The ROS 1 bag's run-at-a-time groups (chunks tiled by their index, read as arrays)
    equal ``message_groups_reference``'s: the same groups, topics in the same order, the
    same log times and bytes, the same damage report or error, intact and damaged (a
    record's header length, its conn field, a message's data bytes; salvaged or not), and on
    the real bags (bz2 chunks, a chunk starting with connection records)."""
    cases = [logs["bag"]]
    cases += [_damaged_bag(logs["bag"], tmp_path / f"d{k}.bag", chunk, at)
              for k, (chunk, at) in enumerate([(1, 0), (2, 4 + 12), (1, 300), (0, 60)])]
    cases += sorted(SHARED_LOGS.glob("*.bag")) if SHARED_LOGS.is_dir() else []
    for path in cases:
        for salvage in (False, True):
            fast, reference = (_bag_groups(path, salvage, ref) for ref in (False, True))
            assert fast == reference, (path, salvage)
    intact, _ = _bag_groups(logs["bag"], False, False)
    assert sum(count for count, _ in intact) > 2048  # several groups
    damaged = [_bag_groups(path, True, False)[1] for path in cases[1:5]]
    assert any(report is not None for report in damaged)  # a damage the test could miss
