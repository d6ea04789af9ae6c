"""Payload identification: the ten inertial parameters of a rigid body fixed on a link, from δE.

The maths, as pure functions over arrays (the CLI reads datasets and writes files):

- A rigid payload fixed on link L adds to the inverse dynamics the generalized force
  ``φ = J_Lᵀ Y_L(v_L, a_L) π`` (``(nv,)``), where ``J_L`` is L's frame Jacobian in L's local
  frame, ``Y_L`` the ``6 × 10`` body regressor of Pinocchio (``[force; moment]`` in L's frame
  from L's local spatial velocity and its acceleration with gravity) and ``π`` the payload's
  ten dynamic parameters about L's frame origin, in L's axes, in Pinocchio's order
  ``[m, m c_x, m c_y, m c_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz]`` (``I`` about the ORIGIN of
  L's frame, not about the CoM).
- The robot model does not know the payload, so the untared residual of the equation of
  motion ``δE = RNEA(q, v, a) − τ − Σ J_cᵀ f_c`` is ``δE = −φ`` (plus noise and model
  error): the payload's generalized force is ``−δE``. This module fits ``φ = A π`` with
  ``A = J_Lᵀ Y_L`` stacked over time, on the rows of the DoFs that support L (the base and
  the joints between the base and L; the other rows of ``J_Lᵀ`` are identically zero).
- Solvers: ``ols``; ``wls`` (rows weighted by the inverse residual variance of their group:
  base force rows, base moment rows, each joint); ``lmi`` (the default): weighted least
  squares with the 4×4 pseudo-inertia ``J(π) ⪰ 0`` (Wensing, Kim & Slotine 2018), optionally
  inside a bounding box of the link frame (CoM in the box and, per axis, the slab condition
  ``tr(J Q_i) ≥ 0`` that holds when the whole mass lies between the box's faces), solved
  with cvxpy + Clarabel.
- Constant sensor biases (joint-torque offsets, F/T biases, accelerometer bias) are fitted
  alongside when asked (``IdentifyParams.biases``): offsets by demeaning the joint rows,
  the other bias columns (``bias_columns``) projected out, so the LMI sees ``π`` alone.
- Trust: condition number of the column-scaled regressor, parameter uncertainty (OLS
  covariance and a block bootstrap over time), residual RMS before/after on held-out time
  blocks (cross-fitted folds), and link selection by per-link fit residual with a
  bootstrap win rate.

Filters, "filter both sides" as in inverse-dynamics identification: the kinematic
accelerations are Savitzky–Golay derivatives (the ``accel`` stage, 0.1 s, order 2), i.e.
the true accelerations convolved with a kernel ``K`` (``derivative_kernel``), which shrinks
a sinusoid of angular frequency ω by about ``2.5e-4 s² ω²``. The measured torques and
wrenches are not differentiated, so ``residual_series`` filters them, the accelerometer and
the acceleration-free part of the regressor with the same ``K`` (``kernel_consistent``):
otherwise the robot's own ``M(q) (K * a − a)`` stays in δE and is read as payload inertia.
Then a zero-phase low-pass applied identically to every column of ``A`` and to ``−δE``
keeps ``φ = A π`` exact (it is linear in time), and removes the noise of differentiated
accelerations from both sides.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from virtualskin.errors import PipelineError
from virtualskin.models.conventions import FloatArray

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel

PARAM_NAMES: tuple[str, ...] = ("m", "mc_x", "mc_y", "mc_z", "I_xx", "I_xy", "I_yy", "I_xz", "I_yz", "I_zz")
"""Pinocchio's dynamic-parameter order; ``I_**`` about the link frame's origin [kg·m²]."""

INERTIA_ORDER: tuple[str, ...] = ("ixx", "iyy", "izz", "ixy", "ixz", "iyz")
"""Order of the six inertia components in files (URDF/MuJoCo ``fullinertia`` order)."""

METHODS: tuple[str, ...] = ("ols", "wls", "lmi")

IntArray = NDArray[np.int64]


# --------------------------------------------------------------------------- parameters
def params_from_inertial(mass: float, com_link: Sequence[float] | FloatArray,
                         inertia_com: Sequence[float] | FloatArray) -> FloatArray:
    """The ten dynamic parameters ``(10,)`` about the link origin of a body given by its inertial.

    ``mass`` [kg]; ``com_link``: (3,) CoM in the link frame [m]; ``inertia_com``: (6,)
    ``[ixx, iyy, izz, ixy, ixz, iyz]`` about the CoM in the link's axes [kg·m²].
    """
    c = np.asarray(com_link, dtype=float).reshape(3)
    inertia_c = inertia_matrix(np.asarray(inertia_com, dtype=float))
    inertia_o = inertia_c + mass * (float(c @ c) * np.eye(3) - np.outer(c, c))
    return np.array([mass, *(mass * c), inertia_o[0, 0], inertia_o[0, 1], inertia_o[1, 1],
                     inertia_o[0, 2], inertia_o[1, 2], inertia_o[2, 2]])


def inertial_from_params(params: FloatArray) -> tuple[float, FloatArray, FloatArray]:
    """Mass [kg], CoM ``(3,)`` in the link frame [m] and inertia about the CoM ``(6,)``
    ``[ixx, iyy, izz, ixy, ixz, iyz]`` [kg·m²] from the ten parameters about the link origin.

    A non-positive mass has no CoM: CoM and inertia are then NaN.
    """
    p = np.asarray(params, dtype=float).reshape(10)
    mass = float(p[0])
    if mass <= 0.0:
        return mass, np.full(3, np.nan), np.full(6, np.nan)
    c = p[1:4] / mass
    inertia_o = _inertia_origin_matrix(p)
    inertia_c = inertia_o - mass * (float(c @ c) * np.eye(3) - np.outer(c, c))
    return mass, c, inertia_vector(inertia_c)


def inertia_about_origin(params: FloatArray) -> FloatArray:
    """Inertia about the link origin ``(6,)`` ``[ixx, iyy, izz, ixy, ixz, iyz]`` [kg·m²]."""
    return inertia_vector(_inertia_origin_matrix(np.asarray(params, dtype=float)))


def inertia_matrix(inertia6: FloatArray) -> FloatArray:
    """Symmetric ``(3, 3)`` matrix from ``[ixx, iyy, izz, ixy, ixz, iyz]``."""
    ixx, iyy, izz, ixy, ixz, iyz = np.asarray(inertia6, dtype=float).reshape(6)
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


def inertia_vector(inertia33: FloatArray) -> FloatArray:
    """``[ixx, iyy, izz, ixy, ixz, iyz]`` ``(6,)`` from a ``(3, 3)`` matrix (upper triangle)."""
    m = np.asarray(inertia33, dtype=float)
    return np.array([m[0, 0], m[1, 1], m[2, 2], m[0, 1], m[0, 2], m[1, 2]])


def _inertia_origin_matrix(p: FloatArray) -> FloatArray:
    return np.array([[p[4], p[5], p[7]], [p[5], p[6], p[8]], [p[7], p[8], p[9]]])


def _pseudo_inertia_basis() -> FloatArray:
    """``E`` ``(10, 4, 4)`` with ``J(π) = Σ_k π_k E_k``."""
    basis = np.zeros((10, 4, 4))
    for k in range(10):
        e = np.zeros(10)
        e[k] = 1.0
        basis[k] = _pseudo_inertia_direct(e)
    return basis


def _pseudo_inertia_direct(p: FloatArray) -> FloatArray:
    inertia_o = _inertia_origin_matrix(p)
    sigma = 0.5 * np.trace(inertia_o) * np.eye(3) - inertia_o
    out = np.zeros((4, 4))
    out[:3, :3] = sigma
    out[:3, 3] = out[3, :3] = p[1:4]
    out[3, 3] = p[0]
    return out


def pseudo_inertia(params: FloatArray) -> FloatArray:
    """The 4×4 pseudo-inertia ``J = [[Σ, h], [hᵀ, m]]`` (``Σ = ½ tr(I) 1 − I``, ``h = m c``).

    ``J = ∫ [x; 1][x; 1]ᵀ dm`` over the body in the link frame: a mass distribution exists
    iff ``J ⪰ 0`` (Wensing, Kim & Slotine 2018). ``params``: (10,) in Pinocchio's order.
    """
    return _pseudo_inertia_direct(np.asarray(params, dtype=float).reshape(10))


def is_physically_consistent(params: FloatArray, tol: float = 0.0) -> bool:
    """Whether the smallest eigenvalue of the pseudo-inertia is ≥ ``-tol``."""
    return bool(np.linalg.eigvalsh(pseudo_inertia(params)).min() >= -tol)


@dataclass(frozen=True)
class Payload:
    """A rigid body fixed on ``link``: mass [kg], CoM (3,) in the link frame [m], inertia (6,)
    ``[ixx, iyy, izz, ixy, ixz, iyz]`` about the CoM in the link's axes [kg·m²]."""

    link: str
    mass: float
    com: tuple[float, float, float]
    inertia: tuple[float, float, float, float, float, float]

    @classmethod
    def from_params(cls, link: str, params: FloatArray) -> Payload:
        mass, com, inertia = inertial_from_params(params)
        return cls(link, mass, (float(com[0]), float(com[1]), float(com[2])),
                   tuple(float(x) for x in inertia))  # type: ignore[arg-type]

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> Payload:
        """From ``{"link", "mass", "com", "inertia"}`` (the ``/truth/payload`` JSON)."""
        try:
            com = [float(x) for x in values["com"]]
            inertia = [float(x) for x in values["inertia"]]
            if len(com) != 3 or len(inertia) != 6:
                raise ValueError("com needs 3 values and inertia 6")
            return cls(str(values["link"]), float(values["mass"]),
                       (com[0], com[1], com[2]), tuple(inertia))  # type: ignore[arg-type]
        except (KeyError, TypeError, ValueError) as err:
            raise PipelineError(f"payload description {dict(values)!r} is not valid: {err}") from err

    def params(self) -> FloatArray:
        """The ten parameters about the link origin, Pinocchio's order."""
        return params_from_inertial(self.mass, self.com, self.inertia)


