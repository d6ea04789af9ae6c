"""Topic maps: which topic and which message fields feed each group of dataset columns.

A dataset's columns come in streams (``StreamSpec``): the joint states, each F/T sensor,
the IMU, the base odometry and the ``/truth/*`` topics. By default each reads the topic the
robot config names, in its standard message type. A topic map (TOML, ``docs/dataset.md``)
points a stream at another topic and, for any message type whose definition the log
carries, at fields by path::

    [joints]
    topic = "/lowstate"
    names = ["left_hip_pitch_joint", ...]      # order of the array entries
    position = "motor_state[*].q"
    velocity = "motor_state[*].dq"
    effort = "motor_state[*].tau_est"

A path is dot-separated field names, each optionally indexed: ``[i]`` (one element),
``[*]`` (all elements, in order) or ``[a:b]`` (a slice). It may end at a number, an array
of numbers, or a message of numbers (``Vector3`` gives x, y, z; ``Quaternion`` x, y, z, w).
A list of paths concatenates their values.

``build_extractor`` turns a spec and the log's topic into an ``Extractor``: a callable from
a raw message to (stamp, row). Every stream's field paths are first validated against the
topic's message definition (``validate_fields``), whatever its type. A section that is the
standard map of a standard type (paths equal after parsing) takes a fast path over the
wire bytes (``messages.fast_decoder``); everything else is decoded by rosbags and walked by
compiled field paths. Both give the same rows (tested).
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field
from operator import itemgetter
from pathlib import Path
from typing import Any

import numpy as np

from virtualskin.data import schema
from virtualskin.data.layout import LayoutDecoder, expand_path, leaf_layout
from virtualskin.data.logs import LogReader, RawMessage, TopicInfo
from virtualskin.data.messages import (
    FAST_FIELDS,
    IMU,
    JOINT_STATE,
    ODOMETRY,
    POINT_STAMPED,
    STRING,
    WRENCH_STAMPED,
    Encoding,
    FastDecoded,
    fast_decoder,
    reference_typestore,
    same_definition,
)
from virtualskin.data.tickclock import TickClock, TickFit, fit_tick_clock
from virtualskin.data.vendor import FIELD_VALUES, OTHER_LOWSTATES, check_definition
from virtualskin.errors import DataError
from virtualskin.models import tables
from virtualskin.models.config import RobotConfig

WRENCH = "geometry_msgs/msg/Wrench"
TRUTH_TOPICS = {
    "truth.base": "/truth/odom",
    "truth.force": "/truth/external_wrench",
    "truth.point": "/truth/contact_point",
    "truth.link": "/truth/contact_link",
    "truth.contacts": "/truth/contacts",
    "truth.payload": "/truth/payload",
    "truth.joints": "/truth/joints",
}

# Roles of each stream kind, in column order, with their sizes (None: one per joint).
ROLES: dict[str, tuple[tuple[str, int | None], ...]] = {
    "joints": (("position", None), ("velocity", None), ("effort", None)),
    "imu": (("linear_acceleration", 3), ("angular_velocity", 3), ("quaternion", 4)),
    "ft": (("force", 3), ("torque", 3)),
    "odom": (("position", 3), ("quaternion", 4), ("linear_velocity", 3),
             ("angular_velocity", 3)),
    "force": (("force", 3),),
    "point": (("point", 3),),
    "text": (("data", 0),),
}
DEFAULT_FIELDS: dict[tuple[str, str], dict[str, str]] = {
    ("joints", JOINT_STATE): {"names_field": "name", "position": "position",
                              "velocity": "velocity", "effort": "effort"},
    ("imu", IMU): {"linear_acceleration": "linear_acceleration",
                   "angular_velocity": "angular_velocity", "quaternion": "orientation"},
    ("ft", WRENCH_STAMPED): {"force": "wrench.force", "torque": "wrench.torque"},
    ("ft", WRENCH): {"force": "force", "torque": "torque"},
    ("odom", ODOMETRY): {"position": "pose.pose.position", "quaternion": "pose.pose.orientation",
                         "linear_velocity": "twist.twist.linear",
                         "angular_velocity": "twist.twist.angular"},
    ("force", WRENCH_STAMPED): {"force": "wrench.force"},
    ("point", POINT_STAMPED): {"point": "point"},
    ("text", STRING): {"data": "data"},
}
QUAT_ORDERS = ("xyzw", "wxyz")


def _section_schema(kind: str, **extra: tables.Kind) -> tables.Table:
    """The keys of one topic-map section: its topic, a field path (list) per role, extras."""
    name = tables.Text(nonempty=True)
    fields: dict[str, tables.Kind] = {"topic": name}
    fields.update({role: tables.Paths() for role, _ in ROLES[kind]})
    fields.update(extra)
    fields["stamp"] = name
    fields["stamp_counter"] = name
    fields["stamp_counter_period"] = tables.Number(low=0.0, open_low=True, unit="s")
    return tables.Table(fields, required=("topic",), noun="key")


SECTION_SCHEMAS: dict[str, tables.Table] = {
    "joints": _section_schema("joints", names=tables.Texts(nonempty=True),
                              names_field=tables.Text(nonempty=True)),
    "imu": _section_schema("imu", quaternion_order=tables.Text(choices=QUAT_ORDERS)),
    "odom": _section_schema("odom", quaternion_order=tables.Text(choices=QUAT_ORDERS)),
    "ft": _section_schema("ft"),
}
TOPIC_MAP_SCHEMA = tables.Table(
    {"joints": SECTION_SCHEMAS["joints"], "imu": SECTION_SCHEMAS["imu"],
     "odom": SECTION_SCHEMAS["odom"],
     "ft": tables.Entries(SECTION_SCHEMAS["ft"], placeholder="<sensor>", sections=True)},
    noun="section", sections=True)
"""A topic map's schema (docs/dataset.md): its sections and the keys of each, every level."""


