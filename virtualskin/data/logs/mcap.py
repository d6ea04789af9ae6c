"""The MCAP backend: MCAP files of ROS 2 CDR or ROS 1 messages, read by a strict record loop.

Files are written with the ``mcap`` library's Writer. The reader walks the file's records
itself, over the ``mcap`` library's record classes: it decompresses each chunk, checks its
CRC and splits its records, so that a truncated or corrupt file is noticed at the first
bad record (``TruncatedLogError`` at open, or the readable part with salvage). An intact
file's topics and counts come from its summary. docs/dataset.md compares its speed with
the library's ``iter_messages``.
"""

from __future__ import annotations

import functools
import io
import itertools
import struct
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from virtualskin.data.logs.base import (
    Damage,
    LogBackend,
    RawMessage,
    ScanState,
    TopicInfo,
    TruncatedLogError,
    Truncation,
    WriteOptions,
    check_chunk_size,
    decompress_chunk,
    error_text,
    ros1_name,
    ros2_name,
)
from virtualskin.errors import DataError

MAGIC = b"\x89MCAP0\r\n"
"""The first (and last) bytes of an MCAP file."""

COMPRESSIONS: tuple[str, ...] = ("zstd", "lz4", "none")
"""Chunk compressions the writer offers (the first is its default)."""

LIBRARY = "virtualskin"
"""The ``library`` field of the MCAP header the writer writes."""

_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL = 0x01, 0x02, 0x03, 0x04
_OP_MESSAGE, _OP_CHUNK, _OP_DATA_END = 0x05, 0x06, 0x0F
_S_BQ = struct.Struct("<BQ")
_S_MESSAGE = struct.Struct("<HIQQ")
_S_MESSAGE_HEAD = struct.Struct("<BQHIQ")
"""A Message record's opcode, length, channel id, sequence and log time."""
_SCHEMA_FORMATS = {"ros2msg": "msg", "ros2idl": "idl", "ros1msg": "msg"}
_RECORD_NAMES = {0x01: "Header", 0x02: "Footer", 0x03: "Schema", 0x04: "Channel",
                 0x05: "Message", 0x06: "Chunk", 0x07: "MessageIndex", 0x08: "ChunkIndex",
                 0x09: "Attachment", 0x0A: "AttachmentIndex", 0x0B: "Statistics",
                 0x0C: "Metadata", 0x0D: "MetadataIndex", 0x0E: "SummaryOffset",
                 0x0F: "DataEnd"}


@dataclass
class McapChannel:
    """A channel of an MCAP file as the reader keeps it."""

    topic: str
    msgtype: str
    encoding: str
    definition: tuple[str, str]