class BoundingBox(NamedTuple):
    """An axis-aligned box in the link frame [m] that must contain the payload's mass."""

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]

    @classmethod
    def parse(cls, text: str) -> BoundingBox:
        """From ``"x0,x1,y0,y1,z0,z1"`` [m]."""
        try:
            values = [float(x) for x in text.split(",")]
        except ValueError as err:
            raise PipelineError(f"box '{text}' must be six numbers x0,x1,y0,y1,z0,z1 [m]") from err
        if len(values) != 6:
            raise PipelineError(f"box '{text}' must be six numbers x0,x1,y0,y1,z0,z1 [m], "
                                f"got {len(values)}")
        lower = (values[0], values[2], values[4])
        upper = (values[1], values[3], values[5])
        if any(hi <= lo for lo, hi in zip(lower, upper, strict=True)):
            raise PipelineError(f"box '{text}': each upper bound must exceed its lower bound")
        return cls(lower, upper)

    def contains(self, point: FloatArray, tol: float = 1e-9) -> bool:
        p = np.asarray(point, dtype=float)
        return bool(np.all(p >= np.array(self.lower) - tol) and np.all(p <= np.array(self.upper) + tol))

    def slab_matrices(self) -> FloatArray:
        """``Q_i`` ``(3, 4, 4)``: ``tr(J Q_i) = ∫ (r_i² − (x_i − c_i)²) dm ≥ 0`` for mass in the box."""
        lower, upper = np.array(self.lower), np.array(self.upper)
        centre, half = (lower + upper) / 2, (upper - lower) / 2
        out = np.zeros((3, 4, 4))
        for i in range(3):
            out[i, i, i] = -1.0
            out[i, i, 3] = out[i, 3, i] = centre[i]
            out[i, 3, 3] = half[i] ** 2 - centre[i] ** 2
        return out


# --------------------------------------------------------------------------- regressor
class LinkRegressor(NamedTuple):
    """The payload regressor of one link over time.

    ``rows``: (k,) DoF indices where ``J_Lᵀ`` can be non-zero (base and the joints above L).
    ``regressor``: (N, k, 10): generalized force [N, N·m] per unit parameter, so that the
    payload's generalized force on those rows is ``regressor @ π``.
    ``omega_link``: (N, 3) angular velocity of L in its own frame [rad/s] (excitation check).
    """

    link: str
    rows: IntArray
    regressor: FloatArray
    omega_link: FloatArray


def link_rows(robot: RobotModel, link: str) -> IntArray:
    """DoF indices ``(k,)`` that support ``link``: the free-flyer's 6 and each joint above it."""
    model = robot.model
    joint_id = robot.link(link).joint_id
    rows: list[int] = []
    for j in model.supports[joint_id]:
        if j == 0:
            continue
        start, width = int(model.idx_vs[j]), int(model.nvs[j])
        rows.extend(range(start, start + width))
    return np.array(sorted(rows), dtype=np.int64)


def link_regressors(robot: RobotModel, q: FloatArray, v: FloatArray, a: FloatArray,
                    links: Sequence[str]) -> dict[str, LinkRegressor]:
    """Payload regressors ``J_Lᵀ Y_L`` of several links over N samples, one RNEA per sample.

    ``q``: (N, nq), ``v``: (N, nv), ``a``: (N, nv) generalized positions, velocities and
    accelerations (Pinocchio conventions, ``a = v̇``). Gravity is the model's.
    """
    import pinocchio as pin

    q = np.atleast_2d(np.asarray(q, dtype=float))
    v = np.atleast_2d(np.asarray(v, dtype=float))
    a = np.atleast_2d(np.asarray(a, dtype=float))
    n = q.shape[0]
    if q.shape != (n, robot.nq) or v.shape != (n, robot.nv) or a.shape != (n, robot.nv):
        raise PipelineError(f"q, v, a must be (N, {robot.nq}), (N, {robot.nv}), (N, {robot.nv}); "
                            f"got {q.shape}, {v.shape}, {a.shape}")
    model = robot.model
    data = model.createData()
    frames = {name: robot.link(name).frame_id for name in links}
    rows = {name: link_rows(robot, name) for name in links}
    out_y = {name: np.empty((n, len(rows[name]), 10)) for name in links}
    out_w = {name: np.empty((n, 3)) for name in links}
    for i in range(n):
        pin.computeJointJacobians(model, data, q[i])
        pin.rnea(model, data, q[i], v[i], a[i])
        for name in links:
            fid = frames[name]
            Y = pin.frameBodyRegressor(model, data, fid)
            J = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL)[:, rows[name]]
            out_y[name][i] = J.T @ Y
            out_w[name][i] = J[3:6] @ v[i, rows[name]]
    return {name: LinkRegressor(name, rows[name], out_y[name], out_w[name]) for name in links}


def payload_generalized_force(regressor: LinkRegressor, params: FloatArray, nv: int) -> FloatArray:
    """The payload's generalized force ``(N, nv)`` on the robot's inverse dynamics (``= −δE``)."""
    out = np.zeros((regressor.regressor.shape[0], nv))
    out[:, regressor.rows] = regressor.regressor @ np.asarray(params, dtype=float)
    return out


def row_groups(rows: IntArray) -> IntArray:
    """Report group of each DoF row: 0 base force, 1 base moment, 2 joints."""
    rows = np.asarray(rows, dtype=np.int64)
    return np.where(rows < 3, 0, np.where(rows < 6, 1, 2)).astype(np.int64)


def weight_groups(rows: IntArray) -> IntArray:
    """WLS group of each DoF row: every row its own group (base axes differ in model error)."""
    return np.arange(len(np.asarray(rows)), dtype=np.int64)


# --------------------------------------------------------------------------- time handling
def lowpass(signal: FloatArray, dt: float, cutoff_hz: float | None) -> FloatArray:
    """Zero-phase Gaussian low-pass along axis 0 (linear: apply it to both sides of ``φ = A π``).

    ``dt``: sample period [s]; ``cutoff_hz``: −3 dB frequency [Hz], None or ≤ 0 to skip.
    Edges use the renormalized truncated kernel, still a linear map of the samples.
    """
    x = np.asarray(signal, dtype=float)
    if not cutoff_hz or cutoff_hz <= 0 or x.shape[0] < 3:
        return x
    # Gaussian magnitude exp(-(2π f σ)²/2) = 1/√2 at f = cutoff.
    sigma_s = math.sqrt(math.log(2.0)) / (2 * math.pi * cutoff_hz)
    sigma = sigma_s / dt
    if sigma < 0.3:
        return x
    half = math.ceil(4 * sigma)
    return convolve_time(x, np.exp(-0.5 * (np.arange(-half, half + 1) / sigma) ** 2))


def convolve_time(signal: FloatArray, kernel: FloatArray) -> FloatArray:
    """``signal`` (N, ...) convolved along axis 0 with a symmetric ``kernel`` (2h + 1,), renormalized.

    Output sample ``n`` is ``Σ_m kernel[h + m] x[n + m] / Σ_m kernel[h + m]`` over the offsets
    ``m`` that stay inside the log: a zero-phase weighted mean, linear in the samples, and
    unchanged by a constant (the edges renormalize the truncated kernel).
    """
    x = np.asarray(signal, dtype=float)
    kernel = np.asarray(kernel, dtype=float)
    if kernel.ndim != 1 or kernel.size % 2 == 0 or not np.allclose(kernel, kernel[::-1]):
        raise PipelineError(f"a time filter needs a symmetric kernel of odd length, got {kernel.size} taps")
    half = kernel.size // 2
    n = x.shape[0]
    if half == 0 or n == 0:
        return x
    # Linear (not circular) convolution by FFT: zero-pad by the kernel's half width.
    size = 1 << math.ceil(math.log2(n + 2 * half + 1))
    spectrum = np.fft.rfft(np.concatenate([kernel[half:], np.zeros(size - 2 * half - 1), kernel[:half]]))
    flat = x.reshape(n, -1)
    num = np.fft.irfft(np.fft.rfft(flat, n=size, axis=0) * spectrum[:, None], n=size, axis=0)[:n]
    den = np.fft.irfft(np.fft.rfft(np.ones(n), n=size) * spectrum, n=size)[:n]
    return np.asarray(num / den[:, None]).reshape(x.shape)


def derivative_kernel(dt: float, window: int, polyorder: int) -> FloatArray:
    """The filter ``K`` (window,) that the ``accel`` stage's derivative applies to the true rate.

    The centred Savitzky–Golay first derivative (``accel.savgol_derivative``; coefficients
    ``c_k``, ``k = −h..h``, ``Σ c_k = 0``, ``Σ k c_k dt = 1``) is, summed by parts,
    ``Σ_k c_k x_{n+k} = Σ_j K'_j (x_{n+j+1} − x_{n+j}) / dt`` with ``K'_j = −dt Σ_{k≤j} c_k``:
    a weighted mean (``Σ K' = 1``) of the true derivative over the half-sample offsets
    ``j + ½``. Averaging ``K'`` padded on the left and on the right puts it on whole
    samples: ``savgol_derivative(x) ≈ convolve_time(ẋ, K)`` up to ``dt² x⃛ / 8`` (relative
    error ~1e-5 at 1.5 Hz and 1 kHz, where ``savgol_derivative(x) − ẋ`` is ~2e-2), except
    within ``window // 2`` samples of the log's ends, where the derivative fits asymmetric
    windows. ``dt``: sample period [s]; ``window``, ``polyorder``: those of
    ``accel.derivative_window``. Returns ``K`` (window,), symmetric, summing to 1.
    """
    from scipy.signal import savgol_coeffs

    coeffs = savgol_coeffs(window, polyorder, deriv=1, delta=dt, use="dot")
    half_sample = -dt * np.cumsum(coeffs)[:-1]
    return np.asarray(0.5 * (np.concatenate([[0.0], half_sample]) + np.concatenate([half_sample, [0.0]])))


