"""The line of action of each link hypothesis: Eq. (9)'s line fit, the per-link wrench fit, row weights."""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from virtualskin.errors import PipelineError
from virtualskin.models.conventions import BoolArray, FloatArray
from virtualskin.models.geometry.ellipsoid import dot3, matvec3
from virtualskin.pipeline.stages.locate.algebra import cross_force, solve3, trace_inverse3
from virtualskin.pipeline.stages.locate.params import LocateParams
from virtualskin.pipeline.stages.noise import (
    NoiseParams,
    quiet_row_sigma,
    white_noise,
    whitener_of,
)

if TYPE_CHECKING:
    from virtualskin.pipeline.stages.noise import NoiseModel


class Lines(NamedTuple):
    """Eq. (9)'s least-squares lines for n samples and L links (``solve_lines``).

    ``x0 (n, L, 3)`` [m]: world-frame point of each line nearest the world origin (⊥ F).
    ``e1 (n, L)`` [N·m]: ``|ρ|`` on the line, ``ρ = δE − J_Pᵀ F`` over rows 3:nv.
    ``gram (n, L, 3, 3)``: ``J_ω J_ωᵀ`` over those rows and the link's columns.
    ``g (n, L, 3)`` [N·m]: ``J_ω r`` with ``r = δE − J_vᵀ F`` (the point-free residual).
    ``spread (n, L)`` [m per N·m]: ``√(tr(N⁺)/2)`` of the normal matrix — the standard
    deviation of the line's position per unit of (weighted) torque noise.
    """

    x0: FloatArray
    e1: FloatArray
    gram: FloatArray
    g: FloatArray
    spread: FloatArray


def _normal_matrix(gram: FloatArray, force_world: FloatArray) -> FloatArray:
    """``N = S(F)ᵀ G S(F)`` ``(n, L, 3, 3)`` for grams ``G (n, L, 3, 3)`` and forces ``F (n, 3)``.

    Column j is ``−F × (G (F × e_j))``, written out entry by entry: ``F × e_j`` has one zero
    entry, so ``G (F × e_j)`` is two products per row; the same operations, in the same
    order, as ``np.cross`` of ``matvec`` (the same numbers), without their temporaries.
    """
    F0, F1, F2 = (force_world[:, None, i] for i in range(3))
    normal = np.empty(gram.shape)
    G = [[gram[..., i, k] for k in range(3)] for i in range(3)]
    # w_j = G (F × e_j), with F × e_0 = (0, F2, −F1), F × e_1 = (−F2, 0, F0), F × e_2 = (F1, −F0, 0)
    for j, (a, ca, b, cb) in enumerate(((1, F2, 2, F1), (2, F0, 0, F2), (0, F1, 1, F0))):
        w0, w1, w2 = (G[i][a] * ca - G[i][b] * cb for i in range(3))
        # column j = −F × w (np.cross's order: a1 b2 − a2 b1, a2 b0 − a0 b2, a0 b1 − a1 b0)
        normal[..., 0, j] = -(F1 * w2 - F2 * w1)
        normal[..., 1, j] = -(F2 * w0 - F0 * w2)
        normal[..., 2, j] = -(F0 * w1 - F1 * w0)
    return normal


