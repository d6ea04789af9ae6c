"""Simulated experiments: built-in scenarios and user TOML files, parsed, validated and resolved.

A scenario is force episodes (a force on a link, at a point of its surface, ramped in and
out), an optional motion (sinusoids on the balancing controller's references) and an
optional payload. The TOML schema and every default are in docs/simulate.md. Resolving an
episode against a robot draws what the scenario left open (the point, the exact direction)
from the run's seed.
"""

from __future__ import annotations

import math
import tomllib
import weakref
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from virtualskin.data.sim.controller import G1_STANCE, Targets
from virtualskin.data.sim.world import BACKPACK_DEFAULT
from virtualskin.errors import ModelError, SimulationError
from virtualskin.models.conventions import FloatArray
from virtualskin.models.inertia import Payload, box_inertia
from virtualskin.models.tables import unknown_message

BoolArray = NDArray[np.bool_]

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel

DIRECTIONS = ("push", "pull", "random")
CONE_HALF_ANGLE = math.radians(45.0)
MOTION_TARGETS = ("pelvis_z", "pelvis_roll", "pelvis_pitch", "pelvis_yaw",
                  "torso_roll", "torso_pitch", "torso_yaw")
SETTLE = 1.0
"""Default start [s] of the first episode or motion: time to settle in the stance."""
TAIL = 1.5
"""Default time [s] simulated after the last episode ends."""
OCCLUSION_REACH = 0.5
"""A surface point is hidden when another link lies within this distance [m] along its
outward normal (the way a hand would come)."""
DIRECTION_DRAWS = 20
"""Draws of a push/pull direction until its line is clear of the link's own surface (the
last draw is kept otherwise)."""
SELF_CLEARANCE = 1e-3
"""[m] Offset along the ray before a surface point's own-mesh occlusion test (the point's own
face is not a crossing)."""
RAMP = 0.8
"""Default duration [s] of a force's ramp in and of its ramp out (cosine): a person leaning
on the robot rather than a kick, which a robot with both feet fixed could not resist."""


# --------------------------------------------------------------------------- values
@dataclass(frozen=True)
class Episode:
    """One external force, as a scenario states it.

    ``link``: link name; ``point``: link-frame point ``(3,)`` [m] (projected onto the
    surface) or ``None`` for a random reachable surface point; ``force``: world-frame force
    ``(3,)`` [N], or ``None`` to use ``magnitude`` [N] and ``direction``; ``start`` [s]:
    the ramp-in begins; ``ramp`` [s]: duration of each (cosine) ramp; ``hold`` [s]: time at
    full force between the ramps.
    """

    link: str
    point: tuple[float, float, float] | None = None
    force: tuple[float, float, float] | None = None
    magnitude: float = 25.0
    direction: str = "push"
    start: float = SETTLE
    hold: float = 3.0
    ramp: float = RAMP

    @property
    def end(self) -> float:
        """Time [s] the force is back to zero."""
        return self.start + 2.0 * self.ramp + self.hold


@dataclass(frozen=True)
class ResolvedEpisode:
    """An episode with everything drawn: ``point_link`` ``(3,)`` [m] on the surface of
    ``link`` (link frame), ``force_world`` ``(3,)`` [N] at full strength, ``normal_link``
    ``(3,)`` the outward surface normal there."""

    link: str
    point_link: FloatArray
    force_world: FloatArray
    normal_link: FloatArray
    start: float
    hold: float
    ramp: float

    @property
    def end(self) -> float:
        return self.start + 2.0 * self.ramp + self.hold

    def scale(self, t: float) -> float:
        """Fraction of full force at time ``t`` [s]: cosine ramps in and out."""
        if t <= self.start or t >= self.end:
            return 0.0
        if self.ramp > 0:
            if t < self.start + self.ramp:
                return 0.5 - 0.5 * math.cos(math.pi * (t - self.start) / self.ramp)
            if t > self.end - self.ramp:
                return 0.5 - 0.5 * math.cos(math.pi * (self.end - t) / self.ramp)
        return 1.0


@dataclass(frozen=True)
class Channel:
    """A sinusoid on one reference: ``offset + amplitude sin(2π (t − start)/period + phase)``.

    ``target``: one of ``MOTION_TARGETS`` (pelvis height [m], pelvis/torso roll, pitch, yaw
    [rad] about world axes) or a joint name (posture offset [rad]).
    """

    target: str
    amplitude: float
    period: float
    phase: float = 0.0
    offset: float = 0.0


