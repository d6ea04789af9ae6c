"""``data.logs.raw``: every message of a log as stored, against independent readers."""

from __future__ import annotations

import shutil
from collections import Counter
from pathlib import Path

import pytest

from tests.shared_logs import SHARED_LOGS
from virtualskin.data.logs import BACKENDS, open_log
from virtualskin.data.logs.raw import (
    RAW_READERS,
    RawMessage,
    _mcap_library_messages,
    iter_raw_messages,
)
from virtualskin.errors import DataError


def _raw(path: Path) -> list[RawMessage]:
    messages = list(iter_raw_messages(path))
    times = [m.log_time_ns for m in messages]
    assert times == sorted(times), "not in log-time order"
    return messages


def _project_reader(path: Path) -> Counter[tuple[str, int, bytes]]:
    """(topic, log time, bytes) of every message as the project's own readers see them
    (their own MCAP record walk, bag chunk reading, sqlite3 queries)."""
    with open_log(path) as log:
        return Counter((m.topic, m.log_time_ns, bytes(m.data)) for m in log.messages())


def _mcap_library(path: Path) -> list[RawMessage]:
    """The messages of an MCAP file through the ``mcap`` library's own ``iter_messages``."""
    with path.open("rb") as stream:
        return list(_mcap_library_messages(stream))


def test_every_format_has_a_raw_reader():
    assert set(RAW_READERS) == set(BACKENDS)


@pytest.mark.parametrize("key", ["mcap", "mcap-ros1", "rosbag2", "rosbag2-sqlite3", "bag"])
def test_project_logs_copy_every_message(logs, key):
    path = logs[key]
    messages = _raw(path)
    assert Counter((m.channel.topic, m.log_time_ns, m.data) for m in messages) == \
        _project_reader(path)
    with open_log(path) as log:
        topics = log.topics
    ros1 = log.format == "bag" or topics["/joint_states"].encoding == "ros1"
    for message in messages:
        info = topics[message.channel.topic]
        assert message.channel.message_encoding == info.encoding
        assert message.channel.schema_encoding == ("ros1msg" if ros1 else "ros2msg")
        assert message.channel.schema_data.decode() == info.definition[1]
        assert message.publish_time_ns == message.log_time_ns  # the writers publish at log time
    if key.startswith("mcap"):  # the chunk reader equals the library's, order included
        assert messages == _mcap_library(path)
    names = {m.channel.topic: m.channel.schema_name for m in messages}
    assert names["/joint_states"] == ("sensor_msgs/JointState" if ros1
                                      else "sensor_msgs/msg/JointState")


@pytest.mark.parametrize("name", ["jackal_imu_odom.bag", "fake_joint_state_1khz.bag"])
def test_recorded_ros1_bags_against_rosbags_and_the_project(name):
    from rosbags.rosbag1 import Reader

    path = SHARED_LOGS / name
    messages = _raw(path)
    assert Counter((m.channel.topic, m.log_time_ns, m.data) for m in messages) == \
        _project_reader(path)
    with Reader(path) as reader:
        definitions = {c.topic: (c.msgtype, c.msgdef.data) for c in reader.connections}
        counts = Counter(c.topic for c in reader.connections for _ in range(c.msgcount))
    assert Counter(m.channel.topic for m in messages) == counts
    for message in messages:
        msgtype, text = definitions[message.channel.topic]
        assert message.channel.schema_data == text.encode()
        assert message.channel.schema_name == msgtype.replace("/msg/", "/")
        assert message.channel.message_encoding == "ros1"


def test_recorded_sqlite3_bag_whose_topic_ids_differ_from_metadata():
    import sqlite3

    folder = SHARED_LOGS / "rosbag2_sqlite3_talker"
    messages = _raw(folder)
    assert Counter(m.channel.topic for m in messages) == {"/topic": 10, "/rosout": 10}
    assert Counter((m.channel.topic, m.log_time_ns, m.data) for m in messages) == \
        _project_reader(folder)
    db = sqlite3.connect(f"file:{folder / 'talker.db3'}?immutable=1", uri=True)
    stored = {name: text for name, text in db.execute(
        "SELECT topic_type, encoded_message_definition FROM message_definitions")}
    db.close()
    for message in messages:
        assert message.channel.schema_data.decode() == stored[message.channel.schema_name]
        assert message.channel.message_encoding == "cdr"
    # its storage file alone, and its metadata.yaml, read the same
    assert _raw(folder / "talker.db3") == messages
    assert _raw(folder / "metadata.yaml") == messages


