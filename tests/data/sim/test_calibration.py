"""The joint calibration scenarios against MuJoCo: the motion, the welded base, the truth of the joints."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from tests.data.sim.stock_logs import read_lowstates
from virtualskin.data.convert import convert_log
from virtualskin.data.messages import reference_typestore
from virtualskin.data.sim import SimulationOptions, load_scenario, simulate
from virtualskin.data.sim.controller import G1_STANCE
from virtualskin.data.sim.motors import friction_torque
from virtualskin.data.sim.run import HANG_HEIGHT, plan_run
from virtualskin.data.sim.scenarios import Schedule, calibration_schedules
from virtualskin.data.sim.world import leg_joints
from virtualskin.errors import SimulationError
from virtualskin.models.robot import RobotModel

ONE_PASS = 10.0
"""[s] Settle 1 s, fade-in 1 s, then one cycle at every period of every schedule (the
standing waist's pass, 4 + 2.5 + 1.5 s, is the longest)."""
FRICTION_SCALE, LEG_FRICTION_SCALE = 1.5, 2.0
"""The hanging run's friction levels (the standing run keeps the priors)."""
SCHEDULE_START = 2.0
"""[s] The schedules start when the fade-in ends (motion start 1 s, ramp 1 s)."""
SLIDING = 0.2
"""[rad/s] A joint faster than this slides: its dry friction is saturated."""


@pytest.fixture(scope="module")
def stock() -> RobotModel:
    return RobotModel.load("g1-stock")


@dataclass
class Probe:
    """MuJoCo's own state at every logged sample, read by joint name from the world it is
    given (welded or free): joint velocities, the base body's pose, IMU readings, dry
    friction torques, the number of contacts, and the compiled model's friction."""

    robot: RobotModel
    qvel: list[np.ndarray] = field(default_factory=list)
    qpos: list[np.ndarray] = field(default_factory=list)
    base_pose: list[np.ndarray] = field(default_factory=list)
    gyro: list[np.ndarray] = field(default_factory=list)
    accel: list[np.ndarray] = field(default_factory=list)
    friction: list[np.ndarray] = field(default_factory=list)
    actuator: list[np.ndarray] = field(default_factory=list)
    contacts: list[int] = field(default_factory=list)
    model: dict[str, Any] = field(default_factory=dict)

    def __call__(self, sample: int, model: Any, data: Any, qpos: np.ndarray,
                 qvel: np.ndarray) -> None:
        if not self.model:
            ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)
                   for n in self.robot.joint_names]
            dofs = np.array([model.jnt_dofadr[i] for i in ids])
            self.model = {
                "dofs": dofs, "qpos": np.array([model.jnt_qposadr[i] for i in ids]),
                "frictionloss": np.array(model.dof_frictionloss[dofs]),
                "damping": np.array(model.dof_damping[dofs]), "nq": model.nq,
                "base": mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY,
                                          self.robot.config.base_link),
                "gyro_adr": model.sensor("imu_gyro").adr[0],
                "acc_adr": model.sensor("imu_acc").adr[0]}
        m = self.model
        self.qvel.append(qvel[m["dofs"]].copy())
        self.qpos.append(qpos[m["qpos"]].copy())
        self.base_pose.append(np.concatenate([data.xpos[m["base"]], data.xquat[m["base"]]]))
        self.gyro.append(np.array(data.sensordata[m["gyro_adr"]: m["gyro_adr"] + 3]))
        self.accel.append(np.array(data.sensordata[m["acc_adr"]: m["acc_adr"] + 3]))
        self.friction.append(friction_torque(model, data, m["dofs"]))
        self.actuator.append(np.array(data.qfrc_actuator[m["dofs"]]))
        self.contacts.append(int(data.ncon))

    def arrays(self) -> dict[str, np.ndarray]:
        out = {k: np.array(getattr(self, k)) for k in
               ("qvel", "qpos", "base_pose", "gyro", "accel", "friction", "actuator",
                "contacts")}
        return out | self.model


@dataclass(frozen=True)
class Run:
    path: Path
    probe: dict[str, np.ndarray]
    truth: dict[str, Any]
    meta: dict[str, Any]
    result: Any


def _truth_message(path: Path) -> tuple[int, dict[str, Any]]:
    """The number of ``/truth/joints`` messages in the log and the first one's JSON."""
    with AnyReader([path], default_typestore=reference_typestore("cdr")) as reader:
        connections = [c for c in reader.connections if c.topic == "/truth/joints"]
        messages: list[Any] = [reader.deserialize(raw, c.msgtype)
                               for c, _, raw in reader.messages(connections=connections)]
    texts = [m.data for m in messages]
    return len(texts), json.loads(texts[0])


