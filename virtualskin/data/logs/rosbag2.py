"""The ROS 2 bag backend: MCAP storage read like MCAP files, sqlite3 storage read with sqlite3.

Compressed bags are read through rosbags. Whatever the storage, the messages read per topic
are compared with metadata.yaml's ``message_count`` (a mismatch is a warning). Bags are
written through rosbags' writer (MCAP or sqlite3 storage, uncompressed).
"""

from __future__ import annotations

import sqlite3
import struct
import tempfile
from collections.abc import Callable, Iterator
from contextlib import closing
from dataclasses import replace
from pathlib import Path, PurePath
from typing import Any

from virtualskin.data.logs.base import (
    DECOMPRESSORS,
    MAX_CHUNK_BYTES,
    LogBackend,
    MessageSource,
    RawMessage,
    RefusedChunkError,
    RosbagsSink,
    RosbagsSource,
    ScanState,
    TopicInfo,
    TruncatedLogError,
    Truncation,
    WriteOptions,
    check_chunk_size,
    decompress_chunk,
    error_text,
    group_messages,
)
from virtualskin.data.logs.mcap import McapSource
from virtualskin.errors import DataError

METADATA = "metadata.yaml"
"""The file that makes a folder a ROS 2 bag."""

SQLITE_MAGIC = b"SQLite format 3\x00"
"""The first bytes of a sqlite3 storage file (``.db3``)."""

STORAGES: tuple[str, ...] = ("mcap", "sqlite3")
"""Storage plugins the writer offers (the first is its default)."""


# --------------------------------------------------------------------------- reading
def open_rosbag2(path: Path, salvage: bool) -> MessageSource:
    """A ROS 2 bag (its folder, its metadata.yaml or a bare .db3) opened for reading."""
    if path.name == METADATA:
        path = path.parent
    if path.is_file():  # a bare .db3 storage file
        return Sqlite3Source([path], salvage)
    from ruamel.yaml import YAML
    from ruamel.yaml.error import YAMLError

    try:
        meta = YAML(typ="safe").load((path / METADATA).read_text())
        info = meta["rosbag2_bagfile_information"]
        storage = str(info.get("storage_identifier", ""))
        names = [str(name) for name in info.get("relative_file_paths", [])]
        compression = str(info.get("compression_mode") or "").lower()
        compressor = str(info.get("compression_format") or "").lower()
        expected = _expected_counts(info)
    except (YAMLError, KeyError, TypeError, ValueError, AttributeError, OSError) as err:
        raise DataError(f"{path}/{METADATA} cannot be read: {err}") from err
    files = [_storage_file(path, name) for name in names]
    missing = [name for name, f in zip(names, files, strict=True) if not f.is_file()]
    if missing:
        raise DataError(f"ROS 2 bag {path} lacks its storage files: {', '.join(missing)} "
                        f"(listed in {METADATA})")
    if compression in ("", "none"):
        compression = ""
    elif compression not in ("file", "message") or compressor != "zstd":
        raise DataError(f"ROS 2 bag {path} is compressed as '{compression}' with "
                        f"'{compressor}'; supported: file or message mode with zstd")
    if storage not in STORAGE_SOURCES or not files:
        return CountChecked(Rosbag2Source(path), expected)
    temp: tempfile.TemporaryDirectory[str] | None = None
    if compression == "file":
        temp = tempfile.TemporaryDirectory(prefix="vskin-rosbag2-")
        try:
            files = [decompress_file(f, Path(temp.name) / f.stem) for f in files]
        except BaseException:
            temp.cleanup()
            raise
    source = STORAGE_SOURCES[storage](files, salvage)
    if compression == "message":
        source = MessageDecompressed(source)
    return CountChecked(source, expected, temp)


MAX_FILE_EXPANSION = 100
"""How much a file-compressed storage file may expand [decompressed / compressed bytes],
beyond ``MAX_CHUNK_BYTES``: recorded bags compress a few times; more is a bomb."""


