"""Stage ``locate``: where on which link a single external force acts, the closed form of Eqs. (5)–(10).

For one sample and one candidate link the paper's Eq. (8) reads
``δE = J_vᵀ F − J_ωᵀ S(F) x``: the generalized residual ``δE`` (nv) is what a force ``F``
at a point ``x`` of the link would produce. ``F`` is known (from the floating-base rows,
stage ``wrench``), so ``S(F) x = F × x`` enters linearly: the least-squares solution in ``x``
is a line, ``x(s) = x0 + s · F/|F|`` (Eq. (9); the component of ``x`` along ``F`` is
invisible, the rank deficiency of ``S(F)`` the paper notes). This module solves it in the
world frame, with the spatial Jacobian of Pinocchio's ``computeJointJacobians``
(``data.J``, columns outside the link's support zeroed) — the same algebra as the paper's
link-frame form, since the residual is a generalized force and frame-free — then
expresses the line in the link frame (the frame of the link's joint, where its geometry
lives) and intersects it with:

- ``geometry="ellipsoid"``: the link's ellipsoid, Eq. (10), in closed form (a quadratic
  along the line). When the line misses, the paper's discriminant rule: set the
  discriminant to zero, i.e. take the point of the line where Eq. (10)'s level is smallest
  (``Ellipsoid.closest_approach``); the reported point is the surface point nearest to it
  and the *gap* is their Euclidean distance [m].
- ``geometry="mesh"``: the link's exact visual mesh (ray casting, ``LinkGeometry.
  intersect_lines``). When the line misses the mesh: the ellipsoid's closest-approach point
  as above, the mesh vertex nearest to it as the reported point, and that vertex's distance
  to the line as the gap [m].

**Two fits of the line** (``LocateParams.line``). ``"paper"`` is Eq. (9) as above: ``F``
taken from the wrench stage as exact, the line fitted to rows 3:nv. ``"wrench"`` (default)
is the fair per-link fit (``solve_wrenches``): each link's own 6-D wrench ``w = (F, m)``
fitted to ``δE ≈ J_linkᵀ w`` over all nv rows, weighted by their quiet-period noise
(``row_scales_all``), the line ``x0 = F × m/|F|²`` along that link's ``F``, and ``e1`` the
residual of a pure force to first order (the wrench residual plus the cost of removing the
couple along ``F``): every hypothesis has the same degrees of freedom and fits its own
force, instead of having the wrench stage's force error charged to its torque rows as in
Eq. (9) — an error that, near a joint shared by parent and child, picks the wrong one.

Which crossing: ``contact="push"`` (default) takes the crossing where the force *enters*
the surface (moving along ``F`` from there goes into the body: a push); ``"pull"`` the
one where it leaves (the force points out of the body: a pull, e.g. a rope).

**Cost, in metres.** ``cost = √((e1/|F|)² + gap²)``. ``e1 = |ρ|`` is the norm of the
residual ``ρ = δE − J_Pᵀ F`` on the least-squares line over the rows ``3:nv`` (base angular
and joint rows, all N·m, weighted by ``row_scales``, RMS 1). The first three rows (N) are
left out: they do not depend on the point (the force rows of every link's ``J_Pᵀ`` are the
same) and, the force being taken from them, they are zero by construction. So ``e1/|F|``
is a lever-arm error in metres — how far, as a moment arm, the best single force on this
link is from explaining the torques — and ``gap`` [m] (0 when the line meets the surface)
is the paper's e2 as a distance. They are added in quadrature, not linearly: under
torque noise the noisy line of a small link misses it by millimetres in a fifth of the
samples, and a linear sum penalized exactly the true link. ``track`` uses the two parts
separately, as Gaussian log-likelihoods: ``e1²/2σ²`` (σ the torque noise, estimated) and
``gap²/2σ_g²`` (σ_g the link's geometric tolerance, ``geometry_sigmas``): the ellipsoid is
an approximation, and a true contact point can lie a couple of centimetres off it.

**Residual moment** ``moment_world`` [N·m], world frame: the couple that, added to the force
at the reported point, best explains ``ρ`` at that point (least squares over the same
weighted rows, ``(J_ω J_ωᵀ)⁻¹ J_ω ρ``). Zero when a single force at that point explains
the data; large when it cannot (two contacts, an applied moment, a wrong link).

Batched: per-sample Jacobians from one ``computeJointJacobians`` each (``kinematics``),
then numpy over samples and links. The cacheable result (``LocateResult``) is compact:
per-link cost, point and moment, not Jacobians.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from virtualskin.errors import PipelineError
from virtualskin.models.conventions import BoolArray, FloatArray, IntArray
from virtualskin.models.geometry.ellipsoid import (
    EllipsoidStack,
    cross_ellipsoids,
    dot3,
    matvec3,
    matvec3_t,
)
from virtualskin.models.kinematics import link_poses, link_support
from virtualskin.pipeline import dynamics as dyn
from virtualskin.pipeline import kernels
from virtualskin.pipeline.stages.feet import (
    contact_jacobians,
    foot_basis,
    foot_columns,
    unsensed_contacts,
)
from virtualskin.pipeline.stages.locate.algebra import cross_force_link
from virtualskin.pipeline.stages.locate.kernel import (
    Tree,
    locate_wrench_ellipsoid,
    rank_rows,
    support_tree,
)
from virtualskin.pipeline.stages.locate.lines import (
    CovarianceWeights,
    Lines,
    Wrenches,
    covariance_weights,
    residual_moment,
    row_scales,
    row_scales_all,
    row_unit,
    solve_lines,
    solve_wrenches,
)
from virtualskin.pipeline.stages.locate.params import (
    CONTACT_CHOICES,
    GEOMETRY_CHOICES,
    LINE_CHOICES,
    WEIGHT_CHOICES,
    LocateParams,
)
from virtualskin.pipeline.stages.locate.rank import link_cost, rank_links
from virtualskin.pipeline.stages.locate.surface import (
    cross_mesh,
    geometry_key,
    geometry_sigmas,
    vertex_tree,
)

if TYPE_CHECKING:
    from virtualskin.models.geometry import LinkGeometry
    from virtualskin.models.robot import RobotModel
    from virtualskin.pipeline.dynamics import StateTerms
    from virtualskin.pipeline.stages.noise import NoiseModel

__all__ = [
    "CONTACT_CHOICES",
    "GEOMETRY_CHOICES",
    "LINE_CHOICES",
    "WEIGHT_CHOICES",
    "CovarianceWeights",
    "Kinematics",
    "Lines",
    "LocateParams",
    "LocateResult",
    "UnknownFeet",
    "Wrenches",
    "covariance_weights",
    "geometry_key",
    "kinematics",
    "link_cost",
    "locate_samples",
    "rank_links",
    "residual_moment",
    "row_scales",
    "row_scales_all",
    "run_locate",
    "searched_links",
    "solve_lines",
    "solve_wrenches",
    "unknown_feet",
]


@dataclass(frozen=True)
class Kinematics:
    """Per-sample kinematics of the searched links, from ``kinematics``.

    ``J_world``: ``(N, 6, nv)`` Pinocchio's spatial Jacobian ``data.J`` (rows: linear
    velocity of the point at the world origin, then angular velocity, world frame), every
    column filled. ``support``: ``(L, nv)`` bool, the columns that move each link.
    ``R_world_link``: ``(N, L, 3, 3)``; ``p_world_link``: ``(N, L, 3)`` [m] link (joint) frames.
    """

    J_world: FloatArray
    support: BoolArray
    R_world_link: FloatArray
    p_world_link: FloatArray


@dataclass(frozen=True)
class LocateResult:
    """Output of ``locate`` for N samples and L searched links (``links`` order).

    Per link: ``cost (N, L)`` [m] (``√((e1/|F|)² + gap²)``), ``e1 (N, L)`` [N·m] (``|ρ|`` on
    the least-squares line, rows weighted), ``gap (N, L)`` [m] (0 on a hit),
    ``hit (N, L)`` (the line meets the surface), ``point_link (N, L, 3)`` [m] in each link's
    frame, ``point_world (N, L, 3)`` [m], ``moment_world (N, L, 3)`` [N·m] residual moment
    about that point. Per sample: ``best``, ``runner_up`` ``(N,)`` link indices (−1: no
    location, |F| below ``min_force``), ``margin (N,)`` [m] runner-up cost − best cost.
    """

    links: tuple[str, ...]
    cost: FloatArray
    e1: FloatArray
    gap: FloatArray
    hit: BoolArray
    point_link: FloatArray
    point_world: FloatArray
    moment_world: FloatArray
    best: IntArray = field(repr=False)
    runner_up: IntArray = field(repr=False)
    margin: FloatArray = field(repr=False)
    dof: int = 0
    row_scale: FloatArray = field(default_factory=lambda: np.ones(0))
    """Relative noise of each residual row: ``(nv − 3,)`` (rows 3:nv, RMS 1, ``row_scales``)
    for ``line="paper"``, ``(nv,)`` (all rows, rows 3:nv RMS 1, ``row_scales_all``; with
    ``weights="covariance"`` the diagonal of the covariance's) for ``line="wrench"``."""
    spread: FloatArray = field(default_factory=lambda: np.ones((0, 0)))
    """``(N, L)`` [m per N·m] standard deviation of each line's position per unit of torque
    noise (``Lines.spread``): ``track`` widens the gap's tolerance by ``σ · spread``."""
    geometry_sigma: FloatArray = field(default_factory=lambda: np.ones(0))
    """``(L,)`` [m] how far, typically, a true contact point lies off each link's surface
    model (``geometry_sigmas``); ``track`` weighs the gap with it."""
    noise_unit: float = float("nan")
    """[N·m] the RMS of the torque rows' white 1σ in which the weighted ``e1`` is measured:
    ``e1 / noise_unit`` is the residual in units of σ (``√χ²`` with ``dof`` degrees of
    freedom under white noise); NaN when unknown (uniform weights, an exact residual)."""
    """Residual rows minus the line's two parameters (``nv − 3 − 2``): the degrees of
    freedom of ``|ρ|²`` under noise, used by ``track`` to estimate the noise level."""

    def __len__(self) -> int:
        return int(self.cost.shape[0])








def kinematics(robot: RobotModel, q: FloatArray, links: tuple[str, ...],
               state_terms: StateTerms | None = None) -> Kinematics:
    """Spatial Jacobians and link poses for every sample (see ``Kinematics``).

    ``q``: ``(N, nq)`` Pinocchio configurations. ``state_terms``: the run's frame terms of
    the same ``q``, whose joint Jacobians are reused (``StateTerms.world_jacobian``), and
    which give the link poses (``StateTerms.joint_poses``, ``data.oMi``: those of the frame
    terms' pass for the robot's searched links, else ``kernels.joint_poses``;
    ``models.kinematics.link_poses``, the same poses to rounding, without the extension);
    without them one ``computeJointJacobians`` per sample here.
    """
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != robot.nq:
        raise PipelineError(f"q must have shape (N, {robot.nq}), got {q.shape}")
    J_world = (state_terms.check(robot, q).world_jacobian() if state_terms is not None
               else dyn.joint_jacobians(robot.model, q))
    if state_terms is not None and kernels.AVAILABLE:  # forward kinematics in C++
        R, p = state_terms.joint_poses(tuple(robot.link(name).joint_id for name in links))
    else:
        R, p = link_poses(robot, q, links)
    return Kinematics(J_world, link_support(robot, links), R, p)


def locate_samples(kin: Kinematics, delta_E: FloatArray, force_world: FloatArray,
                   geometries: list[LinkGeometry], params: LocateParams,
                   links: tuple[str, ...], progress: Callable[[str], None] | None = None,
                   feet: UnknownFeet | None = None,
                   noise: NoiseModel | None = None, reference: bool = False,
                   threads: int = 1) -> LocateResult:
    """The pure closed form over arrays (see the module docstring).

    ``kin``: ``Kinematics`` of N samples, L links; ``delta_E (N, nv)`` [N, N·m] generalized
    residual; ``force_world (N, 3)`` [N] external force, world frame; ``geometries``: the L
    links' ``LinkGeometry`` in ``links`` order. ``progress``: receives progress lines.
    Rows 3:nv of ``δE`` and ``Jᵀ`` are divided by ``row_scales`` first (weighted least
    squares); ``e1`` and ``cost`` are norms of the weighted residual, in N·m and m for
    uniform weights (the scales have RMS 1).

    ``feet``: the columns of stance feet without a sensor and the noise model's row scales
    (``UnknownFeet``): each link's wrench is then fitted jointly with those foot wrenches
    (``solve_wrenches``' ``nuisance``), rows divided by the per-sample scales instead of
    ``row_scales_all``; ``line="wrench"`` only.

    ``weights="covariance"`` (``line="wrench"``, every foot sensed): generalized least squares
    with the rows' full covariance (``covariance_weights``: ``noise``'s, the wrench stage's
    model, else estimated from the quiet samples of ``delta_E``); ``e1`` is then
    ``u √(ρᵀ Σ⁻¹ ρ)`` [N·m], ``u`` the torque rows' RMS 1σ (``LocateResult.noise_unit``).
    The paper line and unknown feet keep their diagonal weights.

    ``reference``: always the numpy path. Otherwise the wrench line on ellipsoids without
    unknown feet (the default parameters) runs the compiled kernel (``kernel.
    locate_wrench_ellipsoid``: the same maths per sample and link, the links' Gram matrices
    built along the kinematic tree), which agrees with the numpy path to rounding
    (docs/performance.md, "locate, contacts, track": where the two may choose differently),
    its chunks on ``threads`` threads (the result does not depend on them).
    """
    delta_E = np.asarray(delta_E, dtype=float)
    force_world = np.asarray(force_world, dtype=float)
    n, nv = delta_E.shape
    if force_world.shape != (n, 3) or kin.J_world.shape != (n, 6, nv):
        raise PipelineError(f"locate: delta_E {delta_E.shape}, force_world {force_world.shape} "
                            f"and Jacobians {kin.J_world.shape} disagree on samples")
    n_links = len(links)
    magnitude = _force_magnitude(force_world)
    finite = np.all(np.isfinite(delta_E), axis=1) & np.all(np.isfinite(force_world), axis=1)
    located = finite & (magnitude >= max(params.min_force, 1e-9))
    active = np.flatnonzero(located)
    # every row of a located sample is written below; only the others are filled here
    cost, e1, gap, hit, point_link, point_world, moment_world, spread = outputs = (
        _unlocated_outputs((n, n_links), ~located))
    trees = ([vertex_tree(g) for g in geometries] if params.geometry == "mesh"
             else [None] * n_links)
    stack = EllipsoidStack.of([g.ellipsoid for g in geometries])
    wrench = params.line == "wrench"
    if feet is not None and not wrench:
        raise PipelineError("locate line 'paper' takes the force from the floating-base rows, "
                            "which a foot without an F/T sensor does not leave free; use "
                            "line 'wrench'")
    dof = nv - 5
    divide: FloatArray
    precision: FloatArray | None = None
    weights = (covariance_weights(delta_E, force_world, params, noise)
               if wrench and feet is None and params.weights == "covariance" else None)
    full = weights is not None
    if weights is not None:
        precision, scale, unit = weights.precision, weights.scale, weights.unit
        divide = np.ones(nv)
    elif feet is not None:
        divide = feet.scales
        scale = np.median(divide, axis=0)
        dof = nv - 5 - int(np.median(feet.unknowns))
    elif wrench:
        scale = row_scales_all(delta_E, force_world, params)
        divide = scale
    else:
        scale = row_scales(delta_E, force_world, params)
        divide = np.concatenate([np.ones(3), scale])  # rows 0:3 are not used by the fit
    if not full:
        unit = _unit(delta_E, force_world, params, feet, noise)
    delta_w = delta_E if full else delta_E / divide
    compiled = (not reference and wrench and feet is None and params.geometry == "ellipsoid")
    tree = support_tree(kin.support) if compiled else None
    identity = np.eye(nv)
    chunks = sample_chunks(active, params.chunk,
                           parts=threads * CHUNKS_PER_THREAD if tree is not None and threads > 1
                           else 1)
    if tree is not None:
        ranking = _unranked(~located)
        job = partial(_compiled_chunk, kin=kin, delta=delta_w, divide=None if full else divide,
                      precision=identity if precision is None else precision,
                      magnitude=magnitude, tree=tree, stack=stack,
                      push=params.contact == "push", outputs=outputs, ranking=ranking)
        _pull_chunks(chunks, job, threads, progress, len(active), params.chunk)
    done = 0
    for count, idx in enumerate([] if tree is not None else chunks):  # the numpy path
        if progress is not None and count % 5 == 0 and len(active) > params.chunk:
            progress(f"  locate: {done}/{len(active)} samples")
        done += _chunk_length(idx)
        F = force_world[idx]
        if feet is not None:  # per-sample row weights, and the unknown feet
            J = kin.J_world[idx] / divide[idx][:, None, :]
            nuisance = foot_basis(feet.columns[idx] / divide[idx][:, :, None])
        else:  # row weights (none with the full precision): column k of J is row k of Jᵀ
            J = kin.J_world[idx] if full else kin.J_world[idx] / divide
            nuisance = None
        delta_idx = delta_w[idx]
        R = kin.R_world_link[idx]  # (m, L, 3, 3)
        p = kin.p_world_link[idx]
        if wrench:
            fit = solve_wrenches(J, kin.support, delta_idx, reference=p, nuisance=nuisance,
                                 precision=precision)
            F_link = fit.force  # each link's own force (m, L, 3)
            with np.errstate(divide="ignore", invalid="ignore"):
                unit_link = F_link / np.sqrt(dot3(F_link, F_link))[..., None]
            # x0 already relative to the link's origin (the fit's reference point p)
            offset, e1_line, line_spread = fit.x0, fit.e1, fit.spread
        else:
            lines = solve_lines(J, kin.support, delta_idx, F)
            unit_link = np.broadcast_to((F / magnitude[idx, None])[:, None, :], lines.x0.shape)
            offset, e1_line, line_spread = lines.x0 - p, lines.e1, lines.spread
        P0 = matvec3_t(R, offset)
        d_link = matvec3_t(R, unit_link)
        q_link = np.empty_like(P0)
        gaps = np.empty(e1_line.shape)
        hits = np.empty(e1_line.shape, dtype=bool)
        if params.geometry == "ellipsoid":
            q_link, gaps, hits = cross_ellipsoids(stack, P0, d_link, params.contact)
        else:
            for k in range(n_links):
                q_link[:, k], gaps[:, k], hits[:, k] = cross_mesh(
                    geometries[k], P0[:, k], d_link[:, k], params.contact, trees[k])
        q_relative = matvec3(R, q_link)  # world axes, from the link's origin
        q_world = p + q_relative
        if wrench:  # the fitted wrench's couple about the reported point
            moment = fit.moment + cross_force_link(F_link, q_relative)
        else:
            moment = residual_moment(lines, F, q_world)
        cost[idx] = link_cost(e1_line, magnitude[idx], gaps)
        e1[idx] = e1_line
        gap[idx] = gaps
        hit[idx] = hits
        point_link[idx] = q_link
        point_world[idx] = q_world
        moment_world[idx] = moment
        spread[idx] = line_spread
    best, runner, margin = (rank_links(cost, reference=reference) if tree is None
                            else ranking)
    return LocateResult(tuple(links), cost, e1, gap, hit, point_link, point_world, moment_world,
                        best, runner, margin, dof=dof, row_scale=scale, spread=spread,
                        geometry_sigma=geometry_sigmas(geometries, params), noise_unit=unit)


RUN_SAMPLES = 32
"""Contiguous runs of at least this many located samples are located as slices (views of
the inputs and outputs); shorter ones, e.g. scattered quiet samples just above
``min_force``, are gathered into chunks of their own."""


CHUNKS_PER_THREAD = 8
"""The compiled chunks are short enough that each thread takes about this many: the threads
pull them one at a time, so a faster core (or one less loaded) takes more of them and all
finish within about one chunk of each other."""

MIN_CHUNK = 32
"""Samples of a chunk at the least (``sample_chunks``' ``parts`` does not cut below it): the
per-call work of a chunk stays small against its samples'."""


def sample_chunks(active: IntArray, size: int, min_run: int = RUN_SAMPLES, parts: int = 1
                  ) -> list[slice | IntArray]:
    """The sorted sample indices ``active`` as chunks of at most ``size`` samples: a
    contiguous run of ≥ ``min_run`` samples (the usual case: a push) in slices, no gathers;
    the samples of shorter runs gathered, in order, into index arrays. ``parts``: the chunks
    are also at most ``len(active) / parts`` long (rounded up, not below ``MIN_CHUNK``), so
    that there are about ``parts`` of them to share out. A run (and the gathered samples) is
    cut into the fewest chunks of nearly equal length within these bounds. Every sample
    once; a sample's result does not depend on its chunk."""
    if not len(active):
        return []
    size = min(size, max(MIN_CHUNK, -(-len(active) // parts)))
    starts = np.flatnonzero(np.diff(active) != 1) + 1
    bounds = [0, *starts.tolist(), len(active)]
    chunks: list[slice | IntArray] = []
    scattered: list[IntArray] = []
    for a, b in itertools.pairwise(bounds):
        if b - a < min_run:
            scattered.append(active[a:b])
            continue
        first = int(active[a])
        chunks.extend(slice(first + lo, first + hi)
                      for lo, hi in itertools.pairwise(_cuts(b - a, size)))
    if scattered:
        rest = np.concatenate(scattered)
        chunks.extend(rest[lo:hi] for lo, hi in itertools.pairwise(_cuts(len(rest), size)))
    return chunks


def _cuts(length: int, size: int) -> list[int]:
    """Bounds that cut ``length`` samples into the fewest chunks of at most ``size``, their
    lengths differing by at most one."""
    count = -(-length // size)
    return [k * length // count for k in range(count + 1)]


def _chunk_length(idx: slice | IntArray) -> int:
    return int(idx.stop - idx.start) if isinstance(idx, slice) else len(idx)


def _force_magnitude(force: FloatArray) -> FloatArray:
    """[N] ``|F|`` of ``force (N, 3)``: ``np.linalg.norm(force, axis=1)``'s squares and sums in
    its order (the same bits), without its per-row reduction."""
    f0, f1, f2 = force.T
    return np.asarray(np.sqrt(f0 * f0 + f1 * f1 + f2 * f2))


_Outputs = tuple[FloatArray, FloatArray, FloatArray, BoolArray, FloatArray, FloatArray,
                 FloatArray, FloatArray]
"""cost, e1, gap, hit, point_link, point_world, moment_world, spread of ``LocateResult``."""


def _unlocated_outputs(shape: tuple[int, int], unlocated: BoolArray) -> _Outputs:
    """``LocateResult``'s per-link outputs (cost, e1, gap, hit, point_link, point_world,
    moment_world, spread) of ``shape`` (N, L), allocated but not written except on the
    ``unlocated`` samples (N,): NaN there (``hit`` False). The located samples' rows are
    all written by the closed form, so they are not filled first. The float outputs are
    C-ordered views of one allocation: one block of memory to map on first write (numpy
    asks for huge pages from 4 MB on) instead of seven."""
    n, n_links = shape
    size = n * n_links
    block = np.empty(13 * size)  # cost, e1, gap; point_link, point_world, moment_world; spread
    flat, points = block[:3 * size].reshape(3, n, n_links), block[3 * size:12 * size]
    cost, e1, gap = flat
    point_link, point_world, moment_world = points.reshape(3, n, n_links, 3)
    spread = block[12 * size:].reshape(n, n_links)
    hit = np.empty(shape, dtype=bool)
    rows = np.flatnonzero(unlocated)
    flat[:, rows] = np.nan
    points.reshape(3, n, 3 * n_links)[:, rows] = np.nan
    spread[rows] = np.nan
    hit[rows] = False
    return cost, e1, gap, hit, point_link, point_world, moment_world, spread


_Ranking = tuple[IntArray, IntArray, FloatArray]
"""best, runner_up, margin of ``LocateResult``."""


def _unranked(unlocated: BoolArray) -> _Ranking:
    """``LocateResult``'s ranking (best, runner_up, margin) of N samples, allocated but not
    written except on the ``unlocated`` samples (N,): −1, −1, NaN there (``rank_links`` of
    their NaN costs)."""
    n = len(unlocated)
    best, runner, margin = (np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64),
                            np.empty(n))
    best[unlocated] = -1
    runner[unlocated] = -1
    margin[unlocated] = np.nan
    return best, runner, margin


def _pull_chunks(chunks: list[slice | IntArray], job: Callable[[slice | IntArray], None],
                 threads: int, progress: Callable[[str], None] | None, total: int,
                 size: int) -> None:
    """``job`` on every chunk, on ``threads`` threads taking the next chunk in turn
    (``dynamics.pulled_on_threads``); ``progress`` from the calling thread only, at least
    five chunks apart, with the samples of the chunks taken before (of ``total``, when more
    than one chunk of ``size``)."""
    before = np.concatenate([[0], np.cumsum([_chunk_length(idx) for idx in chunks])])
    reported = [-5]

    def report(k: int) -> None:
        if progress is not None and total > size and k - reported[0] >= 5:
            reported[0] = k
            progress(f"  locate: {int(before[k])}/{total} samples")

    dyn.pulled_on_threads(chunks, job, threads, report)


def _compiled_chunk(idx: slice | IntArray, kin: Kinematics, delta: FloatArray,
                    divide: FloatArray | None, precision: FloatArray, magnitude: FloatArray,
                    tree: Tree, stack: EllipsoidStack, push: bool, outputs: _Outputs,
                    ranking: _Ranking) -> None:
    """The samples ``idx`` through ``kernel.locate_wrench_ellipsoid`` and their ranking
    (``kernel.rank_rows``), their rows of the outputs (cost, e1, gap, hit, point_link,
    point_world, moment_world, spread) and of the ranking (best, runner_up, margin) filled:
    written in place when ``idx`` is a slice (rows of C-ordered arrays: contiguous views),
    else into parts copied to their rows. ``delta (N, nv)`` the residuals already divided by
    the row scales ``divide (nv,)``, which divide the Jacobians' columns here (``None``:
    the full ``precision`` weighs them)."""
    J = kin.J_world[idx] if divide is None else kin.J_world[idx] / divide
    m, n_links = len(J), len(tree.order)
    parts: list[NDArray[Any]]
    ranks: list[NDArray[Any]]
    if isinstance(idx, slice):
        parts = [whole[idx] for whole in outputs]
        ranks = [whole[idx] for whole in ranking]
    else:
        parts = [np.empty((m, n_links)), np.empty((m, n_links)), np.empty((m, n_links)),
                 np.empty((m, n_links), dtype=bool), np.empty((m, n_links, 3)),
                 np.empty((m, n_links, 3)), np.empty((m, n_links, 3)), np.empty((m, n_links))]
        ranks = [np.empty(m, dtype=np.int64), np.empty(m, dtype=np.int64), np.empty(m)]
    c = np.ascontiguousarray
    locate_wrench_ellipsoid(c(J), c(delta[idx]), c(precision), c(magnitude[idx]),
                            c(kin.R_world_link[idx]), c(kin.p_world_link[idx]), *tree,
                            c(stack.center), c(stack.rotation), c(stack.semi_axes), push,
                            *parts)
    rank_rows(parts[0], *ranks)
    if not isinstance(idx, slice):
        for whole, part in zip((*outputs, *ranking), (*parts, *ranks), strict=True):
            whole[idx] = part


def _unit(delta_E: FloatArray, force_world: FloatArray, params: LocateParams,
          feet: UnknownFeet | None, noise: NoiseModel | None) -> float:
    """[N·m] the unit of a diagonally weighted ``e1`` (``LocateResult.noise_unit``): what the
    row scales were divided by; NaN for uniform weights or an exact residual."""
    if params.weights == "uniform":
        return float("nan")
    if feet is not None:
        return noise.scale_unit() if noise is not None else float("nan")
    return row_unit(delta_E, force_world, params)


def searched_links(robot: RobotModel, params: LocateParams) -> tuple[str, ...]:
    """The links ``locate`` searches: ``params.links`` (each checked) or the robot's."""
    if not params.links:
        return tuple(robot.search_links)
    for name in params.links:
        robot.link(name)  # raises ModelError listing the links
        if name not in robot.search_links:
            raise PipelineError(f"link '{name}' has no surface geometry in {robot.name}; "
                                "searchable links: " + ", ".join(robot.search_links))
    return tuple(params.links)


def run_locate(robot: RobotModel, q: FloatArray, delta_E: FloatArray, force_world: FloatArray,
               params: LocateParams, progress: Callable[[str], None] | None = None,
               state_terms: StateTerms | None = None, stance: BoolArray | None = None,
               noise: NoiseModel | None = None) -> LocateResult:
    """``locate`` on N samples: ``q (N, nq)``, ``delta_E (N, nv)`` [N, N·m], ``force_world
    (N, 3)`` [N] world frame. Kinematics, then ``locate_samples``.

    ``stance (N, n_contacts)`` and ``noise``: the wrench stage's stance mask and noise model;
    with a contact no F/T sensor carries, its stance-foot wrenches are fitted with each link's
    (``unknown_feet``). The compiled closed form runs on the estimator model's threads
    (``state_terms.est.threads``; 1 without frame terms)."""
    links = searched_links(robot, params)
    geometry = robot.geometry
    geometries = [geometry[name] for name in links]
    kin = kinematics(robot, q, links, state_terms)
    feet = None
    if (unsensed_contacts(robot) and stance is not None and noise is not None
            and stance.shape == (len(q), len(robot.config.contacts))):
        feet = unknown_feet(robot, q, stance, noise, state_terms)
    threads = state_terms.est.threads if state_terms is not None else 1
    return locate_samples(kin, delta_E, force_world, geometries, params, links, progress,
                          feet, noise, threads=threads)


@dataclass(frozen=True)
class UnknownFeet:
    """The stance feet without a sensor, for ``locate_samples``: ``columns (N, nv, 6 k)``
    (``feet.foot_columns``), ``scales (N, nv)`` the rows' relative noise
    (``NoiseModel.scales``), ``unknowns (N,)`` the foot unknowns
    in stance per sample."""

    columns: FloatArray
    scales: FloatArray
    unknowns: IntArray


def unknown_feet(robot: RobotModel, q: FloatArray, stance: BoolArray, noise: NoiseModel,
                 state_terms: StateTerms | None = None) -> UnknownFeet:
    """``UnknownFeet`` from the stance mask (N, n_contacts) and the noise model."""
    contacts = unsensed_contacts(robot)
    terms = (state_terms.check(robot, q) if state_terms is not None
             else dyn.state_terms(robot, q, np.zeros((len(q), robot.nv)))).frames()
    chosen = stance[:, list(contacts)]
    columns = foot_columns(contact_jacobians(robot, terms.jacobian, terms.frame_ids, contacts),
                           chosen)
    return UnknownFeet(columns, noise.scales(), 6 * chosen.sum(axis=1).astype(np.int64))
