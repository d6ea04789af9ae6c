"""The ROS 1 bag backend: indexed bags read through their index, others scanned record by record.

A bag whose index rosbags can parse is read in log-time order, its chunks read and
decompressed here (declared size checked, decompression bounded); one whose index is
missing or cut off (a recording that crashed) is read in file order by a sequential
scanner. Damage is ``TruncatedLogError``, or with salvage the damaged chunk is skipped and
reading goes on (chunks are independent). Bags are written through rosbags' writer.
"""

from __future__ import annotations

import io
import itertools
import struct
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from virtualskin.data.logs.base import (
    GROUP_MESSAGES,
    LogBackend,
    MessageSource,
    RawMessage,
    RefusedChunkError,
    RosbagsSink,
    ScanState,
    TopicInfo,
    TruncatedLogError,
    Truncation,
    WriteOptions,
    check_chunk_size,
    decompress_chunk,
    ros2_name,
)
from virtualskin.errors import DataError
from virtualskin.models.conventions import BoolArray, IntArray

MAGIC = b"#ROSBAG V2.0\n"
"""The first line of a ROS 1 bag of the one version read (2.0)."""

COMPRESSIONS: tuple[str, ...] = ("none", "lz4", "bz2")
"""Chunk compressions the writer offers (the first is its default)."""

_OP_MSGDATA, _OP_BAGHEADER, _OP_CHUNK, _OP_CONNECTION = 2, 3, 5, 7
_S_U32 = struct.Struct("<I")
_S_TIME = struct.Struct("<II")


# --------------------------------------------------------------------------- reading
def open_bag(path: Path, salvage: bool) -> MessageSource:
    """A ROS 1 bag opened for reading: through its index, or scanned when it has none usable."""
    from rosbags.rosbag1 import Reader

    reader = Reader(path)
    try:
        reader.open()
    except Exception:  # ReaderError, struct.error, ...: no usable index, scan the records
        return BagScanSource(path, salvage)
    return BagIndexedSource(reader, path, salvage)


def _fields(buf: bytes) -> dict[str, bytes]:
    """The ``name=value`` fields of a record header; DataError when one is malformed."""
    fields: dict[str, bytes] = {}
    pos = 0
    end = len(buf)
    while pos < end:
        if pos + 4 > end:
            raise DataError("a header field length is cut short")
        (n,) = _S_U32.unpack_from(buf, pos)
        pos += 4
        key, sep, value = buf[pos:pos + n].partition(b"=")
        if not sep or pos + n > end:
            raise DataError("bad header field")
        try:
            fields[key.decode()] = value
        except UnicodeDecodeError as err:
            raise DataError(f"a header field name is not text: {err}") from err
        pos += n
    return fields


def _record_head(stream: Any, size: int | None = None) -> tuple[dict[str, bytes], int] | None:
    """(header fields, data length) of the record at the stream's position, its data not yet
    read; None at the end. DataError when the header is cut short or malformed, or (``size``:
    the bytes available from the record's start) when its data would run past the end."""
    raw = stream.read(4)
    if not raw:
        return None
    if len(raw) < 4:
        raise DataError("the file ends inside a record header length")
    (hlen,) = _S_U32.unpack(raw)
    if size is not None and 8 + hlen > size:
        raise DataError(f"a record header claims {hlen} bytes, more than the {size - 4} left")
    header = stream.read(hlen)
    raw = stream.read(4)
    if len(header) < hlen or len(raw) < 4:
        raise DataError("a record header is cut short")
    (dlen,) = _S_U32.unpack(raw)
    if size is not None and 8 + hlen + dlen > size:
        raise DataError(f"a record claims {dlen} bytes of data, {size - 8 - hlen} are left: "
                        "it is cut short")
    return _fields(header), dlen


def _read_record(stream: Any) -> tuple[dict[str, bytes], bytes] | None:
    """(header fields, data) of the next record, None at the end; DataError when cut short."""
    head = _record_head(stream)
    if head is None:
        return None
    fields, dlen = head
    data = stream.read(dlen)
    if len(data) < dlen:
        raise DataError("a record is cut short")
    return fields, data


def _chunk_content(fields: dict[str, bytes], data: bytes, where: str) -> bytes:
    """A chunk's records decompressed to its declared ``size``. A declared size above the
    ceiling is refused (DataError, from ``check_chunk_size``) before any decompressor runs;
    damage raises ``_BadChunk``."""
    compression = fields.get("compression", b"none").decode(errors="replace")
    if "size" in fields and len(fields["size"]) == 4:
        (declared,) = _S_U32.unpack(fields["size"])
    elif compression == "none":
        declared = len(data)
    else:
        raise _BadChunk("its header has no size field")
    check_chunk_size(where, compression, len(data), declared)
    try:
        return decompress_chunk(compression, data, declared)
    except DataError as err:
        raise _BadChunk(str(err)) from err


