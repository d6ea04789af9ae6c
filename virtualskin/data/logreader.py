"""Log readers: MCAP (ROS 2 CDR or ROS 1 messages), ROS 1 bags and ROS 2 bag folders.

``open_log(path)`` tells the format from the content (MCAP magic, ``#ROSBAG V2.0``, a folder
with ``metadata.yaml``, an SQLite file), not from the suffix, and returns a ``LogReader``
whose ``messages()`` streams ``RawMessage`` records in file order (MCAP, broken bags) or log
time order (indexed bags, sqlite3), with constant memory. ``decode()`` turns one into a
rosbags message object, with types built from the definitions the log carries, so vendor
types decode as well as standard ones.

Backends: MCAP files (also the storage of rosbag2 folders) are read with a strict record
loop over the ``mcap`` library's record classes, so that a truncated or corrupt file is
noticed at the first bad record; indexed ROS 1 bags with rosbags' reader; ROS 1 bags
without a usable index with a sequential record scanner; sqlite3 (and compressed) rosbag2
storage with rosbags' reader.

A truncated log raises ``TruncatedLogError`` when opened, saying how far it is readable,
unless ``salvage=True``, which reads the readable part (``reader.truncation`` says what was
lost).
"""

from __future__ import annotations

import bz2
import io
import struct
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple

from virtualskin.data.messages import Encoding, typestore_from_definitions
from virtualskin.errors import DataError

MCAP_MAGIC = b"\x89MCAP0\r\n"
BAG_MAGIC = b"#ROSBAG V2.0\n"
SQLITE_MAGIC = b"SQLite format 3\x00"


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

    ``messages``: messages readable before the damage; ``first_ns``/``last_ns``: log times
    of the first and last of them; ``offset``/``size``: readable bytes and file size.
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
        """One line: what is wrong and how far the log is readable."""
        return (f"{self.path} is truncated or damaged at byte {self.offset} of {self.size} "
                f"({self.reason}); readable: {self.messages} messages, "
                f"{self.readable_s:.3f} s of log")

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


@dataclass(frozen=True)
class TopicStats:
    """Counts and log-time span of one topic, from a full pass."""

    count: int
    first_ns: int
    last_ns: int

    @property
    def rate_hz(self) -> float:
        """Mean message rate [Hz] over the topic's span (0 with fewer than two messages)."""
        span = self.last_ns - self.first_ns
        return (self.count - 1) / (span / 1e9) if self.count > 1 and span > 0 else 0.0


@dataclass(frozen=True)
class LogSummary:
    """What ``vskin inspect`` prints: topics, types, counts, rates, time span."""

    path: Path
    format: str
    topics: dict[str, TopicInfo]
    stats: dict[str, TopicStats]
    message_count: int
    start_ns: int | None
    end_ns: int | None
    truncation: Truncation | None = None

    @property
    def duration_s(self) -> float:
        """Log-time span [s]."""
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9


