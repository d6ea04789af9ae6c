"""The fast paths of accel and state against their references (to 1e-9).

accel: the Schur complement on the base (compiled) against the dense normal equations, the
Savitzky–Golay derivative against scipy's over the whole log;
state: the compiled base-relative kinematics against Pinocchio's loop (the wrench residual's
tests are in test_wrench_fast.py).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tests.pipeline import mujoco_truth as mt
from virtualskin.errors import PipelineError
from virtualskin.models.conventions import quat_normalize, quat_wxyz_to_matrix
from virtualskin.pipeline import dynamics as dyn
from virtualskin.pipeline.experiments import bench_dynamics as bd
from virtualskin.pipeline.experiments import synthetic_dataset as syn
from virtualskin.pipeline.stages import accel as ac
from virtualskin.pipeline.stages import stance
from virtualskin.pipeline.stages import state as st
from virtualskin.pipeline.stages.state import StateParams, run_state

TOLERANCE = 1e-9
"""Relative agreement per sample, ``‖a_fast − a_dense‖ / ‖a_dense‖``."""


def _relative(fast, dense):
    return np.linalg.norm(fast - dense, axis=1) / np.linalg.norm(dense, axis=1)


@pytest.fixture(scope="module")
def bench(g1):
    """The bench's problem on varied configurations and velocities (300 samples)."""
    rng = np.random.default_rng(5)
    q = np.tile(syn.standing_configuration(g1, seed=1), (30, 1))
    q[:, 7:] += rng.normal(size=(30, g1.nv - 6)) * 0.2
    v = rng.normal(size=(30, g1.nv)) * 0.5
    return bd.bench_problem(g1, q, v, 300)


def _layout(problem):
    """``schur_layout`` with ``D`` given, which must be the layout it reads from the blocks."""
    diagonal, _ = ac._identity_terms(problem)
    layout = ac.schur_layout(problem, diagonal)
    read = ac.schur_layout(problem)
    assert (layout is None) == (read is None)
    if layout is not None:
        assert layout.coupled.tolist() == read.coupled.tolist()
        assert layout.n_joints == read.n_joints
    return layout


def test_schur_splits_the_g1_problem_by_foot(bench):
    layout = _layout(bench)
    assert layout is not None  # the fast path runs: the test below is not dense vs dense
    assert layout.n_joints == 12 and len(layout.coupled) == 18  # two legs, then the base
    assert layout.row_ptr.tolist() == [0, 6, 12] and layout.col_ptr.tolist() == [0, 6, 12]
    assert sorted(layout.coupled.tolist()) == ac.coupled_columns(bench).tolist()


def _scanned(problem):
    """``problem`` without the blocks' ``support`` hints: ``schur_layout`` scans every sample."""
    return replace(problem, blocks=tuple(replace(blk, support=None) for blk in problem.blocks))


@pytest.mark.parametrize("name", ["g1", "talos", "icub"])
def test_support_hints_are_exact_and_give_the_scanned_layout(robots, name):
    """The frame Jacobians are exactly zero outside their blocks' ``support``, and the layout
    from the hints is the one the scan of every sample finds (the same solution bits)."""
    robot = robots[name]
    rng = np.random.default_rng(3)
    q = np.tile(syn.standing_configuration(robot, seed=1), (8, 1))
    q[:, 7:] += rng.normal(size=(8, robot.nv - 6)) * 0.2
    problem = bd.bench_problem(robot, q, rng.normal(size=(8, robot.nv)) * 0.5, 16)
    hinted = [blk for blk in problem.blocks if blk.support is not None]
    assert len(hinted) >= len(robot.config.contacts)
    for blk in hinted:
        assert not blk.A[:, :, ~blk.support].any()  # a superset of the nonzero columns
    hint, scan = _layout(problem), _layout(_scanned(problem))
    for field in ("coupled", "row_ptr", "col_ptr"):
        np.testing.assert_array_equal(getattr(hint, field), getattr(scan, field))
    assert (hint.n_joints, hint.m, hint.m_joint) == (scan.n_joints, scan.m, scan.m_joint)
    for (k, local, at, place), (k_, local_, at_, place_) in zip(hint.rows, scan.rows,
                                                                strict=True):
        assert k == k_ and np.array_equal(place, place_)
        support = problem.blocks[k].support
        keep = np.ones(len(local_), dtype=bool) if support is None else support[local_]
        np.testing.assert_array_equal(local, local_[keep])  # the hint's zeros not scattered
        np.testing.assert_array_equal(at, at_[keep])
    np.testing.assert_array_equal(ac.solve_numpy(problem), ac.solve_numpy(_scanned(problem)))
    blk = hinted[0]  # a weight not finite: √w × 0 is not 0, every column scattered
    weight = blk.weight.copy()
    weight[2, 0] = np.inf
    infinite = replace(problem, blocks=tuple(replace(b, weight=weight) if b is blk else b
                                             for b in problem.blocks))
    k = next(i for i, b in enumerate(problem.blocks) if b is blk)
    rows = {row[0]: row[1] for row in _layout(infinite).rows}
    scanned_rows = {row[0]: row[1] for row in scan.rows}
    np.testing.assert_array_equal(rows[k], scanned_rows[k])