class _BadChunk(Exception):
    """A chunk that cannot be read (its reason is the message)."""


ChunkRecord = tuple[int, int, bytes]
"""(connection id, log time [ns], data) of one message record of a chunk."""


class ChunkRecords(NamedTuple):
    """The message records of one chunk: ``by_offset`` (byte in the chunk -> record; a
    connection record's offset maps to the message after it, as an index may point at
    either), ``order`` (the messages' offsets in file order), ``damage`` (why the records
    stop early; None when all are intact)."""

    by_offset: dict[int, ChunkRecord]
    order: list[int]
    damage: str | None


_Template = tuple[int, int, int, bytes, int, int, bytes, int, int, bytes, int, int]
"""A message record header's shape: its length; its three constant parts (start, end,
bytes) around the two values; where its ``conn`` and ``time`` values lie (bytes from the
header's start)."""


def _template(header: bytes) -> _Template | None:
    """The shape of a message record header of fields op (2), conn (4 bytes) and time (8
    bytes) in any order, or None for any other header."""
    values: dict[bytes, tuple[int, int]] = {}
    pos, end = 0, len(header)
    while pos + 4 <= end:
        (n,) = _S_U32.unpack_from(header, pos)
        name, sep, _ = header[pos + 4:pos + 4 + n].partition(b"=")
        if not sep or pos + 4 + n > end or name in values:
            return None
        values[name] = (pos + 5 + len(name), pos + 4 + n)
        pos += 4 + n
    sizes = {b"op": 1, b"conn": 4, b"time": 8}
    if pos != end or set(values) != set(sizes) or any(
            b - a != sizes[k] for k, (a, b) in values.items()):
        return None
    if header[values[b"op"][0]:values[b"op"][1]] != bytes([_OP_MSGDATA]):
        return None
    cuts = sorted((values[b"conn"], values[b"time"]))
    (a1, b1), (a2, b2) = cuts
    return (end, 0, a1, header[:a1], b1, a2, header[b1:a2], b2, end, header[b2:],
            values[b"conn"][0], values[b"time"][0])


def _split_chunk(content: bytes, on_connection: Callable[[dict[str, bytes], bytes], None]
                 ) -> ChunkRecords:
    """The message records of a chunk's ``content`` (connections registered on the way).

    Message records whose header has the shape of the chunk's first one (``_template``) are
    read straight from the bytes; every other record, and any that does not fit whole, is
    parsed field by field."""
    out: dict[int, ChunkRecord] = {}
    order: list[int] = []
    pending: list[int] = []
    inner = io.BytesIO(content)
    template: _Template | None = None
    end = len(content)
    unpack_u32, unpack_time = _S_U32.unpack_from, _S_TIME.unpack_from
    offset = 0
    while True:
        if template is not None and offset + 4 <= end:
            hlen, s0, e0, p0, s1, e1, p1, s2, e2, p2, conn_at, time_at = template
            h = offset + 4
            if (unpack_u32(content, offset)[0] == hlen and h + hlen + 4 <= end
                    and content[h + s0:h + e0] == p0 and content[h + s1:h + e1] == p1
                    and content[h + s2:h + e2] == p2):
                (dlen,) = unpack_u32(content, h + hlen)
                start = h + hlen + 4
                if start + dlen <= end:
                    (conn,) = unpack_u32(content, h + conn_at)
                    sec, nsec = unpack_time(content, h + time_at)
                    message = (conn, sec * 1_000_000_000 + nsec, content[start:start + dlen])
                    if pending:
                        for at in pending:
                            out[at] = message
                        pending.clear()
                    out[offset] = message
                    order.append(offset)
                    offset = start + dlen
                    continue
        inner.seek(offset)
        try:
            record = _read_record(inner)
            if record is None:
                return ChunkRecords(out, order, None)
            fields, data = record
            op = fields.get("op", b"\0")[0]
            if op == _OP_CONNECTION:
                on_connection(fields, data)
                pending.append(offset)
            elif op == _OP_MSGDATA:
                (conn,) = _S_U32.unpack(fields["conn"])
                sec, nsec = _S_TIME.unpack(fields["time"])
                message = (conn, sec * 1_000_000_000 + nsec, data)
                for at in (*pending, offset):
                    out[at] = message
                order.append(offset)
                pending.clear()
                if template is None:
                    (hlen,) = _S_U32.unpack_from(content, offset)
                    template = _template(content[offset + 4:offset + 4 + hlen])
            offset = inner.tell()
        except (DataError, KeyError, struct.error, UnicodeDecodeError) as err:
            return ChunkRecords(out, order, f"its record at byte {offset} of {len(content)} "
                                            f"is damaged: {err}")