def _run(robot: RobotModel, name: str, folder: Path, convert: bool, **options: Any) -> Run:
    probe = Probe(robot)
    path = folder / f"{name}.mcap"
    result = simulate(robot, load_scenario(name), path,
                      SimulationOptions(duration=ONE_PASS, seed=3, **options), probe=probe)
    count, truth = _truth_message(path)
    assert count == 1  # published once
    meta = convert_log(path, robot, folder / f"{name}_dataset").meta if convert else {}
    return Run(path, probe.arrays(), truth, meta, result)


@pytest.fixture(scope="module")
def hanging(stock: RobotModel, tmp_path_factory: pytest.TempPathFactory) -> Run:
    return _run(stock, "calibrate-hanging", tmp_path_factory.mktemp("hanging"), True,
                friction_scale=FRICTION_SCALE, leg_friction_scale=LEG_FRICTION_SCALE)


@pytest.fixture(scope="module")
def standing(stock: RobotModel, tmp_path_factory: pytest.TempPathFactory) -> Run:
    return _run(stock, "calibrate", tmp_path_factory.mktemp("standing"), False)


def _assert_speed_levels(dq: np.ndarray, schedule: Schedule, low: float = 0.75,
                         high: float = 1.35) -> None:
    """In each period's cycle of the first pass, the joint reaches the cycle's peak speed
    ``A 2π / T`` in both directions within ``[low, high]`` times it. ``dq`` ``(n,)``: the
    velocity at every log sample (500 Hz)."""
    t = np.arange(len(dq)) / 500.0
    n = len(schedule.periods)
    begin = SCHEDULE_START
    for k in range(n):
        period = schedule.periods[(schedule.first + k) % n]
        inside = (t >= begin) & (t < begin + period)
        begin += period
        level = schedule.amplitude * 2 * math.pi / period
        fastest = (dq[inside].max() / level, -dq[inside].min() / level)
        assert all(low < x < high for x in fastest), (schedule.target, period, fastest)


# ----------------------------------------------------------------------- the schedule
def test_schedule_turns_at_rest_and_its_derivatives_are_the_finite_differences() -> None:
    sch = Schedule("x", 0.4, (2.0, 1.0, 0.5), offset=0.1, first=1)
    assert sch.value(0.0) == (0.1 - 0.4, 0.0, 0.0)
    # every cycle ends at offset − A with zero velocity: the turns between periods
    for turn in (1.0, 1.5, 3.5, 4.5):
        f, df, _ = sch.value(turn - 1e-9)
        g, dg, _ = sch.value(turn + 1e-9)
        assert abs(f - (0.1 - 0.4)) < 1e-6 and abs(g - f) < 1e-6
        assert abs(df) < 1e-6 and abs(dg) < 1e-6
    h = 1e-6
    for tau in np.linspace(0.05, 7.0, 40):
        _, df, ddf = sch.value(tau)
        fp, dfp, _ = sch.value(tau + h)
        fm, dfm, _ = sch.value(tau - h)
        if any(abs(tau - t) < 1e-3 for t in (1.0, 1.5, 3.5, 4.5, 5.0, 7.0)):
            continue  # the acceleration steps at a turn
        assert (fp - fm) / (2 * h) == pytest.approx(df, abs=1e-5)
        assert (dfp - dfm) / (2 * h) == pytest.approx(ddf, abs=1e-4)


def test_calibration_schedules_stay_inside_the_joint_limits(stock: RobotModel) -> None:
    lower, upper = stock.joint_limits()
    index = {n: i for i, n in enumerate(stock.joint_names)}
    standing = calibration_schedules(stock, "standing")
    hanging = calibration_schedules(stock, "hanging")
    arms = {n for n in stock.joint_names if any(p in n for p in ("shoulder", "elbow", "wrist"))}
    assert {s.target for s in standing} == arms | {"torso_yaw", "torso_pitch", "torso_roll"}
    assert [s.target for s in hanging] == list(stock.joint_names)
    assert len(arms) == 14
    for s in hanging:
        i = index[s.target]
        centre = G1_STANCE.get(s.target, 0.0) + s.offset
        assert lower[i] + 0.1 - 1e-12 <= centre - s.amplitude
        assert centre + s.amplitude <= upper[i] - 0.1 + 1e-12
        assert s.amplitude > 0.15


