"""The noise-weighted residual model: per-row white noise from a quiet period and the joints' friction band.

Built once per estimate by ``wrench`` and read by ``wrench``'s own fits, by ``locate`` and by
the events' force uncertainty. Two parts, per row of the generalized residual ``δE`` (nv):

- **white** ``(nv,)`` [N, N·m]: the standard deviation of the residual over a quiet period.
  With every foot wrench measured the quiet period is every sample with |F| below a
  threshold and the standard deviation is taken row by row (``quiet_row_sigma``, the rule
  ``locate`` has always used). Without a foot sensor the residual holds the unknown foot
  wrenches, so the rows are first projected on the complement of the foot columns and the
  per-row variances are recovered from the projected residual's mean squares, which are a
  known non-negative mix of them (``projected_row_sigma``, non-negative least squares).
- **friction band** ``(N, nv)`` [N·m], joint rows only (``friction_band``): torques from motor
  current include the gearbox friction. At standstill (``|q̇| < standstill_rad_s``) it is
  unknown within ±Coulomb (dry friction holds any torque up to C). Moving and
  uncompensated, it is a bias of ``C sign(q̇) + b q̇`` of the priors' size; moving and
  compensated by a joint calibration (``friction_compensated``), its remainder is left to
  the calibration's 1σ (``calibration_band``). The torque scale's 1σ (a calibration's, or the
  config's ``torque_constant_error``) times the change of the torque since the tare adds
  to it. The band's 1σ is ``band_fraction`` × that bound (default 1: after a
  motion dry friction rests at its bound, not uniformly inside it). The band is a bias: it
  does not average over a contact.

``NoiseModel.sigma()`` is the per-sample 1σ of every row ``√(white² + band²)`` (N, nv);
``NoiseModel.scales()`` the same, floored, relative to the torque rows' RMS: the row
scales that ``wrench`` and ``locate`` divide their rows by (``e1`` stays in N·m).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from virtualskin.errors import PipelineError
from virtualskin.models.conventions import BoolArray, FloatArray, IntArray

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel

MIN_QUIET_SAMPLES = 20
"""Fewer quiet samples than this and the row scales fall back to uniform weights."""

WEIGHT_MODES = ("noise", "uniform")


@dataclass(frozen=True)
class NoiseParams:
    """Parameters of the noise model (a field of ``WrenchParams``, so they enter its key).

    ``coulomb_nm``: per joint Coulomb friction amplitude [N·m] in the robot's joint order, or
    None: the robot config's ``[joint_torque]`` priors when ``source = "motor_current"``,
    zeros for torque sensors. ``friction_compensated``: a joint calibration has removed the
    moving friction (``estimate --joints``): one flag for every joint, or one per joint
    (the joints whose Coulomb and viscous friction it identified). ``standstill_rad_s``: a
    joint slower than this is at standstill [rad/s]. ``weight_floor``: a row's white noise
    is taken as at least this share of the median torque row's. ``scale_std``: per joint
    relative 1σ of the torque scale (None: the config's ``torque_constant_error``);
    ``coulomb_std_nm`` [N·m], ``viscous_std_nms`` [N·m·s/rad]: per joint 1σ of a
    calibration's compensated friction (None: 0); all three are biases in the band
    (``calibration_band``). ``band_fraction``: the band's 1σ as a share of
    its bound (``C``, or ``C + b|q̇|``): 1 (default) because dry friction, once a joint has
    moved, rests at or near its bound; ``1/√3`` would be a uniform within the bound.
    ``guard_s`` [s]: a sample is force-free only this far from every sample whose |F| reaches
    the quiet threshold (``force_free``). ``shrinkage``: the weight of the diagonal target in
    the shrunk covariance (``shrunk_covariance``), in [0, 1], or None (default) for the
    Ledoit–Wolf-type intensity estimated from the data.
    """

    coulomb_nm: tuple[float, ...] | None = None
    friction_compensated: bool | tuple[bool, ...] = False
    scale_std: tuple[float, ...] | None = None
    coulomb_std_nm: tuple[float, ...] | None = None
    viscous_std_nms: tuple[float, ...] | None = None
    standstill_rad_s: float = 0.02
    weight_floor: float = 0.1
    band_fraction: float = 1.0
    guard_s: float = 0.1
    shrinkage: float | None = None

    def __post_init__(self) -> None:
        if self.coulomb_nm is not None:
            values = tuple(float(c) for c in self.coulomb_nm)
            if not all(np.isfinite(c) and c >= 0.0 for c in values):
                raise PipelineError(f"coulomb_nm must be finite numbers >= 0 N·m, got "
                                    f"{self.coulomb_nm}")
            object.__setattr__(self, "coulomb_nm", values)
        compensated = self.friction_compensated
        if isinstance(compensated, list | tuple):
            if not all(isinstance(c, bool | np.bool_) for c in compensated):
                raise PipelineError(f"friction_compensated = {compensated!r} must be true or "
                                    "false, or one of them per joint")
            object.__setattr__(self, "friction_compensated", tuple(bool(c) for c in compensated))
        elif not isinstance(compensated, bool):
            raise PipelineError(f"friction_compensated = {compensated!r} must be true or false, "
                                "or one of them per joint")
        for name in ("scale_std", "coulomb_std_nm", "viscous_std_nms"):
            values = getattr(self, name)
            if values is None:
                continue
            numbers = tuple(float(v) for v in values)
            if not all(np.isfinite(v) and v >= 0.0 for v in numbers):
                raise PipelineError(f"{name} must be finite numbers >= 0, got {values}")
            object.__setattr__(self, name, numbers)
        if not (np.isfinite(self.standstill_rad_s) and self.standstill_rad_s >= 0.0):
            raise PipelineError(f"standstill_rad_s must be >= 0, got {self.standstill_rad_s}")
        if not (np.isfinite(self.band_fraction) and self.band_fraction >= 0.0):
            raise PipelineError(f"band_fraction must be >= 0, got {self.band_fraction}")
        if not 0.0 < self.weight_floor <= 1.0:
            raise PipelineError(f"noise weight_floor must be in (0, 1], got {self.weight_floor}")
        if not (np.isfinite(self.guard_s) and self.guard_s >= 0.0):
            raise PipelineError(f"noise guard_s must be >= 0 s, got {self.guard_s}")
        if self.shrinkage is not None and not 0.0 <= self.shrinkage <= 1.0:
            raise PipelineError(f"noise shrinkage must be in [0, 1] (or None: estimated), got "
                                f"{self.shrinkage}")

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        for name in ("coulomb_nm", "scale_std", "coulomb_std_nm", "viscous_std_nms"):
            value = getattr(self, name)
            out[name] = None if value is None else list(value)
        if isinstance(self.friction_compensated, tuple):
            out["friction_compensated"] = list(self.friction_compensated)
        return out


@dataclass(frozen=True)
class NoiseModel:
    """The noise of the residual rows (module docstring).

    ``white (nv,)`` [N, N·m]: 1σ of each row's white noise. ``band (N, nv)`` [N·m]: 1σ of the
    friction band per sample (0 on the base rows). ``correlation`` [samples]: the effective
    integrated autocorrelation time (≥ 1) of the whitened residual, the mean over its
    components: a mean over n samples has the white covariance divided by
    ``effective_samples(n) = n / correlation``. ``covariance (nv, nv)`` [N², N·m², N²·m]
    or None: the white part's full row covariance (``white_noise``), whose diagonal is
    ``white²``; None (an older artifact, or feet without a sensor) means ``diag(white²)``.
    ``tau (nv,)`` or None: each row's own integrated autocorrelation time [samples].
    """

    white: FloatArray
    band: FloatArray
    correlation: float = 1.0
    floor: float = 0.1
    """In ``scales``, a row's 1σ is taken as at least this share of the sample's median
    torque row's (the fit's conditioning: near-exact rows beside friction-band rows)."""
    covariance: FloatArray | None = None
    tau: FloatArray | None = None

    def sigma(self) -> FloatArray:
        """1σ of every row and sample, ``√(white² + band²)`` (N, nv) [N, N·m]."""
        return np.asarray(np.sqrt(self.white[None, :] ** 2 + self.band**2))

    def scales(self) -> FloatArray:
        """Relative row scales (N, nv) that the fits divide their rows by: ``sigma()``,
        floored per sample at ``floor`` × its median torque row, divided by the RMS of the
        torque rows 3:nv over the log (so that a weighted residual stays in N·m). Ones where
        every row is exact."""
        sigma = self._floored()
        unit = float(np.sqrt(np.mean(sigma[:, 3:] ** 2)))
        return np.asarray(sigma / (unit if unit > 1e-12 else 1.0))

    def scale_unit(self) -> float:
        """[N·m] what ``scales`` divides by: the RMS of the floored torque rows' 1σ (a
        weighted residual is measured in it); NaN where every row is exact."""
        unit = float(np.sqrt(np.mean(self._floored()[:, 3:] ** 2)))
        return unit if unit > 1e-12 and bool(np.any(self.sigma() > 1e-12)) else float("nan")

    def _floored(self) -> FloatArray:
        sigma = self.sigma()
        typical = np.median(sigma[:, 3:], axis=1, keepdims=True)
        sigma = np.maximum(sigma, self.floor * typical)
        return np.asarray(np.where(typical > 1e-12, sigma, 1.0))

    def white_covariance(self) -> FloatArray:
        """The white part's row covariance (nv, nv): ``covariance``, else ``diag(white²)``."""
        if self.covariance is not None and self.covariance.shape == (self.white.size,) * 2:
            return np.asarray(self.covariance)
        return np.diag(self.white**2)

    def whitener(self) -> FloatArray | None:
        """``W`` (nv, nv) with ``W Σ Wᵀ = I`` for ``Σ = white_covariance()``: the inverse of
        its lower Cholesky factor (lower triangular). None when ``Σ`` is not positive
        definite (an exact residual: white noise 0)."""
        return whitener_of(self.white_covariance())

    def effective_samples(self, n: int | float) -> float:
        """Independent samples worth ``n`` correlated ones: ``n / correlation`` (at most n,
        at least min(n, 1))."""
        n = float(n)
        if n <= 0.0:
            return 0.0
        return max(n / max(self.correlation, 1.0), min(n, 1.0))