def decompress_file(source: Path, target: Path) -> Path:
    """A zstd-compressed storage file decompressed into ``target``, in pieces, refused
    (``RefusedChunkError``) as soon as it expands beyond ``MAX_FILE_EXPANSION``."""
    import zstandard

    limit = MAX_CHUNK_BYTES + MAX_FILE_EXPANSION * source.stat().st_size
    written = 0
    try:
        with source.open("rb") as raw, target.open("wb") as out:
            reader = zstandard.ZstdDecompressor().stream_reader(raw, read_across_frames=True)
            while piece := reader.read(2**20):
                written += len(piece)
                if written > limit:
                    raise RefusedChunkError(
                        f"{source} expands to more than {limit} bytes ({MAX_FILE_EXPANSION}x "
                        f"its {source.stat().st_size} bytes and {MAX_CHUNK_BYTES} more); "
                        "virtualskin refuses it (a decompression bomb?)")
                out.write(piece)
    except zstandard.ZstdError as err:
        raise DataError(f"{source} cannot be decompressed (zstd): {err}") from err
    return target


class MessageDecompressed:
    """A storage whose messages are each zstd-compressed (rosbag2's message mode), each
    decompressed within ``MAX_CHUNK_BYTES`` and the size its frame declares."""

    def __init__(self, source: MessageSource) -> None:
        self.source = source
        self.topics = source.topics
        self.warnings = source.warnings

    @property
    def truncation(self) -> Truncation | None:
        """The storage's damage report."""
        return self.source.truncation

    def messages(self, wanted: set[str] | None) -> Iterator[RawMessage]:
        """The storage's messages, their data decompressed."""
        for raw in self.source.messages(wanted):
            where = f"the {raw.topic} message at log time {raw.log_time_ns} ns"
            yield raw._replace(data=decompress_message(bytes(raw.data), where))

    def progress(self) -> float:
        """The storage's progress."""
        return self.source.progress()

    def close(self) -> None:
        """Close the storage."""
        self.source.close()


def decompress_message(data: bytes, where: str) -> bytes:
    """One zstd frame of message mode, decompressed with bounded memory (DataError when it is
    damaged, ``RefusedChunkError`` when it declares or expands beyond the ceiling)."""
    import zstandard

    try:
        declared = zstandard.frame_content_size(data)
    except zstandard.ZstdError as err:
        raise DataError(f"{where} is not a zstd frame: {err}") from err
    if declared >= 0:
        check_chunk_size(where, "zstd", len(data), declared)
        try:
            return decompress_chunk("zstd", data, declared)
        except DataError as err:
            raise DataError(f"{where}: {err}") from err
    out = DECOMPRESSORS["zstd"](data, MAX_CHUNK_BYTES + 1)
    if len(out) > MAX_CHUNK_BYTES:
        raise RefusedChunkError(f"{where} expands beyond {MAX_CHUNK_BYTES} bytes; virtualskin "
                                "refuses it (a decompression bomb?)")
    return out


def _storage_file(folder: Path, name: str) -> Path:
    """A storage file listed in metadata.yaml: relative to the bag folder, or (bags before
    version 4, which name it under the bag's own folder name) its bare name in the folder."""
    direct = folder / name
    return direct if direct.is_file() else folder / PurePath(name).name


def _expected_counts(info: dict[str, Any]) -> dict[str, int]:
    """Messages per topic as metadata.yaml's ``topics_with_message_count`` states them."""
    counts: dict[str, int] = {}
    for entry in info.get("topics_with_message_count") or []:
        topic = str(entry["topic_metadata"]["name"])
        counts[topic] = counts.get(topic, 0) + int(entry.get("message_count", 0))
    return counts


def count_mismatches(expected: dict[str, int], read: dict[str, int]) -> list[str]:
    """One warning per topic whose messages read differ from metadata.yaml's count."""
    return [f"{topic}: {METADATA} says {expected.get(topic, 0)} messages, "
            f"{read.get(topic, 0)} were read"
            for topic in sorted(set(expected) | set(read))
            if expected.get(topic, 0) != read.get(topic, 0)]


