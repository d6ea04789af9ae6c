"""LogReader: a log of any supported format opened for streaming, its messages raw or decoded.

``open_log(path)`` tells the format from the content (MCAP magic, ``#ROSBAG V2.0``, a folder
with ``metadata.yaml``, an SQLite file), not from the suffix, and returns a ``LogReader``
whose ``messages()`` streams ``RawMessage`` records in file order (MCAP, broken bags) or log
time order (indexed bags, sqlite3), with constant memory. ``decode()`` turns one into a
rosbags message object, with types built from the definitions the log carries, so vendor
types decode as well as standard ones.

A truncated log raises ``TruncatedLogError`` when opened, saying how far it is readable,
unless ``salvage=True``, which reads the readable part (``reader.truncation`` says what was
lost).
"""

from __future__ import annotations

from collections.abc import Collection, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from virtualskin.data.logs import bag, mcap, rosbag2
from virtualskin.data.logs.backends import BACKENDS
from virtualskin.data.logs.base import (
    GROUP_MESSAGES,
    DecodedMessage,
    MessageSource,
    RawMessage,
    TopicInfo,
    Truncation,
    group_messages,
)
from virtualskin.data.messages import Encoding, typestore_from_definitions
from virtualskin.errors import DataError


@dataclass(frozen=True)
class TopicStats:
    """Counts and log-time span [ns] of one topic, from a full pass."""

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
    """What ``vskin inspect`` prints: topics, types, counts, rates, time span [ns]."""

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
    """The ``BACKENDS`` key of the log at ``path``, from its content; DataError if none."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"log {path} does not exist")
    if path.is_dir():
        if (path / rosbag2.METADATA).is_file():
            return "rosbag2"
        raise DataError(f"folder {path} is not a ROS 2 bag (it has no {rosbag2.METADATA})")
    if path.name == rosbag2.METADATA:
        return "rosbag2"
    with path.open("rb") as stream:
        head = stream.read(16)
    if not head:
        raise DataError(f"log {path} is empty")
    if head.startswith(mcap.MAGIC):
        return "mcap"
    if head.startswith(bag.MAGIC):
        return "bag"
    if head.startswith(b"#ROSBAG V"):
        version = head.split(b"\n")[0].decode(errors="replace")
        raise DataError(f"{path} is a ROS 1 bag of an unsupported version ({version}); "
                        "only V2.0 is supported")
    if head.startswith(rosbag2.SQLITE_MAGIC):
        return "rosbag2"
    raise DataError(f"{path} is not a log virtualskin reads (not MCAP, ROS 1 bag or "
                    f"ROS 2 bag); it starts with {head[:8]!r}")


def open_log(path: str | Path, *, salvage: bool = False) -> LogReader:
    """Open a log of any supported format (see the module docstring)."""
    path = Path(path)
    fmt = detect_format(path)
    return LogReader(path, fmt, BACKENDS[fmt].open(path, salvage))


# --------------------------------------------------------------------------- the reader


class LogReader:
    """A log opened for streaming; use as a context manager (``with open_log(p) as log``)."""

    def __init__(self, path: Path, fmt: str, source: MessageSource) -> None:
        self.path = path
        self.format = fmt
        self._source = source
        self._stores: dict[str, Any] = {}

    def __enter__(self) -> LogReader:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Release files."""
        self._source.close()

    @property
    def topics(self) -> dict[str, TopicInfo]:
        """Topics by name (known at open)."""
        return self._source.topics

    @property
    def truncation(self) -> Truncation | None:
        """Set when the log is truncated or damaged (at open, or once ``messages`` hit it)."""
        return self._source.truncation

    @property
    def warnings(self) -> list[str]:
        """What reading noticed that does not stop it (e.g. counts that differ from a ROS 2
        bag's metadata.yaml); complete after a full pass of ``messages``."""
        return list(self._source.warnings)

    @property
    def progress(self) -> float:
        """Fraction of the log read so far by ``messages``, in [0, 1]."""
        return self._source.progress()

    def messages(self, topics: Collection[str] | None = None) -> Iterator[RawMessage]:
        """Stream raw messages of ``topics`` (all when None).

        Raises ``TruncatedLogError`` at damage unless the log was opened with salvage.
        """
        wanted = None if topics is None else set(topics)
        return self._source.messages(wanted)

    def message_groups(self, topics: Collection[str] | None = None
                       ) -> Iterator[tuple[int, dict[str, list[Any]]]]:
        """The messages of ``topics`` (all when None) in groups: (messages read, per topic
        [msgtype, encoding, log times [ns], data]). Each topic's messages keep the order of
        ``messages``; topics are not interleaved within a group. A source that reads in
        chunks (MCAP) groups a chunk at a time; others every ``GROUP_MESSAGES``."""
        wanted = None if topics is None else set(topics)
        native = getattr(self._source, "message_groups", None)
        if native is not None:
            yield from native(wanted)
            return
        yield from group_messages(self._source.messages(wanted), GROUP_MESSAGES)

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
        from rosbags.typesys.msg import normalize_msgtype

        store = self.typestore(raw.encoding)
        msgtype = raw.msgtype
        if msgtype not in store.types:  # rosbags spells pkg/srv/Name as pkg/srv/msg/Name
            msgtype = str(normalize_msgtype(msgtype))
        if msgtype not in store.types:
            raise DataError(f"{self.path}: the log carries no definition of '{raw.msgtype}' "
                            f"(topic {raw.topic}) and it is not a standard type")
        try:
            if raw.encoding == "cdr":
                return store.deserialize_cdr(raw.data, msgtype)
            return store.deserialize_ros1(raw.data, msgtype)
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
