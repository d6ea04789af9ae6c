"""Stage ``wrench``: the equation-of-motion residual δE and the external wrench it implies.

``δE = RNEA(q, v, a) − [0; τ] − Σ_s J_sᵀ f_s`` (nv,) per sample, with the estimator model
(massless feet) and the F/T wrenches ``f_s`` at the sensor frames (see ``dynamics``); no
mass matrix is needed. For external wrenches on the robot, ``δE = Σ J_Pᵀ F``: its
floating-base rows are the total external wrench about the base origin in base
coordinates, ``δE[0:3] = R_WBᵀ F`` and ``δE[3:6] = Σ r_BP × R_WBᵀ F`` (``r_BP`` from the base
origin to the point of application). ``force_world = R_WB δE[0:3]``; the moment is reported
about the WORLD origin (as the truth topics are): ``R_WB δE[3:6] + p_WB × force_world``.

Tare: the median (default) or mean δE over the first ``tare_s`` seconds (assumed free of
external force) is subtracted from every sample, in generalized coordinates, before the
wrench is formed. The median, because a log often starts with a settling transient (feet
landing, derivative filters starting up) that biases a mean: on a simulated push with ideal
sensors the mean tare leaves a 1.8 N error where the median leaves 0.001 N.

**Feet without a sensor** (``feet``). Each stance foot without an F/T sensor (stance: the
state's ``stance`` mask) adds a 6-D wrench unknown at its contact frame, so δE keeps the
ground wrench of those feet and the floating-base rows no longer give the external force.
Instead every searched link's wrench is fitted jointly with the foot unknowns over all nv
rows, weighted by the noise model (``noise``: white noise from the tare window, projected
off the foot columns, plus the joints' friction band), and ``force_world`` /
``moment_world`` are the wrench of the best hypothesis (the smallest pure-force residual
``e1``, ``locate.solve_wrenches``) at every sample. Where that fit's foot wrenches break a
physical limit (``fz ≥ 0``, the friction pyramid, the centre of pressure in the sole), the
``limit_hypotheses`` best hypotheses whose wrench the feet cannot absorb
(``feet.separable``) are refitted with the limits (``feet.ConstrainedFit``) and the best of
those is taken (not where the best one is such a link: limits would only move foot wrench
into it). The tare is the median, over the tare window, of the residual the feet cannot
explain (``δE`` projected off the foot columns), in generalized coordinates.
``force_std_white`` / ``force_std_band`` give the 1σ of the force under the chosen
hypothesis (root of the covariance's trace [N]) from the white noise and from the friction
band. With every foot sensed nothing of this runs: δE, the force and the moment are those of
the formula above, bit for bit.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numba
import numpy as np

from virtualskin.errors import PipelineError
from virtualskin.models.conventions import BoolArray, FloatArray, IntArray
from virtualskin.models.kinematics import link_support
from virtualskin.pipeline import dynamics as dyn
from virtualskin.pipeline.stages import feet as feet_model
from virtualskin.pipeline.stages import noise as noise_model
from virtualskin.pipeline.stages import posture
from virtualskin.pipeline.stages.locate.lines import solve_wrenches

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel
    from virtualskin.pipeline.dynamics import Signals
    from virtualskin.pipeline.stages.accel import Accel
    from virtualskin.pipeline.stages.state import State



TARE_S = 0.5
"""[s] The default tare window of ``wrench`` and ``momentum``: the log's first half second."""