def solve_lines(J_world: FloatArray, support: BoolArray, delta_E: FloatArray,
                force_world: FloatArray) -> Lines:
    """Eq. (9) for every sample and link: the least-squares line of application points.

    ``J_world (n, 6, nv)``, ``support (L, nv)``, ``delta_E (n, nv)`` [N, N·m],
    ``force_world (n, 3)`` [N], all |F| > 0.

    Minimizes ``|ρ|``, ``ρ = r + J_ωᵀ y`` with ``y = F × x`` and ``r = δE − J_vᵀ F`` (rows
    3:nv, the link's columns): normal equations ``S(F)ᵀ G S(F) x = −S(F)ᵀ g`` with
    ``G = J_ω J_ωᵀ``, ``g = J_ω r`` (rank 2, null space F), made regular by adding
    ``tr(·) F̂ F̂ᵀ``, which leaves the solution's F-component zero. ``|ρ|²`` is evaluated as
    ``|r|² + 2 y·g + yᵀ G y`` so that no (samples × links × nv) array is formed.
    """
    n = len(force_world)
    J_lin = J_world[:, 0:3, 3:]
    J_ang = J_world[:, 3:6, 3:]
    dE = delta_E[:, 3:]
    mask_t = support[:, 3:].astype(float).T  # (K, L)
    along = np.einsum("nik,ni->nk", J_lin, force_world)  # J_vᵀ F per column
    r_squared = (np.sum(dE * dE, axis=1)[:, None]
                 + (along * along - 2.0 * dE * along) @ mask_t)  # (n, L)
    outer = (J_ang[:, :, None, :] * J_ang[:, None, :, :]).reshape(n, 9, -1)
    gram = np.swapaxes(outer @ mask_t, 1, 2).reshape(n, -1, 3, 3)
    g = np.swapaxes((J_ang * (dE - along)[:, None, :]) @ mask_t, 1, 2)  # (n, L, 3)
    # N = S(F)ᵀ G S(F), column j = −F × (G (F × e_j)), elementwise (no batched matmul)
    normal = _normal_matrix(gram, force_world)
    rhs = cross_force(force_world, g)  # −S(F)ᵀ g = F × g
    unit = force_world / np.linalg.norm(force_world, axis=1, keepdims=True)
    scale = np.trace(normal, axis1=-2, axis2=-1)[..., None, None]
    normal += scale * (unit[:, None, :, None] * unit[:, None, None, :])
    x0 = solve3(normal, rhs)
    y = cross_force(force_world, x0)
    rho_squared = (r_squared + 2.0 * dot3(y, g) + dot3(y, matvec3(gram, y)))
    # (N + λ F̂F̂ᵀ)⁻¹ = N⁺ + F̂F̂ᵀ/λ: the pseudo-inverse's trace without a decomposition
    with np.errstate(divide="ignore", invalid="ignore"):
        pinv_trace = trace_inverse3(normal) - 1.0 / scale[..., 0, 0]
    spread = np.sqrt(np.maximum(pinv_trace, 0.0) / 2.0)
    return Lines(x0, np.sqrt(np.maximum(rho_squared, 0.0)), gram, g, spread)


def residual_moment(lines: Lines, force_world: FloatArray, x_world: FloatArray) -> FloatArray:
    """Residual moment ``(n, L, 3)`` [N·m, world frame] about points ``x_world (n, L, 3)``.

    The couple ``M`` minimizing ``|ρ_x − J_ωᵀ M|`` with ``ρ_x = r + J_ωᵀ (F × x)``:
    ``M = G⁻¹ g + F × x``.
    """
    free = solve3(lines.gram, lines.g)
    return np.asarray(free + cross_force(force_world, x_world))


class Wrenches(NamedTuple):
    """Each link's least-squares wrench for n samples and L links (``solve_wrenches``).

    ``force (n, L, 3)`` [N] and ``moment (n, L, 3)`` [N·m, about the reference point, the world
    origin by default]: the wrench ``w`` minimizing ``|δE − J_linkᵀ w|`` over all nv (weighted)
    rows. ``x0 (n, L, 3)`` [m]: the point of its line of action nearest the reference point,
    relative to it, ``F × m / |F|²`` (⊥ F).
    ``e1 (n, L)`` [N·m]: the residual of a *pure force* on that link, to first order: the
    wrench fit's ``|ρ|²`` plus the cost of removing the couple along F (``couple``),
    ``c² / (∇cᵀ G⁻¹ ∇c)`` with ``c = F·m/|F|`` (the Gauss–Newton step of the constrained fit).
    ``couple (n, L)`` [N·m]: ``F·m/|F|``, the pure couple along F (0 for a single force).
    ``spread (n, L)`` [m per N·m]: ``√(tr(C⊥)/2)`` with ``C⊥`` the covariance, per unit of
    (weighted) row noise, of ``x0`` across F (first order in ``w``, ``G⁻¹`` its covariance).
    """

    force: FloatArray
    moment: FloatArray
    x0: FloatArray
    e1: FloatArray
    couple: FloatArray
    spread: FloatArray


