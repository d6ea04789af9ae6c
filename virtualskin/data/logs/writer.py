"""LogWriter: writes robot logs as MCAP, ROS 2 bag folders or ROS 1 bags, atomically.

The standard types are serialized by the hand-written codecs of ``messages.py`` and handed
to the format's backend (``BACKENDS``: the ``mcap`` library for MCAP, rosbags' writers for
bags); any other type known to the standard typestore goes through rosbags' serializer.

Output appears only on a successful close: everything is written under a temporary
folder next to the target (owner-tagged, ``files.temp_dir``) and swapped into place
(``files.move_into_place``); an exception (KeyboardInterrupt too) removes it. Every log
carries a mark that it was written by virtualskin (``LOG_MARKER``: an MCAP metadata record,
a rosbag2 ``custom_data`` entry, a ROS 1 bag connection; docs/simulate.md), and
``overwrite`` replaces only a log that carries it.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

from virtualskin import __version__
from virtualskin.data.logs.backends import BACKENDS
from virtualskin.data.logs.bag import BagSink
from virtualskin.data.logs.base import MessageSink, WriteOptions
from virtualskin.data.logs.mcap import McapSink
from virtualskin.data.logs.reader import detect_format
from virtualskin.data.logs.rosbag2 import STORAGES, Rosbag2Sink
from virtualskin.data.messages import Encoder, Encoding, message_definition
from virtualskin.errors import DataError
from virtualskin.files import (
    Marker,
    OutputError,
    check_output,
    filesystem_error,
    move_into_place,
    temp_dir,
)

LogFormat = Literal["mcap", "rosbag2", "bag"]
"""A key of ``BACKENDS``."""

_SUFFIXES: dict[str, LogFormat] = {".mcap": "mcap", ".bag": "bag", "": "rosbag2"}


MARKED: dict[str, Callable[[Path], bool]] = {
    "mcap": McapSink.marked, "rosbag2": Rosbag2Sink.marked, "bag": BagSink.marked}
"""Per log format, the test of the mark virtualskin's writer leaves (docs/simulate.md)."""


def written_by_virtualskin(path: Path) -> bool:
    """Whether the log at ``path`` (any format) carries virtualskin's mark."""
    return MARKED[detect_format(path)](path)


LOG_MARKER = Marker("log", "virtualskin mark: MCAP metadata 'virtualskin', rosbag2 "
                    "custom_data 'virtualskin' or a bag connection /virtualskin/writer",
                    written_by_virtualskin)
"""What ``LogWriter(overwrite=True)`` (``vskin simulate --overwrite``) may replace."""


def _storage_error(err: OSError | sqlite3.Error, path: Path) -> OutputError:
    """A file-system error while writing ``path`` (a full disk reaches rosbag2's sqlite3
    storage as ``sqlite3.OperationalError``) as one ``OutputError``."""
    if isinstance(err, OSError):
        return filesystem_error(err, f"write log {path}")
    return OutputError(f"cannot write log {path}: {err}")


def format_from_suffix(path: Path) -> LogFormat:
    """The log format a target name implies: ``.mcap``, ``.bag``, or a bag folder (no suffix)."""
    fmt = _SUFFIXES.get(path.suffix)
    if fmt is None:
        raise DataError(f"cannot tell the log format from '{path.name}'; name it *.mcap, *.bag "
                        "or a folder (ROS 2 bag), or pass format= one of " + ", ".join(BACKENDS))
    return fmt


