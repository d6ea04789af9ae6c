"""The residual's force-free baseline that follows time and posture (local baseline, base parameters).

Two components, used by ``wrench`` (``WrenchParams.baseline``) and shared with payload
identification (issue 20):

- **Local baseline** (``method = "local"``). A first pass finds the contacts on |F| of the
  tared residual with ``track``'s hysteresis (``contact_segments``). Each contact is widened
  by ``guard_s`` on both sides (the ramp below the hysteresis threshold); the force-free
  residual is estimated (median or mean) over a window of ``window_s`` just before the
  widened contact and one just after it, each clipped by the neighbouring widened contacts
  and the log's ends; the baseline is the straight line in time between the two windows'
  centres (one window only: its constant; none: the tare), subtracted from every row of δE
  on the widened contact's samples. Elsewhere the start-of-log tare stays. Assumes the
  residual's force-free part drifts slowly relative to a contact (sensor biases, a posture
  that changes little), so that a line in time through its values before and after is right
  during the contact.
- **Posture model** (``posture = "base-parameters"``). With a rigid-body parameter error
  ``Δθ = θ_model − θ_true`` (mass mismatch) the force-free residual is ``Y(q, v, a) Δθ``:
  Pinocchio's joint torque regressor ``Y`` (nv × 10·(njoints − 1)) is linear in the
  parameters. ``BaseParameters.of`` keeps the columns that are linearly independent over
  random states (QR with column pivoting of the regressor stacked over random samples,
  rank by the relative tolerance ``BASE_TOLERANCE`` on |R|'s diagonal), dropping the bodies
  the estimator model has emptied (below the F/T sensors, whose wrench is measured).
  ``fit_posture_bias`` fits ``δE ≈ Y_b θ + c`` on force-free samples by ridge regression
  towards θ = 0 (the URDF): rows weighted by their spread over the fit samples, a prior 1σ
  of ``prior_fraction`` × each parameter's size, the prior's weight chosen by fitting one
  half of the samples and predicting the other; ``c`` a per-row constant (sensor offsets)
  that is not regularized. Only the parameter directions the motion excites on those samples are
  determined; the ridge keeps the others at the URDF (``PostureBias.identified``: each
  column's resolution, the diagonal of ``(G + λ)⁻¹ G``). ``PostureBias.predict`` evaluates
  ``Y_b θ`` as the difference of two RNEAs (the model and the model with ``θ`` added), so it
  costs two batched inverse dynamics. The wrench stage subtracts the prediction everywhere,
  then the tare or the local baseline of what remains. Assumes mass mismatch is a
  rigid-body parameter error of the links (not a payload, not friction), that the log's
  force-free stretches excite the directions that matter, and that the accelerations are
  the estimator's (their errors are in the fit's noise).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin

from virtualskin.errors import PipelineError
from virtualskin.models.conventions import BoolArray, FloatArray, IntArray
from virtualskin.pipeline import dynamics as dyn
from virtualskin.pipeline.stages.track import TrackParams, contact_hysteresis, true_runs

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel

BASELINE_METHODS = ("tare", "local")
POSTURE_MODELS = ("off", "base-parameters")
STATISTICS = ("median", "mean")
PARAMETER_NAMES = ("m", "mx", "my", "mz", "Ixx", "Ixy", "Iyy", "Ixz", "Iyz", "Izz")
"""Pinocchio's order of a body's ten dynamic parameters (about its joint frame)."""
BASE_TOLERANCE = 1e-8
"""Relative tolerance on |R|'s diagonal (QR with pivoting) below which a column depends on
the ones before it."""
BASE_SAMPLES = 40
"""Random states whose stacked regressor decides the base columns."""
RIDGE_GRID = tuple(float(x) for x in 10.0 ** np.arange(-2.0, 4.01, 0.5))
"""Ridge weights the automatic choice tries (``ridge`` None)."""
CV_FOLDS = 2
"""Contiguous blocks of the fit samples, alternately in the two folds of the ridge choice
(2: the first and the second half, so that the choice tests extrapolation in time)."""
RESOLVED = 0.5
"""A column counts as identified when its resolution (diagonal of ``(G + λ)⁻¹ G``) is at
least this."""


@dataclass(frozen=True)
class BaselineParams:
    """Parameters of the baseline of ``wrench`` (a field of ``WrenchParams``).

    ``method``: ``tare`` (the start-of-log tare for every sample) or ``local`` (module
    docstring). ``window_s`` [s]: length of the before and after windows; ``guard_s`` [s]:
    the widening of a contact on each side, kept out of the windows; ``statistic``:
    ``median`` or ``mean`` over a window. ``on_threshold_n``, ``off_threshold_n`` [N],
    ``min_on_s``, ``min_off_s`` [s]: the first pass's hysteresis (``track``'s rule).
    ``posture``: ``off`` or ``base-parameters`` (module docstring); ``prior_fraction``: the
    prior 1σ of each parameter error as a share of the parameter's size
    (``parameter_scales``); ``ridge``: the weight of that prior against the noise-weighted
    rows (1: the Bayesian weight if the rows' noise were white), or None: chosen from
    ``RIDGE_GRID`` by two-fold cross-validation over alternate blocks of the force-free
    samples in time (``fit_posture_bias``); ``fit_samples``: at most this many force-free
    samples (evenly spaced) enter the fit.
    """

    method: str = "tare"
    window_s: float = 0.3
    guard_s: float = 0.6
    statistic: str = "median"
    on_threshold_n: float = 8.0
    off_threshold_n: float = 5.0
    min_on_s: float = 0.05
    min_off_s: float = 0.1
    posture: str = "off"
    prior_fraction: float = 0.1
    ridge: float | None = None
    fit_samples: int = 2000

    def __post_init__(self) -> None:
        for name, value, choices in (("method", self.method, BASELINE_METHODS),
                                     ("posture", self.posture, POSTURE_MODELS),
                                     ("statistic", self.statistic, STATISTICS)):
            if value not in choices:
                raise PipelineError(f"baseline {name} '{value}' is not one of: "
                                    + ", ".join(choices))
        if not self.window_s > 0:
            raise PipelineError(f"baseline window_s must be > 0 s, got {self.window_s}")
        if not self.guard_s >= 0:
            raise PipelineError(f"baseline guard_s must be >= 0 s, got {self.guard_s}")
        if not self.prior_fraction > 0:
            raise PipelineError(f"baseline prior_fraction must be > 0, got "
                                f"{self.prior_fraction}")
        if self.ridge is not None and not self.ridge > 0:
            raise PipelineError(f"baseline ridge must be > 0, got {self.ridge}")
        if self.fit_samples < 10:
            raise PipelineError(f"baseline fit_samples must be >= 10, got {self.fit_samples}")
        self.hysteresis()  # checks the thresholds

    def hysteresis(self) -> TrackParams:
        """The first pass's contact rule as ``track``'s parameters."""
        return TrackParams(on_threshold_n=self.on_threshold_n,
                           off_threshold_n=self.off_threshold_n,
                           min_on_s=self.min_on_s, min_off_s=self.min_off_s)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# --------------------------------------------------------------------------- local baseline
def contact_segments(t: FloatArray, magnitude: FloatArray, params: BaselineParams
                     ) -> list[tuple[int, int]]:
    """The first pass's contacts ``(start, stop)`` (stop exclusive) from |F| ``(N,)`` [N] at
    times ``t (N,)`` [s], widened by ``guard_s`` on each side (``track.contact_hysteresis``)."""
    t = np.asarray(t, dtype=float)
    contact = contact_hysteresis(t, magnitude, params.hysteresis())
    widened: list[tuple[int, int]] = []
    for start, stop in true_runs(contact):
        lo = int(np.searchsorted(t, t[start] - params.guard_s, side="left"))
        hi = int(np.searchsorted(t, t[stop - 1] + params.guard_s, side="right"))
        if widened and lo <= widened[-1][1]:  # overlapping after widening: one contact
            widened[-1] = (widened[-1][0], hi)
        else:
            widened.append((lo, hi))
    return widened


def local_baseline(t: FloatArray, residual: FloatArray, segments: list[tuple[int, int]],
                   params: BaselineParams) -> tuple[FloatArray, BoolArray]:
    """The local baseline ``(N, nv)`` of ``residual (N, nv)`` on the samples of ``segments``
    (widened contacts, in time order) and the mask ``(N,)`` of the samples it covers.

    Per segment: the statistic of the residual over ``window_s`` before its start and after
    its stop, each window clipped by the neighbouring segments and the log's ends, joined by
    a line in time between the windows' centres (module docstring). A segment with no
    force-free sample on either side is not covered.
    """
    t = np.asarray(t, dtype=float)
    baseline = np.zeros(residual.shape)
    covered = np.zeros(len(t), dtype=bool)
    reduce = np.median if params.statistic == "median" else np.mean
    for k, (start, stop) in enumerate(segments):
        floor = segments[k - 1][1] if k > 0 else 0
        ceiling = segments[k + 1][0] if k + 1 < len(segments) else len(t)
        lo = max(floor, int(np.searchsorted(t, t[start] - params.window_s, side="left")))
        hi = min(ceiling, int(np.searchsorted(t, t[stop - 1] + params.window_s, side="right")))
        sides = [(float(np.mean(t[a:b])), np.asarray(reduce(residual[a:b], axis=0)))
                 for a, b in ((lo, start), (stop, hi)) if b > a]
        if not sides:
            continue
        covered[start:stop] = True
        if len(sides) == 1:
            baseline[start:stop] = sides[0][1]
            continue
        (t0, b0), (t1, b1) = sides
        share = np.clip((t[start:stop] - t0) / max(t1 - t0, 1e-12), 0.0, 1.0)
        baseline[start:stop] = b0[None, :] + share[:, None] * (b1 - b0)[None, :]
    return baseline, covered


# --------------------------------------------------------------------------- posture model
def _regressor(model: pin.Model, q: FloatArray, v: FloatArray,
               a: FloatArray) -> FloatArray:
    """Joint torque regressor ``(n, nv, 10·(njoints − 1))`` over n samples."""
    data = model.createData()
    out = np.empty((len(q), model.nv, 10 * (model.njoints - 1)))
    for i in range(len(q)):
        out[i] = pin.computeJointTorqueRegressor(model, data, q[i], v[i], a[i])
    return out


@dataclass(frozen=True)
class BaseParameters:
    """The base inertial parameters of a robot's estimator model: columns of the joint torque
    regressor that are linearly independent over random states.

    ``columns (p,)``: indices into the regressor's ``10·(njoints − 1)`` columns (joint j ≥ 1
    owns columns ``10(j − 1) … 10(j − 1) + 9``, ``PARAMETER_NAMES``); ``names (p,)``:
    ``"<joint>:<parameter>"``; ``candidates``: how many columns were tried (the bodies the
    estimator model has not emptied).
    """

    columns: IntArray
    names: tuple[str, ...]
    candidates: int

    @classmethod
    def of(cls, robot: RobotModel, est: dyn.EstimatorModel | None = None, seed: int = 0
           ) -> BaseParameters:
        """The base columns of ``robot``'s estimator model (``est``: given or built)."""
        est = dyn.estimator_model(robot, threads=1) if est is None else est
        model = est.model
        data = model.createData()
        candidates = [10 * (j - 1) + k for j in range(1, model.njoints)
                      if np.any(model.inertias[j].toDynamicParameters()) for k in range(10)]
        rng = np.random.default_rng(seed)
        lower = np.where(np.isfinite(model.lowerPositionLimit), model.lowerPositionLimit, -1.0)
        upper = np.where(np.isfinite(model.upperPositionLimit), model.upperPositionLimit, 1.0)
        blocks = []
        pin.seed(seed)  # randomConfiguration draws from pinocchio's own generator
        for _ in range(BASE_SAMPLES):
            q = pin.randomConfiguration(model, np.maximum(lower, -1.0), np.minimum(upper, 1.0))
            v, a = rng.standard_normal(model.nv), rng.standard_normal(model.nv)
            blocks.append(np.asarray(
                pin.computeJointTorqueRegressor(model, data, q, v, a))[:, candidates])
        import scipy.linalg

        stacked = np.concatenate(blocks, axis=0)
        stacked = stacked / np.maximum(np.linalg.norm(stacked, axis=0), 1e-300)
        _, r, pivots = scipy.linalg.qr(stacked, mode="economic", pivoting=True)
        diag = np.abs(np.diag(r))
        rank = int(np.sum(diag > BASE_TOLERANCE * diag[0]))
        chosen = np.sort(np.asarray(candidates)[pivots[:rank]])
        names = tuple(f"{model.names[int(c) // 10 + 1]}:{PARAMETER_NAMES[int(c) % 10]}"
                      for c in chosen)
        return cls(chosen.astype(np.int64), names, len(candidates))


