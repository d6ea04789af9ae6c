"""Joint friction and torque-constant identification: least squares on the force-free equation of motion.

Without external force, every sample of a log obeys (docs/identify.md, "Joint friction and
torque constant")

    RNEA(q, v, a) = [0; scale ⊙ τ_m − offset − coulomb ⊙ sign_smooth(dq) − viscous ⊙ dq] + Σ_s J_sᵀ w_s

with ``w_s`` the unknown wrenches of the supports: the stance feet of a standing robot, or
the weld of a hanging one (on the base rows only). The fit keeps the rows no support's
wrench reaches (``free_rows``: every joint row of a hanging robot; the waist and arm rows of
a standing G1), the same rows at every sample, so that filtering commutes with the
selection; what is left is linear in the four parameters of every joint. The model's
inertia is trusted: the scale is confounded with mass (docs/identify.md says how much).
Both sides are filtered alike: the accelerations carry the ``accel`` stage's derivative
kernel ``K`` (``filters.derivative_kernel``), so the measured terms get ``K`` too, then one
zero-phase low-pass (``filters.lowpass``) goes on every column.

``fit_joints`` works on arrays (``JointSeries``); ``identify_joints_dataset`` on a dataset,
what ``vskin identify --joints`` runs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from itertools import pairwise
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from virtualskin.data.dataset import Dataset, load_dataset, robot_entry
from virtualskin.errors import PipelineError
from virtualskin.models.conventions import (
    FloatArray,
    matrix_to_quat_wxyz,
    quat_wxyz_to_matrix,
    quat_wxyz_to_xyzw,
)
from virtualskin.models.joints import DEFAULT_SIGN_VELOCITY, PARAMETERS, JointCalibration, sign_smooth
from virtualskin.models.robot import RobotModel
from virtualskin.pipeline import dynamics as dyn
from virtualskin.pipeline.identify.filters import convolve_time, decimated_kernel, lowpass
from virtualskin.pipeline.identify.run import resolve_window
from virtualskin.pipeline.identify.series import acceleration_kernel
from virtualskin.pipeline.stages import accel as accel_stage
from virtualskin.pipeline.stages import state as state_stage

if TYPE_CHECKING:
    from virtualskin.pipeline.dynamics import Signals

SUPPORTS: tuple[str, ...] = ("auto", "feet", "weld")
"""``feet``: every contact of the robot config carries an unknown wrench (a standing log);
``weld``: the base is welded (a hanging log: the base rows are dropped); ``auto``: ``weld``
when the log says so or its IMU is still (``support_of``), else ``feet``."""
OFFSET, COULOMB, VISCOUS, SCALE = range(4)
STICK_SHARE = 0.01
"""A joint's row is left out of the fit where more than this share of its filter window is
slower than ``stick_speed`` (its friction there is anything within ±Coulomb)."""


@dataclass(frozen=True)
class JointIdentifyParams:
    """Parameters of ``fit_joints`` (defaults: those of ``vskin identify --joints``).

    ``sign_velocity`` [rad/s]: of ``sign_smooth``. ``lowpass_hz`` [Hz]: the zero-phase low-pass
    of both sides (None: off). ``max_samples``: samples of the fit grid (the log is
    decimated to at most this many after filtering). ``support``: one of ``SUPPORTS``.
    ``stick_speed`` [rad/s]: a joint's row is left out where its filter window holds more
    than ``STICK_SHARE`` of samples slower than this (stiction). ``min_independence``: a
    parameter whose unit-norm column keeps less than this fraction of its norm once the
    other columns are projected out is not identifiable. ``min_speed`` [rad/s] and
    ``min_direction_fraction``: Coulomb and viscous need the joint's RMS speed above
    ``min_speed`` and, in each direction, this fraction of the samples faster than
    ``3 sign_velocity``. ``max_scale_std``: a scale whose 1σ exceeds this is not identifiable.
    ``max_relative_std``: a Coulomb or viscous coefficient whose 1σ exceeds this fraction of
    the larger of its value and its prior is not identifiable.
    """

    sign_velocity: float = DEFAULT_SIGN_VELOCITY
    stick_speed: float = 0.05
    lowpass_hz: float | None = 4.0
    max_samples: int = 3000
    support: str = "auto"
    min_independence: float = 0.02
    min_speed: float = 0.05
    min_direction_fraction: float = 0.05
    max_scale_std: float = 0.03
    max_relative_std: float = 0.5

    def __post_init__(self) -> None:
        if self.support not in SUPPORTS:
            raise PipelineError(f"support '{self.support}' is not one of: {', '.join(SUPPORTS)}")
        for name in ("sign_velocity", "min_independence", "min_speed", "max_scale_std", "max_relative_std"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise PipelineError(f"{name} must be a positive number, got {value}")
        if self.max_samples < 10:
            raise PipelineError(f"max_samples must be ≥ 10, got {self.max_samples}")


class JointSeries(NamedTuple):
    """What the fit reads from a log: ``t`` (N,) [s]; ``q`` (N, nq), ``v`` (N, nv), ``a`` (N, nv)
    in Pinocchio's convention (``a`` carries ``kernel`` when it is not None); ``tau_m`` (N, nj)
    measured joint torques [N·m]; ``support``: ``feet`` or ``weld``; ``kernel``: the filter
    ``K`` the accelerations carry (at the period of ``t``), None for exact accelerations."""

    t: FloatArray
    q: FloatArray
    v: FloatArray
    a: FloatArray
    tau_m: FloatArray
    support: str
    kernel: FloatArray | None = None

    @property
    def dq(self) -> FloatArray:
        return np.asarray(self.v[:, 6:])

    def select(self, mask: NDArray[np.bool_]) -> JointSeries:
        return self._replace(t=self.t[mask], q=self.q[mask], v=self.v[mask], a=self.a[mask],
                             tau_m=self.tau_m[mask])


@dataclass(frozen=True)
class JointFit:
    """What ``fit_joints`` found. ``calibration``: the fitted ``JointCalibration``;
    ``independence`` (nj, 4): per parameter the fraction of its unit-norm column left once the
    others are projected out (NaN: not fitted); ``rms_speed`` (nj,) [rad/s];
    ``reasons``: why each unidentifiable parameter is (``{joint: {parameter: reason}}``);
    ``residual_rms_before`` / ``_after``: RMS of the fitted rows with the priors and with the
    fit [N·m]; ``sigma_inflation``: the residual's integrated autocorrelation
    time in grid samples (the white-noise covariance is multiplied by it); ``support``;
    ``n_samples``: grid samples; ``rows_per_sample``: fitted rows per sample (``free_rows``)."""

    calibration: JointCalibration
    independence: FloatArray
    rms_speed: FloatArray
    reasons: dict[str, dict[str, str]]
    residual_rms_before: float
    residual_rms_after: float
    sigma_inflation: float
    support: str
    n_samples: int
    rows_per_sample: int
    notes: tuple[str, ...] = ()


# --------------------------------------------------------------------------- series
def _base_orientation(robot: RobotModel, signals: Signals) -> FloatArray:
    """``R_WB`` (N, 3, 3) from the IMU orientation and the encoders (``R_WB = R_WS R_BSᵀ``)."""
    R_rel, _, _ = state_stage.relative_kinematics(robot, signals.q_joints, signals.dq_joints,
                                                  (robot.imu_frame_id,))
    return np.asarray(quat_wxyz_to_matrix(signals.imu_quat_wxyz) @ np.swapaxes(R_rel[:, 0], 1, 2))


def mean_rotation(R: FloatArray) -> FloatArray:
    """The rotation (3, 3) nearest to the mean of ``R`` (N, 3, 3) (chordal mean, by SVD)."""
    u, _, vt = np.linalg.svd(np.mean(R, axis=0))
    d = np.sign(np.linalg.det(u @ vt))
    return np.asarray(u @ np.diag([1.0, 1.0, d]) @ vt)


def support_of(meta: Mapping[str, Any], signals: Signals) -> str:
    """``weld`` for a log whose base is welded, else ``feet``: ``meta.json`` saying so
    (``support`` = ``weld``; the simulator's ``truth_joints.base`` = ``welded``; a
    ``scenario`` containing ``hanging``), or, failing that, an
    IMU at rest (gyro low-passed at 1 Hz below 0.003 rad/s RMS and the accelerometer's
    low-passed spread below 0.02 m/s² on every axis) while a joint moves."""
    said = str(meta.get("support", "")).lower()
    if said in ("weld", "feet"):
        return said
    truth = meta.get("truth_joints")
    if isinstance(truth, Mapping) and truth.get("base") in ("welded", "free"):
        return "weld" if truth["base"] == "welded" else "feet"
    simulation = meta.get("simulation")
    scenario = meta.get("scenario") or (simulation.get("scenario") if isinstance(simulation, Mapping) else "")
    if "hanging" in str(scenario or "").lower():
        return "weld"
    dt = dyn.sample_period(signals.t)
    gyro = lowpass(signals.imu_gyro, dt, 1.0)
    acc = lowpass(signals.imu_acc, dt, 1.0)
    still = (float(np.sqrt(np.mean(gyro ** 2))) < 3e-3 and float(np.max(np.std(acc, axis=0))) < 0.02)
    moving = float(np.max(np.sqrt(np.mean(signals.dq_joints ** 2, axis=0)))) > 0.05
    return "weld" if still and moving else "feet"


def joint_series(robot: RobotModel, signals: Signals, support: str) -> JointSeries:
    """The fit's inputs from a log's signals, for a ``feet`` or ``weld`` support.

    ``feet``: the ``state`` stage, then the ``accel`` stage without its equation-of-motion
    rows (``sigma_eom=None``, kinematic: IMU, differentiated gyro and joint velocities,
    stance contacts), the accelerometer first filtered by the derivative kernel ``K`` so
    every row describes ``K * a`` (as ``series.residual_series``). ``weld``: the base at
    rest; joint accelerations from the ``accel`` stage's
    Savitzky–Golay derivative of the joint velocities (which carries ``K``). The welded base
    does not turn, so its orientation is the mean of the IMU's over the log (``mean_rotation``:
    the IMU's noise and drift stay out of the gravity torques).
    """
    accel_params = accel_stage.AccelParams(sigma_eom=None)
    kernel = acceleration_kernel(signals.t, accel_params)
    if support == "weld":
        n = signals.n_samples
        R_world_base = np.broadcast_to(mean_rotation(_base_orientation(robot, signals)), (n, 3, 3))
        q = np.concatenate([np.zeros((n, 3)), quat_wxyz_to_xyzw(matrix_to_quat_wxyz(R_world_base)),
                            signals.q_joints], axis=1)
        v = np.concatenate([np.zeros((n, 6)), signals.dq_joints], axis=1)
        dt = dyn.sample_period(signals.t)
        window = accel_stage.derivative_window(dt, accel_params.derivative_window_s,
                                               accel_params.derivative_polyorder, n)
        ddq = accel_stage.savgol_derivative(signals.dq_joints, dt, window, accel_params.derivative_polyorder)
        a = np.concatenate([np.zeros((n, 6)), ddq], axis=1)
        return JointSeries(signals.t, q, v, a, signals.tau_joints, "weld", kernel)
    if support != "feet":
        raise PipelineError(f"support '{support}' is not one of: feet, weld")
    state = state_stage.run_state(robot, signals, state_stage.StateParams())
    filtered = replace(signals, imu_acc=convolve_time(signals.imu_acc, kernel))
    accel = accel_stage.run_accel(robot, filtered, state, accel_params)
    return JointSeries(signals.t, state.q, state.v, accel.a, signals.tau_joints, "feet", kernel)


# --------------------------------------------------------------------------- the fit
class _Grid(NamedTuple):
    """The fit's samples: ``samples`` (K,) indices into the log; ``target`` (K, m) RNEA on the
    ``m`` rows no support reaches (``free_rows``); ``features`` (K, m, nj, 4) per-joint columns
    [−1, −sign, −dq, τ_m] (filtered);
    ``instrument`` (K, m, nj): the
    scale columns' instruments, the model's joint torques (``RNEA`` on the rows)."""

    samples: NDArray[np.int64]
    target: FloatArray
    features: FloatArray
    instrument: FloatArray


def free_rows(robot: RobotModel, support: str) -> NDArray[np.int64]:
    """The rows of the equation of motion (DoF indices) that no support's wrench reaches:
    ``weld``, every joint row (the weld acts on the base rows); ``feet``, the rows of the
    joints that support no contact frame (on the G1: the waist and the arms), where
    ``RNEA_j = τ_j`` holds without knowing the feet's wrenches."""
    if support == "weld":
        return np.arange(6, robot.nv, dtype=np.int64)
    model = robot.model
    reached: set[int] = set()
    for frame in robot.contact_frame_ids:
        for joint in model.supports[model.frames[frame].parentJoint]:
            reached.update(range(int(model.idx_vs[joint]), int(model.idx_vs[joint]) + int(model.nvs[joint])))
    return np.array([row for row in range(6, robot.nv) if row not in reached], dtype=np.int64)