class LogWriter:
    """Writes one log; use it as a context manager.

    ``path``: target file (mcap, bag) or folder (rosbag2). ``format``: a key of
    ``BACKENDS``, ``"mcap"``, ``"rosbag2"`` or ``"bag"`` (default: from the suffix).
    ``encoding``: message wire encoding of an MCAP file, ``"cdr"`` (ROS 2, default) or
    ``"ros1"``; rosbag2 is always cdr and bag always ros1. ``storage``: rosbag2 storage
    plugin, ``"mcap"`` or ``"sqlite3"``. ``compression``: MCAP chunk compression ``"zstd"``
    (default), ``"lz4"`` or ``"none"``; bag chunk compression ``"none"`` (default), ``"lz4"``
    or ``"bz2"``. ``overwrite``: replace an existing target on close instead of refusing;
    only a log that virtualskin wrote (``LOG_MARKER``) is replaced. ``inputs``: the files
    the caller reads meanwhile (robot config, URDF, scenario), which the log may not
    replace or lie in.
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
        inputs: Sequence[str | os.PathLike[str]] = (),
    ) -> None:
        self.path = Path(path)
        self.inputs = tuple(inputs)
        self.format: LogFormat = format or format_from_suffix(self.path)
        backend = BACKENDS.get(self.format)
        if backend is None:
            raise DataError(f"unknown log format '{self.format}'; formats: "
                            + ", ".join(BACKENDS))
        wire: Encoding = backend.encoding or encoding or "cdr"
        if encoding is not None and encoding != wire:
            raise DataError(f"a {self.format} log holds {wire} messages, not {encoding}")
        if storage not in STORAGES:
            raise DataError(f"unknown rosbag2 storage '{storage}'; storages: "
                            + ", ".join(STORAGES))
        self.encoding: Encoding = wire
        self.storage = storage
        self.compression = compression
        self.overwrite = overwrite
        self.message_count = 0
        self._encoder = Encoder(wire)
        self._topics: dict[str, tuple[str, Any]] = {}
        self._tmpdir: Path | None = None
        self._target = self.path
        self._sink: MessageSink | None = None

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
        parent = self.path.parent
        if not parent.is_dir():
            raise DataError(f"cannot write {self.path}: folder {parent} does not exist")
        self._target = check_output(self.path, LOG_MARKER, overwrite=self.overwrite,
                                    inputs=self.inputs)
        try:
            self._tmpdir = temp_dir(self._target)
        except OSError as err:
            raise filesystem_error(err, f"write log {self.path}") from err
        target = self._tmpdir / self._target.name
        options = WriteOptions(self.encoding, self.storage, self.compression)
        with self._aborting():
            self._sink = BACKENDS[self.format].create(target, options)

    def close(self) -> None:
        """Finish the log and move it into place."""
        if self._tmpdir is None:
            return
        with self._aborting():
            if self._sink is not None:
                self._sink.mark({"writer": "virtualskin", "version": __version__})
                self._sink.finish()
            self._sink = None
            move_into_place(self._tmpdir / self._target.name, self._target)
        shutil.rmtree(self._tmpdir, ignore_errors=True)
        self._tmpdir = None

    @contextmanager
    def _aborting(self) -> Iterator[None]:
        """Any exception in the block drops what was written (``abort``) and goes on; a
        storage error (``OSError``, ``sqlite3.Error``) as one ``OutputError`` naming the log."""
        try:
            yield
        except (OSError, sqlite3.Error) as err:
            self.abort()
            raise _storage_error(err, self.path) from err
        except BaseException:
            self.abort()
            raise

    def abort(self) -> None:
        """Drop everything written so far; the target is left untouched."""
        if self._sink is not None:
            self._sink.abort()
            self._sink = None
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None

    # ------------------------------------------------------------------ writing
    def write(self, topic: str, msgtype: str, stamp_ns: int, msg: Mapping[str, Any]) -> None:
        """Append one message.

        ``msgtype``: ROS 2 name (``sensor_msgs/msg/JointState``). ``stamp_ns``: log (record)
        time [ns]. ``msg``: plain dict of the message fields (see ``messages.py``).
        """
        data = self._encoder.encode(msgtype, msg, topic)
        entry = self._topics.get(topic)
        sink = self._sink
        if entry is None or entry[0] != msgtype or sink is None:
            self.write_raw(topic, msgtype, stamp_ns, data)  # a new topic, or the error
            return
        try:
            sink.write(entry[1], stamp_ns, data)
        except (OSError, sqlite3.Error) as err:
            raise _storage_error(err, self.path) from err
        self.message_count += 1

    def write_raw(self, topic: str, msgtype: str, stamp_ns: int, data: bytes) -> None:
        """Append one message already serialized in this log's encoding; ``stamp_ns`` [ns]."""
        handle = self.topic(topic, msgtype)
        try:
            self._sink.write(handle, stamp_ns, data)  # type: ignore[union-attr]
        except (OSError, sqlite3.Error) as err:
            raise _storage_error(err, self.path) from err
        self.message_count += 1

    def topic(self, topic: str, msgtype: str) -> Any:
        """The handle of ``topic`` carrying ``msgtype`` for ``write_records``; a new topic is
        registered now (``write`` and ``write_raw`` register one at its first message)."""
        sink = self._sink
        if sink is None:
            raise DataError(f"log writer for {self.path} is not open (use it in a with block)")
        entry = self._topics.get(topic)
        if entry is None:
            text, digest = message_definition(msgtype, self.encoding)
            entry = self._topics[topic] = (msgtype, sink.add_topic(topic, msgtype, text, digest))
        elif entry[0] != msgtype:
            raise DataError(f"topic '{topic}' carries {entry[0]}; cannot also write {msgtype}")
        return entry[1]

    def write_records(self, stamp_ns: int, records: Sequence[tuple[Any, bytes]]) -> None:
        """Append messages already serialized in this log's encoding, in order, all at log
        time ``stamp_ns`` [ns]: ``(handle, data)`` pairs, the handles from ``topic``."""
        sink = self._sink
        if sink is None:
            raise DataError(f"log writer for {self.path} is not open (use it in a with block)")
        try:
            sink.write_many(stamp_ns, records)
        except (OSError, sqlite3.Error) as err:
            raise _storage_error(err, self.path) from err
        self.message_count += len(records)