NUISANCE_RIDGE = 1e-10
"""Relative ridge added to a link's Gram matrix, once the foot columns are projected out,
where it is numerically singular (a pivot² below ``SINGULAR_PIVOT`` of its diagonal entry):
a leg link is rank deficient then (the feet explain part of its wrench), and its fit takes
the smallest wrench in the unidentifiable directions instead of failing."""

SINGULAR_PIVOT = 1e-9


def solve_wrenches(J_world: FloatArray, support: BoolArray, delta_E: FloatArray,
                   reference: FloatArray | None = None,
                   nuisance: FloatArray | None = None,
                   precision: FloatArray | None = None) -> Wrenches:
    """The fair per-link fit: for every sample and link, the wrench ``w = (F, m)`` [N, N·m at
    the world origin] that best explains ``δE ≈ J_linkᵀ w`` over **all** nv rows.

    ``J_world (n, 6, nv)`` and ``delta_E (n, nv)``, both already divided by the rows' noise
    scales (``row_scales_all``); ``support (L, nv)``. Every link hypothesis has the same six
    parameters (the floating base makes ``J_link`` full rank), so its residual has the same
    degrees of freedom (nv − 6, nv − 5 with the couple term), and the force error is fitted
    by each hypothesis instead of being charged, unevenly, to the joint rows as in Eq. (9)
    with the force taken as exact. ``G = J_link J_linkᵀ`` (6×6), ``w = G⁻¹ J_link δE``,
    ``ρ = δE − J_linkᵀ w``. ``reference (n, L, 3)`` [m, world]: a point per link (its frame's
    origin) about which ``moment`` and ``x0`` are expressed (``x0`` then relative to it) and
    the line's position uncertainty ``spread`` is evaluated — near the link, where the line
    meets the surface, not at the world origin a metre away (the direction's uncertainty
    moves the line more the farther from the point it is evaluated at). None: the origin.

    ``nuisance (n, nv, m)``: orthonormal columns (zero columns allowed) of further unknowns
    fitted jointly with every link's wrench, in the same weighted rows: the wrenches of
    stance feet without a sensor (``feet.foot_basis``). By Frisch–Waugh the link's wrench
    is the fit of the residual and the link's columns projected on their complement,
    ``P⊥ = I − Q Qᵀ``: ``G = J P⊥ Jᵀ = J Jᵀ − (J Q)(J Q)ᵀ``, ``b = J δE − (J Q)(Qᵀ δE)`` and
    ``|ρ|² = |δE|² − |Qᵀ δE|² − bᵀ G⁻¹ b``, with a relative ridge ``NUISANCE_RIDGE`` where
    ``G`` is singular.

    ``precision (nv, nv)``: generalized least squares instead, with the rows' full relative
    precision ``P = Σ⁻¹`` (``covariance_weights``; ``J_world`` and ``delta_E`` then NOT
    divided by any scale): the fit of ``W δE ≈ W J_linkᵀ w`` for a whitener ``W`` (``WᵀW =
    P``), formed without ``W``: with ``S`` the link's support, ``G = J_S P_SS J_Sᵀ``,
    ``b = J_S (P δE)_S`` and ``|ρ|²_P = δEᵀ P δE − bᵀ G⁻¹ b`` (``P_SS`` the block of ``P``
    on the support: the link's Jacobian rows vanish elsewhere). Not with ``nuisance``.
    """
    if precision is not None:
        if nuisance is not None:
            raise PipelineError("solve_wrenches: a full precision and nuisance columns are not "
                                "supported together")
        G, b, base = _precision_normal(J_world, support, delta_E, precision)
    else:
        G, b, base = _diagonal_normal(J_world, support, delta_E, nuisance)
    return _wrench_tail(G, b, base, reference)