def whitener_of(covariance: FloatArray) -> FloatArray | None:
    """``L⁻¹`` (nv, nv) for ``covariance = L Lᵀ`` (lower Cholesky), or None when it is not
    positive definite."""
    try:
        factor = np.linalg.cholesky(covariance)
    except np.linalg.LinAlgError:
        return None
    from scipy.linalg import solve_triangular

    return np.asarray(solve_triangular(factor, np.eye(len(factor)), lower=True))


# =========================================================================== white noise
def quiet_row_sigma(delta_E: FloatArray, quiet: BoolArray, weights: str, floor: float
                    ) -> FloatArray | None:
    """Relative noise ``(nv,)`` of every residual row over the ``quiet`` samples, normalized
    so that rows 3:nv have RMS 1, each row floored at ``floor`` × the median torque row's.

    None (uniform weights) for ``weights="uniform"``, with fewer than ``MIN_QUIET_SAMPLES``
    quiet samples, or when δE is exact (median torque-row noise ≤ 1e-9 N·m). This is the rule
    of ``locate``'s ``row_scales`` / ``row_scales_all`` (quiet: |F| below ``quiet_force_n``).
    """
    if weights not in WEIGHT_MODES:
        raise PipelineError(f"weights '{weights}' is not one of: " + ", ".join(WEIGHT_MODES))
    if weights == "uniform":
        return None
    quiet = quiet & np.all(np.isfinite(delta_E), axis=1)
    if quiet.sum() < MIN_QUIET_SAMPLES:
        return None
    sigma = delta_E[quiet].std(axis=0)
    typical = float(np.median(sigma[3:]))
    if not typical > 1e-9:
        return None
    return np.asarray(np.maximum(sigma, floor * typical))


