"""Joint friction and torque-constant identification: least squares on the force-free equation of motion.

Without external force, every sample of a log obeys (docs/identify.md, "Joint friction and
torque constant")

    RNEA(q, v, a) = [0; scale ⊙ τ_m − offset − coulomb ⊙ sign_smooth(dq) − viscous ⊙ dq] + Σ_s J_sᵀ w_s

with ``w_s`` the unknown wrenches of the supports: the stance feet of a standing robot, or
the weld of a hanging one (on the base rows only). The fit keeps the rows no support's
wrench reaches (``free_rows``: every joint row of a hanging robot; the waist and arm rows of
a standing G1), the same rows at every sample, so that filtering commutes with the
selection; what is left is linear in the four parameters of every joint and, optionally (``inertia_prior``),
in the ten inertial parameters of every body with a Gaussian prior around the model's.
Both sides are filtered alike: the accelerations carry the ``accel`` stage's derivative
kernel ``K`` (``filters.derivative_kernel``), so the measured terms get ``K`` too, then one
zero-phase low-pass (``filters.lowpass``) goes on every column.

``fit_joints`` works on arrays (``JointSeries``); ``identify_joints_dataset`` on a dataset,
what ``vskin identify --joints`` runs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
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
from virtualskin.models.joints import PARAMETERS, JointCalibration, sign_smooth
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


@dataclass(frozen=True)
class JointIdentifyParams:
    """Parameters of ``fit_joints`` (defaults: those of ``vskin identify --joints``).

    ``sign_velocity`` [rad/s]: of ``sign_smooth``. ``lowpass_hz`` [Hz]: the zero-phase low-pass
    of both sides (None: off). ``max_samples``: samples of the fit grid (the log is
    decimated to at most this many after filtering). ``support``: one of ``SUPPORTS``.
    ``inertia_prior``: relative 1σ of the model's inertial parameters (0: the model's
    inertia is trusted; > 0: every body's ten parameters are fitted alongside, with this
    Gaussian prior, so that mass uncertainty enters the scale's 1σ). ``min_independence``:
    a parameter whose unit-norm column keeps less than this fraction of its norm once the
    other columns are projected out is not identifiable. ``min_speed`` [rad/s] and
    ``min_direction_fraction``: Coulomb and viscous need the joint's RMS speed above
    ``min_speed`` and, in each direction, this fraction of the samples faster than
    ``3 sign_velocity``. ``max_scale_std``: a scale whose 1σ exceeds this is not identifiable.
    ``max_relative_std``: a Coulomb or viscous coefficient whose 1σ exceeds this fraction of
    the larger of its value and its prior is not identifiable.
    """

    sign_velocity: float = 0.02
    lowpass_hz: float | None = 4.0
    max_samples: int = 3000
    support: str = "auto"
    inertia_prior: float = 0.0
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
        if not (math.isfinite(self.inertia_prior) and self.inertia_prior >= 0):
            raise PipelineError(f"inertia_prior must be ≥ 0, got {self.inertia_prior}")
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
    ``residual_rms_before`` / ``_after``: RMS of the projected rows with the priors and the
    fit [N·m and N mixed]; ``sigma_inflation``: the residual's integrated autocorrelation
    time in grid samples (the white-noise covariance is multiplied by it); ``support``;
    ``n_samples``: grid samples; ``rows_per_sample``: projected rows per sample."""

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
    rest with the IMU's orientation; joint accelerations from the ``accel`` stage's
    Savitzky–Golay derivative of the joint velocities (which carries ``K``).
    """
    accel_params = accel_stage.AccelParams(sigma_eom=None)
    kernel = acceleration_kernel(signals.t, accel_params)
    if support == "weld":
        n = signals.n_samples
        R_world_base = _base_orientation(robot, signals)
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
    ``inertial`` (K, m, 10 nb) inertial regressor or None; ``instrument`` (K, m, nj): the
    scale columns' instruments, the model's joint torques (``RNEA`` on the rows)."""

    samples: NDArray[np.int64]
    target: FloatArray
    features: FloatArray
    inertial: FloatArray | None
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


