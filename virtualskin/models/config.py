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
from virtualskin.models import tables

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


TORQUE_SOURCES = ("sensor", "motor_current")
"""Where a robot's joint torques come from: joint torque sensors (the output torque) or the
motor current (the motor's torque: gearbox friction and a torque-constant error lie between
it and the joint)."""
TIME_SOURCES = ("receive", "tick")
"""What stamps a message without a header: the log's receive time, or a fit of its counter."""


@dataclass(frozen=True)
class JointTorqueConfig:
    """The joint-torque source of a robot and its error model.

    ``source``: one of ``TORQUE_SOURCES``. ``torque_constant_error``: relative 1-sigma of each
    joint's torque constant (0 for a torque sensor). ``coulomb_nm`` / ``viscous_nms``: per
    joint Coulomb [N·m] and viscous [N·m·s/rad] friction priors between the motor and the
    joint (the ``*_default`` when a joint is not listed); the simulator applies them and,
    with ``source = "motor_current"``, the reported torque includes them.
    """

    source: str = "sensor"
    torque_constant_error: float = 0.0
    coulomb_default: float = 0.0
    coulomb_nm: dict[str, float] = field(default_factory=dict)
    viscous_default: float = 0.0
    viscous_nms: dict[str, float] = field(default_factory=dict)

    def coulomb_of(self, joint: str) -> float:
        """Coulomb friction prior of ``joint`` [N·m]."""
        return self.coulomb_nm.get(joint, self.coulomb_default)

    def viscous_of(self, joint: str) -> float:
        """Viscous friction prior of ``joint`` [N·m·s/rad]."""
        return self.viscous_nms.get(joint, self.viscous_default)

    @property
    def joints(self) -> tuple[str, ...]:
        """Joints named in the friction tables."""
        return tuple(dict.fromkeys((*self.coulomb_nm, *self.viscous_nms)))


@dataclass(frozen=True)
class LowStateConfig:
    """A vendor message that carries the whole proprioceptive state (Unitree ``LowState``).

    ``topic``: where the log holds it; ``low_rate_topic``: a low-rate copy used (with a
    warning) when ``topic`` is absent. ``type``: its message type. ``mode_pr`` /
    ``mode_machine``: the values every message must carry. ``rate_hz``: nominal rate [Hz].
    ``time``: one of ``TIME_SOURCES``. ``motors``: URDF joint of each motor slot, slot 0 first.
    """

    topic: str
    type: str
    motors: tuple[str, ...]
    mode_pr: int
    mode_machine: int
    rate_hz: float
    time: str = "receive"
    low_rate_topic: str = ""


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
    joint_torque: JointTorqueConfig = field(default_factory=JointTorqueConfig)
    lowstate: LowStateConfig | None = None
    description: str = ""
    source: Path | None = None
    friction_coefficient: float = 0.5
    """Coulomb friction coefficient μ [1] of the feet on the ground: the friction pyramid of
    the foot wrenches that the estimator fits when a foot has no F/T sensor."""
    sha256: str = ""

    def armature_of(self, joint: str) -> float:
        """Rotor inertia reflected at ``joint`` [kg·m²] (the default when not listed)."""
        return self.armature.get(joint, self.armature_default)

    def check_joints(self, joint_names: tuple[str, ...]) -> None:
        """ModelError unless every joint the config names is one of the URDF's
        ``joint_names`` and ``lowstate.motors`` gives every one of them a slot."""
        named = [(joint, "joint_torque.coulomb_nm") for joint in self.joint_torque.coulomb_nm]
        named += [(joint, "joint_torque.viscous_nms")
                  for joint in self.joint_torque.viscous_nms]
        if self.lowstate is not None:
            named += [(joint, "lowstate.motors") for joint in self.lowstate.motors]
        for joint, key in named:
            if joint not in joint_names:
                raise ModelError(f"{self.name}: {key}: "
                                 + tables.unknown_message("joint", joint, f"'{joint}'",
                                                          joint_names))
        if self.lowstate is not None:
            unmapped = [j for j in joint_names if j not in self.lowstate.motors]
            if unmapped:
                raise ModelError(f"{self.name}: lowstate.motors gives no motor slot to "
                                 f"{len(unmapped)} of the URDF's {len(joint_names)} joints: "
                                 + ", ".join(unmapped))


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