# --------------------------------------------------------------------------- reading
class McapSource:
    """One or more MCAP files read in sequence (several: a split rosbag2)."""

    def __init__(self, files: list[Path], salvage: bool) -> None:
        self.files = files
        self.salvage = salvage
        self.truncation: Truncation | None = None
        self.warnings: list[str] = []
        self._sizes = [f.stat().st_size for f in files]
        self._done_bytes = 0
        self._position: Callable[[], int] = lambda: 0
        self.topics: dict[str, TopicInfo] = {}
        self._known: dict[Path, dict[int, McapChannel]] = {}
        readable = list(files)
        for i, path in enumerate(files):
            summary = read_summary(path)
            if summary is None:  # no usable summary: learn topics and extent by scanning
                channels, truncation, ended = self._scan(path)
                self._known[path] = channels
                if truncation is not None:
                    if not salvage:
                        raise TruncatedLogError(truncation)
                    self.truncation = truncation
                for channel in channels.values():
                    self._add_topic(channel, None)
                if ended:
                    readable = files[:i + 1]  # later files of a split bag cannot follow on
                    break
            else:
                channels, channel_counts = summary
                self._known[path] = channels
                for cid, channel in channels.items():
                    self._add_topic(channel, channel_counts.get(cid))
        self._files_readable = readable

    def _add_topic(self, channel: McapChannel, count: int | None) -> None:
        have = self.topics.get(channel.topic)
        if have is not None:
            total = None if have.count is None or count is None else have.count + count
            self.topics[channel.topic] = replace(have, count=total)
            return
        self.topics[channel.topic] = TopicInfo(channel.topic, channel.msgtype, channel.encoding,
                                               count, channel.definition)

    def progress(self) -> float:
        """Fraction of the files' bytes read so far."""
        total = sum(self._sizes) or 1
        return min(1.0, (self._done_bytes + self._position()) / total)

    def _scan(self, path: Path) -> tuple[dict[int, McapChannel], Truncation | None, bool]:
        """Channels of a file read whole, its damage, and whether the damage ends it."""
        channels: dict[int, McapChannel] = {}
        state = ScanState()
        skipped: list[tuple[int, str]] | None = [] if self.salvage else None
        final = None
        try:
            for _ in records(path, channels, state, skipped):
                pass
        except Damage as damage:
            final = damage.truncation
        return channels, _salvage_report(path, skipped or [], final, state), final is not None

    def messages(self, wanted: set[str] | None) -> Iterator[RawMessage]:
        """Raw messages of the ``wanted`` topics (all when None), in file order.

        With salvage a chunk that cannot be read is skipped (chunks are independent; the
        channels come from the summary or from the records before).
        """
        make = tuple.__new__  # RawMessage(...) without its Python-level __new__
        for _, _, batch, channels in self._batches():
            for channel_id, log_time, data in batch:
                channel = channels[channel_id]
                if wanted is None or channel.topic in wanted:
                    yield make(RawMessage, (channel.topic, channel.msgtype, log_time, data,
                                            channel.encoding))

    def message_groups(self, wanted: set[str] | None) -> Iterator[tuple[int, MessageGroups]]:
        """The messages of the ``wanted`` topics (all when None), a chunk at a time: (the
        chunk's messages read, per topic [type, encoding, log times [ns], data]). Each
        topic's messages keep their file order; topics are not interleaved (``messages``
        is). Salvage as in ``messages``."""
        for count, by_channel, batch, channels in self._batches(grouped=True):
            groups: MessageGroups = {}
            if batch is None:  # each topic's messages on one channel of the chunk
                for channel_id, (times, datas) in by_channel.items():
                    channel = channels[channel_id]
                    if wanted is None or channel.topic in wanted:
                        groups[channel.topic] = [channel.msgtype, channel.encoding, times,
                                                 datas]
                yield count, groups
                continue
            heads: dict[int, list[Any] | None] = {}  # channel id -> its group, None: unwanted
            for channel_id, log_time, data in batch:
                group = heads.get(channel_id, _UNSEEN)
                if group is _UNSEEN:
                    channel = channels[channel_id]
                    group = None
                    if wanted is None or channel.topic in wanted:
                        group = groups.get(channel.topic)
                        if group is None:
                            group = groups[channel.topic] = [channel.msgtype,
                                                             channel.encoding, [], []]
                    heads[channel_id] = group
                if group is not None:
                    group[2].append(log_time)
                    group[3].append(data)
            yield count, groups

    def _batches(self, grouped: bool = False) -> Iterator[tuple[
            int, ChannelGroups, list[tuple[int, int, Any]], dict[int, McapChannel]]]:
        """Every file's record batches with the channels known so far (salvage reported),
        as ``record_batches`` yields them (``grouped``: by channel where it can)."""
        self._done_bytes = 0
        for path, size in zip(self._files_readable, self._sizes, strict=False):
            channels = dict(self._known.get(path, {}))
            state = ScanState()
            skipped: list[tuple[int, str]] | None = [] if self.salvage else None
            self._position = lambda state=state: state.offset  # type: ignore[misc]
            final = None
            try:
                for count, by_channel, batch in record_batches(path, channels, state, skipped,
                                                               grouped):
                    yield count, by_channel, batch, channels
            except Damage as damage:
                if not self.salvage:
                    raise TruncatedLogError(damage.truncation) from damage
                final = damage.truncation
            report = _salvage_report(path, skipped or [], final, state)
            if report is not None:
                self.truncation = report
                if final is not None:
                    return  # the file ends in its damage: later files cannot follow on
            self._done_bytes += size
            self._position = lambda: 0

    def close(self) -> None:
        """Nothing stays open between reads."""


MessageGroups = dict[str, list[Any]]
"""Topic -> [msgtype, encoding, log times [ns], data] of one chunk's messages."""
ChannelGroups = dict[int, tuple[list[int], list[Any]]]
"""Channel id -> (log times [ns], data) of one chunk's messages, each in file order."""
_UNSEEN: Any = object()
"""A channel not met yet in the chunk being grouped."""