def _connection_info(fields: dict[str, bytes], data: bytes) -> tuple[int, tuple[str, str, str]]:
    """(id, (topic, ROS 2 type name, definition)) of a connection record."""
    (conn,) = _S_U32.unpack(fields["conn"])
    info = _fields(data)
    return conn, (fields["topic"].decode(), ros2_name(info["type"].decode()),
                  info.get("message_definition", b"").decode())


def _damage_summary(path: Path, damaged: list[tuple[int, str]], lost: int | None,
                    state: ScanState, size: int) -> Truncation:
    """The Truncation of a salvage pass that skipped ``damaged`` (byte, why) places."""
    offset, why = damaged[0]
    if len(damaged) == 1 and lost is None:
        reason = why
    else:
        places = "; ".join(reason for _, reason in damaged)
        reason = (f"{len(damaged)} damaged place(s) skipped"
                  + (f", {lost} indexed messages lost" if lost is not None else "")
                  + f" ({places})")
    return Truncation(path, reason, state.messages, state.first_ns, state.last_ns, offset,
                      size)


class BagIndexedSource:
    """A ROS 1 bag whose index rosbags can read: messages in log-time order.

    rosbags parses the index (connections, counts, where each message lies); the chunks are
    read here, their declared size checked and their decompression bounded. A damaged chunk
    is ``TruncatedLogError``, or with salvage skipped: the other chunks are independent.
    """

    def __init__(self, reader: Any, path: Path, salvage: bool) -> None:
        self.reader = reader
        self.path = path
        self.salvage = salvage
        self.size = path.stat().st_size
        self.truncation: Truncation | None = None
        self.warnings: list[str] = []
        self.topics: dict[str, TopicInfo] = {}
        self._total = max(1, int(reader.message_count))
        self._done = 0
        self._names = {c.id: (c.topic, ros2_name(c.msgtype)) for c in reader.connections}
        for topic, info in reader.topics.items():
            self.topics[topic] = TopicInfo(topic, info.msgtype or "", "ros1", info.msgcount,
                                           ("msg", info.msgdef.data))

    def progress(self) -> float:
        """Fraction of the indexed messages read so far."""
        return min(1.0, self._done / self._total)

    def _chunk(self, stream: Any, pos: int) -> ChunkRecords:
        """The message records of the chunk at byte ``pos``."""
        stream.seek(pos)
        try:
            head = _record_head(stream, self.size - pos)
            if head is None:
                return ChunkRecords({}, [], "the index points past the end of the file")
            fields, dlen = head
            if fields.get("op", b"\0")[:1] != bytes([_OP_CHUNK]):
                return ChunkRecords({}, [], "the index points at a record that is not a chunk")
            data = stream.read(dlen)
            content = _chunk_content(fields, data, f"{self.path}: the chunk at byte {pos}")
        except RefusedChunkError:
            raise  # a decompression bomb is refused, not salvaged
        except (DataError, _BadChunk) as err:
            return ChunkRecords({}, [], str(err))
        return _split_chunk(content, lambda fields, data: None)

    def messages(self, wanted: set[str] | None) -> Iterator[RawMessage]:
        """Raw messages of the ``wanted`` topics (all when None) in log-time order."""
        names = self._names
        for conn, log_time, data in self._records(wanted):
            topic, msgtype = names[conn]
            yield RawMessage(topic, msgtype, log_time, data, "ros1")

    def message_groups(self, wanted: set[str] | None
                       ) -> Iterator[tuple[int, dict[str, list[Any]]]]:
        """The messages of ``messages`` in groups of ``GROUP_MESSAGES``
        (``LogReader.message_groups``), without a ``RawMessage`` each: the groups of
        ``message_groups_reference``, built a run of messages at a time (``_spans``)."""
        names = self._names
        groups: dict[str, list[Any]] = {}
        count = 0
        for conns, times, data in self._spans(wanted):
            start, m = 0, len(times)
            while start < m:
                stop = min(m, start + GROUP_MESSAGES - count)
                _extend_groups(groups, names, conns[start:stop], times[start:stop],
                               data[start:stop])
                count += stop - start
                start = stop
                if count == GROUP_MESSAGES:
                    yield count, groups
                    groups, count = {}, 0
        if count:
            yield count, groups

    def message_groups_reference(self, wanted: set[str] | None
                                 ) -> Iterator[tuple[int, dict[str, list[Any]]]]:
        """``message_groups`` one message at a time from ``_records`` (the reference)."""
        names = self._names
        groups: dict[str, list[Any]] = {}
        heads: dict[int, list[Any]] = {}  # connection id -> its topic's group
        count = 0
        for conn, log_time, data in self._records(wanted):
            group = heads.get(conn)
            if group is None:
                topic, msgtype = names[conn]
                group = groups.get(topic)
                if group is None:
                    group = groups[topic] = [msgtype, "ros1", [], []]
                heads[conn] = group
            group[2].append(log_time)
            group[3].append(data)
            count += 1
            if count == GROUP_MESSAGES:
                yield count, groups
                groups, heads, count = {}, {}, 0
        if count:
            yield count, groups

    def _lost_entry(self, damaged: dict[int, str], chunk_pos: int, offset: int,
                    state: ScanState) -> None:
        """An index entry at ``offset`` of the chunk at ``chunk_pos`` finds no message: noted
        in ``damaged`` (the chunk's first reason kept); without salvage, the scan stops."""
        damaged.setdefault(chunk_pos, f"no message at byte {offset} of the chunk where the "
                                      "index points")
        if not self.salvage:
            raise TruncatedLogError(Truncation(
                self.path, f"the chunk at byte {chunk_pos}: {damaged[chunk_pos]}",
                state.messages, state.first_ns, state.last_ns, chunk_pos, self.size))

    def _records(self, wanted: set[str] | None) -> Iterator[ChunkRecord]:
        """(connection id, log time [ns], data) of the ``wanted`` topics' messages in
        log-time order (damage checked and summarised as ``messages`` says)."""
        connections = [c for c in self.reader.connections
                       if wanted is None or c.topic in wanted]
        self._done = 0
        state = ScanState()
        damaged: dict[int, str] = {}
        lost = 0
        current = ChunkRecords({}, [], None)
        current_pos = -1
        names, by_offset = self._names, current.by_offset
        with self.path.open("rb") as stream:
            for entry in _time_order([self.reader.indexes[c.id] for c in connections]):
                self._done += 1
                if entry.chunk_pos != current_pos:
                    current_pos = entry.chunk_pos
                    current = self._chunk(stream, current_pos)
                    by_offset = current.by_offset
                    if current.damage is not None:
                        damaged[current_pos] = current.damage
                record = by_offset.get(entry.offset)
                if record is None or record[1] != entry.time or record[0] not in names:
                    self._lost_entry(damaged, current_pos, entry.offset, state)
                    lost += 1
                    continue
                state.count(1, record[1], record[1])
                yield record
        if damaged:
            places = [(pos, f"the chunk at byte {pos}: {why}")
                      for pos, why in sorted(damaged.items())]
            self.truncation = _damage_summary(self.path, places, lost, state, self.size)

    def _spans(self, wanted: set[str] | None
               ) -> Iterator[tuple[IntArray, IntArray, list[bytes]]]:
        """The records of ``_records`` (same order, damage handled alike) in runs: per run of
        index entries in one chunk, (connection ids (m,), log times [ns] (m,), data).

        A chunk whose content is exactly its indexed message records, all of one header
        shape (``_tabled_chunk``), is read by whole-array arithmetic on its bytes; any other
        goes through ``_split_chunk``. A run whose every entry finds its record is one span;
        otherwise its entries are taken one at a time as ``_records`` takes them."""
        every = self.reader.connections
        indexes = [self.reader.indexes[c.id] for c in every]
        times, chunk_pos, offsets = _index_arrays(indexes)
        in_chunk = _chunk_offsets(chunk_pos, offsets)
        chosen = np.repeat([wanted is None or c.topic in wanted for c in every],
                           [len(index) for index in indexes])
        times, chunk_pos, offsets = times[chosen], chunk_pos[chosen], offsets[chosen]
        order = np.argsort(times, kind="stable")  # the order of ``_time_order``
        times, chunk_pos, offsets = times[order], chunk_pos[order], offsets[order]
        known = np.fromiter(self._names, np.int64, len(self._names))
        self._done = 0
        state = ScanState()
        damaged: dict[int, str] = {}
        lost = 0
        table: _ChunkTable | None = None
        current_pos = -1
        bounds = [0, *(np.flatnonzero(np.diff(chunk_pos)) + 1).tolist(), len(times)]
        with self.path.open("rb") as stream:
            for i, j in itertools.pairwise(bounds):
                if i == j:
                    continue
                if chunk_pos[i] != current_pos or table is None:
                    current_pos = int(chunk_pos[i])
                    table = self._table(stream, current_pos, in_chunk.get(current_pos))
                    if table.damage is not None:
                        damaged[current_pos] = table.damage
                at, found = table.find(offsets[i:j])
                conns, stamps = table.conn[at], table.time[at]
                ok = found & (stamps == times[i:j]) & np.isin(conns, known)
                if ok.all():
                    self._done += j - i
                    state.count(j - i, int(stamps[0]), int(stamps[-1]))
                    yield conns, stamps, table.data(at)
                    continue
                for k in range(j - i):  # one entry at a time, as ``_records``
                    self._done += 1
                    if not ok[k]:
                        self._lost_entry(damaged, current_pos, int(offsets[i + k]), state)
                        lost += 1
                        continue
                    state.count(1, int(stamps[k]), int(stamps[k]))
                    yield conns[k:k + 1], stamps[k:k + 1], table.data(at[k:k + 1])
        if damaged:
            places = [(pos, f"the chunk at byte {pos}: {why}")
                      for pos, why in sorted(damaged.items())]
            self.truncation = _damage_summary(self.path, places, lost, state, self.size)

    def _table(self, stream: Any, pos: int, indexed: IntArray | None) -> _ChunkTable:
        """The message records of the chunk at byte ``pos`` as a ``_ChunkTable``: read from
        the ``indexed`` offsets when they tile its content (``_tabled_chunk``), else by
        ``_split_chunk``."""
        stream.seek(pos)
        try:
            head = _record_head(stream, self.size - pos)
            if head is None:
                return _ChunkTable.of(ChunkRecords({}, [], "the index points past the end of "
                                                           "the file"))
            fields, dlen = head
            if fields.get("op", b"\0")[:1] != bytes([_OP_CHUNK]):
                return _ChunkTable.of(ChunkRecords({}, [], "the index points at a record "
                                                           "that is not a chunk"))
            data = stream.read(dlen)
            content = _chunk_content(fields, data, f"{self.path}: the chunk at byte {pos}")
        except RefusedChunkError:
            raise  # a decompression bomb is refused, not salvaged
        except (DataError, _BadChunk) as err:
            return _ChunkTable.of(ChunkRecords({}, [], str(err)))
        tabled = _tabled_chunk(content, indexed) if indexed is not None else None
        if tabled is not None:
            return tabled
        return _ChunkTable.of(_split_chunk(content, lambda fields, data: None))

    def close(self) -> None:
        """Close the rosbags reader."""
        self.reader.close()


