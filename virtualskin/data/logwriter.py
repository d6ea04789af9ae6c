"""LogWriter: writes robot logs as MCAP, ROS 2 bag directories or ROS 1 bags, atomically.

The simulator writes its experiments through this (about ten topics at 1 kHz), so the hot
path is small: the standard types are serialized by the hand-written codecs of
``messages.py`` and handed to the container writer (the ``mcap`` library for MCAP, rosbags'
writers for bags). Any other type known to the standard typestore goes through rosbags'
serializer, slower.

Output appears only on a successful close: everything is written under a temporary
folder next to the target and renamed into place; an exception (KeyboardInterrupt too)
removes it.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

from virtualskin.data.messages import Encoder, Encoding, message_definition
from virtualskin.errors import DataError

LogFormat = Literal["mcap", "rosbag2", "bag"]
LOG_FORMATS: tuple[str, ...] = ("mcap", "rosbag2", "bag")
ROSBAG2_STORAGES: tuple[str, ...] = ("mcap", "sqlite3")
_LIBRARY = "virtualskin"


def format_from_suffix(path: Path) -> LogFormat:
    """The log format a target name implies: ``.mcap``, ``.bag``, or a bag folder (no suffix)."""
    if path.suffix == ".mcap":
        return "mcap"
    if path.suffix == ".bag":
        return "bag"
    if path.suffix == "":
        return "rosbag2"
    raise DataError(f"cannot tell the log format from '{path.name}'; name it *.mcap, *.bag "
                    "or a folder (ROS 2 bag), or pass format= one of " + ", ".join(LOG_FORMATS))


class LogWriter:
    """Writes one log; use it as a context manager.

    ``path``: target file (mcap, bag) or folder (rosbag2). ``format``: ``"mcap"``,
    ``"rosbag2"`` or ``"bag"`` (default: from the suffix). ``encoding``: message wire
    encoding of an MCAP file, ``"cdr"`` (ROS 2, default) or ``"ros1"``; rosbag2 is always
    cdr and bag always ros1. ``storage``: rosbag2 storage plugin, ``"mcap"`` or
    ``"sqlite3"``. ``compression``: MCAP chunk compression ``"zstd"`` (default), ``"lz4"``
    or ``"none"``; bag chunk compression ``"none"`` (default), ``"lz4"`` or ``"bz2"``.
    ``overwrite``: replace an existing target on close instead of refusing.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        format: LogFormat | None = None,
        *,
        encoding: Encoding | None = None,
        storage: str = "mcap",
        compression: str | None = None,
        overwrite: bool = False,
    ) -> None:
        self.path = Path(path)
        self.format: LogFormat = format or format_from_suffix(self.path)
        if self.format not in LOG_FORMATS:
            raise DataError(f"unknown log format '{self.format}'; formats: "
                            + ", ".join(LOG_FORMATS))
        wire: Encoding = {"rosbag2": "cdr", "bag": "ros1"}.get(self.format, encoding or "cdr"
                                                               )  # type: ignore[assignment]
        if encoding is not None and encoding != wire:
            raise DataError(f"a {self.format} log holds {wire} messages, not {encoding}")
        if storage not in ROSBAG2_STORAGES:
            raise DataError(f"unknown rosbag2 storage '{storage}'; storages: "
                            + ", ".join(ROSBAG2_STORAGES))
        self.encoding: Encoding = wire
        self.storage = storage
        self.compression = compression
        self.overwrite = overwrite
        self.message_count = 0
        self._encoder = Encoder(wire)
        self._topics: dict[str, tuple[str, Any]] = {}
        self._schema_ids: dict[str, int] = {}
        self._tmpdir: Path | None = None
        self._backend: Any = None
        self._stream: Any = None

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> LogWriter:
        self.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def open(self) -> None:
        """Start writing into a temporary folder beside the target."""
        if self._tmpdir is not None:
            raise DataError(f"log writer for {self.path} is already open")
        if self.path.exists() and not self.overwrite:
            raise DataError(f"{self.path} exists already (pass overwrite=True to replace it)")
        parent = self.path.parent
        if not parent.is_dir():
            raise DataError(f"cannot write {self.path}: folder {parent} does not exist")
        self._tmpdir = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", suffix=".partial",
                                             dir=parent))
        target = self._tmpdir / self.path.name
        try:
            self._open_backend(target)
        except BaseException:
            self.abort()
            raise

    def _open_backend(self, target: Path) -> None:
        if self.format == "mcap":
            from mcap.writer import CompressionType, Writer

            choices = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                       "none": CompressionType.NONE}
            name = self.compression or "zstd"
            if name not in choices:
                raise DataError(f"unknown MCAP compression '{name}'; choices: "
                                + ", ".join(choices))
            self._stream = target.open("wb")
            self._backend = Writer(self._stream, compression=choices[name])
            self._backend.start(profile="ros2" if self.encoding == "cdr" else "ros1",
                                library=_LIBRARY)
        elif self.format == "rosbag2":
            from rosbags.rosbag2 import StoragePlugin
            from rosbags.rosbag2 import Writer as Writer2

            plugin = StoragePlugin.MCAP if self.storage == "mcap" else StoragePlugin.SQLITE3
            if self.compression not in (None, "none"):
                raise DataError("rosbag2 logs are written uncompressed")
            self._backend = Writer2(target, version=9, storage_plugin=plugin)
            self._backend.open()
        else:
            from rosbags.rosbag1 import Writer as Writer1

            self._backend = Writer1(target)
            name = self.compression or "none"
            if name != "none":
                formats = {"lz4": Writer1.CompressionFormat.LZ4,
                           "bz2": Writer1.CompressionFormat.BZ2}
                if name not in formats:
                    raise DataError(f"unknown bag compression '{name}'; choices: none, "
                                    + ", ".join(formats))
                self._backend.set_compression(formats[name])
            self._backend.open()

    def close(self) -> None:
        """Finish the log and move it into place."""
        if self._tmpdir is None:
            return
        try:
            if self.format == "mcap":
                self._backend.finish()
                self._stream.close()
            else:
                self._backend.close()
            self._backend = None
            built = self._tmpdir / self.path.name
            if self.path.exists():
                if self.path.is_dir() and not self.path.is_symlink():
                    shutil.rmtree(self.path)
                else:
                    self.path.unlink()
            os.replace(built, self.path)
        except BaseException:
            self.abort()
            raise
        shutil.rmtree(self._tmpdir, ignore_errors=True)
        self._tmpdir = None

    def abort(self) -> None:
        """Drop everything written so far; the target is left untouched."""
        if self._stream is not None:
            try:
                self._stream.close()
            except OSError:
                pass
            self._stream = None
        if self._backend is not None and self.format != "mcap":
            try:
                self._backend.abort()
            except Exception:
                pass
        self._backend = None
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None

    # ------------------------------------------------------------------ writing
    def write(self, topic: str, msgtype: str, stamp_ns: int, msg: Mapping[str, Any]) -> None:
        """Append one message.

        ``msgtype``: ROS 2 name (``sensor_msgs/msg/JointState``). ``stamp_ns``: log (record)
        time [ns]. ``msg``: plain dict of the message fields (see ``messages.py``).
        """
        self.write_raw(topic, msgtype, stamp_ns, self._encoder.encode(msgtype, msg, topic))

    def write_raw(self, topic: str, msgtype: str, stamp_ns: int, data: bytes) -> None:
        """Append one message already serialized in this log's encoding."""
        entry = self._topics.get(topic)
        if entry is None:
            entry = self._add_topic(topic, msgtype)
        elif entry[0] != msgtype:
            raise DataError(f"topic '{topic}' carries {entry[0]}; cannot also write {msgtype}")
        if self.format == "mcap":
            self._backend.add_message(entry[1], stamp_ns, data, stamp_ns)
        else:
            self._backend.write(entry[1], stamp_ns, data)
        self.message_count += 1

    def _add_topic(self, topic: str, msgtype: str) -> tuple[str, Any]:
        if self._backend is None:
            raise DataError(f"log writer for {self.path} is not open (use it in a with block)")
        text, digest = message_definition(msgtype, self.encoding)
        if self.format == "mcap":
            schema_id = self._schema_ids.get(msgtype)
            if schema_id is None:
                schema_id = self._backend.register_schema(
                    name=msgtype if self.encoding == "cdr" else _ros1_name(msgtype),
                    encoding="ros2msg" if self.encoding == "cdr" else "ros1msg",
                    data=text.encode())
                self._schema_ids[msgtype] = schema_id
            handle = self._backend.register_channel(
                topic=topic, message_encoding=self.encoding, schema_id=schema_id,
                metadata={"md5sum": digest} if self.encoding == "ros1" else {})
        elif self.format == "rosbag2":
            handle = self._backend.add_connection(topic, msgtype, msgdef=text, rihs01=digest)
        else:
            handle = self._backend.add_connection(topic, msgtype, msgdef=text, md5sum=digest)
        self._topics[topic] = (msgtype, handle)
        return self._topics[topic]


def _ros1_name(msgtype: str) -> str:
    """``pkg/msg/Name`` -> ``pkg/Name`` (ROS 1 spelling)."""
    parts = msgtype.split("/")
    return f"{parts[0]}/{parts[-1]}" if len(parts) == 3 else msgtype
