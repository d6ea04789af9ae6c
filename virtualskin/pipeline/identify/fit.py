"""Least-squares fits of ``φ = A π``: OLS, WLS and the LMI (pseudo-inertia ⪰ 0) with sensor biases.

The method registry ``METHODS`` names the solvers: ``ols``; ``wls`` (rows weighted by the
inverse residual variance of their group); ``lmi`` (WLS subject to the 4×4 pseudo-inertia
``J(π) ⪰ 0``, Wensing, Kim & Slotine 2018, optionally inside a bounding box of the link frame;
cvxpy + Clarabel). Constant offsets and nuisance columns (sensor biases) are eliminated first
(Frisch–Waugh–Lovell), so the LMI constrains ``π`` alone; so are per-sample nuisance columns
(unknowns free at each sample, e.g. the internal wrench of a body held by two links), by a
projection of each sample's rows (``sample_basis``, ``project_samples``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from virtualskin.errors import PipelineError
from virtualskin.models.conventions import FloatArray
from virtualskin.models.inertia import pseudo_inertia_basis

IntArray = NDArray[np.int64]


class Method(NamedTuple):
    """A solver of ``fit_payload``: whether rows are reweighted by their residual variance
    (WLS), and whether the final solve keeps the pseudo-inertia ⪰ 0 (LMI)."""

    weighted: bool
    constrained: bool
    description: str


METHODS: dict[str, Method] = {
    "ols": Method(False, False, "least squares"),
    "wls": Method(True, False, "weighted least squares"),
    "lmi": Method(True, True, "weighted least squares with the pseudo-inertia ⪰ 0"),
}
"""The identification methods by name (the CLI's ``--method`` choices)."""


def method_spec(name: str) -> Method:
    """The method called ``name``; raises PipelineError naming the valid ones."""
    try:
        return METHODS[name]
    except KeyError as err:
        raise PipelineError(f"method '{name}' is not known; methods: {', '.join(METHODS)}") from err


class BoundingBox(NamedTuple):
    """An axis-aligned box in the link frame [m] that must contain the payload's mass."""

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]

    @classmethod
    def from_bounds(cls, bounds: Sequence[float]) -> BoundingBox:
        """From ``(x0, x1, y0, y1, z0, z1)`` [m], the lower and upper bound on each link axis."""
        values = [float(x) for x in bounds]
        if len(values) != 6:
            raise PipelineError(f"a bounding box needs six numbers x0,x1,y0,y1,z0,z1 [m], got {len(values)}")
        lower = (values[0], values[2], values[4])
        upper = (values[1], values[3], values[5])
        if any(hi <= lo for lo, hi in zip(lower, upper, strict=True)):
            raise PipelineError("each upper bound must exceed its lower bound")
        return cls(lower, upper)

    def contains(self, point: FloatArray, tol: float = 1e-9) -> bool:
        """Whether ``point`` (3,) [m, link frame] lies in the box, within ``tol`` [m]."""
        p = np.asarray(point, dtype=float)
        return bool(np.all(p >= np.array(self.lower) - tol) and np.all(p <= np.array(self.upper) + tol))

    def slab_matrices(self) -> FloatArray:
        """``Q_i`` ``(3, 4, 4)``: ``tr(J Q_i) = ∫ (r_i² − (x_i − c_i)²) dm ≥ 0`` for mass in the box."""
        lower, upper = np.array(self.lower), np.array(self.upper)
        centre, half = (lower + upper) / 2, (upper - lower) / 2
        out = np.zeros((3, 4, 4))
        for i in range(3):
            out[i, i, i] = -1.0
            out[i, i, 3] = out[i, 3, i] = centre[i]
            out[i, 3, 3] = half[i] ** 2 - centre[i] ** 2
        return out


