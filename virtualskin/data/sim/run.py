"""The simulation loop: MuJoCo physics, the balancing controller, sensor models, log emission.

Per physics step (``mj_step1`` / ``mj_step2`` split, Euler integration): positions and
velocities are read after ``mj_step1``; the controller computes torques from that true state
(with the last step's measured acceleration and ankle wrenches for its observer); the
external force is set in ``xfrc_applied``; ``mj_step2`` computes accelerations and the
acceleration-stage sensors (accelerometer, F/T) of that same instant, then integrates. A log
sample therefore holds one consistent instant: state, applied torque, force, sensors.
A hanging scenario welds the base in the air (no free joint) and drives the joints with the
``JointTracker`` instead of the balancing controller (docs/simulate.md, "Calibration
scenarios").
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from virtualskin.data.convert import robot_files
from virtualskin.data.sim.controller import (
    BalanceController,
    ControllerGains,
    JointTracker,
    ReferenceBalanceController,
    stance_configuration,
)
from virtualskin.data.sim.lowstate import (
    TICK_START_MS,
    LowStatePublisher,
    Transport,
    transport_model,
)
from virtualskin.data.sim.motors import (
    MotorModel,
    damping_torque,
    friction_torque,
    motor_torque,
)
from virtualskin.data.sim.records import (
    JointStateRecord,
    imu_record,
    odometry_record,
    point_record,
    string_record,
    wrench_record,
)
from virtualskin.data.sim.scenarios import ResolvedEpisode, Scenario, resolve_episode, validate
from virtualskin.data.sim.sensors import SensorModel, noise_model, with_ideal_sensors
from virtualskin.data.sim.world import (
    FastStates,
    Payload,
    PayloadCarrier,
    PayloadPresence,
    WeldedStates,
    apply_point_force,
    build_sim_world,
    foot_wrench_sensors,
    friction_scales,
    sole_box,
)
from virtualskin.errors import DataError, SimulationError
from virtualskin.models.conventions import (
    FloatArray,
    pin_to_mujoco_q,
)

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel

START_STAMP_NS = 1_767_225_600 * 10**9
"""ROS time of the first sample: 2026-01-01T00:00:00Z (fixed, so runs are reproducible)."""
PHYSICS_MIN_HZ = 1000
"""The physics runs at the smallest multiple of the log rate that is at least this [Hz]."""
MAX_RATE_HZ = 10 * PHYSICS_MIN_HZ
"""Highest log rate [Hz]: above it the physics step (1 / rate) only costs time, the log is no
more informative than a real robot's (≤ 1 kHz) and its size grows with the rate."""
MAX_SAMPLES = 10_000_000
"""Most log samples (duration × rate) of one run: ≈ 2.8 h at 1 kHz, ≈ 2 h of CPU."""
RESEARCH_RATE_HZ = 1000.0
"""Default log rate [Hz] of a robot without ``[lowstate]`` (which publishes at its ``rate_hz``)."""
FALL_HEIGHT = 0.10
"""Pelvis height deviation [m] from nominal beyond which a run counts as a fall (the
designed pelvis motion subtracted)."""
WARMUP_S = 0.5
"""[s] Simulated before the log starts (not logged): contacts and controller settle."""
HANG_HEIGHT = 0.5
"""[m] A hanging scenario's pelvis is welded this far above its standing height: the feet
cannot reach the floor in any leg pose."""

STRONGEST_TIE = 1e-9
"""Relative |F| difference within which two true contacts tie for the strongest (the lower
slot wins): equal scripted magnitudes stay equal whatever the rounding of their directions."""

JOINT_STATE = "sensor_msgs/msg/JointState"
WRENCH = "geometry_msgs/msg/WrenchStamped"
IMU = "sensor_msgs/msg/Imu"
ODOMETRY = "nav_msgs/msg/Odometry"
POINT = "geometry_msgs/msg/PointStamped"
STRING = "std_msgs/msg/String"

TRUTH_TOPICS = {"odom": "/truth/odom", "wrench": "/truth/external_wrench",
                "point": "/truth/contact_point", "link": "/truth/contact_link",
                "contacts": "/truth/contacts", "payload": "/truth/payload",
                "joints": "/truth/joints"}


@dataclass(frozen=True)
class TruthContact:
    """One true contact at one instant: the force ``force`` ``(3,)`` [N] world frame that
    the simulator applies at ``point`` ``(3,)`` [m] world frame on ``link`` (MuJoCo body
    ``body``), in truth slot ``slot``. Episodes active on one link at once are one contact."""

    slot: int
    link: str
    body: int
    force: FloatArray
    point: FloatArray

    def as_json_dict(self) -> dict[str, Any]:
        """The contact's entry of ``/truth/contacts``."""
        return {"slot": self.slot, "link": self.link, "force": list(_vec(self.force)),
                "point": list(_vec(self.point))}


def merged_contacts(episodes: tuple[ResolvedEpisode, ...], bodies: list[int], t: float,
                    xpos: FloatArray, xmat: FloatArray
                    ) -> dict[str, tuple[int, FloatArray, FloatArray]]:
    """The contacts active at time ``t`` [s], one per link, in the order their links first
    appear among ``episodes``: link -> (body, force ``(3,)`` [N] world, point ``(3,)`` [m]
    world). The episodes active on one link are merged: their forces summed, the point the
    mean of their points (``xpos``, ``xmat`` of the bodies place the link-frame points)
    weighted by their forces' magnitudes."""
    parts: dict[str, tuple[int, list[FloatArray], list[FloatArray]]] = {}
    for episode, body in zip(episodes, bodies, strict=True):
        scale = episode.scale(t)
        if scale == 0.0:
            continue
        point = xpos[body] + xmat[body].reshape(3, 3) @ episode.point_link
        entry = parts.setdefault(episode.link, (body, [], []))
        entry[1].append(scale * episode.force_world)
        entry[2].append(point)
    out: dict[str, tuple[int, FloatArray, FloatArray]] = {}
    for link, (body, forces, points) in parts.items():
        if len(forces) == 1:
            out[link] = (body, forces[0], points[0])
            continue
        weights = np.array([np.linalg.norm(f) for f in forces])
        point = (np.average(np.stack(points), axis=0, weights=weights) if weights.sum() > 0
                 else np.mean(np.stack(points), axis=0))
        out[link] = (body, np.sum(np.stack(forces), axis=0), point)
    return out