# --------------------------------------------------------------------------- detection
def detect_format(path: str | Path) -> str:
    """``"mcap"``, ``"bag"`` or ``"rosbag2"`` from the content of ``path``; DataError if none."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"log {path} does not exist")
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return "rosbag2"
        raise DataError(f"folder {path} is not a ROS 2 bag (it has no metadata.yaml)")
    if path.name == "metadata.yaml":
        return "rosbag2"
    with path.open("rb") as stream:
        head = stream.read(16)
    if not head:
        raise DataError(f"log {path} is empty")
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(BAG_MAGIC):
        return "bag"
    if head.startswith(b"#ROSBAG V"):
        version = head.split(b"\n")[0].decode(errors="replace")
        raise DataError(f"{path} is a ROS 1 bag of an unsupported version ({version}); "
                        "only V2.0 is supported")
    if head.startswith(SQLITE_MAGIC):
        return "rosbag2"
    raise DataError(f"{path} is not a log virtualskin reads (not MCAP, ROS 1 bag or "
                    f"ROS 2 bag); it starts with {head[:8]!r}")


def open_log(path: str | Path, *, salvage: bool = False) -> LogReader:
    """Open a log of any supported format (see the module docstring)."""
    path = Path(path)
    fmt = detect_format(path)
    backend: _Backend
    if fmt == "mcap":
        backend = _McapBackend([path], salvage)
    elif fmt == "bag":
        backend = _open_bag(path, salvage)
    else:
        backend = _open_rosbag2(path, salvage)
    return LogReader(path, fmt, backend)


# --------------------------------------------------------------------------- the reader
class LogReader:
    """A log opened for streaming; use as a context manager (``with open_log(p) as log``)."""

    def __init__(self, path: Path, fmt: str, backend: _Backend) -> None:
        self.path = path
        self.format = fmt
        self._backend = backend
        self._stores: dict[str, Any] = {}

    def __enter__(self) -> LogReader:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Release files."""
        self._backend.close()

    @property
    def topics(self) -> dict[str, TopicInfo]:
        """Topics by name (known at open)."""
        return self._backend.topics

    @property
    def truncation(self) -> Truncation | None:
        """Set when the log is truncated or damaged (at open, or once ``messages`` hit it)."""
        return self._backend.truncation

    @property
    def progress(self) -> float:
        """Fraction of the log read so far by ``messages``, in [0, 1]."""
        return self._backend.progress()

    def messages(self, topics: Collection[str] | None = None) -> Iterator[RawMessage]:
        """Stream raw messages of ``topics`` (all when None).

        Raises ``TruncatedLogError`` at damage unless the log was opened with salvage.
        """
        wanted = None if topics is None else set(topics)
        return self._backend.messages(wanted)

    def typestore(self, encoding: str) -> Any:
        """The rosbags typestore of this log's definitions for one wire encoding."""
        store = self._stores.get(encoding)
        if store is None:
            if encoding not in ("cdr", "ros1"):
                raise DataError(f"{self.path}: messages encoded as '{encoding}' cannot be "
                                "decoded (only ROS 2 CDR and ROS 1)")
            definitions = {info.msgtype: info.definition for info in self.topics.values()
                           if info.encoding == encoding}
            enc: Encoding = "cdr" if encoding == "cdr" else "ros1"
            store = typestore_from_definitions(definitions, enc)
            self._stores[encoding] = store
        return store

    def decode(self, raw: RawMessage) -> Any:
        """A rosbags message object of one raw message."""
        store = self.typestore(raw.encoding)
        if raw.msgtype not in store.types:
            raise DataError(f"{self.path}: the log carries no definition of '{raw.msgtype}' "
                            f"(topic {raw.topic}) and it is not a standard type")
        try:
            if raw.encoding == "cdr":
                return store.deserialize_cdr(raw.data, raw.msgtype)
            return store.deserialize_ros1(raw.data, raw.msgtype)
        except Exception as err:  # rosbags raises SerdeError, struct.error, ...
            raise DataError(f"{self.path}: cannot decode a {raw.msgtype} message on "
                            f"{raw.topic} at log time {raw.log_time_ns} ns: {err}") from err

    def decoded(self, topics: Collection[str] | None = None) -> Iterator[DecodedMessage]:
        """Stream decoded messages of ``topics`` (all when None)."""
        for raw in self.messages(topics):
            yield DecodedMessage(raw.topic, raw.msgtype, raw.log_time_ns, self.decode(raw))

    def summary(self) -> LogSummary:
        """Counts, spans and rates per topic, from one pass over the log's records."""
        counts: dict[str, list[int]] = {}
        for raw in self.messages():
            entry = counts.get(raw.topic)
            if entry is None:
                counts[raw.topic] = [1, raw.log_time_ns, raw.log_time_ns]
            else:
                entry[0] += 1
                if raw.log_time_ns < entry[1]:
                    entry[1] = raw.log_time_ns
                if raw.log_time_ns > entry[2]:
                    entry[2] = raw.log_time_ns
        stats = {topic: TopicStats(c, first, last) for topic, (c, first, last) in counts.items()}
        starts = [s.first_ns for s in stats.values()]
        ends = [s.last_ns for s in stats.values()]
        return LogSummary(
            path=self.path, format=self.format, topics=dict(self.topics), stats=stats,
            message_count=sum(s.count for s in stats.values()),
            start_ns=min(starts) if starts else None, end_ns=max(ends) if ends else None,
            truncation=self.truncation)


