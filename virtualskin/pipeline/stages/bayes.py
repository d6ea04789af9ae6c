"""The Bayes-error bound of a contact's link decision under the noise model of the residual.

A contact is a link ``k``, a point ``x`` on its surface and a force ``F`` (world) at a pose
``q``; its *signature* is ``s = J_kᵀ(q) [F; x × F]`` (nv) [N, N·m], the mean residual it
leaves. Over a contact of ``n`` samples the mean residual is ``s + e`` with ``e ~ N(0,
Σ_mean)``, ``Σ_mean = Σ_white / n_eff + Σ_bias`` (``ContactNoise``, built from the noise model
by ``contact_noise``): the white part averages over the effective number of independent
samples, the bias part does not. Everything below works in the *whitened* rows
``L⁻¹ r`` (``Σ_mean = L Lᵀ``, ``whitener``), where the noise is ``N(0, I)``.

**Hypotheses.** A link ``h``'s hypothesis set is a pure force at any point ``y`` of its
surface (sampled: ellipsoid points or mesh vertices) with any force ``f``:
``{J_hᵀ [I; S(y)] f}``. Per point it is a 3-D subspace (``point_columns``), and the distance
of a residual to the set is the smallest, over the points, of its distance to that
subspace (brute force over the points, the force by weighted linear least squares:
``set_distances``). Without the geometry a link's set is its whole 6-D wrench span
(``span_distance``, one projection): every hypothesis is larger, so its distance is
smaller, the bound weaker. A member can carry an offset (``Member``: an affine set
``o + span(Q)``), which gives simple hypotheses (no columns) their place too.

**Pairwise bound.** ``d`` = the whitened (Mahalanobis) distance from ``s`` to the rival's
set; the binary Bayes error between the simple hypothesis ``s`` and the nearest member of
the rival's set, equal priors, is ``Φ(−d/2)`` (``pairwise_error``).

**Many links.** ``glrt_accuracy`` draws ``e`` from ``Σ_mean`` (Monte Carlo) and decides
by the minimum distance to each searched link's set (the generalized likelihood ratio:
each composite hypothesis is represented by its best member). For composite hypotheses
this GLRT is the practical optimum; the exact Bayes rule would integrate each link's
likelihood over a prior of its points and forces, and differs from the GLRT only by the
volume factors of those integrals (Laplace: the GLRT drops a term of the order of the
log-determinant of each set's local information, small next to ``d²`` when the sets
are well separated, and equal for sets of the same dimension). The accuracy returned is
therefore the GLRT's, a close stand-in for the Bayes accuracy, with its Monte-Carlo
standard error.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from virtualskin.errors import PipelineError
from virtualskin.models.conventions import BoolArray, FloatArray, IntArray

if TYPE_CHECKING:
    from virtualskin.pipeline.stages.noise import NoiseModel

RIDGE = 1e-12
"""Relative ridge (of the largest variance) added to a singular ``Σ_mean`` before whitening:
a row without noise would otherwise make every distance infinite."""

DRAW_CHUNK = 256
"""Monte-Carlo draws evaluated at once in ``glrt_accuracy`` (memory ∝ points · 3 · chunk)."""


# =========================================================================== noise of a mean
@dataclass(frozen=True)
class ContactNoise:
    """The noise of a contact's mean residual.

    ``covariance (nv, nv)`` [N², N·m², N²·m]: per-sample covariance of the white noise;
    ``effective_samples``: the number of independent samples the contact's mean holds
    (``n / τ``, τ the correlation time in samples); ``bias_covariance (nv, nv)``: the
    covariance of what does not average over the contact (the band).
    """

    covariance: FloatArray
    effective_samples: float
    bias_covariance: FloatArray

    def __post_init__(self) -> None:
        nv = self.covariance.shape[0]
        if self.covariance.shape != (nv, nv) or self.bias_covariance.shape != (nv, nv):
            raise PipelineError(f"contact noise: covariance {self.covariance.shape} and bias "
                                f"{self.bias_covariance.shape} must both be (nv, nv)")
        if not self.effective_samples > 0:
            raise PipelineError(f"contact noise: effective_samples must be > 0, got "
                                f"{self.effective_samples}")

    @property
    def white_mean(self) -> FloatArray:
        """``Σ_white / n_eff`` (nv, nv): the white part of the mean's covariance."""
        return np.asarray(self.covariance / self.effective_samples)

    @property
    def mean_covariance(self) -> FloatArray:
        """``Σ_mean = Σ_white / n_eff + Σ_bias`` (nv, nv)."""
        return np.asarray(self.white_mean + self.bias_covariance)