class TruthSlots:
    """Slots of the true contacts over a run: a contact takes the lowest free slot when it
    starts (contacts starting at once in the order given) and keeps it while it lasts."""

    def __init__(self) -> None:
        self._slot: dict[str, int] = {}

    def contacts(self, active: dict[str, tuple[int, FloatArray, FloatArray]]
                 ) -> list[TruthContact]:
        """The contacts ``active`` now (``merged_contacts``) with their slots, by slot."""
        if not active:
            self._slot = {}
            return []
        self._slot = {link: slot for link, slot in self._slot.items() if link in active}
        used = set(self._slot.values())
        for link in active:
            if link not in self._slot:
                slot = next(k for k in range(len(used) + 1) if k not in used)
                self._slot[link] = slot
                used.add(slot)
        return sorted((TruthContact(self._slot[link], link, body, force, point)
                       for link, (body, force, point) in active.items()),
                      key=lambda c: c.slot)


@dataclass(frozen=True)
class SimulationOptions:
    """Options of one run (CLI flags of ``vskin simulate``; defaults in docs/simulate.md).

    ``rate``: log rate [Hz]; ``duration`` [s] (``None``: the scenario's);
    ``noise``: ``"ideal"`` or ``"realistic"``; ``ideal_sensors``: sensors kept exact whatever
    ``noise`` says (keys of ``sensors.IDEAL_SENSORS``); ``mismatch``: relative std of the simulated
    bodies' masses (and CoM shift per body size); ``seed``: noise and draws;
    ``mismatch_seed``: the simulated robot; ``format``: ``mcap``, ``rosbag2`` or ``bag``.
    ``rate`` ``None``: the robot's publishing rate (``log_rate``). ``friction``: simulate
    the config's joint friction priors (``[joint_torque]``; off: frictionless joints).
    A LowState message received after the last sample is not logged (the recording ends).
    """

    rate: float | None = None
    duration: float | None = None
    noise: str = "realistic"
    ideal_sensors: tuple[str, ...] = ()
    mismatch: float = 0.0
    mismatch_seed: int = 0
    seed: int = 0
    format: str = "mcap"
    overwrite: bool = False
    control_decimation: int = 1
    """Physics steps per controller update (torques held in between)."""
    friction: bool = True
    storage: str = "mcap"
    """Storage plugin of a ``rosbag2`` log: ``mcap`` or ``sqlite3``."""
    friction_scale: float = 1.0
    """Factor on every joint's Coulomb and viscous friction prior (world and truth)."""
    leg_friction_scale: float = 1.0
    """Further factor on the leg joints' (``world.leg_joints``) friction priors."""
    implementation: str = "fast"
    """A key of ``IMPLEMENTATIONS``: ``fast`` (default) or ``reference``, the plain code the
    fast one is tested against; both write the same log."""


@dataclass(frozen=True)
class SimulationResult:
    """What a run did: where it wrote, how long it simulated and took, how well it stood.

    ``wall_time``, ``cpu_time`` [s]: of the simulation loop (set-up excluded; CPU time of
    this process, which other load on the machine does not inflate);
    ``nominal_height`` [m]: pelvis height in the stance; ``max_height_deviation`` [m]:
    largest |pelvis z − nominal − designed z offset|; ``fell``: deviation > ``FALL_HEIGHT``.
    """

    path: Path
    samples: int
    duration: float
    wall_time: float
    cpu_time: float
    physics_hz: float
    nominal_height: float
    max_height_deviation: float
    fell: bool
    min_limit_margin: float
    """Smallest distance [rad] of any joint to its URDF position limit over the run."""
    episodes: tuple[ResolvedEpisode, ...]
    payload: Payload | None

    @property
    def realtime_ratio(self) -> float:
        """Wall time over simulated time (< 1: faster than real time)."""
        return self.wall_time / self.duration if self.duration else math.nan


def payload_truth(payload: Payload, presence: PayloadPresence | None) -> dict[str, Any]:
    """The ``/truth/payload`` JSON: the payload (``Payload.as_json_dict``), and for one that
    comes and goes its ``attach`` and ``detach`` [s, sim time: seconds after this message,
    which is published with the first sample] and, held by several links, ``links``."""
    out = payload.as_json_dict()
    if presence is not None:
        out.update(presence.as_json_dict())
    return out