def test_recorded_sqlite3_bag_without_definitions():
    """The bag stores no definitions: its standard types get rosbags' ones, and a typestore
    built from that text alone (nothing else registered) decodes every message."""
    from virtualskin.data.messages import typestore_from_definitions

    folder = SHARED_LOGS / "rosbag2_sqlite3_imu_pose"
    messages = _raw(folder)
    assert Counter(m.channel.topic for m in messages) == {"/imu": 1565, "/pose": 1565,
                                                          "/battery": 1565}
    assert Counter((m.channel.topic, m.log_time_ns, m.data) for m in messages) == \
        _project_reader(folder)
    assert {m.channel.schema_name for m in messages} == {
        "sensor_msgs/msg/Imu", "geometry_msgs/msg/PoseStamped", "sensor_msgs/msg/BatteryState"}
    stores = {}
    for message in messages:
        channel = message.channel
        assert channel.schema_encoding == "ros2msg" and channel.schema_data
        if channel not in stores:
            stores[channel] = typestore_from_definitions(
                {channel.schema_name: ("msg", channel.schema_data.decode())}, "cdr")
        decoded = stores[channel].deserialize_cdr(message.data, channel.schema_name)
        assert 1588512000 < decoded.header.stamp.sec < 1588513000  # May 2020, as recorded


def test_mcap_keeps_publish_times_foreign_schemas_and_order(tmp_path):
    """An MCAP of another writer: JSON and schemaless channels, publish ≠ log time, chunks
    out of log-time order — kept as stored, returned in log-time order."""
    from mcap.writer import Writer

    path = tmp_path / "foreign.mcap"
    schema_text = b'{"type": "object"}'
    written = []
    with path.open("wb") as stream:
        writer = Writer(stream, chunk_size=64)
        writer.start(profile="", library="test")
        schema = writer.register_schema("Thing", "jsonschema", schema_text)
        json_channel = writer.register_channel("/thing", "json", schema)
        bare = writer.register_channel("/bare", "json", 0)
        for k, log_time in enumerate([30, 10, 20, 50, 40]):
            channel = json_channel if k % 2 == 0 else bare
            data = f'{{"k": {k}}}'.encode()
            writer.add_message(channel, log_time, data, publish_time=log_time - 7)
            written.append((log_time, data))
        writer.finish()
    messages = _raw(path)
    assert messages == _mcap_library(path)
    assert [(m.log_time_ns, m.data) for m in messages] == sorted(written)
    assert all(m.publish_time_ns == m.log_time_ns - 7 for m in messages)
    thing = next(m.channel for m in messages if m.channel.topic == "/thing")
    assert (thing.schema_name, thing.schema_encoding, thing.schema_data) == (
        "Thing", "jsonschema", schema_text)
    bare_channel = next(m.channel for m in messages if m.channel.topic == "/bare")
    assert (bare_channel.schema_name, bare_channel.schema_encoding,
            bare_channel.schema_data) == ("", "", b"")


def test_streams_lazily_and_bad_paths_are_data_errors(logs, tmp_path):
    stream = iter_raw_messages(logs["mcap"])
    assert isinstance(next(stream), RawMessage)  # a generator: nothing read ahead of use
    with pytest.raises(DataError, match="does not exist"):
        iter_raw_messages(tmp_path / "missing.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a log at all")
    with pytest.raises(DataError, match="not a log"):
        iter_raw_messages(junk)
    cut = tmp_path / "cut.mcap"
    data = logs["mcap"].read_bytes()
    cut.write_bytes(data[:len(data) // 2])
    with pytest.raises(DataError, match=str(cut)):
        list(iter_raw_messages(cut))
    folder = tmp_path / "bag2"
    shutil.copytree(logs["rosbag2-sqlite3"], folder)
    next(folder.glob("*.db3")).unlink()
    with pytest.raises(DataError, match="lacks its storage files"):
        list(iter_raw_messages(folder))
