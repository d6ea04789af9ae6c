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

A contact is a point force, not a wrench: each hypothesis adds the first-order cost of
removing the couples along the forces (``c_k = F_k·m_k/|F_k|`` jointly, ``cᵀ (C G⁻¹ Cᵀ)⁻¹ c``
with ``C`` their gradients; the single fit's ``e1`` does the same for one link), and each
contact's point is its wrench's line (``x0 = F × m / |F|²`` from the link's origin) crossed
with its link's surface (``cross_ellipsoids`` or the mesh), whose gap enters as
``(gap/σ_g)²`` (``σ_g`` the link's geometric tolerance, as ``track`` weighs the single gap).

**Separability.** A hypothesis is separable when its whitened combined design has full
rank 6K with a condition number (after scaling each column to unit norm, so the units of
force and moment columns do not matter) below a bound: two wrenches whose columns coincide
on every row but a few (a parent and its child with one joint between them) are not.
"""

from __future__ import annotations

from itertools import combinations
from typing import TYPE_CHECKING, NamedTuple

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


def conditions(system: Design, hypotheses: IntArray) -> FloatArray:
    """``(n, H)`` the condition number of each hypothesis' whitened combined design, its
    columns scaled to unit norm first (so the units of force and moment columns do not
    matter): ``√(λ_max/λ_min)`` of the scaled normal matrix; inf when singular."""
    G, _ = _blocks(system, hypotheses)
    diag = np.diagonal(G, axis1=-2, axis2=-1)
    scale = 1.0 / np.sqrt(np.maximum(diag, 1e-300))
    eig = np.linalg.eigvalsh(G * scale[..., :, None] * scale[..., None, :])
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.asarray(np.sqrt(eig[..., -1] / np.maximum(eig[..., 0], 0.0)))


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