def _stamp(stamp_ns: int) -> dict[str, int]:
    return {"sec": stamp_ns // 1_000_000_000, "nanosec": stamp_ns % 1_000_000_000}


def _xyzw(R: FloatArray, states: FastStates) -> tuple[float, float, float, float]:
    w, x, y, z = states.quat_wxyz(R)
    return float(x), float(y), float(z), float(w)


def _vec(a: FloatArray) -> tuple[float, float, float]:
    return float(a[0]), float(a[1]), float(a[2])


def _odometry(header: dict[str, Any], position: FloatArray, quat_xyzw: tuple[float, ...],
              linear: FloatArray, angular: FloatArray, child: str) -> dict[str, Any]:
    return {"header": header, "child_frame_id": child,
            "pose": {"pose": {"position": _vec(position), "orientation": quat_xyzw}},
            "twist": {"twist": {"linear": _vec(linear), "angular": _vec(angular)}}}


def log_rate(robot: RobotModel, rate: float | None) -> float:
    """The log rate [Hz]: ``rate``, else the robot's LowState ``rate_hz``, else 1000 Hz."""
    if rate is not None:
        return rate
    lowstate = robot.config.lowstate
    return lowstate.rate_hz if lowstate is not None else RESEARCH_RATE_HZ


def has_friction(robot: RobotModel) -> bool:
    """Whether the robot's config gives any joint dry or viscous friction."""
    priors = robot.config.joint_torque
    return any(priors.coulomb_of(n) > 0 or priors.viscous_of(n) > 0 for n in robot.joint_names)


def physics_rate(rate: float) -> tuple[float, int]:
    """Physics rate [Hz] and the number of physics steps per log sample for log ``rate``."""
    if not rate > 0 or not math.isfinite(rate):
        raise SimulationError(f"--rate must be a positive number of Hz, got {rate}")
    if rate > MAX_RATE_HZ:
        raise SimulationError(f"--rate {rate:g} Hz is too high: give at most {MAX_RATE_HZ} Hz "
                              f"(10 × the {PHYSICS_MIN_HZ} Hz physics rate)")
    steps = max(1, math.ceil(PHYSICS_MIN_HZ / rate - 1e-9))
    return rate * steps, steps


def sample_count(duration: float, rate: float) -> int:
    """Log samples of ``duration`` [s] at ``rate`` [Hz]: at least 1, at most ``MAX_SAMPLES``."""
    n = math.floor(duration * rate + 1e-9)
    if n < 1:
        raise SimulationError(f"--duration {duration:g} s at --rate {rate:g} Hz gives no sample; "
                              "give a duration of at least one period (1 / rate)")
    if n > MAX_SAMPLES:
        raise SimulationError(f"--duration {duration:g} s at --rate {rate:g} Hz gives {n} "
                              f"samples; give at most {MAX_SAMPLES} samples (duration × rate)")
    return n


@dataclass(frozen=True)
class RunPlan:
    """A run's checked inputs: the expanded scenario, the options with the log rate resolved,
    the duration [s], the physics rate [Hz] and steps per sample, the number of samples."""

    scenario: Scenario
    options: SimulationOptions
    duration: float
    physics_hz: float
    steps_per_sample: int
    samples: int


def plan_run(robot: RobotModel, scenario: Scenario,
             options: SimulationOptions | None = None) -> RunPlan:
    """Check a run's inputs without running it (``simulate`` does the same first; a CLI calls
    it before starting a progress bar). Raises ``SimulationError`` naming the bad value."""
    options = options or SimulationOptions()
    rate = log_rate(robot, options.rate)
    options = replace(options, rate=rate)
    scenario = scenario.expand(robot)
    validate(scenario, robot)
    with_ideal_sensors(noise_model(options.noise), options.ideal_sensors)
    duration = options.duration if options.duration is not None else scenario.end_time()
    if not duration > 0:
        raise SimulationError(f"--duration must be > 0 s, got {duration}")
    presence = scenario.presence if scenario.payload is not None else None
    if presence is not None and presence.detach is not None and (
            presence.detach + 0.5 * presence.ramp > duration):
        raise SimulationError(f"the payload's detach ramp ends at "
                              f"{presence.detach + 0.5 * presence.ramp:g} s, after the run's "
                              f"{duration:g} s; give a --duration of at least that")
    phys_hz, steps_per_sample = physics_rate(rate)
    n_samples = sample_count(duration, rate)
    if not (isinstance(options.control_decimation, int) and options.control_decimation >= 1):
        raise SimulationError("control_decimation must be an integer ≥ 1, got "
                              f"{options.control_decimation!r}")
    if options.mismatch < 0 or not math.isfinite(options.mismatch):
        raise SimulationError(f"--mismatch must be ≥ 0, got {options.mismatch}")
    friction_scales(robot, options.friction_scale, options.leg_friction_scale)
    if options.implementation not in IMPLEMENTATIONS:
        raise SimulationError(f"unknown simulator implementation '{options.implementation}'; "
                              "implementations: " + ", ".join(IMPLEMENTATIONS))
    if options.format not in ("mcap", "rosbag2", "bag"):
        raise SimulationError(f"unknown log format '{options.format}'; formats: mcap, "
                              "rosbag2, bag")
    return RunPlan(scenario, options, duration, phys_hz, steps_per_sample, n_samples)


def simulate(robot: RobotModel, scenario: Scenario, output: str | Path,
             options: SimulationOptions | None = None,
             progress: Callable[[int], None] | None = None,
             progress_total: Callable[[int], None] | None = None,
             probe: Callable[[int, Any, Any, FloatArray, FloatArray], None] | None = None
             ) -> SimulationResult:
    """Run ``scenario`` on ``robot`` and write the log to ``output``.

    ``progress(n)`` is called with the number of physics steps done since its last call;
    ``progress_total(n)`` once with the total. ``probe(sample, model, data, qpos, qvel)``
    is called at every logged sample after ``mj_step2`` (forces and accelerations of that
    instant; ``qpos``, ``qvel`` the state before integration): tests compare the log with
    MuJoCo.
    Raises ``SimulationError`` for bad input before anything is written; a failed or
    interrupted run leaves no file.
    """
    import mujoco

    from virtualskin.data.logs import LogWriter

    plan = plan_run(robot, scenario, options)
    scenario, options = plan.scenario, plan.options
    rate = log_rate(robot, options.rate)
    spec = with_ideal_sensors(noise_model(options.noise), options.ideal_sensors)
    phys_hz, steps_per_sample = plan.physics_hz, plan.steps_per_sample
    dt = 1.0 / phys_hz
    n_samples = plan.samples
    n_steps = n_samples * steps_per_sample
    output = Path(output)
    impl = IMPLEMENTATIONS[options.implementation]

    friction = options.friction and has_friction(robot)
    scales = friction_scales(robot, options.friction_scale, options.leg_friction_scale)
    presence = scenario.presence if scenario.payload is not None else None
    world, _ = build_sim_world(robot, timestep=dt, mismatch=options.mismatch,
                               mismatch_seed=options.mismatch_seed, payload=scenario.payload,
                               joint_friction=friction, friction_scale=scales,
                               presence=presence)
    sole = sole_box(world, robot)
    q0 = stance_configuration(robot, sole_box=sole)
    controller: ReferenceBalanceController | JointTracker
    if scenario.hanging:
        q0[2] += HANG_HEIGHT
        world, _ = build_sim_world(robot, timestep=dt, mismatch=options.mismatch,
                                   mismatch_seed=options.mismatch_seed,
                                   payload=scenario.payload, joint_friction=friction,
                                   friction_scale=scales, welded_base=q0[0:7],
                                   presence=presence)
        model = world.model
        data = mujoco.MjData(model)
        data.qpos[world.index.mj_qpos] = q0[7:]
        states: FastStates = WeldedStates(world.index, q0[0:7])
        controller = JointTracker(robot)
    else:
        model = world.model
        data = mujoco.MjData(model)
        data.qpos[:] = pin_to_mujoco_q(q0, world.index, model.nq)
        states = FastStates(world.index)
        controller = impl.controller(robot, ControllerGains(sole_box=sole))
    carrier = (PayloadCarrier(model, scenario.payload, presence)
               if presence is not None and scenario.payload is not None else None)
    if carrier is not None:
        carrier.place(model, data)
    mujoco.mj_forward(model, data)
    rng = np.random.default_rng(options.seed)
    episodes = tuple(resolve_episode(robot, e, q0, rng) for e in scenario.episodes)
    bodies = [world.link_body[e.link] for e in episodes]
    slots = TruthSlots()
    controller.reset(q0)
    sensors = SensorModel(spec, len(robot.joint_names), len(robot.config.ft_sensors),
                          rate, int(rng.integers(2**31)))
    lowstate: LowStatePublisher | None = None
    if robot.config.lowstate is not None:
        motor_seed, transport_seed = (int(x) for x in rng.integers(2**31, size=2))
        error = (robot.config.joint_torque.torque_constant_error * spec.torque_constant
                 if not sensors.ideal else 0.0)
        transport = Transport(transport_model(options.noise), transport_seed)
        tick0 = int(transport.rng.integers(*TICK_START_MS))
        lowstate = LowStatePublisher(
            robot.config.lowstate, robot.joint_names, sensors,
            MotorModel(len(robot.joint_names), error, spec.motor_torque, motor_seed,
                       error_seed=options.mismatch_seed),
            transport, tick0)
    joint_index = {name: i for i, name in enumerate(robot.joint_names)}
    joints_json = json.dumps(joints_truth(robot, world, lowstate, sensors, scenario.hanging,
                                          options))

    index = world.index
    names = list(robot.joint_names)
    ft_cfg = robot.config.ft_sensors
    ft_adr = [(world.sensor_adr[f"{site}_force"], world.sensor_adr[f"{site}_torque"])
              for site in foot_wrench_sensors(robot)]
    ft_sign = np.array([ft.sign for ft in ft_cfg])
    acc_adr = world.sensor_adr["imu_acc"]
    gyro_adr = world.sensor_adr["imu_gyro"]
    quat_adr = world.sensor_adr["imu_quat"]
    topics = robot.config.topics
    base_frame = robot.config.base_link
    imu_frame = robot.config.imu_frame
    actuator = world.actuator
    payload_json = (json.dumps(payload_truth(scenario.payload, presence))
                    if scenario.payload is not None else None)

    nominal_height = float(q0[2])
    lower, upper = robot.joint_limits()
    margin = np.inf
    max_dev = 0.0
    vdot: FloatArray | None = None
    ft_true = np.zeros((len(ft_adr), 6))
    ft_index = np.array([[fa, fa + 1, fa + 2, ta, ta + 1, ta + 2] for fa, ta in ft_adr],
                        dtype=np.intp).reshape(-1, 6)
    report_every = max(1, n_steps // 200)
    pending = 0
    if progress_total is not None:
        progress_total(n_steps)
    started = time.perf_counter()
    started_cpu = time.process_time()
    try:
        writer_cm = LogWriter(output, format=options.format,  # type: ignore[arg-type]
                              storage=options.storage, overwrite=options.overwrite,
                              inputs=robot_files(robot))
    except DataError as err:
        raise SimulationError(str(err)) from err
    try:
        writer = writer_cm.__enter__()
    except DataError as err:
        raise SimulationError(str(err)) from err
    try:
        # warm-up (not logged): the feet sink into MuJoCo's soft contacts and the controller's
        # integrators settle, so the log starts from a robot standing still
        warmup = round(WARMUP_S * phys_hz)
        # the loop's per-step lookups hoisted: MuJoCo's functions and arrays (views that
        # stay valid for ``data``'s life), the implementation's callables
        mj_step1, mj_step2 = mujoco.mj_step1, mujoco.mj_step2
        d_qpos, d_qvel, d_qacc, d_ctrl = data.qpos, data.qvel, data.qacc, data.ctrl
        d_xpos, d_xmat, d_xfrc, sd = data.xpos, data.xmat, data.xfrc_applied, data.sensordata
        state_of, vdot_of, motion = impl.state, impl.vdot, scenario.motion
        decimation = options.control_decimation
        control_dt = dt * decimation
        ft_sign_col = ft_sign[:, None]
        emitter = impl.emitter(writer.encoding)
        # the actuators in joint order, all of them (g1): the torques set by one slice copy
        ctrl_at = (slice(None) if np.array_equal(actuator, np.arange(model.nu)) else actuator)
        windows = [(e.start, e.end) for e in episodes]
        applied = True  # xfrc_applied may hold forces (zeroed before the first step)
        for step in range(-warmup, n_steps):
            t = step * dt
            if step == 0:  # the real-time ratio counts the logged steps only
                started, started_cpu = time.perf_counter(), time.process_time()
            if carrier is not None:
                carrier.step(model, data, t)
            mj_step1(model, data)
            qpos = d_qpos.copy()
            qvel = d_qvel.copy()
            q, v, R_world_base = state_of(states, qpos, qvel)
            targets = motion.targets(t, joint_index)
            if (step + warmup) % decimation == 0:
                tau, _ = controller.torques(q, v, targets, vdot=vdot, foot_wrenches=ft_true,
                                            dt=control_dt)
                d_ctrl[ctrl_at] = tau
            # External forces: one contact per link (its episodes merged), each applied
            # where the truth says it acts.
            # (an episode's scale is 0 outside its open window: no merging outside them all)
            live = False
            for start, end in windows:
                if start < t < end:
                    live = True
                    break
            contacts = slots.contacts(merged_contacts(episodes, bodies, t, d_xpos, d_xmat)
                                      if live else {})
            if applied or contacts:
                d_xfrc[:] = 0.0
                applied = bool(contacts) or carrier is not None
            for contact in contacts:
                apply_point_force(model, data, contact.body, contact.point, contact.force)
            if carrier is not None:
                carrier.support_force(data, t)
            mj_step2(model, data)
            vdot = vdot_of(states, R_world_base, qpos, qvel, d_qacc)
            # MuJoCo reports the parent's (leg's) wrench on the child (foot): negate to get
            # the foot's wrench on the leg above, virtualskin's convention.
            np.negative(sd[ft_index], out=ft_true)
            targ_z = targets.pelvis_z if targets is not None else 0.0
            dev = abs(float(q[2]) - nominal_height - targ_z)
            if dev > max_dev:
                max_dev = dev
            if max_dev > 0.5:
                when = f"t = {t:.2f} s" if t >= 0 else "the warm-up before the log"
                raise SimulationError(f"the robot fell at {when} (pelvis "
                                      f"{q[2]:.2f} m, nominal {nominal_height:.2f} m)")
            if step >= 0 and step % steps_per_sample == 0:
                joints = q[7:]
                margin = min(margin, float((joints - lower).min()),
                             float((upper - joints).min()))
                sample = step // steps_per_sample
                stamp_ns = START_STAMP_NS + round(sample * 1e9 / rate)
                if probe is not None:
                    probe(sample, model, data, qpos, qvel)
                first = sample == 0
                if lowstate is not None:
                    lowstate.flush(writer, stamp_ns)
                    lowstate.publish(stamp_ns, stamp_ns - START_STAMP_NS, joints, v[6:],
                                     motor_torque(model, data, actuator),
                                     sd[acc_adr: acc_adr + 3].copy(),
                                     sd[gyro_adr: gyro_adr + 3].copy(),
                                     states.rotation(sd[quat_adr: quat_adr + 4]),
                                     states.quat_wxyz)
                    emitter.truth(writer, stamp_ns, q, v, contacts, base_frame,
                                  payload_json if first else None,
                                  joints_json if first else None)
                else:
                    effort = tau
                    if friction:  # a torque sensor reads the joint's torque
                        effort = (motor_torque(model, data, actuator)
                                  + friction_torque(model, data, index.mj_dof)
                                  + damping_torque(data, index.mj_dof))
                    emitter.sample(writer, stamp_ns, sensors, names, q, v, effort,
                                   ft_true * ft_sign_col,
                                   sd[acc_adr: acc_adr + 3].copy(),
                                   sd[gyro_adr: gyro_adr + 3].copy(),
                                   states.rotation(sd[quat_adr: quat_adr + 4]),
                                   contacts, ft_cfg, topics, base_frame, imu_frame,
                                   payload_json if first else None, states,
                                   joints_json if first else None, R_world_base)
            pending += 1
            if progress is not None and pending >= report_every:
                progress(pending)
                pending = 0
        if progress is not None and pending:
            progress(pending)
        if lowstate is not None:
            lowstate.flush(writer, START_STAMP_NS + round((n_samples - 1) * 1e9 / rate))
    except BaseException as err:
        writer_cm.__exit__(type(err), err, err.__traceback__)
        raise
    writer_cm.__exit__(None, None, None)
    wall = time.perf_counter() - started
    cpu = time.process_time() - started_cpu
    return SimulationResult(output, n_samples, n_samples / rate, wall, cpu, phys_hz,
                            nominal_height, max_dev, max_dev > FALL_HEIGHT, margin, episodes,
                            scenario.payload)


def _emit(writer: Any, stamp_ns: int, sensors: SensorModel, names: list[str], q: FloatArray,
          v: FloatArray, tau: FloatArray, ft: FloatArray, accel: FloatArray, gyro: FloatArray,
          R_world_imu: FloatArray, contacts: list[TruthContact], ft_cfg: Any, topics: Any,
          base_frame: str, imu_frame: str,
          payload_json: str | None, states: FastStates, joints_json: str | None,
          R_world_base: FloatArray | None = None) -> None:
    """Write one log sample: the robot's sensors and the truth topics (the reference of
    ``FastEmitter.sample``; ``R_world_base`` is unused, recomputed from ``q``)."""
    stamp = _stamp(stamp_ns)
    pos, vel, eff = sensors.joints(q[7:], v[6:], tau)
    writer.write(topics.joint_states, JOINT_STATE, stamp_ns, {
        "header": {"stamp": stamp, "frame_id": ""}, "name": names,
        "position": pos, "velocity": vel, "effort": eff})
    readings = sensors.ft(ft)
    for k, cfg in enumerate(ft_cfg):
        writer.write(cfg.topic, WRENCH, stamp_ns, {
            "header": {"stamp": stamp, "frame_id": cfg.frame},
            "wrench": {"force": _vec(readings[k, 0:3]), "torque": _vec(readings[k, 3:6])}})
    acc, gyr, R_imu = sensors.imu(accel, gyro, R_world_imu)
    writer.write(topics.imu, IMU, stamp_ns, {
        "header": {"stamp": stamp, "frame_id": imu_frame},
        "orientation": _xyzw(R_imu, states), "angular_velocity": _vec(gyr),
        "linear_acceleration": _vec(acc)})
    R_world_base = states.rotation(np.array([q[6], q[3], q[4], q[5]]))
    p_o, R_o, lin_o, ang_o = sensors.odometry(q[0:3], R_world_base, v[0:3], v[3:6])
    writer.write(topics.odom, ODOMETRY, stamp_ns, _odometry(
        {"stamp": stamp, "frame_id": "odom"}, p_o, _xyzw(R_o, states), lin_o, ang_o,
        base_frame))
    _emit_truth(writer, stamp_ns, q, v, contacts, base_frame, payload_json, joints_json)


def _truth_totals(contacts: list[TruthContact]
                  ) -> tuple[FloatArray, FloatArray, FloatArray, str]:
    """Total force ``(3,)`` [N] world, torque about the world origin ``(3,)`` [N·m], the
    strongest contact's point ``(3,)`` [m] and link (``_emit_truth``)."""
    force_world, torque_origin, point_world, link_name = (
        np.zeros(3), np.zeros(3), np.zeros(3), "")
    if contacts:
        force_world = np.sum([c.force for c in contacts], axis=0)
        torque_origin = np.sum([np.cross(c.point, c.force) for c in contacts], axis=0)
        magnitudes = [float(np.linalg.norm(c.force)) for c in contacts]
        strongest = next(c for c, m in zip(contacts, magnitudes, strict=True)
                         if m >= (1.0 - STRONGEST_TIE) * max(magnitudes))
        point_world, link_name = strongest.point, strongest.link
    return force_world, torque_origin, point_world, link_name


def _truth_contact_values(contacts: list[TruthContact]
                          ) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...], str]:
    """The truth wrench's force [N] and torque [N·m] about the world origin, the point [m]
    and the link of a sample's contacts (world frame): their totals when several, the one
    contact's own values, or zeros and "" when none."""
    if len(contacts) > 1:
        f, t, p, link = _truth_totals(contacts)
        return _vec(f), _vec(t), _vec(p), link
    if contacts:
        c = contacts[0]
        px, py, pz = point = tuple(c.point.tolist())
        fx, fy, fz = force = tuple(c.force.tolist())
        return force, (py * fz - pz * fy, pz * fx - px * fz, px * fy - py * fx), point, c.link
    return _ZERO3, _ZERO3, _ZERO3, ""


