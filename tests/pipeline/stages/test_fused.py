"""Stage wrench-fused (variant fused): the residuals combined row by row, against MuJoCo's truth."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from virtualskin.errors import PipelineError
from virtualskin.pipeline.stages import fused as fu

TOLERANCE = 1.05
"""A fused row may be this much worse than the better of the two residuals (RMS)."""


@dataclass(frozen=True)
class Run:
    """A simulated log, its stages up to the residuals, and the truth of δE."""

    dataset: Path
    t: np.ndarray
    force_truth: np.ndarray  # (N, 3) [N], world
    R_world_base: np.ndarray  # (N, 3, 3)
    dynamic: np.ndarray  # (N, nv) tared residual errors against the truth
    static: np.ndarray
    fused: np.ndarray
    fusion: fu.Fusion
    objects: tuple  # robot, signals, state, accel, terms


def _simulate(robot, scenario, folder: Path) -> Run:
    from virtualskin.data import convert_log
    from virtualskin.data.sim import SimulationOptions, simulate
    from virtualskin.models.kinematics import link_support
    from virtualskin.pipeline import dynamics as dyn
    from virtualskin.pipeline.stages import accel as ac
    from virtualskin.pipeline.stages import state as st
    from virtualskin.pipeline.stages import wrench as wr

    log = folder / "log.mcap"
    simulate(robot, scenario, log, SimulationOptions(noise="realistic", mismatch=0.05, seed=5))
    dataset = folder / "ds"
    convert_log(log, robot, dataset)
    frame = pd.read_parquet(dataset / "signals.parquet")
    signals = dyn.signals_from_frame(robot, frame)
    state = st.run_state(robot, signals, st.StateParams())
    terms = dyn.StateTerms(dyn.estimator_model(robot), state.q, state.v)
    accel = ac.run_accel(robot, signals, state, ac.AccelParams(), terms)
    fusion = fu.fused_residual(robot, signals, state, accel, fu.FusedParams(), terms)
    t = signals.t
    # the truth of δE: J_Pᵀ [F; p × F] at the truth point (world-aligned joint Jacobians)
    force = frame[["truth.fx", "truth.fy", "truth.fz"]].to_numpy()
    point = frame[["truth.px", "truth.py", "truth.pz"]].to_numpy()
    links = frame["truth.link"].to_numpy().astype(str)
    J = terms.world_jacobian()
    truth = np.zeros((len(t), robot.nv))
    for link in set(links) - {""}:
        on = links == link
        wrench = np.concatenate([force[on], np.cross(point[on], force[on])], axis=1)
        support = link_support(robot, (link,))[0]
        truth[on] = np.einsum("nrv,nr->nv", J[on] * support[None, None, :], wrench)

    def error(delta):
        return delta - wr.tare_offset(t, delta, wr.TARE_S) - truth

    return Run(dataset, t, force, dyn.R_world_base_of(state.q),
               error(wr.residual(robot, signals, state, accel.a, terms)),
               error(wr.residual(robot, signals, state, np.zeros_like(accel.a), terms)),
               error(fusion.delta_E), fusion, (robot, signals, state, accel, terms))


@pytest.fixture(scope="module")
def motion(g1, tmp_path_factory) -> Run:
    """The dynamic scenario's squats and yaw (realistic sensors, 5 % mismatch), 6 s, with
    the issue's thigh pull (25 N on the right hip yaw link)."""
    from virtualskin.data.sim.scenarios import Episode, load_scenario

    scenario = replace(load_scenario("dynamic"), duration=6.0, episodes=(
        Episode("right_hip_yaw_link", magnitude=25.0, direction="pull", start=2.5, hold=2.0),))
    return _simulate(g1, scenario, tmp_path_factory.mktemp("fused-motion"))


@pytest.fixture(scope="module")
def standing(g1, tmp_path_factory) -> Run:
    """A 10 N push on the torso of a standing robot (realistic sensors, 5 % mismatch)."""
    from virtualskin.data.sim.scenarios import Episode, Scenario

    scenario = Scenario("push", episodes=(Episode("torso_link", magnitude=10.0, start=1.5,
                                                  hold=1.5),), duration=4.5)
    return _simulate(g1, scenario, tmp_path_factory.mktemp("fused-stand"))


def _rms(error: np.ndarray, rows: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(error[rows] ** 2, axis=0))


def _force_free(run: Run) -> np.ndarray:
    return (np.linalg.norm(run.force_truth, axis=1) == 0) & (run.t >= run.t[0] + 0.5)


def _plateau(run: Run) -> np.ndarray:
    magnitude = np.linalg.norm(run.force_truth, axis=1)
    return magnitude >= 0.95 * magnitude.max()


def _force_error(run: Run, error: np.ndarray, rows: np.ndarray) -> float:
    """Median |F̂ − F_truth| [N] over ``rows``: the base rows' error, rotated to the world."""
    return float(np.median(np.linalg.norm(
        np.einsum("nij,nj->ni", run.R_world_base[rows], error[rows, 0:3]), axis=1)))


