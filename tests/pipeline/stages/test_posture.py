"""Posture bias: the local baseline on a known drift and push, the base parameters on a simulated mismatch."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from virtualskin.errors import PipelineError
from virtualskin.pipeline import dynamics as dyn
from virtualskin.pipeline.stages import posture
from virtualskin.pipeline.stages import wrench as wr
from virtualskin.pipeline.stages.state import State

RATE = 500.0


def _ramp(t: np.ndarray, start: float, ramp: float, hold: float) -> np.ndarray:
    """Cosine ramp in, hold, cosine ramp out (the simulator's force profile), 0..1."""
    end = start + 2 * ramp + hold
    up = np.clip((t - start) / ramp, 0.0, 1.0)
    down = np.clip((end - t) / ramp, 0.0, 1.0)
    return np.minimum(0.5 - 0.5 * np.cos(np.pi * up), 0.5 - 0.5 * np.cos(np.pi * down))


def _standing(robot, n: int) -> tuple[State, dyn.Signals]:
    q = np.tile(pin.neutral(robot.model), (n, 1))
    q[:, 2] = 0.75
    v = np.zeros((n, robot.nv))
    nj = robot.nv - 6
    signals = dyn.Signals(
        t=np.arange(n) / RATE, q_joints=q[:, 7:], dq_joints=v[:, 6:],
        tau_joints=np.zeros((n, nj)), ft=np.zeros((n, len(robot.config.ft_sensors), 6)),
        imu_acc=np.tile([0.0, 0.0, 9.81], (n, 1)), imu_gyro=np.zeros((n, 3)),
        imu_quat_wxyz=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)))
    return State(q=q, v=v, source="truth"), signals