def _emit_truth(writer: Any, stamp_ns: int, q: FloatArray, v: FloatArray,
                contacts: list[TruthContact], base_frame: str, payload_json: str | None,
                joints_json: str | None = None,
                totals: Callable[[list[TruthContact]], tuple[
                    FloatArray, FloatArray, FloatArray, str]] | None = None) -> None:
    """Write the truth topics of one sample (``TRUTH_TOPICS``; docs/simulate.md).

    ``contacts`` (by slot) go to ``/truth/contacts``. The single-contact topics: the total
    force, the strongest contact's point and link (largest |F|, the lowest slot on a tie
    within ``STRONGEST_TIE``; point 0 and link "" without a contact), and the torque about the world origin
    Σ p_k × F_k."""
    stamp = _stamp(stamp_ns)
    writer.write(TRUTH_TOPICS["odom"], ODOMETRY, stamp_ns, _odometry(
        {"stamp": stamp, "frame_id": "world"}, q[0:3], (q[3], q[4], q[5], q[6]), v[0:3],
        v[3:6], base_frame))
    force_world, torque_origin, point_world, link_name = (totals or _truth_totals)(contacts)
    writer.write(TRUTH_TOPICS["wrench"], WRENCH, stamp_ns, {
        "header": {"stamp": stamp, "frame_id": "world"},
        "wrench": {"force": _vec(force_world), "torque": _vec(torque_origin)}})
    writer.write(TRUTH_TOPICS["point"], POINT, stamp_ns, {
        "header": {"stamp": stamp, "frame_id": "world"}, "point": _vec(point_world)})
    writer.write(TRUTH_TOPICS["link"], STRING, stamp_ns, {"data": link_name})
    writer.write(TRUTH_TOPICS["contacts"], STRING, stamp_ns, {"data": json.dumps(
        {"contacts": [c.as_json_dict() for c in contacts]})})
    if payload_json is not None:
        writer.write(TRUTH_TOPICS["payload"], STRING, stamp_ns, {"data": payload_json})
    if joints_json is not None:
        writer.write(TRUTH_TOPICS["joints"], STRING, stamp_ns, {"data": joints_json})