def _salvage_report(path: Path, skipped: list[tuple[int, str]], final: Truncation | None,
                    state: ScanState) -> Truncation | None:
    """The damage of one salvage pass: the chunks it ``skipped`` ((byte, why)) and the
    ``final`` damage that ended it; None when it met none."""
    if not skipped:
        return final
    reasons = [why for _, why in skipped] + ([final.reason] if final is not None else [])
    reason = reasons[0] if len(reasons) == 1 else (
        f"{len(reasons)} damaged places, the chunks skipped ({'; '.join(reasons)})")
    return Truncation(path, reason, state.messages, state.first_ns, state.last_ns,
                      skipped[0][0], path.stat().st_size)


def read_summary(path: Path) -> tuple[dict[int, McapChannel], dict[int, int]] | None:
    """Channels and per-channel counts from an intact MCAP's summary; None if unusable."""
    from mcap.reader import SeekingReader

    try:
        with path.open("rb") as stream:
            stream.seek(-len(MAGIC), io.SEEK_END)
            if stream.read() != MAGIC or not _summary_without_chunks(stream):
                return None
            stream.seek(0)
            summary = SeekingReader(stream).get_summary()
    except Exception:  # any failure: the caller scans the records instead
        return None
    if summary is None or summary.statistics is None or not summary.chunk_indexes:
        return None
    channels = {}
    for cid, channel in summary.channels.items():
        schema = summary.schemas.get(channel.schema_id)
        channels[cid] = _channel(channel, schema)
    return channels, dict(summary.statistics.channel_message_counts)


def _summary_without_chunks(stream: Any) -> bool:
    """Whether the summary section named by the footer holds no Chunk record: the library
    would decompress one without bound, and chunks do not belong there."""
    size = stream.seek(0, io.SEEK_END)
    footer_at = size - len(MAGIC) - 29  # Footer: opcode, length, two offsets, a CRC
    if footer_at < len(MAGIC):
        return False
    stream.seek(footer_at)
    opcode, _, summary_start = struct.unpack("<BQQ", stream.read(17))
    if opcode != _OP_FOOTER or summary_start > footer_at:
        return False
    position = summary_start or footer_at
    while position < footer_at:
        stream.seek(position)
        head = stream.read(9)
        if len(head) < 9:
            return False
        opcode, length = _S_BQ.unpack(head)
        if opcode == _OP_CHUNK:
            return False
        position += 9 + length
    return True


def _channel(channel: Any, schema: Any) -> McapChannel:
    if schema is None:
        msgtype, definition = "", ("msg", "")
    else:
        msgtype = ros2_name(schema.name) if "/" in schema.name else schema.name
        fmt = _SCHEMA_FORMATS.get(schema.encoding, "msg")
        definition = (fmt, schema.data.decode(errors="replace")
                      if schema.encoding in _SCHEMA_FORMATS else "")
    return McapChannel(channel.topic, msgtype, channel.message_encoding, definition)


def records(path: Path, channels: dict[int, McapChannel], state: ScanState,
            skipped: list[tuple[int, str]] | None = None
            ) -> Iterator[tuple[int, int, bytes | memoryview]]:
    """(channel id, log time [ns], data) of every message of an MCAP file, in file order
    (``record_batches``, one at a time)."""
    for _, _, batch in record_batches(path, channels, state, skipped):
        yield from batch