def _build_grid(robot: RobotModel, series: JointSeries, params: JointIdentifyParams) -> _Grid:
    """Filter both sides, decimate to at most ``max_samples``, keep the rows no support reaches.

    The rows are the same at every sample, so the filters commute with the selection and the
    filtered equation holds exactly (up to ``M(q)`` varying across the filter's width).
    """
    model = robot.model
    data = model.createData()
    n, nv = len(series.t), model.nv
    dt = dyn.sample_period(series.t)
    pre = max(1, math.ceil(n / params.max_samples))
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
    k = len(index)
    moving = np.empty((k, nv))
    still = np.empty((k, nv))
    with_inertia = params.inertia_prior > 0
    nb = model.njoints - 1
    y_moving = np.empty((k, len(rows), 10 * nb)) if with_inertia else None
    y_still = np.empty((k, len(rows), 10 * nb)) if with_inertia else None
    zero = np.zeros(nv)
    for i, sample in enumerate(index):
        q, v, a = series.q[sample], series.v[sample], series.a[sample]
        moving[i] = pin.rnea(model, data, q, v, a)
        still[i] = pin.rnea(model, data, q, v, zero)
        if y_moving is not None and y_still is not None:
            y_moving[i] = pin.computeJointTorqueRegressor(model, data, q, v, a)[rows]
            y_still[i] = pin.computeJointTorqueRegressor(model, data, q, v, zero)[rows]
    grid_dt = dt * pre

    def consistent(m: FloatArray, s: FloatArray) -> FloatArray:
        out = m - s + (s if kernel_grid is None else convolve_time(s, kernel_grid))
        return lowpass(out, grid_dt, params.lowpass_hz)

    target = consistent(moving[:, rows], still[:, rows])
    inertial = None if y_moving is None or y_still is None else consistent(y_moving, y_still)
    nj = nv - 6
    features = np.zeros((k, len(rows), nj, 4))
    features[:, np.arange(len(rows)), rows - 6, :] = measured
    instrument = np.zeros((k, len(rows), nj))
    instrument[:, np.arange(len(rows)), rows - 6] = target
    return _Grid(index, target, features, inertial, instrument)


def _independence(A: FloatArray) -> FloatArray:
    """Per column of ``A`` (M, p): the fraction of its norm orthogonal to the other columns
    (``1 / sqrt([(ÃᵀÃ)⁻¹]_ii)`` on unit-norm columns; 0 for a zero column)."""
    norms = np.linalg.norm(A, axis=0)
    ok = norms > 0
    out = np.zeros(A.shape[1])
    if not np.any(ok):
        return out
    As = A[:, ok] / norms[ok]
    gram = As.T @ As
    evals, evecs = np.linalg.eigh(gram)
    floor = max(float(evals[-1]), 1e-300) * 1e-14
    inv_diag = np.sum(evecs ** 2 / np.maximum(evals, floor), axis=1)
    out[ok] = 1.0 / np.sqrt(inv_diag)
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