@dataclass(frozen=True)
class WrenchParams:
    """Parameters of the ``wrench`` stage.

    ``tare_s``: length of the initial window whose residual is subtracted [s], or None for
    no tare. The window must be shorter than the log.
    ``tare_statistic``: ``median`` (default, robust to a start-up transient) or ``mean``.
    ``noise``: the noise model's parameters (friction band). ``quiet_force_n`` [N]: with
    every foot sensed, the samples with |F| below this are the quiet ones of the force's
    noise. ``limits``: ``violations`` (refit with the feet's physical limits where the
    unconstrained fit breaks one) or ``off``; ``limit_hypotheses``: how many of the best
    hypotheses are refitted; ``chunk``: samples fitted at once. ``contact_chi2``: without a
    sensor at some stance foot, a sample has an external force only when its best link
    lowers the weighted squared residual of the feet alone by more than this many times the
    rows' noise variance (22.5: the 99.9 % point of χ² with 6 degrees of freedom); else
    "no contact", force 0. It is a threshold, not an exact test: the pure-force residual
    has 5 degrees of freedom, it is the best of the searched links (with 28, a quiet sample
    passes with about 1 % probability), and the friction band is a bias; the contact
    hysteresis of ``track`` removes single samples. ``baseline``: what is subtracted from δE
    besides (or instead of) the tare, with every foot sensed (``posture.BaselineParams``:
    the local baseline around each contact, the base-parameter model of mass mismatch);
    nothing of it runs without a tare (``tare_s`` None). ``smooth_hz`` [Hz]: with every foot
    sensed, a zero-phase low-pass of δE (Butterworth, order ``SMOOTH_ORDER``, forward and
    backward) after the baseline, or None (default): it trades bandwidth for white noise,
    and the noise model, estimated on the smoothed quiet samples, counts its correlation.
    """

    tare_s: float | None = TARE_S
    tare_statistic: str = "median"
    noise: noise_model.NoiseParams = field(default_factory=noise_model.NoiseParams)
    quiet_force_n: float = 3.0
    limits: str = "violations"
    limit_hypotheses: int = 3
    chunk: int = 256
    contact_chi2: float = 22.5
    baseline: posture.BaselineParams = field(default_factory=posture.BaselineParams)
    smooth_hz: float | None = None

    def __post_init__(self) -> None:
        check_tare(self.tare_s, self.tare_statistic)
        if self.limits not in LIMIT_CHOICES:
            raise PipelineError(f"wrench limits '{self.limits}' is not one of: "
                                + ", ".join(LIMIT_CHOICES))
        if self.limit_hypotheses < 1 or self.chunk < 1:
            raise PipelineError("wrench limit_hypotheses and chunk must be >= 1, got "
                                f"{self.limit_hypotheses} and {self.chunk}")
        if not self.contact_chi2 >= 0:
            raise PipelineError(f"contact_chi2 must be >= 0, got {self.contact_chi2}")
        if self.smooth_hz is not None and not self.smooth_hz > 0:
            raise PipelineError(f"wrench smooth_hz must be > 0 Hz (or None), got "
                                f"{self.smooth_hz}")
        if not self.quiet_force_n > 0:
            raise PipelineError(f"quiet_force_n must be > 0 N, got {self.quiet_force_n}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Wrench:
    """Output of ``wrench`` (and of ``momentum``).

    ``delta_E``: (N, nv) generalized external force (tared) [N, N·m]: base rows in B, then
    joints. ``force_world``: (N, 3) total external force in the world frame [N].
    ``moment_world``: (N, 3) total external moment about the world origin, world frame [N·m].
    ``tare``: (nv,) the residual offset that was subtracted (zeros without tare).
    ``stance`` (N, n_contacts): the contacts in stance (the state's mask).
    ``foot_wrench`` (N, n_contacts, 6): the fitted wrench of each unsensed stance foot under
    the chosen hypothesis, contact frame, about its origin [N, N·m] (zeros elsewhere).
    ``hypothesis`` (N,): the chosen link, an index into ``links`` (−1: the force is the
    floating-base rows', every foot sensed). ``force_std_white``, ``force_std_band`` (N,)
    [N]: per-sample 1σ (root of the trace of the covariance) of ``force_world`` from the
    white noise and from the friction band. ``noise_white`` (nv,), ``noise_band`` (N, nv),
    ``noise_correlation``, ``noise_covariance`` (nv, nv) and ``noise_tau`` (nv,) (empty: none,
    diagonal): the noise model (``noise.NoiseModel``, via ``noise()``).
    """

    delta_E: FloatArray
    force_world: FloatArray
    moment_world: FloatArray
    tare: FloatArray
    stance: BoolArray = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))
    foot_wrench: FloatArray = field(default_factory=lambda: np.zeros((0, 0, 6)))
    hypothesis: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    force_std_white: FloatArray = field(default_factory=lambda: np.zeros(0))
    force_std_band: FloatArray = field(default_factory=lambda: np.zeros(0))
    noise_white: FloatArray = field(default_factory=lambda: np.zeros(0))
    noise_band: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))
    noise_correlation: float = 1.0
    noise_floor: float = 0.1
    noise_covariance: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))
    noise_tau: FloatArray = field(default_factory=lambda: np.zeros(0))
    links: tuple[str, ...] = ()
    unsensed: bool = False
    """Some contact has no F/T sensor: ``δE`` holds its foot wrench (``locate`` fits it)."""

    def noise(self) -> noise_model.NoiseModel | None:
        """The noise model (None when this output carries none, e.g. ``momentum``'s)."""
        if self.noise_white.shape != (self.delta_E.shape[1],):
            return None
        band = (self.noise_band if self.noise_band.shape == self.delta_E.shape
                else np.zeros(self.delta_E.shape))
        nv = self.delta_E.shape[1]
        covariance = self.noise_covariance if self.noise_covariance.shape == (nv, nv) else None
        tau = self.noise_tau if self.noise_tau.shape == (nv,) else None
        return noise_model.NoiseModel(self.noise_white, band, self.noise_correlation,
                                      self.noise_floor, covariance, tau)


