"""Stance feet without a force/torque sensor as unknowns: their columns, the joint fit, the physical limits.

A stance foot c without a sensor adds ``J_cᵀ f_c`` to the residual, ``f_c`` (6) its ground
wrench ``[force [N], moment about the contact frame origin [N·m]]`` in the contact (sole)
frame (``J_c`` the frame's LOCAL Jacobian). The external wrench of each link hypothesis is
fitted jointly with those unknowns, rows noise-weighted (``noise``):

- **numpy** (``foot_basis`` + ``locate.solve_wrenches(..., nuisance=...)``): the foot
  columns, orthonormalized per sample (a batched SVD; feet not in stance give zero
  columns), are projected out of the residual and of every link's columns (Frisch–Waugh);
  one batched solve per chunk for every sample and link. ``fit_hypothesis`` solves the
  joint least squares of one chosen link per sample explicitly (foot wrenches, the gain
  that maps row noise into the force).
- **cvxpy + Clarabel** (``ConstrainedFit``): the same least squares with the physical
  limits of every stance foot: ``fz ≥ 0``, the friction pyramid ``|fx|, |fy| ≤ μ fz``
  (μ: the robot config's ``friction_coefficient``) and the centre of pressure inside the
  sole polygon (``Sole``). One parametrized problem per stance pattern is compiled once and
  re-solved with new data; the wrench stage applies it only where the numpy fit violates
  a limit (``violations``), for the few best hypotheses.

The sole polygon of a contact is the convex hull of the centres of the collision spheres of
its link in the URDF, in the contact frame, at their height (for the G1's
``*_ankle_roll_link``: x −0.05…0.12 m, y ±0.025–0.03 m, z −0.03 m); without spheres the
config's ``sole`` box; without either the foot has no centre-of-pressure limit.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from virtualskin.errors import PipelineError
from virtualskin.models.conventions import BoolArray, FloatArray

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel

BASIS_RTOL = 1e-9
"""Singular values of the weighted foot columns below this share of the largest are dropped."""

CLARABEL_TOLERANCES = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12,
                       "tol_ktratio": 1e-10}
"""Clarabel's stopping tolerances for the foot-wrench fit (tighter than its defaults: the
fit is small and its unconstrained answer must match numpy's)."""

LIMIT_TOLERANCE = 1e-6
"""A limit is violated when it is exceeded by more than this share of the foot's |f_z| + 1 N."""


# =========================================================================== soles
@dataclass(frozen=True)
class Sole:
    """The sole of one contact: ``vertices (k, 2)`` [m] the convex polygon (counter-clockwise)
    in the contact frame's x-y plane, at height ``z`` [m] in that frame."""

    contact: str
    vertices: FloatArray
    z: float

    def halfplanes(self) -> tuple[FloatArray, FloatArray]:
        """``(a (k, 2), b (k,))`` with ``a · p ≤ b`` for every point p inside the polygon."""
        v = self.vertices
        edges = np.roll(v, -1, axis=0) - v
        normal = np.stack([edges[:, 1], -edges[:, 0]], axis=1)  # outward for CCW
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        return normal, np.einsum("ki,ki->k", normal, v)


def _hull(points: FloatArray) -> FloatArray:
    """Convex hull (counter-clockwise) of 2-D points (monotone chain)."""
    pts = sorted({(float(x), float(y)) for x, y in points})
    if len(pts) < 3:
        raise PipelineError(f"a sole needs 3 points not on one line, got {pts}")

    def half(seq: list[tuple[float, float]]) -> list[tuple[float, float]]:
        out: list[tuple[float, float]] = []
        for p in seq:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])) <= 0:
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(pts[::-1])
    return np.array(lower[:-1] + upper[:-1])


def _collision_spheres(urdf_text: str, link: str) -> list[FloatArray]:
    """Centres (in the link frame) [m] of the link's ``<collision>`` spheres."""
    try:
        root = ET.fromstring(urdf_text)
    except ET.ParseError as err:
        raise PipelineError(f"the robot's URDF does not parse: {err}") from err
    centres = []
    for element in root.iter("link"):
        if element.get("name") != link:
            continue
        for collision in element.iter("collision"):
            if collision.find("geometry/sphere") is None:
                continue
            origin = collision.find("origin")
            xyz = origin.get("xyz", "0 0 0") if origin is not None else "0 0 0"
            centres.append(np.array([float(v) for v in xyz.split()]))
    return centres