def _filtered(x: FloatArray, kernel: FloatArray | None, dt: float, lowpass_hz: float | None) -> FloatArray:
    """``lowpass(K * x)``: what every measured term gets (``K``: None for none)."""
    if kernel is not None:
        x = convolve_time(x, kernel)
    return lowpass(x, dt, lowpass_hz)


def _build_grid(robot: RobotModel, series: JointSeries, params: JointIdentifyParams, pre: int) -> _Grid:
    """Filter both sides, keep every ``pre``-th sample and the rows no support reaches.

    The rows are the same at every sample, so the filters commute with the selection and the
    filtered equation holds exactly (up to ``M(q)`` varying across the filter's width).
    """
    model = robot.model
    data = model.createData()
    n, nv = len(series.t), model.nv
    dt = dyn.sample_period(series.t)
    index = np.arange(0, n, pre, dtype=np.int64)
    kernel_grid = None if series.kernel is None else decimated_kernel(series.kernel, pre)
    rows = free_rows(robot, series.support)
    if rows.size == 0:
        raise PipelineError(f"the supports' wrenches ({series.support}) reach every row of {robot.name}'s "
                            "equation of motion: nothing is left to identify joints from")
    # measured side at the full rate: K then the low-pass, then taken on the grid
    dq = series.dq[:, rows - 6]
    measured = np.stack([np.ones_like(dq), sign_smooth(dq, params.sign_velocity), dq,
                         series.tau_m[:, rows - 6]], axis=2)  # PARAMETERS order
    measured = _filtered(measured, series.kernel, dt, params.lowpass_hz)[index]
    measured[:, :, :SCALE] *= -1.0
    # a row whose filter window holds a slow sample (stiction: friction anywhere within ±Coulomb)
    # is left out: the share of slow samples in the window, filtered like the equation
    slow = _filtered((np.abs(dq) < params.stick_speed).astype(float), series.kernel, dt, params.lowpass_hz)
    moving_rows = (slow[index] <= STICK_SHARE).astype(float)
    k = len(index)
    moving = np.empty((k, nv))
    still = np.empty((k, nv))
    zero = np.zeros(nv)
    for i, sample in enumerate(index):
        q, v, a = series.q[sample], series.v[sample], series.a[sample]
        moving[i] = pin.rnea(model, data, q, v, a)
        still[i] = pin.rnea(model, data, q, v, zero)
    grid_dt = dt * pre

    def consistent(m: FloatArray, s: FloatArray) -> FloatArray:
        out = m - s + (s if kernel_grid is None else convolve_time(s, kernel_grid))
        return lowpass(out, grid_dt, params.lowpass_hz)

    target = consistent(moving[:, rows], still[:, rows])
    nj = nv - 6
    features = np.zeros((k, len(rows), nj, 4))
    features[:, np.arange(len(rows)), rows - 6, :] = measured * moving_rows[:, :, None]
    instrument = np.zeros((k, len(rows), nj))
    instrument[:, np.arange(len(rows)), rows - 6] = target * moving_rows
    return _Grid(index, target * moving_rows, features, instrument)