GEOMETRY_CHOICES = ("mesh", "inertia")

_NAME = tables.Text(nonempty=True)
FT_SENSOR_SCHEMA = tables.Table(
    {"name": _NAME, "frame": _NAME, "contact": _NAME, "topic": _NAME,
     "sign": tables.Number(choices=(1.0, -1.0)), "below": tables.Texts()},
    required=("name", "frame", "contact"), defaults={"sign": 1.0, "below": ()})
CONTACT_SCHEMA = tables.Table(
    {"name": _NAME, "frame": _NAME,
     "sole": tables.Numbers(5, tables.Number(unit="m"),
                            meaning="[x_min, x_max, y_min, y_max, z] [m]")},
    required=("name", "frame"), defaults={"sole": ()})
JOINT_TORQUE_SCHEMA = tables.Table(
    {"source": tables.Text(choices=TORQUE_SOURCES),
     "torque_constant_error": tables.Number(low=0.0, high=1.0, open_high=True),
     "coulomb_nm": tables.Entries(tables.Number(low=0.0, unit="N·m"), placeholder="<joint>"),
     "viscous_nms": tables.Entries(tables.Number(low=0.0, unit="N·m·s/rad"),
                                   placeholder="<joint>")},
    defaults={"source": "sensor", "torque_constant_error": 0.0, "coulomb_nm": {},
              "viscous_nms": {}})
LOWSTATE_SCHEMA = tables.Table(
    {"topic": _NAME, "low_rate_topic": tables.Text(), "type": _NAME,
     "mode_pr": tables.Integer(0, 255), "mode_machine": tables.Integer(0, 255),
     "rate_hz": tables.Number(low=0.0, open_low=True, unit="Hz"),
     "time": tables.Text(choices=TIME_SOURCES), "motors": tables.Texts(nonempty=True)},
    required=("topic", "type", "mode_pr", "mode_machine", "rate_hz", "motors"),
    defaults={"time": "receive", "low_rate_topic": ""})
CONFIG_SCHEMA = tables.Table(
    {"name": _NAME, "description": tables.Text(), "urdf": _NAME, "base_link": _NAME,
     "imu_frame": _NAME, "ft_sensors": tables.Tables(FT_SENSOR_SCHEMA),
     "contacts": tables.Tables(CONTACT_SCHEMA),
     "geometry": tables.Text(choices=GEOMETRY_CHOICES), "search_links": tables.Texts(),
     "exclude_links": tables.Texts(),
     "armature": tables.Entries(tables.Number(low=0.0, unit="kg·m²"), placeholder=""),
     "topics": tables.Table({"joint_states": _NAME, "imu": _NAME, "odom": _NAME},
                            defaults={"joint_states": "/joint_states", "imu": "/imu",
                                      "odom": "/odom"}),
     "joint_torque": JOINT_TORQUE_SCHEMA, "lowstate": LOWSTATE_SCHEMA,
     "friction_coefficient": tables.Number(low=0.0, open_low=True, unit="1")},
    required=("name", "urdf", "base_link", "imu_frame", "contacts"),
    defaults={"description": "", "geometry": "mesh", "search_links": (), "exclude_links": (),
              "friction_coefficient": 0.5,
              "ft_sensors": [], "armature": {}, "topics": {"joint_states": "/joint_states",
                                                           "imu": "/imu", "odom": "/odom"}})
"""The robot config's schema (docs/robot-config.md): every key, type and range, at every level."""