@dataclass(frozen=True)
class Schedule:
    """A reference moved between ``offset − amplitude`` and ``offset + amplitude`` with zero
    velocity at every turn: one full cycle ``offset − amplitude cos(2π τ / T)`` at each of
    ``periods`` [s] in turn, the sequence repeated, starting with ``periods[first]``.

    ``target``: as ``Channel.target``. ``τ`` counts from the end of the motion's fade-in;
    before it the reference rests at ``offset − amplitude`` (so the fade-in brings it there
    from the stance). Peak speed of a cycle: ``amplitude · 2π / T``.
    """

    target: str
    amplitude: float
    periods: tuple[float, ...]
    offset: float = 0.0
    first: int = 0

    @property
    def pass_duration(self) -> float:
        """[s] One cycle at every period."""
        return float(sum(self.periods))

    def value(self, tau: float) -> tuple[float, float, float]:
        """The reference, its first and second derivative at ``τ`` [s] into the schedule."""
        if tau <= 0.0 or not self.periods:
            return self.offset - self.amplitude, 0.0, 0.0
        n = len(self.periods)
        order = [self.periods[(self.first + k) % n] for k in range(n)]
        within = math.fmod(tau, self.pass_duration)
        for period in order:
            if within < period:
                break
            within -= period
        w = 2.0 * math.pi / period
        c, s = math.cos(w * within), math.sin(w * within)
        a = self.amplitude
        return self.offset - a * c, a * w * s, a * w * w * c


@dataclass(frozen=True)
class Motion:
    """Reference motion: channels and schedules summed, faded in by a smoothstep over
    ``ramp`` [s] from ``start`` [s]; schedules begin when the fade-in ends."""

    channels: tuple[Channel, ...] = ()
    start: float = SETTLE
    ramp: float = 1.0
    schedules: tuple[Schedule, ...] = ()

    def targets(self, t: float, joint_index: dict[str, int]) -> Targets | None:
        """Controller references (values and two derivatives) at time ``t`` [s]."""
        if (not self.channels and not self.schedules) or t <= self.start:
            return None
        s = (t - self.start) / self.ramp if self.ramp > 0 else 1.0
        if s >= 1.0:
            env, d_env, dd_env = 1.0, 0.0, 0.0
        else:
            env = 3 * s * s - 2 * s ** 3
            d_env = (6 * s - 6 * s * s) / self.ramp
            dd_env = (6 - 12 * s) / self.ramp ** 2
        values: dict[str, list[float]] = {}
        posture = np.zeros((3, len(joint_index)))

        def add(target: str, f: float, df: float, ddf: float) -> None:
            triple = [env * f, d_env * f + env * df, dd_env * f + 2 * d_env * df + env * ddf]
            if target in joint_index:
                posture[:, joint_index[target]] += triple
            else:
                acc = values.setdefault(target, [0.0, 0.0, 0.0])
                for i in range(3):
                    acc[i] += triple[i]

        for ch in self.channels:
            w = 2.0 * math.pi / ch.period
            arg = w * (t - self.start) + ch.phase
            f = ch.offset + ch.amplitude * math.sin(arg)
            df = ch.amplitude * w * math.cos(arg)
            ddf = -ch.amplitude * w * w * math.sin(arg)
            add(ch.target, f, df, ddf)
        for sch in self.schedules:
            add(sch.target, *sch.value(t - self.start - self.ramp))

        def rpy(prefix: str, k: int) -> FloatArray:
            return np.array([values.get(f"{prefix}_{axis}", [0.0] * 3)[k]
                             for axis in ("roll", "pitch", "yaw")])

        z = values.get("pelvis_z", [0.0] * 3)
        return Targets(
            pelvis_z=z[0], d_pelvis_z=z[1], dd_pelvis_z=z[2],
            pelvis_rpy=rpy("pelvis", 0), d_pelvis_rpy=rpy("pelvis", 1),
            dd_pelvis_rpy=rpy("pelvis", 2),
            torso_rpy=rpy("torso", 0), d_torso_rpy=rpy("torso", 1),
            dd_torso_rpy=rpy("torso", 2),
            posture=posture[0], d_posture=posture[1], dd_posture=posture[2])


@dataclass(frozen=True)
class Sweep:
    """One pull per link in turn: ``links`` (empty = the robot's searched links)."""

    links: tuple[str, ...] = ()
    magnitude: float = 20.0
    direction: str = "pull"
    start: float = SETTLE
    hold: float = 2.0
    ramp: float = RAMP
    gap: float = 1.0


@dataclass(frozen=True)
class Scenario:
    """A simulated experiment. ``duration`` ``None``: until ``TAIL`` s after the last event."""

    name: str
    episodes: tuple[Episode, ...] = ()
    motion: Motion = field(default_factory=Motion)
    payload: Payload | None = None
    sweep: Sweep | None = None
    duration: float | None = None
    description: str = ""
    hanging: bool = False
    """The pelvis is welded in the air (``HANG_HEIGHT`` above the stance): no free base, no
    floor contact; a joint-space tracking controller replaces the balancing one."""
    calibration: str | None = None
    """``"standing"`` or ``"hanging"``: ``expand`` adds the joint calibration schedules
    (``calibration_schedules``) of the robot."""

    def expand(self, robot: RobotModel) -> Scenario:
        """The scenario with its sweep (if any) turned into episodes and its calibration (if
        any) into schedules for ``robot``."""
        if self.calibration is not None:
            schedules = calibration_schedules(robot, self.calibration)
            motion = replace(self.motion, schedules=self.motion.schedules + schedules)
            return replace(self, motion=motion, calibration=None).expand(robot)
        if self.sweep is None:
            return self
        sw = self.sweep
        links = sw.links or robot.search_links
        episodes = list(self.episodes)
        t = sw.start
        for link in links:
            episodes.append(Episode(link=link, magnitude=sw.magnitude, direction=sw.direction,
                                    start=t, hold=sw.hold, ramp=sw.ramp))
            t += 2 * sw.ramp + sw.hold + sw.gap
        return replace(self, episodes=tuple(episodes), sweep=None)

    def end_time(self) -> float:
        """The default duration [s]: the last episode's end plus ``TAIL``, at least 5 s;
        scenarios with a motion and no episodes run 20 s."""
        if self.duration is not None:
            return self.duration
        ends = [e.end for e in self.episodes]
        if not ends:
            return 20.0 if self.motion.channels or self.motion.schedules else 5.0
        return max(5.0, max(ends) + TAIL)


