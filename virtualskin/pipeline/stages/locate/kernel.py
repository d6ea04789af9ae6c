"""Compiled closed form of locate (numba): each link's wrench fit, line and ellipsoid crossing, per sample.

The same maths as the numpy reference (``lines.solve_wrenches`` with a precision,
``lines._wrench_tail``, ``ellipsoid.cross_ellipsoids``, ``rank.link_cost``), one sample at a
time with the same operations per link, with no (samples × links) temporaries. Two savings
the reference cannot make in numpy:

- the links' Gram matrices ``G_l = J_S P_SS J_Sᵀ`` are built along the kinematic tree:
  a link's support is its parent link's plus a few joints (``Tree``), so ``G_l`` is the
  parent's plus the terms of the new columns (``G_c = G_p + U_p + U_pᵀ + U_N``), and
  ``b_l = J_S (P δE)_S`` the parent's plus the new columns' — exact algebra, only the order
  of the sums differs (rounding, ~1e-15 relative);
- the six-parameter fit's tail (Cholesky factor, triangular solves, line, spread) and the
  crossings run over all links of a sample at once with the links innermost (they are
  independent: no latency chain); the misses' nearest surface points in one Newton
  iteration over their lanes, each lane with the reference's steps and stopping rule.

The numpy path stays the reference (``locate_samples(..., reference=True)``); the tests check
that the two agree to 1e-9 (tests/pipeline/stages/test_locate_fast.py).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from virtualskin.models.conventions import BoolArray, FloatArray, IntArray

NEWTON_ITERATIONS = 30
"""Newton iterations of the nearest surface point of a miss (``nearest_in_principal_axes``'s)."""


class Tree(NamedTuple):
    """The searched links' supports as a forest of nested sets (``support_tree``).

    ``order (L,)``: link indices, every parent before its children. ``parent (L,)``: the
    searched link whose support is the largest one inside this link's (−1: none, built from
    nothing). ``support_ptr (L + 1,)``, ``support_cols``: each link's support columns (CSR);
    ``new_ptr (L + 1,)``, ``new_cols``: the columns it adds to its parent's."""

    order: IntArray
    parent: IntArray
    support_ptr: IntArray
    support_cols: IntArray
    new_ptr: IntArray
    new_cols: IntArray


def support_tree(support: BoolArray) -> Tree:
    """``Tree`` of ``support (L, nv)``: each link's parent is the link processed before it
    whose support is the largest subset of its own (links in order of support size, then
    index; a link's own support is its parent's plus ``new`` columns)."""
    support = np.asarray(support, dtype=bool)
    n_links = support.shape[0]
    sizes = support.sum(axis=1)
    order = np.lexsort((np.arange(n_links), sizes)).astype(np.int64)
    rows, cols = np.nonzero(support)
    position = np.empty(n_links, dtype=np.int64)
    position[order] = np.arange(n_links)
    # subset[a, b]: link a, processed before b, has a support inside b's (no column of a's
    # outside b's: a count, exact in floats)
    subset = support.astype(float) @ (~support).T.astype(float) == 0.0
    subset &= position[:, None] < position[None, :]
    # the largest such subset, then the first in index order: the greatest (size, −index)
    key = np.where(subset, (sizes * n_links + (n_links - 1 - np.arange(n_links)))[:, None], -1)
    chosen = np.argmax(key, axis=0) if n_links else np.zeros(0, dtype=np.int64)
    parent = np.where(key[chosen, np.arange(n_links)] >= 0, chosen, -1).astype(np.int64)
    inherited = np.where((parent >= 0)[:, None], support[np.maximum(parent, 0)], False)
    new_rows, new_cols = np.nonzero(support & ~inherited)

    def ptr(row_of_each: IntArray) -> IntArray:
        out = np.zeros(n_links + 1, dtype=np.int64)
        out[1:] = np.cumsum(np.bincount(row_of_each, minlength=n_links))
        return out

    return Tree(order, parent, ptr(rows), cols.astype(np.int64), ptr(new_rows),
                new_cols.astype(np.int64))


_jit = numba.njit(cache=True, error_model="numpy", nogil=True)
"""The kernels' compilation: cached on disk (compiled once per install), numpy's float
semantics (a division by zero is inf or NaN, as in the reference)."""


@_jit
def _positive(x: float) -> float:
    """``np.maximum(x, 0.0)``: NaN stays NaN."""
    return x if (x > 0.0 or x != x) else 0.0


@_jit
def _nan_to_num(x: float) -> float:
    """``np.nan_to_num(x, nan=0.0)``."""
    if x != x:
        return 0.0
    if x == np.inf:
        return 1.7976931348623157e308
    if x == -np.inf:
        return -1.7976931348623157e308
    return x


@_jit
def _nearest_lanes(e2_0: FloatArray, e2_1: FloatArray, e2_2: FloatArray, ey_0: FloatArray,
                   ey_1: FloatArray, ey_2: FloatArray, scale: FloatArray, t: FloatArray,
                   moving: FloatArray, count: int) -> None:
    """``ellipsoid.nearest_in_principal_axes``' Newton iteration for ``count`` points at
    once (lanes innermost): ``e2_i (L,)`` the squared semi-axes, ``ey_i (L,)`` semi-axis
    times point, ``scale (L,)`` the largest ``e2_i``; the root ``t`` of each lane into
    ``t (L,)`` (``moving (L,)``: scratch). Each lane runs the reference's own steps and
    stopping rule: it stops after the first step that does not move it (that step
    applied), as the reference's loop breaks; the others go on."""
    for k in range(count):
        t[k] = _positive(np.sqrt(ey_0[k] * ey_0[k] + ey_1[k] * ey_1[k] + ey_2[k] * ey_2[k])
                         - scale[k])
        moving[k] = 1.0
    for _ in range(NEWTON_ITERATIONS):
        still = 0
        for k in range(count):
            t_k = t[k]
            d_0, d_1, d_2 = t_k + e2_0[k], t_k + e2_1[k], t_k + e2_2[k]
            r_0, r_1, r_2 = ey_0[k] / d_0, ey_1[k] / d_1, ey_2[k] / d_2
            r_0 *= r_0
            r_1 *= r_1
            r_2 *= r_2
            f = r_0 + r_1 + r_2 - 1.0
            slope = -2.0 * (r_0 / d_0 + r_1 / d_1 + r_2 / d_2)
            step = _positive(-f / slope)
            active = moving[k] != 0.0
            t[k] = t_k + step if active else t_k
            keeps = active and step > 1e-12 * (t_k + scale[k])
            moving[k] = 1.0 if keeps else 0.0
            still += 1 if keeps else 0
        if still == 0:
            break


@_jit
def _cross_links(P0: FloatArray, d: FloatArray, center: FloatArray, rotation: FloatArray,
                 semi_axes: FloatArray, push: bool, point: FloatArray, gap: FloatArray,
                 hit: BoolArray, work: FloatArray, lanes: IntArray) -> None:
    """``ellipsoid.cross_ellipsoids`` for the lines ``P0 + s d`` (``(3, L)``, link frame,
    unit d) of L links, each against its ellipsoid, given links last (``center (3, L)``,
    ``rotation (3, 3, L)`` = R_link_ellipsoid, ``semi_axes (3, L)``, ``_links_last``): the
    surface points into ``point (L, 3)`` (link frame), the gaps [m] into ``gap (L,)``, the
    hit flags into ``hit (L,)``. The reference's operations per line, the links innermost
    (independent: no latency chain), the misses' nearest surface points in one Newton over
    their lanes. ``work (12, L)``, ``lanes (L,)``: scratch."""
    n_links = P0.shape[1]
    y_0, y_1, y_2 = work[0], work[1], work[2]  # the point in the ellipsoid's axes
    P_0, P_1, P_2, d_0, d_1, d_2 = P0[0], P0[1], P0[2], d[0], d[1], d[2]
    c_0, c_1, c_2 = center[0], center[1], center[2]
    e_0, e_1, e_2 = semi_axes[0], semi_axes[1], semi_axes[2]
    r00, r01, r02 = rotation[0, 0], rotation[0, 1], rotation[0, 2]
    r10, r11, r12 = rotation[1, 0], rotation[1, 1], rotation[1, 2]
    r20, r21, r22 = rotation[2, 0], rotation[2, 1], rotation[2, 2]
    for link in range(n_links):
        rel0 = P_0[link] - c_0[link]
        rel1 = P_1[link] - c_1[link]
        rel2 = P_2[link] - c_2[link]
        # yᵢ = (rotᵀ rel)ᵢ, qᵢ = yᵢ/eᵢ, uᵢ = (rotᵀ d)ᵢ/eᵢ
        y0 = r00[link] * rel0 + r10[link] * rel1 + r20[link] * rel2
        y1 = r01[link] * rel0 + r11[link] * rel1 + r21[link] * rel2
        y2 = r02[link] * rel0 + r12[link] * rel1 + r22[link] * rel2
        q0, q1, q2 = y0 / e_0[link], y1 / e_1[link], y2 / e_2[link]
        u0 = (r00[link] * d_0[link] + r10[link] * d_1[link] + r20[link] * d_2[link]) / e_0[link]
        u1 = (r01[link] * d_0[link] + r11[link] * d_1[link] + r21[link] * d_2[link]) / e_1[link]
        u2 = (r02[link] * d_0[link] + r12[link] * d_1[link] + r22[link] * d_2[link]) / e_2[link]
        a_q = 0.0 + u0 * u0 + u1 * u1 + u2 * u2
        half_b = 0.0 + q0 * u0 + q1 * u1 + q2 * u2
        c_q = 0.0 + q0 * q0 + q1 * q1 + q2 * q2 - 1.0
        disc = half_b * half_b - a_q * c_q
        root = np.sqrt(_positive(disc))
        t_root = -(half_b + math.copysign(root, half_b))
        first = t_root / a_q
        second = c_q / t_root if t_root != 0.0 else first
        is_hit = disc >= 0.0
        entering = np.fmin(first, second) if push else np.fmax(first, second)
        s_line = entering if is_hit else -half_b / a_q  # a miss: the discriminant-zero point
        y_0[link] = y0 + s_line * (u0 * e_0[link])
        y_1[link] = y1 + s_line * (u1 * e_1[link])
        y_2[link] = y2 + s_line * (u2 * e_2[link])
        hit[link] = is_hit
        gap[link] = 0.0
    count = 0
    e2_0, e2_1, e2_2, ey_0, ey_1, ey_2 = work[3], work[4], work[5], work[6], work[7], work[8]
    scale, t, moving = work[9], work[10], work[11]
    for link in range(n_links):  # the misses, gathered into lanes
        if not hit[link]:
            lanes[count] = link
            e2_0[count] = e_0[link] * e_0[link]
            e2_1[count] = e_1[link] * e_1[link]
            e2_2[count] = e_2[link] * e_2[link]
            ey_0[count] = e_0[link] * y_0[link]
            ey_1[count] = e_1[link] * y_1[link]
            ey_2[count] = e_2[link] * y_2[link]
            scale[count] = max(max(e2_0[count], e2_1[count]), e2_2[count])
            count += 1
    _nearest_lanes(e2_0, e2_1, e2_2, ey_0, ey_1, ey_2, scale, t, moving, count)
    for k in range(count):
        link = lanes[k]
        s0 = e2_0[k] * y_0[link] / (t[k] + e2_0[k])
        s1 = e2_1[k] * y_1[link] / (t[k] + e2_1[k])
        s2 = e2_2[k] * y_2[link] / (t[k] + e2_2[k])
        o0, o1, o2 = y_0[link] - s0, y_1[link] - s1, y_2[link] - s2
        gap[link] = np.sqrt(o0 * o0 + o1 * o1 + o2 * o2)
        y_0[link], y_1[link], y_2[link] = s0, s1, s2
    for link in range(n_links):  # back to the link frame
        y0, y1, y2 = y_0[link], y_1[link], y_2[link]
        point[link, 0] = r00[link] * y0 + r01[link] * y1 + r02[link] * y2 + c_0[link]
        point[link, 1] = r10[link] * y0 + r11[link] * y1 + r12[link] * y2 + c_1[link]
        point[link, 2] = r20[link] * y0 + r21[link] * y1 + r22[link] * y2 + c_2[link]


@_jit
def _links_last(center: FloatArray, rotation: FloatArray, semi_axes: FloatArray
                ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """An ellipsoid stack's ``center (L, 3)``, ``rotation (L, 3, 3)``, ``semi_axes (L, 3)``
    as ``_cross_links`` reads them: links last, ``(3, L)``, ``(3, 3, L)``, ``(3, L)``."""
    n_links = center.shape[0]
    centerT = np.empty((3, n_links))
    rotationT = np.empty((3, 3, n_links))
    semi_axesT = np.empty((3, n_links))
    for link in range(n_links):
        for i in range(3):
            centerT[i, link] = center[link, i]
            semi_axesT[i, link] = semi_axes[link, i]
            for j in range(3):
                rotationT[i, j, link] = rotation[link, i, j]
    return centerT, rotationT, semi_axesT


@_jit
def cross_lines(P0: FloatArray, d: FloatArray, center: FloatArray, rotation: FloatArray,
                semi_axes: FloatArray, push: bool, point: FloatArray, gap: FloatArray,
                hit: BoolArray) -> None:
    """``ellipsoid.cross_ellipsoids`` compiled: lines ``P0, d (m, L, 3)`` against the L
    ellipsoids of a stack (``center (L, 3)``, ``rotation (L, 3, 3)``, ``semi_axes (L,
    3)``), into ``point (m, L, 3)``, ``gap (m, L)``, ``hit (m, L)``."""
    n_links = P0.shape[1]
    P0T = np.empty((3, n_links))
    dT = np.empty((3, n_links))
    work = np.empty((12, n_links))
    lanes = np.empty(n_links, dtype=np.int64)
    centerT, rotationT, semi_axesT = _links_last(center, rotation, semi_axes)
    for n in range(P0.shape[0]):
        for link in range(n_links):
            for i in range(3):
                P0T[i, link] = P0[n, link, i]
                dT[i, link] = d[n, link, i]
        _cross_links(P0T, dT, centerT, rotationT, semi_axesT, push, point[n], gap[n], hit[n],
                     work, lanes)


@_jit
def _forward_links(LT: FloatArray, invT: FloatArray, v: FloatArray, z: FloatArray) -> None:
    """``L⁻¹ v`` into ``z`` for the factors of every link at once (``(6, 6, L)``, ``(6, L)``;
    ``lines._forward6``'s operations, the links innermost)."""
    n_links = v.shape[1]
    for i in range(6):
        for link in range(n_links):
            if i == 0:
                z[0, link] = v[0, link] * invT[0, link]
            else:
                z[i, link] = v[i, link] - LT[i, 0, link] * z[0, link]
        for k in range(1, i):
            for link in range(n_links):
                z[i, link] -= LT[i, k, link] * z[k, link]
        if i:
            for link in range(n_links):
                z[i, link] *= invT[i, link]


@_jit
def _forward_many(LT: FloatArray, invT: FloatArray, v: FloatArray, z: FloatArray) -> None:
    """``_forward_links`` for several right-hand sides per link: ``v, z (r, 6, L)`` (the same
    operations for each, the right-hand sides and links innermost)."""
    n_rhs, n_links = v.shape[0], v.shape[2]
    for i in range(6):
        for r in range(n_rhs):
            for link in range(n_links):
                if i == 0:
                    z[r, 0, link] = v[r, 0, link] * invT[0, link]
                else:
                    z[r, i, link] = v[r, i, link] - LT[i, 0, link] * z[r, 0, link]
        for k in range(1, i):
            for r in range(n_rhs):
                for link in range(n_links):
                    z[r, i, link] -= LT[i, k, link] * z[r, k, link]
        if i:
            for r in range(n_rhs):
                for link in range(n_links):
                    z[r, i, link] *= invT[i, link]


@_jit
def locate_wrench_ellipsoid(J: FloatArray, delta: FloatArray, precision: FloatArray,
                            magnitude: FloatArray, R: FloatArray, p: FloatArray,
                            order: IntArray, parent: IntArray, support_ptr: IntArray,
                            support_cols: IntArray, new_ptr: IntArray, new_cols: IntArray,
                            center: FloatArray, rotation: FloatArray, semi_axes: FloatArray,
                            push: bool, cost: FloatArray, e1: FloatArray, gap: FloatArray,
                            hit: BoolArray, point_link: FloatArray, point_world: FloatArray,
                            moment_world: FloatArray, spread: FloatArray) -> None:
    """``locate_samples``' wrench line on ellipsoids for m samples and L links, into the
    outputs (``cost, e1, gap, spread (m, L)``, ``hit (m, L)``, ``point_link, point_world,
    moment_world (m, L, 3)``).

    ``J (m, 6, nv)``, ``delta (m, nv)``: the Jacobians and residuals, weighted as the fit
    takes them (``precision (nv, nv)``: the rows' relative precision, the identity for rows
    already divided by their scales); ``magnitude (m,)`` [N] the wrench stage's |F|;
    ``R (m, L, 3, 3)``, ``p (m, L, 3)`` the link frames; the tree of ``support_tree``; the
    ellipsoid stack; ``push``: the entering crossing (else the leaving one).
    """
    m, _, nv = J.shape
    n_links = len(order)
    weighted = np.empty(nv)
    JT = np.empty((nv, 6))
    h = np.empty(6)
    g = np.empty(6)
    GT = np.zeros((6, 6, n_links))  # entry-major, links innermost
    LT = np.zeros((6, 6, n_links))
    bT = np.empty((6, n_links))
    invT = np.empty((6, n_links))
    zT = np.empty((6, n_links))
    wT = np.empty((6, n_links))
    V = np.empty((4, 6, n_links))  # the couple's row, then the three rows of tr(C⊥)
    Z = np.empty((4, 6, n_links))
    mT = np.empty((3, n_links))
    xT = np.empty((3, n_links))
    leverT = np.empty((3, n_links))
    pivot = np.empty(n_links)
    rhoT = np.empty(n_links)
    coupleT = np.empty(n_links)
    invf2T = np.empty(n_links)
    alongT = np.empty(n_links)
    traceT = np.empty(n_links)
    extraT = np.empty(n_links)
    P0T = np.empty((3, n_links))
    dT = np.empty((3, n_links))
    work = np.empty((12, n_links))
    lanes = np.empty(n_links, dtype=np.int64)
    centerT, rotationT, semi_axesT = _links_last(center, rotation, semi_axes)
    precisionT = np.ascontiguousarray(precision.T)  # precisionT[j, k] = precision[k, j]
    for n in range(m):
        for j in range(nv):  # Jᵀ (nv, 6): a column's six entries contiguous
            for i in range(6):
                JT[j, i] = J[n, i, j]
        for k in range(nv):  # P δE, each row's sum in j order, the rows innermost (they vectorize)
            weighted[k] = 0.0
        for j in range(nv):
            delta_j = delta[n, j]
            for k in range(nv):
                weighted[k] += precisionT[j, k] * delta_j
        base = 0.0
        for k in range(nv):  # δEᵀ P δE
            base += delta[n, k] * weighted[k]
        for position in range(n_links):
            link = order[position]
            parent_link = parent[link]
            # G and b straight into the tail's links-last layout (the upper triangle of G)
            if parent_link >= 0:
                for a in range(6):
                    bT[a, link] = bT[a, parent_link]
                    for c in range(a, 6):
                        GT[a, c, link] = GT[a, c, parent_link]
                parent_start, parent_stop = support_ptr[parent_link], support_ptr[parent_link + 1]
            else:
                for a in range(6):
                    bT[a, link] = 0.0
                    for c in range(a, 6):
                        GT[a, c, link] = 0.0
                parent_start, parent_stop = 0, 0
            new_start, new_stop = new_ptr[link], new_ptr[link + 1]
            # G_c = G_p + Σ_{k new} (J_k h_kᵀ + h_k J_kᵀ + J_k g_kᵀ), h_k = Σ_{j parent} P_kj J_j,
            # g_k = Σ_{j new} P_kj J_j (the upper triangle; the sum is symmetric)
            for t in range(new_start, new_stop):
                k = new_cols[t]
                h0 = h1 = h2 = h3 = h4 = h5 = 0.0  # in registers: six independent sums
                for s in range(parent_start, parent_stop):
                    j = support_cols[s]
                    P_kj = precision[k, j]
                    h0 += P_kj * JT[j, 0]
                    h1 += P_kj * JT[j, 1]
                    h2 += P_kj * JT[j, 2]
                    h3 += P_kj * JT[j, 3]
                    h4 += P_kj * JT[j, 4]
                    h5 += P_kj * JT[j, 5]
                g0 = g1 = g2 = g3 = g4 = g5 = 0.0
                for s in range(new_start, new_stop):
                    j = new_cols[s]
                    P_kj = precision[k, j]
                    g0 += P_kj * JT[j, 0]
                    g1 += P_kj * JT[j, 1]
                    g2 += P_kj * JT[j, 2]
                    g3 += P_kj * JT[j, 3]
                    g4 += P_kj * JT[j, 4]
                    g5 += P_kj * JT[j, 5]
                h[0], h[1], h[2], h[3], h[4], h[5] = h0, h1, h2, h3, h4, h5
                g[0], g[1], g[2] = h0 + g0, h1 + g1, h2 + g2  # h + g
                g[3], g[4], g[5] = h3 + g3, h4 + g4, h5 + g5
                for a in range(6):
                    Ja, ha = JT[k, a], h[a]
                    for c in range(a, 6):
                        GT[a, c, link] += Ja * g[c] + ha * JT[k, c]
                wk = weighted[k]
                for a in range(6):
                    bT[a, link] += JT[k, a] * wk
        # ---- the wrench fit's tail (lines._wrench_tail), over all links at once: the
        # links are independent, so the innermost loops run across them (no latency chain)
        for j in range(6):  # Cholesky (lines._cholesky6)
            for link in range(n_links):
                pivot[link] = GT[j, j, link]
            for k in range(j):
                for link in range(n_links):
                    pivot[link] -= LT[j, k, link] * LT[j, k, link]
            for link in range(n_links):
                root_j = np.sqrt(pivot[link])
                invT[j, link] = 1.0 / root_j
                LT[j, j, link] = root_j
            for i in range(j + 1, 6):
                for link in range(n_links):
                    pivot[link] = GT[j, i, link]
                for k in range(j):
                    for link in range(n_links):
                        pivot[link] -= LT[i, k, link] * LT[j, k, link]
                for link in range(n_links):
                    LT[i, j, link] = pivot[link] * invT[j, link]
        _forward_links(LT, invT, bT, zT)
        for i in range(5, -1, -1):  # L⁻ᵀ z (lines._backward6)
            for link in range(n_links):
                pivot[link] = zT[i, link]
            for k in range(i + 1, 6):
                for link in range(n_links):
                    pivot[link] -= LT[k, i, link] * wT[k, link]
            for link in range(n_links):
                wT[i, link] = pivot[link] * invT[i, link]
        for link in range(n_links):
            rho_squared = base
            for i in range(6):
                rho_squared -= zT[i, link] * zT[i, link]
            rhoT[link] = rho_squared
            F0, F1, F2 = wT[0, link], wT[1, link], wT[2, link]
            m0, m1, m2 = wT[3, link], wT[4, link], wT[5, link]
            norm = np.sqrt(F0 * F0 + F1 * F1 + F2 * F2)
            inv_norm = 1.0 / norm
            f0, f1, f2 = F0 * inv_norm, F1 * inv_norm, F2 * inv_norm
            couple = m0 * f0 + m1 * f1 + m2 * f2
            coupleT[link] = couple
            V[0, 0, link] = (m0 - couple * f0) * inv_norm
            V[0, 1, link] = (m1 - couple * f1) * inv_norm
            V[0, 2, link] = (m2 - couple * f2) * inv_norm
            V[0, 3, link], V[0, 4, link], V[0, 5, link] = f0, f1, f2
            c0, c1, c2 = p[n, link, 0], p[n, link, 1], p[n, link, 2]
            m0, m1, m2 = (m0 - (c1 * F2 - c2 * F1), m1 - (c2 * F0 - c0 * F2),
                          m2 - (c0 * F1 - c1 * F0))
            mT[0, link], mT[1, link], mT[2, link] = m0, m1, m2
            inv_f2 = inv_norm * inv_norm
            invf2T[link] = inv_f2
            xT[0, link] = (F1 * m2 - F2 * m1) * inv_f2
            xT[1, link] = (F2 * m0 - F0 * m2) * inv_f2
            xT[2, link] = (F0 * m1 - F1 * m0) * inv_f2
            for i in range(3):
                leverT[i, link] = 2.0 * xT[i, link] + p[n, link, i]
            alongT[link] = F0 * c0 + F1 * c1 + F2 * c2
            traceT[link] = 0.0
        for link in range(n_links):  # tr(C⊥): the rows across F of |F|² ∂x0/∂(F, m)
            w0, w1, w2 = wT[0, link], wT[1, link], wT[2, link]
            x0, x1, x2 = xT[0, link], xT[1, link], xT[2, link]
            l0, l1, l2 = leverT[0, link], leverT[1, link], leverT[2, link]
            m0, m1, m2 = mT[0, link], mT[1, link], mT[2, link]
            along = alongT[link]
            # row i: w_i x − lever_i w − S(m)_i· (the diagonal: + along), then S(F)_i·
            V[1, 0, link] = (w0 * x0 - l0 * w0) + along
            V[1, 1, link] = (w0 * x1 - l0 * w1) + m2
            V[1, 2, link] = (w0 * x2 - l0 * w2) - m1
            V[1, 3, link], V[1, 4, link], V[1, 5, link] = 0.0, -w2, w1
            V[2, 0, link] = (w1 * x0 - l1 * w0) - m2
            V[2, 1, link] = (w1 * x1 - l1 * w1) + along
            V[2, 2, link] = (w1 * x2 - l1 * w2) + m0
            V[2, 3, link], V[2, 4, link], V[2, 5, link] = w2, 0.0, -w0
            V[3, 0, link] = (w2 * x0 - l2 * w0) + m1
            V[3, 1, link] = (w2 * x1 - l2 * w1) - m0
            V[3, 2, link] = (w2 * x2 - l2 * w2) + along
            V[3, 3, link], V[3, 4, link], V[3, 5, link] = -w1, w0, 0.0
            extraT[link] = 0.0  # the couple's denominator, until the quotient below
        _forward_many(LT, invT, V, Z)
        for a in range(6):
            for link in range(n_links):
                extraT[link] += Z[0, a, link] * Z[0, a, link]
        for link in range(n_links):
            extraT[link] = coupleT[link] * coupleT[link] / extraT[link]
        for r in range(1, 4):
            for a in range(6):
                for link in range(n_links):
                    traceT[link] += Z[r, a, link] * Z[r, a, link]
        for link in range(n_links):  # e1, the spread, the line in the link frame
            F0, F1, F2 = wT[0, link], wT[1, link], wT[2, link]
            inv_f2 = invf2T[link]
            trace = traceT[link] * (inv_f2 * inv_f2)
            e1[n, link] = np.sqrt(_positive(rhoT[link] + _nan_to_num(extraT[link])))
            spread[n, link] = np.sqrt(_positive(trace) / 2.0)
            norm_link = np.sqrt(F0 * F0 + F1 * F1 + F2 * F2)
            d0, d1, d2 = F0 / norm_link, F1 / norm_link, F2 / norm_link
            x0, x1, x2 = xT[0, link], xT[1, link], xT[2, link]
            for i in range(3):  # Rᵀ x0, Rᵀ d
                r0, r1, r2 = R[n, link, 0, i], R[n, link, 1, i], R[n, link, 2, i]
                P0T[i, link] = r0 * x0 + r1 * x1 + r2 * x2
                dT[i, link] = r0 * d0 + r1 * d1 + r2 * d2
        _cross_links(P0T, dT, centerT, rotationT, semi_axesT, push, point_link[n], gap[n],
                     hit[n], work, lanes)
        magnitude_n = magnitude[n]
        for link in range(n_links):  # the point in the world, its moment, the cost
            F0, F1, F2 = wT[0, link], wT[1, link], wT[2, link]
            q0, q1, q2 = point_link[n, link, 0], point_link[n, link, 1], point_link[n, link, 2]
            rel0 = R[n, link, 0, 0] * q0 + R[n, link, 0, 1] * q1 + R[n, link, 0, 2] * q2
            rel1 = R[n, link, 1, 0] * q0 + R[n, link, 1, 1] * q1 + R[n, link, 1, 2] * q2
            rel2 = R[n, link, 2, 0] * q0 + R[n, link, 2, 1] * q1 + R[n, link, 2, 2] * q2
            point_world[n, link, 0] = p[n, link, 0] + rel0
            point_world[n, link, 1] = p[n, link, 1] + rel1
            point_world[n, link, 2] = p[n, link, 2] + rel2
            moment_world[n, link, 0] = mT[0, link] + (F1 * rel2 - F2 * rel1)
            moment_world[n, link, 1] = mT[1, link] + (F2 * rel0 - F0 * rel2)
            moment_world[n, link, 2] = mT[2, link] + (F0 * rel1 - F1 * rel0)
            lever_error = e1[n, link] / magnitude_n
            gap_line = gap[n, link]
            cost[n, link] = np.sqrt(lever_error * lever_error + gap_line * gap_line)


@_jit
def rank_rows(cost: FloatArray, best: IntArray, runner: IntArray, margin: FloatArray) -> None:
    """``rank.rank_links``' ranking compiled: per row of ``cost (N, L)`` [m], the first and
    second link in the stable order of the costs (non-finite as +inf) into ``best``,
    ``runner (N,)`` (−1 for both when no cost is finite; ``runner`` −1 when L = 1) and their
    difference into ``margin (N,)`` [m] (NaN when not finite)."""
    n, n_links = cost.shape
    for row in range(n):
        first, second = -1, -1
        first_cost, second_cost = np.inf, np.inf
        for link in range(n_links):
            value = cost[row, link]
            if not np.isfinite(value):
                value = np.inf
            if first < 0 or value < first_cost:  # strictly lower: ties keep the first index
                second, second_cost = first, first_cost
                first, first_cost = link, value
            elif second < 0 or value < second_cost:
                second, second_cost = link, value
        gap = second_cost - first_cost if second >= 0 else np.nan
        if not np.isfinite(first_cost):
            first, second = -1, -1
        best[row], runner[row] = first, second
        margin[row] = gap if np.isfinite(gap) and first >= 0 else np.nan