@dataclass(frozen=True)
class PostureBias:
    """A fitted base-parameter error and what it predicts.

    ``theta (p,)``: the parameter error ``θ_model − θ_true`` on ``base.columns`` [kg, kg·m,
    kg·m²]; ``offset (nv,)``: the fit's per-row constant [N, N·m]; ``condition_number``: of
    the weighted, column-scaled regressor over the fit samples (without the ridge; inf when
    some base column is not excited at all); ``resolution (p,)``: diagonal of
    ``(G + λ)⁻¹ G`` (1: determined by the data, 0: held at the URDF by the ridge);
    ``ridge``: the relative ridge weight used.
    """

    base: BaseParameters
    theta: FloatArray
    offset: FloatArray
    condition_number: float
    resolution: FloatArray
    est: dyn.EstimatorModel
    ridge: float = 0.0

    def identified(self) -> tuple[str, ...]:
        """Names of the columns the data determine (resolution ≥ ``RESOLVED``)."""
        return tuple(n for n, r in zip(self.base.names, self.resolution, strict=True)
                     if r >= RESOLVED)

    def full_theta(self) -> FloatArray:
        """``theta`` on all ``10·(njoints − 1)`` regressor columns (0 off the base)."""
        full = np.zeros(10 * (self.est.model.njoints - 1))
        full[self.base.columns] = self.theta
        return full

    def predict(self, q: FloatArray, v: FloatArray, a: FloatArray) -> FloatArray:
        """``Y_b(q, v, a) θ`` (N, nv) [N, N·m]: the force-free residual the error explains
        (without ``offset``), as RNEA of the model with θ added minus RNEA of the model."""
        model = pin.Model(self.est.model)
        full = self.full_theta()
        for j in range(1, model.njoints):
            delta = full[10 * (j - 1): 10 * j]
            if not np.any(delta):
                continue
            params = model.inertias[j].toDynamicParameters() + delta
            if not params[0] > 1e-9:
                return _regressor_predict(self.est.model, q, v, a, full)
            model.inertias[j] = pin.Inertia.FromDynamicParameters(params)
        shifted = dyn.EstimatorModel(
            robot=self.est.robot, model=model, removed_mass=self.est.removed_mass,
            imu_on_base=self.est.imu_on_base, R_base_imu=self.est.R_base_imu,
            p_base_imu=self.est.p_base_imu, pool=pin.ModelPool(model, self.est.threads),
            threads=self.est.threads)
        return np.asarray(dyn.rnea(shifted, q, v, a) - dyn.rnea(self.est, q, v, a))


