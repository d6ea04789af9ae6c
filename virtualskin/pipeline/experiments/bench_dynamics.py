"""Per-sample timings of the dynamics kernels for ``vskin bench``: the floor and the accel solvers.

- ``floor_us_per_sample``: what a plain per-sample Python loop of the textbook quantities costs
  (``crba`` + ``nonLinearEffects`` + ``computeJointJacobians`` + one ``getJointJacobian``
  per searched link): the yardstick the batched pipeline is compared with.
- ``accel_numpy_us_per_sample`` / ``accel_dense_us_per_sample`` / ``accel_cvxpy_us_per_sample``:
  the same ``accel`` problem solved by the default solver (``solve_numpy``: the Schur
  complement on the base, compiled), by its reference (``solve_dense``: the dense batched
  normal equations) and by cvxpy + Clarabel (parameterized once, re-solved per sample).
- ``fast_over_reference``: the fast paths of ``accel``, ``state`` and ``wrench`` against
  their references, interleaved in one process (docs/performance.md, "accel, state, wrench").

Every function takes configurations ``q`` (N, nq) and velocities ``v`` (N, nv) and times
``n`` samples (cycling through the given ones), returning microseconds per sample.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin

from virtualskin.models.conventions import FloatArray
from virtualskin.pipeline import dynamics as dyn
from virtualskin.pipeline.stages import accel as ac

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel


def _cycle(x: FloatArray, n: int) -> FloatArray:
    reps = -(-n // x.shape[0])
    return np.ascontiguousarray(np.tile(x, (reps, 1))[:n])


def floor_us_per_sample(robot: RobotModel, q: FloatArray, v: FloatArray, n: int) -> float:
    """The floor: crba + nonLinearEffects + computeJointJacobians + getJointJacobian per link."""
    return floor_times(robot, q, v, n)[0]


def floor_times(robot: RobotModel, q: FloatArray, v: FloatArray, n: int) -> tuple[float, float]:
    """The floor's wall-clock and CPU (``time.process_time``) µs per sample, one run."""
    q, v = _cycle(q, n), _cycle(v, n)
    model, data = robot.model, robot.model.createData()
    joints = [robot.link(name).joint_id for name in robot.search_links]
    local = pin.ReferenceFrame.LOCAL
    start, start_cpu = time.perf_counter(), time.process_time()
    for k in range(n):
        pin.crba(model, data, q[k])
        pin.nonLinearEffects(model, data, q[k], v[k])
        pin.computeJointJacobians(model, data, q[k])
        for joint in joints:
            pin.getJointJacobian(model, data, joint, local)
    wall, cpu = time.perf_counter() - start, time.process_time() - start_cpu
    return wall / n * 1e6, cpu / n * 1e6


def bench_problem(robot: RobotModel, q: FloatArray, v: FloatArray, n: int,
                  params: ac.AccelParams | None = None, est: dyn.EstimatorModel | None = None
                  ) -> ac.AccelProblem:
    """An ``accel`` problem over ``n`` samples of (q, v): gravity-only readings, feet in
    stance. ``est``: the estimator model (built when not given)."""
    params = params or ac.AccelParams()
    q, v = _cycle(q, n), _cycle(v, n)
    nj = robot.nv - 6
    rng = np.random.default_rng(0)
    measurements = ac.Measurements(
        imu_acc=np.tile([0.0, 0.0, 9.81], (n, 1)) + rng.normal(size=(n, 3)) * 0.05,
        gyro_rate=rng.normal(size=(n, 3)) * 0.1, joint_acc=rng.normal(size=(n, nj)),
        contact=np.ones((n, len(robot.config.contacts)), dtype=bool))
    ft = np.zeros((n, len(robot.config.ft_sensors), 6))
    ft[:, :, 2] = robot.mass * 9.81 / max(len(robot.config.ft_sensors), 1)
    weights = ac.row_weights(params, 0.002, 13)
    return ac.build_problem(robot, q, v, np.zeros((n, nj)), ft, measurements, weights, est=est)


def accel_build_us_per_sample(robot: RobotModel, q: FloatArray, v: FloatArray, n: int) -> float:
    """Building the ``accel`` blocks (kinematics loop, numpy), per sample."""
    est = dyn.estimator_model(robot)
    bench_problem(robot, q, v, 2, est=est)  # warm up: first imports
    start = time.perf_counter()
    bench_problem(robot, q, v, n, est=est)
    return (time.perf_counter() - start) / n * 1e6


