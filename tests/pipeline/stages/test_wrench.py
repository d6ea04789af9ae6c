"""Stage wrench: δE at MuJoCo's accelerations is the external force; F/T feet, tare, static."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tests.pipeline import mujoco_truth as mt
from virtualskin.errors import PipelineError
from virtualskin.pipeline.stages import wrench as wr
from virtualskin.pipeline.stages.accel import Accel
from virtualskin.pipeline.stages.state import State, StateParams, run_state


def _state(samples):
    return State(q=np.array([s.q for s in samples]), v=np.array([s.v for s in samples]),
                 source="truth")


def test_true_accelerations_give_the_exact_force_and_moment(g1):
    """Point forces on random links of a moving robot with fixed feet (MuJoCo truth): the
    base rows, rotated, are the force and its moment about the world origin."""
    samples = [s for _, s in mt.random_samples(g1, 16, seed=31)]
    state = _state(samples)
    signals = mt.signals_of_samples(samples)
    a = np.array([s.a for s in samples])
    accel = Accel(a=a, contact=np.ones((len(samples), 2), dtype=bool))
    wrench = wr.run_wrench(g1, signals, state, accel, wr.WrenchParams(tare_s=None))
    force = np.array([s.force_world for s in samples])
    point = np.array([s.point_world for s in samples])
    np.testing.assert_allclose(wrench.force_world, force, atol=1e-8)
    np.testing.assert_allclose(wrench.moment_world, np.cross(point, force), atol=1e-8)
    np.testing.assert_allclose(wr.moment_about(wrench.force_world, wrench.moment_world, point),
                               0.0, atol=1e-8)


def test_ignoring_the_foot_inertia_would_be_wrong(g1):
    """The foot mass enters: the full model with the F/T reading at the ankle misses it."""
    samples = [s for _, s in mt.random_samples(g1, 4, seed=32)]
    state = _state(samples)
    signals = mt.signals_of_samples(samples)
    a = np.array([s.a for s in samples])
    from virtualskin.pipeline import dynamics as dyn

    est = dyn.estimator_model(g1)
    full = replace(est, model=g1.model, pool=__import__("pinocchio").ModelPool(g1.model, 2))
    delta = wr.residual(g1, signals, state, a, dyn.StateTerms(full, state.q, state.v))
    force, _ = wr.wrench_from_residual(state, delta)
    truth = np.array([s.force_world for s in samples])
    # about the feet's weight, 2 × 0.608 kg × 9.81 m/s²
    assert np.median(np.linalg.norm(force - truth, axis=1)) > 5.0


def test_a_force_below_the_ft_sensor_is_invisible(g1):
    """A push on the foot is part of what the ankle sensor measures: δE does not see it
    (locate should not search links below an F/T sensor)."""
    rng = np.random.default_rng(33)
    q = mt.random_configuration(g1, rng)
    v, a = mt.stance_motion(g1, q, rng)
    sample = mt.mujoco_sample(g1, q, v, a, "left_ankle_roll_link", np.array([0.05, 0, -0.02]),
                              np.array([10.0, 5.0, -20.0]))
    state = _state([sample])
    wrench = wr.run_wrench(g1, mt.signals_of_samples([sample]), state,
                           Accel(a=a[None], contact=np.ones((1, 2), dtype=bool)),
                           wr.WrenchParams(tare_s=None))
    assert np.abs(wrench.delta_E).max() < 1e-8


def test_tare_removes_the_initial_mean(g1):
    trajectory = mt.cached_trajectory(g1)
    signals = mt.signals_of(trajectory)
    state = run_state(g1, signals, StateParams())
    a = trajectory.stack("a")
    accel = Accel(a=a, contact=np.ones((len(a), 2), dtype=bool))
    bias = np.linspace(-1, 1, g1.nv - 6)
    biased = replace(signals, tau_joints=signals.tau_joints + bias)
    untared = wr.run_wrench(g1, biased, state, accel, wr.WrenchParams(tare_s=None))
    quiet = trajectory.t < 0.5
    np.testing.assert_allclose(untared.delta_E[quiet, 6:].mean(axis=0), -bias, atol=1e-7)
    tared = wr.run_wrench(g1, biased, state, accel, wr.WrenchParams(tare_s=0.5))
    np.testing.assert_allclose(tared.tare[6:], -bias, atol=1e-7)
    exact = wr.run_wrench(g1, signals, state, accel, wr.WrenchParams(tare_s=None))
    np.testing.assert_allclose(tared.delta_E, exact.delta_E, atol=1e-6)
    np.testing.assert_allclose(tared.force_world, trajectory.stack("force_world"), atol=1e-6)


def test_tare_window_must_be_shorter_than_the_log(g1):
    trajectory = mt.cached_trajectory(g1)
    signals = mt.signals_of(trajectory)
    state = run_state(g1, signals, StateParams())
    with pytest.raises(PipelineError, match="covers the whole log"):
        wr.run_wrench(g1, signals, state, None, wr.WrenchParams(tare_s=2.0))
    with pytest.raises(PipelineError, match="tare"):
        wr.WrenchParams(tare_s=-1.0)


def test_static_variant_is_exact_when_the_robot_stands_still(g1):
    """accel None: zero accelerations, velocities kept; exact for a still robot, not for a
    moving one."""
    rng = np.random.default_rng(34)
    q = mt.random_configuration(g1, rng)
    zero = np.zeros(g1.nv)
    force = np.array([0.0, 25.0, -10.0])
    still = mt.mujoco_sample(g1, q, zero, zero, "torso_link", np.array([0.1, 0, 0.1]), force)
    state = _state([still])
    wrench = wr.run_wrench(g1, mt.signals_of_samples([still]), state, None,
                           wr.WrenchParams(tare_s=None))
    np.testing.assert_allclose(wrench.force_world[0], force, atol=1e-8)
    trajectory = mt.cached_trajectory(g1)
    signals = mt.signals_of(trajectory)
    moving = wr.run_wrench(g1, signals, run_state(g1, signals, StateParams()), None,
                           wr.WrenchParams())
    err = np.linalg.norm(moving.force_world - trajectory.stack("force_world"), axis=1)
    assert err.max() > 1.0


def test_median_tare_ignores_a_start_up_transient():
    """A log that starts with a transient (feet landing): the median tare is unmoved by it,
    the mean is not."""
    t = np.arange(1000) * 0.001
    residual = np.tile([0.5, -0.2, 0.1], (1000, 1))
    residual[:60] += 40.0  # 60 ms of landing
    median = wr.tare_offset(t, residual, 0.5)
    mean = wr.tare_offset(t, residual, 0.5, "mean")
    np.testing.assert_allclose(median, [0.5, -0.2, 0.1])
    np.testing.assert_allclose(mean, [0.5 + 4.8, -0.2 + 4.8, 0.1 + 4.8])
    with pytest.raises(PipelineError, match="choices: median, mean"):
        wr.WrenchParams(tare_statistic="mode")


def test_zero_phase_lowpass_keeps_a_slow_push_and_cuts_white_noise():
    """Known answer: a 10 N cosine-ramped push (0.8 s ramps) plus white noise of 1 N per
    sample at 1 kHz; the 5 Hz zero-phase low-pass leaves the push within 0.05 N (no delay)
    and divides the noise by more than 5 (a 2nd-order Butterworth passes about 1/√100 of
    white noise's bandwidth)."""
    t = np.arange(0.0, 6.0, 1e-3)
    up = np.clip((t - 1.0) / 0.8, 0.0, 1.0)
    down = np.clip((4.6 - t) / 0.8, 0.0, 1.0)
    push = 10.0 * np.minimum(0.5 - 0.5 * np.cos(np.pi * up), 0.5 - 0.5 * np.cos(np.pi * down))
    noise = np.random.default_rng(4).normal(0.0, 1.0, (len(t), 2))
    smoothed = wr.zero_phase_lowpass(t, push[:, None] + noise, 5.0)
    clean = wr.zero_phase_lowpass(t, np.tile(push[:, None], (1, 2)), 5.0)
    inner = (t > 0.5) & (t < 5.5)
    assert np.max(np.abs(clean[inner] - push[inner, None])) < 0.05
    assert np.std((smoothed - clean)[inner]) < 1.0 / 5.0
    np.testing.assert_array_equal(wr.zero_phase_lowpass(t, noise, 600.0), noise)  # ≥ Nyquist
    with pytest.raises(PipelineError, match="smooth_hz"):
        wr.WrenchParams(smooth_hz=0.0)
