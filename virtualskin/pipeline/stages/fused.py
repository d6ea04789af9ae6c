"""Stage ``wrench-fused`` (variant ``fused``): the dynamic and static residuals combined row by row.

The dynamic residual ``δE_d = residual(â)`` and the static one ``δE_s = residual(0)``
differ by ``D = δE_d − δE_s = M(q) â`` (N, nv) (RNEA is linear in the accelerations: one
extra RNEA, no mass matrix), and ``D`` holds no external force. With ``c`` the errors both
share (torque and F/T noise, model errors), ``u = M ε_a`` the acceleration error of the
differentiated velocities and ``s = M a`` the inertial term that the static residual
neglects, ``e_d = c + u`` and ``e_s = c − s``. Row by row and sample by sample the fused
residual is

    δE_f = δE_s + w ⊙ D = w δE_d + (1 − w) δE_s,
    w = (v_s − c_ds) / (v_d + v_s − 2 c_ds)  clipped to [0, 1],

the ``w`` that minimizes ``E[(w e_d + (1 − w) e_s)²]`` with ``v_d = E[e_d²]``,
``v_s = E[e_s²]`` and their covariance ``c_ds = E[e_d e_s]`` (the inverse-variance weight
``v_s / (v_d + v_s)`` when the two errors are uncorrelated; here they are not, ``c`` is in
both). The denominator is ``E[D²]`` and the numerator ``−E[e_s D]``. How they are estimated
is the ``rule`` (``RULES``):

- ``motion`` (default): ``E[D²]`` is the mean of ``D²`` over a window of ``window_s``
  around each sample, contacts included (``D`` holds no external force), so the static
  error follows the motion; the acceleration error is taken as stationary, with variance
  ``σ_u² = ⟨D²⟩ + ⟨e_s D⟩`` over the force-free samples of the log, so that the inertial
  term's mean square is ``E[D²] − σ_u²`` and ``w = 1 − σ_u² / E[D²]``. A window's mean
  square is itself noisy (standard error ``σ_u² √(2 τ₂ / n)`` over ``n`` samples, with
  ``τ₂ = 1 + 2 Σ ρ_k²`` of ``D`` over the force-free samples of the tare window, else of
  the log): the inertial term is ``ŝ² = max(0, E[D²] − σ_u² (1 + margin √(2 τ₂ / n)))``
  and ``w = ŝ² / (ŝ² + σ_u²)``, so that at rest the noise of the estimate does not mix the
  acceleration error in.
- ``quiet-windows``: both moments over the force-free samples of the window alone, ``w``
  interpolated in time across windows with less than ``min_quiet_share`` of them
  force-free (contacts).

**Force-free samples**: the noise model's rule (``noise.force_free``: below ``quiet_force_n``
of the wrench parameters, more than the noise parameters' ``guard_s`` from any sample above
it) on the dynamic residual's force ``|δE_d[0:3]|`` (tared as ``wrench`` tares) averaged
over ``smooth_s``, whose accelerometer noise would otherwise cross the threshold now and
then. With fewer than ``noise.MIN_QUIET_SAMPLES`` of them the tare window (which ``wrench``
assumes force-free) is used; without a tare that is an error. Both residuals are tared (as
``wrench`` tares) before they are combined, since their offsets differ (an accelerometer
bias is in ``D``) and the weights change with time; the moments are those of the tared
residuals, about zero. ``δE_f`` then goes through ``wrench.wrench_of_residual`` (its tare,
now about zero; the force; the noise model). Every foot needs an F/T sensor (the
force-free rule reads the base rows).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from virtualskin.errors import PipelineError
from virtualskin.models.conventions import BoolArray, FloatArray
from virtualskin.pipeline import dynamics as dyn
from virtualskin.pipeline.stages import feet as feet_model
from virtualskin.pipeline.stages import noise as noise_model
from virtualskin.pipeline.stages import wrench as wrench_stage

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel
    from virtualskin.pipeline.dynamics import Signals
    from virtualskin.pipeline.stages.accel import Accel
    from virtualskin.pipeline.stages.state import State


MAX_LAG = 300
"""[samples] Longest lag of ``square_correlation``."""


FUSED_SMOOTH_HZ = 5.0
"""[Hz] The fused variant's zero-phase low-pass of δE (``WrenchParams.smooth_hz``): on the
hard campaigns of issue 16 (docs/hard-contacts.md) it cut the force error from 9 % to 2 %
standing and from 9 % to 5 % in motion, and raised the episodes whose link is right."""


@dataclass(frozen=True)
class FusedParams:
    """Parameters of the ``wrench-fused`` stage (module docstring).

    ``wrench``: the parameters of the part after the residual (tare, noise model,
    ``quiet_force_n`` [N], which is also the force-free threshold here; by default the
    ``FUSED_SMOOTH_HZ`` low-pass). ``rule``: how the
    weights' moments are estimated (``RULES``). ``window_s`` [s]: the window of the local
    moments. ``smooth_s`` [s]: the force is averaged over this before the force-free
    threshold (0: not averaged). ``min_quiet_share``: ``quiet-windows`` interpolates
    across windows with less than this share of force-free samples. ``margin``: ``motion``
    counts the inertial term only where the window's mean square exceeds ``σ_u²`` by this
    many of its standard errors.
    """

    wrench: wrench_stage.WrenchParams = field(
        default_factory=lambda: wrench_stage.WrenchParams(smooth_hz=FUSED_SMOOTH_HZ))
    rule: str = "motion"
    window_s: float = 1.0
    smooth_s: float = 0.1
    min_quiet_share: float = 0.25
    margin: float = 2.0

    def __post_init__(self) -> None:
        if self.rule not in RULES:
            raise PipelineError(f"fused rule '{self.rule}' does not exist; rules: "
                                + ", ".join(RULES))
        if not (np.isfinite(self.window_s) and self.window_s > 0):
            raise PipelineError(f"fused window_s must be a number > 0 s, got {self.window_s}")
        if not (np.isfinite(self.smooth_s) and self.smooth_s >= 0):
            raise PipelineError(f"fused smooth_s must be a number >= 0 s, got {self.smooth_s}")
        if not (np.isfinite(self.margin) and self.margin >= 0):
            raise PipelineError(f"fused margin must be a number >= 0, got {self.margin}")
        if self.wrench.baseline.posture != "off":
            raise PipelineError("the fused variant does not take the posture model (its "
                                "residual mixes the inertial term row by row); use posture "
                                "'off' or the dynamic variant")
        if not 0.0 < self.min_quiet_share <= 1.0:
            raise PipelineError("fused min_quiet_share must be in (0, 1], got "
                                f"{self.min_quiet_share}")

    @property
    def tare_s(self) -> float | None:
        """The tare window [s] (that of ``wrench``), which ``estimate`` warns about."""
        return self.wrench.tare_s

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Fusion:
    """The fused residual and how it was formed.

    ``delta_E`` (N, nv): the fused residual of the tared residuals [N, N·m]; ``weight`` (N, nv) in [0, 1]:
    the dynamic residual's share per row and sample; ``force_free`` (N,): the force-free
    samples the moments were taken on; ``accel_variance`` (nv,): ``σ_u²`` of the ``motion``
    rule [N², (N·m)²] (NaN for ``quiet-windows``).
    """

    delta_E: FloatArray
    weight: FloatArray
    force_free: BoolArray
    accel_variance: FloatArray


def window_mean(t: FloatArray, x: FloatArray, window_s: float, mask: BoolArray | None = None
                ) -> tuple[FloatArray, FloatArray]:
    """Mean of ``x`` (N, ...) over the samples within ``window_s / 2`` of each sample [s]
    (only those of ``mask`` (N,), when given), and how many samples it took (N,)."""
    keep = np.ones(len(t), dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    weights = keep.reshape((-1,) + (1,) * (x.ndim - 1)).astype(float)
    sums = np.concatenate([np.zeros((1, *x.shape[1:])), np.cumsum(x * weights, axis=0)])
    counts = np.concatenate([[0.0], np.cumsum(keep.astype(float))])
    lo = np.searchsorted(t, t - window_s / 2, side="left")
    hi = np.searchsorted(t, t + window_s / 2, side="right")
    n = counts[hi] - counts[lo]
    shape = (-1,) + (1,) * (x.ndim - 1)
    return (sums[hi] - sums[lo]) / np.maximum(n, 1.0).reshape(shape), n


def force_free(t: FloatArray, force: FloatArray, threshold_n: float, smooth_s: float,
               guard_s: float) -> BoolArray:
    """(N,) the noise model's force-free samples (``noise.force_free``: below
    ``threshold_n`` [N], more than ``guard_s`` [s] from any sample that is not) of the force
    ``force`` (N, 3) [N] averaged over ``smooth_s`` [s] (0: not averaged)."""
    magnitude = (np.linalg.norm(window_mean(t, force, smooth_s)[0], axis=1) if smooth_s > 0
                 else np.linalg.norm(force, axis=1))
    return noise_model.force_free(t, magnitude, threshold_n, guard_s)


def square_correlation(x: FloatArray, max_lag: int = MAX_LAG) -> FloatArray:
    """``τ₂ = 1 + 2 Σ_k ρ_k²`` [samples] of every column of ``x`` (n, m) (each summed up to
    ``max_lag`` or its first non-positive ``ρ_k``): the mean of ``x²`` over ``n`` samples of a
    Gaussian process has the variance ``2 σ⁴ τ₂ / n``."""
    x = x - x.mean(axis=0)
    var = np.sum(x * x, axis=0)
    out = np.ones(x.shape[1])
    for j in np.flatnonzero(var > 0):
        for lag in range(1, min(max_lag, len(x) - 1)):
            rho = float(np.dot(x[:-lag, j], x[lag:, j]) / var[j])
            if rho <= 0.0:
                break
            out[j] += 2.0 * rho**2
    return out


def _motion_weight(t: FloatArray, static: FloatArray, difference: FloatArray, quiet: BoolArray,
                   params: FusedParams) -> tuple[FloatArray, FloatArray]:
    """``w = ŝ² / (ŝ² + σ_u²)`` with ``ŝ² = ⟨D²⟩_window − σ_u² (1 + margin √(2 τ₂ / n))``
    (module docstring) and ``σ_u²`` (nv,)."""
    accel_variance = np.maximum(np.mean(difference[quiet] ** 2, axis=0)
                                + np.mean(static[quiet] * difference[quiet], axis=0), 0.0)
    local, count = window_mean(t, difference**2, params.window_s)
    still = quiet & (t < t[0] + (params.wrench.tare_s or 0.0))
    tau = square_correlation(difference[still if still.sum() >= MAX_LAG else quiet])
    error = np.sqrt(2.0 * tau[None, :] / np.maximum(count, 1.0)[:, None])
    inertial = np.maximum(local - accel_variance[None, :] * (1.0 + params.margin * error), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        weight = np.where(inertial + accel_variance > 0,
                          inertial / (inertial + accel_variance), 1.0)
    return weight, accel_variance


def _quiet_window_weight(t: FloatArray, static: FloatArray, difference: FloatArray,
                         quiet: BoolArray, params: FusedParams) -> tuple[FloatArray, FloatArray]:
    """Both moments over the window's force-free samples, interpolated across contacts."""
    cross, count = window_mean(t, -static * difference, params.window_s, quiet)
    square, _ = window_mean(t, difference**2, params.window_s, quiet)
    everything = window_mean(t, np.ones(len(t)), params.window_s)[1]
    valid = count >= params.min_quiet_share * everything
    with np.errstate(divide="ignore", invalid="ignore"):
        weight = np.where(square > 0, cross / square, 1.0)
    if not valid.any():  # no window is quiet enough: the log's force-free moments
        weight[:] = _ratio(np.mean(-static[quiet] * difference[quiet], axis=0),
                           np.mean(difference[quiet] ** 2, axis=0))
    elif not valid.all():
        for k in range(weight.shape[1]):
            weight[~valid, k] = np.interp(t[~valid], t[valid], weight[valid, k])
    return weight, np.full(static.shape[1], np.nan)


