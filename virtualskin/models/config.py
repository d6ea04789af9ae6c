"""Robot configs: the TOML schema that names a robot's URDF, sensors, contacts and topics.

A config is a small TOML file (built-ins in ``virtualskin/models/configs/``; the schema is
documented in ``docs/robot-config.md``). It is parsed into frozen dataclasses here; whether
its frames exist in the URDF is checked when the ``RobotModel`` is built.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from virtualskin.errors import ModelError

CONFIG_DIR = Path(__file__).parent / "configs"
ERD_SCHEME = "erd://"


@dataclass(frozen=True)
class FTSensorConfig:
    """A 6-axis force/torque sensor.

    ``frame``: the URDF frame the reading is expressed in and taken about.
    ``contact``: name of the contact whose wrench the sensor carries.
    ``sign``: +1 when the hardware reports the wrench exerted by what lies below the sensor
    on the robot above (virtualskin's convention), -1 when it reports the opposite.
    ``below``: URDF links between the sensor and the ground (their inertia is accounted for
    by the estimator); empty means "the body whose joint frame is ``frame``".
    """

    name: str
    frame: str
    contact: str
    topic: str
    sign: float = 1.0
    below: tuple[str, ...] = ()


@dataclass(frozen=True)
class ContactConfig:
    """A 6-D foot contact: the foot's URDF frame, fixed to the ground while in stance.

    ``sole``: optional box ``[x_min, x_max, y_min, y_max, z]`` in the contact frame [m] that
    the simulator adds as the foot's collision shape when the URDF has none it can load.
    """

    name: str
    frame: str
    sole: tuple[float, ...] = ()


@dataclass(frozen=True)
class TopicConfig:
    """Topic names of the robot's own sensor streams."""

    joint_states: str = "/joint_states"
    imu: str = "/imu"
    odom: str = "/odom"


@dataclass(frozen=True)
class RobotConfig:
    """Everything virtualskin needs to know about a robot beyond its URDF."""

    name: str
    urdf: Path
    base_link: str
    imu_frame: str
    ft_sensors: tuple[FTSensorConfig, ...]
    contacts: tuple[ContactConfig, ...]
    geometry: str = "mesh"
    search_links: tuple[str, ...] = ()
    exclude_links: tuple[str, ...] = ()
    armature_default: float = 0.0
    armature: dict[str, float] = field(default_factory=dict)
    topics: TopicConfig = field(default_factory=TopicConfig)
    description: str = ""
    source: Path | None = None
    sha256: str = ""

    def armature_of(self, joint: str) -> float:
        """Rotor inertia reflected at ``joint`` [kg·m²] (the default when not listed)."""
        return self.armature.get(joint, self.armature_default)


def builtin_names() -> list[str]:
    """Names of the built-in robot configs."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))


def example_robot_data_dir() -> Path:
    """The ``robots/`` folder of the installed example-robot-data package."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as err:
        raise ModelError("example-robot-data is not installed (pip install example-robot-data)"
                         ) from err
    root = Path(str(dist.locate_file("cmeel.prefix/share/example-robot-data/robots")))
    if not root.is_dir():
        raise ModelError(f"example-robot-data is installed but {root} does not exist")
    return root


def resolve_urdf(spec: str, relative_to: Path) -> Path:
    """A URDF path from a config value: ``erd://PATH`` (inside example-robot-data) or a path."""
    if spec.startswith(ERD_SCHEME):
        path = example_robot_data_dir() / spec[len(ERD_SCHEME):]
    else:
        path = Path(spec).expanduser()
        if not path.is_absolute():
            path = relative_to / path
    if not path.is_file():
        raise ModelError(f"URDF '{spec}' does not exist (looked at {path})")
    return path


def load_config(name_or_path: str | Path) -> RobotConfig:
    """Load a built-in config by name (``g1``) or a user's TOML file by path."""
    text_name = str(name_or_path)
    path = Path(text_name).expanduser()
    if text_name in builtin_names():
        path = CONFIG_DIR / f"{text_name}.toml"
    elif not (path.suffix == ".toml" or path.exists()):
        raise ModelError(
            f"robot '{text_name}' is neither a built-in nor a file; built-ins: "
            + ", ".join(builtin_names())
        )
    if not path.is_file():
        raise ModelError(f"robot config '{text_name}' does not exist")
    raw = path.read_bytes()
    try:
        data = tomllib.loads(raw.decode())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ModelError(f"robot config {path}: not valid TOML: {err}") from err
    config = parse_config(data, relative_to=path.parent, source=path)
    return _with_hash(config, raw)


def _with_hash(config: RobotConfig, raw: bytes) -> RobotConfig:
    from dataclasses import replace

    return replace(config, sha256=hashlib.sha256(raw).hexdigest())


_TOP_KEYS = {
    "name", "description", "urdf", "base_link", "imu_frame", "ft_sensors", "contacts",
    "geometry", "search_links", "exclude_links", "armature", "topics",
}
GEOMETRY_CHOICES = ("mesh", "inertia")


def _get(table: dict[str, Any], key: str, kind: type | tuple[type, ...], where: str,
         default: Any = ...) -> Any:
    if key not in table:
        if default is ...:
            raise ModelError(f"{where}: missing field '{key}'")
        return default
    value = table[key]
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        names = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__ for k in kind)
        raise ModelError(f"{where}: field '{key}' must be {names}, got {type(value).__name__}")
    return value