def _index_arrays(indexes: list[list[Any]]) -> tuple[IntArray, IntArray, IntArray]:
    """The entries of rosbags' per-connection indexes (``IndexData``: time, chunk_pos,
    offset), concatenated in ``indexes`` order: times [ns], chunk positions, offsets."""
    count = sum(len(index) for index in indexes)
    flat = itertools.chain.from_iterable(itertools.chain.from_iterable(indexes))
    table = np.fromiter(flat, np.int64, 3 * count).reshape(count, 3)
    return table[:, 0], table[:, 1], table[:, 2]


def _chunk_offsets(chunk_pos: IntArray, offsets: IntArray) -> dict[int, IntArray]:
    """Per chunk (its byte in the file), the sorted distinct offsets of the index entries
    (``chunk_pos``, ``offsets``: every connection's) that point into it."""
    order = np.lexsort((offsets, chunk_pos))
    chunk_pos, offsets = chunk_pos[order], offsets[order]
    bounds = [0, *(np.flatnonzero(np.diff(chunk_pos)) + 1).tolist(), len(offsets)]
    return {int(chunk_pos[i]): np.unique(offsets[i:j])
            for i, j in itertools.pairwise(bounds) if i < j}


def _extend_groups(groups: dict[str, list[Any]], names: dict[int, tuple[str, str]],
                   conns: IntArray, times: IntArray, data: list[bytes]) -> None:
    """Append a run of records to ``groups`` (topic -> [type, "ros1", log times, data]) as
    ``message_groups_reference`` appends them one by one: each topic's messages in run
    order, a new topic's group made by its first message's connection."""
    unique, first, inverse = np.unique(conns, return_index=True, return_inverse=True)
    topic_of = [names[int(c)][0] for c in unique]
    seen: dict[str, list[int]] = {}
    for u in np.argsort(first, kind="stable").tolist():
        seen.setdefault(topic_of[u], []).append(u)
    for topic, members in seen.items():
        picked = (np.flatnonzero(inverse == members[0]) if len(members) == 1
                  else np.flatnonzero(np.isin(inverse, members)))
        group = groups.get(topic)
        if group is None:
            group = groups[topic] = [names[int(conns[picked[0]])][1], "ros1", [], []]
        group[2].extend(times[picked].tolist())
        group[3].extend([data[k] for k in picked.tolist()])