def test_fast_solve_equals_the_dense_normal_equations_on_the_bench_problem(bench):
    fast, dense = ac.solve_numpy(bench), ac.solve_dense(bench)
    assert _relative(fast, dense).max() < TOLERANCE


@pytest.mark.parametrize("name", ["talos", "icub"])  # three groups: the IMU off the base
def test_fast_solve_equals_the_dense_one_on_other_robots(robots, name):
    robot = robots[name]
    rng = np.random.default_rng(12)
    q = np.tile(syn.standing_configuration(robot, seed=1), (10, 1))
    q[:, 7:] += rng.normal(size=(10, robot.nv - 6)) * 0.2
    problem = bd.bench_problem(robot, q, rng.normal(size=(10, robot.nv)) * 0.5, 40)
    layout = _layout(problem)
    assert layout is not None and len(layout.row_ptr) - 1 == 3
    assert _relative(ac.solve_numpy(problem), ac.solve_dense(problem)).max() < TOLERANCE


def test_fast_solve_with_feet_lifted_and_chunks(g1, bench):
    """Contact rows weighted zero on some samples (a lifted foot), over several chunks."""
    n = bench.n_samples
    blocks = []
    for blk in bench.blocks:
        if blk.name.startswith("contact_"):
            weight = blk.weight.copy()
            off = np.arange(n) % (3 if blk.name.endswith(g1.config.contacts[0].name) else 5) == 0
            weight[off] = 0.0
            blk = replace(blk, weight=weight)
        blocks.append(blk)
    problem = replace(bench, blocks=tuple(blocks))
    fast = ac.solve_numpy(problem)
    assert _relative(fast, ac.solve_dense(problem)).max() < TOLERANCE
    assert _relative(fast, ac.solve_numpy(bench)).max() > 1e-6  # the weights mattered
    layout = ac.schur_layout(problem)
    chunked = np.full_like(fast, np.nan)
    assert ac.solve_schur(problem, layout, chunked, chunk=64)
    coupled = layout.coupled  # several chunks and a partial one: the same numbers
    np.testing.assert_array_equal(chunked[:, coupled], fast[:, coupled])
    for threads in (2, 3, 8):  # the chunks on threads: the same numbers
        threaded = np.full_like(fast, np.nan)
        assert ac.solve_schur(problem, layout, threaded, chunk=64, threads=threads)
        np.testing.assert_array_equal(threaded[:, coupled], fast[:, coupled])
    np.testing.assert_array_equal(ac.solve_numpy(problem, threads=2), fast)
    for chunk in (1, ac.SCHUR_LANES + 3):  # a sample alone in its lanes, partial packs
        alone = np.full_like(fast, np.nan)
        assert ac.solve_schur(problem, layout, alone, chunk=chunk)
        np.testing.assert_array_equal(alone[:, coupled], fast[:, coupled])


