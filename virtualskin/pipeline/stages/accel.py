"""Stage ``accel``: generalized accelerations by the weighted least squares of the paper's Eq. (3).

Per sample the unknown is ``a = v̇`` (nv,), Pinocchio's convention (base linear and angular
acceleration in B, then joints). Each row block ``k`` says ``A_k a ≈ b_k`` with a slack
``δ_k = A_k a − b_k`` of weight ``Q_k`` (diagonal), and ``a`` minimizes ``Σ_k δ_kᵀ Q_k δ_k``:

- ``eom`` (δE): ``M a = [0; τ] + Σ J_sᵀ f_s − h``, the equation of motion of the estimator
  model (massless feet, F/T wrenches ``f_s`` at the sensor frames, see ``dynamics``);
- ``imu`` (δI): the accelerometer, rigid-body kinematics at the IMU site S (not the base
  origin): ``R_BSᵀ (v̇_lin + ω × v_lin + ω̇ × r + ω × (ω × r)) − R_WSᵀ g = imu_acc``;
- ``gyro`` (δG): ``R_BSᵀ ω̇ = d/dt gyro`` (the differentiated gyro);
- ``joints`` (δO): ``a_joints = d/dt dq`` (the differentiated joint velocities);
- ``contact_<name>`` (δi): ``J_c a + J̇_c v = 0`` while the foot is in contact (its F/T
  normal force above a threshold), weight 0 otherwise.

``build_problem`` builds the blocks (STYLE rule 4); ``solve_numpy`` solves the normal
equations of all samples at once (a Schur complement on the base, ``solve_schur``; the dense
``solve_dense`` is its reference), ``solve_cvxpy`` states the same problem for cvxpy +
Clarabel (the reference, and the one that takes inequality constraints). The weights and
the derivative filter are discussed in docs/estimator.md.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numba
import numpy as np

from virtualskin.errors import PipelineError
from virtualskin.models.conventions import GRAVITY_WORLD, BoolArray, FloatArray, IntArray, skew
from virtualskin.models.kinematics import joint_support
from virtualskin.pipeline import dynamics as dyn
from virtualskin.pipeline.stages.stance import contact_mask, contact_rules

if TYPE_CHECKING:
    from numpy.typing import NDArray

    from virtualskin.models.robot import RobotModel
    from virtualskin.pipeline.dynamics import Signals
    from virtualskin.pipeline.stages.state import State


WEIGHT_CHOICES = ("noise", "paper")
SOLVER_CHOICES = ("numpy", "cvxpy")
PAPER_WEIGHTS = {"eom": 1.0, "imu": 1e4, "gyro": 1.0, "joints": 1.0, "contact": 1e4}
"""The paper's slack weights (Sec. II-A): QδE 1, QδI 1e4, QδG 1, QδO 1, Qδi 1e4."""