def projected_row_sigma(projected: FloatArray, complement: FloatArray, floor: float
                        ) -> FloatArray:
    """Per-row white noise ``(nv,)`` [N, N·m] from residuals projected off the foot columns.

    ``projected (n, nv)``: ``P⊥ r`` over quiet samples, ``complement (n, nv, nv)``: the
    projectors ``P⊥``. With independent row noise ``Σ = diag(σ²)``, ``E[(P⊥ r)_i²] =
    Σ_j (P⊥_ij)² σ_j²``: the mean squares are a known non-negative mix of the variances,
    solved by non-negative least squares. Rows that the feet absorb entirely are not
    identifiable (σ 0 there): every row is floored at ``floor`` × the median torque row's.
    Zeros when the residual is exact (median ≤ 1e-9 N·m).
    """
    from scipy.optimize import nnls

    nv = projected.shape[1]
    if projected.shape[0] == 0:
        return np.zeros(nv)
    mean_squares = np.mean(projected**2, axis=0)
    mix = np.mean(complement**2, axis=0)
    variance, _ = nnls(mix, mean_squares)
    sigma = np.sqrt(np.maximum(variance, 0.0))
    typical = float(np.median(sigma[3:]))
    if not typical > 1e-9:
        return np.zeros(nv)
    return np.asarray(np.maximum(sigma, floor * typical))