def accel_numpy_us_per_sample(robot: RobotModel, q: FloatArray, v: FloatArray, n: int) -> float:
    """The batched numpy solver on an ``accel`` problem of ``n`` samples (solve only)."""
    problem = bench_problem(robot, q, v, n)
    ac.solve_numpy(bench_problem(robot, q, v, 2))  # warm up
    start = time.perf_counter()
    ac.solve_numpy(problem)
    return (time.perf_counter() - start) / n * 1e6


def accel_dense_us_per_sample(robot: RobotModel, q: FloatArray, v: FloatArray, n: int) -> float:
    """The reference solver (``solve_dense``, dense normal equations) on the same problem."""
    problem = bench_problem(robot, q, v, n)
    ac.solve_dense(bench_problem(robot, q, v, 2))  # warm up
    start = time.perf_counter()
    ac.solve_dense(problem)
    return (time.perf_counter() - start) / n * 1e6


def _best(functions: dict[str, Callable[[], object]], repeats: int, n: int
          ) -> dict[str, tuple[float, float]]:
    """Best wall-clock and best CPU µs per sample of each function, run interleaved."""
    wall = dict.fromkeys(functions, float("inf"))
    cpu = dict.fromkeys(functions, float("inf"))
    for _ in range(repeats):
        for name, function in functions.items():
            start, start_cpu = time.perf_counter(), time.process_time()
            function()
            wall[name] = min(wall[name], (time.perf_counter() - start) / n * 1e6)
            cpu[name] = min(cpu[name], (time.process_time() - start_cpu) / n * 1e6)
    return {name: (wall[name], cpu[name]) for name in functions}