# --------------------------------------------------------------------------- calibration
CALIBRATIONS = ("standing", "hanging")
CALIBRATION_DURATION = 34.0
"""[s] Default length of the calibration scenarios: settle 1 s, fade-in 1 s, then four
passes of the standing waist schedule (8 s each)."""
LIMIT_MARGIN = 0.1
"""[rad] Least distance of a calibration schedule's extremes to the joint's limits."""
ARM_PERIODS = (4.0, 2.0, 1.0)
"""[s] Periods of the arm (and, hanging, of every joint's) calibration cycles."""
WAIST_PERIODS = (4.0, 2.5, 1.5)
"""[s] Periods of the standing waist cycles (torso references: slower, for balance)."""
STANDING_WAIST = (("torso_yaw", 0.3), ("torso_pitch", 0.15), ("torso_roll", 0.15))
"""Standing: the waist moves through the controller's torso orientation references
(amplitude [rad]); moving its joints as posture offsets would fight the torso task."""
CALIBRATION_AMPLITUDE: dict[str, float] = {
    "shoulder": 0.5, "elbow": 0.5, "wrist": 0.5, "waist_yaw": 0.5, "waist": 0.25,
    "hip_pitch": 0.5, "hip_roll": 0.3, "hip_yaw": 0.4, "knee": 0.5, "ankle_pitch": 0.35,
    "ankle_roll": 0.2}
"""[rad] Amplitude by joint-name part (first match in this order); other joints 0.3."""
CALIBRATION_CENTRE: dict[str, float] = {
    "left_shoulder_roll": 0.2, "right_shoulder_roll": -0.2, "left_hip_roll": 0.15,
    "right_hip_roll": -0.15, "knee": 0.3}
"""[rad] Centre of the swing relative to the stance, by joint-name part (arms and legs
away from the body, the knee more bent); others swing about the stance."""


def _by_name(table: dict[str, float], name: str, default: float) -> float:
    return next((v for part, v in table.items() if part in name), default)


def calibration_schedules(robot: RobotModel, kind: str) -> tuple[Schedule, ...]:
    """The joint calibration motion of ``robot`` (docs/simulate.md, "Calibration scenarios").

    ``standing``: every arm joint (``shoulder``, ``elbow``, ``wrist`` in its name) as a
    posture offset with ``ARM_PERIODS``, and the waist through ``STANDING_WAIST`` with
    ``WAIST_PERIODS``. ``hanging``: every joint with ``ARM_PERIODS``. Amplitudes and
    centres from ``CALIBRATION_AMPLITUDE`` / ``CALIBRATION_CENTRE``, then shrunk and
    shifted to stay ``LIMIT_MARGIN`` inside the joint limits about the nominal stance. The
    k-th joint starts its sequence at period ``k mod 3``, so that the joints are not all at
    the same speed at once.
    """
    if kind not in CALIBRATIONS:
        raise SimulationError(f"unknown calibration '{kind}'; calibrations: "
                              + ", ".join(CALIBRATIONS))
    lower, upper = robot.joint_limits()
    out: list[Schedule] = []
    for i, name in enumerate(robot.joint_names):
        arm = any(part in name for part in ("shoulder", "elbow", "wrist"))
        if kind == "standing" and not arm:
            continue
        stance = G1_STANCE.get(name, 0.0)
        amplitude = _by_name(CALIBRATION_AMPLITUDE, name, 0.3)
        room = 0.5 * (upper[i] - lower[i]) - LIMIT_MARGIN
        if not room > 0:
            continue
        amplitude = min(amplitude, room)
        centre = stance + _by_name(CALIBRATION_CENTRE, name, 0.0)
        centre = min(max(centre, lower[i] + LIMIT_MARGIN + amplitude),
                     upper[i] - LIMIT_MARGIN - amplitude)
        out.append(Schedule(name, amplitude, ARM_PERIODS, offset=centre - stance,
                            first=len(out) % len(ARM_PERIODS)))
    if kind == "standing":
        out.extend(Schedule(target, amplitude, WAIST_PERIODS, first=k % len(WAIST_PERIODS))
                   for k, (target, amplitude) in enumerate(STANDING_WAIST))
    return tuple(out)