# ----------------------------------------------------------------------- hanging
def test_hanging_pelvis_does_not_move_and_the_imu_is_still(stock: RobotModel,
                                                           hanging: Run) -> None:
    p = hanging.probe
    assert p["nq"] == len(stock.joint_names)  # no free joint: the base is welded
    assert np.ptp(p["base_pose"], axis=0).max() < 1e-12
    assert p["base_pose"][0, 2] > 1.0  # HANG_HEIGHT above the stance (≈ 0.75 m)
    assert HANG_HEIGHT == 0.5
    assert p["contacts"].max() == 0  # the feet never touch the floor
    assert np.abs(p["gyro"]).max() < 1e-9
    assert np.ptp(p["accel"], axis=0).max() < 1e-9
    assert np.linalg.norm(p["accel"][0]) == pytest.approx(9.81, abs=1e-6)
    assert hanging.truth["base"] == "welded"
    assert not hanging.result.fell and hanging.result.max_height_deviation == 0.0


def test_hanging_moves_every_joint_both_ways_at_three_speeds(stock: RobotModel,
                                                            hanging: Run) -> None:
    schedules = {s.target: s for s in calibration_schedules(stock, "hanging")}
    legs = leg_joints(stock)
    assert len(legs) == 12 and all(any(p in n for p in ("hip", "knee", "ankle")) for n in legs)
    for i, name in enumerate(stock.joint_names):
        _assert_speed_levels(hanging.probe["qvel"][:, i], schedules[name])
    assert hanging.result.min_limit_margin > 0.05


def test_truth_of_the_joints_is_mujocos_friction_and_the_drives_torque_constant(
        stock: RobotModel, hanging: Run) -> None:
    p, truth = hanging.probe, hanging.truth
    assert hanging.meta["truth_joints"] == truth  # convert keeps it in meta.json
    assert set(truth["joints"]) == set(stock.joint_names)
    assert truth["friction_scale"] == FRICTION_SCALE
    assert truth["leg_friction_scale"] == LEG_FRICTION_SCALE
    legs = set(leg_joints(stock))
    priors = stock.config.joint_torque
    for i, name in enumerate(stock.joint_names):
        entry = truth["joints"][name]
        # the world's own numbers, read back from the compiled MuJoCo model
        assert entry["coulomb_nm"] == p["frictionloss"][i]
        assert entry["viscous_nms"] == p["damping"][i]
        factor = FRICTION_SCALE * (LEG_FRICTION_SCALE if name in legs else 1.0)
        assert p["frictionloss"][i] == pytest.approx(factor * priors.coulomb_of(name),
                                                     rel=1e-12)
        assert p["damping"][i] == pytest.approx(factor * priors.viscous_of(name), rel=1e-12)
        # and the physics applies it: a sliding joint's dry friction is the full level
        moving = np.abs(p["qvel"][:, i]) > SLIDING
        assert np.median(np.abs(p["friction"][moving, i])) == pytest.approx(
            entry["coulomb_nm"], rel=0.02)
        assert entry["offset_nm"] == 0.0


def test_truth_scale_maps_tau_est_back_to_the_motor_torque(stock: RobotModel,
                                                           hanging: Run) -> None:
    """``scale = 1/(1 + ε)``: fit ``tau_est = k τ_motor`` per joint from the log's LowState
    and MuJoCo's actuator torque at the same samples (joints whose torque spreads by more
    than 1 N·m: the fit's error is then below 1e-3)."""
    log = read_lowstates(hanging.path)
    assert stock.config.lowstate is not None
    slot = {name: k for k, name in enumerate(stock.config.lowstate.motors)}
    tau_est = log.tau_est[:, [slot[n] for n in stock.joint_names]]
    samples = (log.tick - log.tick[0]) // 2  # 500 Hz: the tick advances 2 ms per sample
    motor = hanging.probe["actuator"][samples]
    scales = np.array([hanging.truth["joints"][n]["scale"] for n in stock.joint_names])
    fitted = []
    for i in range(len(stock.joint_names)):
        x = motor[:, i]
        if np.std(x) < 1.0:
            continue
        k = float(x @ tau_est[:, i] / (x @ x))
        fitted.append((1.0 / k, scales[i]))
    pairs = np.array(fitted)
    assert len(pairs) >= 20
    np.testing.assert_allclose(pairs[:, 0], pairs[:, 1], atol=2e-3)
    assert np.std(scales) > 0.01  # realistic drives: the torque constants differ