_NO_CONTACTS_JSON = json.dumps({"contacts": []})
_ZERO3 = (0.0, 0.0, 0.0)


def contacts_json(contacts: list[TruthContact], links: dict[str, str] | None = None) -> str:
    """``/truth/contacts``' text, the same string as ``json.dumps`` of the contacts'
    ``as_json_dict`` (finite floats are written as ``repr``, which is what ``json`` does;
    anything else goes through ``json.dumps``). ``links``: a cache of the links' JSON
    strings, filled as it goes."""
    if not contacts:
        return _NO_CONTACTS_JSON
    if links is None:
        links = {}
    parts = []
    for c in contacts:
        fx, fy, fz = c.force.tolist()
        px, py, pz = c.point.tolist()
        if not (math.isfinite(fx + fy + fz + px + py + pz) and type(c.slot) is int):
            return json.dumps({"contacts": [k.as_json_dict() for k in contacts]})
        link = links.get(c.link)
        if link is None:
            link = links[c.link] = json.dumps(c.link)
        parts.append(f'{{"slot": {c.slot}, "link": {link}, "force": '
                     f'[{fx!r}, {fy!r}, {fz!r}], "point": [{px!r}, {py!r}, {pz!r}]}}')
    return '{"contacts": [' + ", ".join(parts) + "]}"