# --------------------------------------------------------------------------- built-ins
def _dynamic_motion() -> Motion:
    period = 2.5
    return Motion(channels=(
        # Down and up by 15 cm: −7.5 cm + 7.5 cm cos(ωt), from the nominal height.
        Channel("pelvis_z", amplitude=0.075, period=period, phase=math.pi / 2, offset=-0.075),
        Channel("pelvis_yaw", amplitude=math.radians(25.0), period=period),
        Channel("torso_yaw", amplitude=math.radians(25.0), period=period),
    ), start=SETTLE, ramp=1.0)


def _backpack_motion() -> Motion:
    """The exciting whole-body motion of ``backpack`` (docs/simulate.md): a multi-sine
    (Fourier-series) excitation in the manner of Swevers et al. (1997). Each torso axis sums
    two sinusoids of incommensurate periods, the pelvis moves up and down for the mass and
    CoM, and the arms move on their own periods, so that the torso's linear and angular
    accelerations span every axis. Slow on purpose (torso periods ≥ 2.1 s): the kinematic
    accelerations of ``vskin identify`` come from a 0.1 s Savitzky–Golay derivative whose
    relative attenuation, about 2.5e-4 s² × ω², times the upper body's own inertia
    (≈ 1 kg·m²), is read as payload inertia, so faster torso motion biases it. Peak waist
    angles stay below 25° (limits ±30° in roll and pitch) and the CoM over the feet."""
    deg = math.radians
    return Motion(channels=(
        Channel("pelvis_z", amplitude=0.04, period=3.1, phase=math.pi / 2, offset=-0.04),
        Channel("pelvis_yaw", amplitude=deg(15.0), period=4.3),
        Channel("pelvis_roll", amplitude=deg(3.0), period=2.9),
        Channel("torso_yaw", amplitude=deg(30.0), period=4.1),
        Channel("torso_yaw", amplitude=deg(15.0), period=2.5, phase=0.7),
        Channel("torso_pitch", amplitude=deg(14.0), period=3.7),
        Channel("torso_pitch", amplitude=deg(7.0), period=2.1, phase=1.9),
        Channel("torso_roll", amplitude=deg(15.0), period=3.3, phase=1.0),
        Channel("torso_roll", amplitude=deg(7.0), period=2.3, phase=2.6),
        Channel("left_shoulder_pitch_joint", amplitude=0.5, period=1.7),
        Channel("right_shoulder_pitch_joint", amplitude=0.5, period=2.1, phase=2.0),
        Channel("left_elbow_joint", amplitude=0.3, period=1.3),
        Channel("right_elbow_joint", amplitude=0.3, period=1.1, phase=1.0),
    ), start=SETTLE, ramp=1.0)


def _builtin(name: str) -> Scenario:
    if name == "stand":
        return Scenario("stand", duration=5.0, description="quiet standing")
    if name == "push":
        return Scenario("push", episodes=(Episode("torso_link"),),
                        description="one push on the torso (override with --link ...)")
    if name == "sweep-links":
        return Scenario("sweep-links", sweep=Sweep(),
                        description="one pull per searched link in turn (paper Fig. 4)")
    if name == "thigh-directions":
        directions = [(0, 1, 0), (1, 0, 0), (-1, 0, 0), (0, 1, 1), (1, 1, 0), (-1, 1, 0),
                      (0, 1, -1), (1, 0, 1)]
        episodes = []
        t = SETTLE
        for d in directions:
            unit = np.asarray(d, dtype=float) / np.linalg.norm(d)
            episodes.append(Episode("left_hip_yaw_link", force=tuple(20.0 * unit),
                                    direction="pull", start=t, hold=2.0))
            t += 2 * RAMP + 2.0 + 1.0
        return Scenario("thigh-directions", episodes=tuple(episodes),
                        description="20 N pulls in eight directions on the left thigh "
                                    "(paper Fig. 5)")
    if name == "dynamic":
        forces = (
            Episode("torso_link", magnitude=25.0, direction="push", start=2.0, hold=2.0),
            Episode("right_hip_yaw_link", magnitude=25.0, direction="pull", start=6.0,
                    hold=2.0),
            Episode("left_knee_link", magnitude=25.0, direction="push", start=10.0, hold=2.0),
            Episode("left_elbow_link", magnitude=15.0, direction="pull", start=14.0,
                    hold=2.0),
        )
        return Scenario("dynamic", episodes=forces, motion=_dynamic_motion(),
                        duration=19.0,
                        description="squats of 15 cm and ±25° yaw (2.5 s period) with four "
                                    "forces (paper Figs. 6-7)")
    if name == "backpack":
        return Scenario("backpack", motion=_backpack_motion(), payload=BACKPACK_DEFAULT,
                        duration=40.0,
                        description="3 kg payload on the torso during an exciting motion")
    if name == "two-hands":
        hands = (
            Episode("left_elbow_link", magnitude=20.0, direction="push", start=1.0, hold=3.0),
            Episode("right_elbow_link", magnitude=20.0, direction="push", start=1.8, hold=3.0),
            Episode("torso_link", magnitude=25.0, direction="push", start=7.5, hold=3.0),
            Episode("right_elbow_link", magnitude=15.0, direction="pull", start=8.3, hold=2.0),
        )
        return Scenario("two-hands", episodes=hands, duration=14.0,
                        description="two forces at once: both forearms pushed (20 N, "
                                    "overlapping), then the torso pushed (25 N) while the "
                                    "right forearm is pulled (15 N)")
    if name == "calibrate":
        return Scenario("calibrate", calibration="standing", duration=CALIBRATION_DURATION,
                        description="standing, no force: every arm and waist joint through "
                                    "both directions at three speeds (joint calibration)")
    if name == "calibrate-hanging":
        return Scenario("calibrate-hanging", calibration="hanging", hanging=True,
                        duration=CALIBRATION_DURATION,
                        description="pelvis welded in the air, no force: every joint, legs "
                                    "included, through both directions at three speeds")
    raise SimulationError(f"unknown scenario '{name}'; scenarios: " + ", ".join(BUILTINS)
                          + ", or a path to a .toml file")