def correlation_samples(projected: FloatArray, max_lag: int = 200) -> float:
    """Integrated autocorrelation time ``1 + 2 Σ_k ρ_k`` [samples] of the rows of
    ``projected (n, nv)`` (each summed to its first non-positive lag; median over the rows
    that carry noise), at least 1."""
    n = projected.shape[0]
    if n < 4:
        return 1.0
    x = projected - projected.mean(axis=0)
    var = np.sum(x * x, axis=0)
    times = []
    for j in np.flatnonzero(var > 1e-18 * max(float(var.max()), 1e-300)):
        total = 1.0
        for lag in range(1, min(max_lag, n - 1)):
            rho = float(np.dot(x[:-lag, j], x[lag:, j]) / var[j])
            if rho <= 0.0:
                break
            total += 2.0 * rho
        times.append(total)
    return float(max(np.median(times), 1.0)) if times else 1.0


# =========================================================================== full covariance
TAU_WINDOW = 5.0
"""Sokal's automatic window: the autocorrelation sum stops at the first lag M ≥ this × τ(M)."""

MAX_LAG = 2000
"""[samples] longest lag of the autocorrelation sums (2 s at 1 kHz)."""


@dataclass(frozen=True)
class WhiteNoise:
    """The white part of the noise model from a log's force-free stretches (``white_noise``).

    ``white (nv,)`` [N, N·m]: each row's 1σ, floored; ``covariance (nv, nv)``: the shrunk,
    floored row covariance (its diagonal ``white²``); ``tau (nv,)`` [samples]: each row's
    integrated autocorrelation time; ``correlation`` [samples]: the mean of the whitened
    components' (``NoiseModel.correlation``); ``shrinkage``: the diagonal target's weight;
    ``samples``: how many samples were used; ``source``: ``"force-free"`` or
    ``"tare window"`` (the fallback).
    """

    white: FloatArray
    covariance: FloatArray
    tau: FloatArray
    correlation: float
    shrinkage: float
    samples: int
    source: str


def force_free(t: FloatArray, force_norm: FloatArray, threshold: float, guard_s: float
               ) -> BoolArray:
    """The samples (N,) whose |F| (N,) [N] is below ``threshold`` [N] and that lie more than
    ``guard_s`` [s] from every sample where it is not (NaN counts as not below): the log's
    own force-free stretches, without the ramps of a contact that stay under the threshold."""
    t = np.asarray(t, dtype=float)
    loud = ~(np.asarray(force_norm, dtype=float) < threshold)
    if not loud.any():
        return np.asarray(~loud)
    t_loud = t[loud]
    index = np.searchsorted(t_loud, t)
    after = t_loud[np.minimum(index, len(t_loud) - 1)] - t
    before = t - t_loud[np.maximum(index - 1, 0)]
    after = np.where(index < len(t_loud), after, np.inf)
    before = np.where(index > 0, before, np.inf)
    return np.asarray(~loud & (np.minimum(np.abs(after), np.abs(before)) > guard_s))


def run_lengths(mask: BoolArray) -> IntArray:
    """Lengths of the runs of consecutive True samples of ``mask`` (N,), in order."""
    padded = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return np.asarray(edges[1::2] - edges[0::2], dtype=np.int64)


def integrated_times(x: FloatArray, lengths: IntArray, window: float = TAU_WINDOW,
                     max_lag: int = MAX_LAG) -> FloatArray:
    """Integrated autocorrelation time ``τ = 1 + 2 Σ_{k≤M} ρ_k`` [samples] of every column of
    ``x (n, m)`` (zero-mean), the rows being consecutive runs of ``lengths`` samples (no lag
    crosses from one run into the next).

    ``ρ_k``: the autocovariance at lag k pooled over the runs (each lag divided by its own
    number of pairs) over the lag-0 one, by FFT. ``M``: Sokal's automatic window, the first
    lag with ``M ≥ window · τ(M)`` (the sum beyond it is mostly noise). At least 1: a mean is
    never credited with more independent samples than it has (a differentiated noise's τ is
    below 1 in theory).
    """
    return autocorrelation(x, lengths, window, max_lag).tau