class _ChunkTable(NamedTuple):
    """A chunk's message records by offset: ``offset`` (sorted), ``conn``, ``time`` [ns];
    the records' data as ``content[start:end]`` or, from ``_split_chunk``, in ``records``;
    ``damage`` as ``ChunkRecords``."""

    offset: IntArray
    conn: IntArray
    time: IntArray
    start: IntArray
    end: IntArray
    content: bytes
    records: list[bytes] | None
    damage: str | None

    @staticmethod
    def of(chunk: ChunkRecords) -> _ChunkTable:
        """The table of ``_split_chunk``'s records (a connection record's offset included)."""
        at = sorted(chunk.by_offset)
        rows = [chunk.by_offset[k] for k in at]
        if not at:  # a one-row stand-in that matches no entry (``find``)
            none = np.full(1, -1, dtype=np.int64)
            return _ChunkTable(np.zeros(0, dtype=np.int64), none, none, none, none, b"", [b""],
                               chunk.damage)
        empty = np.zeros(len(at), dtype=np.int64)
        return _ChunkTable(np.array(at, dtype=np.int64),
                           np.array([r[0] for r in rows], dtype=np.int64),
                           np.array([r[1] for r in rows], dtype=np.int64),
                           empty, empty, b"", [r[2] for r in rows], chunk.damage)

    def find(self, offsets: IntArray) -> tuple[IntArray, BoolArray]:
        """The rows of ``offsets`` and whether each has one (where not: any row, or with
        none at all, a row of a one-row stand-in whose offset, conn and time are −1)."""
        if not len(self.offset):
            return np.zeros(len(offsets), dtype=np.intp), np.zeros(len(offsets), dtype=bool)
        at = np.minimum(np.searchsorted(self.offset, offsets), len(self.offset) - 1)
        return at, self.offset[at] == offsets

    def data(self, rows: IntArray) -> list[bytes]:
        """The data of ``rows``."""
        if self.records is not None:
            return [self.records[k] for k in rows.tolist()]
        content = self.content
        return [content[a:b] for a, b in zip(self.start[rows].tolist(),
                                             self.end[rows].tolist(), strict=True)]