# --------------------------------------------------------------------------- backends
class _Backend:
    topics: dict[str, TopicInfo]
    truncation: Truncation | None = None

    def messages(self, wanted: set[str] | None) -> Iterator[RawMessage]:
        raise NotImplementedError

    def progress(self) -> float:
        return 0.0

    def close(self) -> None:
        """Nothing to release by default."""


def _ros2_name(msgtype: str) -> str:
    from rosbags.typesys.msg import normalize_msgtype

    return str(normalize_msgtype(msgtype))


# ---- MCAP ---------------------------------------------------------------------------
_MCAP_OP_HEADER, _MCAP_OP_FOOTER, _MCAP_OP_SCHEMA, _MCAP_OP_CHANNEL = 0x01, 0x02, 0x03, 0x04
_MCAP_OP_MESSAGE, _MCAP_OP_CHUNK, _MCAP_OP_DATA_END = 0x05, 0x06, 0x0F
_S_BQ = struct.Struct("<BQ")
_SCHEMA_FORMATS = {"ros2msg": "msg", "ros2idl": "idl", "ros1msg": "msg"}


@dataclass
class _McapChannel:
    topic: str
    msgtype: str
    encoding: str
    definition: tuple[str, str]


@dataclass
class _ScanState:
    messages: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    offset: int = 0


class _McapBackend(_Backend):
    """One or more MCAP files read in sequence (several: a split rosbag2)."""

    def __init__(self, files: list[Path], salvage: bool) -> None:
        self.files = files
        self.salvage = salvage
        self.truncation = None
        self._sizes = [f.stat().st_size for f in files]
        self._done_bytes = 0
        self._position: Callable[[], int] = lambda: 0
        self.topics = {}
        readable = list(files)
        for i, path in enumerate(files):
            summary = _mcap_summary(path)
            if summary is None:  # no usable summary: learn topics and extent by scanning
                channels, _, truncation = self._scan(path)
                if truncation is not None:
                    if not salvage:
                        raise TruncatedLogError(truncation)
                    self.truncation = truncation
                for channel in channels.values():
                    self._add_topic(channel, None)
                if truncation is not None:
                    readable = files[:i + 1]  # later files of a split bag cannot follow on
                    break
            else:
                channels, channel_counts = summary
                for cid, channel in channels.items():
                    self._add_topic(channel, channel_counts.get(cid))
        self._files_readable = readable

    def _add_topic(self, channel: _McapChannel, count: int | None) -> None:
        have = self.topics.get(channel.topic)
        if have is not None:
            total = None if have.count is None or count is None else have.count + count
            self.topics[channel.topic] = replace(have, count=total)
            return
        self.topics[channel.topic] = TopicInfo(channel.topic, channel.msgtype, channel.encoding,
                                               count, channel.definition)

    def progress(self) -> float:
        total = sum(self._sizes) or 1
        return min(1.0, (self._done_bytes + self._position()) / total)

    def _scan(self, path: Path) -> tuple[dict[int, _McapChannel], _ScanState,
                                         Truncation | None]:
        channels: dict[int, _McapChannel] = {}
        state = _ScanState()
        truncation = None
        iterator = _mcap_records(path, channels, state)
        try:
            for _ in iterator:
                pass
        except _Damage as damage:
            truncation = damage.truncation
        return channels, state, truncation

    def messages(self, wanted: set[str] | None) -> Iterator[RawMessage]:
        self._done_bytes = 0
        for path, size in zip(self._files_readable, self._sizes, strict=False):
            channels: dict[int, _McapChannel] = {}
            state = _ScanState()
            self._position = lambda state=state: state.offset  # type: ignore[misc]
            try:
                for channel_id, log_time, data in _mcap_records(path, channels, state):
                    channel = channels[channel_id]
                    if wanted is None or channel.topic in wanted:
                        yield RawMessage(channel.topic, channel.msgtype, log_time, data,
                                         channel.encoding)
            except _Damage as damage:
                if not self.salvage:
                    raise TruncatedLogError(damage.truncation) from None
                self.truncation = damage.truncation
                return
            self._done_bytes += size
            self._position = lambda: 0


class _Damage(Exception):
    def __init__(self, truncation: Truncation) -> None:
        super().__init__(truncation.describe())
        self.truncation = truncation