def _independence_from_gram(gram: FloatArray) -> FloatArray:
    """Per column of a design given by its Gram matrix ``AᵀA`` (p, p): the fraction of its
    norm orthogonal to the other columns (``1 / sqrt([(ÃᵀÃ)⁻¹]_ii)`` on unit-norm columns;
    0 for a zero column)."""
    d = np.sqrt(np.clip(np.diag(gram), 0.0, None))
    out = np.zeros(len(d))
    ok = d > 0
    if not np.any(ok):
        return out
    normed = gram[np.ix_(ok, ok)] / np.outer(d[ok], d[ok])
    evals, evecs = np.linalg.eigh(normed)
    floor = max(float(evals[-1]), 1e-300) * 1e-14
    out[ok] = 1.0 / np.sqrt(np.sum(evecs ** 2 / np.maximum(evals, floor), axis=1))
    return out


def _integrated_time(residual: FloatArray, max_lag: int) -> float:
    """Integrated autocorrelation time ``1 + 2 Σ ρ_k`` (≥ 1) of ``residual`` (K, m) along
    axis 0, rows pooled, summed up to the first lag whose correlation is ≤ 0."""
    r = residual - residual.mean(axis=0, keepdims=True)
    var = float(np.sum(r * r))
    if var <= 0:
        return 1.0
    total = 1.0
    for lag in range(1, min(max_lag, r.shape[0] - 1)):
        rho = float(np.sum(r[lag:] * r[:-lag])) / var
        if rho <= 0:
            break
        total += 2 * rho
    return total