def parse_config(data: dict[str, Any], relative_to: Path, source: Path | None = None
                 ) -> RobotConfig:
    """Validate a parsed TOML table into a ``RobotConfig``; errors name the key path.

    Unknown keys at any level are refused (naming the nearest valid one), numbers must be
    finite and in range (armature ≥ 0, sign ±1), names unique.
    """
    where = f"robot config {source}" if source else "robot config"
    table = tables.check(CONFIG_SCHEMA, data, where, ModelError)
    urdf = resolve_urdf(table["urdf"], relative_to)

    contacts = []
    for i, entry in enumerate(table["contacts"]):
        sole = entry["sole"]
        if sole and not (sole[0] < sole[1] and sole[2] < sole[3]):
            raise ModelError(f"{where}: contacts[{i}].sole must have x_min < x_max and "
                             f"y_min < y_max, got {list(sole)}")
        contacts.append(ContactConfig(name=entry["name"], frame=entry["frame"], sole=sole))
    contact_names = [c.name for c in contacts]
    _unique(contact_names, "contacts", where)

    sensors = []
    for i, entry in enumerate(table["ft_sensors"]):
        if entry["contact"] not in contact_names:
            raise ModelError(f"{where}: ft_sensors[{i}].contact: '{entry['contact']}' is not a "
                             f"contact{tables.nearest(entry['contact'], contact_names)}; "
                             "contacts: " + ", ".join(contact_names))
        sensors.append(FTSensorConfig(
            name=entry["name"], frame=entry["frame"], contact=entry["contact"],
            topic=entry.get("topic", f"/ft/{entry['name']}"), sign=entry["sign"],
            below=entry["below"]))
    _unique([s.name for s in sensors], "ft_sensors", where)

    armature = dict(table["armature"])
    armature_default = armature.pop("default", 0.0)
    lowstate = None
    if "lowstate" in table:
        entry = table["lowstate"]
        motors = entry["motors"]
        for i, name in enumerate(motors):
            if name in motors[:i]:
                raise ModelError(f"{where}: lowstate.motors[{i}] '{name}' is also motor "
                                 f"{motors.index(name)}; each joint has one motor slot")
        lowstate = LowStateConfig(
            topic=entry["topic"], low_rate_topic=entry["low_rate_topic"], type=entry["type"],
            motors=motors, mode_pr=entry["mode_pr"], mode_machine=entry["mode_machine"],
            rate_hz=entry["rate_hz"], time=entry["time"])
    return RobotConfig(
        name=table["name"],
        description=table["description"],
        urdf=urdf,
        base_link=table["base_link"],
        imu_frame=table["imu_frame"],
        ft_sensors=tuple(sensors),
        contacts=tuple(contacts),
        geometry=table["geometry"],
        search_links=tuple(table["search_links"]),
        exclude_links=tuple(table["exclude_links"]),
        armature_default=armature_default,
        armature=armature,
        topics=TopicConfig(**table["topics"]),
        joint_torque=_joint_torque(table.get("joint_torque")),
        lowstate=lowstate,
        source=source,
        friction_coefficient=table["friction_coefficient"],
    )


def _joint_torque(entry: dict[str, Any] | None) -> JointTorqueConfig:
    if entry is None:
        return JointTorqueConfig()
    coulomb, viscous = dict(entry["coulomb_nm"]), dict(entry["viscous_nms"])
    return JointTorqueConfig(
        source=entry["source"], torque_constant_error=entry["torque_constant_error"],
        coulomb_default=coulomb.pop("default", 0.0), coulomb_nm=coulomb,
        viscous_default=viscous.pop("default", 0.0), viscous_nms=viscous)


def _unique(names: list[str], key: str, where: str) -> None:
    seen: set[str] = set()
    for i, name in enumerate(names):
        if name in seen:
            raise ModelError(f"{where}: {key}[{i}].name '{name}' is used twice; names must be "
                             "unique")
        seen.add(name)