def _str_list(table: dict[str, Any], key: str, where: str) -> tuple[str, ...]:
    values = _get(table, key, list, where, default=[])
    if not all(isinstance(v, str) for v in values):
        raise ModelError(f"{where}: field '{key}' must be a list of strings")
    return tuple(values)


def parse_config(data: dict[str, Any], relative_to: Path, source: Path | None = None
                 ) -> RobotConfig:
    """Validate a parsed TOML table into a ``RobotConfig``; errors name the field."""
    where = f"robot config {source}" if source else "robot config"
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise ModelError(f"{where}: unknown field '{unknown[0]}'; fields: "
                         + ", ".join(sorted(_TOP_KEYS)))
    name = _get(data, "name", str, where)
    urdf = resolve_urdf(_get(data, "urdf", str, where), relative_to)
    geometry = _get(data, "geometry", str, where, default="mesh")
    if geometry not in GEOMETRY_CHOICES:
        raise ModelError(f"{where}: field 'geometry' is '{geometry}'; choices: "
                         + ", ".join(GEOMETRY_CHOICES))

    topics_table = _get(data, "topics", dict, where, default={})
    topics = TopicConfig(
        joint_states=_get(topics_table, "joint_states", str, f"{where} [topics]",
                          default="/joint_states"),
        imu=_get(topics_table, "imu", str, f"{where} [topics]", default="/imu"),
        odom=_get(topics_table, "odom", str, f"{where} [topics]", default="/odom"),
    )

    contacts = []
    for i, table in enumerate(_get(data, "contacts", list, where)):
        w = f"{where} contacts[{i}]"
        if not isinstance(table, dict):
            raise ModelError(f"{w}: must be a table")
        sole = _get(table, "sole", list, w, default=[])
        if sole and (len(sole) != 5 or not all(isinstance(x, int | float) for x in sole)):
            raise ModelError(f"{w}: field 'sole' must be 5 numbers [x_min, x_max, y_min, y_max, z]")
        contacts.append(ContactConfig(name=_get(table, "name", str, w),
                                      frame=_get(table, "frame", str, w),
                                      sole=tuple(float(x) for x in sole)))
    contact_names = [c.name for c in contacts]

    sensors = []
    for i, table in enumerate(_get(data, "ft_sensors", list, where)):
        w = f"{where} ft_sensors[{i}]"
        if not isinstance(table, dict):
            raise ModelError(f"{w}: must be a table")
        sensor = FTSensorConfig(
            name=_get(table, "name", str, w),
            frame=_get(table, "frame", str, w),
            contact=_get(table, "contact", str, w),
            topic=_get(table, "topic", str, w, default=f"/ft/{table.get('name', '')}"),
            sign=_get(table, "sign", float, w, default=1.0),
            below=_str_list(table, "below", w),
        )
        if sensor.contact not in contact_names:
            raise ModelError(f"{w}: contact '{sensor.contact}' is not a contact; contacts: "
                             + ", ".join(contact_names))
        if sensor.sign not in (1.0, -1.0):
            raise ModelError(f"{w}: field 'sign' must be 1 or -1, got {sensor.sign}")
        sensors.append(sensor)

    armature_table = _get(data, "armature", dict, where, default={})
    armature: dict[str, float] = {}
    armature_default = 0.0
    for key in armature_table:
        value = _get(armature_table, key, float, f"{where} [armature]")
        if value < 0:
            raise ModelError(f"{where} [armature]: '{key}' must be ≥ 0, got {value}")
        if key == "default":
            armature_default = value
        else:
            armature[key] = value

    return RobotConfig(
        name=name,
        description=_get(data, "description", str, where, default=""),
        urdf=urdf,
        base_link=_get(data, "base_link", str, where),
        imu_frame=_get(data, "imu_frame", str, where),
        ft_sensors=tuple(sensors),
        contacts=tuple(contacts),
        geometry=geometry,
        search_links=_str_list(data, "search_links", where),
        exclude_links=_str_list(data, "exclude_links", where),
        armature_default=armature_default,
        armature=armature,
        topics=topics,
        source=source,
    )