LIMIT_CHOICES = ("violations", "off")


TARE_STATISTICS = ("median", "mean")


def check_tare(tare_s: float | None, statistic: str) -> None:
    """Validate tare parameters (shared with ``momentum``)."""
    if tare_s is not None and not tare_s > 0:
        raise PipelineError(f"tare must be > 0 s (or off), got {tare_s}")
    if statistic not in TARE_STATISTICS:
        raise PipelineError(f"tare statistic '{statistic}' does not exist; choices: "
                            + ", ".join(TARE_STATISTICS))


def tare_offset(t: FloatArray, residual: FloatArray, tare_s: float | None,
                statistic: str = "median") -> FloatArray:
    """Median (or mean) of ``residual`` (N, nv) over ``t < t[0] + tare_s``: (nv,).

    Zeros when ``tare_s`` is None; an error when the window covers the whole log.
    """
    if tare_s is None:
        return np.zeros(residual.shape[1])
    duration = float(t[-1] - t[0])
    if tare_s >= duration:
        raise PipelineError(f"the tare window ({tare_s:g} s) covers the whole log "
                            f"({duration:.3g} s); shorten it or turn the tare off")
    window = t < t[0] + tare_s
    if statistic == "mean":
        return np.asarray(residual[window].mean(axis=0))
    return np.asarray(np.median(residual[window], axis=0))