def sqlite_damage(path: Path) -> str | None:
    """Why a sqlite3 file is cut short, from its header (None when its size is whole)."""
    size = path.stat().st_size
    with path.open("rb") as stream:
        head = stream.read(100)
    if len(head) < 100 or not head.startswith(SQLITE_MAGIC):
        return f"its sqlite3 header is cut short ({len(head)} of 100 bytes)"
    (page_size,) = struct.unpack(">H", head[16:18])
    page_size = 65536 if page_size == 1 else page_size
    ((change,), (pages,), (valid_for,)) = (struct.unpack(">I", head[at:at + 4])
                                           for at in (24, 28, 92))
    if pages and change == valid_for and pages * page_size > size:
        return (f"its header says {pages} pages of {page_size} bytes ({pages * page_size} "
                f"bytes), the file holds {size}: it is cut short")
    if size % page_size:
        return f"its size ({size} bytes) is not a whole number of {page_size}-byte pages"
    return None


class CountChecked:
    """A ROS 2 bag's source whose messages are counted per topic against metadata.yaml.

    ``warnings``: one line per topic whose count differs, from the storage's own counts at
    open and from the messages read by each full pass.
    """

    def __init__(self, source: MessageSource, expected: dict[str, int],
                 temp: tempfile.TemporaryDirectory[str] | None = None) -> None:
        self.source = source
        self.expected = expected
        self._temp = temp  # decompressed storage files, removed on close
        self.topics = source.topics
        self.warnings = list(source.warnings)
        stored = {topic: info.count for topic, info in self.topics.items()
                  if info.count is not None}
        if len(stored) == len(self.topics):
            self._warn(count_mismatches(expected, stored))

    @property
    def truncation(self) -> Truncation | None:
        """The storage's damage report."""
        return self.source.truncation

    def _warn(self, lines: list[str]) -> None:
        self.warnings.extend(line for line in lines if line not in self.warnings)

    def messages(self, wanted: set[str] | None) -> Iterator[RawMessage]:
        """The storage's messages; at the end of the pass their counts are compared."""
        read: dict[str, int] = {}
        for raw in self.source.messages(wanted):
            read[raw.topic] = read.get(raw.topic, 0) + 1
            yield raw
        expected = {t: c for t, c in self.expected.items() if wanted is None or t in wanted}
        self._warn(count_mismatches(expected, read))

    def message_groups(self, wanted: set[str] | None) -> Iterator[tuple[int, dict[str, Any]]]:
        """The storage's messages in groups (``LogReader.message_groups``), counted alike."""
        read: dict[str, int] = {}
        inner = getattr(self.source, "message_groups", None)
        if inner is None:
            groups: Iterator[tuple[int, dict[str, Any]]] = group_messages(self.source.messages(wanted))
        else:
            groups = inner(wanted)
        for count, group in groups:
            for topic, (_, _, times, _) in group.items():
                read[topic] = read.get(topic, 0) + len(times)
            yield count, group
        expected = {t: c for t, c in self.expected.items() if wanted is None or t in wanted}
        self._warn(count_mismatches(expected, read))

    def progress(self) -> float:
        """The storage's progress."""
        return self.source.progress()

    def close(self) -> None:
        """Close the storage (and remove its decompressed copies)."""
        self.source.close()
        if self._temp is not None:
            self._temp.cleanup()