def sole_of(robot: RobotModel, contact: int) -> Sole | None:
    """The sole polygon of contact ``contact`` (index into ``config.contacts``), or None."""
    config = robot.config.contacts[contact]
    model = robot.model
    frame = model.frames[robot.contact_frame_ids[contact]]
    link = robot.link_of_frame(config.frame).name
    centres = _collision_spheres(robot.urdf_text, link)
    if len(centres) >= 3:
        link_frame = model.frames[robot.frame_id(link)]
        # points in the link frame → the contact frame (both fixed on the same joint)
        T = frame.placement.inverse() * link_frame.placement
        points = np.array([T.act(c) for c in centres])
        if np.ptp(points[:, 2]) > 1e-6:
            raise PipelineError(f"{robot.name}: the collision spheres of {link} are not at one "
                                "height in the contact frame; give the contact a sole box")
        return Sole(config.name, _hull(points[:, 0:2]), float(points[0, 2]))
    if config.sole:
        x0, x1, y0, y1, z = config.sole
        return Sole(config.name, np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]), float(z))
    return None


@dataclass(frozen=True)
class FootLimits:
    """The physical limits of the unknown feet: ``mu`` [1] the friction coefficient,
    ``soles`` one ``Sole`` or None per unknown foot (``unsensed_contacts`` order)."""

    mu: float
    soles: tuple[Sole | None, ...]


def unsensed_contacts(robot: RobotModel) -> tuple[int, ...]:
    """Indices (into ``config.contacts``) of the contacts no F/T sensor carries."""
    sensed = {sensor.contact for sensor in robot.config.ft_sensors}
    return tuple(c for c, contact in enumerate(robot.config.contacts)
                 if contact.name not in sensed)


def foot_limits(robot: RobotModel) -> FootLimits:
    """The limits of the robot's unsensed feet (``friction_coefficient``, soles)."""
    return FootLimits(robot.config.friction_coefficient,
                      tuple(sole_of(robot, c) for c in unsensed_contacts(robot)))


# =========================================================================== columns
def foot_columns(jacobian: FloatArray, stance: BoolArray) -> FloatArray:
    """The unknown feet's columns ``A (N, nv, 6 k)``: ``J_cᵀ`` of each of the k feet, zero
    where the foot is not in stance. ``jacobian (N, k, 6, nv)`` LOCAL contact-frame
    Jacobians, ``stance (N, k)``."""
    n, k, _, nv = jacobian.shape
    masked = jacobian * stance[:, :, None, None]
    return np.ascontiguousarray(np.transpose(masked, (0, 3, 1, 2)).reshape(n, nv, 6 * k))


def foot_basis(columns: FloatArray) -> FloatArray:
    """Orthonormal columns ``Q (n, nv, m)`` spanning ``columns (n, nv, m)`` per sample (a
    batched SVD), zero where a direction is absent (a foot not in stance, a rank loss)."""
    if columns.shape[2] == 0:
        return columns.copy()
    U, S, _ = np.linalg.svd(columns, full_matrices=False)
    keep = S > BASIS_RTOL * np.maximum(S[:, :1], 1e-300)
    return np.asarray(U * keep[:, None, :])


def complement(basis: FloatArray) -> FloatArray:
    """The projectors ``P⊥ = I − Q Qᵀ`` (n, nv, nv) of ``foot_basis`` columns."""
    nv = basis.shape[1]
    return np.asarray(np.eye(nv)[None] - np.einsum("nvm,nwm->nvw", basis, basis))


def project_out(basis: FloatArray, rows: FloatArray) -> FloatArray:
    """``P⊥ r`` (n, nv) for residuals ``rows (n, nv)``."""
    return np.asarray(rows - np.einsum("nvm,nm->nv", basis, np.einsum("nvm,nv->nm", basis, rows)))


