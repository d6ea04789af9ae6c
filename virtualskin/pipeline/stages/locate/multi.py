"""Several contacts at once: the joint wrench fit of candidate pairs and triples of links, batched.

For one sample the residual is modelled as ``δE ≈ Σ_k J_kᵀ w_k``, one 6-D wrench
``w_k = (F_k, m_k)`` per contact on link ``k`` (``m_k`` about the link's origin), fitted by
(generalized) least squares over all nv rows: the per-link fit of ``solve_wrenches`` for
several links together. Whitened by ``W`` (``WᵀW = P``, the rows' relative precision), the
design of link ``l`` is ``A_l = W J_lᵀ`` (nv × 6). Per sample the Gram ``G = AᵀA``
(6L × 6L) of ALL searched links and ``b = Aᵀ W δE`` are formed once; every hypothesis' normal
equations are blocks of them (``G[c, c]``, ``b[c]`` for its 6K columns ``c``), so every
hypothesis of every sample is one batched ``np.linalg.solve``, no loop over pairs.
``χ²_w = |WδE|² − bᵀx``.

A contact is a point force, not a wrench. The linear fit above is the cheap relaxation
(``fit_hypotheses``): it adds the first-order cost of removing the couples along the forces
(``c_k = F_k·m_k/|F_k|`` jointly, ``cᵀ (C G⁻¹ Cᵀ)⁻¹ c`` with ``C`` their gradients; the single
fit's ``e1`` does the same for one link), an approximate lower bound of the point forces'
χ² that screens the hypotheses. The best of them are then fitted as point forces
(``fit_point_forces``: each contact's force and point, the point's distance to its own
link's ellipsoid weighed by the link's geometric tolerance σ_g, batched Levenberg–Marquardt
on the same Gram blocks, from two starts); each contact's point is its fitted line crossed
with its link's surface (``cross_ellipsoids`` or the mesh), whose gap enters as
``(gap/σ_g)²``, and a line that runs through other links' ellipsoids is charged for it
(``occlusion_chi2``).

**Separability.** A hypothesis is separable when the data Jacobian of its point forces (5
parameters per contact: the force and the point moved across it) has full rank with a
condition number (columns scaled to unit norm) below a bound: two contacts on a parent and
its child with one joint between them, whose torques coincide on every row but that joint's,
are not.
"""

from __future__ import annotations

from itertools import combinations
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from virtualskin.models.conventions import BoolArray, FloatArray, IntArray
from virtualskin.models.geometry.ellipsoid import EllipsoidStack, cross_ellipsoids, matvec3, matvec3_t
from virtualskin.pipeline.stages.locate.surface import cross_mesh

if TYPE_CHECKING:
    from virtualskin.models.geometry import LinkGeometry

RIDGE = 1e-10
"""Relative ridge (of the block's mean diagonal) added to every hypothesis' normal matrix:
an inseparable hypothesis then takes the smallest wrenches in its unidentifiable directions
instead of failing; a separable one is not changed measurably."""


class Design(NamedTuple):
    """The whitened normal equations of all L links for n samples (``design``).

    ``gram (n, 6L, 6L)``: ``AᵀA``, link l's columns ``6l:6l+6`` (force, then moment about the
    link's origin); ``b (n, 6L)``: ``Aᵀ W δE``; ``base (n,)``: ``|W δE|²``.
    """

    gram: FloatArray
    b: FloatArray
    base: FloatArray


