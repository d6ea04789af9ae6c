"""A robot's joint calibration: per-joint torque offset, Coulomb and viscous friction, torque-constant scale.

A current-sensing drive reports a torque ``tau_m`` that is not the torque at the joint's
output. ``JointCalibration`` holds, per joint, what maps one to the other
(docs/identify.md, "Joint friction and torque constant"):

    tau = scale * tau_m - offset - coulomb * sign_smooth(dq) - viscous * dq

with ``sign_smooth(dq) = tanh(dq / sign_velocity)`` (``sign_velocity`` [rad/s] is stored in
the file). Each parameter has its 1σ and an ``identifiable`` flag: False when the motion it
was fitted on could not tell it (then it holds its prior). The file is TOML
(``joints.toml``), written and read here; ``JOINTS_MARKER`` recognises one virtualskin wrote.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import tomli_w

from virtualskin.errors import DataError, ModelError
from virtualskin.files import Marker, atomic_write
from virtualskin.models.conventions import FloatArray
from virtualskin.models.tables import plain

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel

JOINTS_FORMAT = "virtualskin.joints"
"""The ``format`` key of every ``joints.toml`` virtualskin writes (its mark)."""
JOINTS_VERSION = 1
PARAMETERS: tuple[str, ...] = ("offset", "coulomb", "viscous", "scale")
"""The four parameters of a joint, in the order of ``values`` and ``std`` columns."""
UNITS: Mapping[str, str] = {"offset": "nm", "coulomb": "nm", "viscous": "nms", "scale": ""}
"""The unit suffix of each parameter's key in the file (``offset_nm``, ``viscous_nms``, ``scale``)."""
DEFAULT_SIGN_VELOCITY = 0.01
"""[rad/s] Default ``sign_velocity`` of ``sign_smooth``."""
MAX_FILE_BYTES = 1 << 20
SCALE_RANGE = (0.5, 2.0)
"""A torque scale outside this range is refused: not a calibration of a working drive."""
VISCOUS_SLACK_NMS = 0.05
"""[N·m·s/rad] A viscous friction below minus this is refused (an identification of a
frictionless joint may come out a hair below zero; a clearly negative one drives it)."""


def sign_smooth(dq: FloatArray, sign_velocity: float) -> FloatArray:
    """``tanh(dq / sign_velocity)``: the sign of the joint velocity ``dq`` [rad/s], smoothed
    over ``sign_velocity`` [rad/s] (a dry friction that saturates within a few times it)."""
    return np.asarray(np.tanh(np.asarray(dq, dtype=float) / sign_velocity))


def _key(parameter: str) -> str:
    unit = UNITS[parameter]
    return f"{parameter}_{unit}" if unit else parameter


def _std_key(parameter: str) -> str:
    unit = UNITS[parameter]
    return f"{parameter}_std_{unit}" if unit else f"{parameter}_std"


