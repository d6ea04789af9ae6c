"""Observability of contacts: which searched links the residual can tell apart, for a sensor suite and stance.

The residual of the estimator is a generalized force ``r (nv)``. A contact on link ``k``
produces ``r = J_kᵀ w`` (``w`` its wrench); every stance foot without a force/torque sensor
adds an unknown ``J_footᵀ f_foot`` (6 columns each, ``U``). A hypothesis ``h`` *explains* a
contact on ``k`` when some wrench of ``h`` plus some foot wrenches produce the same residual:
the data cannot tell them apart. This module decides it from the model, with no data:

- **pushes**: ``PUSH_N`` [N] forces on ``k``'s ellipsoid (``SAMPLES_PER_LINK`` points, a
  Fibonacci lattice mapped to the surface, each pushing inward along the surface normal),
  each a residual column ``g = J_P(x)ᵀ f``;
- **6-D wrench model** (``residual_wrench``): the residual of projecting ``g`` on
  ``span(J_hᵀ, U)`` (h's 6 wrench columns and the foot unknowns), ``h = ""`` being "no
  contact" (``U`` alone). Exact confusions leave ~1e-13 N·m, distinct hypotheses at least
  0.026 N·m for their worst-explained push on the G1; ``WRENCH_TOL_NM`` lies between
  (docs/without-ft.md, "Observability");
- **point-force model** (``residual_point``): ``h`` restricted to a single force at one of
  its own surface points (3 columns + ``U``, the best of its sampled points): what the
  locate stage's point-force cost can still separate;
- **over poses**: the residual of each push is the largest over the poses (a push is
  explained only if it is explained at every pose), so a coincidence of one pose does not
  confuse two links. ``observability_poses`` gives the standing pose and seeded random
  perturbations of it.

``h`` explains ``k`` when the worst of ``k``'s pushes is explained (below ``WRENCH_TOL_NM``):
every contact on ``k`` then has an exact twin on ``h``. A link is *observable* when no other
link and no "no contact" explains it. The relation is not symmetric (the pelvis explains
every leg contact in double support; no leg link explains every pelvis contact):
``confusable`` returns its symmetric closure, what an estimator must not tell apart.

``condition`` of a link is the per-sample standard deviation of its fitted force,
``√tr(C_FF)`` of ``(AᵀA)⁻¹`` with ``A = [U, J_kᵀ]``, per unit of residual-row noise
[N per N·m] (every nv row with the same σ; ``inf`` where the force is not determined).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from virtualskin.data.sim.controller import stance_configuration
from virtualskin.errors import PipelineError
from virtualskin.models.conventions import BoolArray, FloatArray
from virtualskin.models.kinematics import link_poses, link_support
from virtualskin.pipeline import dynamics

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel

PUSH_N = 20.0
"""[N] Magnitude of the sampled pushes (the issue's 20 N push)."""

SAMPLES_PER_LINK = 24
"""Surface points sampled on each link's ellipsoid (one inward push each)."""

WRENCH_TOL_NM = 1e-6
"""[N·m] A ``PUSH_N`` push is *explained* when a hypothesis leaves a residual (norm over the
nv rows) below this: the rank test with exact data. Exact confusions leave ~1e-13 N·m; the
smallest separation of two distinct hypotheses measured on the G1 is 0.026 N·m, four orders
above (docs/without-ft.md, "Observability")."""

N_POSES = 4
"""Poses of ``observability_poses``: the standing pose and ``N_POSES − 1`` perturbations."""

POSE_SPREAD_RAD = 0.1
"""[rad] 1σ of the Gaussian perturbation of every joint of the standing pose (clipped to
the joint limits)."""

POSE_SEED = 0
"""Seed of the perturbations (``numpy.random.default_rng``): the poses are deterministic."""

STANCE_ALIASES = {"both": None, "all": None, "none": ()}
"""Stance words besides contact names: ``both``/``all`` every contact, ``none`` no contact."""

NO_CONTACT = ""
"""The hypothesis "no contact" in the confusion sets."""

TABLE_LINKS = {"torso": "torso_link", "pelvis": "pelvis",
               "shoulder pitch": "left_shoulder_pitch_link", "elbow": "left_elbow_link"}
"""The rows of the issue's conditioning table: label -> link."""


# --------------------------------------------------------------------------- stance, poses
def stance_contacts(robot: RobotModel, stance: str | Sequence[str]) -> tuple[str, ...]:
    """The contacts in stance, in config order, from ``stance``.

    ``stance``: ``"both"``/``"all"`` (every contact), ``"none"`` or ``""`` (no contact), a
    side word (``"left"``: the one contact whose name starts with ``left``), a contact name,
    the events table's ``"+"``-joined names (``"left_foot+right_foot"``), or a sequence of
    contact names. Raises ``PipelineError`` naming the valid choices.
    """
    names = [c.name for c in robot.config.contacts]
    if isinstance(stance, str):
        word = stance.strip()
        if word in STANCE_ALIASES:
            alias = STANCE_ALIASES[word]
            return tuple(names) if alias is None else tuple(alias)
        parts = [p for p in word.split("+") if p] if word else []
    else:
        parts = list(stance)
    chosen: set[str] = set()
    for part in parts:
        if part in names:
            chosen.add(part)
            continue
        sided = [n for n in names if n.startswith(part)]
        if len(sided) != 1:
            sides = sorted({n.split("_")[0] for n in names})
            raise PipelineError(
                f"stance '{part}' is not one of {robot.name}'s: "
                + ", ".join([*STANCE_ALIASES, *sides, *names]))
        chosen.add(sided[0])
    return tuple(n for n in names if n in chosen)


def unknown_contacts(robot: RobotModel, stance: Sequence[str]) -> tuple[str, ...]:
    """The stance contacts whose wrench no F/T sensor measures: the 6-D unknowns."""
    sensed = {sensor.contact for sensor in robot.config.ft_sensors}
    return tuple(name for name in stance if name not in sensed)


def observability_poses(robot: RobotModel, n_poses: int = N_POSES, *,
                        spread_rad: float = POSE_SPREAD_RAD, seed: int = POSE_SEED
                        ) -> FloatArray:
    """``(n_poses, nq)``: the simulator's standing pose (``stance_configuration``) and
    ``n_poses − 1`` copies with every joint perturbed by N(0, ``spread_rad``²) [rad],
    clipped to the joint limits; seeded, hence the same poses on every call."""
    if n_poses < 1:
        raise PipelineError(f"n_poses must be ≥ 1, got {n_poses}")
    standing = stance_configuration(robot)
    lower, upper = robot.joint_limits()
    rng = np.random.default_rng(seed)
    poses = np.repeat(standing[None], n_poses, axis=0)
    if n_poses > 1:
        joints = standing[7:] + rng.normal(0.0, spread_rad, (n_poses - 1, robot.nv - 6))
        poses[1:, 7:] = np.clip(joints, lower, upper)
    return poses


# --------------------------------------------------------------------------- columns
def _surface_samples(robot: RobotModel, links: Sequence[str], count: int
                     ) -> tuple[FloatArray, FloatArray]:
    """Points ``(L, S, 3)`` [m] on each link's ellipsoid and inward unit normals ``(L, S, 3)``,
    link frame: a Fibonacci lattice on the unit sphere mapped to the ellipsoid."""
    k = np.arange(count) + 0.5
    polar = np.arccos(1.0 - 2.0 * k / count)
    azimuth = np.pi * (1.0 + 5.0**0.5) * k
    unit = np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar),
                     np.cos(polar)], axis=1)
    points = np.empty((len(links), count, 3))
    inward = np.empty((len(links), count, 3))
    for i, name in enumerate(links):
        ellipsoid = robot.geometry[name].ellipsoid
        axes = np.asarray(ellipsoid.semi_axes)
        rotation = np.asarray(ellipsoid.rotation)
        points[i] = (unit * axes) @ rotation.T + np.asarray(ellipsoid.center)
        normal = (unit / axes) @ rotation.T
        inward[i] = -normal / np.linalg.norm(normal, axis=1, keepdims=True)
    return points, inward