def design(J_world: FloatArray, support: BoolArray, delta_E: FloatArray,
           p_world_link: FloatArray, whitener: FloatArray) -> Design:
    """``Design`` of n samples: ``J_world (n, 6, nv)`` Pinocchio's ``data.J`` (point at the
    world origin), ``support (L, nv)``, ``delta_E (n, nv)``, ``p_world_link (n, L, 3)`` [m]
    the links' origins (each wrench's reference point), ``whitener (nv, nv)`` ``W`` with
    ``WᵀW = P`` (a diagonal ``1/scale`` for diagonal weights)."""
    n, _, nv = J_world.shape
    n_links = support.shape[0]
    lin, ang = J_world[:, 0:3], J_world[:, 3:6]  # (n, 3, nv)
    # the force rows at each link's origin p: J_v − S(p) J_ω (the velocity of the point p)
    p = p_world_link
    cross = np.stack([p[..., 1, None] * ang[:, None, 2] - p[..., 2, None] * ang[:, None, 1],
                      p[..., 2, None] * ang[:, None, 0] - p[..., 0, None] * ang[:, None, 2],
                      p[..., 0, None] * ang[:, None, 1] - p[..., 1, None] * ang[:, None, 0]],
                     axis=2)  # S(p) J_ω: (n, L, 3, nv)
    rows = np.concatenate([lin[:, None] - cross, np.broadcast_to(ang[:, None],
                                                                 (n, n_links, 3, nv))], axis=2)
    rows = rows * support[None, :, None, :]  # (n, L, 6, nv), columns outside the support 0
    A = (rows @ whitener.T).reshape(n, 6 * n_links, nv)  # rows of Aᵀ: (W J_lᵀ)ᵀ = J_l Wᵀ
    white = delta_E @ whitener.T  # (n, nv)
    gram = A @ np.swapaxes(A, 1, 2)
    b = np.einsum("ncv,nv->nc", A, white)
    return Design(gram, b, np.sum(white * white, axis=1))


class Fits(NamedTuple):
    """The joint fits of H hypotheses of K links for n samples (``fit_hypotheses``).

    ``force (n, H, K, 3)`` [N] world; ``moment (n, H, K, 3)`` [N·m] about each link's origin;
    ``chi2_wrench (n, H)``: ``|WδE|² − bᵀx`` (weighted units², not yet divided by the noise
    unit); ``couple (n, H)``: the first-order cost of the pure-force constraints (same
    units).
    """

    force: FloatArray
    moment: FloatArray
    chi2_wrench: FloatArray
    couple: FloatArray


def _blocks(system: Design, hypotheses: IntArray) -> tuple[FloatArray, FloatArray]:
    """The normal matrices ``(n, H, 6K, 6K)`` and right-hand sides ``(n, H, 6K)`` of
    ``hypotheses (n, H, K)``: blocks of ``system``."""
    n, n_hyp, k = hypotheses.shape
    cols = (hypotheses[..., None] * 6 + np.arange(6)).reshape(n, n_hyp, 6 * k)
    s = np.arange(n)[:, None, None, None]
    G = system.gram[s, cols[..., :, None], cols[..., None, :]]
    b = np.take_along_axis(system.b[:, None, :], cols, axis=2)
    return G, b