def _ratio(numerator: FloatArray, denominator: FloatArray) -> FloatArray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.asarray(np.where(denominator > 0, numerator / denominator, 1.0))


RULES: dict[str, Callable[[FloatArray, FloatArray, FloatArray, BoolArray, FusedParams],
                          tuple[FloatArray, FloatArray]]] = {
    "motion": _motion_weight,
    "quiet-windows": _quiet_window_weight,
}
"""How the weights' moments are estimated (module docstring), by name."""


def fuse(t: FloatArray, dynamic: FloatArray, static: FloatArray, params: FusedParams
         ) -> Fusion:
    """The fused residual of the untared ``dynamic`` and ``static`` residuals (N, nv)
    [N, N·m] at times ``t`` (N,) [s] (module docstring)."""
    if dynamic.shape != static.shape or dynamic.ndim != 2 or dynamic.shape[1] < 3:
        raise PipelineError(f"internal: fused residuals of shapes {dynamic.shape} and "
                            f"{static.shape}")
    wrench = params.wrench
    static = static - wrench_stage.tare_offset(t, static, wrench.tare_s, wrench.tare_statistic)
    dynamic = dynamic - wrench_stage.tare_offset(t, dynamic, wrench.tare_s,
                                                 wrench.tare_statistic)
    quiet = force_free(t, dynamic[:, 0:3], wrench.quiet_force_n, params.smooth_s,
                       wrench.noise.guard_s)
    if quiet.sum() < noise_model.MIN_QUIET_SAMPLES:
        if wrench.tare_s is None:
            raise PipelineError(
                f"variant fused: fewer than {noise_model.MIN_QUIET_SAMPLES} force-free samples "
                f"(|F| < {wrench.quiet_force_n:g} N, {wrench.noise.guard_s:g} s from any "
                "larger force) and no tare window to take instead: the weights of the dynamic and "
                "static residuals cannot be estimated; use the variant dynamic or static")
        quiet = np.asarray(t < t[0] + wrench.tare_s)
    difference = dynamic - static
    weight, accel_variance = RULES[params.rule](t, static, difference, quiet, params)
    weight = np.clip(np.nan_to_num(weight, nan=1.0), 0.0, 1.0)
    return Fusion(delta_E=static + weight * difference, weight=weight, force_free=quiet,
                  accel_variance=accel_variance)