def _regressor_predict(model: pin.Model, q: FloatArray, v: FloatArray, a: FloatArray,
                       full: FloatArray) -> FloatArray:
    data = model.createData()
    return np.stack([np.asarray(pin.computeJointTorqueRegressor(model, data, q[i], v[i], a[i]))
                     @ full for i in range(len(q))])


def parameter_scales(model: pin.Model) -> FloatArray:
    """The size of each of the regressor's ``10·(njoints − 1)`` parameters (joint frame):
    the body's mass for ``m``; mass × (|CoM| + radius of gyration) for ``mx, my, mz``
    [kg·m]; the trace of the inertia about the joint origin for every inertia entry
    [kg·m²]. Zeros for an empty body."""
    out = np.zeros(10 * (model.njoints - 1))
    for j in range(1, model.njoints):
        inertia = model.inertias[j]
        mass = float(inertia.mass)
        if mass <= 0:
            continue
        lever = float(np.linalg.norm(inertia.lever))
        radius = float(np.sqrt(max(np.trace(inertia.inertia), 0.0) / mass))
        params = inertia.toDynamicParameters()
        trace = float(params[4] + params[6] + params[9])
        out[10 * (j - 1): 10 * j] = [mass, *[mass * (lever + radius)] * 3, *[trace] * 6]
    return out