def _u32(buf: NDArray[np.uint8], at: IntArray) -> IntArray:
    """The little-endian uint32 at each byte ``at`` of ``buf`` (every ``at + 4 ≤ len``)."""
    b = buf[at[:, None] + np.arange(4)].astype(np.int64)
    return b[:, 0] | (b[:, 1] << 8) | (b[:, 2] << 16) | (b[:, 3] << 24)


def _tabled_chunk(content: bytes, offsets: IntArray) -> _ChunkTable | None:
    """The chunk's records from the index's ``offsets`` (sorted, distinct) when they tile
    its ``content`` exactly (the first at byte 0, each ending where the next starts, the
    last at the end) and every header has the first one's ``_template`` shape: then the
    records are exactly those ``_split_chunk`` would find, with no damage. None otherwise
    (e.g. connection records between them, another header shape, a cut)."""
    size = len(content)
    if not len(offsets) or offsets[0] != 0 or offsets[-1] + 4 > size or size < 4:
        return None
    buf = np.frombuffer(content, dtype=np.uint8)
    (hlen,) = _S_U32.unpack_from(content, 0)
    template = _template(content[4:4 + hlen])
    if template is None:
        return None
    _, s0, e0, p0, s1, e1, p1, s2, e2, p2, conn_at, time_at = template
    if not np.all(_u32(buf, offsets) == hlen):
        return None
    heads = offsets + 4
    if heads[-1] + hlen + 4 > size:
        return None
    fixed = np.concatenate([np.arange(s0, e0), np.arange(s1, e1), np.arange(s2, e2)])
    if len(fixed) and not np.all(buf[heads[:, None] + fixed]
                                 == np.frombuffer(p0 + p1 + p2, dtype=np.uint8)):
        return None
    starts = heads + hlen + 4
    ends = starts + _u32(buf, heads + hlen)
    if ends[-1] != size or not np.array_equal(ends[:-1], offsets[1:]):
        return None
    conn = _u32(buf, heads + conn_at)
    time = _u32(buf, heads + time_at) * 1_000_000_000 + _u32(buf, heads + time_at + 4)
    return _ChunkTable(offsets, conn, time, starts, ends, content, None, None)


def _time_order(indexes: list[list[Any]]) -> Iterator[Any]:
    """The entries of per-connection indexes (each in time order) merged by time, ties in
    the order of ``indexes``: what ``heapq.merge`` gives, by one stable numpy sort."""
    import numpy as np

    entries = [entry for index in indexes for entry in index]
    times = np.fromiter((entry.time for entry in entries), np.int64, len(entries))
    for k in np.argsort(times, kind="stable").tolist():
        yield entries[k]


_CHUNK_OP = b"\x04\x00\x00\x00op=\x05"
"""The op field of a chunk record's header, as it lies in the file (to resynchronise)."""


_RESYNC_WINDOW = 4 * 2**20
"""Bytes read at a time while looking for the next chunk header after damage."""