def _precision_normal(J_world: FloatArray, support: BoolArray, delta_E: FloatArray,
                      precision: FloatArray
                      ) -> tuple[dict[tuple[int, int], FloatArray], FloatArray, FloatArray]:
    """``solve_wrenches``' Gram entries (i ≤ j, each (n, L)), ``b (6, n, L)`` and the
    residual's weighted square before the fit (n, 1) under a full precision (its docstring)."""
    n, nv = delta_E.shape
    n_links = support.shape[0]
    rows = np.ascontiguousarray(np.moveaxis(J_world, 1, 0))  # (6, n, nv)
    weighted = delta_E @ precision  # (P δE)ᵀ per sample, P symmetric
    b = ((rows * weighted).reshape(6 * n, nv) @ support.astype(float).T).reshape(6, n, n_links)
    base = np.sum(delta_E * weighted, axis=1)[:, None]
    gram = np.empty((n_links, n, 6, 6))
    for link in range(n_links):
        columns = np.flatnonzero(support[link])
        J_S = np.ascontiguousarray(J_world[:, :, columns])  # (n, 6, s)
        PJ = J_S @ precision[np.ix_(columns, columns)]  # (n, 6, s), P_SS symmetric
        gram[link] = J_S @ np.swapaxes(PJ, 1, 2)  # (n, 6, 6), batched
    G = {(i, j): np.ascontiguousarray(gram[:, :, i, j].T) for i in range(6) for j in range(i, 6)}
    return G, b, base


def _diagonal_normal(J_world: FloatArray, support: BoolArray, delta_E: FloatArray,
                     nuisance: FloatArray | None
                     ) -> tuple[dict[tuple[int, int], FloatArray], FloatArray, FloatArray]:
    """``solve_wrenches``' Gram entries, ``b`` and pre-fit square for rows already divided by
    their scales, the nuisance columns projected out (its docstring)."""
    n, nv = delta_E.shape
    mask_t = support.astype(float).T  # (nv, L)
    # entry-major throughout: every (n, L) array below is contiguous, so the elementwise
    # arithmetic streams through memory; one GEMM each builds the Gram entries and J δE
    outer = np.empty((21, n, nv))  # J_i J_j, i ≤ j
    rows = np.ascontiguousarray(np.moveaxis(J_world, 1, 0))  # (6, n, nv)
    k = 0
    for i in range(6):
        np.multiply(rows[i], rows[i:], out=outer[k: k + 6 - i])
        k += 6 - i
    n_links = mask_t.shape[1]
    entries = (outer.reshape(21 * n, nv) @ mask_t).reshape(21, n, n_links)
    upper = [(i, j) for i in range(6) for j in range(i, 6)]
    G = {pair: entries[k] for k, pair in enumerate(upper)}
    b = ((rows * delta_E).reshape(6 * n, nv) @ mask_t).reshape(6, n, n_links)
    projected = np.zeros((n, 1))
    if nuisance is not None:
        m_cols = nuisance.shape[2]
        basis = np.ascontiguousarray(np.moveaxis(nuisance, 2, 0))  # (m, n, nv)
        JQ = ((rows[:, None] * basis[None]).reshape(6 * m_cols * n, nv) @ mask_t
              ).reshape(6, m_cols, n, n_links)
        projected = np.einsum("mnv,nv->nm", basis, delta_E)  # Qᵀ δE (n, m)
        G = {(i, j): G[(i, j)] - np.einsum("cnl,cnl->nl", JQ[i], JQ[j]) for i, j in upper}
        b = b - np.einsum("icnl,nc->inl", JQ, projected)
        with np.errstate(divide="ignore", invalid="ignore"):
            trial, _ = _cholesky6(G)
            singular = np.zeros(G[(0, 0)].shape, dtype=bool)
            for i in range(6):
                singular |= ~(trial[i][i] ** 2 > SINGULAR_PIVOT * np.abs(G[(i, i)]))
        ridge = np.where(singular, NUISANCE_RIDGE * sum(G[(i, i)] for i in range(6)) / 6.0, 0.0)
        G = {(i, j): G[(i, j)] + ridge if i == j else G[(i, j)] for i, j in upper}
    base = (np.sum(delta_E * delta_E, axis=1)[:, None]
            - np.sum(projected * projected, axis=1)[:, None])
    return G, b, base