BUILTINS: tuple[str, ...] = ("stand", "push", "sweep-links", "thigh-directions", "dynamic",
                             "backpack", "two-hands", "calibrate",
                             "calibrate-hanging")


def builtin_scenario(name: str) -> Scenario:
    """A built-in scenario by name (``BUILTINS``)."""
    return _builtin(name)


# --------------------------------------------------------------------------- TOML
def _type_error(where: str, expected: str, value: Any) -> SimulationError:
    return SimulationError(f"{where} must be {expected}, got {value!r}")


def _number(table: dict[str, Any], key: str, where: str, default: float | None = None,
            positive: bool = False, nonnegative: bool = False) -> float:
    if key not in table:
        if default is None:
            raise SimulationError(f"{where}: missing field '{key}'")
        return default
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _type_error(f"{where}.{key}", "a number", value)
    if not math.isfinite(value):
        raise _type_error(f"{where}.{key}", "a finite number", value)
    if positive and value <= 0:
        raise _type_error(f"{where}.{key}", "> 0", value)
    if nonnegative and value < 0:
        raise _type_error(f"{where}.{key}", "≥ 0", value)
    return float(value)


def _vector(table: dict[str, Any], key: str, where: str, n: int = 3) -> tuple[float, ...]:
    value = table[key]
    if (not isinstance(value, list) or len(value) != n
            or not all(isinstance(v, int | float) and not isinstance(v, bool)
                       and math.isfinite(v) for v in value)):
        raise _type_error(f"{where}.{key}", f"a list of {n} finite numbers", value)
    return tuple(float(v) for v in value)


def _string(table: dict[str, Any], key: str, where: str, default: str | None = None) -> str:
    if key not in table:
        if default is None:
            raise SimulationError(f"{where}: missing field '{key}'")
        return default
    value = table[key]
    if not isinstance(value, str):
        raise _type_error(f"{where}.{key}", "a string", value)
    return value