@dataclass(frozen=True)
class Columns:
    """The residual columns of one pose.

    ``links`` (L,); ``wrench (L, nv, 6)``: ``J_kᵀ`` of each link's wrench at the world
    origin (force [N], moment [N·m]), world frame; ``unknown (nv, nu)``: the foot unknowns'
    ``J_footᵀ`` (contact frames, LOCAL); ``points_world (L, S, 3)`` [m] and ``push (L, S, nv)``
    the sampled pushes' residuals ``J_P(x)ᵀ f`` [N, N·m].
    """

    links: tuple[str, ...]
    wrench: FloatArray
    unknown: FloatArray
    points_world: FloatArray
    push: FloatArray


def pose_columns(robot: RobotModel, q: FloatArray, links: Sequence[str],
                 unknown: Sequence[str], samples: int = SAMPLES_PER_LINK,
                 push_n: float = PUSH_N) -> list[Columns]:
    """``Columns`` of every pose ``q (n, nq)``: link wrench columns from the spatial joint
    Jacobian (``StateTerms.world_jacobian``, columns off each link's support zeroed, as in
    ``locate``), foot unknowns from the contact frames' Jacobians (``StateTerms.frames``)."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    if q.shape[1] != robot.nq:
        raise PipelineError(f"q must have shape (n, {robot.nq}), got {q.shape}")
    links = tuple(links)
    terms = dynamics.state_terms(robot, q, np.zeros((len(q), robot.nv)))
    J_world = terms.world_jacobian()  # (n, 6, nv)
    contact_frames = {c.name: robot.frame_id(c.frame) for c in robot.config.contacts}
    if unknown:
        frames = terms.frames()
        foot = frames.jacobian[:, frames.index(tuple(contact_frames[c] for c in unknown))]
    support = link_support(robot, links).astype(float)  # (L, nv)
    R, p = link_poses(robot, q, links)  # (n, L, 3, 3), (n, L, 3)
    points_link, inward_link = _surface_samples(robot, links, samples)
    out = []
    for i in range(len(q)):
        # (L, 6, nv): each link's Jacobian rows, its support only
        J_links = J_world[i][None] * support[:, None, :]
        points = np.einsum("lij,lsj->lsi", R[i], points_link) + p[i][:, None, :]
        force = push_n * np.einsum("lij,lsj->lsi", R[i], inward_link)
        wrench = np.concatenate([force, np.cross(points, force)], axis=-1)  # (L, S, 6) at origin
        push = np.einsum("lrv,lsr->lsv", J_links, wrench)
        U = (np.concatenate(list(foot[i]), axis=0).T if unknown
             else np.zeros((robot.nv, 0)))
        out.append(Columns(links, np.swapaxes(J_links, 1, 2), U, points, push))
    return out


def _basis(A: FloatArray, rtol: float = 1e-10) -> FloatArray:
    """Orthonormal basis ``(m, r)`` of the column space of ``A (m, n)`` (SVD, relative rank
    tolerance on the singular values)."""
    if A.shape[1] == 0:
        return np.zeros((A.shape[0], 0))
    u, s, _ = np.linalg.svd(A, full_matrices=False)
    rank = int(np.sum(s > rtol * max(float(s[0]), 1e-300)))
    return u[:, :rank]


def _residual_norms(basis: FloatArray, columns: FloatArray) -> FloatArray:
    """``|(I − Q Qᵀ) g|`` of every column ``g`` of ``columns (m, c)``; ``basis`` Q ``(m, r)``."""
    projected = columns - basis @ (basis.T @ columns)
    return np.asarray(np.linalg.norm(projected, axis=0))


def wrench_residuals(columns: Columns) -> FloatArray:
    """``(L + 1, L, S)`` [N, N·m]: residual of each push on link k (axis 1, sample axis 2)
    explained by hypothesis h (axis 0: the links, then "no contact") with h's 6-D wrench and
    the foot unknowns."""
    n_links, n_samples, nv = columns.push.shape
    pushes = columns.push.reshape(-1, nv).T  # (nv, L·S)
    out = np.empty((n_links + 1, n_links, n_samples))
    for h in range(n_links):
        basis = _basis(np.concatenate([columns.wrench[h], columns.unknown], axis=1))
        out[h] = _residual_norms(basis, pushes).reshape(n_links, n_samples)
    out[n_links] = _residual_norms(_basis(columns.unknown), pushes).reshape(n_links, n_samples)
    return out


def point_residuals(columns: Columns) -> FloatArray:
    """``(L, L, S)`` [N, N·m]: residual of each push on link k explained by a single force at
    the best of h's sampled surface points (3 columns) and the foot unknowns."""
    n_links, n_samples, nv = columns.push.shape
    basis_u = _basis(columns.unknown)
    pushes = columns.push.reshape(-1, nv).T
    free = pushes - basis_u @ (basis_u.T @ pushes)  # the feet's part removed
    free_sq = np.sum(free * free, axis=0)
    out = np.empty((n_links, n_links, n_samples))
    for h in range(n_links):
        # point-force columns J_P(x)ᵀ e_i at each sampled point x of h: (S, nv, 3)
        J = columns.wrench[h]  # (nv, 6)
        x = columns.points_world[h]  # (S, 3)
        skew_x = np.zeros((n_samples, 3, 3))
        skew_x[:, 0, 1], skew_x[:, 0, 2] = -x[:, 2], x[:, 1]
        skew_x[:, 1, 0], skew_x[:, 1, 2] = x[:, 2], -x[:, 0]
        skew_x[:, 2, 0], skew_x[:, 2, 1] = -x[:, 1], x[:, 0]
        B = J[None, :, 0:3] + J[None, :, 3:6] @ skew_x  # (S, nv, 3): J_vᵀ + J_ωᵀ S(x)
        B = B - basis_u[None] @ (basis_u.T[None] @ B)
        Q, _ = np.linalg.qr(B)  # (S, nv, 3); h's columns are independent of U's here or not
        energy = np.einsum("svr,vc->src", Q, free)  # (S, 3, L·S)
        rest = free_sq[None] - np.sum(energy * energy, axis=1)  # (S_h, L·S)
        out[h] = np.sqrt(np.maximum(rest.min(axis=0), 0.0)).reshape(n_links, n_samples)
    return out