class _Solution(NamedTuple):
    theta: FloatArray  # (nj, 4), the fitted or fixed values
    cov_diag: FloatArray  # (nj, 4) variance of each free one (0 for a fixed one)
    independence: FloatArray  # (nj, 4), NaN for a fixed one
    residual_rms: float
    inflation: float


def _denoised(grid: _Grid) -> FloatArray:
    """The scale columns (K, m, nj) with the sensor noise taken out: each joint's measured-torque
    column projected on its instruments, the model's torque and its own offset, sign and
    velocity columns (two-stage least squares; all on the joint's own rows)."""
    out = np.zeros(grid.instrument.shape)
    for j in range(grid.instrument.shape[2]):
        W = np.concatenate([grid.instrument[:, :, j, None], grid.features[:, :, j, :SCALE]], axis=2)
        W = W.reshape(-1, W.shape[2])
        a = grid.features[:, :, j, SCALE].reshape(-1)
        norms = np.linalg.norm(W, axis=0)
        if not np.any(norms > 0):
            continue
        W = W[:, norms > 0] / norms[norms > 0]
        coef, *_ = np.linalg.lstsq(W, a, rcond=None)
        out[:, :, j] = (W @ coef).reshape(out.shape[:2])
    return out


def _solve(grid: _Grid, free: NDArray[np.bool_], prior: FloatArray) -> _Solution:
    """Two-stage least squares of the free parameters (``free`` (nj, 4)), the others at
    ``prior`` (nj, 4).

    The scale's column is the measured torque, noise included: plain least squares would
    shrink the scale by ``noise² / (noise² + signal²)`` of what the other columns leave of it
    (errors in variables; 10 % on a wrist). So the fit runs on the column as its instruments
    explain it (``_denoised``: the model's torque and the joint's friction columns, correlated
    with the signal and not with the sensor noise), the residual on the measured one. The
    covariance is ``σ² τ (DᵀD)⁻¹``: the residual's σ, inflated by its correlation time ``τ``
    in samples (``_integrated_time``; the rows are low-passed, hence correlated).
    """
    k, m, nj, _ = grid.features.shape
    features = grid.features.reshape(k * m, nj * 4)
    design = np.array(grid.features, copy=True)
    design[..., SCALE] = _denoised(grid)
    design = design.reshape(k * m, nj * 4)
    flat_free = free.reshape(-1)
    b = grid.target.reshape(k * m) - features[:, ~flat_free] @ prior.reshape(-1)[~flat_free]
    A, D = features[:, flat_free], design[:, flat_free]
    if A.shape[1] == 0:
        rms = float(np.sqrt(np.mean(b ** 2)))
        return _Solution(prior.copy(), np.zeros((nj, 4)), np.full((nj, 4), np.nan), rms, 1.0)
    scale = np.linalg.norm(D, axis=0)
    scale[scale == 0] = 1.0
    Ds = D / scale
    x_s, *_ = np.linalg.lstsq(Ds, b, rcond=None)
    x = x_s / scale
    residual = A @ x - b
    dof = max(len(b) - A.shape[1], 1)
    sigma2 = float(residual @ residual) / dof
    inflation = _integrated_time(residual.reshape(k, m), max_lag=max(k // 4, 2))
    gram = Ds.T @ Ds
    var = sigma2 * inflation * np.diag(np.linalg.pinv(gram, rcond=1e-12, hermitian=True)) / scale ** 2
    theta = prior.copy().reshape(-1)
    theta[flat_free] = x
    cov_diag = np.zeros(nj * 4)
    cov_diag[flat_free] = var
    ind = np.full(nj * 4, np.nan)
    ind[flat_free] = _independence_from_gram(gram)
    return _Solution(theta.reshape(nj, 4), cov_diag.reshape(nj, 4), ind.reshape(nj, 4),
                     float(np.sqrt(np.mean(residual ** 2))), inflation)


def _unidentified(solution: _Solution, free: NDArray[np.bool_], prior: FloatArray,
                  params: JointIdentifyParams, kinds: tuple[int, ...]) -> dict[tuple[int, int], str]:
    """The free parameters of ``kinds`` (``PARAMETERS`` indices) that ``solution`` cannot
    identify, with the reason: a column collinear with the others (``min_independence``) or
    a 1σ too large (``max_scale_std``; ``max_relative_std`` of the larger of value and prior)."""
    std = np.sqrt(solution.cov_diag)
    out: dict[tuple[int, int], str] = {}
    for j, p in zip(*np.nonzero(free), strict=True):
        j, p = int(j), int(p)
        if p not in kinds:
            continue
        independence = solution.independence[j, p]
        if independence < params.min_independence:
            out[(j, p)] = f"collinear with other columns (independence {independence:.2g})"
        elif p == SCALE and std[j, p] > params.max_scale_std:
            out[(j, p)] = f"1σ {std[j, p]:.2g} above {params.max_scale_std:g}"
        elif p in (COULOMB, VISCOUS):
            size = max(abs(float(solution.theta[j, p])), abs(float(prior[j, p])), 1e-9)
            if std[j, p] > params.max_relative_std * size:
                out[(j, p)] = f"1σ {std[j, p]:.2g} above {params.max_relative_std:g} × {size:.2g}"
    return out


def _concatenate(grids: Sequence[_Grid]) -> _Grid:
    """One grid from several segments' (their samples one after the other)."""
    return _Grid(np.concatenate([g.samples for g in grids]), np.concatenate([g.target for g in grids]),
                 np.concatenate([g.features for g in grids]), np.concatenate([g.instrument for g in grids]))


def fit_joints(robot: RobotModel, series: JointSeries | Sequence[JointSeries],
               params: JointIdentifyParams = JointIdentifyParams(),
               *, prior: JointCalibration | None = None, meta: Mapping[str, Any] | None = None) -> JointFit:
    """Per-joint offset, Coulomb, viscous and scale from a force-free log (module docstring).

    ``prior``: the values kept for what the motion cannot identify and their 1σ (default:
    ``JointCalibration.prior(robot)``, the config's ``[joint_torque]``). Three passes: all
    free; then unexercised joints' friction and collinear columns (``min_independence``)
    fixed at the prior; then parameters whose 1σ is too large (``max_scale_std``,
    ``max_relative_std``) fixed too. ``meta``: provenance written with the calibration.
    """
    nj = robot.nv - 6
    segments = [series] if isinstance(series, JointSeries) else list(series)
    for segment in segments:
        if segment.tau_m.shape != (len(segment.t), nj):
            raise PipelineError(f"tau_m must be (N, {nj}), got {segment.tau_m.shape}")
    total = sum(len(segment.t) for segment in segments)
    if total < 50:
        raise PipelineError(f"{total} samples are too few to identify joints (at least 50)")
    if len({segment.support for segment in segments}) != 1:
        raise PipelineError("the segments of one fit must share their support")
    prior = (prior or JointCalibration.prior(robot, params.sign_velocity)).for_robot(robot)
    prior_values = prior.values.copy()
    names = robot.joint_names
    dq = np.concatenate([segment.dq for segment in segments])
    rms_speed = np.sqrt(np.mean(dq ** 2, axis=0))
    fast = 3 * params.sign_velocity
    both_ways = (np.minimum(np.mean(dq > fast, axis=0), np.mean(dq < -fast, axis=0))
                 >= params.min_direction_fraction)
    exercised = (rms_speed >= params.min_speed) & both_ways
    reasons: dict[str, dict[str, str]] = {}

    def mark(j: int, p: int, reason: str) -> None:
        reasons.setdefault(names[j], {}).setdefault(PARAMETERS[p], reason)

    pre = max(1, math.ceil(total / params.max_samples))
    grid = _concatenate([_build_grid(robot, segment, params, pre) for segment in segments])
    free = np.ones((nj, 4), dtype=bool)
    # a joint whose row the supports' wrenches reach cannot be identified at all
    kept = set((free_rows(robot, segments[0].support) - 6).tolist())
    for joint in range(nj):
        if joint not in kept:
            free[joint] = False
            for p in range(4):
                mark(joint, p, "the supports' unknown wrenches reach this joint's row")
    for j in np.flatnonzero(~exercised):
        for p in (COULOMB, VISCOUS):
            if free[j, p]:
                free[j, p] = False
                mark(int(j), p, f"not exercised (RMS speed {rms_speed[j]:.3g} rad/s, or one direction "
                           "too rarely)")
    # a joint never faster than stick_speed has no row left (its torque is anything within ±Coulomb)
    rows_left = np.sum(grid.features[:, :, :, OFFSET] ** 2, axis=(0, 1))
    for j in np.flatnonzero(rows_left == 0):
        for p in range(4):
            if free[j, p]:
                free[j, p] = False
                mark(int(j), p, f"never faster than {params.stick_speed:g} rad/s long enough (stiction)")
    base = _solve(grid, np.zeros_like(free), prior_values)
    solution = _solve(grid, free, prior_values)
    # the scale first: a joint whose torque is mostly its own friction confounds scale and
    # friction; with the scale fixed, friction is identified in the drive's units
    for kinds in ((SCALE,), (OFFSET, COULOMB, VISCOUS)):
        for _ in range(3):
            drop = _unidentified(solution, free, prior_values, params, kinds)
            if not drop:
                break
            for (joint, parameter), reason in drop.items():
                free[joint, parameter] = False
                mark(joint, parameter, reason)
            solution = _solve(grid, free, prior_values)
    std = np.sqrt(solution.cov_diag)
    std = np.where(free, std, prior.std)
    support = segments[0].support
    fit_meta = {"support": support, "samples": len(grid.samples),
                "rows_per_sample": int(grid.target.shape[1]), "lowpass_hz": params.lowpass_hz or 0.0,
                "stick_speed": params.stick_speed, "residual_rms_before": base.residual_rms,
                "residual_rms_after": solution.residual_rms, "sigma_inflation": solution.inflation,
                "window": [float(segments[0].t[0]), float(segments[-1].t[-1])],
                "segments": len(segments)} | dict(meta or {})
    calibration = JointCalibration(robot.name, tuple(names), solution.theta, std, free,
                                   params.sign_velocity, fit_meta)
    notes = []
    if support == "feet":
        notes.append("standing log: the feet's wrenches are unknown and reach the base and leg rows, "
                     "so the leg joints keep their prior (use a hanging log for them)")
    return JointFit(calibration, solution.independence, rms_speed, reasons, base.residual_rms,
                    solution.residual_rms, solution.inflation, support, len(grid.samples),
                    int(grid.target.shape[1]), tuple(notes))


# --------------------------------------------------------------------------- datasets
@dataclass(frozen=True)
class JointIdentifyResult:
    """What ``identify_joints_dataset`` found: the fit, the simulator's truth when the
    dataset's ``meta.json`` has ``truth_joints`` (``{joint: {coulomb_nm, viscous_nms,
    scale}}``), and the dataset's name."""

    fit: JointFit
    truth: dict[str, dict[str, float]] | None
    dataset: str
    errors: dict[str, dict[str, float]] = field(default_factory=dict)


def truth_joints(meta: Mapping[str, Any]) -> dict[str, dict[str, float]] | None:
    """The simulated joints' friction and scale (``meta["truth_joints"]``, with or without
    its ``joints`` level), None when the dataset has none."""
    raw = meta.get("truth_joints") or (meta.get("truth") or {}).get("joints")
    if not raw:
        return None
    if isinstance(raw, Mapping) and isinstance(raw.get("joints"), Mapping):
        raw = raw["joints"]
    if not isinstance(raw, Mapping):
        return None
    return {str(name): {key: float(value) for key, value in entry.items()
                        if isinstance(value, int | float) and not isinstance(value, bool)}
            for name, entry in raw.items() if isinstance(entry, Mapping)}


def errors_against_truth(calibration: JointCalibration, truth: Mapping[str, Mapping[str, float]]
                         ) -> dict[str, dict[str, float]]:
    """Relative errors ``estimate / truth − 1`` of Coulomb, viscous and scale per joint
    (``coulomb``, ``viscous``, ``scale``; a truth of 0 gives the absolute error instead)."""
    out: dict[str, dict[str, float]] = {}
    keys = {"coulomb": "coulomb_nm", "viscous": "viscous_nms", "scale": "scale"}
    for i, name in enumerate(calibration.joints):
        if name not in truth:
            continue
        row = {}
        for parameter, key in keys.items():
            if key not in truth[name]:
                continue
            true = truth[name][key]
            est = float(calibration.values[i, PARAMETERS.index(parameter)])
            row[parameter] = est / true - 1.0 if abs(true) > 1e-12 else est - true
        out[name] = row
    return out


MIN_SEGMENT_S = 1.0
"""[s] Stretches between the log's gaps shorter than this are left out of the fit."""


def segments_of(t: FloatArray, gap: float = 1.5, min_s: float = MIN_SEGMENT_S) -> list[slice]:
    """The stretches of ``t`` (N,) [s] between gaps (a period above ``gap`` × the median),
    each at least ``min_s`` long: the filters run within a stretch."""
    dt = np.diff(np.asarray(t, dtype=float))
    if dt.size == 0:
        return []
    cuts = np.flatnonzero(dt > gap * float(np.median(dt))) + 1
    bounds = [0, *cuts.tolist(), len(t)]
    return [slice(a, b) for a, b in pairwise(bounds)
            if b - a >= 2 and t[b - 1] - t[a] >= min_s]


def slice_signals(signals: Signals, part: slice, *, uniform: bool = False) -> Signals:
    """The samples ``part`` of ``signals``; ``uniform``: their times replaced by a uniform
    grid at the median period from the first (a stretch between gaps whose stamps jitter,
    e.g. receive times, is taken as sampled uniformly: the filters count samples)."""
    base = None if signals.base is None else {k: v[part] for k, v in signals.base.items()}
    t = signals.t[part]
    if uniform and len(t) > 1:
        t = t[0] + np.arange(len(t)) * float(np.median(np.diff(t)))
    return replace(signals, t=t, q_joints=signals.q_joints[part],
                   dq_joints=signals.dq_joints[part], tau_joints=signals.tau_joints[part],
                   ft=signals.ft[part], imu_acc=signals.imu_acc[part], imu_gyro=signals.imu_gyro[part],
                   imu_quat_wxyz=signals.imu_quat_wxyz[part], base=base)


def identify_joints_dataset(dataset: Dataset | str | Path, *, robot: RobotModel | str | None = None,
                            window: tuple[float | None, float | None] | None = None,
                            params: JointIdentifyParams = JointIdentifyParams()) -> JointIdentifyResult:
    """Identify the joints of a force-free calibration log (``vskin identify --joints``).

    ``dataset``: a folder or a loaded ``Dataset``; ``robot``: a model, name or config path
    (None: the one ``meta.json`` names); ``window``: the time span [s] (None on a side: open).
    """
    data = dataset if isinstance(dataset, Dataset) else load_dataset(dataset)
    name = str(data.path) if isinstance(dataset, Dataset) else str(dataset)
    model = robot if isinstance(robot, RobotModel) else RobotModel.load(robot or robot_entry(data.meta))
    signals = dyn.signals_from_frame(model, data.signals)
    t0, t1 = resolve_window(window, signals.t)
    inside = np.flatnonzero((signals.t >= t0 - 1e-12) & (signals.t <= t1 + 1e-12))
    if len(inside) < 50:
        raise PipelineError(f"window {t0:g}:{t1:g} s holds {len(inside)} samples; at least 50 needed")
    signals = slice_signals(signals, slice(int(inside[0]), int(inside[-1]) + 1))
    support = params.support if params.support != "auto" else support_of(data.meta, signals)
    segments = [joint_series(model, slice_signals(signals, part, uniform=True), support)
                for part in segments_of(signals.t)]
    if not segments:
        raise PipelineError(f"dataset {name} has no stretch of {MIN_SEGMENT_S:g} s without a gap")
    fit = fit_joints(model, segments, params, meta={"dataset": name})
    truth = truth_joints(data.meta)
    errors = errors_against_truth(fit.calibration, truth) if truth else {}
    return JointIdentifyResult(fit, truth, name, errors)