def test_identity_blocks_read_in_the_solve_are_summed_as_the_reference(bench):
    """A leg joint weighted zero in one sample (that column joins the base), then a second
    identity block over some joints: ``D`` and ``γ`` read from the blocks in the compiled
    solve, the dense solution."""
    rng = np.random.default_rng(9)
    n = bench.n_samples
    joints = bench.block("joints")
    weight = joints.weight.copy()
    weight[5, 3] = 0.0  # column 9, a leg joint
    zeroed = replace(bench, blocks=tuple(replace(blk, weight=weight) if blk is joints else blk
                                         for blk in bench.blocks))
    extra = ac.Block("extra", np.broadcast_to(np.eye(4), (n, 4, 4)), rng.normal(size=(n, 4)),
                     np.full((n, 4), 2.0), 16, identity=True)  # a leg's last joints, the waist
    doubled = replace(bench, blocks=(*bench.blocks, extra))
    for problem, base in ((zeroed, 7), (doubled, 6)):
        layout = _layout(problem)
        assert layout is not None and len(layout.coupled) - layout.n_joints == base
        fast = ac.solve_numpy(problem, threads=2)
        assert _relative(fast, ac.solve_dense(problem)).max() < TOLERANCE
    assert _relative(ac.solve_numpy(doubled), ac.solve_numpy(bench)).max() > 1e-6


def test_imu_terms_are_the_numpy_ones_bit_for_bit(g1):
    """The base-mounted IMU row's drift and gravity terms, compiled, against numpy's."""
    rng = np.random.default_rng(8)
    est = dyn.estimator_model(g1)
    v = rng.normal(size=(500, g1.nv)) * 2.0
    R = quat_wxyz_to_matrix(quat_normalize(rng.normal(size=(500, 4))))
    for r, R_BS in ((est.p_base_imu, est.R_base_imu), (rng.normal(size=3), R[0])):
        fast = ac.imu_terms(v, r, R_BS, R)
        reference = ac.imu_terms_reference(v, r, R_BS, R)
        for ours, theirs in zip(fast, reference, strict=True):
            np.testing.assert_array_equal(ours, theirs)


def test_with_the_eom_block_the_dense_solve_runs(g1):
    """``eom`` touches every column: no cheaper split, the dense solve (same numbers)."""
    rng = np.random.default_rng(6)
    q = np.tile(syn.standing_configuration(g1, seed=1), (4, 1))
    v = rng.normal(size=(4, g1.nv)) * 0.3
    problem = bd.bench_problem(g1, q, v, 8, params=ac.AccelParams(sigma_eom=10.0))
    assert _layout(problem) is None
    np.testing.assert_array_equal(ac.solve_numpy(problem), ac.solve_dense(problem))


def test_unobservable_base_is_the_same_error_and_nan_the_same_output(bench):
    n = bench.n_samples
    blind = []  # sample 7: no IMU, gyro or contact rows: the base is unobservable
    for blk in bench.blocks:
        if not blk.identity:
            weight = blk.weight.copy()
            weight[7] = 0.0
            blk = replace(blk, weight=weight)
        blind.append(blk)
    problem = replace(bench, blocks=tuple(blind))
    for solve in (ac.solve_dense, ac.solve_numpy):
        with pytest.raises(PipelineError, match="singular"):
            solve(problem)
    imu = bench.block("imu")
    b = imu.b.copy()
    b[11, 0] = np.nan  # a NaN reading: NaN where the reference has NaN, the rest equal
    problem = replace(bench, blocks=tuple(replace(blk, b=b) if blk is imu else blk
                                          for blk in bench.blocks))
    fast, dense = ac.solve_numpy(problem), ac.solve_dense(problem)
    np.testing.assert_array_equal(np.isnan(fast), np.isnan(dense))
    finite = np.isfinite(dense).all(axis=1)
    assert finite.sum() == n - 1
    assert _relative(fast[finite], dense[finite]).max() < TOLERANCE