# =========================================================================== in motion
def test_in_motion_every_force_free_row_is_as_good_as_the_better_residual(motion):
    quiet = _force_free(motion)
    dynamic, static, fused = (_rms(e, quiet) for e in (motion.dynamic, motion.static,
                                                        motion.fused))
    assert np.sum(fused <= TOLERANCE * np.minimum(dynamic, static)) >= 33  # of 35
    # and it does something: the base rows' squared error below the dynamic residual's
    assert np.sum(fused[:6] ** 2) <= 0.97 * np.sum(dynamic[:6] ** 2)
    # during the squats the static residual misses the inertial term: 30 kg × 0.3 m/s²
    assert static[2] > 5.0 > dynamic[2]


def test_in_motion_the_thigh_pull_is_as_well_seen_as_by_the_better_residual(motion):
    plateau = _plateau(motion)
    legs = slice(6, 18)  # the twelve leg joints' rows
    dynamic, static, fused = (_rms(e, plateau)[legs] for e in (motion.dynamic, motion.static,
                                                                motion.fused))
    assert np.all(fused <= TOLERANCE * np.minimum(dynamic, static))
    forces = [_force_error(motion, e, plateau) for e in (motion.dynamic, motion.static,
                                                         motion.fused)]
    assert forces[2] <= min(forces[:2])
    assert forces[1] > 3 * forces[0]  # the static force is far off during motion


# =========================================================================== standing
def test_standing_the_static_rows_are_weighted_in(standing):
    """Standing, the static residual has no acceleration noise: the fused force error is
    clearly below the dynamic one (the accelerometer's noise times the robot's mass)."""
    quiet = _force_free(standing)
    dynamic, static, fused = (_rms(e, quiet) for e in (standing.dynamic, standing.static,
                                                        standing.fused))
    assert np.sum(fused <= TOLERANCE * np.minimum(dynamic, static)) >= 33
    assert np.mean(standing.fusion.weight[:, 2]) < 0.2  # vertical force: static
    plateau = _plateau(standing)
    forces = [_force_error(standing, e, plateau) for e in (standing.dynamic, standing.static,
                                                           standing.fused)]
    assert forces[2] <= 0.85 * forces[0]
    assert forces[2] <= forces[1]


def test_the_fused_variant_runs_end_to_end(standing):
    """``estimate --variant fused`` beside dynamic: accel runs once, the push is found."""
    from virtualskin.pipeline.estimate import estimate

    results = estimate(standing.dataset, ("dynamic", "fused"), log=None)
    fused = results[1]
    assert fused.events is not None and fused.estimates is not None
    assert fused.variant == "fused" and list(fused.events["link"]) == ["torso_link"]
    accel_runs = [run for result in results for run in result.runs if run.stage == "accel"]
    assert len({run.key for run in accel_runs}) == 1
    stages = {run.stage for run in fused.runs}
    assert "wrench-fused" in stages and "wrench" not in stages
    truth = np.asarray(pd.read_parquet(standing.dataset / "signals.parquet")[
        ["truth.fx", "truth.fy", "truth.fz"]])
    on = _plateau(standing)
    error = {}
    for result in results:
        assert result.estimates is not None
        force = result.estimates[["fx", "fy", "fz"]].to_numpy(dtype=float)
        error[result.variant] = np.median(np.linalg.norm(force[on] - truth[on], axis=1))
    assert error["fused"] <= 0.85 * error["dynamic"]


# =========================================================================== weights
def test_weights_are_shares_in_0_1(motion, standing):
    for run in (motion, standing):
        weight = run.fusion.weight
        assert np.all(np.isfinite(weight)) and weight.min() >= 0.0 and weight.max() <= 1.0
        assert np.all(run.fusion.accel_variance >= 0.0)