def _solve(grid: _Grid, free: NDArray[np.bool_], prior: FloatArray, inertia_std: FloatArray | None,
           sigma_hint: float | None) -> _Solution:
    """Instrumental-variable least squares of the free parameters (``free`` (nj, 4)), the others
    at ``prior`` (nj, 4); with ``inertia_std`` (10 nb,) [σ per parameter], the inertial
    corrections too, under a Gaussian prior of that width scaled to the residual's σ
    (``sigma_hint``).

    The scale's column is the measured torque, noise included: plain least squares would
    shrink the scale by ``noise² / (noise² + signal²)`` of what the other columns leave of it
    (errors in variables; 10 % on a wrist). Its instrument is the model's torque
    (``_Grid.instrument``), correlated with the signal and not with the sensor noise; every
    other column is its own instrument.
    """
    k, m, nj, _ = grid.features.shape
    features = grid.features.reshape(k * m, nj * 4)
    instruments = np.array(grid.features, copy=True)
    instruments[..., SCALE] = grid.instrument
    instruments = instruments.reshape(k * m, nj * 4)
    flat_free = free.reshape(-1)
    b = grid.target.reshape(k * m) - features[:, ~flat_free] @ prior.reshape(-1)[~flat_free]
    blocks_a, blocks_z = [features[:, flat_free]], [instruments[:, flat_free]]
    n_free = blocks_a[0].shape[1]
    prior_rows = None
    if inertia_std is not None and grid.inertial is not None:
        Y = grid.inertial.reshape(k * m, -1)
        used = np.flatnonzero((np.linalg.norm(Y, axis=0) > 0) & (inertia_std > 0))
        blocks_a.append(Y[:, used])
        blocks_z.append(Y[:, used])
        prior_rows = np.zeros((len(used), n_free + len(used)))
        diagonal = (np.arange(len(used)), n_free + np.arange(len(used)))
        prior_rows[diagonal] = (sigma_hint or 1.0) / inertia_std[used]
    A = np.concatenate(blocks_a, axis=1)
    Z = np.concatenate(blocks_z, axis=1)
    if A.shape[1] == 0:
        rms = float(np.sqrt(np.mean(b ** 2)))
        return _Solution(prior.copy(), np.zeros((nj, 4)), np.full((nj, 4), np.nan), rms, 1.0)
    scale = np.linalg.norm(Z, axis=0)
    if prior_rows is not None:
        scale = np.sqrt(scale ** 2 + np.sum(prior_rows ** 2, axis=0))
    scale[scale == 0] = 1.0
    As, Zs = A / scale, Z / scale
    normal = Zs.T @ As
    gram = Zs.T @ Zs
    if prior_rows is not None:
        P = prior_rows / scale
        normal = normal + P.T @ P
    normal_inv = np.linalg.pinv(normal, rcond=1e-12)
    x = normal_inv @ (Zs.T @ b) / scale
    residual = A @ x - b
    dof = max(len(b) - A.shape[1], 1)
    sigma2 = float(residual @ residual) / dof
    inflation = _integrated_time(residual.reshape(k, m), max_lag=max(k // 4, 2))
    if prior_rows is not None:  # posterior: the data's information (less its correlation) and the prior's
        cov_s = sigma2 * np.linalg.pinv(gram / inflation + P.T @ P, rcond=1e-12)
        design = np.concatenate([Zs, P])
    else:
        cov_s = sigma2 * inflation * normal_inv @ gram @ normal_inv.T
        design = Zs
    var = np.diag(cov_s) / scale ** 2
    independence = _independence(design)
    theta = prior.copy().reshape(-1)
    theta[flat_free] = x[:n_free]
    cov_diag = np.zeros(nj * 4)
    cov_diag[flat_free] = var[:n_free]
    ind = np.full(nj * 4, np.nan)
    ind[flat_free] = independence[:n_free]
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


def inertia_prior_std(robot: RobotModel, relative: float) -> FloatArray:
    """1σ (10 nb,) of every body's ten inertial parameters (Pinocchio's order) under a
    relative uncertainty ``relative``: ``relative × |π_i|``, with floors ``relative × m × 2 cm``
    for the first moments and ``relative × m × (2 cm)²`` for the inertia (a body's parameter
    that is zero in the model can still be wrong)."""
    out = []
    for body in range(1, robot.model.njoints):
        pi = np.asarray(robot.model.inertias[body].toDynamicParameters())
        mass = abs(float(pi[0]))
        floor = np.array([0.0, *[mass * 0.02] * 3, *[mass * 0.02 ** 2] * 6])
        out.append(relative * np.maximum(np.abs(pi), floor))
    return np.concatenate(out)


def fit_joints(robot: RobotModel, series: JointSeries, params: JointIdentifyParams = JointIdentifyParams(),
               *, prior: JointCalibration | None = None, meta: Mapping[str, Any] | None = None) -> JointFit:
    """Per-joint offset, Coulomb, viscous and scale from a force-free log (module docstring).

    ``prior``: the values kept for what the motion cannot identify and their 1σ (default:
    ``JointCalibration.prior(robot)``, the config's ``[joint_torque]``). Three passes: all
    free; then unexercised joints' friction and collinear columns (``min_independence``)
    fixed at the prior; then parameters whose 1σ is too large (``max_scale_std``,
    ``max_relative_std``) fixed too. ``meta``: provenance written with the calibration.
    """
    nj = robot.nv - 6
    if series.tau_m.shape != (len(series.t), nj):
        raise PipelineError(f"tau_m must be (N, {nj}), got {series.tau_m.shape}")
    if len(series.t) < 50:
        raise PipelineError(f"{len(series.t)} samples are too few to identify joints (at least 50)")
    prior = (prior or JointCalibration.prior(robot, params.sign_velocity)).for_robot(robot)
    prior_values = prior.values.copy()
    names = robot.joint_names
    dq = series.dq
    rms_speed = np.sqrt(np.mean(dq ** 2, axis=0))
    fast = 3 * params.sign_velocity
    both_ways = (np.minimum(np.mean(dq > fast, axis=0), np.mean(dq < -fast, axis=0))
                 >= params.min_direction_fraction)
    exercised = (rms_speed >= params.min_speed) & both_ways
    reasons: dict[str, dict[str, str]] = {}

    def mark(j: int, p: int, reason: str) -> None:
        reasons.setdefault(names[j], {}).setdefault(PARAMETERS[p], reason)

    grid = _build_grid(robot, series, params)
    inertia_std = inertia_prior_std(robot, params.inertia_prior) if params.inertia_prior > 0 else None
    free = np.ones((nj, 4), dtype=bool)
    # a joint no projected row reaches cannot be identified at all
    reach = np.sqrt(np.mean(np.sum(grid.features[:, :, :, OFFSET] ** 2, axis=1), axis=0))
    for j in np.flatnonzero(reach < 1e-6):
        for p in range(4):
            free[j, p] = False
            mark(int(j), p, "the supports' unknown wrenches reach this joint's row")
    for j in np.flatnonzero(~exercised):
        for p in (COULOMB, VISCOUS):
            if free[j, p]:
                free[j, p] = False
                mark(int(j), p, f"not exercised (RMS speed {rms_speed[j]:.3g} rad/s, or one direction "
                           "too rarely)")
    base = _solve(grid, np.zeros_like(free), prior_values, None, None)
    sigma_hint = base.residual_rms
    solution = _solve(grid, free, prior_values, inertia_std, sigma_hint)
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
            solution = _solve(grid, free, prior_values, inertia_std, sigma_hint)
    std = np.sqrt(solution.cov_diag)
    std = np.where(free, std, prior.std)
    fit_meta = {"support": series.support, "samples": len(grid.samples),
                "rows_per_sample": int(grid.target.shape[1]), "lowpass_hz": params.lowpass_hz or 0.0,
                "inertia_prior": params.inertia_prior, "residual_rms_before": base.residual_rms,
                "residual_rms_after": solution.residual_rms, "sigma_inflation": solution.inflation,
                "window": [float(series.t[0]), float(series.t[-1])]} | dict(meta or {})
    calibration = JointCalibration(robot.name, tuple(names), solution.theta, std, free,
                                   params.sign_velocity, fit_meta)
    notes = []
    if series.support == "feet":
        notes.append("standing log: the feet's wrenches are unknown and reach the base and leg rows, "
                     "so the leg joints keep their prior (use a hanging log for them)")
    return JointFit(calibration, solution.independence, rms_speed, reasons, base.residual_rms,
                    solution.residual_rms, solution.inflation, series.support, len(grid.samples),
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
    support = params.support if params.support != "auto" else support_of(data.meta, signals)
    series = joint_series(model, signals, support)
    mask = (series.t >= t0 - 1e-12) & (series.t <= t1 + 1e-12)
    if int(mask.sum()) < 50:
        raise PipelineError(f"window {t0:g}:{t1:g} s holds {int(mask.sum())} samples; at least 50 needed")
    series = series.select(mask)
    fit = fit_joints(model, series, params, meta={"dataset": name})
    truth = truth_joints(data.meta)
    errors = errors_against_truth(fit.calibration, truth) if truth else {}
    return JointIdentifyResult(fit, truth, name, errors)