def _wrench_tail(G: dict[tuple[int, int], FloatArray], b: FloatArray, base: FloatArray,
                 reference: FloatArray | None) -> Wrenches:
    """``solve_wrenches`` from its normal equations: the wrench, the pure-force residual, the
    line and its spread (its docstring); ``base (n, 1)``: the weighted |δE|² before the fit."""
    with np.errstate(divide="ignore", invalid="ignore"):
        factor, inv_diag = _cholesky6(G)
        z_b = _forward6(factor, inv_diag, list(b))
        w = _backward6(factor, inv_diag, z_b)  # six (n, L) arrays
    # |ρ|² = |δE|² − bᵀG⁻¹b (cancels to ~1e-13 |δE|²: e1 ~ 1e-7 N·m on exact data)
    rho_squared = base - sum(v * v for v in z_b)
    F, m = w[0:3], w[3:6]
    f2 = F[0] * F[0] + F[1] * F[1] + F[2] * F[2]
    norm = np.sqrt(f2)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_norm = 1.0 / norm
        unit = [F[i] * inv_norm for i in range(3)]
        # the couple along F and the first-order cost of forcing it to zero:
        # c = F·m/|F|, ∇c = ((m − (m·F̂)F̂)/|F|, F̂), var(c) = ∇cᵀ G⁻¹ ∇c = |L⁻¹ ∇c|², with m
        # about the world origin (G⁻¹ is the covariance of w there; c itself is invariant)
        couple = m[0] * unit[0] + m[1] * unit[1] + m[2] * unit[2]
        m_across = [(m[i] - couple * unit[i]) * inv_norm for i in range(3)]
        z = _forward6(factor, inv_diag, [*m_across, *unit])
        extra = couple**2 / sum(v * v for v in z)
        c: list[FloatArray] | None = None
        if reference is not None:  # the moment about each link's reference point, m − c × F
            c = [np.ascontiguousarray(reference[..., i]) for i in range(3)]
            m = [m[0] - (c[1] * F[2] - c[2] * F[1]),
                 m[1] - (c[2] * F[0] - c[0] * F[2]),
                 m[2] - (c[0] * F[1] - c[1] * F[0])]
        inv_f2 = inv_norm * inv_norm
        x0 = [(F[1] * m[2] - F[2] * m[1]) * inv_f2,  # F × m / |F|²
              (F[2] * m[0] - F[0] * m[2]) * inv_f2,
              (F[0] * m[1] - F[1] * m[0]) * inv_f2]
        # x0 = F × m / |F|²: dx0 = (−S(m) dF + S(F) dm)/|F|² − 2 x0 (F·dF)/|F|², across F;
        # tr(C⊥) = Σ over its 3 rows r of |L⁻¹ r|²
        # about a reference c (m_c = m − c × F, dm_c = dm − S(c) dF, S(F) S(c) = c Fᵀ − (F·c) I):
        # ∂x0/∂F = (−S(m) − (2 x0 + c) Fᵀ + (F·c) I)/|F|², ∂x0/∂m = S(F)/|F|² (already ⊥ F);
        # entry by entry over (n, L) arrays (no stacks of tiny matrix products)
        # the part along F̂ is known (x0 ⊥ F, so F̂·dx0 = −x0·dF/|F|): the rows across F of
        # |F|² ∂x0/∂F are D_ij = −(2 x0 + c)_i F_j + F_i x0_j − S(m)_ij + δ_ij F·c; the
        # 1/|F|² factor is taken out of the trace
        lever = [2.0 * x0[i] for i in range(3)]
        along_c = None
        if c is not None:
            lever = [lever[i] + c[i] for i in range(3)]
            along_c = F[0] * c[0] + F[1] * c[1] + F[2] * c[2]
        zero = np.zeros(norm.shape)
        S_m = ((zero, -m[2], m[1]), (m[2], zero, -m[0]), (-m[1], m[0], zero))
        S_F = ((zero, -F[2], F[1]), (F[2], zero, -F[0]), (-F[1], F[0], zero))
        covariance_trace = np.zeros(norm.shape)
        for i in range(3):
            entries_i: list[FloatArray] = []
            for j in range(3):
                entry = F[i] * x0[j] - lever[i] * F[j]
                if i != j:
                    entry -= S_m[i][j]
                elif along_c is not None:
                    entry += along_c
                entries_i.append(entry)
            entries_i += [S_F[i][j] for j in range(3)]
            for v in _forward6(factor, inv_diag, entries_i):
                covariance_trace += v * v
        covariance_trace *= inv_f2 * inv_f2
    e1 = np.sqrt(np.maximum(rho_squared + np.nan_to_num(extra, nan=0.0), 0.0))
    spread = np.sqrt(np.maximum(covariance_trace, 0.0) / 2.0)
    force, moment = np.stack(F, axis=-1), np.stack(m, axis=-1)
    return Wrenches(force, moment, np.stack(x0, axis=-1), e1, couple, spread)