class Autocorrelation(NamedTuple):
    """``autocorrelation``'s result: ``rho (K, m)`` at lags 1..K, ``windows (m,)`` each
    column's Sokal window M (≥ 1) and ``tau (m,)`` its integrated time (≥ 1)."""

    rho: FloatArray
    windows: IntArray
    tau: FloatArray

    def pair_times(self) -> FloatArray:
        """``(m, m)`` [samples]: ``1 + 2 Σ_{k ≤ min(M_i, M_j)} ρ_i(k) ρ_j(k)`` (at least 1),
        Bartlett's factor by which correlated samples inflate the variance of the sample
        covariance of columns i and j (independent columns: that of a white column with a
        correlated one is not inflated)."""
        m = len(self.tau)
        if self.rho.shape[0] == 0:
            return np.ones((m, m))
        reach = int(self.windows.max())
        sums = np.cumsum(self.rho[:reach, :, None] * self.rho[:reach, None, :], axis=0)
        lags = np.minimum(self.windows[:, None], self.windows[None, :]) - 1
        pairs = sums[lags, np.arange(m)[:, None], np.arange(m)[None, :]]
        return np.asarray(np.maximum(1.0 + 2.0 * pairs, 1.0))


def autocorrelation(x: FloatArray, lengths: IntArray, window: float = TAU_WINDOW,
                    max_lag: int = MAX_LAG) -> Autocorrelation:
    """The pooled autocorrelation of the columns of ``x`` and their windows and integrated
    times (``integrated_times``)."""
    n, m = x.shape
    none = Autocorrelation(np.zeros((0, m)), np.ones(m, dtype=np.int64), np.ones(m))
    lengths = np.asarray(lengths, dtype=np.int64)
    if n < 4 or len(lengths) == 0 or int(lengths.sum()) != n:
        return none
    lags = int(min(max_lag, int(lengths.max()) - 1))
    if lags < 1:
        return none
    total = np.zeros((lags + 1, m))
    pairs = np.zeros(lags + 1)
    start = 0
    for length in lengths:
        part = x[start: start + length]
        start += int(length)
        size = int(2 ** np.ceil(np.log2(max(2 * length, 2))))
        spectrum = np.fft.rfft(part, size, axis=0)
        covariance = np.fft.irfft(spectrum * np.conj(spectrum), size, axis=0)
        count = min(int(length), lags + 1)
        total[:count] += covariance[:count]
        pairs[:count] += length - np.arange(count)
    with np.errstate(invalid="ignore", divide="ignore"):
        acov = total / pairs[:, None]
        rho = acov[1:] / acov[0]
    rho = np.nan_to_num(rho, nan=0.0)
    tau = 1.0 + 2.0 * np.cumsum(rho, axis=0)  # τ(M) for M = 1..lags
    reach = np.arange(1, lags + 1)[:, None] >= window * tau
    first = np.where(reach.any(axis=0), np.argmax(reach, axis=0), lags - 1)
    chosen = tau[first, np.arange(m)]
    noisy = acov[0] > 1e-18 * max(float(np.max(acov[0])), 1e-300)
    rho = np.where(noisy[None, :], rho, 0.0)
    return Autocorrelation(rho, np.asarray(first + 1, dtype=np.int64),
                           np.asarray(np.where(noisy, np.maximum(chosen, 1.0), 1.0)))