def record_batches(path: Path, channels: dict[int, McapChannel], state: ScanState,
                   skipped: list[tuple[int, str]] | None = None, grouped: bool = False
                   ) -> Iterator[tuple[int, ChannelGroups, Any]]:
    """(messages, {}, [(channel id, log time [ns], data)]) of every message of an MCAP file,
    in file order, a chunk's messages (or one lone Message record) at a time.

    ``grouped``: a chunk whose channels are all known and whose topics are each on one
    channel is yielded as (messages, {channel id: (log times, data)}, None) instead, each
    channel's messages in file order (``chunk_groups``: no per-message tuple); any other
    chunk as above.

    Fills ``channels`` as Channel records appear and ``state`` as it reads; raises
    ``Damage`` at the first record that is cut short or fails its CRC. Stops at DataEnd /
    Footer. Message data of a chunk are views into its decompressed records. ``skipped``
    (salvage): a chunk whose record is whole but whose content cannot be read, or whose
    messages name an unknown channel, is noted there as (byte, why) and passed over.
    """
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Chunk, Message, Schema

    schemas: dict[int, Any] = {}
    size = path.stat().st_size

    def damage(reason: str) -> Damage:
        return Damage(Truncation(path, reason, state.messages, state.first_ns, state.last_ns,
                                 state.offset, size))

    def on_channel(record: Any) -> None:
        channels[record.id] = _channel(record, schemas.get(record.schema_id))

    with path.open("rb") as stream:
        if stream.read(len(MAGIC)) != MAGIC:
            raise damage("bad MCAP magic")
        state.offset = len(MAGIC)
        while True:
            head = stream.read(9)
            if len(head) < 9:
                raise damage("the file ends before its footer" if not head
                             else f"the file ends inside a record header at byte "
                                  f"{state.offset} (9 bytes expected, {len(head)} present)")
            opcode, length = _S_BQ.unpack(head)
            name = _RECORD_NAMES.get(opcode, f"opcode 0x{opcode:02x}")
            left = size - state.offset - 9
            if length > left:
                raise damage(f"the {name} record at byte {state.offset} claims {length} bytes "
                             f"but the file holds only {left} more: it is cut short")
            body = stream.read(length)
            if len(body) < length:
                raise damage(f"the {name} record at byte {state.offset} is cut short "
                             f"({len(body)} of {length} bytes)")
            if opcode in (_OP_DATA_END, _OP_FOOTER):
                state.offset += 9 + length
                return
            if opcode == _OP_CHUNK:
                where = f"the chunk at byte {state.offset}"
                try:
                    chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
                except Exception as err:  # the mcap library's parsing errors
                    raise damage(f"{where} cannot be parsed: {type(err).__name__}: {err}"
                                 ) from err
                check_chunk_size(f"{path}: {where}", chunk.compression or "none",
                                 len(chunk.data), chunk.uncompressed_size)
                try:
                    content = chunk_content(chunk)
                    if grouped:
                        count, first, last, by_channel = chunk_groups(content, schemas,
                                                                      on_channel)
                        if _distinct_topics(by_channel, channels):
                            state.offset += 9 + length
                            if count and first is not None and last is not None:
                                state.count(count, first, last)
                                yield count, by_channel, None
                            continue
                    batch = chunk_messages(content, schemas, on_channel)
                except Exception as err:  # DataError, or the mcap library's parsing errors
                    detail = str(err) if isinstance(err, DataError) else error_text(err)
                    why = f"{where} cannot be read: {detail}"
                    if skipped is None:
                        raise damage(why) from err
                    skipped.append((state.offset, why))
                    state.offset += 9 + length
                    continue
                unknown = {cid for cid, _, _ in batch if cid not in channels}
                if unknown and skipped is not None:
                    skipped.append((state.offset, f"{where} has messages of unknown channels "
                                    f"{sorted(unknown)}: they are skipped"))
                    batch = [m for m in batch if m[0] not in unknown]
                state.offset += 9 + length
                bad = None
                if unknown and skipped is None:  # the messages before the first unknown one
                    good = next(i for i, m in enumerate(batch) if m[0] not in channels)
                    batch, bad = batch[:good], batch[good][0]
                if batch:
                    state.count(len(batch), batch[0][1], batch[-1][1])
                    yield len(batch), {}, batch
                if bad is not None:
                    raise damage(f"a message refers to unknown channel {bad}")
                continue
            reader = ReadDataStream(io.BytesIO(body))
            try:
                if opcode == _OP_SCHEMA:
                    schema = Schema.read(reader)
                    schemas[schema.id] = schema
                elif opcode == _OP_CHANNEL:
                    on_channel(Channel.read(reader))
                elif opcode == _OP_MESSAGE:
                    message = Message.read(reader, length)
                    if message.channel_id not in channels:
                        raise damage(f"a message refers to unknown channel {message.channel_id}")
                    state.offset += 9 + length
                    state.count(1, message.log_time, message.log_time)
                    yield 1, {}, [(message.channel_id, message.log_time, message.data)]
                    continue
            except (struct.error, UnicodeDecodeError, ValueError) as err:
                raise damage(f"a record cannot be parsed: {err}") from err
            state.offset += 9 + length