class FastEmitter:
    """``_emit`` and ``_emit_truth`` for the ``fast`` implementation: the same messages,
    from message dictionaries built at the first sample and updated in place (the writer
    encodes a message before ``write`` returns), the sensors drawn in one call
    (``SensorModel.sample``), the step's base rotation reused, the quaternions converted
    straight to floats (``FastStates.quat_xyzw``), the truth totals of zero or one contact in
    float arithmetic and ``/truth/contacts`` formatted without ``json`` (``contacts_json``)."""

    def __init__(self) -> None:
        self._stamp: dict[str, int] = {"sec": 0, "nanosec": 0}
        self._msgs: dict[str, Any] | None = None
        self._links: dict[str, str] = {}

    def _build(self, names: list[str], ft_cfg: Any, base_frame: str, imu_frame: str
               ) -> dict[str, Any]:
        stamp = self._stamp

        def odometry(frame: str) -> dict[str, Any]:
            return _odometry({"stamp": stamp, "frame_id": frame}, np.zeros(3),
                             (0.0, 0.0, 0.0, 1.0), np.zeros(3), np.zeros(3), base_frame)

        return {
            "joints": {"header": {"stamp": stamp, "frame_id": ""}, "name": names,
                       "position": (), "velocity": (), "effort": ()},
            "ft": [{"header": {"stamp": stamp, "frame_id": cfg.frame},
                    "wrench": {"force": _ZERO3, "torque": _ZERO3}} for cfg in ft_cfg],
            "imu": {"header": {"stamp": stamp, "frame_id": imu_frame},
                    "orientation": (0.0, 0.0, 0.0, 1.0), "angular_velocity": _ZERO3,
                    "linear_acceleration": _ZERO3},
            "odom": odometry("odom"),
            "truth_odom": odometry("world"),
            "wrench": {"header": {"stamp": stamp, "frame_id": "world"},
                       "wrench": {"force": _ZERO3, "torque": _ZERO3}},
            "point": {"header": {"stamp": stamp, "frame_id": "world"}, "point": _ZERO3},
            "link": {"data": ""},
            "contacts": {"data": _NO_CONTACTS_JSON},
        }

    def _set_stamp(self, stamp_ns: int) -> None:
        self._stamp["sec"], self._stamp["nanosec"] = divmod(stamp_ns, 1_000_000_000)

    def sample(self, writer: Any, stamp_ns: int, sensors: SensorModel, names: list[str],
               q: FloatArray, v: FloatArray, tau: FloatArray, ft: FloatArray,
               accel: FloatArray, gyro: FloatArray, R_world_imu: FloatArray,
               contacts: list[TruthContact], ft_cfg: Any, topics: Any, base_frame: str,
               imu_frame: str, payload_json: str | None, states: FastStates,
               joints_json: str | None, R_world_base: FloatArray | None = None) -> None:
        """One log sample (``_emit``'s signature and messages)."""
        msgs = self._msgs
        if msgs is None:
            msgs = self._msgs = self._build(names, ft_cfg, base_frame, imu_frame)
        self._set_stamp(stamp_ns)
        if R_world_base is None:
            R_world_base = states.rotation(np.array([q[6], q[3], q[4], q[5]]))
        r = sensors.sample(q[7:], v[6:], tau, ft, accel, gyro, R_world_imu, q[0:3],
                           R_world_base, v[0:3], v[3:6])
        write = writer.write
        m = msgs["joints"]
        m["position"], m["velocity"], m["effort"] = r.position, r.velocity, r.effort
        write(topics.joint_states, JOINT_STATE, stamp_ns, m)
        readings = r.ft.tolist()
        for k, cfg in enumerate(ft_cfg):
            w = readings[k]
            m = msgs["ft"][k]["wrench"]
            m["force"], m["torque"] = (w[0], w[1], w[2]), (w[3], w[4], w[5])
            write(cfg.topic, WRENCH, stamp_ns, msgs["ft"][k])
        m = msgs["imu"]
        m["orientation"] = states.quat_xyzw(r.R_imu)
        m["angular_velocity"], m["linear_acceleration"] = (tuple(r.gyro.tolist()),
                                                           tuple(r.accel.tolist()))
        write(topics.imu, IMU, stamp_ns, m)
        m = msgs["odom"]
        m["pose"]["pose"]["position"] = tuple(r.odom_position.tolist())
        m["pose"]["pose"]["orientation"] = states.quat_xyzw(r.odom_R)
        m["twist"]["twist"]["linear"] = tuple(r.odom_linear.tolist())
        m["twist"]["twist"]["angular"] = tuple(r.odom_angular.tolist())
        write(topics.odom, ODOMETRY, stamp_ns, m)
        self._truth(write, stamp_ns, q, v, contacts, payload_json, joints_json, msgs,
                    self._links)

    def truth(self, writer: Any, stamp_ns: int, q: FloatArray, v: FloatArray,
              contacts: list[TruthContact], base_frame: str, payload_json: str | None,
              joints_json: str | None = None) -> None:
        """The truth topics of one sample (``_emit_truth``'s messages)."""
        msgs = self._msgs
        if msgs is None:
            msgs = self._msgs = self._build([], (), base_frame, "")
        self._set_stamp(stamp_ns)
        self._truth(writer.write, stamp_ns, q, v, contacts, payload_json, joints_json, msgs,
                    self._links)

    @staticmethod
    def _truth(write: Callable[..., None], stamp_ns: int, q: FloatArray, v: FloatArray,
               contacts: list[TruthContact], payload_json: str | None,
               joints_json: str | None, msgs: dict[str, Any], links: dict[str, str]) -> None:
        m = msgs["truth_odom"]
        x, y, z, qx, qy, qz, qw = q[0:7].tolist()
        m["pose"]["pose"]["position"], m["pose"]["pose"]["orientation"] = (x, y, z), (
            qx, qy, qz, qw)
        m["twist"]["twist"]["linear"] = tuple(v[0:3].tolist())
        m["twist"]["twist"]["angular"] = tuple(v[3:6].tolist())
        write(TRUTH_TOPICS["odom"], ODOMETRY, stamp_ns, m)
        force, torque, point, link = _truth_contact_values(contacts)
        m = msgs["wrench"]
        m["wrench"]["force"], m["wrench"]["torque"] = force, torque
        write(TRUTH_TOPICS["wrench"], WRENCH, stamp_ns, m)
        msgs["point"]["point"] = point
        write(TRUTH_TOPICS["point"], POINT, stamp_ns, msgs["point"])
        msgs["link"]["data"] = link
        write(TRUTH_TOPICS["link"], STRING, stamp_ns, msgs["link"])
        msgs["contacts"]["data"] = contacts_json(contacts, links)
        write(TRUTH_TOPICS["contacts"], STRING, stamp_ns, msgs["contacts"])
        if payload_json is not None:
            write(TRUTH_TOPICS["payload"], STRING, stamp_ns, {"data": payload_json})
        if joints_json is not None:
            write(TRUTH_TOPICS["joints"], STRING, stamp_ns, {"data": joints_json})