# ----------------------------------------------------------------------- standing
def test_calibrate_stands_and_moves_every_arm_and_waist_joint_at_three_speeds(
        stock: RobotModel, standing: Run) -> None:
    assert not standing.result.fell
    assert standing.truth["base"] == "free"
    assert standing.probe["contacts"].min() > 0  # standing on its feet
    schedules = calibration_schedules(stock, "standing")
    index = {n: i for i, n in enumerate(stock.joint_names)}
    # standing, the arms ride on a moving torso and the balancing controller's observer
    # lags the dry friction: their speed overshoots the reference's by up to 45 %
    for s in schedules:
        if s.target.startswith("torso_"):
            continue
        _assert_speed_levels(standing.probe["qvel"][:, index[s.target]], s, 0.75, 1.6)
    # the waist follows the torso references (pelvis held upright): its joints reach the
    # references' speeds
    for target, joint in (("torso_yaw", "waist_yaw_joint"), ("torso_roll", "waist_roll_joint"),
                          ("torso_pitch", "waist_pitch_joint")):
        s = next(x for x in schedules if x.target == target)
        _assert_speed_levels(standing.probe["qvel"][:, index[joint]], s, 0.7, 1.6)
    for name in stock.joint_names:
        entry = standing.truth["joints"][name]
        assert entry["coulomb_nm"] == stock.config.joint_torque.coulomb_of(name)
        assert entry["viscous_nms"] == stock.config.joint_torque.viscous_of(name)


@pytest.mark.parametrize("name", ["calibrate", "calibrate-hanging"])
def test_g1_with_torque_sensors_runs_both_and_its_truth_is_the_sensor(
        name: str, g1: RobotModel, tmp_path: Path) -> None:
    result = simulate(g1, load_scenario(name), tmp_path / "g1.mcap",
                      SimulationOptions(duration=1.5, seed=1))
    assert not result.fell
    _, truth = _truth_message(tmp_path / "g1.mcap")
    assert truth["torque"] == "joint" and truth["base"] == ("welded" if "hanging" in name
                                                             else "free")
    entries = list(truth["joints"].values())
    assert all(e["coulomb_nm"] == 0.0 and e["viscous_nms"] == 0.0 and e["scale"] == 1.0
               for e in entries)
    offsets = np.array([e["offset_nm"] for e in entries])
    assert 0 < np.abs(offsets).max() <= 0.3  # the realistic sensors' drawn offsets


@pytest.mark.parametrize("field_name, value", [
    ("friction_scale", -0.5), ("friction_scale", math.inf), ("leg_friction_scale", math.nan),
    ("leg_friction_scale", -1.0)])
def test_bad_friction_scales_are_refused_before_the_run(stock: RobotModel, field_name: str,
                                                        value: float) -> None:
    flag = "--" + field_name.replace("_", "-")
    with pytest.raises(SimulationError, match=f"{flag} must be a finite number ≥ 0"):
        plan_run(stock, load_scenario("calibrate"),
                 SimulationOptions(friction_scale=value) if field_name == "friction_scale"
                 else SimulationOptions(leg_friction_scale=value))


def test_a_toml_scenario_can_hang_and_schedule(stock: RobotModel, tmp_path: Path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text('hanging = true\n[[motion.schedules]]\ntarget = "left_knee_joint"\n'
                    'amplitude = 0.3\nperiods = [2.0, 1.0]\noffset = 0.4\nfirst = 1\n')
    sc = load_scenario(path)
    assert sc.hanging and sc.motion.schedules == (
        Schedule("left_knee_joint", 0.3, (2.0, 1.0), offset=0.4, first=1),)
    plan_run(stock, sc, SimulationOptions())
    path.write_text('hanging = true\n[[motion.schedules]]\ntarget = "torso_yaw"\n'
                    'amplitude = 0.3\nperiods = [2.0]\n')
    with pytest.raises(SimulationError, match="a hanging scenario's targets are joint names"):
        plan_run(stock, load_scenario(path), SimulationOptions())
    path.write_text('[[motion.schedules]]\ntarget = "left_knee_joint"\namplitude = 0.3\n'
                    'periods = [2.0, 0.0]\n')
    with pytest.raises(SimulationError, match=r"motion.schedules\[0\].periods must be a "
                                              "non-empty list of periods > 0"):
        load_scenario(path)
