"""ROS message codecs: fast wire codecs for the standard types, generic ones through rosbags.

virtualskin reads and writes six standard message types (``STANDARD_TYPES``) in two wire
encodings: ROS 2 CDR (``"cdr"``, little endian) and ROS 1 (``"ros1"``). For those it has
hand-written codecs (``encode`` from plain dicts, ``fast_decoder`` to flat tuples) that are
byte-for-byte equal to rosbags' generated serializers (tested); docs/dataset.md has timings.
Every other type, vendor types included, goes through a rosbags ``Typestore`` built from
the definitions the log carries (``typestore_from_definitions``).

Plain-dict messages mirror the ROS 2 field names: ``{"header": {"stamp": {"sec": 1,
"nanosec": 0}, "frame_id": "base"}, "wrench": {"force": {"x": ...}, ...}}``. A vector or
quaternion may also be given as a sequence in field order (x, y, z[, w]). ROS 1 headers
take an optional ``seq``; ROS 1 ``time`` maps from ``sec``/``nanosec``.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Mapping, Sequence
from functools import cache
from typing import Any, Literal

import numpy as np

from virtualskin.data.vendor import vendor_types
from virtualskin.errors import DataError

Encoding = Literal["cdr", "ros1"]
ENCODINGS: tuple[Encoding, ...] = ("cdr", "ros1")

JOINT_STATE = "sensor_msgs/msg/JointState"
WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"
IMU = "sensor_msgs/msg/Imu"
ODOMETRY = "nav_msgs/msg/Odometry"
POINT_STAMPED = "geometry_msgs/msg/PointStamped"
STRING = "std_msgs/msg/String"
STANDARD_TYPES: tuple[str, ...] = (JOINT_STATE, WRENCH_STAMPED, IMU, ODOMETRY, POINT_STAMPED,
                                   STRING)

CDR_LE = b"\x00\x01\x00\x00"
"""The CDR encapsulation header of a little-endian plain CDR payload."""

# Flat layouts of the fast decoders, in message field order (``FAST_FIELDS[type]`` names each
# value of the tuple a fast decoder returns; JointState is special, see ``fast_decoder``).
_VEC = ("x", "y", "z")
_QUAT = ("x", "y", "z", "w")


def _names(prefix: str, parts: Sequence[str]) -> tuple[str, ...]:
    return tuple(f"{prefix}.{p}" for p in parts)


FAST_FIELDS: dict[str, tuple[str, ...]] = {
    WRENCH_STAMPED: _names("wrench.force", _VEC) + _names("wrench.torque", _VEC),
    POINT_STAMPED: _names("point", _VEC),
    IMU: (_names("orientation", _QUAT) + tuple(f"orientation_covariance[{i}]" for i in range(9))
          + _names("angular_velocity", _VEC)
          + tuple(f"angular_velocity_covariance[{i}]" for i in range(9))
          + _names("linear_acceleration", _VEC)
          + tuple(f"linear_acceleration_covariance[{i}]" for i in range(9))),
    ODOMETRY: (_names("pose.pose.position", _VEC) + _names("pose.pose.orientation", _QUAT)
               + tuple(f"pose.covariance[{i}]" for i in range(36))
               + _names("twist.twist.linear", _VEC) + _names("twist.twist.angular", _VEC)
               + tuple(f"twist.covariance[{i}]" for i in range(36))),
}

_S_I = struct.Struct("<I")
_S_iII = struct.Struct("<iII")
_S_iI = struct.Struct("<iI")
_S_IIII = struct.Struct("<IIII")
_S_6d = struct.Struct("<6d")
_S_3d = struct.Struct("<3d")
_S_37d = struct.Struct("<37d")
_S_85d = struct.Struct("<85d")
_ZEROS9 = (0.0,) * 9
_ZEROS36 = (0.0,) * 36
_PAD = (b"", b"\0", b"\0\0", b"\0\0\0", b"\0\0\0\0", b"\0" * 5, b"\0" * 6, b"\0" * 7)


# --------------------------------------------------------------------------- typestores
@cache
def reference_typestore(encoding: Encoding) -> Any:
    """The rosbags typestore of the standard definitions: ROS 2 Jazzy (cdr) or ROS 1 Noetic,
    with the vendor types virtualskin ships (``vendor.vendor_types``: Unitree unitree_hg)."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY if encoding == "cdr" else Stores.ROS1_NOETIC)
    store.register(vendor_types())
    return store