def shrunk_covariance(x: FloatArray, effective: float | FloatArray,
                      shrinkage: float | None = None) -> tuple[FloatArray, float]:
    """The row covariance (m, m) of zero-mean samples ``x (n, m)`` shrunk towards its diagonal,
    and the shrinkage λ used: ``D^½ ((1 − λ) R + λ I) D^½`` (R the sample correlation matrix,
    D its variances, which shrinkage leaves alone).

    ``shrinkage`` None: the Ledoit–Wolf-type intensity for this target (Schäfer & Strimmer
    2005, target "D"): ``λ = Σ_{i≠j} Var(r_ij) / Σ_{i≠j} r_ij²``, clipped to [0, 1], with
    ``Var(r_ij)`` the sample variance of the products of the standardized rows over n,
    multiplied by ``n / effective`` (correlated samples: ``effective`` of them independent;
    a number, or one per pair of rows (m, m)).
    Rows without noise keep a zero row and column.
    """
    n, m = x.shape
    variance = np.sum(x * x, axis=0) / max(n - 1, 1)
    sigma = np.sqrt(variance)
    noisy = sigma > 0.0
    z = np.where(noisy, x / np.where(noisy, sigma, 1.0), 0.0)
    R = z.T @ z / max(n - 1, 1)
    if shrinkage is None:
        products = (z * z).T @ (z * z)  # Σ_t z_ti² z_tj²
        mean = z.T @ z / n
        spread = (products - n * mean**2) * n / max(n - 1, 1) ** 3
        spread *= n / np.maximum(effective, 1.0)
        off = ~np.eye(m, dtype=bool)
        denominator = float(np.sum(R[off] ** 2))
        lam = float(np.clip(np.sum(spread[off]) / denominator, 0.0, 1.0)) if (
            denominator > 0.0) else 1.0
    else:
        lam = float(shrinkage)
    shrunk = (1.0 - lam) * R
    shrunk[np.diag_indices(m)] = np.where(noisy, 1.0, 0.0)
    return np.asarray(shrunk * np.outer(sigma, sigma)), lam


def white_noise(t: FloatArray, delta_E: FloatArray, force_norm: FloatArray, threshold: float,
                fallback: BoolArray, params: NoiseParams) -> WhiteNoise | None:
    """The white part of the noise model (``WhiteNoise``) from the tared residual
    ``delta_E (N, nv)`` [N, N·m] of a log whose every foot is sensed.

    Samples: the force-free stretches (``force_free``: |F| (N,) [N] below ``threshold``,
    ``params.guard_s`` away from any sample above it), or the ``fallback`` mask (the tare
    window) when they are fewer than it holds. Per row the standard deviation about the
    samples' mean, floored at ``params.weight_floor`` × the median torque row's (the floor
    scales a row and its column of the covariance, correlations kept); the covariance
    shrunk towards its diagonal (``shrunk_covariance``, with ``n / τ_ij`` effective samples
    per pair of rows, ``Autocorrelation.pair_times``); each row's τ (``integrated_times``,
    runs of consecutive samples); the correlation of the whitened residual ``W x`` (mean
    of its components' τ). None with fewer than ``MIN_QUIET_SAMPLES`` samples or an exact
    residual (median torque-row σ ≤ 1e-9 N·m).
    """
    finite = np.all(np.isfinite(delta_E), axis=1)
    chosen = force_free(t, force_norm, threshold, params.guard_s) & finite
    source = "force-free"
    if chosen.sum() < max(int(np.sum(fallback & finite)), MIN_QUIET_SAMPLES):
        chosen, source = fallback & finite, "tare window"
    n = int(chosen.sum())
    if n < MIN_QUIET_SAMPLES:
        return None
    x = delta_E[chosen] - delta_E[chosen].mean(axis=0)
    sigma = np.sqrt(np.sum(x * x, axis=0) / max(n - 1, 1))
    typical = float(np.median(sigma[3:]))
    if not typical > 1e-9:
        return None
    lengths = run_lengths(chosen)
    correlated = autocorrelation(x, lengths)
    tau = correlated.tau
    covariance, lam = shrunk_covariance(x, n / correlated.pair_times(), params.shrinkage)
    floored = np.maximum(sigma, params.weight_floor * typical)
    gain = floored / np.where(sigma > 0.0, sigma, 1.0)
    covariance = covariance * np.outer(gain, gain)
    covariance[np.diag_indices_from(covariance)] = floored**2
    W = whitener_of(covariance)
    correlation = 1.0
    if W is not None:
        correlation = max(float(np.mean(integrated_times(x @ W.T, lengths))), 1.0)
    return WhiteNoise(floored, covariance, tau, correlation, lam, n, source)