@dataclass(frozen=True)
class JointCalibration:
    """Per-joint calibration of the measured joint torques (module docstring).

    ``robot``: the robot's name; ``joints``: joint names, in the order of the rows.
    ``values`` (nj, 4) and ``std`` (nj, 4): ``offset`` [N·m], ``coulomb`` [N·m],
    ``viscous`` [N·m·s/rad], ``scale`` [-] and their 1σ (``PARAMETERS`` order).
    ``identifiable`` (nj, 4): whether the motion identified each (False: the prior is kept).
    ``sign_velocity`` [rad/s] of ``sign_smooth``. ``meta``: free provenance (dataset, fit
    figures), written under ``[fit]``.
    """

    robot: str
    joints: tuple[str, ...]
    values: FloatArray
    std: FloatArray
    identifiable: np.ndarray
    sign_velocity: float = DEFAULT_SIGN_VELOCITY
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        nj = len(self.joints)
        values = np.asarray(self.values, dtype=float)
        std = np.asarray(self.std, dtype=float)
        ident = np.asarray(self.identifiable, dtype=bool)
        for name, array in (("values", values), ("std", std), ("identifiable", ident)):
            if array.shape != (nj, len(PARAMETERS)):
                raise ModelError(f"joint calibration: {name} has shape {array.shape}, expected "
                                 f"({nj}, {len(PARAMETERS)})")
        if len(set(self.joints)) != nj:
            raise ModelError("joint calibration: a joint is listed twice")
        for array, what in ((values, "value"), (std, "1σ")):
            bad = [f"{self.joints[i]}.{PARAMETERS[k]}" for i, k in zip(*np.nonzero(~np.isfinite(array)),
                                                                        strict=True)]
            if bad:
                raise ModelError(f"joint calibration of {self.robot}: non-finite {what} of "
                                 + ", ".join(bad[:6]) + (", ..." if len(bad) > 6 else ""))
        negative = [f"{self.joints[i]}.{PARAMETERS[k]}" for i, k in zip(*np.nonzero(std < 0), strict=True)]
        if negative:
            raise ModelError(f"joint calibration of {self.robot}: negative 1σ of " + ", ".join(negative[:6]))
        scale = values[:, PARAMETERS.index("scale")]
        wild = [self.joints[i] for i in np.flatnonzero(~((scale >= SCALE_RANGE[0])
                                                           & (scale <= SCALE_RANGE[1])))]
        if wild:
            raise ModelError(f"joint calibration of {self.robot}: torque scale outside "
                             f"[{SCALE_RANGE[0]:g}, {SCALE_RANGE[1]:g}] for " + ", ".join(wild[:6])
                             + " (a drive's torque constant is off by percents, not by factors)")
        viscous = values[:, PARAMETERS.index("viscous")]
        reverse = [self.joints[i] for i in np.flatnonzero(viscous < -VISCOUS_SLACK_NMS)]
        if reverse:
            raise ModelError(f"joint calibration of {self.robot}: negative viscous friction "
                             f"(< −{VISCOUS_SLACK_NMS:g} N·m·s/rad, it would drive the joint) "
                             "for " + ", ".join(reverse[:6]))
        if not (math.isfinite(self.sign_velocity) and self.sign_velocity > 0):
            raise ModelError(f"joint calibration of {self.robot}: sign_velocity_rads must be a "
                             f"positive finite number, got {self.sign_velocity}")
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "std", std)
        object.__setattr__(self, "identifiable", ident)

    # ------------------------------------------------------------------ columns
    def column(self, parameter: str) -> FloatArray:
        """One parameter (nj,) of every joint (``PARAMETERS``)."""
        return np.asarray(self.values[:, PARAMETERS.index(parameter)])

    @property
    def offset_nm(self) -> FloatArray:
        return self.column("offset")

    @property
    def coulomb_nm(self) -> FloatArray:
        return self.column("coulomb")

    @property
    def viscous_nms(self) -> FloatArray:
        return self.column("viscous")

    @property
    def scale(self) -> FloatArray:
        return self.column("scale")

    # ------------------------------------------------------------------ use
    def correct(self, tau: FloatArray, dq: FloatArray) -> FloatArray:
        """The joint output torque (N, nj) [N·m] from the measured ``tau`` (N, nj) [N·m] and
        the joint velocities ``dq`` (N, nj) [rad/s], joints in ``joints`` order:
        ``scale * tau − offset − coulomb * sign_smooth(dq) − viscous * dq``."""
        tau = np.asarray(tau, dtype=float)
        dq = np.asarray(dq, dtype=float)
        nj = len(self.joints)
        if tau.shape != dq.shape or tau.ndim != 2 or tau.shape[1] != nj:
            raise ModelError(f"joint calibration of {self.robot}: tau and dq must both be (N, {nj}), "
                             f"got {tau.shape} and {dq.shape}")
        return np.asarray(self.scale * tau - self.offset_nm
                          - self.coulomb_nm * sign_smooth(dq, self.sign_velocity) - self.viscous_nms * dq)

    def for_robot(self, robot: RobotModel) -> JointCalibration:
        """This calibration checked against ``robot`` and put in its joint order.

        ModelError for another robot's calibration (naming both) or when joints are missing
        from it or unknown to the robot (naming them)."""
        if self.robot != robot.name:
            raise ModelError(f"the joint calibration is for robot '{self.robot}', not '{robot.name}'")
        missing = [j for j in robot.joint_names if j not in self.joints]
        unknown = [j for j in self.joints if j not in robot.joint_names]
        if missing or unknown:
            parts = []
            if missing:
                parts.append(f"lacks {len(missing)} joint(s) of {robot.name}: " + ", ".join(missing))
            if unknown:
                parts.append(f"names {len(unknown)} joint(s) {robot.name} does not have: "
                             + ", ".join(unknown))
            raise ModelError("the joint calibration " + "; ".join(parts))
        order = [self.joints.index(j) for j in robot.joint_names]
        return JointCalibration(self.robot, tuple(robot.joint_names), self.values[order], self.std[order],
                                self.identifiable[order], self.sign_velocity, self.meta)

    def digest(self) -> str:
        """sha256 (hex) of the calibration's content (robot, joints, values, 1σ, flags,
        ``sign_velocity``; not ``meta``): what a cache key records."""
        content = {"robot": self.robot, "sign_velocity": float(self.sign_velocity),
                   "joints": {name: {"values": [float(x) for x in self.values[i]],
                                     "std": [float(x) for x in self.std[i]],
                                     "identifiable": [bool(x) for x in self.identifiable[i]]}
                              for i, name in enumerate(self.joints)}}
        text = json.dumps(content, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    # ------------------------------------------------------------------ file
    def document(self) -> dict[str, Any]:
        """The ``joints.toml`` document as a dict (docs/identify.md)."""
        joints: dict[str, Any] = {}
        for i, name in enumerate(self.joints):
            entry: dict[str, Any] = {}
            for k, parameter in enumerate(PARAMETERS):
                entry[_key(parameter)] = float(self.values[i, k])
                entry[_std_key(parameter)] = float(self.std[i, k])
            entry["identifiable"] = {parameter: bool(self.identifiable[i, k])
                                     for k, parameter in enumerate(PARAMETERS)}
            joints[name] = entry
        doc: dict[str, Any] = {"format": JOINTS_FORMAT, "version": JOINTS_VERSION, "robot": self.robot,
                               "sign_velocity_rads": float(self.sign_velocity), "joints": joints}
        if self.meta:
            doc["fit"] = plain(self.meta)
        return doc

    def to_toml(self) -> str:
        return tomli_w.dumps(self.document())

    def write(self, path: str | Path) -> None:
        """Write ``joints.toml`` at ``path`` atomically (temporary, read back and checked by
        sha256, then renamed). The caller applies the replace rule (``JOINTS_MARKER``)."""
        data = self.to_toml().encode("utf-8")
        expected = hashlib.sha256(data).hexdigest()

        def write(temporary: Path) -> None:
            temporary.write_bytes(data)
            if hashlib.sha256(temporary.read_bytes()).hexdigest() != expected:
                raise DataError(f"writing {path}: the file read back differs from what was written")

        atomic_write(path, write)

    @classmethod
    def from_document(cls, doc: Mapping[str, Any], where: str = "joint calibration") -> JointCalibration:
        """The calibration in a parsed ``joints.toml`` (ModelError naming ``where`` and the key)."""
        if doc.get("format") != JOINTS_FORMAT:
            raise ModelError(f"{where} is not a virtualskin joint calibration (format = "
                             f"\"{JOINTS_FORMAT}\" expected, got {doc.get('format')!r})")
        if doc.get("version") != JOINTS_VERSION:
            raise ModelError(f"{where}: version {doc.get('version')!r} is not supported "
                             f"(expected {JOINTS_VERSION})")
        robot = doc.get("robot")
        joints = doc.get("joints")
        if not isinstance(robot, str) or not robot:
            raise ModelError(f"{where}: 'robot' must name the robot")
        if not isinstance(joints, Mapping) or not joints:
            raise ModelError(f"{where}: no [joints.<name>] table")
        names = tuple(joints)
        values = np.empty((len(names), len(PARAMETERS)))
        std = np.empty_like(values)
        ident = np.zeros(values.shape, dtype=bool)
        for i, name in enumerate(names):
            entry = joints[name]
            if not isinstance(entry, Mapping):
                raise ModelError(f"{where}: joints.{name} must be a table")
            flags = entry.get("identifiable", {})
            for k, parameter in enumerate(PARAMETERS):
                for array, key in ((values, _key(parameter)), (std, _std_key(parameter))):
                    value = entry.get(key)
                    if isinstance(value, bool) or not isinstance(value, int | float):
                        raise ModelError(f"{where}: joints.{name}.{key} must be a number, got {value!r}")
                    array[i, k] = float(value)
                flag = flags.get(parameter, False) if isinstance(flags, Mapping) else False
                if not isinstance(flag, bool):
                    raise ModelError(f"{where}: joints.{name}.identifiable.{parameter} must be true or false")
                ident[i, k] = flag
        velocity = doc.get("sign_velocity_rads", DEFAULT_SIGN_VELOCITY)
        if isinstance(velocity, bool) or not isinstance(velocity, int | float):
            raise ModelError(f"{where}: sign_velocity_rads must be a number, got {velocity!r}")
        try:
            return cls(robot, names, values, std, ident, float(velocity), dict(doc.get("fit", {})))
        except ModelError as err:
            raise ModelError(f"{where}: {err}") from err

    @classmethod
    def read(cls, path: str | Path) -> JointCalibration:
        """The calibration in the file ``path`` (DataError when it cannot be read or parsed)."""
        path = Path(path)
        try:
            if not path.is_file():
                raise DataError(f"joint calibration {path}: no such file")
            if path.stat().st_size > MAX_FILE_BYTES:
                raise DataError(f"joint calibration {path}: larger than {MAX_FILE_BYTES} bytes")
            text = path.read_bytes().decode("utf-8")
        except OSError as err:
            raise DataError(f"cannot read joint calibration {path}: {err.strerror or err}") from err
        except UnicodeDecodeError as err:
            raise DataError(f"joint calibration {path} is not UTF-8 text") from err
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise DataError(f"joint calibration {path} is not valid TOML: {err}") from err
        return cls.from_document(doc, f"joint calibration {path}")

    @classmethod
    def load(cls, path: str | Path, robot: RobotModel) -> JointCalibration:
        """The calibration in ``path``, checked against ``robot`` and in its joint order
        (``read`` then ``for_robot``)."""
        calibration = cls.read(path)
        try:
            return calibration.for_robot(robot)
        except ModelError as err:
            raise ModelError(f"{path}: {err}") from err

    @classmethod
    def prior(cls, robot: RobotModel, sign_velocity: float = DEFAULT_SIGN_VELOCITY) -> JointCalibration:
        """The robot config's priors (``[joint_torque]``): offset 0, its Coulomb and viscous
        friction, scale 1; 1σ from ``prior_std``; nothing identified."""
        values = np.array([[0.0, robot.config.joint_torque.coulomb_of(j),
                            robot.config.joint_torque.viscous_of(j), 1.0] for j in robot.joint_names])
        std = np.array([prior_std(robot, j) for j in robot.joint_names])
        return cls(robot.name, tuple(robot.joint_names), values, std,
                   np.zeros(values.shape, dtype=bool), sign_velocity)


PRIOR_OFFSET_STD = 0.5
"""[N·m] 1σ of an unidentified torque offset (current-sensor offsets are a few tenths of N·m)."""
PRIOR_SCALE_STD = 0.05
"""1σ of an unidentified torque-constant scale when the config gives no ``torque_constant_error``."""


def prior_std(robot: RobotModel, joint: str) -> tuple[float, float, float, float]:
    """1σ of each parameter's prior (``PARAMETERS`` order): ``PRIOR_OFFSET_STD``, the config's
    Coulomb and viscous priors themselves (100 %), its ``torque_constant_error``
    (``PRIOR_SCALE_STD`` when 0)."""
    config = robot.config.joint_torque
    return (PRIOR_OFFSET_STD, abs(config.coulomb_of(joint)), abs(config.viscous_of(joint)),
            config.torque_constant_error or PRIOR_SCALE_STD)


def _is_joints_file(path: Path) -> bool:
    if path.is_symlink() or not path.is_file() or path.stat().st_size > MAX_FILE_BYTES:
        return False
    return tomllib.loads(path.read_text(encoding="utf-8")).get("format") == JOINTS_FORMAT


JOINTS_MARKER = Marker("joint calibration", f'TOML with format = "{JOINTS_FORMAT}"', _is_joints_file)
"""Recognises a ``joints.toml`` virtualskin wrote (``files.check_output``)."""