def message_definition(msgtype: str, encoding: Encoding) -> tuple[str, str]:
    """Concatenated ``.msg`` definition of a type and its hash (RIHS01 for cdr, md5 for ros1)."""
    store = reference_typestore(encoding)
    if msgtype not in store.fielddefs:
        raise DataError(f"message type '{msgtype}' is unknown to the standard {encoding} "
                        f"typestore; standard types: " + ", ".join(STANDARD_TYPES))
    if encoding == "cdr":
        text, _ = store.generate_msgdef(msgtype, ros_version=2)
        return text, store.hash_rihs01(msgtype)
    text, md5 = store.generate_msgdef(msgtype, ros_version=1)
    return text, md5


def typestore_from_definitions(definitions: Mapping[str, tuple[str, str]],
                               encoding: Encoding) -> Any:
    """A typestore holding the types a log defines, falling back on the standard ones.

    ``definitions``: msgtype -> (format, text) with format ``"msg"`` (concatenated ``.msg``
    text, ROS 1 or ROS 2) or ``"idl"``; an empty text means the log carries no definition.
    """
    from rosbags.typesys import Stores, TypesysError, get_types_from_idl, get_types_from_msg
    from rosbags.typesys import get_typestore as _get

    store = _get(Stores.EMPTY)
    typs: dict[str, Any] = {}
    missing: list[str] = []
    for msgtype, (fmt, text) in definitions.items():
        if not text.strip():
            missing.append(msgtype)
            continue
        try:
            if fmt == "idl":
                sep = "=" * 80 + "\n"
                parts = text.split(sep)[1:] if text.startswith(sep + "IDL: ") else [text]
                for part in parts:
                    idl = part.split("\n", 1)[1] if part.startswith("IDL: ") else part
                    typs.update(get_types_from_idl(idl))
            else:
                typs.update(get_types_from_msg(text, msgtype))
        except (TypesysError, ValueError, IndexError) as err:
            raise DataError(f"the log's definition of '{msgtype}' cannot be parsed: {err}"
                            ) from err
    reference = reference_typestore(encoding)
    for msgtype in missing:
        if msgtype not in typs and msgtype in reference.fielddefs:
            typs.update(_closure(reference, msgtype))
    try:
        store.register(typs)
    except TypesysError as err:
        raise DataError(f"the log's message definitions conflict: {err}") from err
    return store


def _closure(store: Any, msgtype: str) -> dict[str, Any]:
    """The fielddefs of a type and of every type it nests."""
    out: dict[str, Any] = {}
    todo = [msgtype]
    while todo:
        name = todo.pop()
        if name in out:
            continue
        out[name] = store.fielddefs[name]
        todo.extend(_nested_names(store.fielddefs[name][1]))
    return out


def _nested_names(fields: Sequence[tuple[str, Any]]) -> list[str]:
    names = []
    for _, desc in fields:
        node, arg = desc
        if node == 2:  # Nodetype.NAME
            names.append(arg)
        elif node in (3, 4):  # ARRAY, SEQUENCE
            sub_node, sub_arg = arg[0]
            if sub_node == 2:
                names.append(sub_arg)
    return names


def same_definition(store_a: Any, store_b: Any, msgtype: str) -> bool:
    """Whether two typestores define ``msgtype`` (and all it nests) field for field alike."""
    seen: set[str] = set()
    todo = [msgtype]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        if name not in store_a.fielddefs or name not in store_b.fielddefs:
            return False
        fields_a = [(n.lower(), d) for n, d in store_a.fielddefs[name][1]]
        fields_b = [(n.lower(), d) for n, d in store_b.fielddefs[name][1]]
        if fields_a != fields_b:
            return False
        todo.extend(_nested_names(store_a.fielddefs[name][1]))
    return True


# --------------------------------------------------------------------------- encoding
def _xyz(value: Any) -> tuple[float, float, float]:
    if type(value) is not tuple and isinstance(value, Mapping):  # a tuple skips the ABC check
        return value["x"], value["y"], value["z"]
    x, y, z = value
    return x, y, z


def _xyzw(value: Any) -> tuple[float, float, float, float]:
    if type(value) is not tuple and isinstance(value, Mapping):
        return value["x"], value["y"], value["z"], value["w"]
    x, y, z, w = value
    return x, y, z, w


def _floats(values: Any, count: int | None = None) -> bytes:
    array = np.asarray(values, dtype="<f8")
    if array.ndim != 1 or (count is not None and array.shape[0] != count):
        raise DataError(f"expected {count or 'a sequence of'} floats, got shape {array.shape}")
    return array.tobytes()