class HypothesisFit(NamedTuple):
    """The joint least squares of one link's wrench and the unknown feet, per sample.

    ``wrench (n, 6)``: ``[F, m at the world origin]`` world axes [N, N·m]; ``feet (n, m)``:
    the foot wrenches (``foot_columns`` order, contact frames); ``cost (n,)``: the weighted
    squared residual; ``gain (n, 6 + m, nv)``: the map from the weighted rows to
    ``[wrench, feet]`` (the pseudo-inverse of ``[J_linkᵀ, A]``).
    """

    wrench: FloatArray
    feet: FloatArray
    cost: FloatArray
    gain: FloatArray


def fit_hypothesis(J_link: FloatArray, columns: FloatArray, delta: FloatArray) -> HypothesisFit:
    """``[w, f] = argmin |δ − J_linkᵀ w − A f|²`` per sample, all arrays weighted.

    ``J_link (n, 6, nv)`` the link's spatial Jacobian (columns outside its support zero),
    ``columns (n, nv, m)`` the feet's, ``delta (n, nv)``. Rank-deficient hypotheses (a leg
    link the feet partly explain) take the minimum-norm solution.
    """
    X = np.concatenate([np.swapaxes(J_link, 1, 2), columns], axis=2)  # (n, nv, 6 + m)
    gain = np.linalg.pinv(X, rcond=1e-10)
    theta = np.einsum("npv,nv->np", gain, delta)
    rest = delta - np.einsum("nvp,np->nv", X, theta)
    return HypothesisFit(theta[:, 0:6], theta[:, 6:], np.sum(rest * rest, axis=1), gain)


SEPARABLE_RTOL = 1e-8
"""A hypothesis is separable from the feet when the joint columns' smallest singular value
exceeds this share of the largest."""


def separable(J_link: FloatArray, columns: FloatArray, stance: BoolArray) -> bool:
    """Whether one sample's link wrench (``J_link (6, nv)``) and the stance feet's wrenches
    (``columns (nv, 6 k)``, ``stance (k,)``) are jointly identifiable: a leg link the feet
    partly span is not, and limits on its foot wrenches would only move them into it."""
    keep = [6 * c + j for c, on in enumerate(stance) if on for j in range(6)]
    X = np.concatenate([J_link.T, columns[:, keep]], axis=1)
    values = np.linalg.svd(X, compute_uv=False)
    return bool(values[-1] > SEPARABLE_RTOL * values[0])


# =========================================================================== limits
def limit_rows(limits: FootLimits) -> list[tuple[FloatArray, FloatArray]]:
    """Per unknown foot, the linear limits ``C f ≤ 0`` on its wrench ``f`` (6,) as ``(C, slack)``
    with ``slack`` 0 (``fz ≥ 0``, pyramid, centre of pressure)."""
    out = []
    mu = limits.mu
    for sole in limits.soles:
        rows = [[0, 0, -1, 0, 0, 0],
                [1, 0, -mu, 0, 0, 0], [-1, 0, -mu, 0, 0, 0],
                [0, 1, -mu, 0, 0, 0], [0, -1, -mu, 0, 0, 0]]
        if sole is not None:
            # CoP p = ((z fx − my)/fz, (mx + z fy)/fz); a·p ≤ b  ⇔  a·(z fx − my, mx + z fy) − b fz ≤ 0
            a, b = sole.halfplanes()
            z = sole.z
            for (ax, ay), bk in zip(a, b, strict=True):
                rows.append([ax * z, ay * z, -bk, ay, -ax, 0.0])
        C = np.array(rows, dtype=float)
        out.append((C, np.zeros(len(C))))
    return out


def violations(feet: FloatArray, stance: BoolArray, limits: FootLimits) -> BoolArray:
    """Samples ``(n,)`` whose fitted foot wrenches ``feet (n, 6 k)`` break a limit of a foot in
    stance ``stance (n, k)``."""
    bad = np.zeros(feet.shape[0], dtype=bool)
    for c, (C, _) in enumerate(limit_rows(limits)):
        f = feet[:, 6 * c: 6 * c + 6]
        excess = f @ C.T
        tolerance = LIMIT_TOLERANCE * (np.abs(f[:, 2:3]) + 1.0)
        bad |= stance[:, c] & np.any(excess > tolerance, axis=1)
    return bad


