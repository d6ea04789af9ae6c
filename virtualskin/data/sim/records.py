"""The simulator's log messages as CDR bytes packed from their values, the bytes of ``messages.Encoder``.

A topic of the simulator always carries one message type on one frame id, so everything in
its CDR payload but the stamp and the numbers is fixed: the encapsulation header, the frame
id's length and bytes, the alignment padding, the zero covariances, a JointState's names.
A record type packs a message with one ``struct`` call (a JointState: its header, then the
three arrays' bytes) instead of building a dictionary for ``Encoder.encode`` to walk; the
bytes are the encoder's (tests/data/sim/test_sim_speed_records.py).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

from virtualskin.data.messages import CDR_LE
from virtualskin.models.conventions import FloatArray

_S_I = struct.Struct("<I")


def _pad(pos: int, align: int) -> int:
    """Padding [bytes] that brings ``pos`` (bytes after the encapsulation header) to ``align``."""
    return -pos % align


def _string_field(text: str, pos: int) -> bytes:
    """A CDR string at ``pos``: its alignment padding, length (with the NUL), bytes, NUL."""
    data = text.encode()
    return b"\0" * _pad(pos, 4) + _S_I.pack(len(data) + 1) + data + b"\0"


def _header(frame_id: str) -> bytes:
    """A ``std_msgs/Header``'s bytes after its stamp (at position 8): the frame id string."""
    return _string_field(frame_id, 8)


class StampedRecord:
    """A message of a fixed layout on one frame id (``WrenchStamped``, ``PointStamped``,
    ``Imu``, ``Odometry``): ``pack(sec, nanosec, *values)`` is its CDR payload. ``values``:
    the message's float64 fields after its header in order, the covariances left out
    (they are zeros). ``extra``: the fixed string fields between the header and the
    values (an Odometry's ``child_frame_id``)."""

    def __init__(self, frame_id: str, values: str, extra: tuple[str, ...] = ()) -> None:
        fixed = _header(frame_id)
        for text in extra:
            fixed += _string_field(text, 8 + len(fixed))
        self._fixed = fixed
        self._struct = struct.Struct(f"<4siI{len(fixed)}s{_pad(8 + len(fixed), 8)}x{values}")

    def pack(self, sec: int, nanosec: int, *values: float) -> bytes:
        """The CDR payload of the message stamped ``sec``, ``nanosec`` with ``values``."""
        return self._struct.pack(CDR_LE, sec, nanosec, self._fixed, *values)


def wrench_record(frame_id: str) -> StampedRecord:
    """``geometry_msgs/msg/WrenchStamped``: values force x y z, torque x y z."""
    return StampedRecord(frame_id, "6d")


def point_record(frame_id: str) -> StampedRecord:
    """``geometry_msgs/msg/PointStamped``: values x y z."""
    return StampedRecord(frame_id, "3d")


def imu_record(frame_id: str) -> StampedRecord:
    """``sensor_msgs/msg/Imu``: values orientation x y z w, angular velocity x y z, linear
    acceleration x y z (the three covariances zero)."""
    return StampedRecord(frame_id, "4d72x3d72x3d72x")


def odometry_record(frame_id: str, child_frame_id: str) -> StampedRecord:
    """``nav_msgs/msg/Odometry``: values position x y z, orientation x y z w, linear x y z,
    angular x y z (the two covariances zero)."""
    return StampedRecord(frame_id, "3d4d288x3d3d288x", (child_frame_id,))


class JointStateRecord:
    """``sensor_msgs/msg/JointState`` on one frame id with fixed ``names``:
    ``pack(sec, nanosec, position, velocity, effort)`` (float64 arrays ``(len(names),)``)
    is its CDR payload."""

    def __init__(self, frame_id: str, names: Sequence[str]) -> None:
        fixed = _header(frame_id)
        fixed += b"\0" * _pad(8 + len(fixed), 4) + _S_I.pack(len(names))
        for name in names:
            fixed += _string_field(name, 8 + len(fixed))
        self.count = len(names)
        pos = 8 + len(fixed)
        gaps = []  # before each array: its count's padding and bytes, its data's padding
        for _ in range(3):
            gap = b"\0" * _pad(pos, 4) + _S_I.pack(self.count)
            if self.count:
                gap += b"\0" * _pad(pos + len(gap), 8)
            gaps.append(gap)
            pos += len(gap) + 8 * self.count
        self._head = struct.Struct(f"<4siI{len(fixed) + len(gaps[0])}s")
        self._fixed = fixed + gaps[0]
        self._gaps = gaps[1], gaps[2]

    def pack(self, sec: int, nanosec: int, position: FloatArray, velocity: FloatArray,
             effort: FloatArray) -> bytes:
        """The CDR payload of the message stamped ``sec``, ``nanosec``."""
        return b"".join((self._head.pack(CDR_LE, sec, nanosec, self._fixed),
                         position.astype("<f8", copy=False).tobytes(), self._gaps[0],
                         velocity.astype("<f8", copy=False).tobytes(), self._gaps[1],
                         effort.astype("<f8", copy=False).tobytes()))


def string_record(text: str) -> bytes:
    """``std_msgs/msg/String``'s CDR payload of ``text``."""
    data = text.encode()
    return CDR_LE + _S_I.pack(len(data) + 1) + data + b"\0"