# --------------------------------------------------------------------------- specs
@dataclass(frozen=True)
class StreamSpec:
    """One stream of dataset columns.

    ``key``: stream name (``joints``, ``imu``, ``ft.left_foot``, ``base``, ``truth.base``,
    ``truth.force``, ``truth.point``, ``truth.link``, ``truth.contacts``, ``truth.payload``,
    ``truth.joints``).
    ``kind``: one of ``ROLES`` (``text`` holds a string). ``columns``: dataset columns it
    fills, in row order (empty for ``truth.payload`` and ``truth.joints``, which go to
    meta.json, and for ``truth.contacts`` until the conversion has counted the log's contact
    slots: its JSON becomes the ``truth.<k>.*`` columns). ``fields``: role -> field
    paths from a topic map (empty: the type's defaults). ``quat_columns``: start indices of
    w x y z quaternion blocks in the row (interpolated by slerp). ``stamp_counter``: a
    field path of an integer counter whose fit against receive time stamps the messages
    (``tickclock``), ``stamp_counter_period_s`` its expected period [s]. ``msgtype``: the
    type the topic must hold (a robot's ``[lowstate]``); ``expect``: (msgtype, field,
    value) that every message of that type must carry. ``notes``: rule -> warning sentence
    known before reading (e.g. a low-rate topic read in place of the full-rate one).
    """

    key: str
    kind: str
    topic: str
    columns: tuple[str, ...]
    required: bool
    fields: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    names: tuple[str, ...] | None = None
    names_field: str | None = None
    quaternion_order: str = "xyzw"
    stamp: str | None = None
    quat_columns: tuple[int, ...] = ()
    section: str = ""
    stamp_counter: str | None = None
    stamp_counter_period_s: float = 1e-3
    msgtype: str | None = None
    expect: tuple[tuple[str, str, int], ...] = ()
    notes: Mapping[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class TopicMap:
    """A parsed topic map: section name (``joints``, ``imu``, ``odom``, ``ft.<sensor>``) ->
    its table."""

    sections: Mapping[str, Mapping[str, Any]]
    source: Path | None = None


def load_topic_map(path: str | Path) -> TopicMap:
    """Read and check a topic map TOML file (format: docs/dataset.md)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"topic map {path} does not exist")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise DataError(f"topic map {path}: not valid TOML: {err}") from err
    return parse_topic_map(data, source=path)


def parse_topic_map(data: Mapping[str, Any], source: Path | None = None) -> TopicMap:
    """Check a topic map's tables; errors name the section, the key and the valid choices.

    Keys are checked at every level (``TOPIC_MAP_SCHEMA``) and field paths parsed here; that
    they exist in the message type is checked against the log (``build_extractor``).
    """
    where = f"topic map {source}" if source else "topic map"
    table = tables.check(TOPIC_MAP_SCHEMA, data, where, DataError)
    sections: dict[str, Mapping[str, Any]] = {}
    for name, section in table.items():
        if name == "ft":
            sections.update({f"ft.{sensor}": sub for sensor, sub in section.items()})
        else:
            sections[name] = section
    for name, section in sections.items():
        kind = name.split(".")[0]
        if "stamp" in section and "stamp_counter" in section:
            raise DataError(f"{where} [{name}]: give 'stamp' or 'stamp_counter', not both")
        if "stamp_counter" in section:
            parse_path(section["stamp_counter"], f"{where} [{name}] stamp_counter")
        for role, _ in ROLES[kind]:
            for path in section.get(role, ()):
                parse_path(path, f"{where} [{name}] {role}")
    return TopicMap(sections, source)


def lowstate_topic_map(config: RobotConfig) -> TopicMap:
    """The built-in topic map of a robot with ``[lowstate]``: joints and IMU from its
    vendor state message (docs/dataset.md), stamped as ``[lowstate] time`` says."""
    lowstate = config.lowstate
    if lowstate is None:
        return TopicMap({})
    slots = f"motor_state[0:{len(lowstate.motors)}]"
    stamp: dict[str, Any] = {"stamp_counter": "tick"} if lowstate.time == "tick" else {}
    joints = {"topic": lowstate.topic, "names": list(lowstate.motors),
              "position": f"{slots}.q", "velocity": f"{slots}.dq",
              "effort": f"{slots}.tau_est", **stamp}
    imu = {"topic": lowstate.topic, "linear_acceleration": "imu_state.accelerometer",
           "angular_velocity": "imu_state.gyroscope", "quaternion": "imu_state.quaternion",
           "quaternion_order": "wxyz", **stamp}
    return parse_topic_map({"joints": joints, "imu": imu})


LOWSTATE_EXPECT = ("mode_pr", "mode_machine")
"""Fields of ``[lowstate]`` that every state message must carry with the config's value."""


def stream_specs(config: RobotConfig, joint_names: Sequence[str],
                 topic_map: TopicMap | None = None,
                 available: Collection[str] | None = None) -> list[StreamSpec]:
    """The streams of a robot's dataset: required (joints, F/T sensors, IMU) then optional
    (base odometry, truth), topics and fields from the config and the topic map.

    A robot with ``[lowstate]`` reads its joints and IMU through ``lowstate_topic_map``; a
    topic-map section on the same topic changes only the keys it gives (``stamp_counter``
    or ``stamp`` replace one another), one on another topic replaces the built-in section.
    ``available``: the log's topics, when known: a ``[lowstate] low_rate_topic`` stands in,
    with a note, for a missing ``topic``.
    """
    user = dict(topic_map.sections) if topic_map else {}
    builtin = dict(lowstate_topic_map(config).sections)
    sections = {**builtin, **user}
    lowstate = config.lowstate
    state_extra: dict[str, dict[str, Any]] = {}
    if lowstate is not None:
        expect = tuple((lowstate.type, name, getattr(lowstate, name)) for name in LOWSTATE_EXPECT)
        for name in ("joints", "imu"):
            extra: dict[str, Any] = {"expect": expect}
            mine = user.get(name)
            if mine is None or mine["topic"] == builtin[name]["topic"]:
                merged = {**builtin[name], **(mine or {})}
                if mine is not None and "stamp" in mine and "stamp_counter" not in mine:
                    merged.pop("stamp_counter", None)
                sections[name] = merged
                extra["msgtype"] = lowstate.type
                extra["stamp_counter_period_s"] = 1e-3
                if (available is not None and lowstate.topic not in available
                        and lowstate.low_rate_topic in available):
                    sections[name] = {**sections[name], "topic": lowstate.low_rate_topic}
                    extra["notes"] = {"low_rate": (
                        f"only the low-rate copy {lowstate.low_rate_topic} is in the log (no "
                        f"{lowstate.topic}); it is read at its own rate")}
            state_extra[name] = extra
    sensors = {s.name: s for s in config.ft_sensors}
    for name in sections:
        if name.startswith("ft.") and name[3:] not in sensors:
            raise DataError(f"topic map: [{name}] is not a force/torque sensor of "
                            f"{config.name}; sensors: " + ", ".join(sensors))

    def spec(key: str, kind: str, default_topic: str, columns: tuple[str, ...],
             required: bool, section: str = "", **extra: Any) -> StreamSpec:
        table = sections.get(section, {}) if section else {}
        roles = [role for role, _ in ROLES[kind]]
        fields = {role: _paths(table[role]) for role in roles if role in table}
        return StreamSpec(
            key=key, kind=kind, topic=table.get("topic", default_topic), columns=columns,
            required=required, fields=fields,
            names=tuple(table["names"]) if "names" in table else None,
            names_field=table.get("names_field"),
            quaternion_order=table.get("quaternion_order", "xyzw"),
            stamp=table.get("stamp"), stamp_counter=table.get("stamp_counter"),
            section=section, **{**state_extra.get(section, {}), **_period(table), **extra})

    joint_columns = tuple(c for kind in schema.JOINT_KINDS
                          for c in schema.joint_columns(kind, joint_names))
    specs = [spec("joints", "joints", config.topics.joint_states, joint_columns, True, "joints")]
    for sensor in config.ft_sensors:
        specs.append(spec(f"ft.{sensor.name}", "ft", sensor.topic,
                          schema.ft_columns(sensor.name), True, f"ft.{sensor.name}"))
    specs.append(spec("imu", "imu", config.topics.imu, schema.IMU_COLUMNS, True, "imu",
                      quat_columns=(6,)))
    specs.append(spec("base", "odom", config.topics.odom, schema.BASE_COLUMNS, False, "odom",
                      quat_columns=(3,)))
    specs.append(spec("truth.base", "odom", TRUTH_TOPICS["truth.base"],
                      schema.TRUTH_BASE_COLUMNS, False, quat_columns=(3,)))
    specs.append(spec("truth.force", "force", TRUTH_TOPICS["truth.force"],
                      schema.TRUTH_FORCE_COLUMNS, False))
    specs.append(spec("truth.point", "point", TRUTH_TOPICS["truth.point"],
                      schema.TRUTH_POINT_COLUMNS, False))
    specs.append(spec("truth.link", "text", TRUTH_TOPICS["truth.link"], (schema.TRUTH_LINK,),
                      False))
    specs.append(spec("truth.contacts", "text", TRUTH_TOPICS["truth.contacts"], (), False))
    specs.append(spec("truth.payload", "text", TRUTH_TOPICS["truth.payload"], (), False))
    specs.append(spec("truth.joints", "text", TRUTH_TOPICS["truth.joints"], (), False))
    return specs


def _period(table: Mapping[str, Any]) -> dict[str, float]:
    if "stamp_counter_period" not in table:
        return {}
    return {"stamp_counter_period_s": float(table["stamp_counter_period"])}


def _paths(value: str | list[str]) -> tuple[str, ...]:
    return (value,) if isinstance(value, str) else tuple(value)


# --------------------------------------------------------------------------- field paths
PATH_GRAMMAR = ("dot-separated field names, each optionally indexed by [i], [*] or [a:b] "
                "(integers, negative from the end; a or b may be left out)")
_TOKEN = re.compile(r"\s*(?:([A-Za-z_][A-Za-z0-9_]*)|\[\s*(\*|-?\d+|(?:-?\d+)?\s*:\s*(?:-?\d+)?)"
                    r"\s*\]|(\.))")


def parse_path(path: str, where: str = "field path") -> tuple[tuple[str, Any], ...]:
    """Tokens of a field path: ("attr", name), ("index", i), ("all", None), ("slice", s)."""
    ops: list[tuple[str, Any]] = []
    pos = 0
    expect_name = True
    end = len(path.rstrip())
    while pos < end:
        match = _TOKEN.match(path, pos)
        if not match or match.end() == pos:
            rest = path[pos:]
            what = (f"'{rest[:rest.find(']') + 1] if ']' in rest else rest}' is not an index"
                    if rest.lstrip().startswith("[") else f"cannot parse '{rest}'")
            raise DataError(f"{where}: cannot parse field path '{path}': {what}; a path is "
                            + PATH_GRAMMAR)
        name, index, dot = match.groups()
        if name is not None:
            if not expect_name:
                raise DataError(f"{where}: field path '{path}': missing '.' before '{name}'")
            ops.append(("attr", name))
            expect_name = False
        elif dot is not None:
            if expect_name:
                raise DataError(f"{where}: field path '{path}': unexpected '.'")
            expect_name = True
        else:
            if expect_name:
                raise DataError(f"{where}: field path '{path}': an index needs a field before it")
            if index == "*":
                ops.append(("all", None))
            elif ":" in index:
                lo, hi = (p.strip() for p in index.split(":"))
                ops.append(("slice", slice(int(lo) if lo else None, int(hi) if hi else None)))
            else:
                ops.append(("index", int(index)))
        pos = match.end()
    if not ops or expect_name:
        raise DataError(f"{where}: field path '{path}' is empty or ends with '.'")
    return tuple(ops)


def canonical_path(path: str) -> str:
    """A field path spelled the one way (``a.b[2].c[*].d[1:]``), spaces removed."""
    out = ""
    for op, arg in parse_path(path):
        if op == "attr":
            out += f".{arg}" if out else arg
        elif op == "index":
            out += f"[{arg}]"
        elif op == "all":
            out += "[*]"
        else:
            lo = "" if arg.start is None else arg.start
            hi = "" if arg.stop is None else arg.stop
            out += f"[{lo}:{hi}]"
    return out


_NUMERIC = {"bool", "byte", "char", "int8", "uint8", "int16", "uint16", "int32", "uint32",
            "int64", "uint64", "float32", "float64"}


@dataclass(frozen=True)
class PathLeaf:
    """What a field path reaches in a message type.

    ``node``: ``"base"`` (a base type, ``type`` its name), ``"msg"`` (a message, ``type``
    its name) or ``"seq"`` (an array, ``type`` its element's base or message type).
    ``count``: the numbers the path yields per message, None when it varies with the
    message (a sequence) or the leaf is not numeric. ``numeric``: whether it yields numbers
    only; else ``why`` says what is not a number.
    """

    node: str
    type: str
    count: int | None
    numeric: bool
    why: str = ""


def resolve_path(store: Any, msgtype: str, path: str, where: str) -> PathLeaf:
    """Walk a field path through a type's definition: the field names exist (else the
    nearest are named), indices apply to arrays and lie inside fixed arrays; returns its
    ``PathLeaf`` (what it reaches and how many numbers it yields)."""
    ops = parse_path(path, where)
    node, kind, length = "msg", msgtype, None
    many: int | None = 1
    for op, arg in ops:
        if op == "attr":
            if node != "msg":
                raise DataError(f"{where}: '{path}': '{arg}' follows a field that is not a "
                                f"message (it is {_what(node, kind)})")
            fields = dict(store.fielddefs[kind][1])
            if arg not in fields:
                raise DataError(f"{where}: '{path}': {kind} has no field '{arg}'"
                                f"{tables.nearest(arg, list(fields))}; fields: "
                                + ", ".join(fields))
            node, kind, length = _describe(fields[arg])
            continue
        if node != "seq":
            shown = {"all": "[*]", "index": f"[{arg}]", "slice": "[a:b]"}[op]
            raise DataError(f"{where}: '{path}': {shown} applies to an array field, not to "
                            f"{_what(node, kind)}")
        element = _element(store, kind)
        if op == "index":
            if length is not None and not -length <= arg < length:
                raise DataError(f"{where}: '{path}': index {arg} is outside the "
                                f"{length} elements of the array")
        elif op == "all":
            many = None if many is None or length is None else many * length
        else:
            taken = None if length is None else len(range(*arg.indices(length)))
            many = None if many is None or taken is None else many * taken
        node, kind, length = element
    leaf = _leaf(store, node, kind, length)
    count = None if many is None or leaf.count is None else many * leaf.count
    return PathLeaf(leaf.node, leaf.type, count, leaf.numeric, leaf.why)


def _what(node: str, kind: str) -> str:
    return {"base": f"a {kind}", "msg": f"a {kind} message", "seq": f"an array of {kind}"}[node]


def _describe(desc: Any) -> tuple[str, str, int | None]:
    """(node, type, fixed length or None) of a rosbags field description."""
    node, arg = desc
    if node == 1:
        return ("base", arg[0], None)
    if node == 2:
        return ("msg", arg, None)
    (sub_node, sub_arg), size = arg
    element = sub_arg[0] if sub_node == 1 else sub_arg
    return ("seq", element, size if node == 3 else None)


def _element(store: Any, element: str) -> tuple[str, str, int | None]:
    return ("msg", element, None) if element in store.fielddefs else ("base", element, None)


def _leaf(store: Any, node: str, kind: str, length: int | None) -> PathLeaf:
    if node == "base":
        numeric = kind in _NUMERIC
        return PathLeaf(node, kind, 1 if numeric else None, numeric,
                        "" if numeric else f"a {kind}, not a number")
    if node == "msg":
        count, why = _numbers_in(store, kind)
        return PathLeaf(node, kind, count, not why, why)
    inner = _leaf(store, *_element(store, kind))
    count = None if length is None or inner.count is None else length * inner.count
    return PathLeaf(node, kind, count, inner.numeric,
                    f"an array of {kind}, not of numbers" if not inner.numeric else "")


def _numbers_in(store: Any, msgtype: str) -> tuple[int | None, str]:
    """Numbers in one message of a type (None: varies) and why it is not all numbers."""
    total: int | None = 0
    for name, desc in store.fielddefs[msgtype][1]:
        node, kind, length = _describe(desc)
        if node == "seq":
            node, kind, _ = _element(store, kind)
            leaf = _leaf(store, node, kind, None)
            count = None if length is None or leaf.count is None else length * leaf.count
        else:
            leaf = _leaf(store, node, kind, None)
            count = leaf.count
        if not leaf.numeric:
            return None, f"a {msgtype} message, whose field '{name}' is {leaf.why or kind}"
        total = None if total is None or count is None else total + count
    return total, ""


def check_path(store: Any, msgtype: str, path: str, where: str) -> PathLeaf:
    """A path that must yield numbers: its ``PathLeaf``; DataError naming what is wrong."""
    leaf = resolve_path(store, msgtype, path, where)
    if not leaf.numeric:
        raise DataError(f"{where}: '{path}' is {leaf.why}")
    return leaf


def compile_path(path: str) -> Callable[[Any], Any]:
    """A function from a decoded message to the value at ``path`` (lists where ``[*]``)."""
    ops = parse_path(path)

    def walk(value: Any, i: int) -> Any:
        while i < len(ops):
            op, arg = ops[i]
            if op == "attr":
                value = getattr(value, arg)
            elif op == "index":
                value = value[arg]
            else:
                seq = value if op == "all" else value[arg]
                if i + 1 == len(ops):
                    return seq
                return [walk(item, i + 1) for item in seq]
            i += 1
        return value

    return lambda msg: walk(msg, 0)


def flatten(value: Any) -> list[float]:
    """Numbers of a path's value: scalars, arrays, lists and messages of numbers, in order."""
    if isinstance(value, np.ndarray):
        return value.astype(float).ravel().tolist()
    if isinstance(value, (bool, int, float, np.number)):
        return [float(value)]
    if isinstance(value, (list, tuple)):
        out: list[float] = []
        for item in value:
            out.extend(flatten(item))
        return out
    if dataclasses.is_dataclass(value):
        out = []
        for f in dataclasses.fields(value):
            if not f.name.startswith("__"):
                out.extend(flatten(getattr(value, f.name)))
        return out
    raise DataError(f"a {type(value).__name__} value is not numeric")


# --------------------------------------------------------------------------- extractors
class Extractor:
    """Raw message -> (header stamp [ns] or None for log time, row in the stream's order).

    ``width``: values per row (0 for a text stream). ``decoder``: ``"fast"`` (standard
    types), ``"layout"`` (a type of fixed wire layout, ``layout.py``) or ``"generic"``.
    ``stamp_source``: ``"header"``, a field path, or ``"log_time"``.
    """

    width: int
    decoder: str
    stamp_source: str
    fields: dict[str, tuple[str, ...]]
    notes: dict[str, str]
    """Rule -> sentence to warn about once the stream is read (definition differences, a
    counter clock's steps, a low-rate stand-in topic)."""

    def __call__(self, raw: RawMessage) -> tuple[int | None, Any]:
        raise NotImplementedError


def build_extractor(spec: StreamSpec, info: TopicInfo, reader: LogReader,
                    joint_names: Sequence[str] = ()) -> Extractor:
    """The extractor of one stream from its topic in this log (fast path when it can)."""
    where = f"topic map [{spec.section}]" if spec.section and spec.fields else (
        f"stream {spec.key} ({spec.topic})")
    if info.encoding not in ("cdr", "ros1"):
        raise DataError(f"{spec.topic} holds '{info.encoding}' messages; only ROS 2 CDR and "
                        "ROS 1 messages can be converted")
    if spec.msgtype is not None and info.msgtype != spec.msgtype:
        what = OTHER_LOWSTATES.get(info.msgtype)
        raise DataError(f"{spec.topic} holds {info.msgtype}"
                        + (f" ({what})" if what else "") + f", not {spec.msgtype}"
                        + (f" ({OTHER_LOWSTATES[spec.msgtype]})"
                           if spec.msgtype in OTHER_LOWSTATES else "")
                        + ", the type the robot config's [lowstate] names; convert it with a "
                        "robot config of that robot, or map the topic with --topic-map")
    store = reader.typestore(info.encoding)
    if info.msgtype not in store.fielddefs:
        raise DataError(f"{spec.topic} is {info.msgtype}, whose definition the log does not "
                        "carry and which is not a standard type")
    defaults = DEFAULT_FIELDS.get((spec.kind, info.msgtype), {})
    fields = {role: spec.fields.get(role) or _paths(defaults[role])
              for role, _ in ROLES[spec.kind] if spec.fields.get(role) or role in defaults}
    missing = [role for role, _ in ROLES[spec.kind] if role not in fields]
    if missing:
        section = spec.section or spec.key
        raise DataError(
            f"{spec.topic} is {info.msgtype}, not the standard "
            f"{_standard_type(spec.kind)} of stream {spec.key}; name its fields in a topic map "
            f"(--topic-map, section [{section}]): " + ", ".join(missing))
    names_field = spec.names_field or defaults.get("names_field")
    if spec.kind == "joints" and spec.names is None and names_field is None:
        raise DataError(f"{where}: the joint names are not in {info.msgtype}; give them as "
                        "'names' (one per array entry) or 'names_field'")
    order = spec.quaternion_order
    validate_fields(spec, info, store, fields, names_field, where)
    notes = dict(spec.notes)
    notes.update({f"definition.{i}": text for i, text in
                  enumerate(check_definition(store, info.msgtype))})
    fast = _is_standard(spec, info, store, fields, names_field, defaults)
    layout = None if fast else _layout_plan(spec, info, store)
    inner: Extractor
    if spec.kind == "joints":
        inner = _JointsExtractor(spec, info, reader, fields, joint_names, names_field, fast,
                                 where, layout)
    elif spec.kind == "text":
        inner = _TextExtractor(info, reader, fields["data"][0], fast, where)
    else:
        inner = _VectorExtractor(spec, info, reader, fields, order, fast, where, layout)
    inner.notes = notes
    expect = tuple((name, value) for msgtype, name, value in spec.expect
                   if msgtype == info.msgtype)
    if not expect and spec.stamp_counter is None:
        return inner
    return _CheckedExtractor(inner, spec, info, reader, expect, layout, where)


def _layout_plan(spec: StreamSpec, info: TopicInfo, store: Any
                 ) -> tuple[dict[str, tuple[int, str]], int] | None:
    """The fixed wire layout a stream can be read through (``layout``), or None: the type
    has strings or sequences, the stamp is a field, or joint names come from the message."""
    if spec.stamp not in (None, "log") or (spec.kind == "joints" and spec.names is None):
        return None
    if spec.kind == "text":
        return None
    return leaf_layout(store, info.msgtype, _encoding(info))


def _layout_paths(store: Any, msgtype: str, paths: Sequence[str]) -> list[str]:
    return [leaf for path in paths for leaf in expand_path(store, msgtype, parse_path(path))]


def _fit_counter(reader: LogReader, topic: str, counter: Callable[[RawMessage], Any],
                 period_ns: float) -> TickFit | None:
    """The counter clock of one topic, from a pass over its messages (None when empty)."""
    counters, receive = [], []
    for raw in reader.messages([topic]):
        counters.append(int(counter(raw)))
        receive.append(raw.log_time_ns)
    return fit_tick_clock(counters, receive, period_ns) if counters else None


def counter_clocks(reader: LogReader, counter: str = "tick", period_s: float = 1e-3
                   ) -> dict[str, TickFit]:
    """Per topic whose type has no header and an unsigned ``counter`` field (Unitree's
    ``tick`` [ms]), the fit of that counter against receive time: both clocks' jitter."""
    out: dict[str, TickFit] = {}
    for topic, info in sorted(reader.topics.items()):
        if info.encoding not in ("cdr", "ros1"):
            continue
        store = reader.typestore(info.encoding)
        fields = dict(store.fielddefs.get(info.msgtype, (None, ()))[1])
        desc = fields.get(counter)
        if "header" in fields or desc is None or desc[0] != 1 or not str(
                desc[1][0]).startswith("uint"):
            continue
        layout = leaf_layout(store, info.msgtype, _encoding(info))
        fit = _fit_counter(reader, topic, _counter_reader(reader, info, counter, layout),
                           1e9 * period_s)
        if fit is not None:
            out[topic] = fit
    return out


def _counter_reader(reader: LogReader, info: TopicInfo, counter: str,
                    layout: tuple[dict[str, tuple[int, str]], int] | None
                    ) -> Callable[[RawMessage], Any]:
    if layout is None:
        return lambda raw: getattr(reader.decode(raw), counter)
    decode = LayoutDecoder(layout[0], layout[1], [counter], _encoding(info))
    return lambda raw: decode(raw.data)[0]


class _CheckedExtractor(Extractor):
    """Another extractor's rows, with integer fields every message must carry (``expect``:
    a message with another value is refused, naming the field and value) and the stamp
    from a counter clock (``stamp_counter``, fitted over the topic in a first pass)."""

    def __init__(self, inner: Extractor, spec: StreamSpec, info: TopicInfo, reader: LogReader,
                 expect: tuple[tuple[str, int], ...],
                 layout: tuple[dict[str, tuple[int, str]], int] | None, where: str) -> None:
        self.inner = inner
        self.width = inner.width
        self.decoder = inner.decoder
        self.fields = dict(inner.fields)
        self.notes = dict(inner.notes)
        self.expect = expect
        self.msgtype = info.msgtype
        self.topic = info.topic
        store = reader.typestore(info.encoding)
        paths = [name for name, _ in expect]
        if spec.stamp_counter is not None:
            paths.append(spec.stamp_counter)
            self.fields["stamp_counter"] = (spec.stamp_counter,)
        for path in paths:
            leaf = resolve_path(store, info.msgtype, path, f"{where} {path}")
            if leaf.node != "base" or "int" not in leaf.type:
                raise DataError(f"{where}: '{path}' must be an integer field of {info.msgtype}, "
                                f"not {_what(leaf.node, leaf.type)}")
        self.read: Callable[[RawMessage], list[Any]]
        if layout is not None:
            decode = LayoutDecoder(layout[0], layout[1], _layout_paths(
                store, info.msgtype, paths), _encoding(info))
            self.read = lambda raw: decode(raw.data)
        else:
            getters = [compile_path(p) for p in paths]
            self.read = lambda raw: [get(reader.decode(raw)) for get in getters]
        self.clock: TickClock | None = None
        self.tick_fit: TickFit | None = None
        self.stamp_source = inner.stamp_source
        if spec.stamp_counter is not None:
            self.tick_fit = _fit_counter(reader, info.topic, lambda raw: self.read(raw)[-1],
                                         1e9 * spec.stamp_counter_period_s)
            if self.tick_fit is not None:
                self.clock = TickClock(self.tick_fit)
                self.notes.update(self.tick_fit.notes(spec.stamp_counter))
            self.stamp_source = f"{spec.stamp_counter} (fitted counter)"

    def __call__(self, raw: RawMessage) -> tuple[int | None, Any]:
        values = self.read(raw)
        for (name, want), got in zip(self.expect, values, strict=False):
            if got != want:
                meaning = FIELD_VALUES.get((self.msgtype, name), {})
                shown = f" ({meaning[got]})" if got in meaning else ""
                needed = f" ({meaning[want]})" if want in meaning else ""
                raise DataError(
                    f"a {self.msgtype} message on {self.topic} at log time {raw.log_time_ns} ns "
                    f"has {name} = {got}{shown}; the robot config's [lowstate] requires "
                    f"{name} = {want}{needed}")
        stamp, row = self.inner(raw)
        if self.clock is not None:
            stamp = self.clock.stamp(values[-1], raw.log_time_ns)
        return stamp, row


def validate_fields(spec: StreamSpec, info: TopicInfo, store: Any,
                    fields: Mapping[str, tuple[str, ...]], names_field: str | None,
                    where: str) -> None:
    """Check every field path of a stream against its message type, whichever decoder will
    serve it: fields exist (the nearest are named), numbers where numbers are needed, as
    many values as the stream's role takes (when the type fixes the count), a
    ``quaternion_order`` that the fields can honour, names that are strings."""
    for role, size in ROLES[spec.kind]:
        if spec.kind == "text":
            leaf = resolve_path(store, info.msgtype, fields[role][0], where)
            if leaf.node != "base" or leaf.type != "string":
                raise DataError(f"{where}: '{fields[role][0]}' is not a string field of "
                                f"{info.msgtype}")
            continue
        leaves = [check_path(store, info.msgtype, path, f"{where} {role}")
                  for path in fields[role]]
        counts = [leaf.count for leaf in leaves]
        expected = size if size is not None else (
            len(spec.names) if spec.names is not None else None)
        total = None if None in counts else sum(c for c in counts if c is not None)
        if total is not None and expected is not None and total != expected:
            per = " (one per name in 'names')" if size is None else ""
            raise DataError(f"{where}: {role} = {list(fields[role])} gives {total} values per "
                            f"message of {info.msgtype}; expected {expected}{per}")
        if role == "quaternion" and spec.quaternion_order != "xyzw":
            for path, leaf in zip(fields[role], leaves, strict=True):
                if leaf.node == "msg" and [n for n, _ in store.fielddefs[leaf.type][1]] == list(
                        "xyzw"):
                    raise DataError(
                        f"{where}: quaternion_order = '{spec.quaternion_order}' contradicts "
                        f"'{path}', a {leaf.type} whose fields name x, y, z, w; the order "
                        "applies to a quaternion given as 4 numbers (an array, or a list of "
                        "paths to scalars)")
    if spec.kind == "joints" and spec.names is None and names_field is not None:
        leaf = resolve_path(store, info.msgtype, names_field, f"{where} names_field")
        if leaf.node != "seq" or leaf.type != "string":
            raise DataError(f"{where}: names_field '{names_field}' must be an array of strings "
                            f"in {info.msgtype}, not {_what(leaf.node, leaf.type)}")


def _is_standard(spec: StreamSpec, info: TopicInfo, store: Any,
                 fields: Mapping[str, tuple[str, ...]], names_field: str | None,
                 defaults: Mapping[str, str]) -> bool:
    """Whether a fast decoder may serve the stream: its type has a fast decoder, the log
    defines the type as the standard does, and the map is the standard one of the stream's
    kind on that type (field paths compared after parsing, default stamp and order)."""
    if not defaults or spec.stamp is not None or spec.names is not None:
        return False
    if spec.quaternion_order != "xyzw":
        return False
    for role, paths in fields.items():
        if role not in defaults or tuple(parse_path(p) for p in paths) != (
                parse_path(defaults[role]),):
            return False
    if spec.kind == "joints" and (names_field is None or parse_path(names_field) != parse_path(
            defaults["names_field"])):
        return False
    return (fast_decoder(info.msgtype, _encoding(info)) is not None
            and same_definition(store, reference_typestore(_encoding(info)), info.msgtype))


def _encoding(info: TopicInfo) -> Encoding:
    return "cdr" if info.encoding == "cdr" else "ros1"


def _fast_decoder_of(info: TopicInfo) -> Callable[[Any], FastDecoded]:
    decoder = fast_decoder(info.msgtype, _encoding(info))
    if decoder is None:
        raise DataError(f"no fast decoder for {info.msgtype}")
    return decoder


def _standard_type(kind: str) -> str:
    return {"joints": JOINT_STATE, "imu": IMU, "ft": WRENCH_STAMPED, "odom": ODOMETRY,
            "force": WRENCH_STAMPED, "point": POINT_STAMPED, "text": STRING}[kind]


def _stamp_getter(spec_stamp: str | None, store: Any, msgtype: str, where: str
                  ) -> tuple[Callable[[Any], int | None], str]:
    """A function message -> stamp [ns] (None: use log time) and its description."""
    if spec_stamp == "log":
        return (lambda msg: None), "log_time"
    path = spec_stamp
    if path is None:
        fields = dict(store.fielddefs[msgtype][1])
        header = fields.get("header")
        if header is None or header[0] != 2 or not header[1].endswith("Header"):
            return (lambda msg: None), "log_time"
        path = "header.stamp"
    leaf = (PathLeaf("msg", "builtin_interfaces/msg/Time", 2, True) if path == "header.stamp"
            else resolve_path(store, msgtype, path, f"{where} stamp"))
    get = compile_path(path)
    if leaf.node == "msg" and {"sec", "nanosec"} <= {n for n, _ in store.fielddefs.get(
            leaf.type, (None, ()))[1]}:
        def stamp(msg: Any) -> int | None:
            value = get(msg)
            return int(value.sec) * 1_000_000_000 + int(value.nanosec)
    elif leaf.node == "base" and "int" in leaf.type:
        def stamp(msg: Any) -> int | None:
            return int(get(msg))
    else:
        raise DataError(f"{where}: stamp '{path}' must be a Time message or integer "
                        f"nanoseconds, not {_what(leaf.node, leaf.type)}")
    return stamp, "header" if path == "header.stamp" else path


class _VectorExtractor(Extractor):
    def __init__(self, spec: StreamSpec, info: TopicInfo, reader: LogReader,
                 fields: dict[str, tuple[str, ...]], order: str, fast: bool, where: str,
                 layout: tuple[dict[str, tuple[int, str]], int] | None = None) -> None:
        self.width = len(spec.columns)
        self.fields = fields
        self.reader = reader
        self.where = where
        self.topic = info.topic
        self.roles = ROLES[spec.kind]
        if fast:
            self.decoder = "fast"
            self.stamp_source = "header"
            fast_layout = FAST_FIELDS[info.msgtype]
            index: list[int] = []
            for role, size in self.roles:
                prefix = canonical_path(fields[role][0]) + "."
                picks = [i for i, name in enumerate(fast_layout) if name.startswith(prefix)]
                if len(picks) != size:
                    raise DataError(f"internal: the fast layout of {info.msgtype} has "
                                    f"{len(picks)} values under '{fields[role][0]}', not {size}")
                if role == "quaternion":
                    picks = picks[3:4] + picks[0:3]  # x y z w -> w x y z
                index.extend(picks)
            self._decode = _fast_decoder_of(info)
            self._pick = itemgetter(*index)
            self._call = self._fast
        elif layout is not None:
            self.decoder = "layout"
            self.stamp_source = "log_time"
            store = reader.typestore(info.encoding)
            paths: list[str] = []
            order_index: list[int] = []
            for role, size in self.roles:
                leaves = _layout_paths(store, info.msgtype, fields[role])
                if len(leaves) != size:
                    raise DataError(f"{where}: {role} = {list(fields[role])} gives "
                                    f"{len(leaves)} values per message; expected {size}")
                picks = list(range(len(paths), len(paths) + size))
                if role == "quaternion" and order == "xyzw":
                    picks = picks[3:4] + picks[0:3]  # x y z w -> w x y z
                order_index.extend(picks)
                paths.extend(leaves)
            self._read = LayoutDecoder(layout[0], layout[1], paths, _encoding(info))
            self._pick = itemgetter(*order_index)
            self._call = self._layout
        else:
            self.decoder = "generic"
            store = reader.typestore(info.encoding)
            self._getters = [(role, size, [compile_path(p) for p in fields[role]])
                             for role, size in self.roles]
            self._order = order
            self._stamp, self.stamp_source = _stamp_getter(spec.stamp, store, info.msgtype, where)
            self._checked = False
            self._call = self._generic

    def __call__(self, raw: RawMessage) -> tuple[int | None, Any]:
        return self._call(raw)

    def _fast(self, raw: RawMessage) -> tuple[int | None, Any]:
        stamp, values = self._decode(raw.data)
        return stamp, self._pick(values)

    def _layout(self, raw: RawMessage) -> tuple[int | None, Any]:
        return None, self._pick(self._read(raw.data))

    def _generic(self, raw: RawMessage) -> tuple[int | None, Any]:
        msg = self.reader.decode(raw)
        row: list[float] = []
        for role, size, getters in self._getters:
            values: list[float] = []
            for get in getters:
                try:
                    values.extend(flatten(get(msg)))
                except DataError as err:
                    raise DataError(f"{self.where}: {role}: {err}") from err
                except (AttributeError, IndexError, TypeError) as err:
                    raise DataError(f"{self.where}: {role} = {self.fields[role]} cannot be "
                                    f"read from a message on {self.topic}: {err}") from err
            if size is not None and len(values) != size:
                raise DataError(f"{self.where}: {role} = {list(self.fields[role])} gives "
                                f"{len(values)} values on {self.topic}; expected {size}")
            if role == "quaternion" and self._order == "xyzw":
                values = values[3:4] + values[0:3]
            row.extend(values)
        return self._stamp(msg), tuple(row)


class _TextExtractor(Extractor):
    def __init__(self, info: TopicInfo, reader: LogReader, path: str, fast: bool, where: str
                 ) -> None:
        self.width = 0
        self.fields = {"data": (path,)}
        self.reader = reader
        self.decoder = "fast" if fast else "generic"
        self.stamp_source = "log_time"
        if fast:
            self._decode = _fast_decoder_of(info)
        else:
            self._get = compile_path(path)

    def __call__(self, raw: RawMessage) -> tuple[int | None, Any]:
        if self.decoder == "fast":
            return None, self._decode(raw.data)[1]
        return None, str(self._get(self.reader.decode(raw)))


class _JointsExtractor(Extractor):
    """Joint states reordered by name into model order: row = q, dq, tau (model order)."""

    def __init__(self, spec: StreamSpec, info: TopicInfo, reader: LogReader,
                 fields: dict[str, tuple[str, ...]], joint_names: Sequence[str],
                 names_field: str | None, fast: bool, where: str,
                 layout: tuple[dict[str, tuple[int, str]], int] | None = None) -> None:
        self.joint_names = tuple(joint_names)
        self.width = 3 * len(self.joint_names)
        self.fields = dict(fields)
        self.reader = reader
        self.topic = info.topic
        self.where = where
        self._index_for: dict[tuple[str, ...], np.ndarray] = {}
        self._last_names: tuple[str, ...] | None = None
        self._last_index: np.ndarray | None = None
        self.fixed_names = spec.names
        if fast:
            self.decoder = "fast"
            self.stamp_source = "header"
            self._decode = _fast_decoder_of(info)
            self._call = self._fast
        elif layout is not None and self.fixed_names is not None:
            self.decoder = "layout"
            self.stamp_source = "log_time"
            store = reader.typestore(info.encoding)
            leaves = [_layout_paths(store, info.msgtype, fields[role])
                      for role in ("position", "velocity", "effort")]
            self._sizes = (len(leaves[0]), len(leaves[1]), len(leaves[2]))
            self._read = LayoutDecoder(layout[0], layout[1], [p for part in leaves for p in part],
                                       _encoding(info))
            index = self._index(self.fixed_names, self._sizes)
            count = len(self.fixed_names)
            self._layout_index = np.concatenate([index, index + count, index + 2 * count])
            self._call = self._layout
        else:
            self.decoder = "generic"
            store = reader.typestore(info.encoding)
            self._getters = {role: [compile_path(p) for p in fields[role]]
                             for role in ("position", "velocity", "effort")}
            self._names_get = None
            if self.fixed_names is None and names_field is not None:
                self._names_get = compile_path(names_field)
                self.fields["names_field"] = (names_field,)
            self._stamp, self.stamp_source = _stamp_getter(spec.stamp, store, info.msgtype, where)
            self._call = self._generic

    def __call__(self, raw: RawMessage) -> tuple[int | None, Any]:
        return self._call(raw)

    def _index(self, names: tuple[str, ...], sizes: tuple[int, int, int]) -> np.ndarray:
        count = len(names)
        if (names is self._last_names and self._last_index is not None
                and sizes[0] == count and sizes[1] == count and sizes[2] == count):
            return self._last_index
        index = self._index_for.get(names)
        if index is None:
            where = {name: i for i, name in enumerate(names)}
            missing = [j for j in self.joint_names if j not in where]
            if missing:
                shown = ", ".join(missing[:8]) + (", ..." if len(missing) > 8 else "")
                raise DataError(
                    f"joint states on {self.topic} lack {len(missing)} of the robot's "
                    f"{len(self.joint_names)} joints ({shown}); the log's joint names: "
                    + (", ".join(names) if names else "(none)"))
            index = np.array([where[j] for j in self.joint_names], dtype=np.intp)
            self._index_for[names] = index
        for role, size in zip(("position", "velocity", "effort"), sizes, strict=True):
            if size != len(names):
                what = "no" if size == 0 else f"{size}"
                raise DataError(f"joint states on {self.topic} carry {what} {role} values for "
                                f"{len(names)} joint names; q, dq and tau need all three")
        self._last_names, self._last_index = names, index
        return index

    def _layout(self, raw: RawMessage) -> tuple[int | None, Any]:
        values = np.asarray(self._read(raw.data), dtype=np.float64)
        return None, values[self._layout_index]

    def _fast(self, raw: RawMessage) -> tuple[int | None, Any]:
        stamp, (names, position, velocity, effort) = self._decode(raw.data)
        index = self._index(names, (len(position), len(velocity), len(effort)))
        return stamp, np.concatenate((position[index], velocity[index], effort[index]))

    def _generic(self, raw: RawMessage) -> tuple[int | None, Any]:
        msg = self.reader.decode(raw)
        arrays = []
        for role in ("position", "velocity", "effort"):
            values: list[float] = []
            try:
                for get in self._getters[role]:
                    values.extend(flatten(get(msg)))
            except (DataError, AttributeError, IndexError, TypeError) as err:
                raise DataError(f"{self.where}: {role} = {self.fields[role]} cannot be read "
                                f"from a message on {self.topic}: {err}") from err
            arrays.append(np.asarray(values, dtype=float))
        if self.fixed_names is not None:
            names = self.fixed_names
        else:
            assert self._names_get is not None
            names = tuple(str(n) for n in self._names_get(msg))
        index = self._index(names, (len(arrays[0]), len(arrays[1]), len(arrays[2])))
        return self._stamp(msg), np.concatenate([a[index] for a in arrays])