class ConstrainedFit:
    """``argmin |δ − J_linkᵀ w − A f|²`` over ``[w, f]`` with every stance foot's limits, by
    cvxpy + Clarabel; one compiled problem per stance pattern, re-solved with new data.

    ``limits``: the unknown feet's; ``nv``: residual rows; ``constrained=False`` drops the
    limits (the same problem as ``fit_hypothesis``, for checking).
    """

    def __init__(self, limits: FootLimits, nv: int, constrained: bool = True) -> None:
        self.limits = limits
        self.nv = nv
        self.constrained = constrained
        self._problems: dict[tuple[bool, ...], tuple[Any, ...]] = {}

    def _problem(self, pattern: tuple[bool, ...]) -> tuple[Any, ...]:
        import cvxpy as cp

        if pattern in self._problems:
            return self._problems[pattern]
        k = sum(pattern)
        X = cp.Parameter((self.nv, 6 + 6 * k))
        y = cp.Parameter(self.nv)
        theta = cp.Variable(6 + 6 * k)
        constraints = []
        if self.constrained:
            rows = limit_rows(self.limits)
            chosen = [c for c, on in enumerate(pattern) if on]
            for slot, c in enumerate(chosen):
                C, _ = rows[c]
                constraints.append(C @ theta[6 + 6 * slot: 12 + 6 * slot] <= 0)
        problem = cp.Problem(cp.Minimize(cp.sum_squares(X @ theta - y)), constraints)
        self._problems[pattern] = (problem, X, y, theta)
        return self._problems[pattern]

    def solve(self, J_link: FloatArray, columns: FloatArray, delta: FloatArray,
              stance: BoolArray) -> tuple[FloatArray, FloatArray, float]:
        """One sample: ``J_link (6, nv)``, ``columns (nv, 6 k)`` (all k unknown feet),
        ``delta (nv,)``, ``stance (k,)``. Returns ``wrench (6,)``, ``feet (6 k,)`` (zeros for
        feet not in stance) and the weighted squared residual."""
        import cvxpy as cp

        pattern = tuple(bool(s) for s in stance)
        problem, X, y, theta = self._problem(pattern)
        keep = np.concatenate([np.arange(6 * c, 6 * c + 6) for c, on in enumerate(pattern) if on]
                              ).astype(int) if any(pattern) else np.zeros(0, dtype=int)
        X.value = np.concatenate([J_link.T, columns[:, keep]], axis=1)
        y.value = delta
        failure = ""
        for options in (CLARABEL_TOLERANCES, {}):  # tight first, Clarabel's own if that stalls
            try:
                problem.solve(solver=cp.CLARABEL, **options)
            except cp.error.SolverError as err:
                failure = str(err)
                continue
            if theta.value is not None and problem.status in ("optimal", "optimal_inaccurate"):
                break
            failure = str(problem.status)
        else:
            raise PipelineError(f"the constrained foot-wrench fit failed: {failure}")
        feet = np.zeros(columns.shape[1])
        feet[keep] = theta.value[6:]
        rest = delta - X.value @ theta.value
        return np.asarray(theta.value[0:6]), feet, float(rest @ rest)


def contact_jacobians(robot: RobotModel, frame_jacobian: FloatArray, frame_ids: tuple[int, ...],
                      contacts: tuple[int, ...]) -> FloatArray:
    """``(N, k, 6, nv)`` LOCAL Jacobians of the given contacts from a ``FrameTerms``' arrays
    (``frame_jacobian (N, nf, 6, nv)`` over ``frame_ids``)."""
    index = [frame_ids.index(robot.contact_frame_ids[c]) for c in contacts]
    return np.asarray(frame_jacobian[:, index])


def link_jacobian(J_world: FloatArray, support: BoolArray) -> FloatArray:
    """The link's spatial Jacobian ``(n, 6, nv)``: ``J_world`` with the columns outside the
    link's ``support (nv,)`` zeroed."""
    return np.asarray(J_world * support[None, None, :])


__all__ = ["BASIS_RTOL", "ConstrainedFit", "FootLimits", "HypothesisFit", "Sole", "complement",
           "contact_jacobians", "fit_hypothesis", "foot_basis", "foot_columns", "foot_limits",
           "limit_rows", "link_jacobian", "project_out", "separable", "sole_of",
           "unsensed_contacts", "violations"]
