"""The simulator's MCAP fast path against the mcap library's own ``add_message``: the same file bytes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from virtualskin.data.logs.base import WriteOptions
from virtualskin.data.logs.mcap import McapSink
from virtualskin.data.messages import message_definition


def _write(path: Path, mode: str, encoding: str, compression: str) -> None:
    """Three topics, 3000 messages of 1–900 bytes (past the 1 MiB chunk size, so chunks
    are flushed mid-stream, some inside a batch), in groups of 1–12 at one log time, the
    groups' times not in order. ``mode``: ``library`` (``Writer.add_message``), ``appender``
    (``McapSink.write`` per message), ``batches`` (``McapSink.write_many`` per group) or
    ``library batches`` (``write_many`` without the appender)."""
    sink = McapSink(path, WriteOptions(encoding, "sqlite3", compression))  # type: ignore[arg-type]
    if mode.startswith("library"):
        sink._appender = None
    else:
        assert sink._appender is not None, "the appender must attach to this mcap version"
    handles = []
    for topic, msgtype in (("/a", "std_msgs/msg/String"), ("/b", "sensor_msgs/msg/Imu"),
                           ("/c", "std_msgs/msg/String")):
        text, digest = message_definition(msgtype, encoding)  # type: ignore[arg-type]
        handles.append(sink.add_topic(topic, msgtype, text, digest))
    rng = np.random.default_rng(5)
    i = 0
    while i < 3000:
        stamp = 10**9 + 1000 * i - int(rng.integers(0, 5000))
        group = []
        for _ in range(min(int(rng.integers(1, 13)), 3000 - i)):
            data = rng.integers(0, 256, size=int(rng.integers(1, 900)),
                                dtype=np.uint8).tobytes()
            group.append((handles[i % 3], data))
            i += 1
        if mode.endswith("batches"):
            sink.write_many(stamp, group)
        else:
            for handle, data in group:
                sink.write(handle, stamp, data)
    sink.mark({"writer": "virtualskin"})
    sink.finish()


@pytest.mark.parametrize("encoding, compression", [("cdr", "zstd"), ("ros1", "none")])
def test_appender_writes_the_library_bytes(tmp_path: Path, encoding: str,
                                           compression: str) -> None:
    """The file is byte-identical to the library's; the mcap reader (CRCs checked) reads
    every message back in order, and the summary counts them per channel."""
    fast, library = tmp_path / "fast.mcap", tmp_path / "library.mcap"
    _write(fast, "appender", encoding, compression)
    _write(library, "library", encoding, compression)
    assert fast.read_bytes() == library.read_bytes()
    for mode in ("batches", "library batches"):
        _write(tmp_path / "batches.mcap", mode, encoding, compression)
        assert (tmp_path / "batches.mcap").read_bytes() == library.read_bytes(), mode
    with fast.open("rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 3000
        assert len(summary.chunk_indexes) >= 2
        assert sorted(summary.statistics.channel_message_counts.values()) == [1000] * 3
        times = [m.log_time for _, _, m in reader.iter_messages(log_time_order=False)]
    assert len(times) == 3000
