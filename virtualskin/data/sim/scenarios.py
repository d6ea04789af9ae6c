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

from virtualskin.data.sim.controller import G1_STANCE, Targets, stance_configuration
from virtualskin.data.sim.world import BACKPACK_DEFAULT, SUPPORT_RAMP, PayloadPresence
from virtualskin.errors import ModelError, SimulationError
from virtualskin.models.conventions import FloatArray
from virtualskin.models.inertia import Payload, box_inertia, inertia_matrix, inertia_vector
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


def _smoothstep(s: float, ramp: float, sign: float = 1.0) -> tuple[float, float, float]:
    """``3s² − 2s³`` clipped to [0, 1] and its two derivatives in time, for
    ``s = ±(t − t₀) / ramp`` (``sign`` the ±)."""
    if s >= 1.0:
        return 1.0, 0.0, 0.0
    if s <= 0.0:
        return 0.0, 0.0, 0.0
    return 3 * s * s - 2 * s ** 3, sign * (6 * s - 6 * s * s) / ramp, (6 - 12 * s) / ramp ** 2


@dataclass(frozen=True)
class Motion:
    """Reference motion: channels and schedules summed, faded in by a smoothstep over
    ``ramp`` [s] from ``start`` [s]; schedules begin when the fade-in ends.

    ``windows``: spans ``(start, stop)`` [s] in which the motion plays, each faded in over
    ``ramp`` from its start and out over ``ramp`` to its stop, the channels and schedules
    starting afresh in each (the same excitation in every window); between them the
    references rest at the stance. ``()``: one window from ``start`` on, never faded out.
    """

    channels: tuple[Channel, ...] = ()
    start: float = SETTLE
    ramp: float = 1.0
    schedules: tuple[Schedule, ...] = ()
    windows: tuple[tuple[float, float], ...] = ()

    def spans(self) -> tuple[tuple[float, float], ...]:
        """The windows ``(start, stop)`` [s]: ``windows``, or ``((start, inf),)``."""
        return self.windows or ((self.start, math.inf),)

    def _envelope(self, t: float) -> tuple[float, float, float, float] | None:
        """The window holding ``t``: its start [s] and the fade envelope's value and two
        time derivatives at ``t``; ``None`` outside every window."""
        for start, stop in self.spans():
            if start < t < stop:
                break
        else:
            return None
        if self.ramp <= 0:
            return start, 1.0, 0.0, 0.0
        a, da, dda = _smoothstep((t - start) / self.ramp, self.ramp)
        if math.isinf(stop):
            return start, a, da, dda
        b, db, ddb = _smoothstep((stop - t) / self.ramp, self.ramp, -1.0)
        return start, a * b, da * b + a * db, dda * b + 2 * da * db + a * ddb

    def targets(self, t: float, joint_index: dict[str, int]) -> Targets | None:
        """Controller references (values and two derivatives) at time ``t`` [s]."""
        if not self.channels and not self.schedules:
            return None
        window = self._envelope(t)
        if window is None:
            return None
        origin, env, d_env, dd_env = window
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
            arg = w * (t - origin) + ch.phase
            f = ch.offset + ch.amplitude * math.sin(arg)
            df = ch.amplitude * w * math.cos(arg)
            ddf = -ch.amplitude * w * w * math.sin(arg)
            add(ch.target, f, df, ddf)
        for sch in self.schedules:
            add(sch.target, *sch.value(t - origin - self.ramp))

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
    presence: PayloadPresence | None = None
    """When the payload is carried and by which links (``None``: fixed to its link for the
    whole run)."""
    payload_frame: str = "link"
    """``"link"``: the payload's CoM and inertia are in its link's frame; ``"between"``:
    about the midpoint of its links' origins (``presence.links``) in the stance, world
    axes, which ``expand`` turns into the first link's frame."""

    def expand(self, robot: RobotModel) -> Scenario:
        """The scenario with its sweep (if any) turned into episodes, its calibration (if
        any) into schedules for ``robot``, and a payload given ``"between"`` its links
        expressed in the first link's frame."""
        if self.payload_frame == "between" and self.payload is not None:
            payload = between_links(robot, self.payload, self.presence)
            return replace(self, payload=payload, payload_frame="link").expand(robot)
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
        moving = bool(self.motion.channels or self.motion.schedules)
        ends += [stop for _, stop in self.motion.windows if moving and math.isfinite(stop)]
        if self.presence is not None:
            ends += [x + 0.5 * self.presence.ramp
                     for x in (self.presence.attach, self.presence.detach) if x is not None]
        if not ends:
            return 20.0 if moving else 5.0
        return max(5.0, max(ends) + TAIL)


