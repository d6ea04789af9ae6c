"""What every log backend shares: message records, the source and sink protocols, damage reports."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple, Protocol

from virtualskin.data.messages import Encoding
from virtualskin.errors import DataError


# --------------------------------------------------------------------------- records
@dataclass(frozen=True)
class TopicInfo:
    """One topic of a log.

    ``encoding``: wire encoding of its messages, ``"cdr"`` or ``"ros1"`` (others cannot be
    decoded). ``count``: messages in the log when an index says so, else None.
    ``definition``: (format ``"msg"`` or ``"idl"``, text) as the log carries it; empty text
    when the log has none.
    """

    topic: str
    msgtype: str
    encoding: str
    count: int | None = None
    definition: tuple[str, str] = ("msg", "")


class RawMessage(NamedTuple):
    """One serialized message: ``log_time_ns`` is the record (receive) time [ns]."""

    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes | memoryview
    encoding: str


class DecodedMessage(NamedTuple):
    """One message decoded into a rosbags message object (attributes = ROS fields)."""

    topic: str
    msgtype: str
    log_time_ns: int
    message: Any


@dataclass(frozen=True)
class Truncation:
    """Where a log stops being readable.

    ``messages``: messages readable (before the damage, and after it where salvage goes
    on); ``first_ns``/``last_ns``: log times of the first and last of them [ns];
    ``offset``/``size``: the byte where the damage starts (-1: unknown) and the file size.
    """

    path: Path
    reason: str
    messages: int
    first_ns: int | None
    last_ns: int | None
    offset: int
    size: int

    @property
    def readable_s(self) -> float:
        """Seconds of log readable (log time of the last readable message after the first)."""
        if self.first_ns is None or self.last_ns is None:
            return 0.0
        return (self.last_ns - self.first_ns) / 1e9

    def describe(self) -> str:
        """One line: what is wrong and how far the log is readable (never empty)."""
        where = (f"at byte {self.offset} of {self.size}" if self.offset >= 0
                 else f"({self.size} bytes)")
        return (f"{self.path} is truncated or damaged {where} "
                f"({self.reason or 'no reason recorded'}); readable: {self.messages} "
                f"messages, {self.readable_s:.3f} s of log")

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"reason": self.reason, "messages": self.messages, "first_ns": self.first_ns,
                "last_ns": self.last_ns, "readable_s": self.readable_s,
                "offset": self.offset, "size": self.size}


class TruncatedLogError(DataError):
    """A log is truncated or damaged; ``truncation`` says how far it is readable."""

    def __init__(self, truncation: Truncation) -> None:
        super().__init__(truncation.describe() + "; pass --salvage (salvage=True) to read "
                         "the readable part")
        self.truncation = truncation


@dataclass
class ScanState:
    """How far a record scan has read: messages, their first and last log time [ns], bytes."""

    messages: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    offset: int = 0

    def count(self, messages: int, first_ns: int, last_ns: int) -> None:
        """``messages`` more read, in log-time order from ``first_ns`` to ``last_ns`` [ns]."""
        self.messages += messages
        if self.first_ns is None:
            self.first_ns = first_ns
        self.last_ns = last_ns


class Damage(Exception):
    """Raised inside a record scan at the first damaged record (becomes TruncatedLogError)."""

    def __init__(self, truncation: Truncation) -> None:
        super().__init__(truncation.describe())
        self.truncation = truncation


# --------------------------------------------------------------------------- protocols
class MessageSource(Protocol):
    """One log opened for reading by a backend.

    ``topics``: known at open; ``truncation``: set when the log is damaged (at open, or once
    ``messages`` hit the damage, with salvage); ``warnings``: what the source noticed that
    does not stop reading (counts that differ from a bag's metadata).
    """

    topics: dict[str, TopicInfo]
    warnings: list[str]

    @property
    def truncation(self) -> Truncation | None:
        """Set when the log is damaged (see above)."""
        ...

    def messages(self, wanted: set[str] | None) -> Iterator[RawMessage]:
        """Raw messages of the ``wanted`` topics (all when None)."""
        ...

    def progress(self) -> float:
        """Fraction of the log ``messages`` has read, in [0, 1]."""
        ...

    def close(self) -> None:
        """Release files."""
        ...


class MessageSink(Protocol):
    """One log being written by a backend into a target inside a temporary folder."""

    def add_topic(self, topic: str, msgtype: str, definition: str, digest: str) -> Any:
        """Register a topic (``definition``: concatenated ``.msg`` text; ``digest``: RIHS01
        or md5); returns the handle ``write`` takes."""
        ...

    def write(self, handle: Any, stamp_ns: int, data: bytes) -> None:
        """Append one serialized message at log time ``stamp_ns`` [ns]."""
        ...

    def write_many(self, stamp_ns: int, records: Sequence[tuple[Any, bytes]]) -> None:
        """Append ``(handle, data)`` serialized messages in order, all at ``stamp_ns`` [ns]."""
        ...

    def mark(self, info: dict[str, str]) -> None:
        """Record in the log that virtualskin wrote it (``info``: writer and version)."""
        ...

    def finish(self) -> None:
        """Complete the log (index, footer) and close its files."""
        ...

    def abort(self) -> None:
        """Close whatever is open without completing the log."""
        ...


class RosbagsSink:
    """The part of a ``MessageSink`` that writes through a rosbags ``Writer`` (ROS 1 bag,
    ROS 2 bag): the subclass opens ``_writer`` and adds topics and the mark."""

    _writer: Any

    def write(self, handle: Any, stamp_ns: int, data: bytes) -> None:
        """Append one message on the connection ``handle`` at log time ``stamp_ns`` [ns]."""
        self._writer.write(handle, stamp_ns, data)

    def write_many(self, stamp_ns: int, records: Sequence[tuple[Any, bytes]]) -> None:
        """Append ``(handle, data)`` messages in order, all at log time ``stamp_ns`` [ns]."""
        write = self._writer.write
        for handle, data in records:
            write(handle, stamp_ns, data)

    def finish(self) -> None:
        """Complete the log (the bag's index, a bag folder's metadata.yaml) and close it."""
        self._writer.close()

    def abort(self) -> None:
        """Close the log without completing it."""
        try:
            self._writer.abort()
        except Exception:  # the log is being dropped: nothing more to do
            pass


@dataclass(frozen=True)
class WriteOptions:
    """How to write a log: wire ``encoding``, rosbag2 ``storage``, chunk ``compression``
    (None: the backend's default)."""

    encoding: Encoding
    storage: str
    compression: str | None


@dataclass(frozen=True)
class LogBackend:
    """One log format: how to read it and how to write it.

    ``encoding``: the wire encoding its logs hold, or None when either can be chosen.
    """

    name: str
    open: Callable[[Path, bool], MessageSource]
    create: Callable[[Path, WriteOptions], MessageSink]
    encoding: Encoding | None


# --------------------------------------------------------------------------- chunks
MAX_CHUNK_BYTES = 256 * 2**20
"""The largest decompressed chunk a reader accepts [bytes] (an MCAP Chunk record, a ROS 1
bag chunk). A chunk declaring more is refused before any decompressor runs: real recorders
write chunks of a few MiB, and a declared size of GBs is a decompression bomb."""

MAX_EXPANSION: dict[str, int | None] = {"none": 1, "lz4": 256, "zstd": 65_536, "bz2": None}
"""The most a compressed chunk can expand (uncompressed / compressed bytes) by the design of
its compression (lz4 caps near 255, zstd near 32768 on a run of one byte); None: no useful
cap (bz2). A chunk declaring more than this cannot be genuine."""


def _zstd(data: bytes | memoryview, limit: int) -> bytes:
    import zstandard

    reader = zstandard.ZstdDecompressor().stream_reader(data, read_across_frames=True)
    return bytes(reader.read(limit))


def _lz4(data: bytes | memoryview, limit: int) -> bytes:
    import lz4.frame

    return bytes(lz4.frame.LZ4FrameDecompressor().decompress(bytes(data), max_length=limit))


def _bz2(data: bytes | memoryview, limit: int) -> bytes:
    import bz2

    return bz2.BZ2Decompressor().decompress(bytes(data), max_length=limit)


DECOMPRESSORS: dict[str, Callable[[bytes | memoryview, int], bytes]] = {
    "zstd": _zstd, "lz4": _lz4, "bz2": _bz2}
"""Chunk decompressors by compression name: ``f(data, limit)`` returns at most ``limit``
bytes of output, so that no chunk can expand beyond what the reader allows."""


class RefusedChunkError(DataError):
    """A chunk declares more than a reader accepts: refused, never salvaged."""


def check_chunk_size(where: str, compression: str, compressed: int, declared: int) -> None:
    """Refuse a chunk whose declared uncompressed size [bytes] exceeds ``MAX_CHUNK_BYTES`` or
    what ``compressed`` bytes of ``compression`` can hold (``where``: the chunk, named for the
    message); ``RefusedChunkError``, before any decompressor runs."""
    cap = MAX_EXPANSION.get(compression)
    if declared > MAX_CHUNK_BYTES:
        raise RefusedChunkError(f"{where} declares {declared} bytes uncompressed ({compressed} bytes "
                        f"{compression}); virtualskin reads chunks of at most "
                        f"{MAX_CHUNK_BYTES} bytes (a decompression bomb?)")
    if cap is not None and declared > cap * max(compressed, 1) + 1024:
        raise RefusedChunkError(f"{where} declares {declared} bytes uncompressed from {compressed} "
                        f"bytes of {compression}, more than {compression} can expand to "
                        f"({cap}x)")


def decompress_chunk(compression: str, data: bytes | memoryview, declared: int) -> bytes:
    """A chunk's records: ``data`` decompressed to exactly ``declared`` bytes, never more.

    Call ``check_chunk_size`` first. DataError when the compression is unknown or the data do
    not decompress to the declared size (damage).
    """
    if compression == "none":
        out = bytes(data)
    else:
        decompress = DECOMPRESSORS.get(compression)
        if decompress is None:
            raise DataError(f"unsupported chunk compression '{compression}'; supported: none, "
                            + ", ".join(DECOMPRESSORS))
        try:
            out = decompress(data, declared + 1)
        except Exception as err:  # zstd.ZstdError, RuntimeError (lz4), OSError/EOFError (bz2)
            raise DataError(f"its {compression} data cannot be decompressed: {err}") from err
    if len(out) > declared:
        raise DataError(f"it decompresses to more than the {declared} bytes it declares")
    if len(out) < declared:
        raise DataError(f"it decompresses to {len(out)} bytes, not the {declared} it declares")
    return out


# --------------------------------------------------------------------------- helpers
GROUP_MESSAGES = 2048
"""Messages per group of ``LogReader.message_groups`` from a source that reads no chunks
(``group_messages``; the ROS 1 bag's own ``message_groups``)."""


def group_messages(messages: Iterator[RawMessage], size: int = 2048
                   ) -> Iterator[tuple[int, dict[str, Any]]]:
    """Messages in groups of ``size``: (messages, topic -> [msgtype, encoding, log times
    [ns], data]), each topic in the order of ``messages`` (``LogReader.message_groups``)."""
    groups: dict[str, Any] = {}
    count = 0
    for raw in messages:
        group = groups.get(raw.topic)
        if group is None:
            group = groups[raw.topic] = [raw.msgtype, raw.encoding, [], []]
        group[2].append(raw.log_time_ns)
        group[3].append(raw.data)
        count += 1
        if count == size:
            yield count, groups
            groups, count = {}, 0
    if count:
        yield count, groups


def ros2_name(msgtype: str) -> str:
    """A type's ROS 2 name: ``pkg/Name`` -> ``pkg/msg/Name``; a name with an interface kind
    (``pkg/msg/Name``, ``pkg/srv/Name_Event``, ``pkg/action/Name_Goal``) stays as it is, and
    rosbags' ``pkg/srv/msg/Name`` becomes ``pkg/srv/Name``."""
    parts = msgtype.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    if len(parts) == 4 and parts[1] in ("srv", "action") and parts[2] == "msg":
        return f"{parts[0]}/{parts[1]}/{parts[3]}"
    return msgtype


def error_text(err: BaseException) -> str:
    """An exception as a non-empty phrase (its message, else its type's name)."""
    text = str(err).strip()
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def ros1_name(msgtype: str) -> str:
    """``pkg/msg/Name`` -> ``pkg/Name`` (ROS 1 spelling)."""
    parts = msgtype.split("/")
    return f"{parts[0]}/{parts[-1]}" if len(parts) == 3 else msgtype


class RosbagsSource:
    """What the rosbags-backed sources share: progress, the message loop, closing.

    Subclasses set ``reader``, ``topics``, ``_total`` and say which errors mean damage
    (``_damage_errors``) and how to phrase them (``_damaged``).
    """

    reader: Any
    topics: dict[str, TopicInfo]
    truncation: Truncation | None = None
    warnings: list[str]
    _total: int
    _done: int

    def _damage_errors(self) -> tuple[type[BaseException], ...]:
        raise NotImplementedError

    def _damaged(self, err: BaseException) -> str:
        raise NotImplementedError

    def progress(self) -> float:
        """Fraction of the log's messages read so far."""
        return min(1.0, self._done / self._total)

    def messages(self, wanted: set[str] | None) -> Iterator[RawMessage]:
        """Raw messages of the ``wanted`` topics in log-time order (rosbags' order)."""
        connections = [c for c in self.reader.connections
                       if wanted is None or c.topic in wanted]
        self._done = 0
        if not connections:
            return
        try:
            for connection, timestamp, data in self.reader.messages(connections):
                self._done += 1
                yield RawMessage(connection.topic, connection.msgtype, timestamp, data,
                                 self.topics[connection.topic].encoding)
        except self._damage_errors() as err:
            raise DataError(self._damaged(err)) from err

    def close(self) -> None:
        """Close the rosbags reader."""
        self.reader.close()