def _cholesky6(G: dict[tuple[int, int], FloatArray]
               ) -> tuple[list[list[FloatArray]], list[FloatArray]]:
    """Cholesky factors ``L`` of stacks of symmetric positive definite 6×6 matrices, one array
    per entry (``G[(i, j)]``, i ≤ j, each of any one shape): elementwise numpy, several times
    faster than batched LAPACK for hundreds of thousands of tiny systems. Returns ``L[i][j]``
    (j ≤ i) and ``1 / L[i][i]``. Singular or indefinite: NaN."""
    factor: list[list[FloatArray]] = [[] for _ in range(6)]
    inv_diag: list[FloatArray] = []
    for j in range(6):  # in place: the (samples × links) temporaries are what costs
        pivot = G[(j, j)].copy()
        for k in range(j):
            pivot -= factor[j][k] * factor[j][k]
        np.sqrt(pivot, out=pivot)
        inv_diag.append(1.0 / pivot)
        for i in range(j + 1, 6):
            entry = G[(j, i)].copy()
            for k in range(j):
                entry -= factor[i][k] * factor[j][k]
            entry *= inv_diag[j]
            factor[i].append(entry)
        factor[j].append(pivot)
    return factor, inv_diag


def _forward6(factor: list[list[FloatArray]], inv_diag: list[FloatArray],
              v: list[FloatArray]) -> list[FloatArray]:
    """``L⁻¹ v`` for the factors of ``_cholesky6`` (v: six arrays)."""
    z: list[FloatArray] = []
    for i in range(6):
        value = v[i] * inv_diag[i] if i == 0 else v[i] - factor[i][0] * z[0]
        for k in range(1, i):
            value -= factor[i][k] * z[k]
        if i:
            value *= inv_diag[i]
        z.append(value)
    return z


def _backward6(factor: list[list[FloatArray]], inv_diag: list[FloatArray],
               z: list[FloatArray]) -> list[FloatArray]:
    """``L⁻ᵀ z`` for the factors of ``_cholesky6`` (z: six arrays)."""
    x: list[FloatArray] = [np.zeros(())] * 6
    for i in range(5, -1, -1):
        value = z[i].copy()
        for k in range(i + 1, 6):
            value -= factor[k][i] * x[k]
        value *= inv_diag[i]
        x[i] = value
    return x


def row_scales(delta_E: FloatArray, force_world: FloatArray, params: LocateParams
               ) -> FloatArray:
    """Relative noise ``(nv − 3,)`` of the residual rows 3:nv, normalized to RMS 1.

    ``weights="noise"``: the standard deviation of each row of ``δE`` over the quiet samples
    (|F| < ``quiet_force_n``: no external force, so δE is noise), floored at
    ``weight_floor`` × the median row's (``noise.quiet_row_sigma``). Uniform (ones) for
    ``weights="uniform"``, with fewer than ``MIN_QUIET_SAMPLES`` quiet samples, or when δE is
    exact (median noise ≤ 1e-9 N·m). Dividing the rows by these scales makes the least
    squares of Eq. (9) a weighted one: a row that carries more noise (e.g. the base rows,
    through the foot F/T sensors) counts less, and every link hypothesis absorbs the same
    share of noise — without it, the hypothesis whose fit lies in the noisier rows wins on
    noise alone.
    """
    sigma = _quiet_sigma(delta_E, force_world, params)
    if sigma is None:
        return np.ones(delta_E.shape[1] - 3)
    return np.asarray(sigma[3:] / np.sqrt(np.mean(sigma[3:] ** 2)))


