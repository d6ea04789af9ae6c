"""A log's every message as it is stored: bytes, channel, schema and times, for a copy into MCAP.

``iter_raw_messages(path)`` streams every message of every topic of a log of any format of
``BACKENDS`` in log-time order, byte for byte as the log holds it, each with its channel
(topic, message encoding) and schema (name, encoding, definition text). The MCAP export
(``vskin export --with-log``) writes them into its file unchanged, so that the original
topics open beside the estimates.

One reader per format (``RAW_READERS``), each over its format library: MCAP through the
``mcap`` library's summary and records (schema and channel as stored; publish times kept), ROS 1 bags through
rosbags' rosbag1 reader (``ros1msg`` / ``ros1``, the connection's definition text), ROS 2
bags through rosbags' rosbag2 reader or sqlite3 (``ros2msg`` or ``ros2idl`` / ``cdr``, the
definition text the bag stores, or rosbags' one of a standard type where it stores none).
Bags record no publish time: it is the log time.
"""

from __future__ import annotations

import heapq
import io
import sqlite3
import struct
import zlib
from collections.abc import Callable, Iterator
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from virtualskin.data.convert import sha256_of
from virtualskin.data.dataset import read_meta
from virtualskin.data.logs.base import check_chunk_size, decompress_chunk, ros1_name
from virtualskin.data.logs.reader import detect_format
from virtualskin.data.logs.rosbag2 import METADATA
from virtualskin.errors import DataError


@dataclass(frozen=True)
class RawChannel:
    """One channel of a log as a copy into MCAP needs it.

    ``message_encoding``: ``"cdr"`` (ROS 2), ``"ros1"``, or an MCAP channel's own.
    ``schema_name``: the type as the log names it (``sensor_msgs/msg/JointState`` in ROS 2
    logs, ``sensor_msgs/JointState`` in ROS 1 ones). ``schema_encoding``: ``"ros2msg"``,
    ``"ros2idl"``, ``"ros1msg"``, or an MCAP schema's own (empty: the channel has no
    schema). ``schema_data``: the message definition as the log holds it (empty when it
    holds none).
    """

    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes


@dataclass(frozen=True)
class RawMessage:
    """One message of a log: its channel, log (receive) and publish times [ns], and its
    serialized bytes exactly as in the log."""

    channel: RawChannel
    log_time_ns: int
    publish_time_ns: int
    data: bytes


# --------------------------------------------------------------------------- MCAP
_MESSAGE_OPCODE = 0x05
_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")


def _raw_channel(channel: Any, schema: Any) -> RawChannel:
    """An MCAP channel and its schema (None: schemaless) as stored."""
    if schema is None:
        return RawChannel(channel.topic, channel.message_encoding, "", "", b"")
    return RawChannel(channel.topic, channel.message_encoding, schema.name, schema.encoding,
                      bytes(schema.data))


def _mcap_messages(path: Path) -> Iterator[RawMessage]:
    """Every message of an MCAP file in log-time order.

    An indexed file (the summary's schemas, channels and chunk indexes, read by the ``mcap``
    library's ``SeekingReader``) is read chunk by chunk in the order of their first message,
    each chunk's size checked before it is decompressed and its CRC after, its Message
    records split here; chunks that overlap in time are merged. Any other file is read by
    the library's ``iter_messages``.
    """
    from mcap.exceptions import McapError
    from mcap.reader import SeekingReader

    with path.open("rb") as stream:
        try:
            summary = SeekingReader(stream).get_summary()
        except (McapError, ValueError, EOFError, KeyError, struct.error):
            summary = None
        try:
            if summary is None or not summary.chunk_indexes:
                yield from _mcap_library_messages(stream)
                return
            channels = {cid: _raw_channel(channel, summary.schemas.get(channel.schema_id))
                        for cid, channel in summary.channels.items()}
            indexes = sorted(summary.chunk_indexes,
                             key=lambda index: (index.message_start_time,
                                                index.chunk_start_offset))
            pending: list[tuple[int, int, int, int, bytes]] = []
            order, loaded = 0, 0
            while loaded < len(indexes) or pending:
                while loaded < len(indexes) and (
                        not pending or indexes[loaded].message_start_time <= pending[0][0]):
                    for channel_id, log_time, publish_time, data in _chunk_messages(
                            stream, indexes[loaded], path):
                        heapq.heappush(pending, (log_time, order, channel_id, publish_time,
                                                 data))
                        order += 1
                    loaded += 1
                if not pending:
                    continue
                log_time, _, channel_id, publish_time, data = heapq.heappop(pending)
                channel = channels.get(channel_id)
                if channel is None:
                    raise DataError(f"cannot copy the messages of {path}: a message names "
                                    f"channel {channel_id}, which its summary lacks")
                yield RawMessage(channel, log_time, publish_time, data)
        except (McapError, ValueError, EOFError, KeyError, struct.error) as err:
            raise DataError(f"cannot copy the messages of {path}: the mcap reader "
                            f"failed: {type(err).__name__}: {err}") from err