def _synthetic(seed: int = 3):
    """Residual errors with a known answer: c common white noise, u a correlated
    acceleration error (σ 0.5), s an inertial term that is 0 for the first 5 s and then a
    2 Hz sine of amplitude 3 (rows 3: only; rows 0:3 stay below the force-free threshold)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 10.0, 1e-3)
    n, nv = len(t), 8
    c = rng.normal(0.0, 0.2, (n, nv))
    kernel = np.ones(50) / np.sqrt(50)  # moving sum: correlated over 50 samples, σ 0.5
    u = np.stack([np.convolve(rng.normal(0.0, 0.5, n), kernel, mode="same") for _ in range(nv)],
                 axis=1)
    s = np.zeros((n, nv))
    s[:, 3:] = np.where(t >= 5.0, 3.0 * np.sin(2 * np.pi * 2.0 * t), 0.0)[:, None]
    return t, c + u, c - s, s, u


@pytest.mark.parametrize("rule", sorted(fu.RULES))
def test_known_answer_weights_follow_the_motion(rule):
    t, dynamic, static, _, _ = _synthetic()
    params = fu.FusedParams(rule=rule, wrench=replace(fu.FusedParams().wrench, tare_s=None))
    fusion = fu.fuse(t, dynamic, static, params)
    assert fusion.force_free.all()
    still, moving = (t > 0.5) & (t < 4.5), t > 5.5
    # at rest the static residual is exact but for c: weight near 0; in motion (s² = 4.5
    # against u² = 0.25) near s²/(s² + u²) = 0.95
    assert np.mean(fusion.weight[still][:, 3:]) < 0.15
    assert 0.85 < np.mean(fusion.weight[moving][:, 3:]) <= 1.0
    for rows in (still, moving):  # the truth is 0: every residual is its error
        fused_ms = np.mean(fusion.delta_E[rows] ** 2, axis=0)
        best = np.minimum(np.mean(dynamic[rows] ** 2, axis=0), np.mean(static[rows] ** 2, axis=0))
        assert np.all(fused_ms <= 1.08**2 * best)  # the noise of the weights
    if rule == "motion":  # σ_u² recovered from the force-free samples (0.25), each row to
        # the noise of ⟨s u⟩ over 10 s (about 200 independent samples of u)
        assert np.mean(fusion.accel_variance) == pytest.approx(0.25, rel=0.15)
        np.testing.assert_allclose(fusion.accel_variance, 0.25, rtol=0.5)


def test_quiet_windows_interpolate_across_a_contact():
    t, dynamic, static, _, _ = _synthetic()
    contact = (t >= 6.0) & (t < 8.0)
    dynamic = dynamic.copy()
    static = static.copy()
    dynamic[contact, 0] += 20.0  # a 20 N force on the base rows
    static[contact, 0] += 20.0
    params = fu.FusedParams(rule="quiet-windows",
                            wrench=replace(fu.FusedParams().wrench, tare_s=None))
    fusion = fu.fuse(t, dynamic, static, params)
    guard_s = params.wrench.noise.guard_s
    guard = (t >= 6.0 - guard_s + 0.05) & (t < 8.0 + guard_s - 0.05)
    assert not fusion.force_free[guard].any()
    assert fusion.force_free[(t < 5.5) | (t > 8.5)].all()
    inside = (t >= 6.5) & (t < 7.5)  # windows with no force-free sample: interpolated
    assert 0.8 < np.mean(fusion.weight[inside][:, 3:]) <= 1.0


def test_force_free_rule_and_window_mean():
    t = np.arange(0.0, 2.0, 0.01)
    force = np.zeros((len(t), 3))
    force[(t >= 1.0) & (t < 1.2), 2] = 10.0
    quiet = fu.force_free(t, force, 3.0, smooth_s=0.0, guard_s=0.305)
    np.testing.assert_array_equal(quiet, (t < 0.695) | (t > 1.495))
    # averaged over 0.1 s (11 samples), the force reaches 3 N from 0.98 s to 1.21 s
    smoothed = fu.force_free(t, force, 3.0, smooth_s=0.1, guard_s=0.305)
    np.testing.assert_array_equal(smoothed, (t < 0.675) | (t > 1.515))
    mean, count = fu.window_mean(t, np.arange(len(t), dtype=float), 0.1)
    assert count[100] == 11 and mean[100] == pytest.approx(100.0)
    assert count[0] == 6 and mean[0] == pytest.approx(2.5)


# =========================================================================== bad input
@pytest.mark.parametrize(("field", "value", "message"), [
    ("rule", "best", "rules: motion, quiet-windows"),
    ("window_s", 0.0, "window_s"),
    ("window_s", float("nan"), "window_s"),
    ("smooth_s", -0.1, "smooth_s"),
    ("smooth_s", float("inf"), "smooth_s"),
    ("min_quiet_share", 0.0, "min_quiet_share"),
    ("min_quiet_share", 1.5, "min_quiet_share"),
])
def test_bad_parameters_are_one_clear_error(field, value, message):
    with pytest.raises(PipelineError, match=message):
        fu.FusedParams(**{field: value})


def test_the_posture_model_is_refused():
    from virtualskin.pipeline.stages.posture import BaselineParams

    wrench = replace(fu.FusedParams().wrench, baseline=BaselineParams(posture="base-parameters"))
    with pytest.raises(PipelineError, match="does not take the posture model"):
        fu.FusedParams(wrench=wrench)


def test_no_force_free_sample_and_no_tare_is_an_error():
    t = np.arange(0.0, 2.0, 1e-3)
    loud = np.zeros((len(t), 8))
    loud[:, 2] = 30.0 + 100.0 * t  # a force all along, growing by 100 N/s
    params = fu.FusedParams(wrench=replace(fu.FusedParams().wrench, tare_s=None))
    with pytest.raises(PipelineError, match="force-free samples"):
        fu.fuse(t, loud, loud, params)
    # with a tare, its window is taken as force-free (what wrench assumes; the tared force
    # crosses zero within it, too briefly for the guard)
    fusion = fu.fuse(t, loud, loud, fu.FusedParams())
    np.testing.assert_array_equal(fusion.force_free, t < t[0] + 0.5)


def test_a_robot_without_foot_sensors_is_refused(motion):
    from virtualskin.models.robot import RobotModel

    _, signals, state, accel, terms = motion.objects
    with pytest.raises(PipelineError, match="needs an F/T sensor at every foot"):
        fu.fused_residual(RobotModel.load("g1-stock"), signals, state, accel, fu.FusedParams(),
                          terms)