class Sqlite3Source:
    """The sqlite3 storage files of a ROS 2 bag read with Python's sqlite3, in sequence.

    Topics are matched by id through each file's own ``topics`` table, never by the order of
    metadata.yaml. An intact file is read in log-time order; a damaged one row by row in
    insertion order up to the first row that cannot be read (``TruncatedLogError`` at open,
    or the readable rows with salvage).
    """

    def __init__(self, files: list[Path], salvage: bool) -> None:
        self.files = files
        self.salvage = salvage
        self.truncation: Truncation | None = None
        self.warnings: list[str] = []
        self.topics: dict[str, TopicInfo] = {}
        self._damaged: set[Path] = set()
        self._done = 0
        counts: dict[str, int] = {}
        for path in files:
            wal = path.with_name(path.name + "-wal")
            if wal.is_file() and wal.stat().st_size:
                self.warnings.append(f"{wal} holds {wal.stat().st_size} bytes of writes that "
                                     f"never reached {path.name} (a recording that stopped "
                                     "abruptly); they are not read")
            why = sqlite_damage(path)
            with closing(_connect(path, damaged=why is not None)) as db:
                topics = _topics(path, db)
                per_topic = None if why is not None else _counts(db, topics)
            if per_topic is None:  # damaged: count what a row-by-row read reaches
                per_topic = {}
                self._damaged.add(path)
                truncation = _scan(path, topics, per_topic, why)
                if not salvage:
                    raise TruncatedLogError(truncation)
                self.truncation = self.truncation or truncation
            for topic, count in per_topic.items():
                counts[topic] = counts.get(topic, 0) + count
            for name, info in topics.values():
                self.topics.setdefault(name, info)
        for topic, info in self.topics.items():
            self.topics[topic] = replace(info, count=counts.get(topic, 0))
        self._total = max(1, sum(counts.values()))

    def progress(self) -> float:
        """Fraction of the bag's messages read so far."""
        return min(1.0, self._done / self._total)

    def messages(self, wanted: set[str] | None) -> Iterator[RawMessage]:
        """Raw messages of the ``wanted`` topics (all when None), file after file."""
        self._done = 0
        for path in self.files:
            damaged = path in self._damaged
            order = "id" if damaged else "timestamp"
            with closing(_connect(path, damaged)) as db:
                topics = _topics(path, db)
                try:
                    for tid, stamp, data in db.execute(
                            f"SELECT topic_id, timestamp, data FROM messages ORDER BY {order}"):
                        self._done += 1
                        entry = topics.get(tid)
                        if entry is not None and (wanted is None or entry[0] in wanted):
                            yield RawMessage(entry[0], entry[1].msgtype, int(stamp), data,
                                             entry[1].encoding)
                except sqlite3.Error as err:
                    if path in self._damaged:
                        continue  # read up to the damage the open found
                    truncation = Truncation(path, f"row {self._done} of its messages cannot "
                                            f"be read: {err}", self._done - 1, None, None, -1,
                                            path.stat().st_size)
                    if not self.salvage:
                        raise TruncatedLogError(truncation) from err
                    self.truncation = self.truncation or truncation

    def close(self) -> None:
        """Nothing stays open between reads."""


def _connect(path: Path, damaged: bool = False) -> sqlite3.Connection:
    """A read-only connection that never writes beside the file (``immutable``).

    ``damaged``: the file is shorter than its header says, which sqlite calls corrupt before
    reading anything unless ``writable_schema`` is set (it cannot write here anyway); then
    the pages present are read and the first missing one is an error.
    """
    try:
        db = sqlite3.connect(path.resolve().as_uri() + "?mode=ro&immutable=1", uri=True)
        if damaged:
            db.execute("PRAGMA writable_schema=ON")
        return db
    except sqlite3.Error as err:
        raise DataError(f"ROS 2 bag storage {path} cannot be opened: {err}") from err


def _topics(path: Path, db: sqlite3.Connection) -> dict[int, tuple[str, TopicInfo]]:
    """Topic id -> (name, TopicInfo) from a storage file's own ``topics`` table."""
    try:
        tables = {row[0] for row in db.execute(
            "SELECT name FROM sqlite_master WHERE type='table'")}
        if not {"topics", "messages"} <= tables:
            raise DataError(f"ROS 2 bag storage {path} has no topics and messages tables "
                            f"(tables: {', '.join(sorted(tables)) or 'none'})")
        definitions: dict[str, tuple[str, str]] = {}
        if "message_definitions" in tables:
            for msgtype, encoding, text in db.execute(
                    "SELECT topic_type, encoding, encoded_message_definition "
                    "FROM message_definitions"):
                definitions[msgtype] = ("idl" if encoding == "ros2idl" else "msg", text)
        rows = list(db.execute("SELECT id, name, type, serialization_format FROM topics"))
    except sqlite3.Error as err:
        raise DataError(f"ROS 2 bag storage {path} is damaged where it lists its topics: "
                        f"{err}") from err
    return {int(tid): (str(name), TopicInfo(str(name), str(msgtype), str(encoding), None,
                                            definitions.get(str(msgtype), ("msg", ""))))
            for tid, name, msgtype, encoding in rows}