def _chunk_messages(stream: Any, index: Any, path: Path
                    ) -> list[tuple[int, int, int, bytes]]:
    """(channel id, log time, publish time [ns], data) of the Message records of the chunk
    ``index`` points at."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk

    stream.seek(index.chunk_start_offset)
    opcode, length = _RECORD_HEAD.unpack(stream.read(_RECORD_HEAD.size))
    body = stream.read(length)
    if len(body) < length:
        raise DataError(f"cannot copy the messages of {path}: the chunk at byte "
                        f"{index.chunk_start_offset} is cut short")
    chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
    compression = chunk.compression or "none"
    where = f"{path}: the chunk at byte {index.chunk_start_offset}"
    check_chunk_size(where, compression, len(chunk.data), chunk.uncompressed_size)
    content = decompress_chunk(compression, chunk.data, chunk.uncompressed_size)
    if chunk.uncompressed_crc and zlib.crc32(content) != chunk.uncompressed_crc:
        raise DataError(f"{where} fails its CRC")
    out = []
    position, end = 0, len(content)
    while position < end:
        opcode, length = _RECORD_HEAD.unpack_from(content, position)
        start, position = position + _RECORD_HEAD.size, position + _RECORD_HEAD.size + length
        if position > end:
            raise DataError(f"{where} has a record that runs past its end")
        if opcode == _MESSAGE_OPCODE:
            channel_id, _, log_time, publish_time = _MESSAGE_HEAD.unpack_from(content, start)
            out.append((channel_id, log_time, publish_time,
                        content[start + _MESSAGE_HEAD.size:position]))
    return out


def _mcap_library_messages(stream: Any) -> Iterator[RawMessage]:
    """Every message of an MCAP stream through the library's ``iter_messages``."""
    from mcap.reader import make_reader

    channels: dict[int, RawChannel] = {}
    stream.seek(0)
    reader = make_reader(stream, validate_crcs=True)
    for schema, channel, message in reader.iter_messages(log_time_order=True):
        raw = channels.get(channel.id)
        if raw is None:
            raw = channels[channel.id] = _raw_channel(channel, schema)
        yield RawMessage(raw, message.log_time, message.publish_time, bytes(message.data))


# --------------------------------------------------------------------------- rosbags
def _rosbags_messages(reader: Any, path: Path, channel_of: Callable[[Any], RawChannel],
                      errors: tuple[type[BaseException], ...]) -> Iterator[RawMessage]:
    """Every message of an opened rosbags reader in log-time order (rosbags' order)."""
    channels: dict[int, RawChannel] = {}
    try:
        for connection, timestamp, data in reader.messages():
            raw = channels.get(connection.id)
            if raw is None:
                raw = channels[connection.id] = channel_of(connection)
            yield RawMessage(raw, int(timestamp), int(timestamp), bytes(data))
    except errors as err:
        raise DataError(f"cannot copy the messages of {path}: rosbags failed: "
                        f"{type(err).__name__}: {err}") from err
    finally:
        reader.close()


def _bag_messages(path: Path) -> Iterator[RawMessage]:
    """Every message of a ROS 1 bag in log-time order, through rosbags' rosbag1 reader."""
    from rosbags.rosbag1 import Reader, ReaderError

    def channel_of(connection: Any) -> RawChannel:
        return RawChannel(connection.topic, "ros1", ros1_name(connection.msgtype), "ros1msg",
                          connection.msgdef.data.encode())

    reader = Reader(path)
    try:
        reader.open()
    except ReaderError as err:
        raise DataError(f"cannot copy the messages of {path}: rosbags cannot open it "
                        f"({err}); a bag without a usable index cannot be copied") from err
    yield from _rosbags_messages(reader, path, channel_of, (ReaderError,))