def chunk_content(chunk: Any) -> memoryview:
    """A chunk's records, decompressed to its declared size at most and CRC-checked.

    DataError when the declared size is refused (``check_chunk_size``) or the records are
    not intact.
    """
    import zlib

    compression = chunk.compression or "none"
    check_chunk_size("a chunk", compression, len(chunk.data), chunk.uncompressed_size)
    data = decompress_chunk(compression, chunk.data, chunk.uncompressed_size)
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise DataError("chunk CRC mismatch")
    return memoryview(data)


def chunk_messages(content: memoryview, schemas: dict[int, Any],
                   on_channel: Callable[[Any], None]) -> list[tuple[int, int, memoryview]]:
    """(channel id, log time [ns], data) of a chunk's Message records (Schema and Channel
    records registered on the way). Message data are views into ``content``."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Schema

    out: list[tuple[int, int, memoryview]] = []
    pos, end = 0, len(content)
    unpack_head, unpack_message = _S_BQ.unpack_from, _S_MESSAGE_HEAD.unpack_from
    append = out.append
    while pos < end:
        if content[pos] == _OP_MESSAGE and pos + 31 <= end:  # opcode, length, the fields
            _, length, channel_id, _, log_time = unpack_message(content, pos)
            body = pos + 9
            pos = body + length
            if pos > end:
                raise DataError("a record runs past the end of its chunk")
            append((channel_id, log_time, content[body + 22:pos]))
            continue
        opcode, length = unpack_head(content, pos)
        body = pos + 9
        pos = body + length
        if pos > end:
            raise DataError("a record runs past the end of its chunk")
        if opcode == _OP_MESSAGE:
            channel_id, _, log_time, _ = _S_MESSAGE.unpack_from(content, body)
            out.append((channel_id, log_time, content[body + 22:pos]))
        elif opcode == _OP_SCHEMA:
            schema = Schema.read(ReadDataStream(io.BytesIO(content[body:pos])))
            schemas[schema.id] = schema
        elif opcode == _OP_CHANNEL:
            on_channel(Channel.read(ReadDataStream(io.BytesIO(content[body:pos]))))
    return out


def chunk_groups(content: memoryview, schemas: dict[int, Any],
                 on_channel: Callable[[Any], None]
                 ) -> tuple[int, int | None, int | None, ChannelGroups]:
    """A chunk's Message records as ``chunk_messages`` reads them, grouped by channel:
    (messages, the first and last log times [ns] in file order, {channel id: (log times,
    data)})."""
    groups: ChannelGroups = {}
    count, first, last = 0, None, None
    pos, end = 0, len(content)
    unpack_message = _S_MESSAGE_HEAD.unpack_from
    while pos < end:
        if content[pos] == _OP_MESSAGE and pos + 31 <= end:  # opcode, length, the fields
            _, length, channel_id, _, last = unpack_message(content, pos)
            body = pos + 9
            pos = body + length
            if pos > end:
                raise DataError("a record runs past the end of its chunk")
            group = groups.get(channel_id)
            if group is None:
                group = groups[channel_id] = ([], [])
            group[0].append(last)
            group[1].append(content[body + 22:pos])
            count += 1
            if first is None:
                first = last
            continue
        start = pos
        opcode, length = _S_BQ.unpack_from(content, pos)
        pos += 9 + length
        if opcode in (_OP_MESSAGE, _OP_SCHEMA, _OP_CHANNEL):  # the general reading
            batch = chunk_messages(content[start:], schemas, on_channel)
            for channel_id, log_time, data in batch:
                group = groups.get(channel_id)
                if group is None:
                    group = groups[channel_id] = ([], [])
                group[0].append(log_time)
                group[1].append(data)
            if batch:
                count += len(batch)
                first = batch[0][1] if first is None else first
                last = batch[-1][1]
            return count, first, last, groups
        if pos > end:
            raise DataError("a record runs past the end of its chunk")
    return count, first, last, groups


def _distinct_topics(by_channel: ChannelGroups, channels: dict[int, McapChannel]) -> bool:
    """Whether every channel of ``by_channel`` is known and on a topic of its own there."""
    topics = set()
    for channel_id in by_channel:
        channel = channels.get(channel_id)
        if channel is None or channel.topic in topics:
            return False
        topics.add(channel.topic)
    return True


# --------------------------------------------------------------------------- writing
MARK_NAME = "virtualskin"
"""Name of the metadata record that marks an MCAP file virtualskin wrote (docs/simulate.md)."""


_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
"""A Message record's opcode, length, channel id, sequence, log time and publish time."""
_MESSAGE_OPCODE = 0x05
_MESSAGE_FIXED = 22
"""[bytes] Length of a Message record's fields before its data."""