def _check_keys(table: dict[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise SimulationError(f"{where}: " + unknown_message("field", unknown[0],
                                                             f"'{unknown[0]}'", sorted(allowed)))


def _table_array(table: dict[str, Any], key: str, where: str, allowed: set[str]
                 ) -> list[tuple[str, dict[str, Any]]]:
    """The tables of the optional array ``table[key]`` (``[[where.key]]``), each with its
    place ``where.key[i]`` for messages, its keys checked against ``allowed``."""
    raw = table.get(key, [])
    if not isinstance(raw, list):
        raise _type_error(f"{where}.{key}", "an array of tables", raw)
    out = []
    for i, item in enumerate(raw):
        place = f"{where}.{key}[{i}]"
        if not isinstance(item, dict):
            raise _type_error(place, "a table", item)
        _check_keys(item, allowed, place)
        out.append((place, item))
    return out


def _direction(value: str, where: str) -> str:
    if value not in DIRECTIONS:
        raise SimulationError(f"{where}.direction: unknown direction '{value}'; directions: "
                              + ", ".join(DIRECTIONS))
    return value


def _episode(table: Any, where: str) -> Episode:
    if not isinstance(table, dict):
        raise _type_error(where, "a table", table)
    _check_keys(table, {"link", "point", "force", "magnitude", "direction", "start", "hold",
                        "ramp"}, where)
    point: tuple[float, float, float] | None = None
    if "point" in table and table["point"] != "random":
        point = _vector(table, "point", where)  # type: ignore[assignment]
    force = _vector(table, "force", where) if "force" in table else None
    return Episode(
        link=_string(table, "link", where),
        point=point,
        force=force,  # type: ignore[arg-type]
        magnitude=_number(table, "magnitude", where, 25.0, positive=True),
        direction=_direction(_string(table, "direction", where, "push"), where),
        start=_number(table, "start", where, SETTLE, nonnegative=True),
        hold=_number(table, "hold", where, 3.0, nonnegative=True),
        ramp=_number(table, "ramp", where, RAMP, nonnegative=True),
    )


def scenario_from_dict(data: dict[str, Any], name: str) -> Scenario:
    """Parse the TOML content of a scenario (schema: docs/simulate.md)."""
    _check_keys(data, {"name", "description", "duration", "episodes", "motion", "payload",
                       "sweep", "hanging", "calibration"}, name)
    episodes_raw = data.get("episodes", [])
    if not isinstance(episodes_raw, list):
        raise _type_error(f"{name}.episodes", "an array of tables ([[episodes]])", episodes_raw)
    episodes = tuple(_episode(e, f"episodes[{i}]") for i, e in enumerate(episodes_raw))
    motion = Motion()
    if "motion" in data:
        m = data["motion"]
        if not isinstance(m, dict):
            raise _type_error("motion", "a table", m)
        _check_keys(m, {"start", "ramp", "channels", "schedules"}, "motion")
        channels = []
        for where, ch in _table_array(m, "channels", "motion",
                                      {"target", "amplitude", "period", "phase", "offset"}):
            channels.append(Channel(
                target=_string(ch, "target", where),
                amplitude=_number(ch, "amplitude", where),
                period=_number(ch, "period", where, positive=True),
                phase=_number(ch, "phase", where, 0.0),
                offset=_number(ch, "offset", where, 0.0)))
        schedules = []
        for where, sch in _table_array(m, "schedules", "motion",
                                       {"target", "amplitude", "periods", "offset", "first"}):
            periods = sch.get("periods")
            if (not isinstance(periods, list) or not periods
                    or not all(isinstance(p, int | float) and not isinstance(p, bool)
                               and math.isfinite(p) and p > 0 for p in periods)):
                raise _type_error(f"{where}.periods", "a non-empty list of periods > 0 [s]",
                                  periods)
            first = sch.get("first", 0)
            if isinstance(first, bool) or not isinstance(first, int) or first < 0:
                raise _type_error(f"{where}.first", "an integer ≥ 0", first)
            schedules.append(Schedule(
                target=_string(sch, "target", where),
                amplitude=_number(sch, "amplitude", where, nonnegative=True),
                periods=tuple(float(p) for p in periods),
                offset=_number(sch, "offset", where, 0.0), first=first))
        motion = Motion(tuple(channels), start=_number(m, "start", "motion", SETTLE,
                                                       nonnegative=True),
                        ramp=_number(m, "ramp", "motion", 1.0, nonnegative=True),
                        schedules=tuple(schedules))
    payload = None
    if "payload" in data:
        payload = payload_from_dict(data["payload"], "payload")
    sweep = None
    if "sweep" in data:
        sw = data["sweep"]
        if not isinstance(sw, dict):
            raise _type_error("sweep", "a table", sw)
        _check_keys(sw, {"links", "magnitude", "direction", "start", "hold", "ramp", "gap"},
                    "sweep")
        links = sw.get("links", [])
        if not isinstance(links, list) or not all(isinstance(x, str) for x in links):
            raise _type_error("sweep.links", "a list of link names", links)
        sweep = Sweep(tuple(links), _number(sw, "magnitude", "sweep", 20.0, positive=True),
                      _direction(_string(sw, "direction", "sweep", "pull"), "sweep"),
                      _number(sw, "start", "sweep", SETTLE, nonnegative=True),
                      _number(sw, "hold", "sweep", 2.0, nonnegative=True),
                      _number(sw, "ramp", "sweep", RAMP, nonnegative=True),
                      _number(sw, "gap", "sweep", 1.0, nonnegative=True))
    duration = _number(data, "duration", name, positive=True) if "duration" in data else None
    hanging = data.get("hanging", False)
    if not isinstance(hanging, bool):
        raise _type_error(f"{name}.hanging", "true or false", hanging)
    calibration = data.get("calibration")
    if calibration is not None and calibration not in CALIBRATIONS:
        raise _type_error(f"{name}.calibration", "one of " + ", ".join(CALIBRATIONS),
                          calibration)
    return Scenario(name=_string(data, "name", name, name), episodes=episodes, motion=motion,
                    payload=payload, sweep=sweep, duration=duration,
                    description=_string(data, "description", name, ""), hanging=hanging,
                    calibration=calibration)


def payload_from_dict(table: Any, where: str) -> Payload:
    """A payload table: ``link``, ``mass``, ``com``, and ``inertia`` (6) or ``size`` (3)."""
    if not isinstance(table, dict):
        raise _type_error(where, "a table", table)
    _check_keys(table, {"link", "mass", "com", "inertia", "size"}, where)
    d = BACKPACK_DEFAULT
    mass = _number(table, "mass", where, d.mass, positive=True)
    com = _vector(table, "com", where) if "com" in table else d.com
    if "inertia" in table:
        inertia = _vector(table, "inertia", where, 6)
    elif "size" in table:
        inertia = box_inertia(mass, _vector(table, "size", where))  # type: ignore[arg-type]
    else:
        inertia = tuple(np.asarray(d.inertia) * mass / d.mass)
    return Payload(_string(table, "link", where, d.link), mass,
                   com, inertia)  # type: ignore[arg-type]


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name, or a user's TOML file by path."""
    text = str(name_or_path)
    if text in BUILTINS:
        return builtin_scenario(text)
    path = Path(text)
    if path.suffix != ".toml" and not path.exists():
        return builtin_scenario(text)  # raises, listing the scenarios
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError as err:
        raise SimulationError(f"scenario file {path} does not exist") from err
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise SimulationError(f"scenario file {path} is not valid TOML: {err}") from err
    return scenario_from_dict(data, path.stem)


def validate(scenario: Scenario, robot: RobotModel) -> None:
    """Links, motion targets and payload link must exist in ``robot``; error names the field."""
    names = [link.name for link in robot.links]
    for i, e in enumerate(scenario.episodes):
        try:
            robot.link(e.link)
        except ModelError as err:
            raise SimulationError(f"episodes[{i}].link: {err}") from err
        if e.force is not None and not np.any(e.force):
            raise SimulationError(f"episodes[{i}].force must not be zero")
    if scenario.sweep is not None:
        for link in scenario.sweep.links:
            try:
                robot.link(link)
            except ModelError as err:
                raise SimulationError(f"sweep.links: {err}") from err
    targets = [(f"motion.channels[{i}]", ch.target)
               for i, ch in enumerate(scenario.motion.channels)]
    targets += [(f"motion.schedules[{i}]", sch.target)
                for i, sch in enumerate(scenario.motion.schedules)]
    for where, target in targets:
        if target not in MOTION_TARGETS and target not in robot.joint_names:
            raise SimulationError(
                f"{where}.target: unknown target '{target}'; targets: "
                + ", ".join(MOTION_TARGETS) + ", or a joint name of " + robot.name)
        if scenario.hanging and target in MOTION_TARGETS:
            raise SimulationError(
                f"{where}.target: '{target}' moves the balancing controller's references; "
                "a hanging scenario's targets are joint names of " + robot.name)
    if scenario.payload is not None and scenario.payload.link not in names:
        raise SimulationError(f"payload.link: link '{scenario.payload.link}' does not exist "
                              f"in {robot.name}; links: " + ", ".join(names))


# --------------------------------------------------------------------------- resolving
def _surface(robot: RobotModel, link: str) -> tuple[FloatArray, FloatArray]:
    """Vertices ``(V, 3)`` and outward vertex normals ``(V, 3)`` of a link, link frame."""
    try:
        geometry = robot.geometry[link]
    except KeyError as err:
        raise SimulationError(f"link '{link}' has no surface geometry in {robot.name}; "
                              "searched links: " + ", ".join(robot.search_links)) from err
    vertices = np.asarray(geometry.vertices, dtype=float)
    faces = np.asarray(geometry.faces, dtype=np.int64)
    normals = np.zeros_like(vertices)
    if len(faces):
        a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
        face_normals = np.cross(b - a, c - a)
        for k in range(3):
            np.add.at(normals, faces[:, k], face_normals)
    centre = np.asarray(geometry.ellipsoid.center, dtype=float)
    radial = vertices - centre
    # Orient every normal outward (away from the link's centre); radial where degenerate.
    flip = np.sum(normals * radial, axis=1) < 0
    normals[flip] *= -1
    norm = np.linalg.norm(normals, axis=1)
    bad = norm < 1e-12
    normals[bad] = radial[bad]
    norm = np.linalg.norm(normals, axis=1)
    normals /= np.where(norm < 1e-12, 1.0, norm)[:, None]
    return vertices, normals


def _ray_hits_ellipsoid(origin: FloatArray, direction: FloatArray, centre: FloatArray,
                        R_world_ellipsoid: FloatArray, semi_axes: FloatArray,
                        reach: float = OCCLUSION_REACH) -> BoolArray:
    """Whether unit rays ``direction`` ``(N, 3)`` from ``origin`` ``(N, 3)`` start inside the
    ellipsoid or enter it within ``reach`` [m]."""
    o = ((origin - centre) @ R_world_ellipsoid) / semi_axes
    d = (direction @ R_world_ellipsoid) / semi_axes
    a = np.sum(d * d, axis=1)
    b = 2 * np.sum(o * d, axis=1)
    c = np.sum(o * o, axis=1) - 1.0
    disc = b * b - 4 * a * c
    inside = c < 0
    root = np.sqrt(np.clip(disc, 0, None))
    t_far = (-b + root) / (2 * a)
    t_near = (-b - root) / (2 * a)
    hit: BoolArray = inside | ((disc >= 0) & (t_far > 0) & (t_near < reach))
    return hit


def _reachable(robot: RobotModel, link: str, q: FloatArray, vertices: FloatArray,
               normals: FloatArray) -> BoolArray:
    """Mask of surface points a hand could reach at configuration ``q``: not inside another
    link's ellipsoid, not occluded along the outward normal by another link (within 0.5 m,
    checked on ellipsoids slightly shrunk), not facing down and at least 5 cm above the
    floor."""
    import pinocchio as pin

    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, q)
    T = data.oMf[robot.link(link).frame_id]
    p_world = vertices @ T.rotation.T + T.translation
    n_world = normals @ T.rotation.T
    ok: BoolArray = (n_world[:, 2] > -0.5) & (p_world[:, 2] > 0.05)
    for other in robot.search_links:
        if other == link or other not in robot.geometry:
            continue
        ell = robot.geometry[other].ellipsoid
        To = data.oMf[robot.link(other).frame_id]
        centre = To.rotation @ np.asarray(ell.center) + To.translation
        R = To.rotation @ np.asarray(ell.rotation)
        semi = 0.9 * np.asarray(ell.semi_axes)
        hit = _ray_hits_ellipsoid(p_world + 0.005 * n_world, n_world, centre, R, semi)
        ok &= ~hit
    geometry = robot.geometry[link]
    clear = _NORMAL_CLEAR.get(geometry)
    if clear is None or len(clear) != len(vertices):  # per link, in its frame: computed once
        clear = _clear_of_own_surface(robot, link, vertices, normals, sign=1.0)
        _NORMAL_CLEAR[geometry] = clear
    return ok & clear


_NORMAL_CLEAR: weakref.WeakKeyDictionary[Any, BoolArray] = weakref.WeakKeyDictionary()
"""Per link geometry: which vertices are clear of the link's own surface along their normal."""


def _clear_of_own_surface(robot: RobotModel, link: str, points: FloatArray,
                          directions: FloatArray, sign: float) -> BoolArray:
    """Mask of surface ``points`` (link frame) from which the ray along ``sign · directions``
    leaves the link's own mesh without crossing it again: not an inner face of a fused
    link (G1's torso inside its head or logo), not the far wall of a concavity. A hand
    coming along that ray could touch the point; the estimator's push/pull crossing then
    is the point itself."""
    if not len(points):
        return np.zeros(0, dtype=bool)
    unit = sign * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    crossings = robot.geometry[link].intersect_lines(points + SELF_CLEARANCE * unit, unit)
    with np.errstate(invalid="ignore"):
        return np.asarray(~np.any(crossings > 0.0, axis=1))


def _cone_sample(axis: FloatArray, half_angle: float, rng: np.random.Generator) -> FloatArray:
    """A unit vector uniformly distributed on the cap of half-angle ``half_angle`` about ``axis``."""
    cos_t = 1.0 - rng.uniform() * (1.0 - math.cos(half_angle))
    sin_t = math.sqrt(max(0.0, 1.0 - cos_t * cos_t))
    phi = rng.uniform(0.0, 2.0 * math.pi)
    axis = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    w = np.cross(axis, u)
    return cos_t * axis + sin_t * (math.cos(phi) * u + math.sin(phi) * w)


def resolve_episode(robot: RobotModel, episode: Episode, q: FloatArray,
                    rng: np.random.Generator) -> ResolvedEpisode:
    """Draw the point and direction of ``episode`` for ``robot`` in configuration ``q``.

    The point: ``episode.point`` projected on the surface (its nearest mesh vertex), or a
    random reachable vertex (``_reachable``: also clear of the link's own surface along its
    normal). The force: ``episode.force`` (world) as given, else ``magnitude`` along a
    direction drawn within 45° of the inward normal (push), the outward normal (pull) or
    anywhere (random), the normal taken at the initial pose; push and pull directions are
    redrawn (up to ``DIRECTION_DRAWS``) until the hand's side of the line is clear of the
    link's own surface.
    """
    import pinocchio as pin

    vertices, normals = _surface(robot, episode.link)
    if episode.point is not None:
        target = np.asarray(episode.point, dtype=float)
        k = int(np.argmin(np.sum((vertices - target) ** 2, axis=1)))
    else:
        mask = _reachable(robot, episode.link, q, vertices, normals)
        candidates = np.flatnonzero(mask)
        if len(candidates) == 0:
            raise SimulationError(f"link '{episode.link}' has no surface point a hand could "
                                  "reach in the stance; give episodes.point")
        k = int(rng.choice(candidates))
    point, normal = vertices[k], normals[k]
    if episode.force is not None:
        force = np.asarray(episode.force, dtype=float)
    else:
        data = robot.model.createData()
        pin.framesForwardKinematics(robot.model, data, q)
        R_world_link = data.oMf[robot.link(episode.link).frame_id].rotation
        n_world = R_world_link @ normal
        for _ in range(DIRECTION_DRAWS):
            if episode.direction == "push":
                unit = _cone_sample(-n_world, CONE_HALF_ANGLE, rng)
            elif episode.direction == "pull":
                unit = _cone_sample(n_world, CONE_HALF_ANGLE, rng)
            else:
                unit = rng.standard_normal(3)
                unit /= np.linalg.norm(unit)
                break
            # the hand comes along the line (push: from behind the point; pull: it leaves
            # ahead of it): that side of the line must be clear of the link's own surface
            sign = -1.0 if episode.direction == "push" else 1.0
            if _clear_of_own_surface(robot, episode.link, point[None],
                                     (R_world_link.T @ unit)[None], sign)[0]:
                break
        force = episode.magnitude * unit
    return ResolvedEpisode(episode.link, point.copy(), force, normal.copy(), episode.start,
                           episode.hold, episode.ramp)