_ROS2_SCHEMA_ENCODINGS = {"MSG": "ros2msg", "IDL": "ros2idl", "NONE": "ros2msg"}
"""rosbags' definition format -> MCAP schema encoding (a bag holding no definition: a
``ros2msg`` schema, see ``_ros2_channel``)."""


def _ros2_channel(topic: str, encoding: str, msgtype: str, schema_encoding: str,
                  text: str, standard: Callable[[str], str]) -> RawChannel:
    """The channel of a ROS 2 bag's topic. A bag that stores no definition (rosbag2 before
    Iron) gets the one of its type in rosbags' ROS 2 Humble store (``standard``), so that
    viewers can decode it; a type it does not know keeps an empty definition."""
    if not text:
        schema_encoding, text = "ros2msg", standard(msgtype)
    return RawChannel(topic, encoding, msgtype, schema_encoding, text.encode())


def _standard_definitions() -> Callable[[str], str]:
    """``msgtype -> .msg text`` of rosbags' ROS 2 Humble types ("" for a type it lacks)."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    known: dict[str, str] = {}

    def definition(msgtype: str) -> str:
        if msgtype not in known:
            known[msgtype] = (store.generate_msgdef(msgtype, ros_version=2)[0]
                              if msgtype in store.fielddefs else "")
        return known[msgtype]

    return definition


def _rosbag2_messages(path: Path) -> Iterator[RawMessage]:
    """Every message of a ROS 2 bag (its folder, its metadata.yaml or a bare ``.db3``) in
    log-time order.

    Uncompressed sqlite3 storage is read with Python's sqlite3 (``_db3_messages``), each
    file's topics by its own ids: rosbags matches them by metadata.yaml's order and reads
    nothing of a bag whose ids differ. Any other storage, and compressed bags, through
    rosbags' rosbag2 reader.
    """
    folder = path.parent if path.name == METADATA else path
    if folder.is_file():
        yield from _db3_messages(folder)
        return
    files = _sqlite3_files(folder)
    if files is not None:
        yield from heapq.merge(*(_db3_messages(f) for f in files),
                               key=lambda m: m.log_time_ns)
        return
    from rosbags.rosbag2 import Reader, ReaderError

    standard = _standard_definitions()

    def channel_of(connection: Any) -> RawChannel:
        encoding = getattr(connection.ext, "serialization_format", "cdr")
        return _ros2_channel(connection.topic, encoding, connection.msgtype,
                             _ROS2_SCHEMA_ENCODINGS[connection.msgdef.format.name],
                             connection.msgdef.data, standard)

    reader = Reader(folder)
    try:
        reader.open()
    except ReaderError as err:
        raise DataError(f"cannot copy the messages of {path}: rosbags cannot open it "
                        f"({err})") from err
    yield from _rosbags_messages(reader, path, channel_of, (ReaderError, sqlite3.Error))


def _sqlite3_files(folder: Path) -> list[Path] | None:
    """The storage files of an uncompressed sqlite3 bag folder; None for any other bag."""
    from ruamel.yaml import YAML
    from ruamel.yaml.error import YAMLError

    try:
        info = YAML(typ="safe").load((folder / METADATA).read_text())[
            "rosbag2_bagfile_information"]
        storage = str(info.get("storage_identifier", ""))
        compression = str(info.get("compression_mode") or "").lower()
        names = [str(name) for name in info.get("relative_file_paths", [])]
    except (YAMLError, KeyError, TypeError, AttributeError, OSError) as err:
        raise DataError(f"{folder / METADATA} cannot be read: {err}") from err
    if storage != "sqlite3" or compression not in ("", "none") or not names:
        return None
    # relative to the folder, or (bags before version 4) under the bag's own folder name
    files = [folder / name if (folder / name).is_file() else folder / Path(name).name
             for name in names]
    missing = [f.name for f in files if not f.is_file()]
    if missing:
        raise DataError(f"ROS 2 bag {folder} lacks its storage files: {', '.join(missing)} "
                        f"(listed in {METADATA})")
    return files


def _db3_messages(path: Path) -> Iterator[RawMessage]:
    """Every message of a bare sqlite3 storage file (no metadata.yaml for rosbags to open)
    in log-time order: its ``topics`` and, where present, ``message_definitions`` tables."""
    uri = f"file:{path}?immutable=1"
    standard = _standard_definitions()
    try:
        with closing(sqlite3.connect(uri, uri=True)) as db:
            tables = {name for (name,) in db.execute(
                "SELECT name FROM sqlite_master WHERE type = 'table'")}
            definitions: dict[str, tuple[str, str]] = {}
            if "message_definitions" in tables:
                for name, encoding, text in db.execute(
                        "SELECT topic_type, encoding, encoded_message_definition "
                        "FROM message_definitions"):
                    definitions[name] = (encoding or "ros2msg", text or "")
            channels = {}
            for tid, topic, msgtype, encoding in db.execute(
                    "SELECT id, name, type, serialization_format FROM topics"):
                schema_encoding, text = definitions.get(msgtype, ("ros2msg", ""))
                channels[tid] = _ros2_channel(topic, encoding, msgtype, schema_encoding,
                                              text, standard)
            for tid, stamp, data in db.execute(
                    "SELECT topic_id, timestamp, data FROM messages ORDER BY timestamp, id"):
                channel = channels.get(tid)
                if channel is None:
                    raise DataError(f"cannot copy the messages of {path}: a message names "
                                    f"topic id {tid}, which its topics table lacks")
                yield RawMessage(channel, int(stamp), int(stamp), bytes(data))
    except sqlite3.Error as err:
        raise DataError(f"cannot copy the messages of {path}: sqlite3 failed: {err}") from err


# --------------------------------------------------------------------------- registry
RAW_READERS: dict[str, Callable[[Path], Iterator[RawMessage]]] = {
    "mcap": _mcap_messages, "bag": _bag_messages, "rosbag2": _rosbag2_messages}
"""How to read a log's stored messages, by the ``BACKENDS`` key of its format."""