def fit_hypotheses(system: Design, hypotheses: IntArray) -> Fits:
    """Every hypothesis ``hypotheses (n, H, K)`` (link indices, distinct within a row) of
    every sample fitted jointly from the blocks of ``system`` (one batched solve)."""
    n, n_hyp, k = hypotheses.shape
    G, b = _blocks(system, hypotheses)
    diag = np.diagonal(G, axis1=-2, axis2=-1)
    G_reg = G + (RIDGE * diag.mean(axis=-1))[..., None, None] * np.eye(6 * k)
    x = np.linalg.solve(G_reg, b[..., None])[..., 0]
    chi2 = system.base[:, None] - np.sum(b * x, axis=-1)
    w = x.reshape(n, n_hyp, k, 6)
    F, m = w[..., 0:3], w[..., 3:6]
    # the pure-force constraints c_k = F̂_k·m_k, gradients ((m − c F̂)/|F|, F̂) in w_k's slots
    norm = np.linalg.norm(F, axis=-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        unit = F / norm
        c = np.sum(unit * m, axis=-1)  # (n, H, K)
        grad = np.concatenate([(m - c[..., None] * unit) / norm, unit], axis=-1)  # (n,H,K,6)
    C = np.zeros((n, n_hyp, k, 6 * k))
    for j in range(k):
        C[:, :, j, 6 * j: 6 * j + 6] = grad[:, :, j]
    C = np.nan_to_num(C)
    H = np.linalg.solve(G_reg, np.swapaxes(C, -1, -2))  # G⁻¹ Cᵀ (n, H, 6K, K)
    M = C @ H + 1e-300 * np.eye(k)
    c0 = np.nan_to_num(c)
    couple = np.einsum("nhk,nhk->nh", c0, np.linalg.solve(M, c0[..., None])[..., 0])
    return Fits(F, m, chi2, couple)


def candidate_hypotheses(single_chi2: FloatArray, size: int, candidates: int) -> IntArray:
    """``(n, H, size)`` link indices of the hypotheses of ``size`` contacts searched per
    sample, from each sample's single-link χ² ``(n, L)`` (the pruning,
    docs/several-contacts.md "Pair search"): every ``size``-subset of the ``candidates``
    links of lowest χ², and the best link (with, for triples, the next candidate) paired with
    every other link (the greedy extension). Each hypothesis' links are sorted; a repeat of
    another row's set is ``-1`` in every slot."""
    n, n_links = single_chi2.shape
    m = min(candidates, n_links)
    order = np.argsort(np.where(np.isfinite(single_chi2), single_chi2, np.inf), axis=1,
                       kind="stable")
    top = order[:, :m]
    rows = [top[:, list(subset)] for subset in combinations(range(m), size)]
    fixed = top[:, : size - 1]  # the best link(s), extended greedily by every other link
    for j in range(n_links):
        rows.append(np.concatenate([fixed, np.full((n, 1), j)], axis=1))
    hyp = np.sort(np.stack(rows, axis=1), axis=2)  # (n, H, size)
    distinct = np.all(np.diff(hyp, axis=2) != 0, axis=2)
    code = np.zeros(hyp.shape[:2], dtype=np.int64)
    for j in range(size):
        code = code * (n_links + 1) + hyp[..., j]
    code = np.where(distinct, code, -1)
    # a repeated set (the greedy rows overlap the top subsets) is dropped, the first kept
    order_code = np.argsort(code, axis=1, kind="stable")
    sorted_code = np.take_along_axis(code, order_code, axis=1)
    repeat = np.zeros(code.shape, dtype=bool)
    repeat_sorted = np.concatenate([np.zeros((n, 1), dtype=bool),
                                    sorted_code[:, 1:] == sorted_code[:, :-1]], axis=1)
    np.put_along_axis(repeat, order_code, repeat_sorted, axis=1)
    drop = repeat | (code < 0)
    return np.where(drop[..., None], -1, hyp).astype(np.int64)


class Points(NamedTuple):
    """Each contact's point of a set of hypotheses (``contact_points``): ``point_link``,
    ``point_world (n, H, K, 3)`` [m]; ``gap (n, H, K)`` [m] (0 on a hit)."""

    point_link: FloatArray
    point_world: FloatArray
    gap: FloatArray


def contact_points(force: FloatArray, moment: FloatArray, hypotheses: IntArray,
                   R_world_link: FloatArray, p_world_link: FloatArray,
                   geometries: list[LinkGeometry], geometry: str, contact: str,
                   trees: list[object] | None = None) -> Points:
    """Each contact's wrench line ``x0 = F × m / |F|²`` (``m`` about its link's origin)
    crossed with its link's surface: ``geometry`` ``"ellipsoid"`` or ``"mesh"``, ``contact``
    ``"push"`` or ``"pull"`` (as ``locate``). ``force``, ``moment (n, H, K, 3)``,
    ``hypotheses (n, H, K)`` (−1: none), ``R_world_link (n, L, 3, 3)``, ``p_world_link
    (n, L, 3)``; ``trees``: the meshes' vertex trees (``geometry="mesh"``)."""
    n, n_hyp, k = hypotheses.shape
    valid = hypotheses >= 0
    link = np.where(valid, hypotheses, 0)
    s = np.arange(n)[:, None, None]
    R = R_world_link[s, link]  # (n, H, K, 3, 3)
    p = p_world_link[s, link]
    with np.errstate(divide="ignore", invalid="ignore"):
        f2 = np.sum(force * force, axis=-1, keepdims=True)
        x0 = np.cross(force, moment) / f2
        direction = force / np.sqrt(f2)
    P0 = matvec3_t(R, x0).reshape(-1, 3)
    d = matvec3_t(R, direction).reshape(-1, 3)
    flat_link = link.reshape(-1)
    good = valid.reshape(-1) & np.all(np.isfinite(P0), axis=1) & np.all(np.isfinite(d), axis=1)
    q_link = np.full(P0.shape, np.nan)
    gap = np.full(len(P0), np.nan)
    chosen = np.flatnonzero(good)
    if geometry == "ellipsoid":
        full = EllipsoidStack.of([g.ellipsoid for g in geometries])
        stack = EllipsoidStack(full.center[flat_link[chosen]], full.rotation[flat_link[chosen]],
                               full.semi_axes[flat_link[chosen]])
        point, gaps, _ = cross_ellipsoids(stack, P0[None, chosen], d[None, chosen], contact)
        q_link[chosen], gap[chosen] = point[0], gaps[0]
    else:
        for l_index in np.unique(flat_link[chosen]):
            rows = chosen[flat_link[chosen] == l_index]
            tree = trees[l_index] if trees is not None else None
            q_link[rows], gap[rows], _ = cross_mesh(geometries[l_index], P0[rows], d[rows],
                                                    contact, tree)
    on_link = q_link.reshape(n, n_hyp, k, 3)
    return Points(on_link, p + matvec3(R, on_link), gap.reshape(n, n_hyp, k))


LM_ITERATIONS = 25
"""Levenberg–Marquardt iterations of ``fit_point_forces``."""


class PointFits(NamedTuple):
    """The point-force fits of H hypotheses of K links for n samples (``fit_point_forces``).

    ``force (n, H, K, 3)`` [N] world; ``moment (n, H, K, 3)`` [N·m] about each link's origin
    (``offset × force``, a pure force: no couple along it); ``offset (n, H, K, 3)`` [m]
    world-frame point of each force's line relative to its link's origin;
    ``chi2_wrench (n, H)``: the whitened residual ``|WδE − Σ A_k w_k|²`` (weighted units²);
    ``condition (n, H)``: the condition number of the point-force model's column-scaled
    data Jacobian (5 parameters per contact: the force and the line's two offsets across
    it), inf where rank-deficient.
    """

    force: FloatArray
    moment: FloatArray
    offset: FloatArray
    chi2_wrench: FloatArray
    condition: FloatArray


def _skew(v: FloatArray) -> FloatArray:
    """``S(v)`` with ``S(v) x = v × x``: ``(..., 3)`` → ``(..., 3, 3)``."""
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def _radial_distance(offset: FloatArray, center: FloatArray, metric: FloatArray
                     ) -> tuple[FloatArray, FloatArray]:
    """Signed distance [m] of points to ellipsoids along the ray from each centre
    (``|v|(1 − 1/|Mv|)``, ``v`` = point − centre, ``M`` = diag(1/semi-axes)·Rᵀ), and its
    gradient ``(..., 3)``; all ``(..., 3)`` world-frame offsets from the link's origin."""
    v = offset - center
    rho = np.maximum(np.linalg.norm(v, axis=-1), 1e-9)
    y = matvec3(metric, v)
    eta = np.maximum(np.linalg.norm(y, axis=-1), 1e-9)
    d = rho * (1.0 - 1.0 / eta)
    grad = (v / rho[..., None]) * (1.0 - 1.0 / eta)[..., None] + (
        rho / eta**3)[..., None] * matvec3_t(metric, y)
    return d, grad


def fit_point_forces(system: Design, hypotheses: IntArray, R_world_link: FloatArray,
                     ellipsoids: EllipsoidStack, sigma: FloatArray, unit: float,
                     linear: Fits | None = None,
                     iterations: int = LM_ITERATIONS) -> PointFits:
    """Every hypothesis ``hypotheses (n, H, K)`` fitted as K point forces (the couple along
    each force exactly zero), jointly with a geometric prior on each line: minimizes
    ``|WδE − Σ_k A_k (F_k, o_k × F_k)|²/u² + Σ_k (d_k/σ_k)²`` over the forces ``F_k`` and
    points ``o_k`` (offsets from the link's origin, world frame) by batched
    Levenberg–Marquardt on the Gram blocks of ``system``; ``d_k`` is the radial distance of
    ``o_k`` to its link's ellipsoid, ``σ_k = sigma[link]`` [m]. Where the wrenches are not
    identifiable (a parent and its descendant share rows), the data fix what they can and
    the prior places each line on its own link's surface, instead of a minimum-norm
    wrench. ``R_world_link (n, L, 3, 3)``, ``ellipsoids`` the L links' (link frames).

    Started from each line through its ellipsoid's centre and, with ``linear`` (the
    hypotheses' ``fit_hypotheses``), also from the linear wrenches' lines (exact where the
    wrenches are identifiable); the lower objective is kept."""
    n, n_hyp, k = hypotheses.shape
    G, b = _blocks(system, hypotheses)
    s = np.arange(n)[:, None, None]
    R = R_world_link[s, hypotheses]  # (n, H, K, 3, 3)
    center = matvec3(R, ellipsoids.center[hypotheses])
    axes = R @ ellipsoids.rotation[hypotheses]  # world axes of each ellipsoid
    metric = np.swapaxes(axes, -1, -2) / ellipsoids.semi_axes[hypotheses][..., None]
    weight = 1.0 / sigma[hypotheses] ** 2  # (n, H, K)
    base = system.base[:, None]
    eye3 = np.broadcast_to(np.eye(3), (n, n_hyp, k, 3, 3))

    def wrench(force: FloatArray, offset: FloatArray) -> FloatArray:
        return np.concatenate([force, np.cross(offset, force)], axis=-1).reshape(n, n_hyp, 6 * k)

    def objective(force: FloatArray, offset: FloatArray) -> tuple[FloatArray, FloatArray]:
        w = wrench(force, offset)
        Gw = np.einsum("nhij,nhj->nhi", G, w)
        data = base - 2.0 * np.sum(b * w, axis=-1) + np.sum(w * Gw, axis=-1)
        d, _ = _radial_distance(offset, center, metric)
        return data / unit**2 + np.sum(weight * d * d, axis=-1), data

    # start: each line through its ellipsoid's centre, the forces by linear least squares,
    # then each point moved to where its line enters the ellipsoid
    B = np.zeros((n, n_hyp, 6 * k, 3 * k))
    for j in range(k):
        B[:, :, 6 * j: 6 * j + 3, 3 * j: 3 * j + 3] = np.eye(3)
        B[:, :, 6 * j + 3: 6 * j + 6, 3 * j: 3 * j + 3] = _skew(center[:, :, j])
    BtG = np.swapaxes(B, -1, -2) @ G
    N3 = BtG @ B
    N3 = N3 + (1e-10 * np.mean(np.diagonal(N3, axis1=-2, axis2=-1), axis=-1))[..., None, None] * np.eye(3 * k)
    force = np.linalg.solve(N3, np.einsum("nhji,nhj->nhi", B, b)[..., None])[..., 0]
    force = force.reshape(n, n_hyp, k, 3)
    direction = force / np.maximum(np.linalg.norm(force, axis=-1, keepdims=True), 1e-12)
    reach = 1.0 / np.maximum(np.linalg.norm(matvec3(metric, direction), axis=-1), 1e-9)
    offset = center - reach[..., None] * direction
    starts = [(force, offset)]
    if linear is not None:
        lin_force = linear.force
        with np.errstate(divide="ignore", invalid="ignore"):
            unit_f = lin_force / np.linalg.norm(lin_force, axis=-1, keepdims=True)
            x0 = np.cross(lin_force, linear.moment) / np.sum(lin_force**2, axis=-1, keepdims=True)
        x0 = x0 + np.sum((center - x0) * unit_f, axis=-1, keepdims=True) * unit_f
        usable = np.all(np.isfinite(x0), axis=-1, keepdims=True)
        starts.append((np.where(usable, lin_force, force), np.where(usable, x0, offset)))
    fitted = [_levenberg_marquardt(f0, o0, objective, G, b, center, metric, weight, unit,
                                   iterations) for f0, o0 in starts]
    force, offset, f, data = fitted[0]
    for other in fitted[1:]:
        better = other[2] < f
        force = np.where(better[..., None, None], other[0], force)
        offset = np.where(better[..., None, None], other[1], offset)
        data = np.where(better, other[3], data)
        f = np.where(better, other[2], f)
    # the data Jacobian's conditioning on 5 parameters per contact (no slide along F)
    direction = force / np.maximum(np.linalg.norm(force, axis=-1, keepdims=True), 1e-12)
    helper = np.where(np.abs(direction[..., 0:1]) < 0.9, np.array([1.0, 0.0, 0.0]),
                      np.array([0.0, 1.0, 0.0]))
    e1 = np.cross(direction, helper)
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    e2 = np.cross(direction, e1)
    Z = np.zeros((n, n_hyp, 6 * k, 5 * k))
    for j in range(k):
        Z[:, :, 6 * j: 6 * j + 3, 5 * j: 5 * j + 3] = np.eye(3)
        Z[:, :, 6 * j + 3: 6 * j + 6, 5 * j + 3] = e1[:, :, j]
        Z[:, :, 6 * j + 3: 6 * j + 6, 5 * j + 4] = e2[:, :, j]
    T = np.zeros((n, n_hyp, 6 * k, 6 * k))
    for j in range(k):
        T[:, :, 6 * j: 6 * j + 3, 6 * j: 6 * j + 3] = eye3[:, :, j]
        T[:, :, 6 * j + 3: 6 * j + 6, 6 * j: 6 * j + 3] = _skew(offset[:, :, j])
        T[:, :, 6 * j + 3: 6 * j + 6, 6 * j + 3: 6 * j + 6] = -_skew(force[:, :, j])
    TZ = T @ Z
    N5 = np.swapaxes(TZ, -1, -2) @ G @ TZ
    scale = 1.0 / np.sqrt(np.maximum(np.diagonal(N5, axis1=-2, axis2=-1), 1e-300))
    eig = np.linalg.eigvalsh(N5 * scale[..., :, None] * scale[..., None, :])
    with np.errstate(divide="ignore", invalid="ignore"):
        condition = np.sqrt(eig[..., -1] / np.maximum(eig[..., 0], 0.0))
    moment = np.cross(offset, force)
    return PointFits(force, moment, offset, np.maximum(data, 0.0), np.asarray(condition))



def occlusion_chi2(line_point: FloatArray, force: FloatArray, hypotheses: IntArray,
                   R_world_link: FloatArray, p_world_link: FloatArray,
                   ellipsoids: EllipsoidStack, sigma: FloatArray) -> FloatArray:
    """``(n, H, K)`` [χ²] how far each contact's line runs through OTHER links' ellipsoids on
    the side the agent applying the force must come from: ``Σ_l (chord_l/σ_l)²`` over the
    other links, ``chord_l`` [m] the length of the half-line inside link l's ellipsoid, the
    smaller of the two sides (a push comes along the line to where it enters its link, a
    pull leaves where it exits; which one acts is not known). Each line is
    ``line_point + s F̂`` (world, ``(n, H, K, 3)`` [m]); a line that misses its own
    ellipsoid is split at its closest approach. ``sigma (L,)`` [m] the links' geometric
    tolerances; ``R_world_link (n, L, 3, 3)``, ``p_world_link (n, L, 3)``."""
    _n, _n_hyp, _k = hypotheses.shape
    n_links = R_world_link.shape[1]
    with np.errstate(divide="ignore", invalid="ignore"):
        d = force / np.linalg.norm(force, axis=-1, keepdims=True)
    center = p_world_link + matvec3(R_world_link, ellipsoids.center[None])  # (n, L, 3)
    axes = R_world_link @ ellipsoids.rotation[None]  # (n, L, 3, 3)
    metric = np.swapaxes(axes, -1, -2) / ellipsoids.semi_axes[None, :, :, None]
    rel = line_point[:, :, :, None, :] - center[:, None, None]  # (n, H, K, L, 3)
    M = metric[:, None, None]
    x0 = matvec3(M, rel)
    dv = matvec3(M, np.broadcast_to(d[:, :, :, None, :], rel.shape))
    qa = np.sum(dv * dv, axis=-1)
    qb = np.sum(x0 * dv, axis=-1)
    disc = qb * qb - qa * (np.sum(x0 * x0, axis=-1) - 1.0)
    root = np.sqrt(np.maximum(disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-qb - root) / qa, (-qb + root) / qa
    hit = disc > 0.0
    own = hypotheses[..., None] == np.arange(n_links)  # (n, H, K, L)
    # the own link's entry and exit along F̂ (closest approach on a miss)
    closest = -qb / qa
    s_in = np.sum(np.where(own, np.where(hit, t1, closest), 0.0), axis=-1)
    s_out = np.sum(np.where(own, np.where(hit, t2, closest), 0.0), axis=-1)
    before = np.maximum(np.minimum(t2, s_in[..., None]) - t1, 0.0)  # on (−∞, s_in]
    after = np.maximum(t2 - np.maximum(t1, s_out[..., None]), 0.0)  # on [s_out, ∞)
    weight = np.where(own | ~hit, 0.0, 1.0 / sigma**2)
    push = np.sum(weight * before**2, axis=-1)
    pull = np.sum(weight * after**2, axis=-1)
    return np.where(np.all(np.isfinite(line_point), axis=-1), np.minimum(push, pull), np.nan)


def _levenberg_marquardt(force: FloatArray, offset: FloatArray, objective: Any, G: FloatArray,
                         b: FloatArray, center: FloatArray, metric: FloatArray,
                         weight: FloatArray, unit: float, iterations: int
                         ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """``fit_point_forces``' iterations from one start: the forces, offsets, objective and
    data term."""
    n, n_hyp, k, _ = force.shape
    eye3 = np.broadcast_to(np.eye(3), (n, n_hyp, k, 3, 3))

    def wrench(force: FloatArray, offset: FloatArray) -> FloatArray:
        return np.concatenate([force, np.cross(offset, force)], axis=-1).reshape(n, n_hyp, 6 * k)

    f, data = objective(force, offset)
    lam = np.full((n, n_hyp), 1e-3)
    for _ in range(iterations):
        # J_w: ∂w_k/∂(F_k, o_k) = [[I, 0], [S(o_k), −S(F_k)]]
        T = np.zeros((n, n_hyp, 6 * k, 6 * k))
        for j in range(k):
            T[:, :, 6 * j: 6 * j + 3, 6 * j: 6 * j + 3] = eye3[:, :, j]
            T[:, :, 6 * j + 3: 6 * j + 6, 6 * j: 6 * j + 3] = _skew(offset[:, :, j])
            T[:, :, 6 * j + 3: 6 * j + 6, 6 * j + 3: 6 * j + 6] = -_skew(force[:, :, j])
        w = wrench(force, offset)
        Tt = np.swapaxes(T, -1, -2)
        H = Tt @ G @ T / unit**2
        grad = np.einsum("nhji,nhj->nhi", T, np.einsum("nhij,nhj->nhi", G, w) - b) / unit**2
        d, g = _radial_distance(offset, center, metric)
        for j in range(k):
            sl = slice(6 * j + 3, 6 * j + 6)
            H[:, :, sl, sl] += weight[:, :, j, None, None] * g[:, :, j, :, None] * g[:, :, j, None, :]
            grad[:, :, sl] += (weight[:, :, j] * d[:, :, j])[..., None] * g[:, :, j]
        diag = np.diagonal(H, axis1=-2, axis2=-1)
        damped = H + (lam[..., None] * (diag + 1e-12 * np.max(diag, axis=-1, keepdims=True))
                      )[..., None] * np.eye(6 * k)
        step = -np.linalg.solve(damped, grad[..., None])[..., 0].reshape(n, n_hyp, k, 6)
        new_force, new_offset = force + step[..., 0:3], offset + step[..., 3:6]
        new_f, new_data = objective(new_force, new_offset)
        better = new_f < f
        force = np.where(better[..., None, None], new_force, force)
        offset = np.where(better[..., None, None], new_offset, offset)
        f = np.where(better, new_f, f)
        data = np.where(better, new_data, data)
        lam = np.where(better, lam / 3.0, lam * 4.0)
    return force, offset, f, data