def decimated_kernel(kernel: FloatArray, pre: int) -> FloatArray:
    """``kernel`` (2h + 1,) for a signal kept every ``pre``-th sample: taps summed over ``pre``
    consecutive samples, centred (exact to ``O((pre dt)²)`` on smooth signals)."""
    kernel = np.asarray(kernel, dtype=float)
    if pre <= 1:
        return kernel
    half = kernel.size // 2
    half_out = (half + pre // 2) // pre
    offsets = np.arange(-half, half + 1)
    out = np.zeros(2 * half_out + 1)
    np.add.at(out, np.floor((offsets + pre // 2) / pre).astype(np.int64) + half_out, kernel)
    return 0.5 * (out + out[::-1])


def kernel_consistent(moving: FloatArray, still: FloatArray, kernel: FloatArray | None) -> FloatArray:
    """``moving − still + K * still``: the acceleration part as computed, the rest filtered by ``K``.

    ``moving``: (N, ...) a term of the equation of motion evaluated with the filtered
    accelerations ``â = K * a``; ``still``: the same with zero accelerations; ``kernel``:
    ``K`` (``derivative_kernel``), None for ``moving`` unchanged. The part linear in the
    accelerations already carries ``K``; filtering the rest makes the whole term ``K * (term)``
    up to the variation of ``M(q)`` (or ``J_Lᵀ``) across the filter's width.
    """
    if kernel is None:
        return np.asarray(moving, dtype=float)
    return np.asarray(moving - still + convolve_time(still, kernel))


def time_blocks(t: FloatArray, block_s: float) -> IntArray:
    """Block index ``(N,)`` of each sample: ``floor((t − t0) / block_s)``."""
    t = np.asarray(t, dtype=float)
    return np.floor((t - t[0]) / block_s + 1e-9).astype(np.int64)


# --------------------------------------------------------------------------- solvers
def _flatten(regressor: FloatArray, force: FloatArray, row_weight: FloatArray | None
             ) -> tuple[FloatArray, FloatArray]:
    A = np.asarray(regressor, dtype=float)
    b = np.asarray(force, dtype=float)
    if row_weight is not None:
        w = np.sqrt(np.asarray(row_weight, dtype=float))
        A = A * w[None, :, None]
        b = b * w[None, :]
    return A.reshape(-1, 10), b.reshape(-1)


def column_scale(A: FloatArray) -> FloatArray:
    """Column norms ``(10,)`` of ``A`` (1 for an all-zero column)."""
    norms = np.linalg.norm(A, axis=0)
    return np.where(norms > 0, norms, 1.0)


def condition_number(A: FloatArray) -> float:
    """Condition number of the column-scaled ``A`` (M, 10): ``σ_max / σ_min``; inf if rank-deficient."""
    scaled = A / column_scale(A)
    s = np.linalg.svd(scaled, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > s[0] * 1e-15 else math.inf


def solve_ols(A: FloatArray, b: FloatArray) -> FloatArray:
    """Least squares ``argmin ‖A π − b‖²`` ``(10,)`` on column-scaled ``A``."""
    scale = column_scale(A)
    x, *_ = np.linalg.lstsq(A / scale, b, rcond=None)
    return np.asarray(x / scale)


def group_weights(residual: FloatArray, groups: IntArray, floor: float = 1e-12,
                  max_ratio_floor: float = 1e-4) -> FloatArray:
    """Per-row weights ``(k,)``: inverse mean squared residual of the row's group.

    ``residual``: (N, k) fit residual of each row over time. Variances are floored at
    ``floor`` and at ``max_ratio_floor`` times the largest group's (weights span ≤ 1e4).
    """
    res = np.asarray(residual, dtype=float)
    variances = {int(g): float(np.mean(res[:, groups == g] ** 2)) for g in np.unique(groups)}
    # Floor: absolute (exact data) and relative (a near-silent group must not take all weight).
    lowest = max(floor, max_ratio_floor * max(variances.values()))
    weights = np.empty(res.shape[1])
    for g, var in variances.items():
        weights[groups == g] = 1.0 / max(var, lowest)
    return weights


def _lmi_solve_reduced(R: FloatArray, y: FloatArray, box: BoundingBox | None) -> FloatArray:
    """``argmin ‖R π − y‖²`` s.t. ``J(π) ⪰ 0`` (and the box), with ``R`` (10, 10)."""
    problem = LmiProblem.build(column_scale(R), box)
    return problem.solve(R, y)


@dataclass
class LmiProblem:
    """The LMI least-squares problem in scaled variables ``x = S π``, built once, solved often.

    ``minimize ‖R̃ x − y‖`` s.t. ``J(S⁻¹ x) ⪰ 0``; with a box, also ``m lo ≤ m c ≤ m hi`` and
    ``tr(J Q_i) ≥ 0`` for the box's three slabs. ``R̃ = R S⁻¹`` and ``y`` are cvxpy
    parameters (DPP), so the bootstrap re-solves without re-compiling.
    """

    scale: FloatArray
    problem: Any
    R_param: Any
    y_param: Any
    x_var: Any

    @classmethod
    def build(cls, scale: FloatArray, box: BoundingBox | None = None) -> LmiProblem:
        import cvxpy as cp

        basis = _pseudo_inertia_basis() / np.asarray(scale)[:, None, None]
        x = cp.Variable(10)
        J = cp.Variable((4, 4), PSD=True)
        R_param = cp.Parameter((10, 10))
        y_param = cp.Parameter(10)
        expr = sum(x[k] * basis[k] for k in range(10))
        constraints = [J == expr]
        if box is not None:
            mass = x[0] / scale[0]
            h = [x[1 + i] / scale[1 + i] for i in range(3)]
            for i in range(3):
                constraints += [h[i] >= box.lower[i] * mass, h[i] <= box.upper[i] * mass]
            for Q in box.slab_matrices():
                constraints.append(cp.trace(J @ Q) >= 0)
        # The norm, not its square: same minimizer, and the solver's tolerance then applies
        # to the residual itself (a squared objective near 0 leaves a ~√tol residual).
        objective = cp.Minimize(cp.norm(R_param @ x - y_param, 2))
        return cls(np.asarray(scale, dtype=float), cp.Problem(objective, constraints), R_param, y_param, x)

    def solve(self, R: FloatArray, y: FloatArray) -> FloatArray:
        """Solve for ``π`` ``(10,)`` with ``R`` (10, 10), ``y`` (10,) (the QR-reduced LS)."""
        import cvxpy as cp

        norm = max(float(np.linalg.norm(y)), float(np.linalg.norm(R / self.scale)), 1e-300)
        self.R_param.value = (np.asarray(R) / self.scale) / norm
        self.y_param.value = np.asarray(y) / norm
        try:
            self.problem.solve(solver=cp.CLARABEL)
        except cp.error.SolverError as err:
            raise PipelineError(f"the LMI identification failed in Clarabel: {err}") from err
        if self.problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or self.x_var.value is None:
            raise PipelineError(f"the LMI identification did not converge (status {self.problem.status}); "
                                "if a bounding box was given, is it compatible with the data?")
        return np.asarray(self.x_var.value) / self.scale


def reduce_least_squares(A: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``R`` (10, 10), ``y`` (10,) with ``‖A π − b‖² = ‖R π − y‖² + const`` (thin QR)."""
    Q, R = np.linalg.qr(A, mode="reduced")
    return R, Q.T @ b


def solve_lmi(A: FloatArray, b: FloatArray, box: BoundingBox | None = None) -> FloatArray:
    """``argmin ‖A π − b‖²`` subject to ``J(π) ⪰ 0`` (and the box), cvxpy + Clarabel."""
    R, y = reduce_least_squares(A, b)
    return _lmi_solve_reduced(R, y, box)


class Fit(NamedTuple):
    """A fitted payload.

    ``params``: (10,); ``row_weight``: (k,) WLS weights used (ones for OLS); ``beta``: (n_b,)
    coefficients of the nuisance columns; ``offset``: (k,) constant per-row offsets (zero on
    rows without one); ``A_eff`` (M, 10) and ``b_eff`` (M,): the weighted problem with
    offsets and nuisance projected out, on which ``params`` is the (constrained) LS solution.
    """

    params: FloatArray
    row_weight: FloatArray
    beta: FloatArray
    offset: FloatArray
    A_eff: FloatArray
    b_eff: FloatArray


def orthonormal_basis(N: FloatArray, rtol: float = 1e-10) -> FloatArray:
    """Orthonormal basis ``(M, r)`` of the column space of ``N`` (M, n_b), rank-revealing.

    From the eigen-decomposition of the column-scaled Gram matrix (n_b is small, M large):
    ``U = N S⁻¹ V Λ^{-1/2}`` over the eigenvalues above ``rtol`` times the largest.
    """
    scale = column_scale(N)
    Ns = N / scale
    evals, evecs = np.linalg.eigh(Ns.T @ Ns)
    if evals.size == 0 or evals[-1] <= 0:
        return np.zeros((N.shape[0], 0))
    keep = evals > rtol * evals[-1]
    return np.asarray(Ns @ (evecs[:, keep] / np.sqrt(evals[keep])))


def project_out(A: FloatArray, b: FloatArray, basis: FloatArray | None) -> tuple[FloatArray, FloatArray]:
    """``(I − U Uᵀ) A``, ``(I − U Uᵀ) b``: what the nuisance columns (basis ``U``) cannot explain."""
    if basis is None or basis.shape[1] == 0:
        return A, b
    return A - basis @ (basis.T @ A), b - basis @ (basis.T @ b)


def _demean_rows(x: FloatArray, offset_rows: NDArray[np.bool_] | None) -> FloatArray:
    """Subtract the time mean on ``offset_rows`` (axis 1) of ``x`` (N, k, ...)."""
    if offset_rows is None or not np.any(offset_rows):
        return x
    out = np.array(x, dtype=float, copy=True)
    out[:, offset_rows] -= out[:, offset_rows].mean(axis=0, keepdims=True)
    return out


def _nuisance_coefficients(N: FloatArray, r: FloatArray, rtol: float = 1e-10) -> FloatArray:
    """Least-squares ``β`` with ``N β ≈ r`` (minimum norm on a rank-deficient ``N``)."""
    scale = column_scale(N)
    Ns = N / scale
    evals, evecs = np.linalg.eigh(Ns.T @ Ns)
    keep = evals > rtol * max(float(evals[-1]), 1e-300)
    x = evecs[:, keep] @ ((evecs[:, keep].T @ (Ns.T @ r)) / evals[keep])
    return np.asarray(x / scale)


def fit_payload(regressor: FloatArray, force: FloatArray, groups: IntArray, method: str = "lmi",
                box: BoundingBox | None = None, wls_iterations: int = 2,
                nuisance: FloatArray | None = None, offset_rows: NDArray[np.bool_] | None = None
                ) -> Fit:
    """Fit ``force ≈ regressor @ π + nuisance @ β + c`` over samples and rows.

    ``regressor``: (N, k, 10); ``force``: (N, k) payload generalized force (``−δE`` on the
    rows used) [N, N·m]; ``groups``: (k,) row groups for the WLS weights; ``nuisance``:
    (N, k, n_b) columns of constant unknowns fitted alongside (sensor biases), or None;
    ``offset_rows``: (k,) bool, rows that carry an unknown constant ``c`` (joint torque
    offsets). Offsets (by demeaning) and nuisance (by projection) are eliminated first
    (Frisch–Waugh–Lovell), so ``lmi`` constrains ``π`` alone. ``lmi`` uses the WLS weights.
    """
    if method not in METHODS:
        raise PipelineError(f"method '{method}' is not known; methods: {', '.join(METHODS)}")
    n_b = 0 if nuisance is None else nuisance.shape[2]
    k = regressor.shape[1]
    Yd = _demean_rows(regressor, offset_rows)
    fd = _demean_rows(force, offset_rows)
    Nd = _demean_rows(nuisance, offset_rows) if nuisance is not None else None

    def solve(weight: FloatArray | None, final: bool
              ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        A, b = _flatten(Yd, fd, weight)
        beta = np.zeros(0)
        if Nd is None:
            A_eff, b_eff = A, b
        else:
            w = np.ones(k) if weight is None else np.sqrt(np.asarray(weight, dtype=float))
            N = (Nd * w[None, :, None]).reshape(-1, n_b)
            A_eff, b_eff = project_out(A, b, orthonormal_basis(N))
        params = solve_lmi(A_eff, b_eff, box) if final and method == "lmi" else solve_ols(A_eff, b_eff)
        if Nd is not None:
            beta = _nuisance_coefficients(N, b - A @ params)
        return params, beta, A_eff, b_eff

    def residual_of(params: FloatArray, beta: FloatArray) -> tuple[FloatArray, FloatArray]:
        r = force - regressor @ params
        if nuisance is not None:
            r = r - nuisance @ beta
        offset = np.zeros(k)
        if offset_rows is not None and np.any(offset_rows):
            offset[offset_rows] = r[:, offset_rows].mean(axis=0)
        return r - offset, offset

    ones = np.ones(k)
    if method == "ols":
        params, beta, A_eff, b_eff = solve(None, True)
        return Fit(params, ones, beta, residual_of(params, beta)[1], A_eff, b_eff)
    params, beta, _, _ = solve(None, False)
    weight = ones
    wls_iterations = max(1, wls_iterations)
    for it in range(wls_iterations):
        residual, _ = residual_of(params, beta)
        weight = group_weights(residual, groups)
        weight = weight / weight.max()
        params, beta, A_eff, b_eff = solve(weight, it == wls_iterations - 1)
    return Fit(params, weight, beta, residual_of(params, beta)[1], A_eff, b_eff)


# --------------------------------------------------------------------------- uncertainty
def ols_covariance(A: FloatArray, b: FloatArray, params: FloatArray) -> FloatArray:
    """``σ² (AᵀA)⁻¹`` ``(10, 10)`` with ``σ² = RSS / (M − 10)`` (white-noise assumption)."""
    dof = max(A.shape[0] - 10, 1)
    sigma2 = float(np.sum((A @ params - b) ** 2)) / dof
    scale = column_scale(A)
    As = A / scale
    cov_s = np.linalg.pinv(As.T @ As)
    return np.asarray(sigma2 * cov_s / np.outer(scale, scale))


def derived_quantities(params: FloatArray) -> FloatArray:
    """``[mass, com (3), inertia about CoM (6), inertia about origin (6)]`` ``(16,)``."""
    mass, com, inertia = inertial_from_params(params)
    return np.concatenate([[mass], com, inertia, inertia_about_origin(params)])


def delta_method_std(params: FloatArray, cov: FloatArray) -> FloatArray:
    """Standard deviations ``(16,)`` of ``derived_quantities`` by linearization."""
    f0 = derived_quantities(params)
    J = np.zeros((16, 10))
    for k in range(10):
        h = 1e-7 * max(1.0, abs(params[k]))
        e = np.zeros(10)
        e[k] = h
        J[:, k] = (derived_quantities(params + e) - f0) / h
    return np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", J, cov, J), 0.0))


def block_statistics(regressor: FloatArray, force: FloatArray, row_weight: FloatArray,
                     blocks: IntArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Per time block normal equations: ``H`` (B, 10, 10), ``g`` (B, 10), ``c`` (B,)."""
    w = np.asarray(row_weight, dtype=float)
    ids = np.unique(blocks)
    H = np.empty((len(ids), 10, 10))
    g = np.empty((len(ids), 10))
    c = np.empty(len(ids))
    for i, bid in enumerate(ids):
        sel = blocks == bid
        Ab = regressor[sel]
        fb = force[sel]
        H[i] = np.einsum("nki,k,nkj->ij", Ab, w, Ab)
        g[i] = np.einsum("nki,k,nk->i", Ab, w, fb)
        c[i] = float(np.einsum("nk,k,nk->", fb, w, fb))
    return H, g, c


def _reduced_from_normal(H: FloatArray, g: FloatArray) -> tuple[FloatArray, FloatArray]:
    scale = np.sqrt(np.maximum(np.diag(H), 1e-300))
    Hs = H / np.outer(scale, scale)
    evals, evecs = np.linalg.eigh(Hs)
    evals = np.maximum(evals, evals.max() * 1e-14)
    Rs = np.sqrt(evals)[:, None] * evecs.T  # Rsᵀ Rs = Hs
    R = Rs * scale[None, :]
    y = (evecs.T @ (g / scale)) / np.sqrt(evals)
    return R, y


def bootstrap_params(H: FloatArray, g: FloatArray, method: str, box: BoundingBox | None,
                     n_resamples: int, seed: int) -> FloatArray:
    """Block bootstrap ``(n_resamples, 10)``: resample time blocks with replacement, re-fit.

    The row weights are those of the full fit (fixed). ``ols``/``wls`` solve the normal
    equations; ``lmi`` re-solves one compiled cvxpy problem.
    """
    rng = np.random.default_rng(seed)
    n_blocks = H.shape[0]
    out = np.empty((n_resamples, 10))
    problem = None
    if method == "lmi":
        problem = LmiProblem.build(np.sqrt(np.maximum(np.diag(H.sum(0)), 1e-300)), box)
    for r in range(n_resamples):
        pick = rng.integers(0, n_blocks, n_blocks)
        Hr, gr = H[pick].sum(0), g[pick].sum(0)
        if problem is None:
            scale = np.sqrt(np.maximum(np.diag(Hr), 1e-300))
            out[r] = np.linalg.lstsq(Hr / np.outer(scale, scale), gr / scale, rcond=None)[0] / scale
        else:
            R, y = _reduced_from_normal(Hr, gr)
            out[r] = problem.solve(R, y)
    return out


# --------------------------------------------------------------------------- link selection
@dataclass(frozen=True)
class LinkSelection:
    """Which link best explains the persistent residual.

    ``cost``: link → residual sum of squares over all DoF rows after that link's OLS fit;
    ``explained``: link → fraction of the residual energy it explains; ``margin``: relative
    cost increase of the runner-up over the best; ``confidence``: fraction of block-bootstrap
    resamples in which the best link also wins.
    """

    best: str
    runner_up: str
    cost: dict[str, float]
    explained: dict[str, float]
    margin: float
    confidence: float

    def verdict(self) -> str:
        if self.confidence >= 0.95 and self.margin >= 0.05:
            sure = "clear"
        elif self.confidence >= 0.7:
            sure = "likely"
        else:
            sure = "uncertain"
        return (f"{self.best} ({sure}: explains {100 * self.explained[self.best]:.1f} % of the residual, "
                f"runner-up {self.runner_up} {100 * self.explained[self.runner_up]:.1f} %, "
                f"margin {100 * self.margin:.1f} %, bootstrap win rate {100 * self.confidence:.0f} %)")


def select_link(stats: Mapping[str, tuple[FloatArray, FloatArray]], block_energy: FloatArray,
                n_resamples: int = 200, seed: int = 0) -> LinkSelection:
    """Rank links by how well a payload on each explains the residual.

    ``stats``: link → per-block normal equations ``(H (B, 10, 10), g (B, 10))`` of that link's
    unweighted OLS problem (``block_statistics``); ``block_energy``: (B,) ``Σ‖δE‖²`` per block
    over all DoF rows. A link's cost is the residual energy left after its OLS fit, the rows
    it cannot touch included.
    """
    names = list(stats)
    if len(names) < 2:
        raise PipelineError("link selection needs at least two candidate links")
    energy = float(np.sum(block_energy))
    if energy <= 0:
        raise PipelineError("the residual is exactly zero: there is nothing to identify")

    def explained_energy(H: FloatArray, g: FloatArray) -> float:
        scale = np.sqrt(np.maximum(np.diag(H), 1e-300))
        x = np.linalg.lstsq(H / np.outer(scale, scale), g / scale, rcond=None)[0]
        return float(x @ (g / scale))

    cost = {n: energy - explained_energy(stats[n][0].sum(0), stats[n][1].sum(0)) for n in names}
    order = sorted(names, key=lambda n: cost[n])
    best, runner = order[0], order[1]
    rng = np.random.default_rng(seed)
    n_blocks = len(block_energy)
    wins = 0
    for _ in range(n_resamples):
        pick = rng.integers(0, n_blocks, n_blocks)
        gain = {n: explained_energy(stats[n][0][pick].sum(0), stats[n][1][pick].sum(0)) for n in names}
        wins += int(max(gain, key=lambda n: gain[n]) == best)
    return LinkSelection(
        best=best, runner_up=runner, cost=cost,
        explained={n: 1.0 - cost[n] / energy for n in names},
        margin=(cost[runner] - cost[best]) / max(cost[best], 1e-300),
        confidence=wins / n_resamples if n_resamples else math.nan,
    )


# --------------------------------------------------------------------------- identifiability
_HINTS = {
    "m": "accelerate the base vertically (squat up and down)",
    "mc_x": "tilt the {link} about its y and z axes (pitch and yaw it)",
    "mc_y": "tilt the {link} about its x and z axes (roll and yaw it)",
    "mc_z": "tilt the {link} about its x and y axes (roll and pitch it)",
    "I_xx": "rotate the {link} back and forth about x with brisk angular accelerations",
    "I_yy": "rotate the {link} back and forth about y with brisk angular accelerations",
    "I_zz": "rotate the {link} back and forth about z with brisk angular accelerations",
    "I_xy": "combine rotations of the {link} about x and y at once",
    "I_xz": "combine rotations of the {link} about x and z at once",
    "I_yz": "combine rotations of the {link} about y and z at once",
}


def weak_parameters(A: FloatArray, threshold: float = 0.3) -> list[str]:
    """Names of the parameters that dominate the weakest direction of the column-scaled ``A``."""
    scaled = A / column_scale(A)
    _, _, vt = np.linalg.svd(scaled, full_matrices=False)
    weakest = np.abs(vt[-1])
    return [PARAM_NAMES[k] for k in np.argsort(-weakest) if weakest[k] >= threshold * weakest.max()]


def excitation_hint(weak: Sequence[str], link: str) -> str:
    """A sentence saying which motion would identify the ``weak`` parameters of a payload on ``link``."""
    seen: list[str] = []
    for name in weak:
        hint = _HINTS[name].format(link=link)
        if hint not in seen:
            seen.append(hint)
    return "; ".join(seen)


# --------------------------------------------------------------------------- the whole fit
@dataclass(frozen=True)
class IdentifyParams:
    """Parameters of the identification.

    ``method``: ols | wls | lmi. ``link``: the payload's link, None to select it among
    ``candidate_links`` (None: every moving link). ``box``: bounding box in the link frame
    (lmi only). ``biases``: fit constant sensor biases alongside (a torque offset per joint,
    and the ``nuisance`` columns given to ``identify_payload``: F/T and accelerometer
    biases); the fit then uses every DoF row. ``lowpass_hz``: zero-phase low-pass of
    regressor, nuisance and residual [Hz] (None: off). ``max_samples``: subsample to at most
    this many samples after filtering. ``block_s``: time block for held-out and bootstrap [s];
    ``folds``: blocks ``k`` with ``k % folds == f`` form fold ``f`` of the held-out
    cross-fitting. ``bootstrap``: number of resamples (0: covariance and delta method).
    ``max_condition``: larger condition numbers are refused.
    ``min_duration_s``, ``min_samples``: shorter windows are refused.
    ``min_rotation_rad_s``: RMS angular velocity of the link below which the data is called
    "no motion". ``seed``: bootstrap draws.
    """

    method: str = "lmi"
    link: str | None = None
    box: BoundingBox | None = None
    biases: bool = True
    lowpass_hz: float | None = 2.0
    max_samples: int = 5000
    block_s: float = 1.0
    folds: int = 4
    bootstrap: int = 100
    max_condition: float = 1000.0
    min_duration_s: float = 4.0
    min_samples: int = 100
    min_rotation_rad_s: float = 0.02
    seed: int = 0
    candidate_links: tuple[str, ...] | None = None


@dataclass(frozen=True)
class Identification:
    """The identified payload and how far to trust it.

    ``params``: (10,) about the link origin, Pinocchio's order. ``param_std_ols``: (10,) from
    the OLS covariance of the (weighted, bias-projected) fit. ``std``: standard deviations of
    ``mass``, ``com`` (3), ``inertia`` (6, about the CoM), ``inertia_origin`` (6).
    ``heldout_rms_before/after``: cross-fitted RMS of δE on the link's rows, before and after
    adding the payload, each fold predicted by the fit (payload and biases) on the other
    folds [mixed N and N·m];
    ``heldout_group_rms``: the same per group (``base_force`` [N], ``base_moment`` [N·m],
    ``joints`` [N·m]) as (before, after). ``biases``: name → fitted constant bias.
    ``rows``: the DoF rows fitted.
    """

    payload: Payload
    params: FloatArray
    method: str
    condition_number: float
    min_eig_pseudo_inertia: float
    param_std_ols: FloatArray
    std: dict[str, FloatArray]
    uncertainty_method: str
    heldout_rms_before: float
    heldout_rms_after: float
    heldout_group_rms: dict[str, tuple[float, float]]
    n_samples_fit: int
    n_samples_heldout: int
    window: tuple[float, float]
    rows: IntArray
    biases: dict[str, float] = field(default_factory=dict)
    selection: LinkSelection | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def heldout_reduction(self) -> float:
        """Relative reduction of the held-out RMS, ``1 − after / before``."""
        return 1.0 - self.heldout_rms_after / self.heldout_rms_before if self.heldout_rms_before else math.nan


REGRESSOR_RATE_HZ = 200.0
"""The regressor is evaluated at about this rate (at least) before filtering: it is built
from smooth signals (differentiated velocities), so decimating it costs nothing, while δE,
which carries white sensor noise, is filtered at the full rate."""


def _strides(n: int, dt: float, max_samples: int) -> tuple[int, int]:
    """(pre, stride): the regressor's decimation and the final subsampling (a multiple of it)."""
    pre = max(1, int(1.0 / (dt * REGRESSOR_RATE_HZ)))
    stride = pre * max(1, math.ceil(n / pre / max(max_samples, 1)))
    return pre, stride


def prepared_regressor(robot: RobotModel, q: FloatArray, v: FloatArray, a: FloatArray, link: str,
                       dt: float, lowpass_hz: float | None, keep: IntArray, pre: int = 1,
                       kernel: FloatArray | None = None) -> LinkRegressor:
    """One link's regressor on every ``pre``-th sample, low-passed, then taken at ``keep``
    (sample indices, multiples of ``pre``).

    ``kernel``: the filter ``K`` (at period ``dt``) that the accelerations ``a`` carry
    (``derivative_kernel``); the regressor is then ``Y(q, v, a) − Y(q, v, 0) + K * Y(q, v, 0)``
    (``kernel_consistent``), like the residual of ``residual_series``. None: ``Y(q, v, a)``.
    """
    grid = np.arange(0, len(q), pre)
    full = link_regressors(robot, q[grid], v[grid], a[grid], [link])[link]
    regressor = full.regressor
    if kernel is not None:
        still = link_regressors(robot, q[grid], v[grid], np.zeros((len(grid), robot.nv)), [link])[link]
        regressor = kernel_consistent(regressor, still.regressor, decimated_kernel(kernel, pre))
    at = keep // pre
    return full._replace(regressor=lowpass(regressor, dt * pre, lowpass_hz)[at],
                         omega_link=full.omega_link[at])


def _embed(reg: LinkRegressor, rows: IntArray) -> FloatArray:
    """The link's regressor ``(N, len(rows), 10)`` on ``rows`` (zeros where it has none)."""
    out = np.zeros((reg.regressor.shape[0], len(rows), 10))
    position = {int(r): i for i, r in enumerate(rows)}
    out[:, [position[int(r)] for r in reg.rows]] = reg.regressor
    return out


def _bias_values(robot: RobotModel, rows: IntArray, fit: Fit, names: Sequence[str]) -> dict[str, float]:
    """Fitted biases by name: ``tau_offset.<joint>`` [N·m] (``τ_meas = τ + offset``), then the
    bias of each nuisance column (``ft.<sensor>.<axis>`` [N, N·m], ``imu.b<axis>`` [m/s²])."""
    out: dict[str, float] = {}
    for i, row in enumerate(rows):
        if row >= 6 and fit.offset[i] != 0.0:
            # δE = ... − τ_meas, so an offset o adds −o to δE, i.e. +o to the payload force.
            out[f"tau_offset.{robot.joint_names[row - 6]}"] = float(fit.offset[i])
    # A nuisance column is δE's change per unit bias and the fit explains −δE: bias = −β.
    out.update({name: -float(x) for name, x in zip(names, fit.beta, strict=True)})
    return out


IMU_BIAS_NAMES: tuple[str, ...] = ("imu.bx", "imu.by", "imu.bz")
"""Names of the accelerometer-bias nuisance columns (``bias_columns``), IMU frame."""

ACCEL_BIAS_TOL = 1e-3
"""[m/s²] The accelerometer-bias passes of ``identify_payload`` stop when a pass moves the
bias by less than this on every axis."""

ACCEL_BIAS_PASSES = 4
"""At most this many passes after the first (each cuts the bias error by about ten)."""


def identify_payload(robot: RobotModel, t: FloatArray, q: FloatArray, v: FloatArray, a: FloatArray,
                     residual: FloatArray, params: IdentifyParams | None = None,
                     nuisance: FloatArray | None = None, nuisance_names: Sequence[str] = (),
                     kernel: FloatArray | None = None, accel_response: FloatArray | None = None
                     ) -> Identification:
    """Identify a payload from the untared residual of the equation of motion.

    Arguments as ``identify_once``, and ``accel_response``: (N, nv, 3) the change of ``a`` per
    unit accelerometer bias on each IMU axis (``ResidualSeries.accel_response``). The nuisance
    columns remove an accelerometer bias from δE, but the regressor is built from ``a``,
    which still carries it: the payload's own acceleration is then off by a constant
    (0.1–0.2 m/s² on the G1's BMI088), which biases the inertia (+8 to +12 % about the
    origin on the backpack logs). With ``accel_response``, ``params.biases`` and the
    ``imu.b*`` columns (``IMU_BIAS_NAMES``) in ``nuisance``, the fit is repeated on
    ``a − Δa b̂`` and ``δE − N_imu b̂``, ``b̂`` the accelerometer bias fitted so far, on the
    link of the first pass (whose ``selection`` is kept), until a pass moves ``b̂`` by less
    than ``ACCEL_BIAS_TOL`` (at most ``ACCEL_BIAS_PASSES`` passes more; the regressor's bias
    leaks into ``b̂``, about a tenth of the error at each pass). The ``imu.b*`` biases
    reported are the total ``b̂``; the held-out check uses ``b̂`` from the whole window.
    """
    result = identify_once(robot, t, q, v, a, residual, params, nuisance, nuisance_names, kernel)
    p = params or IdentifyParams()
    names = list(nuisance_names)
    if (accel_response is None or nuisance is None or not p.biases
            or not all(name in names for name in IMU_BIAS_NAMES)):
        return result
    columns = nuisance[:, :, [names.index(name) for name in IMU_BIAS_NAMES]]
    fixed = replace(p, link=result.payload.link)
    selection = result.selection
    bias = np.zeros(3)
    for _ in range(ACCEL_BIAS_PASSES):
        step = accelerometer_bias(result)
        bias = bias + step
        result = identify_once(robot, t, q, v, a - accel_response @ bias, residual - columns @ bias,
                               fixed, nuisance, nuisance_names, kernel)
        if np.max(np.abs(accelerometer_bias(result))) <= ACCEL_BIAS_TOL:
            break
    biases = dict(result.biases)
    for name, value in zip(IMU_BIAS_NAMES, bias, strict=True):
        biases[name] += float(value)
    return replace(result, biases=biases, selection=selection)


def accelerometer_bias(result: Identification) -> FloatArray:
    """The fitted accelerometer bias ``(3,)`` [m/s²] (IMU frame, ``measured = true + bias``)."""
    missing = [name for name in IMU_BIAS_NAMES if name not in result.biases]
    if missing:
        raise PipelineError(f"the identification fitted no accelerometer bias ({', '.join(missing)} "
                            "missing): fit with biases and the bias columns of residual_series")
    return np.array([result.biases[name] for name in IMU_BIAS_NAMES])


def identify_once(robot: RobotModel, t: FloatArray, q: FloatArray, v: FloatArray, a: FloatArray,
                  residual: FloatArray, params: IdentifyParams | None = None,
                  nuisance: FloatArray | None = None, nuisance_names: Sequence[str] = (),
                  kernel: FloatArray | None = None) -> Identification:
    """Identify a payload from the untared residual of the equation of motion, in one pass.

    ``t``: (N,) time [s], uniformly sampled; ``q`` (N, nq), ``v`` (N, nv), ``a`` (N, nv): the
    state and the kinematic accelerations the residual was computed with; ``residual``:
    (N, nv) ``δE = RNEA(q, v, a) − τ − Σ J_cᵀ f_c`` [N, N·m], untared (or minus a baseline's).
    ``nuisance``: (N, nv, n_b) the change of δE per unit of each constant bias
    (``bias_columns``), named by ``nuisance_names``; used when ``params.biases``.
    ``kernel``: the filter ``K`` the accelerations and the residual carry
    (``ResidualSeries.kernel``, at the period of ``t``): the regressor is built the same way
    (``prepared_regressor``). None: the plain ``Y(q, v, a)`` (accelerations taken as exact).
    The reported payload is the fit on the whole window; the held-out check cross-fits
    ``folds`` folds of interleaved ``block_s`` blocks (each predicted by a fit without it).
    """
    p = params or IdentifyParams()
    if p.method not in METHODS:
        raise PipelineError(f"method '{p.method}' is not known; methods: {', '.join(METHODS)}")
    if p.box is not None and p.method != "lmi":
        raise PipelineError(f"a bounding box needs --method lmi (got '{p.method}')")
    t = np.asarray(t, dtype=float)
    residual = np.asarray(residual, dtype=float)
    n = t.shape[0]
    if residual.shape != (n, robot.nv):
        raise PipelineError(f"residual must be (N, {robot.nv}), got {residual.shape}")
    if nuisance is not None and (nuisance.shape[:2] != (n, robot.nv)
                                 or len(nuisance_names) != nuisance.shape[2]):
        raise PipelineError(f"nuisance must be (N, {robot.nv}, n_b) with n_b names; got "
                            f"{nuisance.shape} and {len(nuisance_names)} names")
    if p.link is not None:
        robot.link(p.link)  # raises ModelError listing the valid links
    duration = float(t[-1] - t[0]) if n > 1 else 0.0
    if n < p.min_samples or duration < p.min_duration_s:
        raise PipelineError(
            f"the window is too short to identify a payload: {n} samples over {duration:.2f} s "
            f"(need ≥ {p.min_samples} samples and ≥ {p.min_duration_s:g} s of varied motion)")
    if not np.all(np.isfinite(residual)):
        raise PipelineError("the residual δE holds NaN or inf values in the window")
    dt = duration / (n - 1)
    notes: list[str] = []

    blocks_all = time_blocks(t, p.block_s)
    n_blocks = int(blocks_all.max()) + 1
    if p.folds < 2:
        raise PipelineError(f"the held-out check needs at least 2 folds, got {p.folds}")
    if n_blocks < p.folds:
        raise PipelineError(f"the window ({duration:.2f} s) holds only {n_blocks} blocks of "
                            f"{p.block_s:g} s; need at least {p.folds}")
    pre, stride = _strides(n, dt, p.max_samples)
    keep = np.arange(0, n, stride, dtype=np.int64)
    blocks = blocks_all[keep]
    residual_f = lowpass(residual, dt, p.lowpass_hz)[keep]
    n_keep = len(keep)

    # Constant biases on every row: a torque offset per joint row (eliminated by demeaning)
    # and the given nuisance columns (F/T, accelerometer), filtered like the rest.
    nuis: FloatArray | None = None
    names: list[str] = []
    offset_rows: NDArray[np.bool_] | None = None
    all_rows = np.arange(robot.nv, dtype=np.int64)
    if p.biases:
        offset_rows = all_rows >= 6
        if nuisance is not None and nuisance.shape[2]:
            nuis = lowpass(np.asarray(nuisance, dtype=float), dt, p.lowpass_hz)[keep]
            names = list(nuisance_names)

    selection: LinkSelection | None = None
    if p.link is None:
        candidates = list(p.candidate_links or [lk.name for lk in robot.links])
        # Joint-torque offsets stay out of the selection: a payload's mean gravity torque on
        # the joint just below it (2.9 N·m for the backpack on the waist pitch) is what tells
        # a link from its parent, and an offset would absorb it. Sensor offsets are a few
        # tenths of N·m, small beside that.
        b_sel = -residual_f
        basis = orthonormal_basis(nuis.reshape(-1, nuis.shape[2])) if nuis is not None else None
        _, b_proj = project_out(np.zeros((b_sel.size, 0)), b_sel.reshape(-1), basis)
        b_proj = b_proj.reshape(n_keep, robot.nv)
        stats: dict[str, tuple[FloatArray, FloatArray]] = {}
        for name in candidates:
            reg_c = prepared_regressor(robot, q, v, a, name, dt, p.lowpass_hz, keep, pre, kernel)
            A_c = _embed(reg_c, all_rows)
            A_proj, _ = project_out(A_c.reshape(-1, 10), np.zeros(A_c.shape[0] * robot.nv), basis)
            H_c, g_c, _ = block_statistics(A_proj.reshape(A_c.shape), b_proj, np.ones(robot.nv), blocks)
            stats[name] = (H_c, g_c)
        energy = np.array([float(np.sum(b_proj[blocks == b] ** 2)) for b in np.unique(blocks)])
        selection = select_link(stats, energy, n_resamples=max(p.bootstrap, 50), seed=p.seed)
        link = selection.best
    else:
        link = p.link
    reg = prepared_regressor(robot, q, v, a, link, dt, p.lowpass_hz, keep, pre, kernel)

    rotation_rms = float(np.sqrt(np.mean(np.sum(reg.omega_link ** 2, axis=1))))
    if rotation_rms < p.min_rotation_rad_s:
        raise PipelineError(
            f"no motion: {link} hardly rotates (RMS angular velocity {rotation_rms:.4f} rad/s); "
            f"a payload's inertia needs motion: {excitation_hint(['mc_z', 'I_xx', 'I_yy', 'I_zz'], link)}")

    rows = all_rows if p.biases else reg.rows
    Y = _embed(reg, rows)
    force = -residual_f[:, rows]
    fold = blocks % p.folds
    n_fit = len(blocks)

    A_unit = _demean_rows(Y, offset_rows).reshape(-1, 10)
    if nuis is not None:
        basis_all = orthonormal_basis(_demean_rows(nuis, offset_rows).reshape(-1, nuis.shape[2]))
        A_unit, _ = project_out(A_unit, np.zeros(A_unit.shape[0]), basis_all)
    cond = condition_number(A_unit)
    if not math.isfinite(cond) or cond > p.max_condition:
        weak = weak_parameters(A_unit)
        raise PipelineError(
            f"the data cannot identify a payload on {link}: condition number of the scaled "
            f"regressor {cond:.3g} > {p.max_condition:g} (weakest: {', '.join(weak)}). "
            f"Motion that would help: {excitation_hint(weak, link)}")

    wgroups = weight_groups(rows)
    offsets_used = None if offset_rows is None else offset_rows[rows]

    def fit_on(mask: NDArray[np.bool_]) -> Fit:
        return fit_payload(Y[mask], force[mask], wgroups, p.method, p.box,
                           nuisance=None if nuis is None else nuis[mask], offset_rows=offsets_used)

    fit = fit_on(np.ones(n_fit, dtype=bool))
    cov = ols_covariance(fit.A_eff, fit.b_eff, solve_ols(fit.A_eff, fit.b_eff))
    param_std = np.sqrt(np.maximum(np.diag(cov), 0.0))

    if p.bootstrap > 0:
        H, g, _ = block_statistics(fit.A_eff.reshape(n_fit, len(rows), 10),
                                   fit.b_eff.reshape(n_fit, len(rows)), np.ones(len(rows)), blocks)
        boots = bootstrap_params(H, g, p.method, p.box, p.bootstrap, p.seed)
        derived = np.array([derived_quantities(b) for b in boots])
        spread = np.nanstd(derived, axis=0)
        uncertainty_method = f"block bootstrap ({p.bootstrap} resamples of {p.block_s:g} s blocks)"
        if np.any(boots[:, 0] <= 0):
            notes.append(f"{int(np.sum(boots[:, 0] <= 0))} of {p.bootstrap} bootstrap fits have no "
                         "positive mass")
    else:
        spread = delta_method_std(fit.params, cov)
        uncertainty_method = "OLS covariance, delta method"
    std = {"mass": spread[0:1], "com": spread[1:4], "inertia": spread[4:10],
           "inertia_origin": spread[10:16]}
    inertia_o = inertia_about_origin(fit.params)
    loose = [axis for i, axis in enumerate("xyz")
             if std["inertia_origin"][i] > 0.3 * max(abs(float(inertia_o[i])), 1e-12)]
    if loose:
        notes.append(f"the inertia about {', '.join(loose)} is poorly determined (std > 30 %); "
                     + excitation_hint([f"I_{a}{a}" for a in loose], link))
    if std["mass"][0] > 0.1 * max(abs(fit.params[0]), 1e-12):
        notes.append("the mass is poorly determined (std > 10 %); " + excitation_hint(["m"], link))

    # Held-out check by cross-fitting: each fold of interleaved blocks is predicted by the fit
    # on the other folds; the link's own rows, that fit's biases removed.
    link_pos = np.searchsorted(rows, reg.rows)
    before_parts: list[FloatArray] = []
    after_parts: list[FloatArray] = []
    for f in range(p.folds):
        test = fold == f
        if not np.any(test):
            continue
        fit_f = fit_on(~test)
        corrected = force[test] - fit_f.offset - (nuis[test] @ fit_f.beta if nuis is not None else 0.0)
        before_parts.append(corrected[:, link_pos])
        after_parts.append((corrected - Y[test] @ fit_f.params)[:, link_pos])
    before = np.concatenate(before_parts)
    after = np.concatenate(after_parts)

    def rms(x: FloatArray) -> float:
        return float(np.sqrt(np.mean(x ** 2))) if x.size else math.nan

    groups = row_groups(reg.rows)
    group_rms = {}
    for gname, sel in (("base_force", groups == 0), ("base_moment", groups == 1), ("joints", groups == 2)):
        if np.any(sel):
            group_rms[gname] = (rms(before[:, sel]), rms(after[:, sel]))

    payload = Payload.from_params(link, fit.params)
    eigs = np.linalg.eigvalsh(pseudo_inertia(fit.params))
    min_eig = float(eigs.min())
    if min_eig < -1e-7 * max(float(np.abs(eigs).max()), 1e-12):  # below the LMI solver's tolerance
        notes.append(f"the estimate is not physically consistent (pseudo-inertia eigenvalue {min_eig:.3g}); "
                     "use --method lmi")
    t_used = t[keep]
    return Identification(
        payload=payload, params=fit.params, method=p.method, condition_number=cond,
        min_eig_pseudo_inertia=min_eig, param_std_ols=param_std, std=std,
        uncertainty_method=uncertainty_method,
        heldout_rms_before=rms(before), heldout_rms_after=rms(after), heldout_group_rms=group_rms,
        n_samples_fit=n_fit, n_samples_heldout=int(before.shape[0]),
        window=(float(t_used[0]), float(t_used[-1])), rows=rows,
        biases=_bias_values(robot, rows, fit, names),
        selection=selection, notes=tuple(notes),
    )


# --------------------------------------------------------------------------- output
def urdf_snippet(payload: Payload, name: str = "payload") -> str:
    """A URDF fixed joint and link that add ``payload`` to its link (inertial about the CoM)."""
    ixx, iyy, izz, ixy, ixz, iyz = payload.inertia
    cx, cy, cz = payload.com
    return (
        f'<joint name="{name}_joint" type="fixed">\n'
        f'  <parent link="{payload.link}"/>\n'
        f'  <child link="{name}"/>\n'
        f'  <origin xyz="0 0 0" rpy="0 0 0"/>\n'
        f'</joint>\n'
        f'<link name="{name}">\n'
        f'  <inertial>\n'
        f'    <origin xyz="{cx:.6g} {cy:.6g} {cz:.6g}" rpy="0 0 0"/>\n'
        f'    <mass value="{payload.mass:.6g}"/>\n'
        f'    <inertia ixx="{ixx:.6g}" ixy="{ixy:.6g}" ixz="{ixz:.6g}" '
        f'iyy="{iyy:.6g}" iyz="{iyz:.6g}" izz="{izz:.6g}"/>\n'
        f'  </inertial>\n'
        f'</link>\n'
    )


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | np.integer):
        return str(int(value))
    if isinstance(value, float | np.floating):
        x = float(value)
        if math.isnan(x):
            return "nan"
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        return repr(x)
    if isinstance(value, str):
        if "\n" in value:
            if "'''" in value:
                raise ValueError("cannot write ''' inside a TOML literal string")
            return "'''\n" + value + "'''"
        return json.dumps(value, ensure_ascii=False)  # JSON escapes are valid TOML basic strings
    if isinstance(value, list | tuple | np.ndarray):
        return "[" + ", ".join(_toml_value(v) for v in list(value)) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _toml_key(key: str) -> str:
    """A bare key when TOML allows one, else a quoted key (``"tau_offset.waist_yaw_joint"``)."""
    if key and all(ch.isascii() and (ch.isalnum() or ch in "_-") for ch in key):
        return key
    return _toml_value(key)


def to_toml(document: Mapping[str, Any]) -> str:
    """A small TOML writer: scalars, strings, arrays, and one level of nested tables."""
    lines: list[str] = []
    tables: list[tuple[str, Mapping[str, Any]]] = []
    for key, value in document.items():
        if isinstance(value, Mapping):
            tables.append((key, value))
        elif value is not None:
            lines.append(f"{_toml_key(key)} = {_toml_value(value)}")
    for name, table in tables:
        lines.append("")
        lines.append(f"[{_toml_key(name)}]")
        for key, value in table.items():
            if isinstance(value, Mapping):
                raise TypeError("to_toml writes one level of tables only")
            if value is not None:
                lines.append(f"{_toml_key(key)} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"


def payload_errors(estimate: Identification, truth: Payload) -> dict[str, Any]:
    """Errors against a known payload: mass [kg and %], CoM [m], inertia about CoM and origin [%]."""
    truth_params = truth.params()
    est_o = inertia_about_origin(estimate.params)
    truth_o = inertia_about_origin(truth_params)
    est_c = np.array(estimate.payload.inertia)
    truth_c = np.array(truth.inertia)
    return {
        "link_correct": estimate.payload.link == truth.link,
        "mass_error": estimate.payload.mass - truth.mass,
        "mass_error_percent": 100 * (estimate.payload.mass - truth.mass) / truth.mass,
        "com_error": float(np.linalg.norm(np.array(estimate.payload.com) - np.array(truth.com))),
        "inertia_diag_error_percent": list(100 * (est_c[:3] - truth_c[:3]) / truth_c[:3]),
        "inertia_origin_diag_error_percent": list(100 * (est_o[:3] - truth_o[:3]) / truth_o[:3]),
    }


def identification_document(result: Identification, *, dataset: str = "", baseline: str | None = None,
                            truth: Payload | None = None, urdf_name: str = "payload") -> dict[str, Any]:
    """The ``payload.toml`` document as a dict (see docs/identify.md for every field)."""
    pay = result.payload
    doc: dict[str, Any] = {
        "link": pay.link,
        "mass": pay.mass,
        "com": list(pay.com),
        "inertia": list(pay.inertia),
        "inertia_origin": list(inertia_about_origin(result.params)),
        "params": list(result.params),
        "method": result.method,
        "window": list(result.window),
        "condition_number": result.condition_number,
        "min_eig_pseudo_inertia": result.min_eig_pseudo_inertia,
        "heldout_rms_before": result.heldout_rms_before,
        "heldout_rms_after": result.heldout_rms_after,
        "heldout_reduction": result.heldout_reduction,
        "n_samples_fit": result.n_samples_fit,
        "n_samples_heldout": result.n_samples_heldout,
        "dataset": dataset,
        "baseline": baseline if baseline else "",
        "urdf": urdf_snippet(pay, urdf_name),
        "uncertainty": {
            "method": result.uncertainty_method,
            "mass": float(result.std["mass"][0]),
            "com": list(result.std["com"]),
            "inertia": list(result.std["inertia"]),
            "inertia_origin": list(result.std["inertia_origin"]),
            "params_ols": list(result.param_std_ols),
        },
        "heldout_groups": {f"{k}_before": v[0] for k, v in result.heldout_group_rms.items()}
        | {f"{k}_after": v[1] for k, v in result.heldout_group_rms.items()},
    }
    if result.biases:
        doc["biases"] = dict(result.biases)
    if result.selection is not None:
        sel = result.selection
        doc["selection"] = {
            "best": sel.best, "runner_up": sel.runner_up, "margin": sel.margin,
            "confidence": sel.confidence, "explained_best": sel.explained[sel.best],
            "explained_runner_up": sel.explained[sel.runner_up],
        }
    if truth is not None:
        doc["truth"] = {"link": truth.link, "mass": truth.mass, "com": list(truth.com),
                        "inertia": list(truth.inertia)} | payload_errors(result, truth)
    if result.notes:
        doc["notes"] = list(result.notes)
    return doc


# --------------------------------------------------------------------------- from signals
class ResidualSeries(NamedTuple):
    """What identification reads from a log: ``t`` (N,) [s], ``q`` (N, nq), ``v`` (N, nv),
    ``a`` (N, nv) kinematic accelerations, ``residual`` (N, nv) untared δE [N, N·m];
    ``nuisance`` (N, nv, n_b): the change of δE per unit of each constant sensor bias named
    in ``nuisance_names`` (``bias_columns``); ``kernel``: the filter ``K`` (odd length, at the
    period of ``t``) that ``a`` carries and that ``residual`` and ``nuisance`` were made
    consistent with (``residual_series``), to give ``identify_payload``; None: no filter;
    ``accel_response`` (N, nv, 3): the change of ``a`` per unit accelerometer bias on each IMU
    axis (``accelerometer_response``; with the bias columns only)."""

    t: FloatArray
    q: FloatArray
    v: FloatArray
    a: FloatArray
    residual: FloatArray
    nuisance: FloatArray | None = None
    nuisance_names: tuple[str, ...] = ()
    kernel: FloatArray | None = None
    accel_response: FloatArray | None = None

    def select(self, mask: NDArray[np.bool_]) -> ResidualSeries:
        return ResidualSeries(self.t[mask], self.q[mask], self.v[mask], self.a[mask], self.residual[mask],
                              None if self.nuisance is None else self.nuisance[mask], self.nuisance_names,
                              self.kernel,
                              None if self.accel_response is None else self.accel_response[mask])


def residual_series(robot: RobotModel, frame: Any, *, biases: bool = True,
                    consistent: bool = True) -> ResidualSeries:
    """Untared δE with kinematic accelerations from a dataset table (``signals.parquet``).

    Runs the ``state`` stage, the ``accel`` stage without its equation-of-motion rows
    (``sigma_eom=None``: the accelerations come from IMU, differentiated gyro, differentiated
    joint velocities and stance contacts alone, so the payload's force is not pulled into
    them) and the ``wrench`` residual without tare. With ``biases``, also the nuisance
    columns of constant F/T and accelerometer biases (``bias_columns``) and the accelerations'
    response to an accelerometer bias (``accelerometer_response``, for ``identify_payload``).

    ``consistent`` (default): every term of the equation carries the filter ``K``
    (``derivative_kernel``) that the ``accel`` stage's Savitzky–Golay derivative puts on the
    gyro and joint rates ("filter both sides"): the accelerometer is filtered by ``K``
    before the ``accel`` solve, so ``â ≈ K * a``, and
    ``δE = [RNEA(q, v, â) − RNEA(q, v, 0)] + K * [RNEA(q, v, 0) − τ − Σ J_sᵀ f_s]``
    (``kernel_consistent``), which is ``K * δE_true`` up to the variation of ``M(q)`` across
    the 0.1 s filter. Otherwise the measured torques and wrenches enter unfiltered against
    low-passed accelerations and the robot's own ``M(q) (â − a)`` (~2.5e-4 s² ω² of its
    inertial force) is read as payload. ``kernel`` is returned for ``identify_payload``.
    ``consistent=False``: the plain ``RNEA(q, v, â) − τ − Σ J_sᵀ f_s``.
    """
    from virtualskin.pipeline import accel as accel_stage
    from virtualskin.pipeline import dynamics as dyn
    from virtualskin.pipeline import state as state_stage
    from virtualskin.pipeline import wrench as wrench_stage

    signals = dyn.signals_from_frame(robot, frame)
    state = state_stage.run_state(robot, signals, state_stage.StateParams())
    accel_params = accel_stage.AccelParams(sigma_eom=None)
    kernel = acceleration_kernel(signals.t, accel_params) if consistent else None
    if kernel is not None:
        signals = replace(signals, imu_acc=convolve_time(signals.imu_acc, kernel))
    accel = accel_stage.run_accel(robot, signals, state, accel_params)
    delta = np.asarray(wrench_stage.residual(robot, signals, state, accel.a))
    if kernel is not None:
        still = np.asarray(wrench_stage.residual(robot, signals, state, np.zeros_like(accel.a)))
        delta = kernel_consistent(delta, still, kernel)
    series = ResidualSeries(signals.t, state.q, state.v, accel.a, delta, kernel=kernel)
    if not biases:
        return series
    response = accelerometer_response(robot, signals, state, accel.a, accel_params)
    nuisance, names = bias_columns(robot, signals, state, accel.a, accel_params, kernel, response)
    return series._replace(nuisance=nuisance, nuisance_names=names, accel_response=response)


def accelerometer_response(robot: RobotModel, signals: Any, state: Any, a: FloatArray, accel_params: Any
                           ) -> FloatArray:
    """``Δa_k`` (N, nv, 3): the change of the kinematic accelerations ``a`` (N, nv) per unit
    accelerometer bias [m/s²] on IMU axis ``k``; the ``accel`` stage is linear in its
    measurements, so it is solved again with the bias added (``accel_params``: the
    ``accel.AccelParams`` that gave ``a``)."""
    from virtualskin.pipeline import accel as accel_stage

    out = np.empty((*np.shape(a), 3))
    for k in range(3):
        shifted = signals.imu_acc.copy()
        shifted[:, k] += 1.0
        shifted_a = accel_stage.run_accel(robot, replace(signals, imu_acc=shifted), state, accel_params).a
        out[:, :, k] = shifted_a - a
    return out


def correct_accelerometer_bias(series: ResidualSeries, bias: FloatArray) -> ResidualSeries:
    """``series`` as measured by an accelerometer without ``bias`` (3,) [m/s², IMU frame]:
    ``a − Δa bias`` and ``δE − N_imu bias`` (``accel_response`` and the ``imu.b*`` nuisance
    columns, from ``residual_series(..., biases=True)``). For ``--baseline``: both logs come
    from the same sensor, so δE's share of the bias cancels, but not the regressor's."""
    names = list(series.nuisance_names)
    if (series.accel_response is None or series.nuisance is None
            or not all(name in names for name in IMU_BIAS_NAMES)):
        raise PipelineError("correcting an accelerometer bias needs the accelerometer response and "
                            "bias columns: residual_series(..., biases=True)")
    b = np.asarray(bias, dtype=float).reshape(3)
    columns = series.nuisance[:, :, [names.index(name) for name in IMU_BIAS_NAMES]]
    return series._replace(a=series.a - series.accel_response @ b, residual=series.residual - columns @ b)


def acceleration_kernel(t: FloatArray, accel_params: Any) -> FloatArray:
    """The filter ``K`` (``derivative_kernel``) of the ``accel`` stage's derivative on a log of
    times ``t`` (N,) [s], for ``accel_params`` (an ``accel.AccelParams``)."""
    from virtualskin.pipeline import accel as accel_stage
    from virtualskin.pipeline import dynamics as dyn

    dt = dyn.sample_period(np.asarray(t, dtype=float))
    window = accel_stage.derivative_window(dt, accel_params.derivative_window_s,
                                           accel_params.derivative_polyorder, len(t))
    return derivative_kernel(dt, window, accel_params.derivative_polyorder)


def bias_columns(robot: RobotModel, signals: Any, state: Any, a: FloatArray, accel_params: Any,
                 kernel: FloatArray | None = None, response: FloatArray | None = None
                 ) -> tuple[FloatArray, tuple[str, ...]]:
    """How δE (N, nv) changes per unit of each constant sensor bias: (N, nv, n_b) and names.

    - ``ft.<sensor>.<axis>`` [per N or N·m]: a constant bias ``e_k`` on an F/T reading (sensor
      frame) adds ``−J_sᵀ e_k`` to δE (``K * (−J_sᵀ e_k)`` with the filter ``kernel``, like
      every measured term of ``residual_series``).
    - ``imu.b<axis>`` [per m/s²]: a constant accelerometer bias changes the kinematic
      accelerations by ``Δa_k`` (the ``accel`` stage is linear in its measurements: solved
      again with the bias added) and δE by ``M(q) Δa_k = RNEA(q, v, a + Δa_k) − RNEA(q, v, a)``
      (a constant passes ``K`` unchanged, so ``signals`` may hold the filtered accelerometer);
      ``response``: ``Δa`` (N, nv, 3) if already computed (``accelerometer_response``).

    Joint-torque offsets are constant per joint row and handled by ``fit_payload`` itself.
    """
    from virtualskin.pipeline import dynamics as dyn

    est = dyn.estimator_model(robot)
    terms = dyn.frame_terms(est, state.q, state.v, dyn.stage_frames(robot, est))
    n_ft = len(robot.ft_frame_ids)
    jac = terms.jacobian[:, terms.index(robot.ft_frame_ids)] if n_ft else np.zeros((len(a), 0, 6, robot.nv))
    columns = [-jac[:, s, k, :] for s in range(n_ft) for k in range(6)]
    if kernel is not None:
        columns = [convolve_time(column, kernel) for column in columns]
    names = [f"ft.{sensor.name}.{axis}" for sensor in robot.config.ft_sensors
             for axis in ("fx", "fy", "fz", "tx", "ty", "tz")]
    if response is None:
        response = accelerometer_response(robot, signals, state, a, accel_params)
    base = dyn.rnea(est, state.q, state.v, a)
    for k, name in enumerate(IMU_BIAS_NAMES):
        columns.append(dyn.rnea(est, state.q, state.v, a + response[:, :, k]) - base)
        names.append(name)
    return np.stack(columns, axis=2), tuple(names)


def subtract_baseline(series: ResidualSeries, t_baseline: FloatArray, residual_baseline: FloatArray,
                      tolerance_s: float | None = None) -> ResidualSeries:
    """``δE − δE_baseline`` with the baseline interpolated (linearly) onto ``series.t``.

    Both logs start at t = 0 (the dataset convention) and must last the same time within
    ``tolerance_s`` (default: two sample periods of the coarser log, at least 1 % of it).
    """
    t = np.asarray(series.t, dtype=float)
    tb = np.asarray(t_baseline, dtype=float)
    rb = np.asarray(residual_baseline, dtype=float)
    if rb.shape != (tb.shape[0], series.residual.shape[1]):
        raise PipelineError(f"baseline residual has shape {rb.shape}, expected ({tb.shape[0]}, "
                            f"{series.residual.shape[1]}): is it a log of the same robot?")
    if tb.shape[0] < 2:
        raise PipelineError("the baseline log has fewer than 2 samples")
    span, span_b = float(t[-1] - t[0]), float(tb[-1] - tb[0])
    dt = max(float(np.median(np.diff(t))), float(np.median(np.diff(tb))))
    tol = tolerance_s if tolerance_s is not None else max(2 * dt, 0.01 * span)
    if abs(span - span_b) > tol or abs(float(t[0] - tb[0])) > tol:
        raise PipelineError(
            f"the baseline cannot be aligned: it spans {tb[0]:.3f}–{tb[-1]:.3f} s, the log "
            f"{t[0]:.3f}–{t[-1]:.3f} s (tolerance {tol:.3f} s); record the same motion for the "
            "same duration")
    inside = np.clip(t, tb[0], tb[-1])
    aligned = np.stack([np.interp(inside, tb, rb[:, k]) for k in range(rb.shape[1])], axis=1)
    return series._replace(residual=series.residual - aligned)


def subtract_baseline_debiased(robot: RobotModel, series: ResidualSeries, baseline: ResidualSeries,
                               params: IdentifyParams | None = None) -> ResidualSeries:
    """``subtract_baseline`` of two logs of one accelerometer, its bias removed from both first.

    The bias cancels in ``δE − δE_baseline`` but stays in the accelerations the regressor is
    built from (``identify_payload``), so it is fitted on ``series`` alone (with the bias
    columns, ``params`` otherwise; ``bootstrap`` off) and removed from both logs
    (``correct_accelerometer_bias``). Both series need ``residual_series(..., biases=True)``.
    """
    subtract_baseline(series, baseline.t, baseline.residual)  # a misaligned baseline fails first
    p = replace(params or IdentifyParams(), biases=True, bootstrap=0)
    alone = identify_payload(robot, series.t, series.q, series.v, series.a, series.residual, p,
                             nuisance=series.nuisance, nuisance_names=series.nuisance_names,
                             kernel=series.kernel, accel_response=series.accel_response)
    bias = accelerometer_bias(alone)
    base = correct_accelerometer_bias(baseline, bias)
    return subtract_baseline(correct_accelerometer_bias(series, bias), base.t, base.residual)


def parse_window(text: str | None, t: FloatArray) -> tuple[float, float]:
    """``"T0:T1"`` [s] (either side may be empty) → ``(t0, t1)``, checked against the log's span."""
    t = np.asarray(t, dtype=float)
    lo, hi = float(t[0]), float(t[-1])
    if text is None or text.strip() in ("", ":"):
        return lo, hi
    parts = text.split(":")
    if len(parts) != 2:
        raise PipelineError(f"window '{text}' must be T0:T1 in seconds (e.g. 2:18, 2:, :18)")
    try:
        t0 = float(parts[0]) if parts[0].strip() else lo
        t1 = float(parts[1]) if parts[1].strip() else hi
    except ValueError as err:
        raise PipelineError(f"window '{text}' must be T0:T1 in seconds (e.g. 2:18)") from err
    eps = 1e-9 + 1e-9 * abs(hi)
    if t1 <= t0:
        raise PipelineError(f"window '{text}': T1 must exceed T0")
    if t0 < lo - eps or t1 > hi + eps:
        raise PipelineError(f"window {t0:g}:{t1:g} s lies outside the log, which spans "
                            f"{lo:g}:{hi:.6g} s")
    return t0, t1