def row_scales_all(delta_E: FloatArray, force_world: FloatArray, params: LocateParams
                   ) -> FloatArray:
    """Relative noise ``(nv,)`` of all residual rows, for ``line="wrench"``: ``row_scales``'
    rule on every row (the force rows 0:3, in N, too), normalized so that rows 3:nv have
    RMS 1 (``e1`` stays in N·m); floored at ``weight_floor`` × the median torque row's.
    Ones where ``row_scales`` falls back to uniform weights."""
    sigma = _quiet_sigma(delta_E, force_world, params)
    if sigma is None:
        return np.ones(delta_E.shape[1])
    return np.asarray(sigma / np.sqrt(np.mean(sigma[3:] ** 2)))


def row_unit(delta_E: FloatArray, force_world: FloatArray, params: LocateParams) -> float:
    """[N·m] the RMS of the torque rows' quiet-sample 1σ that ``row_scales`` and
    ``row_scales_all`` divide by (a weighted ``e1`` is measured in it); NaN where they fall
    back to uniform weights."""
    sigma = _quiet_sigma(delta_E, force_world, params)
    return float("nan") if sigma is None else float(np.sqrt(np.mean(sigma[3:] ** 2)))


def _quiet_sigma(delta_E: FloatArray, force_world: FloatArray, params: LocateParams
                 ) -> FloatArray | None:
    magnitude = np.linalg.norm(force_world, axis=1)
    weights = "noise" if params.weights == "covariance" else params.weights
    return quiet_row_sigma(delta_E, magnitude < params.quiet_force_n, weights,
                           params.weight_floor)


class CovarianceWeights(NamedTuple):
    """The rows' full relative precision for ``weights="covariance"`` (``covariance_weights``).

    ``precision (nv, nv)``: ``P = Σ_rel⁻¹`` with ``Σ_rel = Σ / u²``; ``scale (nv,)``: the rows'
    relative 1σ ``√diag Σ_rel`` (rows 3:nv RMS 1, as ``row_scales_all``); ``unit`` [N·m]:
    ``u``, the RMS of the torque rows' 1σ ``√mean(diag Σ[3:])``. A residual's weighted norm
    ``√(ρᵀ P ρ) = u √(ρᵀ Σ⁻¹ ρ)`` is then in N·m (torque-row equivalent), and divided by
    ``unit`` in units of σ.
    """

    precision: FloatArray
    scale: FloatArray
    unit: float


def covariance_weights(delta_E: FloatArray, force_world: FloatArray, params: LocateParams,
                       noise: NoiseModel | None = None) -> CovarianceWeights | None:
    """``CovarianceWeights`` from the noise model's full row covariance (``NoiseModel.
    covariance``, the wrench stage's, from the log's force-free stretches), else estimated
    here the same way from the samples with |F| below ``quiet_force_n`` (no guard band:
    ``locate`` has no time axis). None (uniform weights) where neither exists or the
    covariance is singular (an exact residual)."""
    covariance = None
    if noise is not None and noise.covariance is not None:
        covariance = np.asarray(noise.covariance, dtype=float)
    if covariance is None or covariance.shape != (delta_E.shape[1],) * 2:
        n = len(delta_E)
        white = white_noise(np.arange(n, dtype=float), delta_E,
                            np.linalg.norm(force_world, axis=1), params.quiet_force_n,
                            np.zeros(n, dtype=bool),
                            NoiseParams(weight_floor=params.weight_floor, guard_s=0.0))
        if white is None:
            return None
        covariance = white.covariance
    unit_squared = float(np.mean(np.diag(covariance)[3:]))
    if not unit_squared > 0.0:
        return None
    relative = covariance / unit_squared
    W = whitener_of(relative)
    if W is None:
        return None
    return CovarianceWeights(np.asarray(W.T @ W), np.sqrt(np.diag(relative)),
                             float(np.sqrt(unit_squared)))