def iter_raw_messages(path: str | Path) -> Iterator[RawMessage]:
    """Every message of every topic of the log at ``path``, in log-time order, streamed.

    The format is told from the content (``detect_format``). Raises ``DataError`` naming
    the log when it does not exist, is of no known format, or cannot be read.
    """
    path = Path(path)
    fmt = detect_format(path)
    read = RAW_READERS.get(fmt)
    if read is None:
        raise DataError(f"log {path} is '{fmt}', whose messages cannot be copied; formats: "
                        + ", ".join(RAW_READERS))
    return read(path)


# --------------------------------------------------------------------------- the source
def source_log(dataset: str | Path) -> Path:
    """The log dataset folder ``dataset`` was converted from, checked to be unchanged.

    The path and sha256 are those ``meta.json``'s ``source`` recorded at conversion
    (``convert.sha256_of``: a bag folder's files, names and contents). Raises ``DataError``
    naming the log when the dataset records none, when it no longer exists there (moved:
    convert it again from where it is now), or when its bytes changed since.
    """
    dataset = Path(dataset)
    meta = read_meta(dataset)
    source = meta.get("source")
    if isinstance(source, str):
        source = {"path": source}
    path, recorded = (source or {}).get("path"), (source or {}).get("sha256")
    if not isinstance(path, str) or not path:
        raise DataError(f"dataset {dataset} records no source log in its meta.json; "
                        "--with-log needs the log it was converted from")
    log = Path(path)
    if not isinstance(recorded, str) or not recorded:
        raise DataError(f"dataset {dataset} records no sha256 of its source log {log}, so "
                        "the log cannot be checked to be the one converted; convert it again")
    if not log.exists():
        raise DataError(f"the source log of dataset {dataset}, {log}, does not exist any "
                        "more (moved or removed?); convert the log again from where it is "
                        "now, or export without --with-log")
    actual = sha256_of(log)
    if actual != recorded:
        raise DataError(f"the source log of dataset {dataset}, {log}, has changed since it "
                        f"was converted (sha256 {actual}, recorded {recorded}); convert it "
                        "again, or export without --with-log")
    return log