def _push_column(robot, q: np.ndarray, link: str) -> np.ndarray:
    """Generalized force (nv, 3) per unit world force at the origin of ``link``'s frame."""
    model = robot.model
    data = model.createData()
    frame = robot.link(link).frame_id
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    J = pin.getFrameJacobian(model, data, frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    return np.asarray(J[0:3].T)


@pytest.mark.parametrize("statistic", ["median", "mean"])
def test_local_baseline_recovers_a_push_on_a_linear_drift(g1, statistic):
    """A residual drifting linearly in time on every row plus a 10 N push on the elbow: the
    start-of-log tare leaves the drift accumulated by the contact; the local baseline
    subtracts the line through the windows before and after it, exactly."""
    n = int(5.0 * RATE)
    state, signals = _standing(g1, n)
    t = signals.t
    rng = np.random.default_rng(7)
    nv = g1.nv
    drift = rng.normal(0.0, 0.2, nv)[None, :] + np.outer(t, rng.normal(0.0, 0.5, nv))
    drift[:, 0:3] = np.outer(t, [0.6, -0.4, 0.3])  # [N/s]: |F| stays below the on threshold
    force = np.outer(_ramp(t, 2.0, 0.5, 1.0), [3.0, -6.0, 8.0])  # 10 N
    push = force @ _push_column(g1, state.q[0], "left_elbow_link").T
    delta = drift + push
    shared = dyn.state_terms(g1, state.q, state.v)
    baseline = posture.BaselineParams(method="local", statistic=statistic)
    local = wr.wrench_of_residual(g1, signals, state, delta,
                                  wr.WrenchParams(baseline=baseline), shared)
    tared = wr.wrench_of_residual(g1, signals, state, delta, wr.WrenchParams(), shared)
    inside = _ramp(t, 2.0, 0.5, 1.0) > 0
    np.testing.assert_allclose(local.force_world[inside], force[inside], atol=1e-6)
    np.testing.assert_allclose(local.delta_E[inside], push[inside], atol=1e-6)
    assert np.max(np.linalg.norm(tared.force_world - force, axis=1)[inside]) > 1.0
    # outside the widened contact the tare stays
    np.testing.assert_allclose(local.delta_E[:100], tared.delta_E[:100])


def test_windows_are_clipped_by_the_neighbours_and_the_log_ends():
    """Two contacts close together: each window stops at the other's widened contact; a
    contact at the log's start takes its one window after it as a constant."""
    t = np.arange(0, 4.0, 0.01)
    residual = np.outer(t, [1.0, 2.0])
    params = posture.BaselineParams(method="local", window_s=0.5, guard_s=0.1)
    segments = [(0, 50), (70, 150), (160, 250)]  # gaps of 0.2 s and 0.1 s
    base, covered = posture.local_baseline(t, residual, segments, params)
    want = np.zeros(len(t), dtype=bool)
    for start, stop in segments:
        want[start:stop] = True
    np.testing.assert_array_equal(covered, want)
    np.testing.assert_allclose(base[0:50], np.broadcast_to(np.median(residual[50:70], axis=0),
                                                           (50, 2)))
    # the others: windows [50, 70) and [150, 160), then [150, 160) and [250, 300): lines
    # through their centres, which on a linear residual are the residual itself
    np.testing.assert_allclose(base[70:150], residual[70:150], atol=1e-9)
    np.testing.assert_allclose(base[160:250], residual[160:250], atol=1e-9)
    np.testing.assert_array_equal(base[~covered], 0.0)


def test_contact_segments_use_track_hysteresis_and_widen():
    t = np.arange(0, 6.0, 0.002)
    magnitude = 10.0 * ((t > 2.0) & (t < 3.0))
    params = posture.BaselineParams(guard_s=0.5)
    (start, stop), = posture.contact_segments(t, magnitude, params)
    assert t[start] == pytest.approx(1.5, abs=0.005)
    assert t[stop - 1] == pytest.approx(3.5, abs=0.005)


def test_baseline_params_reject_bad_values():
    with pytest.raises(PipelineError, match="method 'linear' is not one of: tare, local"):
        posture.BaselineParams(method="linear")
    with pytest.raises(PipelineError, match="posture 'on' is not one of"):
        posture.BaselineParams(posture="on")
    with pytest.raises(PipelineError, match="window_s"):
        posture.BaselineParams(window_s=0.0)
    with pytest.raises(PipelineError, match="on_threshold_n"):
        posture.BaselineParams(on_threshold_n=1.0, off_threshold_n=2.0)


def test_base_parameters_span_the_regressor(g1):
    """The base columns reproduce every candidate column's effect: the full regressor times
    random parameters equals the base columns times their least-squares fit, over states
    the selection never saw."""
    base = posture.BaseParameters.of(g1)
    est = dyn.estimator_model(g1, threads=1)
    model, data = est.model, est.model.createData()
    assert 100 < len(base.columns) < base.candidates
    rng = np.random.default_rng(3)
    blocks = []
    for _ in range(30):
        q = pin.randomConfiguration(model, -np.ones(model.nq), np.ones(model.nq))
        blocks.append(np.asarray(pin.computeJointTorqueRegressor(
            model, data, q, rng.standard_normal(model.nv), rng.standard_normal(model.nv))))
    Y = np.concatenate(blocks)
    full = np.zeros(Y.shape[1])
    live = [10 * (j - 1) + k for j in range(1, model.njoints)
            if np.any(model.inertias[j].toDynamicParameters()) for k in range(10)]
    full[live] = rng.standard_normal(len(live))
    target = Y @ full
    theta, *_ = np.linalg.lstsq(Y[:, base.columns], target, rcond=None)
    np.testing.assert_allclose(Y[:, base.columns] @ theta, target, atol=1e-8 * np.abs(target).max())
    # and the prediction by two RNEAs equals the regressor's
    bias = posture.PostureBias(base, 0.01 * theta / np.abs(theta).max(), np.zeros(model.nv),
                               1.0, np.ones(len(theta)), est)
    q = np.stack([pin.randomConfiguration(model, -np.ones(model.nq), np.ones(model.nq))
                  for _ in range(5)])
    v, a = rng.standard_normal((5, model.nv)), rng.standard_normal((5, model.nv))
    want = np.stack([np.asarray(pin.computeJointTorqueRegressor(model, data, q[i], v[i], a[i]))
                     @ bias.full_theta() for i in range(5)])
    np.testing.assert_allclose(bias.predict(q, v, a), want, atol=1e-9)


WAIST = """
name = "waist"
duration = 9.0
[motion]
start = 0.8
ramp = 1.0
[[motion.channels]]
target = "torso_pitch"
amplitude = 0.25
period = 3.0
[[motion.channels]]
target = "torso_roll"
amplitude = 0.2
period = 2.3
[[motion.channels]]
target = "left_shoulder_pitch_joint"
amplitude = 0.5
period = 2.7
[[motion.channels]]
target = "right_shoulder_pitch_joint"
amplitude = 0.5
period = 1.9
"""


@pytest.fixture(scope="module")
def waist_log(tmp_path_factory, g1) -> Path:
    from virtualskin.data import convert_log
    from virtualskin.data.sim import SimulationOptions, load_scenario, simulate

    folder = tmp_path_factory.mktemp("posture")
    (folder / "waist.toml").write_text(WAIST)
    log = folder / "waist.mcap"
    simulate(g1, load_scenario(folder / "waist.toml"), log,
             SimulationOptions(noise="ideal", mismatch=0.05, mismatch_seed=7, seed=5))
    dataset = folder / "ds"
    convert_log(log, g1, dataset, rate_hz=RATE)
    return dataset


def test_posture_model_explains_a_mismatch_residual_on_held_out_samples(g1, waist_log):
    """A force-free log with 5 % mass mismatch, ideal sensors and a waist and arm motion
    (MuJoCo): the tare leaves the posture-dependent gravity error; θ fitted on the first
    60 % of the motion predicts the residual on the rest (held out)."""
    from virtualskin.data import load_dataset
    from virtualskin.pipeline.stages.accel import AccelParams, run_accel
    from virtualskin.pipeline.stages.state import StateParams, run_state

    dataset = load_dataset(waist_log)
    signals = dyn.signals_from_frame(g1, dataset.signals)
    state = run_state(g1, signals, StateParams())
    shared = dyn.state_terms(g1, state.q, state.v)
    accel = run_accel(g1, signals, state, AccelParams(), shared)
    delta = wr.residual(g1, signals, state, accel.a, shared)
    t = signals.t
    moving = t > 2.0
    fit = moving & (t < 2.0 + 0.6 * (t[-1] - 2.0))
    held = moving & ~fit & (t < t[-1] - 0.2)
    bias = posture.fit_posture_bias(g1, state.q, state.v, accel.a, delta, fit,
                                    est=shared.est)
    predicted = bias.predict(state.q, state.v, accel.a) + bias.offset
    tare = wr.tare_offset(t, delta, 0.5)

    def rms(x):
        return float(np.sqrt(np.mean(x**2)))

    rows = slice(6, None)  # joint rows [N·m]
    after_tare = rms((delta - tare)[held, rows])
    after_model = rms((delta - predicted)[held, rows])
    assert after_tare > 0.02  # the mismatch is visible (measured 0.032): the test can fail
    assert after_model < after_tare / 6.0, (after_tare, after_model)  # measured / 9.2
    base_rows = slice(0, 3)  # force rows [N]: measured 0.066 → 0.031
    assert rms((delta - predicted)[held, base_rows]) < rms((delta - tare)[held, base_rows]) / 1.5
    assert len(bias.identified()) > 10
    assert bias.condition_number >= 1.0  # inf here: the waist motion leaves columns unexcited
    assert np.isfinite(bias.theta).all()


def test_posture_model_in_the_wrench_stage(g1, waist_log):
    """Through the stage: with the posture model the force on the force-free log is smaller
    than with the tare."""
    from virtualskin.data import load_dataset
    from virtualskin.pipeline.stages.accel import AccelParams, run_accel
    from virtualskin.pipeline.stages.state import StateParams, run_state

    dataset = load_dataset(waist_log)
    signals = dyn.signals_from_frame(g1, dataset.signals)
    state = run_state(g1, signals, StateParams())
    shared = dyn.state_terms(g1, state.q, state.v)
    accel = run_accel(g1, signals, state, AccelParams(), shared)
    tared = wr.run_wrench(g1, signals, state, accel, wr.WrenchParams(), shared)
    params = wr.WrenchParams(baseline=posture.BaselineParams(posture="base-parameters"))
    modelled = wr.run_wrench(g1, signals, state, accel, params, shared)
    late = signals.t > 2.0
    f_tare = np.median(np.linalg.norm(tared.force_world[late], axis=1))
    f_model = np.median(np.linalg.norm(modelled.force_world[late], axis=1))
    assert f_model < f_tare / 2.0, (f_tare, f_model)  # measured 0.117 N → 0.039 N
    tail = late & (signals.t < signals.t[-1] - 0.2)
    rows_tare = np.sqrt(np.mean(tared.delta_E[tail, 6:] ** 2))
    rows_model = np.sqrt(np.mean(modelled.delta_E[tail, 6:] ** 2))
    assert rows_model < rows_tare / 10.0, (rows_tare, rows_model)  # measured / 18
    assert replace(params).to_dict()["baseline"]["posture"] == "base-parameters"


def test_local_baseline_on_a_short_realistic_push(tmp_path, g1):
    """A 10 N push on the elbow, realistic sensors, 5 % mismatch (MuJoCo): the local
    baseline's error of the plateau-mean force is no larger than the tare's (measured 0.145
    against 0.204 N on this seed; 0.26 / 0.28 and 0.11 / 0.11 N on seeds 1 and 3); the
    per-sample error is the sensors' noise either way (≈ 1.4 N)."""
    from virtualskin.data import convert_log, load_dataset, schema
    from virtualskin.data.sim import SimulationOptions, simulate
    from virtualskin.data.sim.scenarios import Episode, Scenario
    from virtualskin.pipeline.stages.accel import AccelParams, run_accel
    from virtualskin.pipeline.stages.state import StateParams, run_state

    scenario = Scenario("short", episodes=(Episode("left_elbow_link", magnitude=10.0,
                                                   start=1.2, ramp=0.4, hold=1.0),),
                        duration=4.5)
    simulate(g1, scenario, tmp_path / "log.mcap",
             SimulationOptions(noise="realistic", mismatch=0.05, mismatch_seed=7, seed=2))
    convert_log(tmp_path / "log.mcap", g1, tmp_path / "ds", rate_hz=RATE)
    dataset = load_dataset(tmp_path / "ds")
    signals = dyn.signals_from_frame(g1, dataset.signals)
    state = run_state(g1, signals, StateParams())
    shared = dyn.state_terms(g1, state.q, state.v)
    accel = run_accel(g1, signals, state, AccelParams(), shared)
    truth = dataset.signals[list(schema.TRUTH_FORCE_COLUMNS)].to_numpy()
    magnitude = np.linalg.norm(truth, axis=1)
    plateau = magnitude >= 0.95 * magnitude.max()
    errors = {}
    for method in ("tare", "local"):
        params = wr.WrenchParams(baseline=posture.BaselineParams(method=method))
        error = wr.run_wrench(g1, signals, state, accel, params, shared).force_world - truth
        errors[method] = (float(np.linalg.norm(error[plateau].mean(axis=0))),
                          float(np.median(np.linalg.norm(error[plateau], axis=1))))
    assert errors["local"][0] <= errors["tare"][0], errors
    assert errors["local"][0] < 0.3, errors
    assert errors["local"][1] < 2.0 and errors["tare"][1] < 2.0, errors