def contact_noise(model: NoiseModel, samples: BoolArray | IntArray) -> ContactNoise:
    """``ContactNoise`` of the mean over ``samples`` (a mask (N,) or indices) from the noise
    model: ``Σ_white = diag(white²)``, ``n_eff = n / correlation``, ``Σ_bias`` the band's
    mean square over the samples on the diagonal (a bias per row, rows independent). The
    one place that reads the noise model's fields."""
    band = np.asarray(model.band)[samples]
    n = len(band)
    if n == 0:
        raise PipelineError("contact noise: the contact has no samples")
    covariance = np.diag(np.asarray(model.white, dtype=float) ** 2)
    bias = np.diag(np.mean(band**2, axis=0))
    return ContactNoise(covariance, n / max(float(model.correlation), 1.0), bias)


def whitener(covariance: FloatArray) -> FloatArray:
    """``L⁻¹`` (nv, nv) with ``covariance = L Lᵀ`` (Cholesky), after a relative ``RIDGE``
    where the covariance is singular: ``L⁻¹ r`` has unit white noise."""
    covariance = np.asarray(covariance, dtype=float)
    scale = float(np.max(np.diag(covariance))) if covariance.size else 0.0
    if not scale > 0:
        raise PipelineError("contact noise: the covariance is zero (exact residual): no bound")
    try:
        factor = np.linalg.cholesky(covariance)
    except np.linalg.LinAlgError:
        factor = np.linalg.cholesky(covariance + RIDGE * scale * np.eye(len(covariance)))
    return np.asarray(np.linalg.inv(factor))


def white_share(noise: ContactNoise, separation: FloatArray) -> float:
    """Share of the white term in the variance of the optimal discriminant between two
    means ``separation`` (nv,) apart: ``uᵀ (Σ_white/n_eff) u / uᵀ Σ_mean u`` with
    ``u = Σ_mean⁻¹ separation`` (1: white noise dominates, 0: the bias does)."""
    total = noise.mean_covariance
    u = np.linalg.lstsq(total, np.asarray(separation, dtype=float), rcond=None)[0]
    denominator = float(u @ total @ u)
    return float(u @ noise.white_mean @ u / denominator) if denominator > 0 else float("nan")