def test_run_accel_on_a_simulated_log_equals_the_dense_solve(g1):
    """The stage's output on a MuJoCo log (a foot unloaded for 0.2 s) is the dense solution."""
    trajectory = mt.cached_trajectory(g1)
    signals = mt.signals_of(trajectory)
    ft = signals.ft.copy()
    ft[100:200, 0] = 0.0
    signals = replace(signals, ft=ft)
    state = run_state(g1, signals, StateParams())
    params = ac.AccelParams()
    terms = dyn.StateTerms(dyn.estimator_model(g1), state.q, state.v)
    accel = ac.run_accel(g1, signals, state, params, terms)
    assert not accel.contact[100:200, 0].any() and accel.contact[:100].all()
    dt = dyn.sample_period(signals.t)
    window = ac.derivative_window(dt, params.derivative_window_s, params.derivative_polyorder,
                                  signals.n_samples)
    measurements = ac.measurements_from_signals(signals, accel.contact, dt, window,
                                                params.derivative_polyorder)
    problem = ac.build_problem(g1, state.q, state.v, signals.tau_joints, signals.ft,
                               measurements, ac.row_weights(params, dt, window),
                               terms=terms.frames(), est=terms.est)
    assert _layout(problem) is not None
    dense = ac.solve_dense(problem)
    assert _relative(accel.a, dense).max() < TOLERANCE



@pytest.mark.parametrize(("n", "window", "polyorder"),
                         [(2000, 51, 2), (400, 13, 3), (120, 51, 2), (101, 51, 2), (60, 7, 1)])
def test_savgol_derivative_equals_scipy_over_the_whole_log(n, window, polyorder):
    """The compiled centre and scipy's end fits against ``savgol_filter`` on the whole log."""
    x = np.cumsum(np.random.default_rng(n).normal(size=(n, 5)), axis=0)
    fast = ac.savgol_derivative(x, 0.002, window, polyorder)
    reference = ac.savgol_derivative_reference(x, 0.002, window, polyorder)
    np.testing.assert_allclose(fast, reference, rtol=0, atol=1e-12 * np.abs(reference).max())


# --------------------------------------------------------------------------- state
@pytest.mark.parametrize("name", ["g1", "icub"])  # icub: RevoluteUnaligned joints too
def test_batched_relative_kinematics_equals_pinocchio(robots, name):
    robot = robots[name]
    rng = np.random.default_rng(8)
    nj = robot.nv - 6
    q_joints, dq_joints = rng.uniform(-1.5, 1.5, size=(40, nj)), rng.normal(size=(40, nj))
    frames = (robot.imu_frame_id, *robot.ft_frame_ids, *robot.contact_frame_ids)
    fast = st.batched_relative_kinematics(robot, q_joints, dq_joints, frames)
    assert fast is not None
    for got, want in zip(fast, st.relative_kinematics(robot, q_joints, dq_joints, frames),
                         strict=True):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    rotations = st.batched_relative_kinematics(robot, q_joints, None, robot.ft_frame_ids)
    assert rotations is not None
    np.testing.assert_allclose(rotations[0], stance._relative_rotations(
        robot, q_joints, robot.ft_frame_ids), rtol=0, atol=1e-12)
    assert not rotations[2].any()



def test_compiled_stance_integration_equals_the_python_loop():
    """Walking-like stance: both feet, one, flight, touch-downs on new anchors."""
    rng = np.random.default_rng(10)
    n = 400
    angles = np.cumsum(rng.normal(size=(n, 3)) * 0.01, axis=0)
    R = quat_wxyz_to_matrix(quat_normalize(np.concatenate([np.ones((n, 1)), 0.5 * angles],
                                                          axis=1)))
    t = np.arange(n) * 0.002
    p_base_contact = rng.normal(size=(n, 2, 3)) * 0.1 + np.array([[0, 0.1, -0.7], [0, -0.1, -0.7]])
    v_from_foot = rng.normal(size=(n, 2, 3)) * 0.2
    phase = (np.arange(n) // 37) % 4
    stance = np.stack([phase != 1, phase != 3], axis=1) & ~((np.arange(n) // 50) % 7 == 5)[:, None]
    assert (~stance.any(axis=1)).any() and (stance.sum(axis=1) == 1).any()
    fast = st._integrate_stance(t, R, p_base_contact, v_from_foot, stance, 0.02)
    reference = st._integrate_stance_reference(t, R, p_base_contact, v_from_foot, stance, 0.02)
    for got, want in zip(fast, reference, strict=True):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