class CdrEmitter(FastEmitter):
    """``FastEmitter`` for a CDR log: each message packed straight from its values by a
    record type of ``records`` (no message dictionaries, no ``Encoder``), and a sample's
    messages handed to the writer in one ``write_records`` call. The first sample's
    messages go one by one through ``write_raw``, which registers each topic before its
    first message as ``write`` does: the same file, byte for byte."""

    def __init__(self) -> None:
        super().__init__()
        self._records: dict[str, Any] | None = None
        self._handles: list[Any] | None = None
        self._truth_handles: list[Any] | None = None
        self._strings: dict[str, bytes] = {}

    def _truth_records(self, base_frame: str) -> dict[str, Any]:
        return {"truth_odom": odometry_record("world", base_frame),
                "wrench": wrench_record("world"), "point": point_record("world")}

    def _write(self, writer: Any, stamp_ns: int, topics: list[tuple[str, str]],
               data: list[bytes], handles: list[Any] | None,
               extra: list[tuple[str, str, bytes]]) -> list[Any]:
        """Write ``data`` on ``topics`` (``handles`` their writer handles, None at the first
        sample: written one by one, registering each topic), then ``extra`` (topic, type,
        bytes) one by one; returns the handles."""
        if handles is None:
            handles = []
            for (topic, msgtype), payload in zip(topics, data, strict=True):
                writer.write_raw(topic, msgtype, stamp_ns, payload)
                handles.append(writer.topic(topic, msgtype))
        else:
            writer.write_records(stamp_ns, list(zip(handles, data, strict=True)))
        for topic, msgtype, payload in extra:
            writer.write_raw(topic, msgtype, stamp_ns, payload)
        return handles

    def _truth_data(self, out: list[bytes], sec: int, nanosec: int, q: FloatArray,
                    v: FloatArray, contacts: list[TruthContact], records: dict[str, Any]
                    ) -> None:
        """Append the five truth messages' bytes of one sample to ``out`` (``_truth``'s)."""
        x, y, z, qx, qy, qz, qw = q[0:7].tolist()
        vx, vy, vz, wx, wy, wz = v[0:6].tolist()
        out.append(records["truth_odom"].pack(sec, nanosec, x, y, z, qx, qy, qz, qw, vx, vy,
                                              vz, wx, wy, wz))
        force, torque, point, link = _truth_contact_values(contacts)
        out.append(records["wrench"].pack(sec, nanosec, *force, *torque))
        out.append(records["point"].pack(sec, nanosec, *point))
        strings = self._strings
        text = strings.get(link)
        if text is None:
            text = strings[link] = string_record(link)
        out.append(text)
        out.append(_NO_CONTACTS_CDR if not contacts
                   else string_record(contacts_json(contacts, self._links)))

    @staticmethod
    def _extra(payload_json: str | None, joints_json: str | None
               ) -> list[tuple[str, str, bytes]]:
        extra = []
        if payload_json is not None:
            extra.append((TRUTH_TOPICS["payload"], STRING, string_record(payload_json)))
        if joints_json is not None:
            extra.append((TRUTH_TOPICS["joints"], STRING, string_record(joints_json)))
        return extra

    def sample(self, writer: Any, stamp_ns: int, sensors: SensorModel, names: list[str],
               q: FloatArray, v: FloatArray, tau: FloatArray, ft: FloatArray,
               accel: FloatArray, gyro: FloatArray, R_world_imu: FloatArray,
               contacts: list[TruthContact], ft_cfg: Any, topics: Any, base_frame: str,
               imu_frame: str, payload_json: str | None, states: FastStates,
               joints_json: str | None, R_world_base: FloatArray | None = None) -> None:
        """One log sample (``_emit``'s signature and messages)."""
        records = self._records
        if records is None:
            records = self._records = {
                "joints": JointStateRecord("", names),
                "ft": [wrench_record(cfg.frame) for cfg in ft_cfg],
                "imu": imu_record(imu_frame), "odom": odometry_record("odom", base_frame),
                **self._truth_records(base_frame),
                "topics": [(topics.joint_states, JOINT_STATE),
                           *((cfg.topic, WRENCH) for cfg in ft_cfg), (topics.imu, IMU),
                           (topics.odom, ODOMETRY), *_TRUTH_RECORD_TOPICS]}
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        if R_world_base is None:
            R_world_base = states.rotation(np.array([q[6], q[3], q[4], q[5]]))
        r = sensors.sample_values(q[7:], v[6:], tau, ft, accel, gyro, R_world_imu, q[0:3],
                                  R_world_base, v[0:3], v[3:6])
        n = len(names)
        k = 3 * n
        values = r[k:].tolist()  # the F/T readings, then the IMU's and the odometry's
        out = [records["joints"].pack(sec, nanosec, r[0:n], r[n:k - n], r[k - n:k])]
        j = 0
        for record in records["ft"]:
            out.append(record.pack(sec, nanosec, *values[j: j + 6]))
            j += 6
        k += j
        out.append(records["imu"].pack(sec, nanosec, *states.quat_xyzw(r[k + 6: k + 15]),
                                       *values[j + 3: j + 6], *values[j: j + 3]))
        out.append(records["odom"].pack(sec, nanosec, *values[j + 15: j + 18],
                                        *states.quat_xyzw(r[k + 18: k + 27]),
                                        *values[j + 27: j + 33]))
        self._truth_data(out, sec, nanosec, q, v, contacts, records)
        self._handles = self._write(writer, stamp_ns, records["topics"], out, self._handles,
                                    self._extra(payload_json, joints_json))

    def truth(self, writer: Any, stamp_ns: int, q: FloatArray, v: FloatArray,
              contacts: list[TruthContact], base_frame: str, payload_json: str | None,
              joints_json: str | None = None) -> None:
        """The truth topics of one sample (``_emit_truth``'s messages)."""
        records = self._records
        if records is None:
            records = self._records = self._truth_records(base_frame)
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        out: list[bytes] = []
        self._truth_data(out, sec, nanosec, q, v, contacts, records)
        self._truth_handles = self._write(writer, stamp_ns, _TRUTH_RECORD_TOPICS, out,
                                          self._truth_handles,
                                          self._extra(payload_json, joints_json))