def wrench_from_residual(state: State, residual: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``force_world`` (N, 3) [N] and ``moment_world`` about the world origin (N, 3) [N·m]."""
    R_world_base = dyn.R_world_base_of(state.q)
    force_world = np.einsum("nij,nj->ni", R_world_base, residual[:, 0:3])
    moment_base_origin = np.einsum("nij,nj->ni", R_world_base, residual[:, 3:6])
    moment_world = moment_base_origin + np.cross(state.q[:, 0:3], force_world)
    return force_world, moment_world


def moment_about(force_world: FloatArray, moment_world: FloatArray, p_world: FloatArray
                 ) -> FloatArray:
    """Moment (N, 3) of the wrench about points ``p_world`` (N, 3) instead of the world origin."""
    return moment_world - np.cross(p_world, force_world)


def residual(robot: RobotModel, signals: Signals, state: State, a: FloatArray,
             state_terms: dyn.StateTerms | None = None) -> FloatArray:
    """Untared ``δE`` (N, nv) [N, N·m] for accelerations ``a`` (N, nv): ``RNEA`` less the
    joint torques and the F/T wrenches' generalized forces, in one compiled pass
    (``_residual_kernel``, written over the RNEA's own fresh output; ``residual_reference``:
    the numpy form, the same to rounding)."""
    shared = dyn.state_terms(robot, state.q, state.v, state_terms)
    terms = shared.frames()
    inverse = dyn.rnea(shared.est, state.q, state.v, a)
    jacobian = frame_jacobians(terms, robot.ft_frame_ids)
    tau, ft = np.asarray(signals.tau_joints, dtype=float), np.asarray(signals.ft, dtype=float)
    if (tau.shape != (len(inverse), inverse.shape[1] - 6) or ft.shape != jacobian.shape[:3]
            or jacobian.shape[0] != len(inverse)):
        return residual_reference(robot, signals, state, a, shared)
    _residual_kernel(inverse, tau, jacobian, ft, inverse)  # each element read before written
    return inverse


def residual_reference(robot: RobotModel, signals: Signals, state: State, a: FloatArray,
                       state_terms: dyn.StateTerms | None = None) -> FloatArray:
    """``residual`` by numpy: ``rnea − joint_torques_full − jacobian_transpose_wrench``."""
    shared = dyn.state_terms(robot, state.q, state.v, state_terms)
    terms = shared.frames()
    inverse = dyn.rnea(shared.est, state.q, state.v, a)
    return (inverse - dyn.joint_torques_full(signals.tau_joints)
            - dyn.jacobian_transpose_wrench(frame_jacobians(terms, robot.ft_frame_ids),
                                            signals.ft))


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _residual_kernel(inverse: FloatArray, tau: FloatArray, jacobian: FloatArray,
                     wrench: FloatArray, out: FloatArray) -> None:  # pragma: no cover
    """``out = inverse − [0, tau] − Σ_f J_fᵀ w_f`` per sample: ``inverse`` (N, nv),
    ``tau`` (N, nv − 6), ``jacobian`` (N, nf, 6, nv), ``wrench`` (N, nf, 6); ``out`` may be
    ``inverse`` itself."""
    n, nf, _, nv = jacobian.shape
    acc = np.empty(nv)
    for s in range(n):
        acc[:] = 0.0
        for f in range(nf):
            for r in range(6):
                w = wrench[s, f, r]
                for v in range(nv):
                    acc[v] += jacobian[s, f, r, v] * w
        for v in range(6):
            out[s, v] = (inverse[s, v] - 0.0) - acc[v]
        for v in range(6, nv):
            out[s, v] = (inverse[s, v] - tau[s, v - 6]) - acc[v]


def frame_jacobians(terms: dyn.FrameTerms, frame_ids: tuple[int, ...]) -> FloatArray:
    """``terms.jacobian`` of ``frame_ids`` (N, nf, 6, nv): a view, not a copy, when they are
    consecutive in ``terms`` (the F/T sensors come first in ``stage_frames``)."""
    index = terms.index(frame_ids)
    if index and index == list(range(index[0], index[0] + len(index))):
        return terms.jacobian[:, index[0]:index[0] + len(index)]
    return terms.jacobian[:, index]


def run_wrench(robot: RobotModel, signals: Signals, state: State, accel: Accel | None,
               params: WrenchParams, state_terms: dyn.StateTerms | None = None) -> Wrench:
    """The ``wrench`` stage; ``accel`` None means zero accelerations (the ``static`` variant).

    ``state_terms``: the run's frame terms of ``state`` (computed here when not given).
    With a contact no F/T sensor carries: ``unsensed_wrench`` (module docstring).
    """
    shapes = (state.q.shape, state.v.shape) + (() if accel is None else (accel.a.shape,))
    dyn.check_signals(robot, signals, state_shapes=shapes)
    a = np.zeros_like(state.v) if accel is None else accel.a
    shared = dyn.state_terms(robot, state.q, state.v, state_terms)
    return wrench_of_residual(robot, signals, state, residual(robot, signals, state, a, shared),
                              params, shared, a)


SMOOTH_ORDER = 2
"""Order of the Butterworth low-pass of ``smooth_hz`` (applied forward and backward)."""


def zero_phase_lowpass(t: FloatArray, values: FloatArray, cutoff_hz: float) -> FloatArray:
    """``values (N, k)`` low-passed at ``cutoff_hz`` [Hz] without delay (Butterworth of
    ``SMOOTH_ORDER``, ``sosfiltfilt``) at the sampling period of ``t (N,)`` [s]; unchanged
    when the cutoff is at or above Nyquist or the log too short to pad."""
    from scipy.signal import butter, sosfiltfilt

    if len(t) < 2:
        return values
    nyquist = 0.5 / dyn.sample_period(t)
    if cutoff_hz >= nyquist:
        return values
    sos = butter(SMOOTH_ORDER, cutoff_hz / nyquist, output="sos")
    if len(t) <= 3 * (2 * len(sos) + 1):
        return values
    return np.asarray(sosfiltfilt(sos, values, axis=0))


def corrected_residual(robot: RobotModel, t: FloatArray, state: State, delta: FloatArray,
                       params: WrenchParams, shared: dyn.StateTerms, a: FloatArray | None
                       ) -> tuple[FloatArray, FloatArray]:
    """Every foot sensed: ``delta`` (N, nv) minus the posture model (if on), minus the tare,
    with the local baseline instead of the tare on the first pass's contacts (if
    ``local``); and the tare (nv,). ``t`` (N,) [s]; ``a`` (N, nv) or None (zeros)."""
    choice = params.baseline
    offset = tare_offset(t, delta, params.tare_s, params.tare_statistic)
    if params.tare_s is None or (choice.method == "tare" and choice.posture == "off"):
        return delta - offset, offset
    if choice.posture == "base-parameters":
        acc = np.zeros_like(state.v) if a is None else a
        free = noise_model.force_free(t, np.linalg.norm(delta[:, 0:3] - offset[0:3], axis=1),
                                      params.quiet_force_n, params.noise.guard_s)
        bias = posture.fit_posture_bias(robot, state.q, state.v, acc, delta, free, choice.ridge,
                                        prior_fraction=choice.prior_fraction,
                                        fit_samples=choice.fit_samples, est=shared.est)
        delta = delta - bias.predict(state.q, state.v, acc)
        offset = tare_offset(t, delta, params.tare_s, params.tare_statistic)
    out = delta - offset
    if choice.method == "local":
        segments = posture.contact_segments(t, np.linalg.norm(out[:, 0:3], axis=1), choice)
        local, covered = posture.local_baseline(t, delta, segments, choice)
        out[covered] = delta[covered] - local[covered]
    return out, offset


def wrench_of_residual(robot: RobotModel, signals: Signals, state: State, delta: FloatArray,
                       params: WrenchParams, shared: dyn.StateTerms,
                       a: FloatArray | None = None) -> Wrench:
    """The stage's output from the untared residual ``delta`` (N, nv) [N, N·m]: tare and
    baseline, force, noise model (the part of ``run_wrench`` after the residual, for stages
    that form the residual otherwise). ``a`` (N, nv): the accelerations the residual used,
    for the posture model's regressor (None: zeros, the static form)."""
    if feet_model.unsensed_contacts(robot):
        return unsensed_wrench(robot, signals, state, delta, params, shared)
    delta, offset = corrected_residual(robot, signals.t, state, delta, params, shared, a)
    if params.smooth_hz is not None:
        delta = zero_phase_lowpass(signals.t, delta, params.smooth_hz)
    force_world, moment_world = wrench_from_residual(state, delta)
    std_white, white, correlation, covariance, tau = _sensed_force_noise(signals.t, delta,
                                                                         force_world, params)
    n = len(delta)
    return Wrench(delta_E=delta, force_world=force_world, moment_world=moment_world,
                  tare=offset, stance=_stance(robot, state, n),
                  foot_wrench=np.zeros((n, len(robot.config.contacts), 6)),
                  hypothesis=np.full(n, -1, dtype=np.int64),
                  force_std_white=np.full(n, std_white), force_std_band=np.zeros(n),
                  noise_white=white, noise_band=np.zeros(delta.shape),
                  noise_correlation=correlation, noise_covariance=covariance, noise_tau=tau)