def force_condition(columns: Columns) -> FloatArray:
    """``(L,)`` [N per N·m]: ``√tr(C_FF)`` of the link's wrench fit with the foot unknowns
    (``(AᵀA)⁻¹`` of ``A = [U, J_kᵀ]``, unit row noise); ``inf`` where ``A`` is rank deficient."""
    n_links = len(columns.links)
    out = np.empty(n_links)
    nu = columns.unknown.shape[1]
    for k in range(n_links):
        A = np.concatenate([columns.unknown, columns.wrench[k]], axis=1)
        s = np.linalg.svd(A, compute_uv=False)
        if s[-1] <= 1e-9 * s[0]:
            out[k] = np.inf
            continue
        covariance = np.linalg.inv(A.T @ A)
        out[k] = float(np.sqrt(np.trace(covariance[nu:nu + 3, nu:nu + 3])))
    return out


# --------------------------------------------------------------------------- the analysis
@dataclass(frozen=True)
class Observability:
    """Which searched links of ``robot`` explain which, for one stance and set of poses.

    ``stance``: the contacts in stance; ``unknown``: those without F/T (6-D unknowns).
    ``links`` (L,); hypotheses are ``links`` then "no contact" (``NO_CONTACT``).
    ``residual_wrench (L + 1, L)`` [N·m]: the worst residual, over k's sampled pushes and the
    poses, of a ``PUSH_N`` push on k (axis 1) explained by h's 6-D wrench (axis 0) and the
    foot unknowns; ``residual_point (L, L)``: the same with h a point force on its surface;
    ``separation_point (L,)`` [N·m]: for each k the smallest ``residual_point`` over the
    other links, the point-force cost's margin against the best impostor.
    ``condition (L,)`` [N per N·m]: the force's conditioning (module docstring), the largest
    over the poses. ``tol_nm``: the threshold of "explains".
    """

    robot: str
    stance: tuple[str, ...]
    unknown: tuple[str, ...]
    links: tuple[str, ...]
    residual_wrench: FloatArray
    residual_point: FloatArray
    condition: FloatArray
    n_poses: int
    tol_nm: float = WRENCH_TOL_NM

    @property
    def hypotheses(self) -> tuple[str, ...]:
        return (*self.links, NO_CONTACT)

    @property
    def explains(self) -> BoolArray:
        """``(L + 1, L)``: hypothesis h explains every contact on link k (the diagonal True)."""
        return np.asarray(self.residual_wrench <= self.tol_nm)

    @property
    def explains_point(self) -> BoolArray:
        """``(L, L)``: a point force on h's surface explains every contact on k (the point-force
        model's verdict, same threshold; the diagonal True, False where not computed)."""
        return np.asarray(np.nan_to_num(self.residual_point, nan=np.inf) <= self.tol_nm)

    @property
    def margin(self) -> FloatArray:
        """``(L,)`` [N·m]: for each link k the smallest ``residual_wrench`` over the other
        hypotheses (0 where one explains it): how far the closest impostor stays."""
        n = len(self.links)
        off = self.residual_wrench.copy()
        off[np.arange(n), np.arange(n)] = np.inf
        return np.asarray(off.min(axis=0))

    @property
    def separation_point(self) -> FloatArray:
        """``(L,)`` [N·m]: for each link k the smallest ``residual_point`` over the other
        links: the margin of the point-force model against the closest impostor."""
        off = self.residual_point + np.diag(np.full(len(self.links), np.inf))
        return np.asarray(off.min(axis=0))

    def explained_by(self, link: str) -> tuple[str, ...]:
        """The other hypotheses that explain every contact on ``link`` (``""``: no contact)."""
        k = self.links.index(link)
        return tuple(h for i, h in enumerate(self.hypotheses)
                     if i != k and self.explains[i, k])

    def explained(self, link: str) -> tuple[str, ...]:
        """The other links whose every contact ``link`` explains."""
        h = self.links.index(link)
        return tuple(k for j, k in enumerate(self.links) if j != h and self.explains[h, j])

    def observable(self) -> dict[str, bool]:
        """Per link: no other link and no "no contact" explains its contacts."""
        return {link: not self.explained_by(link) for link in self.links}

    def confusable(self) -> dict[str, tuple[str, ...]]:
        """Per link, the hypotheses the data cannot tell from it (in ``hypotheses`` order):
        those that explain it, and the links it explains (the symmetric closure)."""
        out = {}
        for link in self.links:
            either = set(self.explained_by(link)) | set(self.explained(link))
            out[link] = tuple(h for h in self.hypotheses if h in either)
        return out

    def reason(self, link: str) -> str:
        """One sentence: why ``link`` is or is not observable."""
        by = self.explained_by(link)
        k = self.links.index(link)
        if by:
            named = ", ".join("no contact" if h == NO_CONTACT else h for h in by)
            return (f"every contact is explained exactly by {named} with the unknown "
                    f"{'+'.join(self.unknown) or 'foot'} wrench(es)")
        worst_other = np.delete(self.residual_wrench[:, k], k)
        best = int(np.argmin(worst_other))
        rival = np.delete(np.array(self.hypotheses, dtype=object), k)[best]
        text = (f"unique: the closest hypothesis, {rival or 'no contact'}, leaves up to "
                f"{worst_other[best]:.2g} N·m of a {PUSH_N:g} N push unexplained")
        covers = self.explained(link)
        if covers:
            text += f"; it explains every contact on {', '.join(covers)}"
        return text

    def links_report(self) -> dict[str, dict[str, Any]]:
        """``{link: {"observable", "condition", "confused_with", "reason"}}``, JSON-ready
        (``condition`` None where the force is not determined)."""
        observable = self.observable()
        confusable = self.confusable()
        return {link: {"observable": observable[link],
                       "condition": (float(self.condition[k]) if np.isfinite(self.condition[k])
                                     else None),
                       "confused_with": list(confusable[link]),
                       "margin_nm": float(self.margin[k]),
                       "point_confused_with": [h for j, h in enumerate(self.links)
                                               if j != k and self.explains_point[j, k]],
                       "separation_point_nm": _finite(self.separation_point[k]),
                       "reason": self.reason(link)}
                for k, link in enumerate(self.links)}