def _cov(msg: Mapping[str, Any], key: str, count: int) -> Sequence[float]:
    value = msg.get(key)
    if value is None:
        return _ZEROS9 if count == 9 else _ZEROS36
    out = tuple(float(v) for v in value)
    if len(out) != count:
        raise DataError(f"field '{key}' needs {count} values, got {len(out)}")
    return out


class Encoder:
    """Serializes plain-dict messages of the standard types to one wire encoding.

    Keeps small caches (the encoded JointState name block, ROS 1 sequence counters per
    topic), so use one encoder per log.
    """

    def __init__(self, encoding: Encoding) -> None:
        if encoding not in ENCODINGS:
            raise DataError(f"unknown encoding '{encoding}'; encodings: " + ", ".join(ENCODINGS))
        self.encoding: Encoding = encoding
        self._names_key: tuple[list[str] | tuple[str, ...], int] | None = None
        self._names_block = b""
        self._seq: dict[str, int] = {}
        self._frames: dict[str, bytes] = {}
        cdr = encoding == "cdr"
        self._encoders: dict[str, Callable[[Mapping[str, Any], str], bytes]] = {
            JOINT_STATE: self._joint_state_cdr if cdr else self._joint_state_ros1,
            WRENCH_STAMPED: self._wrench_cdr if cdr else self._wrench_ros1,
            IMU: self._imu_cdr if cdr else self._imu_ros1,
            ODOMETRY: self._odometry_cdr if cdr else self._odometry_ros1,
            POINT_STAMPED: self._point_cdr if cdr else self._point_ros1,
            STRING: self._string_cdr if cdr else self._string_ros1,
        }

    def encode(self, msgtype: str, msg: Mapping[str, Any], topic: str = "") -> bytes:
        """Wire bytes of ``msg`` (a plain dict of ``msgtype``'s fields)."""
        encoder = self._encoders.get(msgtype)
        try:
            if encoder is not None:
                return encoder(msg, topic)
            return self._generic(msgtype, msg)
        except (KeyError, TypeError, ValueError, struct.error) as err:
            raise DataError(f"cannot encode a {msgtype} message on '{topic}': "
                            f"{type(err).__name__}: {err}") from err

    # ---------------------------------------------------------------- headers
    def _header_cdr(self, header: Mapping[str, Any]) -> bytes:
        stamp = header["stamp"]
        frame_id = header.get("frame_id", "")
        tail = self._frames.get(frame_id)
        if tail is None:  # the frame's length and bytes, once per frame id
            frame = frame_id.encode()
            tail = self._frames[frame_id] = _S_I.pack(len(frame) + 1) + frame + b"\0"
        return _S_iI.pack(stamp["sec"], stamp["nanosec"]) + tail

    def _header_ros1(self, header: Mapping[str, Any], topic: str) -> bytes:
        stamp = header["stamp"]
        frame = header.get("frame_id", "").encode()
        seq = header.get("seq")
        if seq is None:
            seq = self._seq.get(topic, 0)
            self._seq[topic] = seq + 1
        return _S_IIII.pack(seq, stamp["sec"], stamp["nanosec"], len(frame)) + frame

    @staticmethod
    def _string_field_cdr(text: str, pos: int) -> bytes:
        data = text.encode()
        return _PAD[-pos % 4] + _S_I.pack(len(data) + 1) + data + b"\0"

    # ---------------------------------------------------------------- JointState
    def _names_cdr(self, names: list[str] | tuple[str, ...], pos: int) -> bytes:
        key = self._names_key
        if key is not None and key[1] == pos % 4 and key[0] == names:
            return self._names_block
        parts = [_PAD[-pos % 4], _S_I.pack(len(names))]
        pos += len(parts[0]) + 4
        for name in names:
            data = name.encode()
            pad = _PAD[-pos % 4]
            parts += [pad, _S_I.pack(len(data) + 1), data, b"\0"]
            pos += len(pad) + 5 + len(data)
        self._names_block = b"".join(parts)
        self._names_key = (list(names), (pos - len(self._names_block)) % 4)
        return self._names_block

    def _joint_state_cdr(self, msg: Mapping[str, Any], topic: str) -> bytes:
        parts = [self._header_cdr(msg["header"])]
        pos = len(parts[0])
        names = msg.get("name", ())
        block = self._names_cdr(names, pos)
        parts.append(block)
        pos += len(block)
        for key in ("position", "velocity", "effort"):
            values = msg.get(key, ())
            data = _floats(values)
            pad = _PAD[-pos % 4]
            parts += [pad, _S_I.pack(len(data) // 8)]
            pos += len(pad) + 4
            if data:
                pad = _PAD[-pos % 8]
                parts += [pad, data]
                pos += len(pad) + len(data)
        return CDR_LE + b"".join(parts)

    def _joint_state_ros1(self, msg: Mapping[str, Any], topic: str) -> bytes:
        names = msg.get("name", ())
        key = self._names_key
        if key is None or key[0] != names:
            encoded = [n.encode() for n in names]
            self._names_block = _S_I.pack(len(encoded)) + b"".join(
                _S_I.pack(len(e)) + e for e in encoded)
            self._names_key = (list(names), 0)
        parts = [self._header_ros1(msg["header"], topic), self._names_block]
        for key_ in ("position", "velocity", "effort"):
            data = _floats(msg.get(key_, ()))
            parts += [_S_I.pack(len(data) // 8), data]
        return b"".join(parts)

    # ---------------------------------------------------------------- fixed layouts
    def _wrench_values(self, msg: Mapping[str, Any]) -> bytes:
        wrench = msg["wrench"]
        return _S_6d.pack(*_xyz(wrench["force"]), *_xyz(wrench["torque"]))

    def _wrench_cdr(self, msg: Mapping[str, Any], topic: str) -> bytes:
        header = self._header_cdr(msg["header"])
        return CDR_LE + header + _PAD[-len(header) % 8] + self._wrench_values(msg)

    def _wrench_ros1(self, msg: Mapping[str, Any], topic: str) -> bytes:
        return self._header_ros1(msg["header"], topic) + self._wrench_values(msg)

    def _point_cdr(self, msg: Mapping[str, Any], topic: str) -> bytes:
        header = self._header_cdr(msg["header"])
        return CDR_LE + header + _PAD[-len(header) % 8] + _S_3d.pack(*_xyz(msg["point"]))

    def _point_ros1(self, msg: Mapping[str, Any], topic: str) -> bytes:
        return self._header_ros1(msg["header"], topic) + _S_3d.pack(*_xyz(msg["point"]))

    def _imu_values(self, msg: Mapping[str, Any]) -> bytes:
        return _S_37d.pack(
            *_xyzw(msg["orientation"]), *_cov(msg, "orientation_covariance", 9),
            *_xyz(msg["angular_velocity"]), *_cov(msg, "angular_velocity_covariance", 9),
            *_xyz(msg["linear_acceleration"]), *_cov(msg, "linear_acceleration_covariance", 9))

    def _imu_cdr(self, msg: Mapping[str, Any], topic: str) -> bytes:
        header = self._header_cdr(msg["header"])
        return CDR_LE + header + _PAD[-len(header) % 8] + self._imu_values(msg)

    def _imu_ros1(self, msg: Mapping[str, Any], topic: str) -> bytes:
        return self._header_ros1(msg["header"], topic) + self._imu_values(msg)

    def _odometry_values(self, msg: Mapping[str, Any]) -> bytes:
        pose, twist = msg["pose"], msg["twist"]
        return _S_85d.pack(
            *_xyz(pose["pose"]["position"]), *_xyzw(pose["pose"]["orientation"]),
            *_cov(pose, "covariance", 36),
            *_xyz(twist["twist"]["linear"]), *_xyz(twist["twist"]["angular"]),
            *_cov(twist, "covariance", 36))

    def _odometry_cdr(self, msg: Mapping[str, Any], topic: str) -> bytes:
        header = self._header_cdr(msg["header"])
        child = self._string_field_cdr(msg.get("child_frame_id", ""), len(header))
        pos = len(header) + len(child)
        return CDR_LE + header + child + _PAD[-pos % 8] + self._odometry_values(msg)

    def _odometry_ros1(self, msg: Mapping[str, Any], topic: str) -> bytes:
        child = msg.get("child_frame_id", "").encode()
        return (self._header_ros1(msg["header"], topic) + _S_I.pack(len(child)) + child
                + self._odometry_values(msg))

    def _string_cdr(self, msg: Mapping[str, Any], topic: str) -> bytes:
        data = msg["data"].encode()
        return CDR_LE + _S_I.pack(len(data) + 1) + data + b"\0"

    def _string_ros1(self, msg: Mapping[str, Any], topic: str) -> bytes:
        data = msg["data"].encode()
        return _S_I.pack(len(data)) + data

    # ---------------------------------------------------------------- any other type
    def _generic(self, msgtype: str, msg: Mapping[str, Any]) -> bytes:
        store = reference_typestore(self.encoding)
        if msgtype not in store.fielddefs:
            raise DataError(f"message type '{msgtype}' is unknown to the standard "
                            f"{self.encoding} typestore")
        obj = dict_to_message(store, msgtype, msg)
        if self.encoding == "cdr":
            return bytes(store.serialize_cdr(obj, msgtype, little_endian=True))
        return bytes(store.serialize_ros1(obj, msgtype))


def dict_to_message(store: Any, msgtype: str, value: Mapping[str, Any]) -> Any:
    """A rosbags message object of ``msgtype`` from a plain dict (missing fields: zero)."""
    from rosbags.serde.utils import ndtype  # type: ignore[attr-defined]

    kwargs: dict[str, Any] = {}
    for name, desc in store.fielddefs[msgtype][1]:
        given = value.get(name) if isinstance(value, Mapping) else None
        node, arg = desc
        if node == 1:  # BASE
            base = arg[0]
            kwargs[name] = ("" if base == "string" else False if base == "bool" else 0
                            ) if given is None else given
        elif node == 2:  # NAME
            kwargs[name] = dict_to_message(store, arg, given or {})
        else:
            (sub_node, sub_arg), length = arg
            items = list(given) if given is not None else []
            if node == 3 and not items:  # fixed ARRAY left out: zeros
                items = [None] * length
            if sub_node == 1 and sub_arg[0] != "string":
                kwargs[name] = np.array([0 if v is None else v for v in items],
                                        dtype=ndtype(sub_arg[0]))
            elif sub_node == 1:
                kwargs[name] = ["" if v is None else v for v in items]
            else:
                kwargs[name] = [dict_to_message(store, sub_arg, v or {}) for v in items]
    return store.types[msgtype](**kwargs)


# --------------------------------------------------------------------------- fast decoding
FastDecoded = tuple[int | None, Any]
"""(header stamp [ns] or None when the type has no header, values) of one message."""


def fast_decoder(msgtype: str, encoding: Encoding) -> Callable[[Any], FastDecoded] | None:
    """A decoder of the standard type's wire bytes, or None for other types.

    Values: a tuple of floats laid out as ``FAST_FIELDS[msgtype]``; for JointState a tuple
    ``(names, position, velocity, effort)`` (names a tuple of str, the rest float arrays);
    for String the ``str``. A stamp of 0 means the header stamp was not set.
    Big-endian CDR payloads raise ``ValueError`` (use the generic path).
    """
    table = _FAST_CDR if encoding == "cdr" else _FAST_ROS1
    factory = table.get(msgtype)
    return factory() if factory is not None else None


def _check_le(data: Any) -> None:
    if data[1] != 1:
        raise ValueError("big-endian CDR payload")


def _cdr_stamp(data: Any) -> tuple[int, int]:
    """Header stamp [ns] and the payload-relative position after the header (CDR)."""
    _check_le(data)
    sec, nanosec, length = _S_iII.unpack_from(data, 4)
    return sec * 1_000_000_000 + nanosec, 12 + length


def _fixed_cdr(layout: struct.Struct) -> Callable[[], Callable[[Any], FastDecoded]]:
    def factory() -> Callable[[Any], FastDecoded]:
        def decode(data: Any) -> FastDecoded:
            stamp, pos = _cdr_stamp(data)
            return stamp, layout.unpack_from(data, 4 + pos + (-pos % 8))
        return decode
    return factory


def _fixed_ros1(layout: struct.Struct) -> Callable[[], Callable[[Any], FastDecoded]]:
    def factory() -> Callable[[Any], FastDecoded]:
        def decode(data: Any) -> FastDecoded:
            _, sec, nanosec, length = _S_IIII.unpack_from(data, 0)
            return sec * 1_000_000_000 + nanosec, layout.unpack_from(data, 16 + length)
        return decode
    return factory


def _odometry_cdr() -> Callable[[Any], FastDecoded]:
    def decode(data: Any) -> FastDecoded:
        stamp, pos = _cdr_stamp(data)
        pos += -pos % 4
        (length,) = _S_I.unpack_from(data, 4 + pos)
        pos += 4 + length
        return stamp, _S_85d.unpack_from(data, 4 + pos + (-pos % 8))
    return decode


def _odometry_ros1() -> Callable[[Any], FastDecoded]:
    def decode(data: Any) -> FastDecoded:
        _, sec, nanosec, length = _S_IIII.unpack_from(data, 0)
        pos = 16 + length
        (length,) = _S_I.unpack_from(data, pos)
        return sec * 1_000_000_000 + nanosec, _S_85d.unpack_from(data, pos + 4 + length)
    return decode


def _string_cdr() -> Callable[[Any], FastDecoded]:
    def decode(data: Any) -> FastDecoded:
        _check_le(data)
        (length,) = _S_I.unpack_from(data, 4)
        return None, bytes(data[8:8 + max(length - 1, 0)]).decode()
    return decode


def _string_ros1() -> Callable[[Any], FastDecoded]:
    def decode(data: Any) -> FastDecoded:
        (length,) = _S_I.unpack_from(data, 0)
        return None, bytes(data[4:4 + length]).decode()
    return decode


def _joint_state_cdr() -> Callable[[Any], FastDecoded]:
    cache: list[Any] = [b"", ()]  # encoded name block (from its count on), decoded names

    def decode(data: Any) -> FastDecoded:
        stamp, pos = _cdr_stamp(data)
        view = memoryview(data)[4:]
        pos += -pos % 4
        block = cache[0]
        if block and view[pos:pos + len(block)] == block:
            names = cache[1]
            pos += len(block)
        else:
            start = pos
            (count,) = _S_I.unpack_from(view, pos)
            pos += 4
            decoded = []
            for _ in range(count):
                pos += -pos % 4
                (length,) = _S_I.unpack_from(view, pos)
                decoded.append(bytes(view[pos + 4:pos + 3 + length]).decode())
                pos += 4 + length
            names = tuple(decoded)
            cache[0], cache[1] = bytes(view[start:pos]), names
        arrays = []
        for _ in range(3):
            pos += -pos % 4
            (count,) = _S_I.unpack_from(view, pos)
            pos += 4
            if count:
                pos += -pos % 8
                arrays.append(np.frombuffer(view, "<f8", count, pos))
                pos += 8 * count
            else:
                arrays.append(_EMPTY)
        return stamp, (names, arrays[0], arrays[1], arrays[2])
    return decode


_EMPTY = np.zeros(0)


def _joint_state_ros1() -> Callable[[Any], FastDecoded]:
    cache: list[Any] = [b"", ()]

    def decode(data: Any) -> FastDecoded:
        view = memoryview(data)
        _, sec, nanosec, length = _S_IIII.unpack_from(view, 0)
        pos = 16 + length
        block = cache[0]
        if block and view[pos:pos + len(block)] == block:
            names = cache[1]
            pos += len(block)
        else:
            start = pos
            (count,) = _S_I.unpack_from(view, pos)
            pos += 4
            decoded = []
            for _ in range(count):
                (length,) = _S_I.unpack_from(view, pos)
                decoded.append(bytes(view[pos + 4:pos + 4 + length]).decode())
                pos += 4 + length
            names = tuple(decoded)
            cache[0], cache[1] = bytes(view[start:pos]), names
        arrays = []
        for _ in range(3):
            (count,) = _S_I.unpack_from(view, pos)
            pos += 4
            arrays.append(np.frombuffer(view, "<f8", count, pos) if count else _EMPTY)
            pos += 8 * count
        return sec * 1_000_000_000 + nanosec, (names, arrays[0], arrays[1], arrays[2])
    return decode


_FAST_CDR: dict[str, Callable[[], Callable[[Any], FastDecoded]]] = {
    JOINT_STATE: _joint_state_cdr,
    WRENCH_STAMPED: _fixed_cdr(_S_6d),
    POINT_STAMPED: _fixed_cdr(_S_3d),
    IMU: _fixed_cdr(_S_37d),
    ODOMETRY: _odometry_cdr,
    STRING: _string_cdr,
}
_FAST_ROS1: dict[str, Callable[[], Callable[[Any], FastDecoded]]] = {
    JOINT_STATE: _joint_state_ros1,
    WRENCH_STAMPED: _fixed_ros1(_S_6d),
    POINT_STAMPED: _fixed_ros1(_S_3d),
    IMU: _fixed_ros1(_S_37d),
    ODOMETRY: _odometry_ros1,
    STRING: _string_ros1,
}