@functools.cache
def _message_index_class() -> type:
    """The library's ``MessageIndex`` record with ``write`` packing its entries in one
    ``struct`` call (the library writes each time and offset with a call of its own): the
    same bytes."""
    from mcap.opcode import Opcode
    from mcap.records import MessageIndex

    class _MessageIndex(MessageIndex):  # type: ignore[misc]
        def write(self, stream: Any) -> None:
            records = self.records
            stream.start_record(Opcode.MESSAGE_INDEX)
            stream.write2(self.channel_id)
            stream.write4(len(records) * 16)
            stream.write(struct.pack(f"<{2 * len(records)}Q",
                                     *itertools.chain.from_iterable(records)))
            stream.finish_record()

    return _MessageIndex


class _ChunkAppender:
    """``mcap.writer.Writer.add_message`` of a chunked writer with the record packed by one
    ``struct`` call: the same state updates (statistics, the chunk's times and message
    index, the chunk flush at ``chunk_size``) and the same bytes, at about a third of the
    library's cost per message. Built on the library's private state; ``attach`` returns
    None where that is not as expected (another ``mcap`` version), and the sink then calls
    the library."""

    def __init__(self, writer: Any) -> None:
        self._stats = writer._Writer__statistics
        self._builder = writer._Writer__chunk_builder
        self._chunk_size = int(writer._Writer__chunk_size)
        self._finalize = writer._Writer__finalize_chunk
        self._index = _message_index_class()
        for name in ("message_count", "message_start_time", "message_end_time",
                     "channel_message_counts"):
            getattr(self._stats, name)
        for name in ("num_messages", "message_start_time", "message_end_time",
                     "message_indices", "record_writer"):
            getattr(self._builder, name)
        if not isinstance(self._builder.record_writer._buffer, io.BytesIO):
            raise AttributeError("_buffer")

    @classmethod
    def attach(cls, writer: Any) -> _ChunkAppender | None:
        """The appender of ``writer`` (started, chunked), or None."""
        try:
            appender = cls(writer)
        except AttributeError:
            return None
        return appender if appender._builder is not None else None

    def add(self, channel_id: int, log_time: int, data: bytes) -> None:
        """``add_message(channel_id, log_time, data, publish_time=log_time, sequence=0)``."""
        stats, builder = self._stats, self._builder
        if stats.message_count == 0:
            stats.message_start_time = log_time
        elif log_time < stats.message_start_time:
            stats.message_start_time = log_time
        if log_time > stats.message_end_time:
            stats.message_end_time = log_time
        stats.channel_message_counts[channel_id] += 1
        stats.message_count += 1
        if builder.num_messages == 0:
            builder.message_start_time = log_time
        elif log_time < builder.message_start_time:
            builder.message_start_time = log_time
        if log_time > builder.message_end_time:
            builder.message_end_time = log_time
        index = builder.message_indices.get(channel_id)
        if index is None:
            index = builder.message_indices[channel_id] = self._index(
                channel_id=channel_id, records=[])
        buffer = builder.record_writer._buffer
        offset = buffer.tell()
        index.records.append((log_time, offset))
        builder.num_messages += 1
        buffer.write(_MESSAGE_HEAD.pack(_MESSAGE_OPCODE, _MESSAGE_FIXED + len(data),
                                        channel_id, 0, log_time, log_time))
        buffer.write(data)
        if offset + 31 + len(data) > self._chunk_size:
            self._finalize()

    def add_many(self, log_time: int, records: Sequence[tuple[int, bytes]]) -> None:
        """``add`` of each ``(channel_id, data)`` of ``records`` in order, all at
        ``log_time``: the same state and bytes, the records of a chunk written at once."""
        stats, builder = self._stats, self._builder
        if stats.message_count == 0 or log_time < stats.message_start_time:
            stats.message_start_time = log_time
        if log_time > stats.message_end_time:
            stats.message_end_time = log_time
        stats.message_count += len(records)
        counts, pack, index_of = stats.channel_message_counts, _MESSAGE_HEAD.pack, self._index
        chunk_size = self._chunk_size
        parts: list[bytes] = []
        buffer: Any = None
        indices: Any = None
        offset = 0
        for channel_id, data in records:
            if buffer is None:  # a chunk's first record of this call
                if builder.num_messages == 0 or log_time < builder.message_start_time:
                    builder.message_start_time = log_time
                if log_time > builder.message_end_time:
                    builder.message_end_time = log_time
                buffer = builder.record_writer._buffer
                offset, indices = buffer.tell(), builder.message_indices
            counts[channel_id] += 1
            index = indices.get(channel_id)
            if index is None:
                index = indices[channel_id] = index_of(channel_id=channel_id, records=[])
            index.records.append((log_time, offset))
            builder.num_messages += 1
            parts.append(pack(_MESSAGE_OPCODE, _MESSAGE_FIXED + len(data), channel_id, 0,
                              log_time, log_time))
            parts.append(data)
            offset += 31 + len(data)
            if offset > chunk_size:
                buffer.write(b"".join(parts))
                parts.clear()
                buffer = None
                self._finalize()
        if parts:
            buffer.write(b"".join(parts))


