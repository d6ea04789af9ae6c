"""The Bayes-error bound of a contact's link decision under the noise model of the residual.

A contact is a link ``k``, a point ``x`` on its surface and a force ``F`` (world) at a pose
``q``; its *signature* is ``s = J_kᵀ(q) [F; x × F]`` (nv) [N, N·m], the mean residual it
leaves. Over a contact of ``n`` samples the mean residual is ``s + e`` with ``e ~ N(0,
Σ_mean)``, ``Σ_mean = Σ_white / n_eff + Σ_bias`` (``ContactNoise``, built from the noise model
by ``contact_noise``): the white part averages over the effective number of independent
samples, the bias part does not (the band, and the tare's own error: the residual less
a statistic of a short initial window, whose noise every later sample shares).
Everything below works in the *whitened* rows ``L⁻¹ r`` (``Σ_mean = L Lᵀ``, ``whitener``),
where the noise is ``N(0, I)``.

**Hypotheses.** A link ``h``'s hypothesis set is a pure force at any point ``y`` of its
surface (sampled: ellipsoid points or points on the mesh's faces) with any force ``f``:
``{J_hᵀ [I; S(y)] f}``. Per point it is a 3-D subspace (``point_columns``), widened by
the point's two tangent steps (``tangent_columns``, under a Gaussian prior of the
sampling's spacing: the surface between the samples), and the distance
of a residual to the set is the smallest, over the points, of its distance to that
subspace (brute force over the points, the force by weighted linear least squares:
``set_distances``). Without the geometry a link's set is its whole 6-D wrench span
(``span_distance``, one projection): every hypothesis is larger, so its distance is
smaller, the bound weaker. A member can carry an offset (``Member``: an affine set
``o + span(Q)``), which gives simple hypotheses (no columns) their place too.

**Pairwise bound.** ``d`` = the whitened (Mahalanobis) distance from ``s`` to the rival's
set; the binary Bayes error between the simple hypothesis ``s`` and the nearest member of
the rival's set, equal priors, is ``Φ(−d/2)`` (``pairwise_error``).

**Many links.** ``accuracies`` draws ``e`` from ``Σ_mean`` (Monte Carlo) and decides
among the searched links by two rules (``RULES``). ``glrt``: the minimum distance to each
link's set (the generalized likelihood ratio, each composite hypothesis represented by
its best member), the practical rule for composite hypotheses. ``bayes``: the exact Bayes
rule for a prior of equal link probabilities, the point uniform over each link's sampled
surface (a mixture of Gaussians of the sampling's spacing about the samples) and a flat
prior on the force: the largest marginal likelihood, which integrates each link's
likelihood over its points and forces. Per member that integral is Gaussian (the members
are linear), so the rule is the GLRT's distances plus each member's log volume
(``Members.log_weight``): the GLRT drops those volume terms, and can lose to a rule
that keeps them (a rival whose set reaches the residual only through a sliver of its
surface holds little prior mass there). Bayes' rule is optimal on average over its
prior; for one fixed contact it is the accuracy the optimal rule reaches there.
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
"""Monte-Carlo draws evaluated at once in ``accuracies`` (memory ∝ members · columns · chunk)."""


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


TARE_EFFICIENCY = {"mean": 1.0, "median": np.pi / 2.0}
"""Variance of a tare statistic over n independent Gaussian samples, in units of σ²/n (the
median's asymptotic π/2)."""


def contact_noise(model: NoiseModel, samples: BoolArray | IntArray, tare_samples: int = 0,
                  tare_statistic: str = "median") -> ContactNoise:
    """``ContactNoise`` of the mean over ``samples`` (a mask (N,) or indices) from the noise
    model: ``Σ_white = diag(white²)``, ``n_eff = n / correlation``, ``Σ_bias`` the band's
    mean square over the samples on the diagonal (a bias per row, rows independent) plus
    the tare's own error when the residual was tared over ``tare_samples`` samples with
    ``tare_statistic``: ``TARE_EFFICIENCY × Σ_white / (tare_samples / correlation)``, the
    same for every sample of the contact, so a bias of its mean. The one place that reads
    the noise model's fields."""
    band = np.asarray(model.band)[samples]
    n = len(band)
    if n == 0:
        raise PipelineError("contact noise: the contact has no samples")
    if tare_statistic not in TARE_EFFICIENCY:
        raise PipelineError(f"tare statistic '{tare_statistic}' is not one of: "
                            + ", ".join(TARE_EFFICIENCY))
    correlation = max(float(model.correlation), 1.0)
    covariance = np.diag(np.asarray(model.white, dtype=float) ** 2)
    bias = np.diag(np.mean(band**2, axis=0))
    if tare_samples > 0:
        bias = bias + TARE_EFFICIENCY[tare_statistic] * covariance * correlation / tare_samples
    return ContactNoise(covariance, n / correlation, bias)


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
    its offset (zeros for the linear sets of link hypotheses). ``log_weight (P,)``: the
    log of the member's share of the marginal likelihood beside ``−D/2`` (``members``):
    ``−½ log det(ÃᵀÃ)`` of its parameters' information, the log of its prior's
    normalization and ``−log P`` (each member a ``1/P`` share of the hypothesis' prior).
    """

    basis: FloatArray
    offset: FloatArray
    log_weight: FloatArray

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
    formula of ``member_distances`` holds for them: the stacked residual is zero below).

    The marginal likelihood of a residual under the member, its free parameters under a
    flat prior and the others under the Gaussian one, is ``exp(−D/2 + log_weight)`` up to
    factors of 2π and of the flat prior's density, the same for every hypothesis with as
    many free and as many Gaussian parameters (Laplace's formula, exact for a linear
    member: ``∫ exp(−|r − Aθ|²/2) N(θ_g; 0, σ²) dθ = exp(−D/2) (2π)^{c/2}
    det(ÃᵀÃ)^{−½} Π 1/(√(2π) σ_j)``)."""
    columns = np.asarray(columns, dtype=float)
    white = np.einsum("ij,pjc->pic", whiten, columns)
    count, nv = columns.shape[0], columns.shape[1]
    offset = (np.zeros((count, nv)) if offsets is None
              else np.asarray(offsets, dtype=float) @ whiten.T)
    if nuisance is not None and nuisance.shape[1]:
        q_nuisance = orthonormal(whiten @ nuisance)
        white = white - q_nuisance[None] @ (q_nuisance.T[None] @ white)
        offset = offset - (offset @ q_nuisance) @ q_nuisance.T
    share = np.full(count, -np.log(count))
    if white.shape[2] == 0:
        return Members(white, offset, share)
    log_prior = np.zeros(count)
    if prior is not None:
        weights = np.broadcast_to(np.asarray(prior, dtype=float), (count, white.shape[2]))
        rows = weights[:, :, None] * np.eye(white.shape[2])[None]
        white = np.concatenate([white, rows], axis=1)
        log_prior = np.sum(np.log(np.where(weights > 0, weights, 1.0)), axis=1)
    q, r = np.linalg.qr(white)
    diagonal = np.abs(np.diagonal(r, axis1=1, axis2=2))
    keep = diagonal > 1e-10 * np.maximum(diagonal.max(axis=1, keepdims=True), 1e-300)
    log_det = np.sum(np.log(np.where(keep, diagonal, 1.0)), axis=1)  # ½ log det(ÃᵀÃ)
    return Members(np.asarray(q[:, :nv] * keep[:, None, :]), offset,
                   np.asarray(share + log_prior - log_det))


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
def glrt_score(distances: FloatArray, hypothesis: Members) -> FloatArray:
    """The generalized likelihood ``−min_y D_y`` (M,) of each draw under a hypothesis, from
    its members' squared distances ``(P, M)``."""
    return np.asarray(-distances.min(axis=0))


def bayes_score(distances: FloatArray, hypothesis: Members) -> FloatArray:
    """The log marginal likelihood ``log Σ_y exp(−D_y/2 + w_y)`` (M,) of each draw, the
    members' prior shares and volumes ``w`` (``Members.log_weight``) included."""
    from scipy.special import logsumexp

    return np.asarray(logsumexp(-0.5 * distances + hypothesis.log_weight[:, None], axis=0))


RULES = {"glrt": glrt_score, "bayes": bayes_score}
"""The decision rules ``accuracies`` evaluates: the hypothesis of the largest score wins.
``bayes`` is the Bayes rule (equal link priors, the members' priors within each link), the
optimum on average over that prior; ``glrt`` the generalized likelihood ratio."""


@dataclass(frozen=True)
class Accuracy:
    """One rule's Monte-Carlo result: ``accuracy`` (share of draws where the truth wins),
    ``stderr`` its standard error, ``wins (H,)`` draws won by each hypothesis, ``draws``."""

    accuracy: float
    stderr: float
    wins: IntArray
    draws: int


def decide(residuals: FloatArray, hypotheses: Sequence[Members]) -> dict[str, IntArray]:
    """Per rule of ``RULES``, the winning hypothesis ``(M,)`` for residuals ``(nv, M)``
    (whitened). Ties go to the lower index."""
    scores: dict[str, list[FloatArray]] = {rule: [] for rule in RULES}
    for hypothesis in hypotheses:
        distances = member_distances(hypothesis, residuals)
        for rule, score in RULES.items():
            scores[rule].append(score(distances, hypothesis))
    return {rule: np.asarray(np.argmax(np.stack(values), axis=0))
            for rule, values in scores.items()}


def accuracies(signature_white: FloatArray | Sequence[FloatArray],
               hypotheses: Sequence[Members], truth: int | Sequence[int], draws: int,
               rng: np.random.Generator) -> dict[str, Accuracy]:
    """Monte-Carlo accuracy of every rule of ``RULES`` among ``hypotheses`` for residuals
    ``signature_white + z``, ``z ~ N(0, I)`` (whitened rows), the truth being hypothesis
    ``truth``. Several signatures (and one truth each) are drawn from in turn, equally
    often: the accuracy over a set of contacts."""
    signatures = np.atleast_2d(np.asarray(signature_white, dtype=float))
    truths = np.atleast_1d(np.asarray(truth, dtype=np.int64))
    if len(truths) != len(signatures):
        raise PipelineError(f"{len(signatures)} signatures but {len(truths)} truths")
    if np.any(truths < 0) or np.any(truths >= len(hypotheses)):
        raise PipelineError(f"truth {truths.tolist()} is not among {len(hypotheses)} "
                            "hypotheses")
    if draws < 1:
        raise PipelineError(f"draws must be ≥ 1, got {draws}")
    wins = {rule: np.zeros(len(hypotheses), dtype=np.int64) for rule in RULES}
    right = dict.fromkeys(RULES, 0)
    for start in range(0, draws, DRAW_CHUNK):
        m = min(DRAW_CHUNK, draws - start)
        which = (start + np.arange(m)) % len(signatures)
        r = signatures[which].T + rng.standard_normal((signatures.shape[1], m))
        for rule, winner in decide(r, hypotheses).items():
            wins[rule] += np.bincount(winner, minlength=len(hypotheses))
            right[rule] += int(np.sum(winner == truths[which]))
    out = {}
    for rule in RULES:
        accuracy = right[rule] / draws
        out[rule] = Accuracy(accuracy, float(np.sqrt(accuracy * (1.0 - accuracy) / draws)),
                             wins[rule], draws)
    return out