def _finite(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def analyse(robot: RobotModel, stance: str | Sequence[str] = "both",
            q: FloatArray | None = None, *, links: Sequence[str] | None = None,
            samples: int = SAMPLES_PER_LINK, point: bool = True,
            tol_nm: float = WRENCH_TOL_NM) -> Observability:
    """The ``Observability`` of ``robot``'s searched links (or ``links``) in ``stance``
    (``stance_contacts``) over poses ``q (n, nq)`` (default ``observability_poses``).
    ``point=False`` skips the point-force model (``residual_point`` NaN): faster."""
    contacts = stance_contacts(robot, stance)
    unknown = unknown_contacts(robot, contacts)
    chosen = tuple(robot.search_links if links is None else links)
    for name in chosen:
        if name not in robot.search_links:
            raise PipelineError(f"link '{name}' is not searched in {robot.name}; searched: "
                                + ", ".join(robot.search_links))
    poses = observability_poses(robot) if q is None else np.atleast_2d(np.asarray(q, float))
    n_links = len(chosen)
    wrench = np.zeros((n_links + 1, n_links))
    point_r = np.full((n_links, n_links), np.nan) if not point else np.zeros((n_links, n_links))
    condition = np.zeros(n_links)
    for columns in pose_columns(robot, poses, chosen, unknown, samples):
        wrench = np.maximum(wrench, wrench_residuals(columns).max(axis=2))
        if point:
            point_r = np.maximum(point_r, point_residuals(columns).max(axis=2))
        condition = np.maximum(condition, force_condition(columns))
    return Observability(robot.name, contacts, unknown, chosen, wrench, point_r, condition,
                         len(poses), tol_nm)


def confusable(robot: RobotModel, stance: str | Sequence[str], q: FloatArray
               ) -> dict[str, tuple[str, ...]]:
    """Per searched link, the hypotheses an estimator cannot tell from it in ``stance`` at
    the poses ``q (n, nq)`` (a handful of an event's samples): links, and ``""`` for no
    contact (``Observability.confusable``; the 6-D wrench model only, fast)."""
    return analyse(robot, stance, q, point=False).confusable()


def observable(robot: RobotModel, stance: str | Sequence[str], q: FloatArray
               ) -> dict[str, bool]:
    """Per searched link: whether its contacts are observable in ``stance`` at poses ``q``."""
    return analyse(robot, stance, q, point=False).observable()


# --------------------------------------------------------------------------- conditioning
@dataclass(frozen=True)
class ConditioningRow:
    """One row of the conditioning table: per-sample force standard deviation [N] of a
    contact on ``link`` at each torque noise ``sigmas_nm`` [N·m], feet measured (``with_ft``)
    and feet as 6-D unknowns (``without_ft``), at the standing pose in double support."""

    label: str
    link: str
    sigmas_nm: tuple[float, ...]
    with_ft: tuple[float, ...]
    without_ft: tuple[float, ...]


def conditioning_table(robot: RobotModel, sigmas_nm: Sequence[float] = (0.1, 0.5, 1.0),
                       links: Mapping[str, str] | None = None) -> list[ConditioningRow]:
    """The issue's table recomputed: ``condition`` × σ for each link of ``links`` (label ->
    link, default ``TABLE_LINKS``), with every contact's wrench measured and with every
    contact's wrench unknown (double support, standing pose)."""
    table = dict(TABLE_LINKS if links is None else links)
    names = tuple(table.values())
    q = observability_poses(robot, 1)
    every = tuple(c.name for c in robot.config.contacts)
    with_ft = force_condition(pose_columns(robot, q, names, (), 1)[0])
    without = force_condition(pose_columns(robot, q, names, every, 1)[0])
    sigmas = tuple(float(s) for s in sigmas_nm)
    return [ConditioningRow(label, link, sigmas,
                            tuple(float(with_ft[k] * s) for s in sigmas),
                            tuple(float(without[k] * s) for s in sigmas))
            for k, (label, link) in enumerate(table.items())]