def between_links(robot: RobotModel, payload: Payload,
                  presence: PayloadPresence | None) -> Payload:
    """``payload`` with its CoM and inertia, given about the midpoint of its links' origins
    in the stance (``stance_configuration``) in world axes, expressed in the first link's
    frame."""
    import pinocchio as pin

    links = presence.weld_links(payload) if presence is not None else (payload.link,)
    for link in links:
        try:
            robot.link(link)
        except ModelError as err:
            raise SimulationError(f"payload.links: {err}") from err
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, stance_configuration(robot))
    placements = [data.oMf[robot.link(link).frame_id] for link in links]
    middle = np.mean([T.translation for T in placements], axis=0)
    R_world_link = placements[0].rotation
    com = R_world_link.T @ (middle + np.asarray(payload.com) - placements[0].translation)
    inertia = inertia_vector(R_world_link.T @ inertia_matrix(np.asarray(payload.inertia))
                             @ R_world_link)
    return Payload(links[0], payload.mass, (float(com[0]), float(com[1]), float(com[2])),
                   tuple(float(x) for x in inertia))  # type: ignore[arg-type]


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


CYCLE_WINDOWS = ((2.0, 14.0), (17.0, 29.0), (32.0, 44.0))
"""[s] The excitation windows of ``tool`` and ``box-in-hands``: stand 2 s, excite 12 s, stand
3 s (attach), excite, stand 3 s (detach), excite, stand 1 s."""
CYCLE_ATTACH = 15.5
"""[s] Attach midpoint of ``tool``/``box-in-hands``: the middle of the first stand."""
CYCLE_DETACH = 30.5
"""[s] Detach midpoint: the middle of the second stand."""
CYCLE_DURATION = 45.0
PICKUP_WINDOWS = ((2.0, 27.0), (30.0, 55.0), (58.0, 83.0))
"""[s] The excitation windows of ``pickup``: the same timeline with 25 s windows, so that the
payload inertia about the CoM is determined to the issue's 15 % (docs/identify.md, "Payloads
that come and go")."""
PICKUP_ATTACH = 28.5
"""[s] Attach midpoint of ``pickup``: the middle of the first stand."""
PICKUP_DETACH = 56.5
"""[s] Detach midpoint of ``pickup``: the middle of the second stand."""
PICKUP_DURATION = 84.0
TOOL = Payload("left_wrist_yaw_link", 1.5, (0.08, 0.0, 0.0),
               box_inertia(1.5, (0.20, 0.07, 0.07)))
"""The ``tool`` scenario's payload: 1.5 kg, a 20 × 7 × 7 cm box (a drill-sized tool) whose
CoM lies 8 cm along the wrist link's x axis (out of the hand)."""
HELD_BOX = Payload("left_wrist_yaw_link", 2.0, (0.0, 0.0, 0.0),
                   box_inertia(2.0, (0.25, 0.45, 0.20)))
"""The ``box-in-hands`` payload as given ``"between"`` the wrists: 2 kg, a 25 (x) × 45 (y,
between the hands) × 20 (z) cm box, CoM midway between the wrist links in the stance."""
HELD_LINKS = ("left_wrist_yaw_link", "right_wrist_yaw_link")