def _mcap_summary(path: Path) -> tuple[dict[int, _McapChannel], dict[int, int]] | None:
    """Channels and per-channel counts from an intact MCAP's summary; None if unusable."""
    from mcap.reader import SeekingReader

    try:
        with path.open("rb") as stream:
            stream.seek(-len(MCAP_MAGIC), io.SEEK_END)
            if stream.read() != MCAP_MAGIC:
                return None
            stream.seek(0)
            summary = SeekingReader(stream).get_summary()
    except Exception:  # any failure: fall back to scanning
        return None
    if summary is None or summary.statistics is None or not summary.chunk_indexes:
        return None
    channels = {}
    for cid, channel in summary.channels.items():
        schema = summary.schemas.get(channel.schema_id)
        channels[cid] = _mcap_channel(channel, schema)
    return channels, dict(summary.statistics.channel_message_counts)


def _mcap_channel(channel: Any, schema: Any) -> _McapChannel:
    if schema is None:
        msgtype, definition = "", ("msg", "")
    else:
        msgtype = _ros2_name(schema.name) if "/" in schema.name else schema.name
        fmt = _SCHEMA_FORMATS.get(schema.encoding, "msg")
        definition = (fmt, schema.data.decode(errors="replace")
                      if schema.encoding in _SCHEMA_FORMATS else "")
    return _McapChannel(channel.topic, msgtype, channel.message_encoding, definition)


def _mcap_records(path: Path, channels: dict[int, _McapChannel], state: _ScanState
                  ) -> Iterator[tuple[int, int, bytes | memoryview]]:
    """(channel id, log time, data) of every message of an MCAP file, in file order.

    Fills ``channels`` as Channel records appear; raises ``_Damage`` at the first record
    that is cut short or fails its CRC. Stops at DataEnd / Footer.
    """
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Chunk, Message, Schema

    schemas: dict[int, Any] = {}
    size = path.stat().st_size

    def damage(reason: str) -> _Damage:
        return _Damage(Truncation(path, reason, state.messages, state.first_ns, state.last_ns,
                                  state.offset, size))

    def on_channel(record: Any) -> None:
        channels[record.id] = _mcap_channel(record, schemas.get(record.schema_id))

    with path.open("rb") as stream:
        if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise damage("bad MCAP magic")
        state.offset = len(MCAP_MAGIC)
        while True:
            head = stream.read(9)
            if len(head) < 9:
                raise damage("the file ends before its footer" if not head
                             else "a record header is cut short")
            opcode, length = _S_BQ.unpack(head)
            if length > size:
                raise damage(f"a record claims {length} bytes")
            body = stream.read(length)
            if len(body) < length:
                raise damage("a record is cut short")
            if opcode in (_MCAP_OP_DATA_END, _MCAP_OP_FOOTER):
                state.offset += 9 + length
                return
            if opcode == _MCAP_OP_CHUNK:
                try:
                    chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
                    content = _mcap_chunk_content(chunk)
                    batch = _mcap_chunk_messages(content, schemas, on_channel)
                except Exception as err:
                    raise damage(f"a chunk cannot be read: {type(err).__name__}: {err}"
                                 ) from None
                state.offset += 9 + length
                for channel_id, log_time, data in batch:
                    if channel_id not in channels:
                        raise damage(f"a message refers to unknown channel {channel_id}")
                    state.messages += 1
                    if state.first_ns is None:
                        state.first_ns = log_time
                    state.last_ns = log_time
                    yield channel_id, log_time, data
                continue
            reader = ReadDataStream(io.BytesIO(body))
            try:
                if opcode == _MCAP_OP_SCHEMA:
                    schema = Schema.read(reader)
                    schemas[schema.id] = schema
                elif opcode == _MCAP_OP_CHANNEL:
                    on_channel(Channel.read(reader))
                elif opcode == _MCAP_OP_MESSAGE:
                    message = Message.read(reader, length)
                    if message.channel_id not in channels:
                        raise damage(f"a message refers to unknown channel {message.channel_id}")
                    state.offset += 9 + length
                    state.messages += 1
                    if state.first_ns is None:
                        state.first_ns = message.log_time
                    state.last_ns = message.log_time
                    yield message.channel_id, message.log_time, message.data
                    continue
            except (struct.error, UnicodeDecodeError, ValueError) as err:
                raise damage(f"a record cannot be parsed: {err}") from None
            state.offset += 9 + length