# =========================================================================== hypotheses
def skew(x: FloatArray) -> FloatArray:
    """``S(x)`` (..., 3, 3) with ``S(x) f = x × f`` for vectors ``x`` (..., 3)."""
    x = np.asarray(x, dtype=float)
    out = np.zeros((*x.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -x[..., 2], x[..., 1]
    out[..., 1, 0], out[..., 1, 2] = x[..., 2], -x[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -x[..., 1], x[..., 0]
    return out


def signature(wrench_columns: FloatArray, point_world: FloatArray, force_world: FloatArray
              ) -> FloatArray:
    """``s = J_kᵀ [F; x × F]`` (nv,) [N, N·m]: ``wrench_columns (nv, 6)`` the link's ``J_kᵀ``
    for a wrench at the world origin (force, moment; world frame), ``point_world (3,)``
    [m], ``force_world (3,)`` [N]."""
    force = np.asarray(force_world, dtype=float)
    wrench = np.concatenate([force, np.cross(np.asarray(point_world, dtype=float), force)])
    return np.asarray(wrench_columns @ wrench)


def point_columns(wrench_columns: FloatArray, points_world: FloatArray) -> FloatArray:
    """``(P, nv, 3)``: ``J_kᵀ [I; S(y)]`` for each point ``y`` of ``points_world (P, 3)`` [m]: the
    residual of a unit force along each world axis at that point."""
    J = np.asarray(wrench_columns, dtype=float)
    return np.asarray(J[None, :, 0:3] + J[None, :, 3:6] @ skew(points_world))


@dataclass(frozen=True)
class Members:
    """One hypothesis set as ``P`` affine members ``offset + span(basis)``, whitened rows.

    ``basis (P, nv, c)``: orthonormal columns of each member (c may be 0); ``offset (P, nv)``:
    its offset (zeros for the linear sets of link hypotheses)."""

    basis: FloatArray
    offset: FloatArray

    def __len__(self) -> int:
        return int(self.basis.shape[0])


def members(columns: FloatArray, whiten: FloatArray, offsets: FloatArray | None = None,
            nuisance: FloatArray | None = None, prior: FloatArray | None = None) -> Members:
    """``Members`` from raw columns ``(P, nv, c)`` [per unit of the members' parameters]:
    whitened by ``whiten`` (nv, nv), the whitened ``nuisance (nv, m)`` columns (unknowns
    every hypothesis has, e.g. unsensed foot wrenches) projected out, then orthonormalized
    (QR; rank-deficient columns keep a zero column). ``offsets (P, nv)``: raw offsets.

    ``prior (P, c)`` or ``(c,)``: a Gaussian prior on the member's parameters, ``1/σ`` per
    parameter (0: free): the distance becomes ``min_θ |r − o − Aθ|² + Σ (θ_j/σ_j)²``, the
    QR of ``A`` stacked over ``diag(1/σ)``, whose top nv rows serve as the basis (the
    formula of ``member_distances`` holds for them: the stacked residual is zero below)."""
    columns = np.asarray(columns, dtype=float)
    white = np.einsum("ij,pjc->pic", whiten, columns)
    count, nv = columns.shape[0], columns.shape[1]
    offset = (np.zeros((count, nv)) if offsets is None
              else np.asarray(offsets, dtype=float) @ whiten.T)
    if nuisance is not None and nuisance.shape[1]:
        q_nuisance = orthonormal(whiten @ nuisance)
        white = white - q_nuisance[None] @ (q_nuisance.T[None] @ white)
        offset = offset - (offset @ q_nuisance) @ q_nuisance.T
    if white.shape[2] == 0:
        return Members(white, offset)
    if prior is not None:
        weights = np.broadcast_to(np.asarray(prior, dtype=float), (count, white.shape[2]))
        rows = weights[:, :, None] * np.eye(white.shape[2])[None]
        white = np.concatenate([white, rows], axis=1)
    q, r = np.linalg.qr(white)
    diagonal = np.abs(np.diagonal(r, axis1=1, axis2=2))
    keep = diagonal > 1e-10 * np.maximum(diagonal.max(axis=1, keepdims=True), 1e-300)
    return Members(np.asarray(q[:, :nv] * keep[:, None, :]), offset)


def tangent_columns(wrench_columns: FloatArray, force_world: FloatArray,
                    tangents_world: FloatArray) -> FloatArray:
    """``(P, nv, 2)``: the residual of moving each member's point by a unit step along its two
    tangent directions ``tangents_world (P, 3, 2)`` with its force ``force_world (P, 3)`` [N]
    held: ``J_ωᵀ (δ × F) = −J_ωᵀ S(F) T`` (first order: the surface near a sampled point
    as its tangent plane)."""
    J = np.asarray(wrench_columns, dtype=float)
    return np.asarray(-J[None, :, 3:6] @ skew(force_world) @ tangents_world)


def best_forces(point_cols: FloatArray, whiten: FloatArray, signature_raw: FloatArray
                ) -> FloatArray:
    """``(P, 3)`` [N]: the weighted least-squares force of each member's point columns
    ``(P, nv, 3)`` against ``signature_raw (nv,)``."""
    white = np.einsum("ij,pjc->pic", whiten, point_cols)
    target = whiten @ np.asarray(signature_raw, dtype=float)
    return np.asarray((np.linalg.pinv(white) @ target[None, :, None])[..., 0])


def orthonormal(A: FloatArray, rtol: float = 1e-10) -> FloatArray:
    """Orthonormal basis ``(m, r)`` of the columns of ``A (m, n)`` (SVD, relative rank
    tolerance)."""
    if A.shape[1] == 0:
        return np.zeros((A.shape[0], 0))
    u, s, _ = np.linalg.svd(A, full_matrices=False)
    return np.asarray(u[:, : int(np.sum(s > rtol * max(float(s[0]), 1e-300)))])


def member_distances(hypothesis: Members, residuals: FloatArray) -> FloatArray:
    """Squared whitened distances ``(P, M)`` of residuals ``(nv, M)`` (whitened) to every
    member: ``|r − o|² − |Qᵀ (r − o)|²``."""
    r = np.asarray(residuals, dtype=float)
    o, Q = hypothesis.offset, hypothesis.basis
    r_sq = np.sum(r * r, axis=0)[None, :]
    distance = r_sq - 2.0 * (o @ r) + np.sum(o * o, axis=1)[:, None]
    if Q.shape[2]:
        energy = np.einsum("pvc,vm->pcm", Q, r)  # Qᵀ r
        q_offset = np.einsum("pvc,pv->pc", Q, o)  # Qᵀ o
        along = energy - q_offset[:, :, None]
        distance -= np.sum(along * along, axis=1)
    return np.asarray(np.maximum(distance, 0.0))


def set_distances(hypothesis: Members, residuals: FloatArray) -> tuple[FloatArray, IntArray]:
    """Smallest squared distance ``(M,)`` of residuals ``(nv, M)`` (whitened) to the set, and
    the member reaching it ``(M,)``: the brute-force search over its points."""
    distance = member_distances(hypothesis, residuals)
    best = np.argmin(distance, axis=0)
    return np.asarray(distance[best, np.arange(distance.shape[1])]), np.asarray(best)


def span_distance(signature_white: FloatArray, columns_white: FloatArray) -> float:
    """Whitened distance from ``signature_white (nv,)`` to the span of ``columns_white
    (nv, c)`` (the rival's whole wrench span, no geometry): one projection."""
    Q = orthonormal(np.asarray(columns_white, dtype=float))
    rest = signature_white - Q @ (Q.T @ signature_white)
    return float(np.linalg.norm(rest))


def pairwise_error(d: FloatArray | float) -> FloatArray:
    """Binary Bayes error ``Φ(−d/2)`` of two simple hypotheses a whitened distance ``d``
    apart, equal priors."""
    from scipy.special import ndtr

    return np.asarray(ndtr(-np.asarray(d, dtype=float) / 2.0))


# =========================================================================== many links
@dataclass(frozen=True)
class GlrtResult:
    """``glrt_accuracy``'s result: ``accuracy`` (share of draws where the truth's set is the
    nearest), ``stderr`` its Monte-Carlo standard error, ``wins (H,)`` draws won by each
    hypothesis, ``draws``."""

    accuracy: float
    stderr: float
    wins: IntArray
    draws: int


def glrt_accuracy(signature_white: FloatArray, hypotheses: Sequence[Members], truth: int,
                  draws: int, rng: np.random.Generator) -> GlrtResult:
    """Monte-Carlo accuracy of the minimum-distance (GLRT) rule among ``hypotheses`` for
    residuals ``signature_white + z``, ``z ~ N(0, I)`` (whitened rows), the truth being
    hypothesis ``truth``. Ties go to the lower index."""
    if not 0 <= truth < len(hypotheses):
        raise PipelineError(f"truth index {truth} is not among {len(hypotheses)} hypotheses")
    if draws < 1:
        raise PipelineError(f"draws must be ≥ 1, got {draws}")
    s = np.asarray(signature_white, dtype=float)
    wins = np.zeros(len(hypotheses), dtype=np.int64)
    for start in range(0, draws, DRAW_CHUNK):
        m = min(DRAW_CHUNK, draws - start)
        r = s[:, None] + rng.standard_normal((len(s), m))
        best = np.stack([set_distances(h, r)[0] for h in hypotheses])  # (H, m)
        wins += np.bincount(np.argmin(best, axis=0), minlength=len(hypotheses))
    accuracy = float(wins[truth] / draws)
    return GlrtResult(accuracy, float(np.sqrt(accuracy * (1.0 - accuracy) / draws)), wins,
                      draws)