def row_noise(residual: FloatArray) -> FloatArray:
    """Per-row scale ``(nv,)`` of ``residual (n, nv)``: its standard deviation over the
    samples, floored at 1e-6 of the largest. Conservative: what the model should explain
    counts as noise too, and correlated noise (the differentiated accelerations) is not
    underrated as a white-noise estimate from differences would underrate it."""
    if len(residual) < 3:
        return np.ones(residual.shape[1])
    sigma = np.std(residual, axis=0)
    top = float(np.max(sigma))
    return np.asarray(np.maximum(sigma, 1e-6 * top if top > 0 else 1.0))


def fit_posture_bias(robot: RobotModel, q: FloatArray, v: FloatArray, a: FloatArray,
                     residual: FloatArray, mask: BoolArray, ridge: float | None = None, *,
                     prior_fraction: float = 0.1, fit_samples: int = 2000,
                     est: dyn.EstimatorModel | None = None,
                     base: BaseParameters | None = None) -> PostureBias:
    """Fit the base-parameter error to ``residual (N, nv)`` [N, N·m] on ``mask (N,)`` (the
    force-free samples) at states ``q (N, nq)``, ``v``, ``a (N, nv)`` (module docstring).

    The prior: each base parameter's error is ``N(0, (prior_fraction · scale)²)``
    (``parameter_scales``). ``ridge``: the prior's weight against the rows weighted by
    their white noise, or None: the weight of ``RIDGE_GRID`` with the smallest held-out
    error when ``CV_FOLDS`` contiguous blocks of the samples alternate between two folds,
    each fitted on the other. ``fit_samples``: at most this many masked samples, evenly
    spaced.
    """
    est = dyn.estimator_model(robot, threads=1) if est is None else est
    base = BaseParameters.of(robot, est) if base is None else base
    picked = np.flatnonzero(np.asarray(mask, dtype=bool))
    nv, p = residual.shape[1], len(base.columns)
    if len(picked) < 10:
        raise PipelineError(f"the posture model needs force-free samples: {len(picked)} found "
                            "(at least 10); use baseline posture 'off'")
    if len(picked) > fit_samples:
        picked = picked[np.linspace(0, len(picked) - 1, fit_samples).round().astype(int)]
    Y = _regressor(est.model, q[picked], v[picked], a[picked])[:, :, base.columns]
    r = np.asarray(residual[picked], dtype=float)
    sigma = row_noise(r)
    Y = (Y - Y.mean(axis=0, keepdims=True)) / sigma[None, :, None]  # constant per row: c
    b = ((r - r.mean(axis=0, keepdims=True)) / sigma[None, :]).reshape(-1)
    A = Y.reshape(-1, p)
    scale = prior_fraction * parameter_scales(est.model)[base.columns]
    A = A * scale[None, :]  # θ in prior standard deviations
    G = A.T @ A
    ridge = choose_ridge(A, b, nv) if ridge is None else ridge
    lam = ridge
    eig = np.linalg.eigvalsh(G)
    condition = (float(np.sqrt(eig[-1] / eig[0])) if eig[0] > 1e-12 * eig[-1]
                 else float("inf"))
    regularized = G + lam * np.eye(p)
    theta = np.linalg.solve(regularized, A.T @ b) * scale
    resolution = np.diag(np.linalg.solve(regularized, G))
    bias = PostureBias(base, theta, np.zeros(nv), condition, resolution, est)
    offset = np.asarray(np.mean(r - bias.predict(q[picked], v[picked], a[picked]), axis=0))
    return PostureBias(base, theta, offset, condition, resolution, est, ridge)