# =========================================================================== friction band
def friction_priors(robot: RobotModel, params: NoiseParams) -> tuple[FloatArray, FloatArray]:
    """Coulomb [N·m] and viscous [N·m·s/rad] amplitudes (nj,) in the robot's joint order.

    ``params.coulomb_nm`` when given (one per joint), else the config's priors for torques
    from motor current, zeros for torque sensors. Viscous: the config's priors for motor
    current, zeros otherwise.
    """
    joints = robot.joint_names
    torque = robot.config.joint_torque
    from_current = torque.source == "motor_current"
    viscous = np.array([torque.viscous_of(j) if from_current else 0.0 for j in joints])
    if params.coulomb_nm is not None:
        if len(params.coulomb_nm) != len(joints):
            raise PipelineError(f"coulomb_nm has {len(params.coulomb_nm)} values; {robot.name} "
                                f"has {len(joints)} joints ({', '.join(joints)})")
        return np.asarray(params.coulomb_nm, dtype=float), viscous
    coulomb = np.array([torque.coulomb_of(j) if from_current else 0.0 for j in joints])
    return coulomb, viscous


def friction_band(dq_joints: FloatArray, coulomb: FloatArray, viscous: FloatArray,
                  params: NoiseParams) -> FloatArray:
    """1σ of the friction torque that the measured torques leave unknown (N, nj) [N·m].

    ``band_fraction`` × the bound: at standstill ``C`` (unknown within ±C); moving,
    ``C + b|q̇|`` uncompensated and 0 compensated (module docstring).
    """
    speed = np.abs(np.asarray(dq_joints, dtype=float))
    still = speed < params.standstill_rad_s
    compensated = np.broadcast_to(np.asarray(params.friction_compensated, dtype=bool),
                                  coulomb.shape)
    moving = np.where(compensated[None, :], 0.0, coulomb[None, :] + viscous[None, :] * speed)
    return np.asarray(np.where(still, coulomb[None, :], moving) * params.band_fraction)


def _per_joint(robot: RobotModel, values: tuple[float, ...] | None, default: float,
               name: str) -> FloatArray:
    joints = robot.joint_names
    if values is None:
        return np.full(len(joints), default)
    if len(values) != len(joints):
        raise PipelineError(f"{name} has {len(values)} values; {robot.name} has {len(joints)} "
                            "joints")
    return np.asarray(values, dtype=float)


def calibration_band(robot: RobotModel, dq_joints: FloatArray, tau_change: FloatArray,
                     params: NoiseParams) -> FloatArray:
    """1σ (N, nj) [N·m] of what the torque scale and a calibration's compensation leave
    unknown: ``√((σ_s |Δτ|)² + (σ_C² + (σ_b q̇)²) [moving, compensated])``.

    ``tau_change`` (N, nj) [N·m]: the measured torques less their value at the tare (a
    scale error of the torque at the tare is in the tare), ``σ_s`` the relative 1σ of the
    torque scale (``scale_std``, else the config's ``torque_constant_error``: 0 for torque
    sensors), ``σ_C``, ``σ_b`` the calibration's 1σ of its Coulomb and viscous friction,
    counted where it compensates a moving joint. A bias, like the friction band.
    """
    torque = robot.config.joint_torque
    scale = _per_joint(robot, params.scale_std, torque.torque_constant_error, "scale_std")
    coulomb = _per_joint(robot, params.coulomb_std_nm, 0.0, "coulomb_std_nm")
    viscous = _per_joint(robot, params.viscous_std_nms, 0.0, "viscous_std_nms")
    speed = np.abs(np.asarray(dq_joints, dtype=float))
    compensated = np.broadcast_to(np.asarray(params.friction_compensated, dtype=bool),
                                  scale.shape)
    moving = (speed >= params.standstill_rad_s) & compensated[None, :]
    variance = ((scale[None, :] * np.asarray(tau_change, dtype=float)) ** 2
                + np.where(moving, coulomb[None, :] ** 2 + (viscous[None, :] * speed) ** 2,
                           0.0))
    return np.asarray(np.sqrt(variance))


def joint_band(robot: RobotModel, dq_joints: FloatArray, params: NoiseParams,
               tau_change: FloatArray | None = None) -> FloatArray:
    """The band on all nv rows (N, nv) [N·m], zeros on the base rows: the friction band and,
    with ``tau_change`` (N, nj) [N·m] (the torques less their tare value), the torque scale's
    and a calibration's (``calibration_band``), added in quadrature."""
    coulomb, viscous = friction_priors(robot, params)
    band = friction_band(dq_joints, coulomb, viscous, params)
    if tau_change is not None:
        band = np.sqrt(band**2 + calibration_band(robot, dq_joints, tau_change, params) ** 2)
    return np.concatenate([np.zeros((band.shape[0], 6)), band], axis=1)