def fast_over_reference(robot: RobotModel, n: int = 2000, repeats: int = 7
                        ) -> dict[str, dict[str, float]]:
    """Each fast path of ``accel``, ``state`` and ``wrench`` and its reference, on ``n``
    samples of a still robot pushed on a forearm (``synthetic_dataset``, 500 Hz, as ``vskin
    bench``), best of ``repeats`` interleaved runs: per pair the µs per sample (wall-clock
    and CPU) and ``ratio`` (reference / fast, wall-clock).

    Pairs: ``accel_solve`` (``solve_dense`` / ``solve_numpy`` on the stage's own problem),
    ``accel_derivative`` (``savgol_derivative_reference`` / ``savgol_derivative`` of the
    gyro and joint velocities),
    ``accel_stage`` (``run_accel`` with the frame terms given, i.e. without the Pinocchio
    loop P1's kernel replaces; its reference adds the solves' and derivatives' differences),
    ``state_odometry`` (the stance mask alone with the F/T rotations by Pinocchio's loop, as
    the stage ran before / the whole stage, its rotations by the compiled chain),
    ``state_kinematics`` (``relative_kinematics`` / ``batched_relative_kinematics`` of the
    kinematics source's frames), ``wrench_jacobians``
    (the residual's F/T Jacobians copied and contracted / viewed and contracted).
    """
    from virtualskin.pipeline.experiments import synthetic_dataset as syn
    from virtualskin.pipeline.stages import stance
    from virtualskin.pipeline.stages import state as st
    from virtualskin.pipeline.stages import wrench as wr

    rate = 500.0
    q0 = syn.standing_configuration(robot, seed=1)
    link = "left_elbow_link" if "left_elbow_link" in robot.search_links else robot.search_links[-1]
    duration = n / rate
    push = syn.inward_push(robot, link, q0, 30.0, start=0.05 * duration, end=0.95 * duration,
                           seed=2, ramp=0.05)
    frame = syn.static_push_dataset(robot, [push], q0, duration=duration, rate_hz=rate)
    signals = dyn.signals_from_frame(robot, frame)
    state = st.run_state(robot, signals, st.StateParams())
    est = dyn.estimator_model(robot)
    params = ac.AccelParams()
    terms = dyn.StateTerms(est, state.q, state.v)
    full = terms.frames(with_mass="eom" in ac.row_weights(params, 0.002, 13))

    class Given(dyn.StateTerms):
        """The run's frame terms, computed once before the clock starts."""

        def frames(self, *, with_mass: bool = False) -> dyn.FrameTerms:
            return full

    given = Given(est, state.q, state.v)
    dt = dyn.sample_period(signals.t)
    window = ac.derivative_window(dt, params.derivative_window_s, params.derivative_polyorder,
                                  signals.n_samples)
    accel = ac.run_accel(robot, signals, state, params, given)
    measurements = ac.measurements_from_signals(signals, accel.contact, dt, window,
                                                params.derivative_polyorder)
    problem = ac.build_problem(robot, state.q, state.v, signals.tau_joints, signals.ft,
                               measurements, ac.row_weights(params, dt, window), terms=full,
                               est=est)
    rates = np.concatenate([signals.imu_gyro, signals.dq_joints], axis=1)
    R_world_base = dyn.R_world_base_of(state.q)
    kinematic_frames = (robot.imu_frame_id, *robot.ft_frame_ids, *robot.contact_frame_ids)
    ft_index = full.index(robot.ft_frame_ids)
    times = _best({
        "accel_solve_reference": lambda: ac.solve_dense(problem),
        "accel_solve_fast": lambda: ac.solve_numpy(problem),
        "accel_stage_fast": lambda: ac.run_accel(robot, signals, state, params, given),
        "accel_derivative_reference": lambda: ac.savgol_derivative_reference(
            rates, dt, window, params.derivative_polyorder),
        "accel_derivative_fast": lambda: ac.savgol_derivative(
            rates, dt, window, params.derivative_polyorder),
        "state_odometry_reference": lambda: stance.stance_mask(stance.StanceInputs(
            robot, signals, R_world_base, 20.0), stance.StanceParams()),
        "state_odometry_fast": lambda: st.run_state(robot, signals, st.StateParams()),
        "state_kinematics_reference": lambda: st.relative_kinematics(
            robot, signals.q_joints, signals.dq_joints, kinematic_frames),
        "state_kinematics_fast": lambda: st.batched_relative_kinematics(
            robot, signals.q_joints, signals.dq_joints, kinematic_frames),
        "wrench_jacobians_reference": lambda: dyn.jacobian_transpose_wrench(
            full.jacobian[:, ft_index], signals.ft),
        "wrench_jacobians_fast": lambda: dyn.jacobian_transpose_wrench(
            wr.frame_jacobians(full, robot.ft_frame_ids), signals.ft),
    }, repeats, n)
    out: dict[str, dict[str, float]] = {}
    for pair in ("accel_solve", "accel_derivative", "state_odometry", "state_kinematics",
                 "wrench_jacobians"):
        (ref, ref_cpu), (fast, fast_cpu) = times[f"{pair}_reference"], times[f"{pair}_fast"]
        out[pair] = {"reference_us": ref, "fast_us": fast, "reference_cpu_us": ref_cpu,
                     "fast_cpu_us": fast_cpu, "ratio": ref / fast}
    stage, stage_cpu = times["accel_stage_fast"]
    solve = out["accel_solve"]
    derivative = out["accel_derivative"]
    reference = (stage + solve["reference_us"] - solve["fast_us"]
                 + derivative["reference_us"] - derivative["fast_us"])
    reference_cpu = (stage_cpu + solve["reference_cpu_us"] - solve["fast_cpu_us"]
                     + derivative["reference_cpu_us"] - derivative["fast_cpu_us"])
    out["accel_stage"] = {"reference_us": reference, "fast_us": stage,
                          "reference_cpu_us": reference_cpu, "fast_cpu_us": stage_cpu,
                          "ratio": reference / stage}
    return out


def accel_cvxpy_us_per_sample(robot: RobotModel, q: FloatArray, v: FloatArray, n: int) -> float:
    """cvxpy + Clarabel on the same problem: compiled once with Parameters, re-solved per sample.

    The one-off compilation is excluded; ``n`` of a few hundred samples is plenty.
    """
    problem = bench_problem(robot, q, v, n)
    A0, _, _ = problem.stacked(0)
    solver = ac.CvxpySolver(A0.shape[0], problem.nv)
    solver.solve(*problem.stacked(0))  # compile
    dense = [problem.stacked(k) for k in range(n)]
    start = time.perf_counter()
    for A, b, w in dense:
        solver.solve(A, b, w)
    return (time.perf_counter() - start) / n * 1e6