def choose_ridge(A: FloatArray, b: FloatArray, rows: int) -> float:
    """The relative ridge weight of ``RIDGE_GRID`` that predicts held-out samples best:
    ``A (n·rows, p)`` and ``b (n·rows,)`` the scaled fit, ``rows`` per sample; the samples
    form ``CV_FOLDS`` contiguous blocks, alternately in two folds."""
    n = len(b) // rows
    fold = (np.arange(n) * CV_FOLDS // max(n, 1)) % 2
    fold_rows = np.repeat(fold, rows)
    parts = []
    for k in (0, 1):
        A_k, b_k = A[fold_rows == k], b[fold_rows == k]
        G_k = A_k.T @ A_k
        eig, V = np.linalg.eigh(G_k)
        parts.append((A_k, b_k, np.maximum(eig, 0.0), V, V.T @ (A_k.T @ b_k)))
    errors = []
    for ridge in RIDGE_GRID:
        total = 0.0
        for k in (0, 1):
            _, _, eig, V, proj = parts[k]
            theta = V @ (proj / (eig + ridge))
            A_o, b_o = parts[1 - k][0], parts[1 - k][1]
            total += float(np.sum((A_o @ theta - b_o) ** 2))
        errors.append(total)
    return RIDGE_GRID[int(np.argmin(errors))]