class McapSink:
    """An MCAP file written with the ``mcap`` library (``ros2`` or ``ros1`` profile); its
    messages appended by ``_ChunkAppender`` (the library's bytes, less overhead)."""

    def __init__(self, target: Path, options: WriteOptions) -> None:
        from mcap.writer import CompressionType, Writer

        choices = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                   "none": CompressionType.NONE}
        name = options.compression or COMPRESSIONS[0]
        if name not in choices:
            raise DataError(f"unknown MCAP compression '{name}'; choices: "
                            + ", ".join(choices))
        self.encoding = options.encoding
        self._schema_ids: dict[str, int] = {}
        self._stream = target.open("wb")
        self._writer = Writer(self._stream, compression=choices[name])
        self._writer.start(profile="ros2" if self.encoding == "cdr" else "ros1",
                           library=LIBRARY)
        self._appender = _ChunkAppender.attach(self._writer)

    def add_topic(self, topic: str, msgtype: str, definition: str, digest: str) -> int:
        """Register the type's schema (once) and the topic's channel; returns the channel id."""
        cdr = self.encoding == "cdr"
        schema_id = self._schema_ids.get(msgtype)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                name=msgtype if cdr else ros1_name(msgtype),
                encoding="ros2msg" if cdr else "ros1msg", data=definition.encode())
            self._schema_ids[msgtype] = schema_id
        return int(self._writer.register_channel(
            topic=topic, message_encoding=self.encoding, schema_id=schema_id,
            metadata={} if cdr else {"md5sum": digest}))

    def write(self, handle: int, stamp_ns: int, data: bytes) -> None:
        """Append one message; its publish time is its log time."""
        if self._appender is not None:
            self._appender.add(handle, stamp_ns, data)
        else:
            self._writer.add_message(handle, stamp_ns, data, stamp_ns)

    def write_many(self, stamp_ns: int, records: Sequence[tuple[int, bytes]]) -> None:
        """Append ``(handle, data)`` messages in order, all at log time ``stamp_ns``."""
        if self._appender is not None:
            self._appender.add_many(stamp_ns, records)
            return
        for handle, data in records:
            self._writer.add_message(handle, stamp_ns, data, stamp_ns)

    def mark(self, info: dict[str, str]) -> None:
        """Record that virtualskin wrote this file: a metadata record ``MARK_NAME``."""
        self._writer.add_metadata(MARK_NAME, info)

    @staticmethod
    def marked(path: Path) -> bool:
        """Whether the MCAP file at ``path`` carries the mark; reads its summary only."""
        from mcap.reader import SeekingReader

        with path.open("rb") as stream:
            summary = SeekingReader(stream).get_summary()
        return summary is not None and any(index.name == MARK_NAME
                                           for index in summary.metadata_indexes)

    def finish(self) -> None:
        """Write the summary and footer, close the file."""
        self._writer.finish()
        self._stream.close()

    def abort(self) -> None:
        """Close the file as it is."""
        try:
            self._stream.close()
        except OSError:
            pass


def open_mcap(path: Path, salvage: bool) -> McapSource:
    """An MCAP file opened for reading (``salvage``: read the readable part of a damaged one)."""
    return McapSource([path], salvage)


BACKEND = LogBackend("mcap", open_mcap, McapSink, None)
"""MCAP files: either wire encoding, chunks compressed with zstd (default), lz4 or none."""