def _next_chunk(stream: Any, start: int, size: int) -> int | None:
    """Byte of the first intact chunk record header after ``start``, None when none is left."""
    base = max(0, start - 260)  # a header starts at most 260 bytes before its op field
    while base < size:
        stream.seek(base)
        window = stream.read(_RESYNC_WINDOW + 260)
        at = start - base if base < start else 0
        while (hit := window.find(_CHUNK_OP, at)) >= 0:
            for begin in range(hit - 4, max(-1, hit - 260), -1):
                if base + begin < start:
                    break
                stream.seek(base + begin)
                try:
                    head = _record_head(stream, size - base - begin)
                except DataError:
                    continue
                if (head is not None and head[0].get("op") == b"\x05"
                        and stream.tell() - 4 > base + hit):
                    return base + begin
            at = hit + 1
        base += _RESYNC_WINDOW
    return None


class BagScanSource:
    """A ROS 1 bag read record by record, for bags whose index is missing or cut off.

    Zero bytes before the bag header's ``index_pos`` are padding. With salvage a damaged
    chunk is skipped: reading goes on at the next intact chunk header.
    """

    def __init__(self, path: Path, salvage: bool) -> None:
        self.path = path
        self.salvage = salvage
        self.size = path.stat().st_size
        self._offset = 0
        connections: dict[int, tuple[str, str, str]] = {}
        counts: dict[int, int] = {}
        self.truncation: Truncation | None = None
        self.warnings: list[str] = []
        for conn, _, _ in self._records(connections):
            counts[conn] = counts.get(conn, 0) + 1
        self.topics: dict[str, TopicInfo] = {}
        by_topic: dict[str, int] = {}
        for conn, (topic, msgtype, msgdef) in connections.items():
            by_topic[topic] = by_topic.get(topic, 0) + counts.get(conn, 0)
            self.topics[topic] = TopicInfo(topic, msgtype, "ros1", None, ("msg", msgdef))
        for topic, count in by_topic.items():
            self.topics[topic] = replace(self.topics[topic], count=count)

    def progress(self) -> float:
        """Fraction of the file's bytes read so far."""
        return min(1.0, self._offset / max(1, self.size))

    def messages(self, wanted: set[str] | None) -> Iterator[RawMessage]:
        """Raw messages of the ``wanted`` topics (all when None), in file order."""
        connections: dict[int, tuple[str, str, str]] = {}
        for conn, log_time, data in self._records(connections):
            topic, msgtype, _ = connections[conn]
            if wanted is None or topic in wanted:
                yield RawMessage(topic, msgtype, log_time, data, "ros1")

    def close(self) -> None:
        """Nothing stays open between reads."""

    def _records(self, connections: dict[int, tuple[str, str, str]]
                 ) -> Iterator[tuple[int, int, bytes]]:
        """(connection id, log time [ns], data) of every message, in file order.

        Damage raises ``TruncatedLogError`` at once, or with salvage is skipped (or ends the
        pass when nothing follows it) and summed up in ``truncation`` at the end.
        """
        path, size = self.path, self.size
        state = ScanState()
        damaged: list[tuple[int, str]] = []
        index_pos = 0

        def on_connection(fields: dict[str, bytes], data: bytes) -> None:
            conn, info = _connection_info(fields, data)
            connections[conn] = info

        def hit(at: int, why: str) -> None:
            damaged.append((at, why))
            if not self.salvage:
                raise TruncatedLogError(Truncation(path, why, state.messages, state.first_ns,
                                                   state.last_ns, at, size))

        def emit(conn: int, log_time: int) -> bool:
            if conn not in connections:
                return False
            state.count(1, log_time, log_time)
            return True

        with path.open("rb") as stream:
            if stream.read(len(MAGIC)) != MAGIC:
                hit(0, "bad bag magic")
                self.truncation = _damage_summary(path, damaged, None, state, size)
                return
            position = len(MAGIC)
            while True:
                stream.seek(position)
                state.offset = self._offset = position
                try:
                    head = _record_head(stream, size - position)
                except DataError as err:
                    if position < index_pos and _zeros_until(stream, position, index_pos):
                        position = index_pos  # padding before the index
                        continue
                    for conn, log_time, message in _cut_chunk(stream, position, on_connection):
                        if emit(conn, log_time):
                            yield conn, log_time, message
                    hit(position, f"the record at byte {position}: {err}")
                    resume = _next_chunk(stream, position + 1, size)
                    if resume is None:
                        break
                    position = resume
                    continue
                if head is None:
                    break
                fields, dlen = head
                data = stream.read(dlen)
                start, position = position, stream.tell()
                op = fields.get("op", b"\0")[:1]
                try:
                    if op == bytes([_OP_BAGHEADER]) and len(fields.get("index_pos", b"")) == 8:
                        (index_pos,) = struct.unpack("<Q", fields["index_pos"])
                    elif op == bytes([_OP_CONNECTION]):
                        on_connection(fields, data)
                    elif op == bytes([_OP_MSGDATA]):
                        (conn,) = _S_U32.unpack(fields["conn"])
                        sec, nsec = _S_TIME.unpack(fields["time"])
                        log_time = sec * 1_000_000_000 + nsec
                        if not emit(conn, log_time):
                            hit(start, f"the message at byte {start} refers to unknown "
                                       f"connection {conn}")
                            continue
                        yield conn, log_time, data
                        continue
                except (KeyError, struct.error, UnicodeDecodeError, DataError) as err:
                    hit(start, f"the record at byte {start} is damaged: {err}")
                    continue
                if op != bytes([_OP_CHUNK]):
                    continue
                try:
                    content = _chunk_content(fields, data, f"{path}: the chunk at byte {start}")
                except _BadChunk as err:
                    hit(start, f"the chunk at byte {start}: {err}")
                    continue
                batch = _split_chunk(content, on_connection)
                why = batch.damage
                for offset in batch.order:
                    conn, log_time, message = batch.by_offset[offset]
                    if not emit(conn, log_time):
                        why = why or f"a message refers to unknown connection {conn}"
                        break
                    yield conn, log_time, message
                if why is not None:
                    hit(start, f"the chunk at byte {start}: {why}")
        state.offset = self._offset = position
        if damaged:
            self.truncation = _damage_summary(path, damaged, None, state, size)