@dataclass(frozen=True)
class AccelParams:
    """Parameters of the ``accel`` stage.

    ``weights``: ``noise`` (default: inverse noise variances below, δE nearly free) or
    ``paper`` (the paper's constants, see ``PAPER_WEIGHTS``).
    ``solver``: ``numpy`` (the normal equations of every sample: a Schur complement on the
    base, compiled, ``solve_numpy``) or ``cvxpy`` (Clarabel, per sample).
    ``derivative_window_s``: length of the Savitzky–Golay differentiation window [s].
    ``derivative_polyorder``: degree of the local polynomial fit (2: exact on quadratics;
    3 is exact on cubics but passes about 2.5 times more noise).
    ``contact_force_threshold_n``: a foot is in contact when the world-vertical component of
    its F/T force exceeds this [N].
    ``sigma_imu_acc``: accelerometer white-noise standard deviation per sample [m/s²].
    ``sigma_gyro``: gyro white-noise standard deviation per sample [rad/s].
    ``sigma_dq``: joint-velocity white-noise standard deviation per sample [rad/s].
    ``sigma_contact_lin``, ``sigma_contact_ang``: how far a stance foot's acceleration strays
    from zero (compliant contact, micro-slip) [m/s², rad/s²].
    ``sigma_eom``: standard deviation given to the equation-of-motion slack δE [N, N·m], or
    None (default): δE free, the ``eom`` block left out. δE carries the unknown external
    force, whose prior is uninformative: the accelerations must come from the kinematic
    sensors alone for δE to be unbiased (docs/estimator.md). A large finite value (1e3)
    keeps the block "nearly free"; None is its limit and skips the mass matrix.
    """

    weights: str = "noise"
    solver: str = "numpy"
    derivative_window_s: float = 0.1
    derivative_polyorder: int = 2
    contact_force_threshold_n: float = 20.0
    sigma_imu_acc: float = 0.04
    sigma_gyro: float = 0.0055
    sigma_dq: float = 0.02
    sigma_contact_lin: float = 0.05
    sigma_contact_ang: float = 0.1
    sigma_eom: float | None = None

    def __post_init__(self) -> None:
        if self.weights not in WEIGHT_CHOICES:
            raise PipelineError(f"accel weights '{self.weights}' do not exist; choices: "
                                + ", ".join(WEIGHT_CHOICES))
        if self.solver not in SOLVER_CHOICES:
            raise PipelineError(f"accel solver '{self.solver}' does not exist; choices: "
                                + ", ".join(SOLVER_CHOICES))
        if self.derivative_polyorder < 1:
            raise PipelineError("accel derivative_polyorder must be ≥ 1")
        for name in ("derivative_window_s", "sigma_imu_acc", "sigma_gyro", "sigma_dq",
                     "sigma_contact_lin", "sigma_contact_ang", "sigma_eom"):
            if name == "sigma_eom" and self.sigma_eom is None:
                continue
            if not getattr(self, name) > 0:
                raise PipelineError(f"accel {name} must be > 0, got {getattr(self, name)}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Accel:
    """Output of ``accel``.

    ``a``: (N, nv) generalized accelerations v̇ (Pinocchio convention: base linear [m/s²]
    and angular [rad/s²] in B, then joints [rad/s²]). ``contact``: (N, n_contacts) bool,
    ``config.contacts`` order.
    """

    a: FloatArray
    contact: NDArray[np.bool_]


@dataclass(frozen=True)
class Block:
    """Rows ``A a[cols] ≈ b`` of one kind, weighted, over all samples.

    ``A``: (N, r, w) acting on the ``w`` columns ``col_start:col_start + w`` of ``a``;
    ``b``: (N, r); ``weight``: (N, r) diagonal of Q (0 drops a row).
    """

    name: str
    A: FloatArray
    b: FloatArray
    weight: FloatArray
    col_start: int = 0
    identity: bool = False
    """``A`` is the identity (a hint the numpy solver uses; ``A`` is still stored)."""
    support: BoolArray | None = None
    """(w,) the columns of ``A`` that may be nonzero: the others are exactly zero in every
    sample (a hint ``schur_layout`` reads instead of scanning ``A``; None: it scans)."""

    @property
    def cols(self) -> slice:
        return slice(self.col_start, self.col_start + self.A.shape[2])


@dataclass(frozen=True)
class AccelProblem:
    """The weighted least-squares problem of every sample: ``min Σ_k ‖A_k a − b_k‖²_{Q_k}``."""

    blocks: tuple[Block, ...]
    nv: int

    @property
    def n_samples(self) -> int:
        return int(self.blocks[0].A.shape[0])

    def block(self, name: str) -> Block:
        for blk in self.blocks:
            if blk.name == name:
                return blk
        raise PipelineError(f"accel problem has no block '{name}'; blocks: "
                            + ", ".join(b.name for b in self.blocks))

    def stacked(self, sample: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Dense ``A`` (m, nv), ``b`` (m,), ``weight`` (m,) of one sample."""
        rows_A, rows_b, rows_w = [], [], []
        for blk in self.blocks:
            A = np.zeros((blk.A.shape[1], self.nv))
            A[:, blk.cols] = blk.A[sample]
            rows_A.append(A)
            rows_b.append(blk.b[sample])
            rows_w.append(blk.weight[sample])
        return np.vstack(rows_A), np.concatenate(rows_b), np.concatenate(rows_w)


@dataclass(frozen=True)
class Inequalities:
    """Linear inequalities ``G a ≤ h`` per sample: ``G`` (N, p, nv), ``h`` (N, p)."""

    G: FloatArray
    h: FloatArray


@dataclass(frozen=True)
class Measurements:
    """The kinematic measurements of Eq. (3) over samples.

    ``imu_acc``: (N, 3) proper acceleration in S [m/s²]; ``gyro_rate``: (N, 3) derivative of
    the gyro reading, in S [rad/s²]; ``joint_acc``: (N, nj) derivative of the joint
    velocities [rad/s²]; ``contact``: (N, n_contacts) bool.
    """

    imu_acc: FloatArray
    gyro_rate: FloatArray
    joint_acc: FloatArray
    contact: NDArray[np.bool_]


# --------------------------------------------------------------------------- differentiation
def derivative_window(dt: float, window_s: float, polyorder: int, n_samples: int) -> int:
    """Odd number of samples of the Savitzky–Golay window for ``window_s`` [s] at period ``dt``."""
    window = round(window_s / dt) // 2 * 2 + 1
    window = max(window, polyorder + 1 + (polyorder % 2 == 0))
    if window > n_samples:
        window = n_samples if n_samples % 2 else n_samples - 1
    if window <= polyorder:
        raise PipelineError(f"{n_samples} samples are too few for a derivative filter of order "
                            f"{polyorder}")
    return window


def savgol_derivative(x: FloatArray, dt: float, window: int, polyorder: int) -> FloatArray:
    """Time derivative (N, k) of ``x`` (N, k) by a centred Savitzky–Golay filter.

    Each sample's derivative is that of the degree-``polyorder`` polynomial fitted by least
    squares to the ``window`` samples centred on it (asymmetric windows at the ends). It has
    no delay (offline, non-causal), is exact for polynomials up to ``polyorder`` and
    low-passes the rest. On a symmetric window the slope of an even order equals that of
    the order below (order 2 = a centred local line): its bias is ``x⃛ Σk⁴/(6 Σk²) dt²``.
    """
    from scipy.signal import savgol_coeffs

    x = np.asarray(x, dtype=float)
    n, half = x.shape[0], window // 2
    if n < 2 * window or x.ndim != 2:  # short: the edges' fits are most of it
        return savgol_derivative_reference(x, dt, window, polyorder)
    out = np.empty_like(x)
    # the centre: Σ_k c_k (x[n+k] − x[n−k]), c odd in k (the derivative of a centred fit)
    coeffs = np.asarray(savgol_coeffs(window, polyorder, deriv=1, delta=dt, use="dot"))
    _odd_correlate(np.ascontiguousarray(x), coeffs[half + 1:], out)
    # the ends: the polynomial fits to the first and last windows (scipy's "interp" mode),
    # each a fixed linear map of the window's samples
    edge = _edge_derivative_matrix(dt, window, polyorder)
    out[:half] = edge[:half] @ x[:window]
    out[n - half:] = edge[window - half:] @ x[n - window:]
    return out


def _edge_derivative_matrix(dt: float, window: int, polyorder: int) -> FloatArray:
    """(window, window) [1/s]: row ``i`` maps a window's samples to the derivative, at its
    sample ``i``, of their least-squares polynomial of degree ``polyorder`` (positions
    centred and scaled to [−1, 1] for conditioning)."""
    half = window // 2
    u = (np.arange(window) - half) / max(half, 1)
    powers = np.arange(polyorder + 1)
    V = u[:, None] ** powers  # (window, p + 1)
    dV = np.zeros_like(V)
    dV[:, 1:] = powers[1:] * u[:, None] ** (powers[1:] - 1)
    return np.asarray(dV @ np.linalg.pinv(V)) / (max(half, 1) * dt)


def savgol_derivative_reference(x: FloatArray, dt: float, window: int, polyorder: int
                                ) -> FloatArray:
    """``savgol_derivative`` by scipy's ``savgol_filter`` over the whole log (the reference)."""
    from scipy.signal import savgol_filter

    return np.asarray(savgol_filter(x, window, polyorder, deriv=1, delta=dt, axis=0,
                                    mode="interp"))


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _odd_correlate(x: FloatArray, right: FloatArray, out: FloatArray
                   ) -> None:  # pragma: no cover (compiled)
    """``out[n] = Σ_{k=1..h} right[k−1] (x[n+k] − x[n−k])`` for the samples h ≤ n < N − h."""
    n_samples, n_cols = x.shape
    half = right.shape[0]
    for n in range(half, n_samples - half):
        for j in range(n_cols):
            out[n, j] = 0.0
        for k in range(half):
            c = right[k]
            for j in range(n_cols):
                out[n, j] += c * (x[n + k + 1, j] - x[n - k - 1, j])


def derivative_noise_gain(dt: float, window: int, polyorder: int) -> float:
    """Standard deviation of the centred derivative of unit white noise [1/s]: ``‖c‖``."""
    from scipy.signal import savgol_coeffs

    return float(np.linalg.norm(savgol_coeffs(window, polyorder, deriv=1, delta=dt)))


# --------------------------------------------------------------------------- contacts
# --------------------------------------------------------------------------- weights
def row_weights(params: AccelParams, dt: float, window: int) -> dict[str, FloatArray]:
    """Diagonal weights per block kind (``eom``, ``imu``, ``gyro``, ``joints``, ``contact``).

    A length-1 array is one weight for all rows of the block. ``paper``: the paper's
    constants. ``noise``: inverse variances; the derivative rows' variances follow from the
    sensor noise through the filter, ``σ_rate = σ · ‖c‖`` (``derivative_noise_gain``), and
    ``eom`` is absent when ``sigma_eom`` is None (δE free).
    """
    if params.weights == "paper":
        return {k: np.array([v]) for k, v in PAPER_WEIGHTS.items()}
    gain = derivative_noise_gain(dt, window, params.derivative_polyorder)
    weights = {
        "imu": np.array([1.0 / params.sigma_imu_acc**2]),
        "gyro": np.array([1.0 / (params.sigma_gyro * gain) ** 2]),
        "joints": np.array([1.0 / (params.sigma_dq * gain) ** 2]),
        "contact": np.concatenate([np.full(3, 1.0 / params.sigma_contact_lin**2),
                                   np.full(3, 1.0 / params.sigma_contact_ang**2)]),
    }
    if params.sigma_eom is not None:
        weights["eom"] = np.array([1.0 / params.sigma_eom**2])
    return weights


# --------------------------------------------------------------------------- the problem
def frame_rows(values: FloatArray, index: list[int]) -> FloatArray:
    """``values[:, index]`` of per-frame terms (N, nf, ...): a view, not a copy, when the
    frames are consecutive (``stage_frames`` puts the F/T sensors, then the contacts)."""
    if index and index == list(range(index[0], index[0] + len(index))):
        return values[:, index[0]:index[0] + len(index)]
    return values[:, index]


def frame_support(est: dyn.EstimatorModel, frame_id: int) -> BoolArray:
    """(nv,) the columns of ``a`` a frame's Jacobian can have nonzero: the velocity
    coordinates of the joints that support the frame (the base and its chain). Pinocchio
    writes only these columns of ``getFrameJacobian`` (the kernels and the reference loop
    pass it a zeroed matrix), so the others are exactly zero, whatever the state."""
    return joint_support(est.model, [est.model.frames[frame_id].parentJoint])[0]


def imu_terms_reference(v: FloatArray, r: FloatArray, R_BS: FloatArray,
                        R_world_base: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The base-mounted IMU row's drift ``ω × v_lin + ω × (ω × r)`` (N, 3) [m/s²] (in B)
    and ``R_BSᵀ R_WBᵀ g`` (N, 3) [m/s²]: ``v`` (N, nv), the lever ``r`` (3,) [m],
    ``R_BS`` (3, 3), ``R_world_base`` (N, 3, 3). numpy: the reference of ``imu_terms``."""
    omega = v[:, 3:6]
    drift = np.cross(omega, v[:, 0:3]) + np.cross(omega, np.cross(omega, r))
    return drift, np.einsum("ij,nkj,k->ni", R_BS.T, R_world_base, GRAVITY_WORLD)


def imu_terms(v: FloatArray, r: FloatArray, R_BS: FloatArray, R_world_base: FloatArray
              ) -> tuple[FloatArray, FloatArray]:
    """``imu_terms_reference`` in one compiled pass over the samples (the same bits)."""
    n = v.shape[0]
    drift, gravity = np.empty((n, 3)), np.empty((n, 3))
    _imu_kernel(np.ascontiguousarray(v, dtype=float), np.asarray(r, dtype=float),
                np.asarray(R_BS, dtype=float), np.ascontiguousarray(R_world_base, dtype=float),
                GRAVITY_WORLD.astype(float), drift, gravity)
    return drift, gravity


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _imu_kernel(v: FloatArray, r: FloatArray, R_BS: FloatArray, R_world_base: FloatArray,
                g: FloatArray, drift: FloatArray, gravity: FloatArray
                ) -> None:  # pragma: no cover (compiled)
    """``imu_terms_reference`` per sample with numpy's operations in its order: each cross
    product ``(a₁b₂ − a₂b₁, a₂b₀ − a₀b₂, a₀b₁ − a₁b₀)``, the einsum's sum over ``k`` then
    ``j`` of ``R_BS[j, i] R_WB[k, j] g[k]``."""
    for s in range(v.shape[0]):
        w0, w1, w2 = v[s, 3], v[s, 4], v[s, 5]
        u0, u1, u2 = v[s, 0], v[s, 1], v[s, 2]
        e0, e1, e2 = w1 * r[2] - w2 * r[1], w2 * r[0] - w0 * r[2], w0 * r[1] - w1 * r[0]
        drift[s, 0] = (w1 * u2 - w2 * u1) + (w1 * e2 - w2 * e1)
        drift[s, 1] = (w2 * u0 - w0 * u2) + (w2 * e0 - w0 * e2)
        drift[s, 2] = (w0 * u1 - w1 * u0) + (w0 * e1 - w1 * e0)
        for i in range(3):
            acc = 0.0
            for k in range(3):
                for j in range(3):
                    acc += R_BS[j, i] * R_world_base[s, k, j] * g[k]
            gravity[s, i] = acc


def build_problem(robot: RobotModel, q: FloatArray, v: FloatArray, tau_joints: FloatArray,
                  ft: FloatArray, measurements: Measurements, weights: dict[str, FloatArray],
                  *, bias: FloatArray | None = None, terms: dyn.FrameTerms | None = None,
                  est: dyn.EstimatorModel | None = None) -> AccelProblem:
    """The blocks of Eq. (3) for every sample (see the module docstring).

    ``q`` (N, nq), ``v`` (N, nv): the state; ``tau_joints`` (N, nj) [N·m]; ``ft`` (N, n_ft, 6);
    ``weights``: per block kind as from ``row_weights`` (a length-1 array broadcasts over the
    block's rows). ``bias`` (N, nv) ``h(q, v)`` and ``terms`` (frames of ``dynamics.stage_frames``,
    with the mass matrix) are computed when not given; ``est``: the estimator model ``terms``
    were computed with (built when not given).
    """
    est = est if est is not None else dyn.estimator_model(robot)
    nv, n = est.nv, q.shape[0]
    frames = dyn.stage_frames(robot, est)
    with_eom = "eom" in weights
    if terms is None or terms.frame_ids != frames or (with_eom and terms.mass_matrix is None):
        terms = dyn.frame_terms(est, q, v, frames, with_mass=with_eom)
    contacts = terms.index(robot.contact_frame_ids)
    J_c = frame_rows(terms.jacobian, contacts)
    drift_c = frame_rows(terms.drift, contacts)

    def full(kind: str, rows: int) -> FloatArray:
        return np.broadcast_to(weights[kind], (n, rows)).astype(float)

    blocks: list[Block] = []
    if with_eom:
        if bias is None:
            bias = dyn.rnea(est, q, v, np.zeros_like(v))
        if terms.mass_matrix is None:
            raise PipelineError("accel: the eom block needs the mass matrix in 'terms'")
        J_ft = terms.jacobian[:, terms.index(robot.ft_frame_ids)]
        rhs = dyn.joint_torques_full(tau_joints) + dyn.jacobian_transpose_wrench(J_ft, ft) - bias
        blocks.append(Block("eom", terms.mass_matrix, rhs, full("eom", nv)))

    if est.imu_on_base:
        R_BS, r = est.R_base_imu, est.p_base_imu
        A_imu = np.zeros((n, 3, 6))
        A_imu[:, :, 0:3] = R_BS.T
        A_imu[:, :, 3:6] = -R_BS.T @ skew(r)
        accel_drift, g_imu = imu_terms(v, r, R_BS, dyn.R_world_base_of(q))
        b_imu = measurements.imu_acc - accel_drift @ R_BS + g_imu
        blocks.append(Block("imu", A_imu, b_imu, full("imu", 3), 0))
        A_gyro = np.broadcast_to(R_BS.T, (n, 3, 3)).copy()
        blocks.append(Block("gyro", A_gyro, measurements.gyro_rate, full("gyro", 3), 3))
    else:
        imu = terms.index((robot.imu_frame_id,))[0]
        J_s = terms.jacobian[:, imu]
        drift_s = terms.drift[:, imu]
        v_s = np.einsum("nrv,nv->nr", J_s, v)
        g_imu = np.einsum("nkj,k->nj", terms.R_world_frame[:, imu], GRAVITY_WORLD)
        b_imu = (measurements.imu_acc - drift_s[:, 0:3] - np.cross(v_s[:, 3:6], v_s[:, 0:3])
                 + g_imu)
        support = frame_support(est, robot.imu_frame_id)
        blocks.append(Block("imu", J_s[:, 0:3], b_imu, full("imu", 3), support=support))
        blocks.append(Block("gyro", J_s[:, 3:6], measurements.gyro_rate - drift_s[:, 3:6],
                            full("gyro", 3), support=support))
    nj = nv - 6
    A_joints = np.broadcast_to(np.eye(nj), (n, nj, nj))
    blocks.append(Block("joints", A_joints, measurements.joint_acc, full("joints", nj), 6,
                        identity=True))
    for c, contact in enumerate(robot.config.contacts):
        w = full("contact", 6) * measurements.contact[:, c:c + 1]
        blocks.append(Block(f"contact_{contact.name}", J_c[:, c], -drift_c[:, c], w,
                            support=frame_support(est, robot.contact_frame_ids[c])))
    return AccelProblem(tuple(blocks), nv)


# --------------------------------------------------------------------------- solvers
SOLVE_CHUNK = 128
"""Samples per batch of ``solve_numpy``: small enough for the (chunk, nv, nv) arrays to stay in
cache, large enough to amortize numpy's per-call overhead."""


def coupled_columns(problem: AccelProblem) -> NDArray[np.intp]:
    """Sorted columns of ``a`` that some non-identity block touches (a nonzero coefficient in
    some sample): ``(c,)``. The others meet identity blocks only, so their rows and columns
    of ``H`` are diagonal."""
    used = np.zeros(problem.nv, dtype=bool)
    for blk in sorted((b for b in problem.blocks if not b.identity), key=lambda b: b.A.size):
        if not used[blk.cols].all():  # smallest first: a dense block is often not scanned
            used[blk.cols] |= np.any(blk.A, axis=(0, 1))  # NaN counts as nonzero
    return np.flatnonzero(used)


def normal_equations(problem: AccelProblem, start: int = 0, stop: int | None = None,
                     columns: NDArray[np.intp] | None = None) -> tuple[FloatArray, FloatArray]:
    """``H = Σ A_kᵀ Q_k A_k`` (n, c, c) and ``g = Σ A_kᵀ Q_k b_k`` (n, c) of samples
    ``start:stop``, over the sorted ``columns`` of ``a`` (default: all ``nv``).

    Restricting to ``columns`` drops the other columns' coefficients: it is exact only when
    none of them couples to ``columns`` (``coupled_columns`` and their complement)."""
    stop = problem.n_samples if stop is None else stop
    nv = problem.nv
    if columns is None:
        n = stop - start
        H = np.zeros((n, nv, nv))
        g = np.zeros((n, nv))
        for blk in problem.blocks:
            cols = blk.cols
            weight, b = blk.weight[start:stop], blk.b[start:stop]
            if blk.identity:
                diag = np.arange(cols.start, cols.stop)
                H[:, diag, diag] += weight
                g[:, cols] += weight * b
                continue
            A = blk.A[start:stop]
            weighted = A * weight[:, :, None]
            H[:, cols, cols] += np.matmul(np.swapaxes(A, 1, 2), weighted)
            g[:, cols] += np.einsum("nrv,nr->nv", weighted, b)
        return H, g
    position = np.full(nv, -1)
    position[columns] = np.arange(len(columns))
    n, c = stop - start, len(columns)
    H = np.zeros((n, c, c))
    g = np.zeros((n, c))
    for blk in problem.blocks:
        local = np.flatnonzero(position[blk.cols] >= 0)  # the block's columns kept
        if not len(local):
            continue
        at = position[blk.col_start + local]  # their places in ``columns``
        weight, b = blk.weight[start:stop], blk.b[start:stop]
        if blk.identity:
            H[:, at, at] += weight[:, local]
            g[:, at] += weight[:, local] * b[:, local]
            continue
        A = blk.A[start:stop]
        if len(local) < blk.A.shape[2]:
            contiguous = local[-1] - local[0] + 1 == len(local)
            A = A[:, :, local[0]:local[-1] + 1] if contiguous else A[:, :, local]
        weighted = A * weight[:, :, None]
        if at[-1] - at[0] + 1 == len(at):  # a contiguous range: slices, no scatter
            span = slice(int(at[0]), int(at[-1]) + 1)
            H[:, span, span] += np.matmul(np.swapaxes(A, 1, 2), weighted)
            g[:, span] += np.einsum("nrv,nr->nv", weighted, b)
        else:
            H[:, at[:, None], at] += np.matmul(np.swapaxes(A, 1, 2), weighted)
            g[:, at] += np.einsum("nrv,nr->nv", weighted, b)
    return H, g


def _singular() -> PipelineError:
    return PipelineError("accel: the least-squares problem is singular (a block of "
                         "measurements is missing or weighted zero)")


def _identity_terms(problem: AccelProblem) -> tuple[FloatArray, FloatArray]:
    """The identity blocks' share of ``H``'s diagonal (N, nv) and of ``g`` (N, nv)."""
    n, nv = problem.n_samples, problem.nv
    diagonal = np.zeros((n, nv))
    g = np.zeros((n, nv))
    for blk in problem.blocks:
        if blk.identity:
            diagonal[:, blk.cols] += blk.weight
            g[:, blk.cols] += blk.weight * blk.b
    return diagonal, g


def _solve_free(problem: AccelProblem, coupled: NDArray[np.intp], diagonal: FloatArray,
                g: FloatArray, out: FloatArray) -> None:
    """``out[:, free] = g / h`` on the columns only identity blocks touch (H diagonal there)."""
    free = np.setdiff1d(np.arange(problem.nv), coupled)
    if len(free):
        if not np.all(diagonal[:, free] > 0.0):
            raise _singular()
        out[:, free] = g[:, free] / diagonal[:, free]


def solve_dense(problem: AccelProblem) -> FloatArray:
    """Solve every sample's problem by its normal equations, in cache-sized batches: (N, nv).

    The reference of ``solve_numpy``. Columns that only identity blocks touch
    (``coupled_columns``' complement: for the G1, every joint but the legs') have a diagonal
    ``H``: ``a = g / h`` there, and the dense solve is over the coupled columns alone — the
    same equations, a smaller matrix.
    """
    n, nv = problem.n_samples, problem.nv
    out = np.empty((n, nv))
    coupled = coupled_columns(problem)
    if len(coupled) < nv:
        diagonal, g_identity = _identity_terms(problem)
        _solve_free(problem, coupled, diagonal, g_identity, out)
    if not len(coupled):
        return out
    for start in range(0, n, SOLVE_CHUNK):
        stop = min(start + SOLVE_CHUNK, n)
        H, g = normal_equations(problem, start, stop,
                                None if len(coupled) == nv else coupled)
        try:
            out[start:stop, coupled] = np.linalg.solve(H, g[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError as err:
            raise _singular() from err
    return out


SCHUR_CHUNK = 256
"""Samples per batch of ``solve_schur`` (its stack of rows, (chunk, m, c), stays in cache)."""


@dataclass(frozen=True)
class SchurLayout:
    """How ``solve_schur`` splits one problem (the same for every sample).

    ``coupled`` (c,): the columns of ``a`` some non-identity block touches (as
    ``coupled_columns``), ordered joints first: the ``n_joints`` columns where identity
    blocks put a positive diagonal ``D`` in every sample, then the ``c − n_joints`` others
    (the base). The non-identity rows are stacked (``m`` of them), those touching a joint
    column first (``m_joint``). Those rows and the joint columns fall into independent groups
    (for a legged robot: one per foot, its contact rows and its leg's joints): group ``q``
    holds rows ``row_ptr[q]:row_ptr[q + 1]`` and joint columns ``col_ptr[q]:col_ptr[q + 1]``
    and none of its rows touches another group's joint. ``rows`` gives, per non-identity
    block, ``(block index, its kept columns (local: in coupled and, with finite weights, in
    its ``support``), their places in coupled, its rows' places in the stack)``.
    """

    coupled: NDArray[np.intp]
    n_joints: int
    m: int
    m_joint: int
    row_ptr: IntArray
    col_ptr: IntArray
    rows: tuple[tuple[int, IntArray, IntArray, IntArray], ...]

    def cost(self) -> int:
        """Cubic cost of its factorizations: ``Σ group rows³ + base³`` (the dense: ``c³``)."""
        return int(np.sum(np.diff(self.row_ptr) ** 3) + (len(self.coupled) - self.n_joints) ** 3)


def _groups(touch: NDArray[np.bool_]) -> NDArray[np.intp]:
    """Connected components of the bipartite graph rows–columns of ``touch`` (r, j), every
    column touched: the component of each column (j,), numbered in order of first column."""
    n_cols = touch.shape[1]
    linked = (touch.T.astype(np.int64) @ touch.astype(np.int64) > 0) | np.eye(n_cols, dtype=bool)
    for _ in range(max(int(n_cols - 1).bit_length(), 1)):  # transitive closure by squaring
        linked = linked.astype(np.int64) @ linked.astype(np.int64) > 0
    _, group = np.unique(np.argmax(linked, axis=1), return_inverse=True)  # first column
    return np.asarray(group, dtype=np.intp)


def _positive_diagonal(problem: AccelProblem, columns: NDArray[np.intp]) -> BoolArray:
    """(len(columns),) whether the identity blocks' diagonal ``D`` is positive in every
    sample on each of ``columns``: ``np.all(D[:, columns] > 0, axis=0)`` with ``D`` from
    ``_identity_terms``, read from the one identity block's weights where one block covers
    a column (``D`` is then its weight: ``0 + w``), else from ``D`` itself."""
    identity = [blk for blk in problem.blocks if blk.identity]
    cover = np.zeros(problem.nv, dtype=np.int64)
    for blk in identity:
        cover[blk.cols] += 1
    if np.any(cover[columns] > 1):
        diagonal, _ = _identity_terms(problem)
        return np.asarray(np.all(diagonal[:, columns] > 0.0, axis=0))
    positive = np.zeros(len(columns), dtype=bool)  # no identity block: D = 0
    for blk in identity:
        inside = (columns >= blk.cols.start) & (columns < blk.cols.stop)
        positive[inside] = np.all(blk.weight[:, columns[inside] - blk.col_start] > 0.0, axis=0)
    return positive


def schur_layout(problem: AccelProblem, diagonal: FloatArray | None = None
                 ) -> SchurLayout | None:
    """The split of ``solve_schur``, or None when it is not cheaper than the dense solve
    (``SchurLayout.cost ≥ c³``, e.g. with the ``eom`` block, which touches every column),
    no coupled column has a diagonal, or a weight is negative. ``diagonal``: ``D`` (N, nv)
    from ``_identity_terms`` when the caller has it (else read from the identity blocks,
    ``_positive_diagonal``). The blocks' nonzero pattern is their ``support`` hint where
    they have one, else one pass over their coefficients."""
    nv = problem.nv
    patterns: list[tuple[int, NDArray[np.bool_]]] = []
    used = np.zeros(nv, dtype=bool)
    for k, blk in enumerate(problem.blocks):
        if np.any(blk.weight < 0):
            return None
        if blk.identity:
            continue
        pattern = np.zeros((blk.A.shape[1], nv), dtype=bool)  # (r, nv)
        pattern[:, blk.cols] = (blk.support if blk.support is not None
                                else np.any(blk.A, axis=0))  # NaN counts as nonzero
        patterns.append((k, pattern))
        used |= pattern.any(axis=0)
    coupled = np.flatnonzero(used)
    if not len(coupled) or not patterns:
        return None
    joint = (np.all(diagonal[:, coupled] > 0.0, axis=0) if diagonal is not None
             else _positive_diagonal(problem, coupled))  # (c,)
    joints = coupled[joint]
    if not len(joints):
        return None
    stacked = np.concatenate([pattern for _, pattern in patterns])  # (m, nv)
    touching = stacked[:, joints].any(axis=1)
    group = _groups(stacked[touching][:, joints])  # of each joint column
    joints = joints[np.argsort(group, kind="stable")]
    group = np.sort(group)
    order = np.concatenate([joints, coupled[~joint]])
    position = np.full(nv, -1)
    position[order] = np.arange(len(order))
    first_joint = np.argmax(stacked[:, joints], axis=1)  # a touching row's group
    row_group = np.where(touching, group[first_joint], -1)
    m, m_joint = len(stacked), int(touching.sum())
    place = np.empty(m, dtype=np.intp)
    touching_rows = np.flatnonzero(touching)
    place[touching_rows[np.argsort(row_group[touching_rows], kind="stable")]] = np.arange(m_joint)
    place[~touching] = np.arange(m_joint, m)
    n_groups = int(group.max()) + 1
    col_ptr = np.searchsorted(group, np.arange(n_groups + 1)).astype(np.int64)
    row_ptr = np.searchsorted(np.sort(row_group[touching_rows]),
                              np.arange(n_groups + 1)).astype(np.int64)
    rows, start = [], 0
    for k, _ in patterns:
        blk = problem.blocks[k]
        r = blk.A.shape[1]
        kept = position[blk.cols] >= 0
        if blk.support is not None and np.all(np.isfinite(blk.weight)):
            kept &= blk.support  # the others: √w × (+0) = +0, U's zeros, not scattered
        local = np.flatnonzero(kept).astype(np.int64)
        at = position[blk.col_start + local].astype(np.int64)
        rows.append((k, local, at, place[start:start + r].astype(np.int64)))
        start += r
    layout = SchurLayout(order, len(joints), m, m_joint, row_ptr, col_ptr, tuple(rows))
    return layout if layout.cost() < len(coupled) ** 3 else None


SCHUR_LANES = 8
"""Samples ``_schur_kernel`` takes at once, one per lane of its arrays' last axis."""


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _cholesky(M: FloatArray, o: int, p: int, ok: BoolArray) -> None:  # pragma: no cover
    """Per lane, the lower Cholesky factor of ``M[o:o + p, o:o + p]`` (M (·, ·, lanes)) in
    place (its upper triangle is not read); ``ok`` False on a lane whose pivot is not
    positive (or NaN)."""
    for j in range(o, o + p):
        for k in range(o, j):
            for ln in range(SCHUR_LANES):
                M[j, j, ln] -= M[j, k, ln] * M[j, k, ln]
        for ln in range(SCHUR_LANES):
            ok[ln] &= M[j, j, ln] > 0.0
            M[j, j, ln] = math.sqrt(M[j, j, ln])
        for i in range(j + 1, o + p):
            for k in range(o, j):
                for ln in range(SCHUR_LANES):
                    M[i, j, ln] -= M[i, k, ln] * M[j, k, ln]
            for ln in range(SCHUR_LANES):
                M[i, j, ln] /= M[j, j, ln]


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _forward(L: FloatArray, o: int, p: int, X: FloatArray) -> None:  # pragma: no cover
    """Per lane, ``X[o:o + p] ← L⁻¹ X[o:o + p]`` for ``L = M[o:o + p, o:o + p]`` lower
    triangular, ``X`` (·, k, lanes)."""
    for col in range(X.shape[1]):
        for i in range(o, o + p):
            for k in range(o, i):
                for ln in range(SCHUR_LANES):
                    X[i, col, ln] -= L[i, k, ln] * X[k, col, ln]
            for ln in range(SCHUR_LANES):
                X[i, col, ln] /= L[i, i, ln]


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _cholesky_solve(L: FloatArray, o: int, p: int, X: FloatArray) -> None:  # pragma: no cover
    """Per lane, ``X[o:o + p] ← (L Lᵀ)⁻¹ X[o:o + p]`` for the lower factor
    ``L = M[o:o + p, o:o + p]``, ``X`` (·, k, lanes)."""
    _forward(L, o, p, X)
    for col in range(X.shape[1]):
        for i in range(o + p - 1, o - 1, -1):
            for k in range(i + 1, o + p):
                for ln in range(SCHUR_LANES):
                    X[i, col, ln] -= L[k, i, ln] * X[k, col, ln]
            for ln in range(SCHUR_LANES):
                X[i, col, ln] /= L[i, i, ln]


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _scatter_rows(U: FloatArray, beta: FloatArray, A: FloatArray, b: FloatArray,
                  weight: FloatArray, local: IntArray, at: IntArray, place: IntArray,
                  start: int, n: int) -> None:  # pragma: no cover (compiled)
    """One block's rows of the samples ``start + s`` (s < n) into the stack, sample ``s`` in
    lane ``l = s mod lanes`` of ``t = s // lanes``:
    ``U[t, place[i], at[j], l] = √w A[start + s, i, local[j]]`` and
    ``beta[t, place[i], l] = √w b[start + s, i]``."""
    for s in range(n):
        t, ln = s // SCHUR_LANES, s % SCHUR_LANES
        for i in range(place.shape[0]):
            root = math.sqrt(weight[start + s, i])
            row = place[i]
            beta[t, row, ln] = b[start + s, i] * root
            for j in range(local.shape[0]):
                U[t, row, at[j], ln] = A[start + s, i, local[j]] * root


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _add_identity(diagonal: FloatArray, gamma: FloatArray, weight: FloatArray, b: FloatArray,
                  col_start: int, start: int) -> None:  # pragma: no cover (compiled)
    """One identity block's share of ``D`` and ``γ`` (as ``_identity_terms`` adds it):
    ``diagonal[s, col_start + j] += w`` and ``gamma[s, col_start + j] += w b`` for the
    samples ``start + s``."""
    for s in range(diagonal.shape[0]):
        for j in range(weight.shape[1]):
            diagonal[s, col_start + j] += weight[start + s, j]
            gamma[s, col_start + j] += weight[start + s, j] * b[start + s, j]


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _schur_kernel(U: FloatArray, beta: FloatArray, diagonal: FloatArray, gamma: FloatArray,
                  order: IntArray, free: IntArray, n_joints: int, m_joint: int,
                  row_ptr: IntArray, col_ptr: IntArray, start: int, out: FloatArray
                  ) -> int:  # pragma: no cover (compiled)
    """``solve_schur``'s maths on a chunk of ``n`` samples, ``SCHUR_LANES`` at a time (one
    per lane, each lane by the operations of one sample alone): their stacked rows ``U``
    (⌈n / lanes⌉, m, c, lanes), ``β`` (⌈n / lanes⌉, m, lanes) as ``_scatter_rows`` lays them
    out (zero on the lanes past ``n``), the identity blocks' ``D`` and ``γ`` (n, nv), into
    the rows ``start:start + n`` of ``out`` (the coupled columns ``order``, and ``γ / D`` on
    the ``free`` ones); ``C`` block-diagonal over the groups of ``SchurLayout``. Returns the
    first sample whose factorization fails (or whose free column has no positive
    diagonal), or −1."""
    W = SCHUR_LANES
    n = diagonal.shape[0]
    m, c = U.shape[1], U.shape[2]
    nL, m1, nK = n_joints, m_joint, c - n_joints
    n_groups = row_ptr.shape[0] - 1
    d = np.empty((c, W))
    g = np.empty((c, W))
    E = np.zeros((m1, nL, W))
    C = np.empty((m1, m1, W))
    X = np.empty((m1, nK + 1, W))
    S = np.empty((nK, nK, W))
    aK = np.empty((nK, 1, W))
    z = np.empty((nL, W))
    w = np.empty((m1, 1, W))
    acc = np.empty(W)
    ok = np.empty(W, dtype=np.bool_)
    for t in range(U.shape[0]):
        s0 = t * W
        lanes = min(W, n - s0)
        for ln in range(W):
            ok[ln] = True
        for j in range(c):  # g = Uᵀ β + γ
            for ln in range(lanes):
                d[j, ln] = diagonal[s0 + ln, order[j]]
                g[j, ln] = gamma[s0 + ln, order[j]]
            for ln in range(lanes, W):  # past n: U = 0, β = 0, D = 1
                d[j, ln] = 1.0
                g[j, ln] = 0.0
            for i in range(m):
                for ln in range(W):
                    g[j, ln] += U[t, i, j, ln] * beta[t, i, ln]
        for q in range(n_groups):
            r0, r1, l0, l1 = row_ptr[q], row_ptr[q + 1], col_ptr[q], col_ptr[q + 1]
            for i in range(r0, r1):  # E = U₁L D⁻¹; X = [U₁K, y] with y = E g_L
                for ln in range(W):
                    X[i, nK, ln] = 0.0
                for j in range(l0, l1):
                    for ln in range(W):
                        E[i, j, ln] = U[t, i, j, ln] / d[j, ln]
                        X[i, nK, ln] += E[i, j, ln] * g[j, ln]
                for k in range(nK):
                    for ln in range(W):
                        X[i, k, ln] = U[t, i, nL + k, ln]
            for i in range(r0, r1):  # C = I + E U₁Lᵀ (the group's block, lower triangle)
                for k in range(r0, i + 1):
                    for ln in range(W):
                        C[i, k, ln] = 1.0 if i == k else 0.0
                    for j in range(l0, l1):
                        for ln in range(W):
                            C[i, k, ln] += E[i, j, ln] * U[t, k, j, ln]
            _cholesky(C, r0, r1 - r0, ok)
            _forward(C, r0, r1 - r0, X)  # X = L_C⁻¹ [U₁K, y], C = L_C L_Cᵀ
        for a in range(nK):  # S = D_K + U₀Kᵀ U₀K + U₁Kᵀ C⁻¹ U₁K; rhs = g_K − U₁Kᵀ C⁻¹ y
            for b in range(a + 1):
                for ln in range(W):
                    S[a, b, ln] = d[nL + a, ln] if a == b else 0.0
                for i in range(m1, m):
                    for ln in range(W):
                        S[a, b, ln] += U[t, i, nL + a, ln] * U[t, i, nL + b, ln]
                for i in range(m1):
                    for ln in range(W):
                        S[a, b, ln] += X[i, a, ln] * X[i, b, ln]
            for ln in range(W):
                aK[a, 0, ln] = g[nL + a, ln]
            for i in range(m1):
                for ln in range(W):
                    aK[a, 0, ln] -= X[i, a, ln] * X[i, nK, ln]
        _cholesky(S, 0, nK, ok)
        _cholesky_solve(S, 0, nK, aK)
        for j in range(nL):
            for ln in range(W):
                z[j, ln] = g[j, ln]
        for q in range(n_groups):
            r0, r1, l0, l1 = row_ptr[q], row_ptr[q + 1], col_ptr[q], col_ptr[q + 1]
            for i in range(r0, r1):  # z = g_L − U₁Lᵀ U₁K a_K
                for ln in range(W):
                    acc[ln] = 0.0
                for k in range(nK):
                    for ln in range(W):
                        acc[ln] += U[t, i, nL + k, ln] * aK[k, 0, ln]
                for j in range(l0, l1):
                    for ln in range(W):
                        z[j, ln] -= U[t, i, j, ln] * acc[ln]
            for i in range(r0, r1):  # a_L = D⁻¹ z − Eᵀ C⁻¹ E z
                for ln in range(W):
                    w[i, 0, ln] = 0.0
                for j in range(l0, l1):
                    for ln in range(W):
                        w[i, 0, ln] += E[i, j, ln] * z[j, ln]
            _cholesky_solve(C, r0, r1 - r0, w)
            for j in range(l0, l1):
                for ln in range(W):
                    acc[ln] = z[j, ln] / d[j, ln]
                for i in range(r0, r1):
                    for ln in range(W):
                        acc[ln] -= E[i, j, ln] * w[i, 0, ln]
                for ln in range(lanes):
                    out[start + s0 + ln, order[j]] = acc[ln]
        for k in range(nK):
            for ln in range(lanes):
                out[start + s0 + ln, order[nL + k]] = aK[k, 0, ln]
        for f in free:  # the columns only identity blocks touch: H diagonal there
            for ln in range(lanes):
                ok[ln] &= diagonal[s0 + ln, f] > 0.0
                out[start + s0 + ln, f] = gamma[s0 + ln, f] / diagonal[s0 + ln, f]
        for ln in range(lanes):
            if not ok[ln]:
                return start + s0 + ln
    return -1


def solve_schur(problem: AccelProblem, layout: SchurLayout, out: FloatArray,
                chunk: int = SCHUR_CHUNK, threads: int = 1,
                free: NDArray[np.intp] | None = None) -> bool:
    """``out[:, layout.coupled]``: the coupled columns by a Schur complement on the base.

    With ``U = √Q A`` the stacked non-identity rows (m, c) and ``D`` the identity blocks'
    diagonal (``_identity_terms``), ``H = D + Uᵀ U``. On the joint columns L, ``D_L > 0``
    and only the ``m_joint`` rows ``U₁`` touch them, so ``H_LL⁻¹ = D⁻¹ − Eᵀ C⁻¹ E``
    (Woodbury) with ``E = U₁L D_L⁻¹`` and ``C = I + E U₁Lᵀ`` (m_joint², symmetric,
    eigenvalues ≥ 1). The base columns K then
    solve the Schur complement ``S = H_KK − H_KL H_LL⁻¹ H_LK = D_K + U₀Kᵀ U₀K + U₁Kᵀ C⁻¹ U₁K``
    (``rhs = g_K − U₁Kᵀ C⁻¹ E g_L``), and ``a_L = D⁻¹ z − Eᵀ C⁻¹ E z`` with
    ``z = g_L − U₁Lᵀ U₁K a_K``: the dense normal equations' solution, exactly in exact
    arithmetic, with Cholesky factorizations of ``C`` and ``S`` instead of an LU of ``H``,
    one sample at a time in compiled loops (numba), ``chunk`` samples at once (their rows
    stacked, the identity blocks' ``D`` and ``γ`` summed, both compiled), the chunks on
    ``threads`` threads (the kernels release the GIL; a sample's result does not depend on
    the thread). ``free``: columns
    only identity blocks touch, also solved (``out[:, free] = g / D``). Returns False
    (``out`` partly written) when a factorization fails — ``S`` not numerically positive
    definite (the base unobservable in some sample) or NaN — or a free column's ``D`` is
    not positive, where ``solve_numpy`` falls back to ``solve_dense`` (its result or its
    error).
    """
    n = problem.n_samples
    identity = [blk for blk in problem.blocks if blk.identity]
    order = np.asarray(layout.coupled, dtype=np.int64)
    free_ = np.zeros(0, dtype=np.int64) if free is None else np.asarray(free, dtype=np.int64)

    def solve(begin: int) -> bool:
        stop = min(begin + chunk, n)
        packs = -(-(stop - begin) // SCHUR_LANES)
        U = np.zeros((packs, layout.m, len(order), SCHUR_LANES))
        beta = np.zeros((packs, layout.m, SCHUR_LANES))
        for k, local, at, place in layout.rows:
            blk = problem.blocks[k]
            _scatter_rows(U, beta, blk.A, blk.b, blk.weight, local, at, place, begin,
                          stop - begin)
        diagonal = np.zeros((stop - begin, problem.nv))
        gamma = np.zeros((stop - begin, problem.nv))
        for blk in identity:
            _add_identity(diagonal, gamma, blk.weight, blk.b, blk.col_start, begin)
        return bool(_schur_kernel(U, beta, diagonal, gamma, order, free_, layout.n_joints,
                                  layout.m_joint, layout.row_ptr, layout.col_ptr, begin,
                                  out) < 0)

    return all(dyn.pulled_on_threads(range(0, n, chunk), solve, threads))


def solve_numpy(problem: AccelProblem, threads: int = 1) -> FloatArray:
    """Solve every sample's problem: (N, nv), ``solve_dense``'s solution by a faster route.

    Columns only identity blocks touch are a diagonal (as in ``solve_dense``); the coupled
    ones go through ``solve_schur`` (on ``threads`` threads; the diagonal columns in the
    same pass) when its split is cheaper (``schur_layout``: the default problem, without
    ``eom``), else through the dense normal equations.
    """
    n, nv = problem.n_samples, problem.nv
    layout = schur_layout(problem)
    if layout is None:
        return solve_dense(problem)
    out = np.empty((n, nv))
    free = np.setdiff1d(np.arange(nv), layout.coupled)
    if not solve_schur(problem, layout, out, threads=threads, free=free):
        return solve_dense(problem)
    return out


class CvxpySolver:
    """The problem of one sample as a cvxpy ``Problem`` with Parameters, compiled once.

    ``sqrt(Q) A`` and ``sqrt(Q) b`` are Parameters (DPP), so re-solving another sample only
    changes their values; Clarabel solves it (tight tolerances: it is the reference).
    """

    def __init__(self, n_rows: int, nv: int, n_ineq: int = 0) -> None:
        import cvxpy as cp

        self._cp = cp
        self.a = cp.Variable(nv)
        self.A_w = cp.Parameter((n_rows, nv))
        self.b_w = cp.Parameter(n_rows)
        constraints = []
        self.G: Any = None
        self.h: Any = None
        if n_ineq:
            self.G = cp.Parameter((n_ineq, nv))
            self.h = cp.Parameter(n_ineq)
            constraints.append(self.G @ self.a <= self.h)
        self.problem = cp.Problem(cp.Minimize(cp.sum_squares(self.A_w @ self.a - self.b_w)),
                                  constraints)

    def solve(self, A: FloatArray, b: FloatArray, weight: FloatArray,
              G: FloatArray | None = None, h: FloatArray | None = None) -> FloatArray:
        """``a`` (nv,) of one sample: dense ``A`` (m, nv), ``b`` (m,), ``weight`` (m,)."""
        root = np.sqrt(weight)
        self.A_w.value = A * root[:, None]
        self.b_w.value = b * root
        if self.G is not None:
            self.G.value = G
            self.h.value = h
        try:
            self.problem.solve(solver=self._cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12,
                               tol_feas=1e-12, tol_ktratio=1e-10, max_iter=200)
        except self._cp.error.SolverError as err:
            raise PipelineError(f"accel: Clarabel failed: {err}") from err
        if self.problem.status not in ("optimal", "optimal_inaccurate") or self.a.value is None:
            raise PipelineError(f"accel: Clarabel returned '{self.problem.status}'")
        return np.asarray(self.a.value, dtype=float)


def solve_cvxpy(problem: AccelProblem, inequalities: Inequalities | None = None) -> FloatArray:
    """Solve every sample with cvxpy + Clarabel (reference; slow): ``a`` (N, nv).

    ``inequalities``: optional ``G a ≤ h`` per sample (e.g. joint-acceleration bounds).
    """
    A0, _, _ = problem.stacked(0)
    n_ineq = 0 if inequalities is None else int(inequalities.G.shape[1])
    solver = CvxpySolver(A0.shape[0], problem.nv, n_ineq)
    out = np.empty((problem.n_samples, problem.nv))
    for k in range(problem.n_samples):
        A, b, w = problem.stacked(k)
        if inequalities is None:
            out[k] = solver.solve(A, b, w)
        else:
            out[k] = solver.solve(A, b, w, inequalities.G[k], inequalities.h[k])
    return out


# --------------------------------------------------------------------------- the stage
def stance_of(robot: RobotModel, signals: Signals, state: State, terms: dyn.FrameTerms,
              params: AccelParams) -> NDArray[np.bool_]:
    """The contacts in stance (N, n_contacts) that get foot constraints: a foot with an F/T
    sensor when its world-vertical force exceeds ``contact_force_threshold_n``
    (``stance.contact_mask``), any other foot where the state's stance mask says so (the
    kinematic rule, computed once by ``state``)."""
    contact = contact_mask(robot, signals.ft,
                           terms.R_world_frame[:, terms.index(robot.ft_frame_ids)],
                           params.contact_force_threshold_n)
    kinematic = [c for c, rule in enumerate(contact_rules(robot)) if rule != "ft"]
    if kinematic and state.stance.shape == contact.shape:
        contact[:, kinematic] = state.stance[:, kinematic]
    return contact


def measurements_from_signals(signals: Signals, contact: NDArray[np.bool_], dt: float,
                              window: int, polyorder: int) -> Measurements:
    """The measurements of Eq. (3): gyro and joint velocities differentiated (Savitzky–Golay)."""
    rates = savgol_derivative(np.concatenate([signals.imu_gyro, signals.dq_joints], axis=1),
                              dt, window, polyorder)
    return Measurements(signals.imu_acc, rates[:, 0:3], rates[:, 3:], contact)


def run_accel(robot: RobotModel, signals: Signals, state: State, params: AccelParams,
              state_terms: dyn.StateTerms | None = None) -> Accel:
    """The ``accel`` stage: generalized accelerations of every sample (see ``Accel``).

    ``state_terms``: the run's frame terms of ``state`` (computed here when not given).
    """
    dyn.check_signals(robot, signals, state_shapes=(state.q.shape, state.v.shape))
    shared = dyn.state_terms(robot, state.q, state.v, state_terms)
    dt = dyn.sample_period(signals.t)
    window = derivative_window(dt, params.derivative_window_s, params.derivative_polyorder,
                               signals.n_samples)
    weights = row_weights(params, dt, window)
    terms = shared.frames(with_mass="eom" in weights)
    contact = stance_of(robot, signals, state, terms, params)
    measurements = measurements_from_signals(signals, contact, dt, window,
                                             params.derivative_polyorder)
    problem = build_problem(robot, state.q, state.v, signals.tau_joints, signals.ft,
                            measurements, weights, terms=terms, est=shared.est)
    a = (solve_numpy(problem, threads=shared.est.threads) if params.solver == "numpy"
         else solve_cvxpy(problem))
    return Accel(a=a, contact=contact)


def static_accel(robot: RobotModel, signals: Signals, state: State, params: AccelParams,
                 state_terms: dyn.StateTerms | None = None) -> Accel:
    """The ``static`` variant's accelerations: all zero (the paper's static estimator).

    Velocities stay those of the state (so ``wrench`` keeps Coriolis and centrifugal
    terms); the contact mask is computed as in ``run_accel``.
    """
    dyn.check_signals(robot, signals, state_shapes=(state.q.shape, state.v.shape))
    terms = dyn.state_terms(robot, state.q, state.v, state_terms).frames()
    contact = stance_of(robot, signals, state, terms, params)
    return Accel(a=np.zeros_like(state.v), contact=contact)