def _left_arm_motion() -> Motion:
    """The ``tool`` excitation: every left-arm joint a sum of sinusoids of incommensurate
    periods (1.3–3.7 s) about the stance, within the joint limits (shoulder roll kept away
    from the body), so that the wrist's orientation and acceleration span every axis; the
    same in each of ``CYCLE_WINDOWS``."""
    return Motion(channels=(
        Channel("left_shoulder_pitch_joint", amplitude=0.45, period=3.7),
        Channel("left_shoulder_pitch_joint", amplitude=0.2, period=1.9, phase=1.1),
        Channel("left_shoulder_roll_joint", amplitude=0.25, period=3.1, phase=0.4,
                offset=0.2),
        Channel("left_shoulder_yaw_joint", amplitude=0.5, period=2.9, phase=2.0),
        Channel("left_elbow_joint", amplitude=0.45, period=2.3, phase=0.8),
        Channel("left_wrist_roll_joint", amplitude=0.7, period=2.1, phase=2.5),
        Channel("left_wrist_pitch_joint", amplitude=0.6, period=1.7, phase=0.3),
        Channel("left_wrist_yaw_joint", amplitude=0.6, period=1.3, phase=1.6),
    ), ramp=1.0, windows=CYCLE_WINDOWS)


def _held_motion() -> Motion:
    """The ``box-in-hands`` excitation: ``backpack``'s pelvis and torso channels only. The
    arms hold their stance, because moving them (even symmetrically: G1's shoulder axes are
    not collinear) changes the hands' relative pose, which the box's two welds resist."""
    backpack = _backpack_motion()
    return Motion(channels=tuple(ch for ch in backpack.channels
                                 if ch.target in MOTION_TARGETS),
                  ramp=1.0, windows=CYCLE_WINDOWS)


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
    if name == "pickup":
        return Scenario("pickup", motion=replace(_backpack_motion(), windows=PICKUP_WINDOWS),
                        payload=BACKPACK_DEFAULT,
                        presence=PayloadPresence(PICKUP_ATTACH, PICKUP_DETACH),
                        duration=PICKUP_DURATION,
                        description="backpack's excitation three times; the 3 kg backpack "
                                    "is put on the torso before the second, taken off "
                                    "before the third")
    if name == "tool":
        return Scenario("tool", motion=_left_arm_motion(), payload=TOOL,
                        presence=PayloadPresence(CYCLE_ATTACH, CYCLE_DETACH),
                        duration=CYCLE_DURATION,
                        description="left-arm excitation three times; a 1.5 kg tool is in "
                                    "the left hand during the second")
    if name == "box-in-hands":
        return Scenario("box-in-hands", motion=_held_motion(), payload=HELD_BOX,
                        presence=PayloadPresence(CYCLE_ATTACH, CYCLE_DETACH,
                                                 links=HELD_LINKS),
                        payload_frame="between", duration=CYCLE_DURATION,
                        description="torso excitation three times; a 2 kg box welded to "
                                    "both wrists during the second")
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
                             "backpack", "pickup", "tool", "box-in-hands", "two-hands",
                             "calibrate", "calibrate-hanging")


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
        _check_keys(m, {"start", "ramp", "channels", "schedules", "windows"}, "motion")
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
                        schedules=tuple(schedules), windows=_windows(m.get("windows", [])))
    payload = presence = None
    if "payload" in data:
        payload = payload_from_dict(data["payload"], "payload")
        presence = presence_from_dict(data["payload"], "payload")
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
                    calibration=calibration, presence=presence,
                    payload_frame="between" if presence is not None and presence.links
                    else "link")