def _cut_chunk(stream: Any, start: int,
               on_connection: Callable[[dict[str, bytes], bytes], None]) -> list[ChunkRecord]:
    """The intact messages of an uncompressed chunk at byte ``start`` that the end of the file
    cuts short (none for another record or a compressed chunk)."""
    stream.seek(start)
    try:
        head = _record_head(stream)
    except DataError:
        return []
    if (head is None or head[0].get("op", b"\0")[:1] != bytes([_OP_CHUNK])
            or head[0].get("compression", b"none") != b"none"):
        return []
    batch = _split_chunk(stream.read(head[1]), on_connection)
    return [batch.by_offset[offset] for offset in batch.order]


def _zeros_until(stream: Any, start: int, end: int) -> bool:
    """Whether bytes ``start`` to ``end`` of the file are all zero (padding)."""
    stream.seek(start)
    return not stream.read(end - start).strip(b"\0")


# --------------------------------------------------------------------------- writing
MARK_TOPIC = "/virtualskin/writer"
"""The connection that marks a bag virtualskin wrote: std_msgs/String, no messages, its
caller id the writer and version as JSON (docs/simulate.md)."""


class BagSink(RosbagsSink):
    """A ROS 1 bag written with rosbags' writer (chunks uncompressed, lz4 or bz2)."""

    def __init__(self, target: Path, options: WriteOptions) -> None:
        from rosbags.rosbag1 import Writer

        self._writer = Writer(target)
        name = options.compression or COMPRESSIONS[0]
        if name != "none":
            formats = {"lz4": Writer.CompressionFormat.LZ4, "bz2": Writer.CompressionFormat.BZ2}
            if name not in formats:
                raise DataError(f"unknown bag compression '{name}'; choices: none, "
                                + ", ".join(formats))
            self._writer.set_compression(formats[name])
        self._writer.open()

    def add_topic(self, topic: str, msgtype: str, definition: str, digest: str) -> Any:
        """A connection of the topic; ``digest``: the type's md5."""
        return self._writer.add_connection(topic, msgtype, msgdef=definition, md5sum=digest)

    def mark(self, info: dict[str, str]) -> None:
        """Record that virtualskin wrote this bag: a connection ``MARK_TOPIC`` (std_msgs/String,
        no messages) whose caller id holds ``info`` as JSON."""
        import json

        from virtualskin.data.messages import message_definition

        definition, md5 = message_definition("std_msgs/msg/String", "ros1")
        self._writer.add_connection(MARK_TOPIC, "std_msgs/msg/String", msgdef=definition,
                                    md5sum=md5, callerid=json.dumps(info, sort_keys=True))

    @staticmethod
    def marked(path: Path) -> bool:
        """Whether the bag at ``path`` has the ``MARK_TOPIC`` connection; reads its index."""
        from rosbags.rosbag1 import Reader

        reader = Reader(path)
        reader.open()
        try:
            return any(c.topic == MARK_TOPIC for c in reader.connections)
        finally:
            reader.close()


BACKEND = LogBackend("bag", open_bag, BagSink, "ros1")
"""ROS 1 bags (version 2.0): ros1 messages, chunks uncompressed (default), lz4 or bz2."""