_S_MESSAGE = struct.Struct("<HIQQ")


def _mcap_chunk_content(chunk: Any) -> memoryview:
    """A chunk's records, decompressed and CRC-checked."""
    import zlib

    if chunk.compression == "zstd":
        import zstandard

        data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise ValueError(f"unsupported chunk compression '{chunk.compression}'")
    if len(data) != chunk.uncompressed_size:
        raise ValueError(f"chunk holds {len(data)} bytes, expected {chunk.uncompressed_size}")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError("chunk CRC mismatch")
    return memoryview(data)


def _mcap_chunk_messages(content: memoryview, schemas: dict[int, Any],
                         on_channel: Callable[[Any], None]
                         ) -> list[tuple[int, int, memoryview]]:
    """(channel id, log time, data) of a chunk's Message records (Schema and Channel records
    registered on the way). Message data are views into ``content``."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Schema

    out = []
    pos, end = 0, len(content)
    unpack_head, unpack_message = _S_BQ.unpack_from, _S_MESSAGE.unpack_from
    while pos < end:
        opcode, length = unpack_head(content, pos)
        body = pos + 9
        pos = body + length
        if pos > end:
            raise ValueError("a record runs past the end of its chunk")
        if opcode == _MCAP_OP_MESSAGE:
            channel_id, _, log_time, _ = unpack_message(content, body)
            out.append((channel_id, log_time, content[body + 22:pos]))
        elif opcode == _MCAP_OP_SCHEMA:
            schema = Schema.read(ReadDataStream(io.BytesIO(content[body:pos])))
            schemas[schema.id] = schema
        elif opcode == _MCAP_OP_CHANNEL:
            on_channel(Channel.read(ReadDataStream(io.BytesIO(content[body:pos]))))
    return out


# ---- ROS 1 bags ---------------------------------------------------------------------
def _open_bag(path: Path, salvage: bool) -> _Backend:
    from rosbags.rosbag1 import Reader, ReaderError

    reader = Reader(path)
    try:
        reader.open()
    except (ReaderError, OSError, struct.error, KeyError, AssertionError):
        return _BagScanBackend(path, salvage)
    return _BagIndexedBackend(reader)


class _RosbagsBackend(_Backend):
    """What the rosbags-backed readers share: progress, the message loop, closing.

    Subclasses set ``reader``, ``topics``, ``_total`` and say which errors mean damage
    (``_damage_errors``) and how to phrase them (``_damaged``).
    """

    reader: Any
    _total: int
    _done: int

    def _damage_errors(self) -> tuple[type[BaseException], ...]:
        raise NotImplementedError

    def _damaged(self, err: BaseException) -> str:
        raise NotImplementedError

    def progress(self) -> float:
        return min(1.0, self._done / self._total)

    def messages(self, wanted: set[str] | None) -> Iterator[RawMessage]:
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
        self.reader.close()


class _BagIndexedBackend(_RosbagsBackend):
    """An intact, indexed ROS 1 bag through rosbags (messages in log-time order)."""

    def __init__(self, reader: Any) -> None:
        self.reader = reader
        self.truncation = None
        self.topics = {}
        self._total = max(1, int(reader.message_count))
        self._done = 0
        for topic, info in reader.topics.items():
            self.topics[topic] = TopicInfo(topic, info.msgtype or "", "ros1", info.msgcount,
                                           ("msg", info.msgdef.data))

    def _damage_errors(self) -> tuple[type[BaseException], ...]:
        from rosbags.rosbag1 import ReaderError

        return (ReaderError, struct.error, AssertionError)

    def _damaged(self, err: BaseException) -> str:
        return f"{self.reader.path}: bag data is damaged: {err}"


_BAG_OP_MSGDATA, _BAG_OP_BAGHEADER, _BAG_OP_CHUNK, _BAG_OP_CONNECTION = 2, 3, 5, 7
_S_U32 = struct.Struct("<I")
_S_TIME = struct.Struct("<II")


def _bag_fields(buf: bytes) -> dict[str, bytes]:
    fields: dict[str, bytes] = {}
    pos = 0
    end = len(buf)
    while pos < end:
        (n,) = _S_U32.unpack_from(buf, pos)
        pos += 4
        key, sep, value = buf[pos:pos + n].partition(b"=")
        if not sep or pos + n > end:
            raise ValueError("bad header field")
        fields[key.decode()] = value
        pos += n
    return fields


def _bag_decompress(compression: bytes, data: bytes) -> bytes:
    if compression == b"none":
        return data
    if compression == b"bz2":
        return bz2.decompress(data)
    if compression == b"lz4":
        import lz4.frame

        return bytes(lz4.frame.decompress(data))
    raise ValueError(f"unsupported chunk compression {compression.decode(errors='replace')}")


class _BagScanBackend(_Backend):
    """A ROS 1 bag read record by record, for bags whose index is missing or cut off."""

    def __init__(self, path: Path, salvage: bool) -> None:
        self.path = path
        self.salvage = salvage
        self.size = path.stat().st_size
        self._offset = 0
        connections: dict[int, tuple[str, str, str]] = {}
        counts: dict[int, int] = {}
        state = _ScanState()
        truncation = None
        try:
            for conn, _, _ in self._records(connections, state):
                counts[conn] = counts.get(conn, 0) + 1
        except _Damage as damage:
            truncation = damage.truncation
        if truncation is not None and not salvage:
            raise TruncatedLogError(truncation)
        self.truncation = truncation
        self.topics = {}
        by_topic: dict[str, int] = {}
        for conn, (topic, msgtype, msgdef) in connections.items():
            by_topic[topic] = by_topic.get(topic, 0) + counts.get(conn, 0)
            self.topics[topic] = TopicInfo(topic, msgtype, "ros1", None, ("msg", msgdef))
        for topic, count in by_topic.items():
            self.topics[topic] = replace(self.topics[topic], count=count)

    def progress(self) -> float:
        return min(1.0, self._offset / max(1, self.size))

    def messages(self, wanted: set[str] | None) -> Iterator[RawMessage]:
        connections: dict[int, tuple[str, str, str]] = {}
        state = _ScanState()
        try:
            for conn, log_time, data in self._records(connections, state):
                topic, msgtype, _ = connections[conn]
                if wanted is None or topic in wanted:
                    yield RawMessage(topic, msgtype, log_time, data, "ros1")
        except _Damage as damage:
            if not self.salvage:
                raise TruncatedLogError(damage.truncation) from None
            self.truncation = damage.truncation

    def _records(self, connections: dict[int, tuple[str, str, str]], state: _ScanState
                 ) -> Iterator[tuple[int, int, bytes]]:
        """(connection id, log time, data) of every message, in file order."""
        path, size = self.path, self.size

        def damage(reason: str) -> _Damage:
            return _Damage(Truncation(path, reason, state.messages, state.first_ns,
                                      state.last_ns, state.offset, size))

        def read_record(stream: Any) -> tuple[dict[str, bytes], bytes] | None:
            raw = stream.read(4)
            if not raw:
                return None
            if len(raw) < 4:
                raise ValueError("record cut short")
            (hlen,) = _S_U32.unpack(raw)
            header = stream.read(hlen)
            raw = stream.read(4)
            if len(header) < hlen or len(raw) < 4:
                raise ValueError("record cut short")
            (dlen,) = _S_U32.unpack(raw)
            data = stream.read(dlen)
            if len(data) < dlen:
                raise ValueError("record cut short")
            return _bag_fields(header), data

        def on_connection(fields: dict[str, bytes], data: bytes) -> None:
            (conn,) = _S_U32.unpack(fields["conn"])
            info = _bag_fields(data)
            connections[conn] = (fields["topic"].decode(), _ros2_name(info["type"].decode()),
                                 info.get("message_definition", b"").decode())

        with path.open("rb") as stream:
            if stream.read(len(BAG_MAGIC)) != BAG_MAGIC:
                raise damage("bad bag magic")
            state.offset = len(BAG_MAGIC)
            while True:
                try:
                    record = read_record(stream)
                except ValueError as err:
                    raise damage(str(err)) from None
                if record is None:
                    return
                fields, data = record
                op = fields.get("op", b"\0")[0]
                if op == _BAG_OP_CHUNK:
                    try:
                        content = _bag_decompress(fields.get("compression", b"none"), data)
                    except Exception as err:
                        raise damage(f"a chunk cannot be decompressed: {err}") from None
                    inner = io.BytesIO(content)
                    batch = []
                    while True:
                        try:
                            sub = read_record(inner)
                        except ValueError as err:
                            raise damage(f"a chunk is damaged: {err}") from None
                        if sub is None:
                            break
                        sub_fields, sub_data = sub
                        sub_op = sub_fields.get("op", b"\0")[0]
                        if sub_op == _BAG_OP_CONNECTION:
                            on_connection(sub_fields, sub_data)
                        elif sub_op == _BAG_OP_MSGDATA:
                            (conn,) = _S_U32.unpack(sub_fields["conn"])
                            sec, nsec = _S_TIME.unpack(sub_fields["time"])
                            batch.append((conn, sec * 1_000_000_000 + nsec, sub_data))
                    state.offset = stream.tell()
                    self._offset = state.offset
                    for conn, log_time, message in batch:
                        if conn not in connections:
                            raise damage(f"a message refers to unknown connection {conn}")
                        state.messages += 1
                        if state.first_ns is None:
                            state.first_ns = log_time
                        state.last_ns = log_time
                        yield conn, log_time, message
                    continue
                if op == _BAG_OP_CONNECTION:
                    on_connection(fields, data)
                elif op == _BAG_OP_MSGDATA:
                    (conn,) = _S_U32.unpack(fields["conn"])
                    sec, nsec = _S_TIME.unpack(fields["time"])
                    state.offset = stream.tell()
                    state.messages += 1
                    if state.first_ns is None:
                        state.first_ns = sec * 1_000_000_000 + nsec
                    state.last_ns = sec * 1_000_000_000 + nsec
                    yield conn, sec * 1_000_000_000 + nsec, data
                    continue
                state.offset = stream.tell()
                self._offset = state.offset


# ---- ROS 2 bags ---------------------------------------------------------------------
def _open_rosbag2(path: Path, salvage: bool) -> _Backend:
    if path.name == "metadata.yaml":
        path = path.parent
    if path.is_file():  # a bare .db3 storage file
        return _Rosbag2Backend(path)
    from ruamel.yaml import YAML
    from ruamel.yaml.error import YAMLError

    try:
        meta = YAML(typ="safe").load((path / "metadata.yaml").read_text())
        info = meta["rosbag2_bagfile_information"]
        storage = str(info.get("storage_identifier", ""))
        files = [path / str(name) for name in info.get("relative_file_paths", [])]
        compression = str(info.get("compression_mode") or "")
    except (YAMLError, KeyError, TypeError, OSError) as err:
        raise DataError(f"{path}/metadata.yaml cannot be read: {err}") from err
    if storage == "mcap" and not compression and files and all(f.is_file() for f in files):
        return _McapBackend(files, salvage)
    return _Rosbag2Backend(path)


class _Rosbag2Backend(_RosbagsBackend):
    """A ROS 2 bag through rosbags (sqlite3 storage, compressed bags)."""

    def __init__(self, path: Path) -> None:
        from rosbags.rosbag2 import Reader, ReaderError

        self.truncation = None
        try:
            self.reader = Reader(path)
            self.reader.open()
        except (ReaderError, OSError, ValueError) as err:
            raise DataError(f"ROS 2 bag {path} cannot be read: {err}") from err
        self._total = max(1, int(self.reader.message_count))
        self._done = 0
        self.topics = {}
        for connection in self.reader.connections:
            fmt = connection.msgdef.format.name.lower()
            definition = ("idl" if fmt == "idl" else "msg", connection.msgdef.data
                          if fmt in ("msg", "idl") else "")
            encoding = str(getattr(connection.ext, "serialization_format", "cdr"))
            have = self.topics.get(connection.topic)
            count = connection.msgcount + (have.count or 0 if have else 0)
            self.topics[connection.topic] = TopicInfo(connection.topic, connection.msgtype,
                                                      encoding, count, definition)

    def _damage_errors(self) -> tuple[type[BaseException], ...]:
        from rosbags.rosbag2 import ReaderError

        return (ReaderError, OSError)

    def _damaged(self, err: BaseException) -> str:
        return f"ROS 2 bag {self.reader.path}: {err}"


__all__ = [
    "DecodedMessage", "LogReader", "LogSummary", "RawMessage", "TopicInfo", "TopicStats",
    "TruncatedLogError", "Truncation", "detect_format", "open_log",
]