def _flatten(regressor: FloatArray, force: FloatArray, row_weight: FloatArray | None
             ) -> tuple[FloatArray, FloatArray]:
    A = np.asarray(regressor, dtype=float)
    b = np.asarray(force, dtype=float)
    if row_weight is not None:
        w = np.sqrt(np.asarray(row_weight, dtype=float))
        A = A * w[None, :, None]
        b = b * w[None, :]
    return A.reshape(-1, 10), b.reshape(-1)


def column_scale(A: FloatArray) -> FloatArray:
    """Column norms ``(10,)`` of ``A`` (1 for an all-zero column)."""
    norms = np.linalg.norm(A, axis=0)
    return np.where(norms > 0, norms, 1.0)


def condition_number(A: FloatArray) -> float:
    """Condition number of the column-scaled ``A`` (M, 10): ``σ_max / σ_min``; inf if rank-deficient."""
    scaled = A / column_scale(A)
    s = np.linalg.svd(scaled, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > s[0] * 1e-15 else math.inf


def solve_ols(A: FloatArray, b: FloatArray) -> FloatArray:
    """Least squares ``argmin ‖A π − b‖²`` ``(10,)`` on column-scaled ``A``."""
    scale = column_scale(A)
    x, *_ = np.linalg.lstsq(A / scale, b, rcond=None)
    return np.asarray(x / scale)


def group_weights(residual: FloatArray, groups: IntArray, floor: float = 1e-12,
                  max_ratio_floor: float = 1e-4) -> FloatArray:
    """Per-row weights ``(k,)``: inverse mean squared residual of the row's group.

    ``residual``: (N, k) fit residual of each row over time. Variances are floored at
    ``floor`` and at ``max_ratio_floor`` times the largest group's (weights span ≤ 1e4).
    """
    res = np.asarray(residual, dtype=float)
    variances = {int(g): float(np.mean(res[:, groups == g] ** 2)) for g in np.unique(groups)}
    # Floor: absolute (exact data) and relative (a near-silent group must not take all weight).
    lowest = max(floor, max_ratio_floor * max(variances.values()))
    weights = np.empty(res.shape[1])
    for g, var in variances.items():
        weights[groups == g] = 1.0 / max(var, lowest)
    return weights


def _lmi_solve_reduced(R: FloatArray, y: FloatArray, box: BoundingBox | None) -> FloatArray:
    """``argmin ‖R π − y‖²`` s.t. ``J(π) ⪰ 0`` (and the box), with ``R`` (10, 10)."""
    problem = LmiProblem.build(column_scale(R), box)
    return problem.solve(R, y)


@dataclass
class LmiProblem:
    """The LMI least-squares problem in scaled variables ``x = S π``, built once, solved often.

    ``minimize ‖R̃ x − y‖`` s.t. ``J(S⁻¹ x) ⪰ 0``; with a box, also ``m lo ≤ m c ≤ m hi`` and
    ``tr(J Q_i) ≥ 0`` for the box's three slabs. ``R̃ = R S⁻¹`` and ``y`` are cvxpy
    parameters (DPP), so the bootstrap re-solves without re-compiling.
    """

    scale: FloatArray
    problem: Any
    R_param: Any
    y_param: Any
    x_var: Any

    @classmethod
    def build(cls, scale: FloatArray, box: BoundingBox | None = None) -> LmiProblem:
        import cvxpy as cp

        basis = pseudo_inertia_basis() / np.asarray(scale)[:, None, None]
        x = cp.Variable(10)
        J = cp.Variable((4, 4), PSD=True)
        R_param = cp.Parameter((10, 10))
        y_param = cp.Parameter(10)
        expr = sum(x[k] * basis[k] for k in range(10))
        constraints = [J == expr]
        if box is not None:
            mass = x[0] / scale[0]
            h = [x[1 + i] / scale[1 + i] for i in range(3)]
            for i in range(3):
                constraints += [h[i] >= box.lower[i] * mass, h[i] <= box.upper[i] * mass]
            for Q in box.slab_matrices():
                constraints.append(cp.trace(J @ Q) >= 0)
        # The norm, not its square: same minimizer, and the solver's tolerance then applies
        # to the residual itself (a squared objective near 0 leaves a ~√tol residual).
        objective = cp.Minimize(cp.norm(R_param @ x - y_param, 2))
        return cls(np.asarray(scale, dtype=float), cp.Problem(objective, constraints), R_param, y_param, x)

    def solve(self, R: FloatArray, y: FloatArray) -> FloatArray:
        """Solve for ``π`` ``(10,)`` with ``R`` (10, 10), ``y`` (10,) (the QR-reduced LS)."""
        import cvxpy as cp

        norm = max(float(np.linalg.norm(y)), float(np.linalg.norm(R / self.scale)), 1e-300)
        self.R_param.value = (np.asarray(R) / self.scale) / norm
        self.y_param.value = np.asarray(y) / norm
        try:
            self.problem.solve(solver=cp.CLARABEL)
        except cp.error.SolverError as err:
            raise PipelineError(f"the LMI identification failed in Clarabel: {err}") from err
        if self.problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or self.x_var.value is None:
            raise PipelineError(f"the LMI identification did not converge (status {self.problem.status}); "
                                "if a bounding box was given, is it compatible with the data?")
        return np.asarray(self.x_var.value) / self.scale


def reduce_least_squares(A: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``R`` (10, 10), ``y`` (10,) with ``‖A π − b‖² = ‖R π − y‖² + const`` (thin QR)."""
    Q, R = np.linalg.qr(A, mode="reduced")
    return R, Q.T @ b


def solve_lmi(A: FloatArray, b: FloatArray, box: BoundingBox | None = None) -> FloatArray:
    """``argmin ‖A π − b‖²`` subject to ``J(π) ⪰ 0`` (and the box), cvxpy + Clarabel."""
    R, y = reduce_least_squares(A, b)
    return _lmi_solve_reduced(R, y, box)


class Fit(NamedTuple):
    """A fitted payload.

    ``params``: (10,); ``row_weight``: (k,) WLS weights used (ones for OLS); ``beta``: (n_b,)
    coefficients of the nuisance columns; ``offset``: (k,) constant per-row offsets (zero on
    rows without one); ``A_eff`` (M, 10) and ``b_eff`` (M,): the weighted problem with
    offsets and nuisance projected out, on which ``params`` is the (constrained) LS solution.
    """

    params: FloatArray
    row_weight: FloatArray
    beta: FloatArray
    offset: FloatArray
    A_eff: FloatArray
    b_eff: FloatArray


def orthonormal_basis(N: FloatArray, rtol: float = 1e-10) -> FloatArray:
    """Orthonormal basis ``(M, r)`` of the column space of ``N`` (M, n_b), rank-revealing.

    From the eigen-decomposition of the column-scaled Gram matrix (n_b is small, M large):
    ``U = N S⁻¹ V Λ^{-1/2}`` over the eigenvalues above ``rtol`` times the largest.
    """
    scale = column_scale(N)
    Ns = N / scale
    evals, evecs = np.linalg.eigh(Ns.T @ Ns)
    if evals.size == 0 or evals[-1] <= 0:
        return np.zeros((N.shape[0], 0))
    keep = evals > rtol * evals[-1]
    return np.asarray(Ns @ (evecs[:, keep] / np.sqrt(evals[keep])))


def project_out(A: FloatArray, b: FloatArray, basis: FloatArray | None) -> tuple[FloatArray, FloatArray]:
    """``(I − U Uᵀ) A``, ``(I − U Uᵀ) b``: what the nuisance columns (basis ``U``) cannot explain."""
    if basis is None or basis.shape[1] == 0:
        return A, b
    return A - basis @ (basis.T @ A), b - basis @ (basis.T @ b)


def sample_basis(columns: FloatArray, row_weight: FloatArray | None = None, rtol: float = 1e-10
                 ) -> FloatArray:
    """Per-sample orthonormal bases ``U`` (N, k, s) of the columns (N, k, s), rank-revealing.

    Sample ``i``'s basis spans ``W^½ S_i`` (``W`` = diag(``row_weight``), None: identity);
    columns of a direction with singular value below ``rtol`` times the largest (over all
    samples) are zero, so an all-zero sample projects nothing out.
    """
    S = np.asarray(columns, dtype=float)
    if row_weight is not None:
        S = S * np.sqrt(np.asarray(row_weight, dtype=float))[None, :, None]
    if S.shape[2] == 0:
        return S
    U, sv, _ = np.linalg.svd(S, full_matrices=False)
    top = float(sv.max()) if sv.size else 0.0
    return np.asarray(U * (sv > rtol * max(top, 1e-300))[:, None, :])


def project_samples(x: FloatArray, basis: FloatArray | None) -> FloatArray:
    """Each sample's rows of ``x`` (N, k) or (N, k, m) with its basis ``U_i`` (``sample_basis``)
    projected out: ``(I − U_i U_iᵀ) x_i``, what the per-sample unknowns cannot explain."""
    if basis is None or basis.shape[2] == 0:
        return x
    x = np.asarray(x, dtype=float)
    if x.ndim == 2:
        return x - np.einsum("nks,ns->nk", basis, np.einsum("nks,nk->ns", basis, x))
    return x - np.einsum("nks,nsm->nkm", basis, np.einsum("nks,nkm->nsm", basis, x))


def offset_columns(n: int, offset_rows: NDArray[np.bool_]) -> FloatArray:
    """Columns ``(n, k, n_off)`` of one constant unknown per offset row (1 on that row)."""
    rows = np.flatnonzero(offset_rows)
    out = np.zeros((n, len(offset_rows), len(rows)))
    out[:, rows, np.arange(len(rows))] = 1.0
    return out


def demean_rows(x: FloatArray, offset_rows: NDArray[np.bool_] | None) -> FloatArray:
    """Subtract the time mean on ``offset_rows`` (axis 1) of ``x`` (N, k, ...)."""
    if offset_rows is None or not np.any(offset_rows):
        return x
    out = np.array(x, dtype=float, copy=True)
    out[:, offset_rows] -= out[:, offset_rows].mean(axis=0, keepdims=True)
    return out


def _nuisance_coefficients(N: FloatArray, r: FloatArray, rtol: float = 1e-10) -> FloatArray:
    """Least-squares ``β`` with ``N β ≈ r`` (minimum norm on a rank-deficient ``N``)."""
    scale = column_scale(N)
    Ns = N / scale
    evals, evecs = np.linalg.eigh(Ns.T @ Ns)
    keep = evals > rtol * max(float(evals[-1]), 1e-300)
    x = evecs[:, keep] @ ((evecs[:, keep].T @ (Ns.T @ r)) / evals[keep])
    return np.asarray(x / scale)


def fit_payload(regressor: FloatArray, force: FloatArray, groups: IntArray, method: str = "lmi",
                box: BoundingBox | None = None, wls_iterations: int = 2,
                nuisance: FloatArray | None = None, offset_rows: NDArray[np.bool_] | None = None,
                sample_nuisance: FloatArray | None = None) -> Fit:
    """Fit ``force ≈ regressor @ π + nuisance @ β + c + S_i w_i`` over samples and rows.

    ``regressor``: (N, k, 10); ``force``: (N, k) payload generalized force (``−δE`` on the
    rows used) [N, N·m]; ``groups``: (k,) row groups for the WLS weights; ``nuisance``:
    (N, k, n_b) columns of constant unknowns fitted alongside (sensor biases), or None;
    ``offset_rows``: (k,) bool, rows that carry an unknown constant ``c`` (joint torque
    offsets); ``sample_nuisance``: (N, k, s) columns ``S_i`` of unknowns ``w_i`` free at each
    sample, or None. Per-sample unknowns (by projecting each sample's rows, in the weighted
    metric), offsets (by demeaning; with per-sample unknowns, as columns of ``nuisance``)
    and nuisance (by projection) are eliminated first (Frisch–Waugh–Lovell), so ``lmi``
    constrains ``π`` alone. ``lmi`` uses the WLS weights.
    """
    spec = method_spec(method)
    k = regressor.shape[1]
    n = regressor.shape[0]
    n_given = 0 if nuisance is None else nuisance.shape[2]
    offsets_as_columns = (sample_nuisance is not None and offset_rows is not None
                          and bool(np.any(offset_rows)))
    if offsets_as_columns:
        assert offset_rows is not None
        extra = offset_columns(n, offset_rows)
        nuisance = extra if nuisance is None else np.concatenate([nuisance, extra], axis=2)
        demean_mask: NDArray[np.bool_] | None = None
    else:
        demean_mask = offset_rows
    n_b = 0 if nuisance is None else nuisance.shape[2]
    Yd = demean_rows(regressor, demean_mask)
    fd = demean_rows(force, demean_mask)
    Nd = demean_rows(nuisance, demean_mask) if nuisance is not None else None

    def solve(weight: FloatArray | None, final: bool
              ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        w = np.ones(k) if weight is None else np.sqrt(np.asarray(weight, dtype=float))
        Yw, fw = Yd * w[None, :, None], fd * w[None, :]
        Nw = None if Nd is None else Nd * w[None, :, None]
        if sample_nuisance is not None:
            U = sample_basis(sample_nuisance, weight)
            Yw, fw = project_samples(Yw, U), project_samples(fw, U)
            Nw = None if Nw is None else project_samples(Nw, U)
        A, b = Yw.reshape(-1, 10), fw.reshape(-1)
        beta = np.zeros(0)
        if Nw is None:
            A_eff, b_eff = A, b
        else:
            N = Nw.reshape(-1, n_b)
            A_eff, b_eff = project_out(A, b, orthonormal_basis(N))
        params = solve_lmi(A_eff, b_eff, box) if final and spec.constrained else solve_ols(A_eff, b_eff)
        if Nw is not None:
            beta = _nuisance_coefficients(N, b - A @ params)
        return params, beta, A_eff, b_eff

    def residual_of(params: FloatArray, beta: FloatArray, weight: FloatArray | None = None
                    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The fit's residual (N, k) (per-sample unknowns fitted), offsets (k,), biases."""
        r = force - regressor @ params
        if nuisance is not None:
            r = r - nuisance @ beta
        offset = np.zeros(k)
        if offsets_as_columns:
            assert offset_rows is not None
            offset[offset_rows] = beta[n_given:]
        elif offset_rows is not None and np.any(offset_rows):
            offset[offset_rows] = r[:, offset_rows].mean(axis=0)
            r = r - offset
        if sample_nuisance is not None:
            w = np.ones(k) if weight is None else np.sqrt(np.asarray(weight, dtype=float))
            r = project_samples(r * w, sample_basis(sample_nuisance, weight)) / w
        return r, offset, beta[:n_given]

    ones = np.ones(k)
    if not spec.weighted:
        params, beta, A_eff, b_eff = solve(None, True)
        _, offset, given = residual_of(params, beta)
        return Fit(params, ones, given, offset, A_eff, b_eff)
    params, beta, _, _ = solve(None, False)
    weight = ones
    wls_iterations = max(1, wls_iterations)
    for it in range(wls_iterations):
        residual, _, _ = residual_of(params, beta, weight)
        weight = group_weights(residual, groups)
        weight = weight / weight.max()
        params, beta, A_eff, b_eff = solve(weight, it == wls_iterations - 1)
    _, offset, given = residual_of(params, beta, weight)
    return Fit(params, weight, given, offset, A_eff, b_eff)