def _windows(raw: Any) -> tuple[tuple[float, float], ...]:
    """``motion.windows``: ``[[start, stop], ...]`` [s], increasing, not overlapping."""
    expected = "a list of [start, stop] pairs [s], 0 ≤ start < stop, in increasing order"
    if not isinstance(raw, list):
        raise _type_error("motion.windows", expected, raw)
    out: list[tuple[float, float]] = []
    for i, pair in enumerate(raw):
        if (not isinstance(pair, list) or len(pair) != 2
                or not all(isinstance(x, int | float) and not isinstance(x, bool)
                           and math.isfinite(x) for x in pair)
                or not 0 <= pair[0] < pair[1] or (out and pair[0] < out[-1][1])):
            raise _type_error(f"motion.windows[{i}]", expected, pair)
        out.append((float(pair[0]), float(pair[1])))
    return tuple(out)


PAYLOAD_KEYS = {"link", "mass", "com", "inertia", "size", "attach", "detach", "ramp", "links"}


def presence_from_dict(table: dict[str, Any], where: str) -> PayloadPresence | None:
    """The payload table's ``attach``, ``detach`` [s] (ramp midpoints), ``ramp`` [s] and
    ``links`` (a payload held by several links); ``None`` when it has none of them (the
    payload is fixed to its link for the whole run)."""
    if not {"attach", "detach", "ramp", "links"} & set(table):
        return None
    ramp = _number(table, "ramp", where, SUPPORT_RAMP, positive=True)
    attach = _number(table, "attach", where, nonnegative=True) if "attach" in table else None
    detach = _number(table, "detach", where, nonnegative=True) if "detach" in table else None
    links = table.get("links", [])
    if (not isinstance(links, list) or len(links) == 1
            or not all(isinstance(x, str) for x in links) or len(set(links)) != len(links)):
        raise _type_error(f"{where}.links", "a list of two or more different link names",
                          links)
    if links and "link" in table and table["link"] != links[0]:
        raise SimulationError(f"{where}.link must be the first of {where}.links "
                              f"({links[0]!r}), got {table['link']!r}")
    return PayloadPresence(attach, detach, ramp, tuple(links))


def payload_from_dict(table: Any, where: str) -> Payload:
    """A payload table: ``link``, ``mass``, ``com``, and ``inertia`` (6) or ``size`` (3)
    (``presence_from_dict`` reads its ``attach``, ``detach``, ``ramp`` and ``links``; with
    ``links``, ``com`` and ``inertia`` are about the links' midpoint, world axes, and
    ``com`` defaults to 0)."""
    if not isinstance(table, dict):
        raise _type_error(where, "a table", table)
    _check_keys(table, PAYLOAD_KEYS, where)
    d = BACKPACK_DEFAULT
    links = table.get("links")
    held = isinstance(links, list) and len(links) > 1 and isinstance(links[0], str)
    mass = _number(table, "mass", where, d.mass, positive=True)
    com = (_vector(table, "com", where) if "com" in table
           else (0.0, 0.0, 0.0) if held else d.com)
    if "inertia" in table:
        inertia = _vector(table, "inertia", where, 6)
    elif "size" in table:
        inertia = box_inertia(mass, _vector(table, "size", where))  # type: ignore[arg-type]
    else:
        inertia = tuple(np.asarray(d.inertia) * mass / d.mass)
    link = _string(table, "link", where, links[0] if held else d.link)  # type: ignore[index]
    return Payload(link, mass, com, inertia)  # type: ignore[arg-type]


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
    presence = scenario.presence
    if scenario.payload is None or presence is None:
        return
    for link in presence.links:
        if link not in names:
            raise SimulationError(f"payload.links: link '{link}' does not exist in "
                                  f"{robot.name}; links: " + ", ".join(names))
    half = 0.5 * presence.ramp
    if presence.attach is not None and presence.attach < half:
        raise SimulationError(f"payload.attach must be ≥ half the ramp ({half:g} s), so that "
                              f"the attach ramp lies in the log, got {presence.attach:g}")
    if (presence.attach is not None and presence.detach is not None
            and presence.detach - presence.attach < presence.ramp):
        raise SimulationError(f"payload.detach must be at least one ramp ({presence.ramp:g} "
                              f"s) after payload.attach ({presence.attach:g} s), got "
                              f"{presence.detach:g}")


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