def _counts(db: sqlite3.Connection, topics: dict[int, tuple[str, TopicInfo]]
            ) -> dict[str, int] | None:
    """Messages per topic name of an intact file; None when its table cannot be read."""
    try:
        rows = list(db.execute("SELECT topic_id, COUNT(*) FROM messages GROUP BY topic_id"))
    except sqlite3.Error:
        return None
    counts: dict[str, int] = {}
    for tid, count in rows:
        if tid in topics:
            counts[topics[tid][0]] = counts.get(topics[tid][0], 0) + int(count)
    return counts


def _scan(path: Path, topics: dict[int, tuple[str, TopicInfo]], counts: dict[str, int],
          why: str | None) -> Truncation:
    """Count per topic the rows that a row-by-row read reaches; how far it gets."""
    state = ScanState()
    stop = why or "its rows read whole"
    with closing(_connect(path, damaged=True)) as db:
        try:
            for tid, stamp in db.execute("SELECT topic_id, timestamp FROM messages "
                                         "ORDER BY id"):
                if tid in topics:
                    counts[topics[tid][0]] = counts.get(topics[tid][0], 0) + 1
                state.messages += 1
                state.first_ns = stamp if state.first_ns is None else min(state.first_ns, stamp)
                state.last_ns = stamp if state.last_ns is None else max(state.last_ns, stamp)
        except sqlite3.Error as err:
            stop = (f"{why}; " if why else "") + (f"row {state.messages + 1} of its messages "
                                                  f"cannot be read: {err}")
    size = path.stat().st_size
    return Truncation(path, stop, state.messages, state.first_ns, state.last_ns, size, size)


STORAGE_SOURCES: dict[str, Callable[[list[Path], bool], MessageSource]] = {
    "mcap": McapSource, "sqlite3": Sqlite3Source}
"""Readers of ROS 2 bag storage files by ``storage_identifier`` (others: rosbags)."""


class Rosbag2Source(RosbagsSource):
    """A compressed ROS 2 bag (or one of another storage) through rosbags."""

    def __init__(self, path: Path) -> None:
        from rosbags.rosbag2 import Reader, ReaderError

        self.truncation = None
        self.warnings: list[str] = []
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
        return f"ROS 2 bag {self.reader.path} is damaged: {error_text(err)}"


# --------------------------------------------------------------------------- writing
MARK_KEY = "virtualskin"
"""Key of ``custom_data`` in ``metadata.yaml`` that marks a bag virtualskin wrote
(docs/simulate.md)."""


class Rosbag2Sink(RosbagsSink):
    """A ROS 2 bag folder (version 9, MCAP or sqlite3 storage, uncompressed) through rosbags."""

    def __init__(self, target: Path, options: WriteOptions) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if options.storage == "mcap" else StoragePlugin.SQLITE3
        if options.compression not in (None, "none"):
            raise DataError("rosbag2 logs are written uncompressed")
        self._writer = Writer(target, version=9, storage_plugin=plugin)
        self._writer.open()

    def add_topic(self, topic: str, msgtype: str, definition: str, digest: str) -> Any:
        """A connection of the topic; ``digest``: the type's RIHS01 hash."""
        return self._writer.add_connection(topic, msgtype, msgdef=definition, rihs01=digest)

    def mark(self, info: dict[str, str]) -> None:
        """Record that virtualskin wrote this bag: ``custom_data[MARK_KEY]`` (JSON)."""
        import json

        self._writer.set_custom_data(MARK_KEY, json.dumps(info, sort_keys=True))

    @staticmethod
    def marked(path: Path) -> bool:
        """Whether the bag folder at ``path`` carries the mark; reads ``metadata.yaml`` only."""
        from ruamel.yaml import YAML

        meta_path = path / METADATA
        if path.is_symlink() or meta_path.is_symlink() or meta_path.stat().st_size > 1 << 20:
            return False
        meta = YAML(typ="safe").load(meta_path.read_text())
        custom = meta["rosbag2_bagfile_information"].get("custom_data") or {}
        return isinstance(custom, dict) and MARK_KEY in custom


BACKEND = LogBackend("rosbag2", open_rosbag2, Rosbag2Sink, "cdr")
"""ROS 2 bag folders: cdr messages, MCAP (default) or sqlite3 storage."""