def _stance(robot: RobotModel, state: State, n: int) -> BoolArray:
    n_c = len(robot.config.contacts)
    return state.stance if state.stance.shape == (n, n_c) else np.zeros((n, n_c), dtype=bool)


def _window(t: FloatArray, params: WrenchParams) -> BoolArray:
    """The tare window (the quiet period of the noise model): ``TARE_S`` without a tare."""
    length = params.tare_s if params.tare_s is not None else TARE_S
    return np.asarray(t < t[0] + length)


def _sensed_force_noise(t: FloatArray, delta: FloatArray, force_world: FloatArray,
                        params: WrenchParams
                        ) -> tuple[float, FloatArray, float, FloatArray, FloatArray]:
    """Every foot sensed: the force is δE's rows 0:3, so its per-sample 1σ [N] is the root of
    the summed force-free variances of those rows (rotation-invariant); also the white noise
    of every row (nv,) [N, N·m], the whitened residual's correlation time [samples], the
    row covariance (nv, nv) and each row's τ (nv,) (``noise.white_noise``; empty arrays
    when the residual is exact)."""
    white = noise_model.white_noise(t, delta, np.linalg.norm(force_world, axis=1),
                                    params.quiet_force_n, _window(t, params), params.noise)
    if white is None:
        return 0.0, np.zeros(delta.shape[1]), 1.0, np.zeros((0, 0)), np.zeros(0)
    return (float(np.sqrt(np.sum(white.white[0:3] ** 2))), white.white, white.correlation,
            white.covariance, white.tau)


