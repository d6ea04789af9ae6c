"""Vectorized decoding of a batch of standard messages: one ``np.frombuffer`` over their stacked wire bytes.

A topic's messages of a standard type (``messages.STANDARD_TYPES`` but String) nearly always
share one wire layout: the same frame id length, the same joint names, the same array
counts. ``batch_decoder(msgtype, encoding)`` returns a function that reads the layout of a
batch's first message (the field offsets of ``messages.fast_decoder``), checks that every
message of the batch has it (equal length, equal bytes in every length and count field and
in the joint names, a little-endian CDR header), and then reads every number of the batch
at once through a structured dtype over the joined bytes. When the layout varies within the
batch it returns None, and the caller decodes the batch message by message: the two give
bitwise the same numbers (tested against rosbags). The layout rule is in
docs/performance.md, "convert".
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from virtualskin.data.messages import (
    FAST_FIELDS,
    IMU,
    JOINT_STATE,
    ODOMETRY,
    POINT_STAMPED,
    WRENCH_STAMPED,
    Encoding,
)

_U32 = struct.Struct("<I")


@dataclass(frozen=True)
class VectorBatch:
    """Numbers of a batch of fixed-size standard messages.

    ``stamps_ns``: (n,) header stamps [ns] (0: not set); ``values``: (n, k) the numbers of
    each message in the order ``FAST_FIELDS[msgtype]`` names them.
    """

    stamps_ns: np.ndarray
    values: np.ndarray


@dataclass(frozen=True)
class JointBatch:
    """A batch of JointState messages sharing one name list.

    ``stamps_ns``: (n,) header stamps [ns]; ``names``: the joint names, in message order;
    ``position``, ``velocity``, ``effort``: (n, count of each) in message order.
    """

    stamps_ns: np.ndarray
    names: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray


Batch = VectorBatch | JointBatch
BatchDecoder = Callable[[Sequence[Any]], Batch | None]
"""Wire bytes of n messages of one topic -> their batch, or None when the layout varies."""


@dataclass(frozen=True)
class _Layout:
    """Where the numbers of one message lie: its ``size`` [bytes], the byte ranges that fix
    the layout (``structure``), the stamp's seconds code (``sec``: ``<i4`` CDR, ``<u4`` ROS 1)
    and ``fields``: (name, offset, count) of float64 runs."""

    size: int
    structure: tuple[tuple[int, int], ...]
    sec: str
    fields: tuple[tuple[str, int, int], ...]
    names: tuple[str, ...] = ()


class _Cursor:
    """Walks one message's bytes, noting the structure ranges (length and count fields)."""

    def __init__(self, data: Any, cdr: bool) -> None:
        self.data = data
        self.cdr = cdr
        self.base = 4 if cdr else 0  # CDR aligns from the end of the encapsulation header
        self.pos = self.base
        self.structure: list[tuple[int, int]] = []

    def align(self, size: int) -> None:
        if self.cdr:
            self.pos += -(self.pos - self.base) % size

    def count(self) -> int:
        """A uint32 length or count field (structure)."""
        self.align(4)
        (value,) = _U32.unpack_from(self.data, self.pos)
        self.structure.append((self.pos, self.pos + 4))
        self.pos += 4
        return int(value)

    def string(self) -> bytes:
        """A string: its length is structure, its bytes are not."""
        length = self.count()
        text = bytes(self.data[self.pos:self.pos + length])
        self.pos += length
        return text[:-1] if self.cdr else text  # CDR counts the terminating NUL

    def header(self) -> None:
        """std_msgs/Header: (ROS 1: seq) stamp sec, nanosec, frame_id."""
        if not self.cdr:
            self.pos += 4  # seq
        self.pos += 8
        self.string()

    def floats(self, count: int) -> int:
        """Offset of ``count`` float64 values, which it passes."""
        self.align(8)
        start = self.pos
        self.pos += 8 * count
        return start


def _fixed_plan(count: int, child: bool) -> Callable[[Any, bool], _Layout]:
    def plan(data: Any, cdr: bool) -> _Layout:
        cur = _Cursor(data, cdr)
        cur.header()
        if child:
            cur.string()  # child_frame_id
        start = cur.floats(count)
        return _Layout(cur.pos, tuple(cur.structure), "<i4" if cdr else "<u4",
                       (("values", start, count),))
    return plan


def _joint_plan(data: Any, cdr: bool) -> _Layout:
    cur = _Cursor(data, cdr)
    cur.header()
    cur.align(4)
    names_start = cur.pos
    names = tuple(cur.string().decode() for _ in range(cur.count()))
    structure = [*cur.structure, (names_start, cur.pos)]  # the names, byte for byte
    fields = []
    for role in ("position", "velocity", "effort"):
        cur.structure = []
        count = cur.count()
        structure.extend(cur.structure)
        fields.append((role, cur.floats(count) if count else cur.pos, count))
    return _Layout(cur.pos, tuple(structure), "<i4" if cdr else "<u4", tuple(fields), names)


_PLANS: dict[str, Callable[[Any, bool], _Layout]] = {
    WRENCH_STAMPED: _fixed_plan(len(FAST_FIELDS[WRENCH_STAMPED]), False),
    POINT_STAMPED: _fixed_plan(len(FAST_FIELDS[POINT_STAMPED]), False),
    IMU: _fixed_plan(len(FAST_FIELDS[IMU]), False),
    ODOMETRY: _fixed_plan(len(FAST_FIELDS[ODOMETRY]), True),
    JOINT_STATE: _joint_plan,
}
BATCH_TYPES: tuple[str, ...] = tuple(_PLANS)
"""The standard types decoded in batches (String stays per message: its length varies)."""


def batch_decoder(msgtype: str, encoding: Encoding) -> BatchDecoder | None:
    """The batch decoder of a standard type in one wire encoding, or None for other types."""
    plan = _PLANS.get(msgtype)
    if plan is None:
        return None
    cdr = encoding == "cdr"
    joints = msgtype == JOINT_STATE

    def decode(datas: Sequence[Any]) -> Batch | None:
        if not datas:
            return None
        first = datas[0]
        size = len(first)
        try:
            if cdr and (size < 4 or first[1] != 1):
                return None  # big endian: the generic path
            layout = plan(first, cdr)
        except (struct.error, IndexError, UnicodeDecodeError):
            return None  # the per-message path says what is wrong
        if layout.size > size or any(len(d) != size for d in datas):
            return None
        joined = b"".join(datas)
        rows = np.frombuffer(joined, np.uint8).reshape(len(datas), size)
        columns = np.concatenate([np.arange(a, b) for a, b in layout.structure]
                                 + ([np.array([1])] if cdr else []))
        if columns.size and not (rows[:, columns] == rows[0, columns]).all():
            return None
        names = ["sec", "nanosec"] + [name for name, _, count in layout.fields if count]
        formats: list[Any] = [layout.sec, "<u4"] + [("<f8", (count,)) for _, _, count
                                                    in layout.fields if count]
        offsets = [4, 8] + [offset for _, offset, count in layout.fields if count]
        record = np.frombuffer(joined, np.dtype({"names": names, "formats": formats,
                                                 "offsets": offsets, "itemsize": size}))
        stamps = record["sec"].astype(np.int64) * 1_000_000_000 + record["nanosec"]
        if not joints:
            return VectorBatch(stamps, np.ascontiguousarray(record["values"]))
        arrays = [np.ascontiguousarray(record[name]) if count
                  else np.zeros((len(datas), 0)) for name, _, count in layout.fields]
        return JointBatch(stamps, layout.names, arrays[0], arrays[1], arrays[2])

    return decode