def fused_residual(robot: RobotModel, signals: Signals, state: State, accel: Accel,
                   params: FusedParams, shared: dyn.StateTerms) -> Fusion:
    """The ``Fusion`` of the dynamic (``accel``'s accelerations) and static residuals."""
    if feet_model.unsensed_contacts(robot):
        names = [robot.config.contacts[c].name for c in feet_model.unsensed_contacts(robot)]
        raise PipelineError(f"variant fused needs an F/T sensor at every foot; robot "
                            f"'{robot.name}' has none at {', '.join(names)}: use the variants "
                            "dynamic or static, which fit those foot wrenches")
    dyn.check_signals(robot, signals, state_shapes=(state.q.shape, state.v.shape,
                                                    accel.a.shape))
    dynamic = wrench_stage.residual(robot, signals, state, accel.a, shared)
    static = wrench_stage.residual(robot, signals, state, np.zeros_like(accel.a), shared)
    return fuse(signals.t, dynamic, static, params)


def run_fused(robot: RobotModel, signals: Signals, state: State, accel: Accel,
              params: FusedParams, state_terms: dyn.StateTerms | None = None
              ) -> wrench_stage.Wrench:
    """The ``wrench-fused`` stage: ``wrench``'s output from the fused residual."""
    shared = dyn.state_terms(robot, state.q, state.v, state_terms)
    fusion = fused_residual(robot, signals, state, accel, params, shared)
    return wrench_stage.wrench_of_residual(robot, signals, state, fusion.delta_E,
                                           params.wrench, shared)