def unsensed_wrench(robot: RobotModel, signals: Signals, state: State, delta: FloatArray,
                    params: WrenchParams, shared: dyn.StateTerms) -> Wrench:
    """The ``wrench`` stage when some stance foot has no sensor (module docstring).

    ``delta`` (N, nv): the untared residual (sensed feet subtracted).
    """
    n, nv = delta.shape
    contacts = feet_model.unsensed_contacts(robot)
    stance = _stance(robot, state, n)
    unknown = stance[:, list(contacts)]
    if not unknown.any() and not robot.config.ft_sensors:
        raise PipelineError(f"robot '{robot.name}' has no force/torque sensors and no foot is "
                            "ever in stance in this log (stage state's stance rule, "
                            "docs/estimator.md): the ground wrench cannot be separated from an "
                            "external force, so virtualskin cannot estimate it")
    terms = shared.frames()
    columns = feet_model.foot_columns(
        feet_model.contact_jacobians(robot, terms.jacobian, terms.frame_ids, contacts), unknown)
    # --- tare and white noise over the tare window, unweighted projections
    window = _window(signals.t, params)
    basis = feet_model.foot_basis(columns[window])
    projected = feet_model.project_out(basis, delta[window])
    offset = np.zeros(nv)
    if params.tare_s is not None:
        tare_offset(signals.t, delta, params.tare_s, params.tare_statistic)  # checks the window
        offset = (np.asarray(np.mean(projected, axis=0)) if params.tare_statistic == "mean"
                  else np.asarray(np.median(projected, axis=0)))
    quiet = projected - feet_model.project_out(basis, np.broadcast_to(offset, projected.shape))
    white = noise_model.projected_row_sigma(quiet, feet_model.complement(basis),
                                            params.noise.weight_floor)
    tau = signals.tau_joints  # a torque-scale error at the tare is in the tare
    tau_change = tau - (np.median(tau[window], axis=0) if params.tare_s is not None else 0.0)
    band = noise_model.joint_band(robot, signals.dq_joints, params.noise, tau_change)
    correlation = noise_model.correlation_samples(quiet / np.where(white > 0, white, 1.0))
    model = noise_model.NoiseModel(white, band, correlation, params.noise.weight_floor)
    delta = delta - offset
    # --- every searched link, jointly with the feet, per chunk
    links = tuple(robot.search_links)
    support = link_support(robot, links)
    J_world = shared.world_jacobian()
    scale = model.scales()
    unit = float(np.sqrt(np.mean((model.sigma() / scale)[:, 3:] ** 2)))  # weighted rows' noise
    force = np.full((n, 3), np.nan)
    moment = np.full((n, 3), np.nan)
    foot = np.zeros((n, len(robot.config.contacts), 6))
    best = np.full(n, -1, dtype=np.int64)
    std_white = np.full(n, np.nan)
    std_band = np.full(n, np.nan)
    constrained = feet_model.ConstrainedFit(feet_model.foot_limits(robot), nv)
    limits = feet_model.foot_limits(robot)
    for start in range(0, n, params.chunk):
        idx = slice(start, min(start + params.chunk, n))
        s = scale[idx]
        J_w = J_world[idx] / s[:, None, :]
        A_w = columns[idx] / s[:, :, None]
        d_w = delta[idx] / s
        basis = feet_model.foot_basis(A_w)
        fit = solve_wrenches(J_w, support, d_w, nuisance=basis)
        feet_only = np.sum(feet_model.project_out(basis, d_w) ** 2, axis=1)  # e0², no link
        e1 = np.where(np.isfinite(fit.e1), fit.e1, np.inf)
        order = np.argsort(e1, axis=1)
        chosen = order[:, 0]
        rows = np.arange(len(chosen))
        J_link = J_w * support[chosen][:, None, :]
        hyp = feet_model.fit_hypothesis(J_link, A_w, d_w)
        F = fit.force[rows, chosen]
        M = fit.moment[rows, chosen]
        feet_fit = hyp.feet
        # no contact: the best link does not beat the feet alone by more than noise
        quiet = feet_only - e1[rows, chosen] ** 2 <= params.contact_chi2 * unit**2
        F[quiet], M[quiet], chosen[quiet] = 0.0, 0.0, -1
        if quiet.any():  # the feet alone carry the residual there
            feet_fit[quiet] = feet_model.fit_hypothesis(
                np.zeros_like(J_link[quiet]), A_w[quiet], d_w[quiet]).feet
        if params.limits == "violations":
            bad = np.flatnonzero(feet_model.violations(feet_fit, unknown[idx], limits) & ~quiet)
            for i in bad:
                if not feet_model.separable(J_link[i], A_w[i], unknown[start + i]):
                    continue  # the best link absorbs foot wrenches: nothing to constrain
                best_cost, pick = np.inf, None
                for link in order[i, :params.limit_hypotheses]:
                    J_i = J_w[i] * support[link][None, :]
                    if not feet_model.separable(J_i, A_w[i], unknown[start + i]):
                        continue  # its wrench absorbs foot wrenches: the limits say nothing
                    try:
                        w, f, cost = constrained.solve(J_i, A_w[i], d_w[i], unknown[start + i])
                    except PipelineError:  # the solver stalled: keep the unconstrained fit
                        continue
                    if cost < best_cost:
                        best_cost, pick = cost, (link, w, f)
                if pick is not None:
                    if pick[0] != chosen[i]:  # another link: its own gain for force_std
                        J_new = J_w[i: i + 1] * support[pick[0]][None, None, :]
                        hyp.gain[i] = feet_model.fit_hypothesis(
                            J_new, A_w[i: i + 1], d_w[i: i + 1]).gain[0]
                    chosen[i], w, feet_fit[i] = pick[0], pick[1], pick[2]
                    F[i], M[i] = w[0:3], w[3:6]
        gain = hyp.gain[:, 0:3, :] / s[:, None, :]  # raw rows → force [N per N·m]
        std_white[idx] = np.sqrt(np.einsum("niv,v->n", gain**2, white**2))
        std_band[idx] = np.sqrt(np.einsum("niv,nv->n", gain**2, band[idx] ** 2))
        force[idx], moment[idx], best[idx] = F, M, chosen
        for slot, c in enumerate(contacts):
            foot[idx, c] = feet_fit[:, 6 * slot: 6 * slot + 6]
    return Wrench(delta_E=delta, force_world=force, moment_world=moment, tare=offset,
                  stance=stance, foot_wrench=foot, hypothesis=best, force_std_white=std_white,
                  force_std_band=std_band, noise_white=white, noise_band=band,
                  noise_correlation=correlation, noise_floor=params.noise.weight_floor,
                  links=links, unsensed=True)