_TRUTH_RECORD_TOPICS = [(TRUTH_TOPICS["odom"], ODOMETRY), (TRUTH_TOPICS["wrench"], WRENCH),
                        (TRUTH_TOPICS["point"], POINT), (TRUTH_TOPICS["link"], STRING),
                        (TRUTH_TOPICS["contacts"], STRING)]
"""The truth topics ``CdrEmitter`` writes at every sample, in ``_emit_truth``'s order."""
_NO_CONTACTS_CDR = string_record(_NO_CONTACTS_JSON)


class ReferenceEmitter:
    """``_emit`` and ``_emit_truth`` (with ``_truth_totals``) as an emitter: the plain code
    ``FastEmitter`` is tested against."""

    sample = staticmethod(_emit)

    @staticmethod
    def truth(writer: Any, stamp_ns: int, q: FloatArray, v: FloatArray,
              contacts: list[TruthContact], base_frame: str, payload_json: str | None,
              joints_json: str | None = None) -> None:
        """``_emit_truth`` with the reference totals."""
        _emit_truth(writer, stamp_ns, q, v, contacts, base_frame, payload_json, joints_json,
                    _truth_totals)


class Emitter(Protocol):
    """Writes a run's log samples: ``sample`` (``_emit``'s signature) for a robot with its
    own sensor messages, ``truth`` (``_emit_truth``'s, without ``totals``) for the truth
    topics alone (a ``[lowstate]`` robot, whose publisher writes its sensors)."""

    def sample(self, writer: Any, stamp_ns: int, sensors: SensorModel, names: list[str],
               q: FloatArray, v: FloatArray, tau: FloatArray, ft: FloatArray,
               accel: FloatArray, gyro: FloatArray, R_world_imu: FloatArray,
               contacts: list[TruthContact], ft_cfg: Any, topics: Any, base_frame: str,
               imu_frame: str, payload_json: str | None, states: FastStates,
               joints_json: str | None, R_world_base: FloatArray | None = None) -> None: ...

    def truth(self, writer: Any, stamp_ns: int, q: FloatArray, v: FloatArray,
              contacts: list[TruthContact], base_frame: str, payload_json: str | None,
              joints_json: str | None = None) -> None: ...


FAST_EMITTERS: dict[str, Callable[[], Emitter]] = {"cdr": CdrEmitter}
"""The ``fast`` implementation's emitter of a log's wire encoding (``FastEmitter`` for any
other: its messages go through the writer's encoder)."""


@dataclass(frozen=True)
class Implementation:
    """One implementation of the per-step work of ``simulate``: the balancing controller
    class, the state conversion ``state(states, qpos, qvel) -> (q, v, R_world_base or
    None)``, the measured acceleration ``vdot(states, R_world_base, qpos, qvel, qacc)``,
    and the sample emission (``emitter(encoding)``: a new ``Emitter`` per run for a log of
    that wire encoding)."""

    controller: type[ReferenceBalanceController]
    state: Callable[[FastStates, FloatArray, FloatArray],
                    tuple[FloatArray, FloatArray, FloatArray | None]]
    vdot: Callable[[FastStates, Any, FloatArray, FloatArray, FloatArray], FloatArray]
    emitter: Callable[[str], Emitter]


IMPLEMENTATIONS: dict[str, Implementation] = {
    "fast": Implementation(
        BalanceController,
        lambda states, qpos, qvel: states.step_state(qpos, qvel),
        lambda states, R, qpos, qvel, qacc: states.step_vdot(R, qvel, qacc),
        lambda encoding: FAST_EMITTERS.get(encoding, FastEmitter)()),
    "reference": Implementation(
        ReferenceBalanceController,
        lambda states, qpos, qvel: (*states.q_v(qpos, qvel), None),
        lambda states, R, qpos, qvel, qacc: states.vdot(qpos, qvel, qacc),
        lambda encoding: ReferenceEmitter()),
}
"""``SimulationOptions.implementation`` → the per-step code; docs/performance.md, "simulate"."""


def joints_truth(robot: RobotModel, world: Any, lowstate: LowStatePublisher | None,
                 sensors: SensorModel, hanging: bool, options: SimulationOptions
                 ) -> dict[str, Any]:
    """The ``/truth/joints`` content: per joint the parameters that map the logged torque
    ``tau_m`` to the joint's output torque, ``tau = scale tau_m − offset − coulomb sign(q̇)
    − viscous q̇`` (docs/simulate.md, "Truth of the joints").

    A drive reporting ``tau_est`` (``[lowstate]``): ``coulomb``/``viscous`` are the world's
    ``frictionloss``/``damping`` read back from MuJoCo's model, ``scale = 1/(1 + ε)`` with
    ``ε`` the run's torque-constant error, offset 0. A torque sensor reads the output
    torque itself: ``coulomb = viscous = 0``, ``scale = 1``, offset the sensor's drawn offset.
    """
    model = world.model
    dofs = np.asarray(world.index.mj_dof)
    joints: dict[str, dict[str, float]] = {}
    for i, name in enumerate(robot.joint_names):
        if lowstate is not None:
            entry = {"coulomb_nm": float(model.dof_frictionloss[dofs[i]]),
                     "viscous_nms": float(model.dof_damping[dofs[i]]),
                     "scale": float(1.0 / (1.0 + lowstate.motors.constant_error[i])),
                     "offset_nm": 0.0}
        else:
            entry = {"coulomb_nm": 0.0, "viscous_nms": 0.0, "scale": 1.0,
                     "offset_nm": float(sensors.torque_offset[i]) if not sensors.ideal
                     else 0.0}
        joints[name] = entry
    return {"joints": joints, "base": "welded" if hanging else "free",
            "torque": "motor" if lowstate is not None else "joint",
            "friction_scale": float(options.friction_scale),
            "leg_friction_scale": float(options.leg_friction_scale)}
