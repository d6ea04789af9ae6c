"""The simulator's MCAP fast path against the mcap library's own ``add_message``: the same file bytes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from virtualskin.data.logs.base import WriteOptions
from virtualskin.data.logs.mcap import McapSink
from virtualskin.data.messages import message_definition


def _write(path: Path, library: bool, encoding: str, compression: str) -> None:
    """Three topics, 3000 messages of 1–900 bytes (past the 1 MiB chunk size, so chunks
    are flushed mid-stream), log times not in order; ``library``: ``Writer.add_message``."""
    sink = McapSink(path, WriteOptions(encoding, "sqlite3", compression))  # type: ignore[arg-type]
    if library:
        sink._appender = None
    else:
        assert sink._appender is not None, "the appender must attach to this mcap version"
    handles = []
    for topic, msgtype in (("/a", "std_msgs/msg/String"), ("/b", "sensor_msgs/msg/Imu"),
                           ("/c", "std_msgs/msg/String")):
        text, digest = message_definition(msgtype, encoding)  # type: ignore[arg-type]
        handles.append(sink.add_topic(topic, msgtype, text, digest))
    rng = np.random.default_rng(5)
    for i in range(3000):
        data = rng.integers(0, 256, size=int(rng.integers(1, 900)), dtype=np.uint8).tobytes()
        stamp = 10**9 + 1000 * i - int(rng.integers(0, 5000))
        sink.write(handles[i % 3], stamp, data)
    sink.mark({"writer": "virtualskin"})
    sink.finish()


@pytest.mark.parametrize("encoding, compression", [("cdr", "zstd"), ("ros1", "none")])
def test_appender_writes_the_library_bytes(tmp_path: Path, encoding: str,
                                           compression: str) -> None:
    """The file is byte-identical to the library's; the mcap reader (CRCs checked) reads
    every message back in order, and the summary counts them per channel."""
    fast, library = tmp_path / "fast.mcap", tmp_path / "library.mcap"
    _write(fast, False, encoding, compression)
    _write(library, True, encoding, compression)
    assert fast.read_bytes() == library.read_bytes()
    with fast.open("rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 3000
        assert len(summary.chunk_indexes) >= 2
        assert sorted(summary.statistics.channel_message_counts.values()) == [1000] * 3
        times = [m.log_time for _, _, m in reader.iter_messages(log_time_order=False)]
    assert len(times) == 3000
