"""The simulator's fast per-step path against its reference: controller torques, sensor draws, log values."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest

from virtualskin.data.messages import reference_typestore
from virtualskin.data.sim import SimulationOptions, simulate
from virtualskin.data.sim.controller import (
    BalanceController,
    ControllerGains,
    ReferenceBalanceController,
    stance_configuration,
)
from virtualskin.data.sim.scenarios import Episode, Scenario, builtin_scenario
from virtualskin.data.sim.sensors import IDEAL, REALISTIC, SensorModel
from virtualskin.data.sim.world import (
    FastStates,
    apply_point_force,
    build_sim_world,
    foot_wrench_sensors,
    sole_box,
)
from virtualskin.errors import SimulationError
from virtualskin.models.conventions import pin_to_mujoco_q
from virtualskin.models.robot import RobotModel

STEPS = 400
"""Physics steps (1 kHz) of the closed-loop controller comparison."""
TORQUE_TOLERANCE = 1e-9
"""[N·m] Largest allowed torque difference per step, fast against reference (docs/simulate.md)."""
LOG_ABSOLUTE, LOG_RELATIVE = 1e-8, 1e-6
"""Allowed difference of a numeric log field (SI units): ``|fast − ref| ≤ LOG_ABSOLUTE +
LOG_RELATIVE |ref|``; the relative part covers a float32 field rounding to the neighbouring
float32 (docs/simulate.md)."""
PUSH_N = 60.0
"""[N] Horizontal push on the torso: strong enough that foot wrench limits become active."""


def _closed_loop(robot: RobotModel, with_targets: bool
                 ) -> tuple[np.ndarray, np.ndarray, int]:
    """Drive MuJoCo with ``BalanceController`` while ``ReferenceBalanceController`` gets the
    same inputs every step: both torque series ``(STEPS, n_joints)`` and the number of steps
    whose planned foot wrenches sit on a limit (an active-set equality)."""
    dt = 0.001
    world, _ = build_sim_world(robot, timestep=dt)
    sole = sole_box(world, robot)
    q0 = stance_configuration(robot, sole_box=sole)
    model, data = world.model, mujoco.MjData(world.model)
    data.qpos[:] = pin_to_mujoco_q(q0, world.index, model.nq)
    mujoco.mj_forward(model, data)
    states = FastStates(world.index)
    fast = BalanceController(robot, ControllerGains(sole_box=sole))
    ref = ReferenceBalanceController(robot, ControllerGains(sole_box=sole))
    fast.reset(q0)
    ref.reset(q0)
    ft_adr = [(world.sensor_adr[f"{s}_force"], world.sensor_adr[f"{s}_torque"])
              for s in foot_wrench_sensors(robot)]
    torso = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "torso_link")
    motion = builtin_scenario("dynamic").motion
    joint_index = {name: i for i, name in enumerate(robot.joint_names)}
    t0 = motion.start + 0.5 * motion.ramp
    vdot = None
    ft = np.zeros((len(ft_adr), 6))
    out_fast, out_ref = [], []
    on_limit = 0
    for step in range(STEPS):
        mujoco.mj_step1(model, data)
        qpos, qvel = data.qpos.copy(), data.qvel.copy()
        q, v = states.q_v(qpos, qvel)
        targets = motion.targets(t0 + step * dt, joint_index) if with_targets else None
        tau, f = fast.torques(q, v, targets, vdot=vdot, foot_wrenches=ft.copy(), dt=dt)
        tau_ref, _ = ref.torques(q, v, targets, vdot=vdot, foot_wrenches=ft.copy(), dt=dt)
        out_fast.append(tau)
        out_ref.append(tau_ref)
        limits = f @ fast._constraint_rows.T + fast._limit_offset
        on_limit += bool(np.any(np.abs(limits) < 1e-9))
        data.ctrl[world.actuator] = tau
        data.xfrc_applied[:] = 0.0
        ramp = min(1.0, step / 100)
        apply_point_force(model, data, torso, data.xpos[torso].copy(),
                          np.array([ramp * PUSH_N, 0.3 * ramp * PUSH_N, 0.0]))
        mujoco.mj_step2(model, data)
        vdot = states.vdot(qpos, qvel, data.qacc)
        sd = data.sensordata
        for k, (fa, ta) in enumerate(ft_adr):
            ft[k, 0:3] = -sd[fa: fa + 3]
            ft[k, 3:6] = -sd[ta: ta + 3]
    return np.array(out_fast), np.array(out_ref), on_limit


@pytest.mark.parametrize("with_targets", [False, True], ids=["stance", "motion"])
def test_controller_torques_match_reference(g1: RobotModel, with_targets: bool) -> None:
    """400 closed-loop steps under a push (limits active) with and without a reference
    motion: the fast controller's torques (block elimination) equal the reference's (LU of
    the whole KKT system) to 1e-9 N·m every step."""
    fast, ref, on_limit = _closed_loop(g1, with_targets)
    assert on_limit >= 20, "the push must drive foot wrenches onto their limits"
    assert np.all(np.isfinite(ref))
    assert np.abs(ref).max() > 10.0
    np.testing.assert_allclose(fast, ref, rtol=0.0, atol=TORQUE_TOLERANCE)


def test_controller_falls_back_to_the_reference_solve(g1: RobotModel) -> None:
    """A KKT system whose normal matrix is not positive definite (the block elimination's
    Cholesky fails) is solved by the reference's LU: the same result."""
    fast = BalanceController(g1)
    ref = ReferenceBalanceController(g1)
    q0 = stance_configuration(g1)
    fast.reset(q0)
    ref.reset(q0)
    captured: list[tuple[np.ndarray, np.ndarray]] = []
    solve = ReferenceBalanceController._solve

    def spy(self: ReferenceBalanceController, K: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        captured.append((K.copy(), rhs.copy()))
        return solve(self, K, rhs)

    ref._solve = spy.__get__(ref)  # type: ignore[method-assign]
    ref.torques(q0, np.zeros(g1.nv))
    K, rhs = captured[0]
    K[0, 0] = -1.0  # H indefinite; the KKT matrix stays regular
    assert np.array_equal(fast._solve(K, rhs), solve(ref, K, rhs))


def test_controller_step_falls_back_with_the_observer_updated_once(
        g1: RobotModel, monkeypatch: pytest.MonkeyPatch) -> None:
    """Negative wrench weights make every step's normal matrix indefinite: the compiled
    step raises after its observer update and the reference's solve gives the torques.
    Over six steps with the observer running (measured accelerations and foot wrenches
    given), the fast torques, the observed wrench and the lean equal the reference's
    (an observer updated twice or not at all would drift from it step by step)."""
    solve = ReferenceBalanceController._solve
    fallbacks: list[str] = []

    def spy(self: ReferenceBalanceController, K: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        fallbacks.append(type(self).__name__)
        return solve(self, K, rhs)

    monkeypatch.setattr(ReferenceBalanceController, "_solve", spy)
    gains = ControllerGains(force_weight=-1e-2)
    fast = BalanceController(g1, gains)
    ref = ReferenceBalanceController(g1, gains)
    q0 = stance_configuration(g1)
    fast.reset(q0)
    ref.reset(q0)
    rng = np.random.default_rng(11)
    v = np.zeros(g1.nv)
    weight = np.array([0.0, 0.0, -0.5 * g1.mass * 9.81, 0.0, 0.0, 0.0])
    for _ in range(6):
        vdot = 0.05 * rng.standard_normal(g1.nv)
        feet = np.stack([weight, weight]) + rng.standard_normal((2, 6))
        tau, _ = fast.torques(q0, v, vdot=vdot, foot_wrenches=feet)
        tau_ref, _ = ref.torques(q0, v, vdot=vdot, foot_wrenches=feet)
        np.testing.assert_allclose(tau, tau_ref, rtol=0.0, atol=TORQUE_TOLERANCE)
        np.testing.assert_allclose(fast.wrench_ext_base, ref.wrench_ext_base, atol=1e-12)
        np.testing.assert_allclose(fast.lean, ref.lean, atol=1e-12)
    assert fallbacks.count("BalanceController") == 6, "every fast step must fall back"
    assert np.abs(ref.wrench_ext_base).max() > 1.0, "the observer must have seen something"
    K = fast._K[:fast.nx, :fast.nx]
    assert np.linalg.eigvalsh(0.5 * (K + K.T)).min() < 0.0, "the normal matrix must be indefinite"


def test_sensor_sample_equals_the_four_calls() -> None:
    """``SensorModel.sample`` draws the same numbers as ``joints``, ``ft``, ``imu`` and
    ``odometry`` called in turn on a twin model (same seed), bit for bit, over 50 samples;
    ``sample_values`` gives them one after the other in one array."""
    rng = np.random.default_rng(3)
    for spec in (REALISTIC, IDEAL):
        a = SensorModel(spec, 29, 2, 1000.0, 7)
        b = SensorModel(spec, 29, 2, 1000.0, 7)
        c = SensorModel(spec, 29, 2, 1000.0, 7)
        for _ in range(50):
            R1 = np.linalg.qr(rng.normal(size=(3, 3)))[0]
            R2 = np.linalg.qr(rng.normal(size=(3, 3)))[0]
            args = (rng.normal(size=29), rng.normal(size=29), rng.normal(size=29),
                    rng.normal(size=(2, 6)), rng.normal(size=3), rng.normal(size=3), R1,
                    rng.normal(size=3), R2, rng.normal(size=3), rng.normal(size=3))
            ref = (*a.joints(*args[0:3]), a.ft(args[3]), *a.imu(*args[4:7]),
                   *a.odometry(*args[7:11]))
            fast = b.sample(*args)
            for x, y in zip(ref, fast, strict=True):
                assert np.array_equal(x, y)
            values = c.sample_values(*args)
            assert values.dtype == np.float64
            assert np.array_equal(values, np.concatenate([np.ravel(x) for x in ref]))
        assert a.odom_yaw_drift == b.odom_yaw_drift
        assert a.imu_yaw_drift == b.imu_yaw_drift
        assert (a.odom_yaw_drift != 0.0) == (spec is REALISTIC)


def _numbers(value: Any, out: list[float], text: list[str]) -> None:
    """Flatten a deserialized message (or a parsed JSON value) into its numbers and strings."""
    if isinstance(value, str):
        try:
            parsed = json.loads(value)
        except ValueError:
            text.append(value)
            return
        if isinstance(parsed, dict | list):
            _numbers(parsed, out, text)
            return
        text.append(value)
    elif isinstance(value, bool | int | float | np.integer | np.floating):
        out.append(float(value))
    elif isinstance(value, np.ndarray):
        out.extend(np.asarray(value, dtype=float).ravel().tolist())
    elif isinstance(value, dict):
        for key in sorted(value):
            text.append(str(key))
            _numbers(value[key], out, text)
    elif isinstance(value, list | tuple):
        for item in value:
            _numbers(item, out, text)
    else:
        for name in value.__dataclass_fields__:
            _numbers(getattr(value, name), out, text)


def _messages(path: Path) -> list[tuple[str, int, str, np.ndarray, list[str]]]:
    """Every message of an MCAP log (CRCs checked): topic, log time, type, its numbers and
    its strings, deserialized with rosbags (independent of virtualskin's encoder)."""
    from mcap.reader import make_reader
    store = reference_typestore("cdr")  # rosbags' own deserializer
    out = []
    with path.open("rb") as stream:
        for schema, channel, message in make_reader(stream, validate_crcs=True).iter_messages():
            assert schema is not None
            msg = store.deserialize_cdr(message.data, schema.name)
            numbers: list[float] = []
            text: list[str] = []
            _numbers(msg, numbers, text)
            out.append((channel.topic, message.log_time, schema.name, np.array(numbers), text))
    return out


@pytest.mark.parametrize("robot_name", ["g1", pytest.param("g1-stock", marks=pytest.mark.slow)])
def test_fast_log_equals_reference_log(tmp_path: Path, g1: RobotModel,
                                       robot_name: str) -> None:
    """A short realistic-noise run with two contacts at once (merged truth), written by
    both implementations: the same messages on the same topics at the same log times, the
    same strings, and every numeric field within ``LOG_ABSOLUTE`` + ``LOG_RELATIVE`` (read back with the mcap
    reader, deserialized with rosbags). g1-stock (slow) covers the LowState path."""
    robot = g1 if robot_name == "g1" else RobotModel.load(robot_name)
    scenario = Scenario("speed", episodes=(
        Episode("torso_link", magnitude=25.0, start=0.02, ramp=0.05, hold=0.1),
        Episode("left_elbow_link", magnitude=15.0, start=0.08, ramp=0.05, hold=0.05)))
    logs = {}
    for implementation in ("reference", "fast"):
        path = tmp_path / f"{implementation}.mcap"
        simulate(robot, scenario, path, SimulationOptions(
            duration=0.25, noise="realistic", implementation=implementation))
        logs[implementation] = _messages(path)
    fast, ref = logs["fast"], logs["reference"]
    assert len(fast) > 500
    assert {m[0] for m in fast} >= {"/truth/contacts", "/truth/external_wrench"}
    assert [m[0:3] for m in fast] == [m[0:3] for m in ref]
    worst = 0.0
    for a, b in zip(fast, ref, strict=True):
        assert a[4] == b[4], a[0:3]
        assert a[3].shape == b[3].shape, a[0:3]
        np.testing.assert_allclose(a[3], b[3], rtol=LOG_RELATIVE, atol=LOG_ABSOLUTE,
                                   err_msg=str(a[0:3]))
        if a[3].size:
            worst = max(worst, float(np.abs(a[3] - b[3]).max()))
    print(f"largest difference of a numeric log field: {worst:.3g}")


def test_unknown_implementation_names_the_choices(g1: RobotModel, tmp_path: Path) -> None:
    with pytest.raises(SimulationError, match="implementations: fast, reference"):
        simulate(g1, builtin_scenario("stand"), tmp_path / "x.mcap",
                 SimulationOptions(duration=0.1, implementation="turbo"))
    assert not (tmp_path / "x.mcap").exists()


def test_cholesky_columns_is_the_row_factor_bit_for_bit() -> None:
    """``kernel._cholesky_columns`` (four rows of a column at a time) gives the factor of
    ``_cholesky_row`` row by row, bit for bit: a dense matrix, the controller's shape (a
    dense block, then a diagonal one) and ragged envelopes; both raise on the same
    matrix that is not positive definite."""
    from virtualskin.data.sim.kernel import _cholesky_columns, _cholesky_row

    rng = np.random.default_rng(9)
    for n, dense in ((13, 13), (47, 35), (30, 7)):
        A = rng.standard_normal((n + 3, n))
        S = A.T @ A + np.eye(n)
        S[dense:, :] = 0.0
        S[:, dense:] = 0.0
        S[dense:, dense:] = np.diag(rng.uniform(0.5, 2.0, n - dense))
        for ragged in (False, True):
            if ragged:  # envelopes starting at random columns
                for i in range(1, n):
                    cut = int(rng.integers(0, i + 1))
                    S[i, :cut] = S[:cut, i] = 0.0
                S += n * np.eye(n)
            start = np.array([next(j for j in range(i + 1) if S[i, j] != 0.0 or j == i)
                              for i in range(n)], dtype=np.int64)
            rows, cols = np.zeros((n, n)), np.zeros((n, n))
            for i in range(n):
                _cholesky_row(S, rows, i, start)
            _cholesky_columns(S, cols, start)
            assert np.array_equal(rows, cols), (n, ragged)
    bad = np.eye(6)
    bad[4, 4] = -1.0
    with pytest.raises(np.linalg.LinAlgError):
        _cholesky_columns(bad, np.zeros((6, 6)), np.arange(6))


def test_log3_between_is_pinocchios_log3() -> None:
    """``kernel.log3_between(R_a, R_b)`` is ``pin.log3(R_a @ R_b.T)``: to 1e-12 rad on
    rotations of angles from 1e-12 rad (the series) to π − 1e-9 and π itself (the axis
    formula); to 1e-10 rad on products of two random rotations (the product's rounding,
    which the log near π amplifies as 1 / sin θ: measured 1.8e-12)."""
    import pinocchio as pin

    from virtualskin.data.sim.kernel import log3_between

    rng = np.random.default_rng(4)
    eye = np.eye(3)
    out = np.empty(3)
    angles = [0.0, 1e-12, 1e-8, 5e-6, 7e-6, 1e-3, 0.5, 2.0, 3.0, np.pi - 1e-3, np.pi - 1e-6,
              np.pi - 1e-9, np.pi]
    for angle in angles:
        for _ in range(20):
            axis = rng.standard_normal(3)
            R = pin.exp3(angle * axis / np.linalg.norm(axis))
            log3_between(R, eye, out)
            want = pin.log3(R)
            if angle == np.pi:  # ±π about the axis: the same rotation
                assert min(np.abs(out - want).max(), np.abs(out + want).max()) < 1e-12
            else:
                assert np.abs(out - want).max() < 1e-12, angle
    for _ in range(50):
        R_a, R_b = (pin.exp3(rng.standard_normal(3)) for _ in range(2))
        log3_between(R_a, R_b, out)
        np.testing.assert_allclose(out, pin.log3(R_a @ R_b.T), rtol=0, atol=1e-10)
