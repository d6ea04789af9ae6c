"""Stage ``contacts``: how many contacts act at each sample (0..K), and where, when one force does not fit.

Between ``locate`` (the best single point force per link) and ``track``. Per sample:

1. **The single fit's test.** A sample is *tested* when ``locate`` located it (|F| ≥ its
   ``min_force``) and the best single link's noise-weighted χ² (``single_chi2``: the pure
   force's residual ``(e1/u)²`` plus its surface gap ``(gap/σ_g)²``) exceeds
   ``test_chi2``, in a run of such samples lasting at least ``min_tested_s``. Only tested
   samples enter the multi-contact search, so single pushes keep the single-contact cost.
2. **The search** (``locate.multi``): for each tested sample, every candidate pair (and,
   with K = 3, triple) of distinct searched links is fitted jointly, one 6-D wrench per
   link, from blocks of one Gram matrix of all links' whitened designs (the screen); the
   best are fitted as point forces on their links' surfaces (``multi.fit_point_forces``),
   with an occlusion term for a line that runs through other links (a term the single fit's
   χ²₁ does not have).
3. **Model selection**: the count is the K' ∈ 1..K minimizing ``χ²_K' + K' · penalty``
   whose every step up passes the ratio test (0 where ``locate`` located nothing; ``χ²_0``,
   the residual with no force at all, is reported, not selected), see
   docs/several-contacts.md.

With ``max_contacts = 1`` nothing is searched: ``count`` is 1 where ``locate`` has a best
link, else 0, and there are no multi-contact hypotheses (P = 0).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import numba
import numpy as np

from virtualskin.data.schema import MAX_CONTACTS
from virtualskin.errors import PipelineError
from virtualskin.models.conventions import BoolArray, FloatArray, IntArray
from virtualskin.models.geometry.ellipsoid import EllipsoidStack
from virtualskin.models.kinematics import link_poses, link_support
from virtualskin.pipeline.stages.feet import unsensed_contacts
from virtualskin.pipeline.stages.locate import (
    Kinematics,
    LocateParams,
    LocateResult,
    covariance_weights,
    kinematics,
    multi,
    row_scales_all,
)
from virtualskin.pipeline.stages.locate.lines import row_unit
from virtualskin.pipeline.stages.locate.surface import vertex_tree

if TYPE_CHECKING:
    from virtualskin.models.geometry import LinkGeometry
    from virtualskin.models.robot import RobotModel
    from virtualskin.pipeline.dynamics import StateTerms
    from virtualskin.pipeline.stages.noise import NoiseModel


@dataclass(frozen=True)
class ContactsParams:
    """Parameters of ``contacts``.

    ``max_contacts``: K, the most contacts per sample (1..``schema.MAX_CONTACTS``); 1: no
    search. ``test_chi2``: [χ²] the single fit fails its residual test above this.
    ``penalty``: [χ²] what each added contact must lower χ² by to be selected.
    ``ratio``: and by at least this multiple of the χ² left with it (the likelihood-ratio test
    with the noise level re-estimated from the sample itself, an F-test): a residual that
    stays large whatever the contacts — a model error during motion, the static variant's
    missing accelerations — is one contact with a poor fit, not two. The cheap linear
    relaxation of every pair is screened by the same rule before the point-force fit.
    ``candidates``: M, the links of lowest single-link χ² whose pairs are searched, besides
    the best link paired with every other (the greedy second); ≥ L: every pair.
    ``triple_candidates``: the same for triples (K = 3), besides the two best links with
    every other.
    ``hypotheses``: P, the multi-contact hypotheses kept per sample.
    ``condition``: a hypothesis is separable when the condition number of its point forces'
    data Jacobian (5 parameters per contact, columns scaled) is below this.
    ``min_tested_s``: [s] a run of samples failing the test is searched only when it lasts
    this long (``track`` reports no count shorter than its ``min_count_s``, 0.15 s, and a
    second contact fails the test on every sample it acts); 0: every failing sample.
    ``refine``: the hypotheses of best screen (the linear relaxation) fitted as point forces.
    ``occlusion``: charge a contact's line for its length inside other links' ellipsoids.
    """

    max_contacts: int = 2
    test_chi2: float = 60.0
    penalty: float = 60.0
    ratio: float = 4.0
    candidates: int = 32
    triple_candidates: int = 6
    hypotheses: int = 4
    min_tested_s: float = 0.05
    refine: int = 16
    occlusion: bool = True
    condition: float = 1e4

    def __post_init__(self) -> None:
        if not 1 <= self.max_contacts <= MAX_CONTACTS:
            raise PipelineError(f"contacts max_contacts must be in 1..{MAX_CONTACTS}, got "
                                f"{self.max_contacts}")
        if not self.test_chi2 >= 0.0:
            raise PipelineError(f"contacts test_chi2 must be ≥ 0, got {self.test_chi2}")
        if not self.penalty >= 0.0:
            raise PipelineError(f"contacts penalty must be ≥ 0, got {self.penalty}")
        if not self.ratio >= 0.0:
            raise PipelineError(f"contacts ratio must be ≥ 0, got {self.ratio}")
        if self.candidates < 2 or self.triple_candidates < 3:
            raise PipelineError(f"contacts candidates must be ≥ 2 and triple_candidates ≥ 3, "
                                f"got {self.candidates} and {self.triple_candidates}")
        if not self.min_tested_s >= 0.0:
            raise PipelineError(f"contacts min_tested_s must be ≥ 0 s, got {self.min_tested_s}")
        if self.refine < 1:
            raise PipelineError(f"contacts refine must be ≥ 1, got {self.refine}")
        if self.hypotheses < 1:
            raise PipelineError(f"contacts hypotheses must be ≥ 1, got {self.hypotheses}")
        if not self.condition > 1.0:
            raise PipelineError(f"contacts condition must be > 1, got {self.condition}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Contacts:
    """N samples, K = max_contacts, P kept multi-contact hypotheses per sample.

    ``links``: locate's searched links, the index space of every link index.
    ``count (N,)``: per-sample model selection, 0..K (0: not located).
    ``tested (N,)``: the single fit failed its residual test, the search ran.
    ``chi2 (N, K+1)``: noise-weighted χ² of the best hypothesis with 0, 1, ..., K contacts
    (NaN: not computed).
    ``hyp_links (N, P, K)``: link indices of each kept hypothesis of ≥ 2 contacts, contacts
    strongest first, −1 padding; best hypothesis first. ``hyp_chi2 (N, P)``: its χ² (NaN:
    unused row). ``hyp_force (N, P, K, 3)`` [N] world, each contact's force.
    ``hyp_point_world (N, P, K, 3)`` [m] each contact's point on its surface;
    ``hyp_point_link (N, P, K, 3)`` [m] the same in its link's frame.
    ``hyp_separable (N, P)``: the Jacobians separate this hypothesis (else ambiguous).
    ``penalty`` [χ²]: the model-selection penalty per added contact.
    """

    links: tuple[str, ...]
    count: IntArray
    tested: BoolArray
    chi2: FloatArray
    hyp_links: IntArray
    hyp_chi2: FloatArray
    hyp_force: FloatArray
    hyp_point_world: FloatArray
    hyp_point_link: FloatArray
    hyp_separable: BoolArray
    penalty: float = 0.0

    def __len__(self) -> int:
        return int(self.count.shape[0])

    @property
    def max_contacts(self) -> int:
        """K."""
        return int(self.chi2.shape[1]) - 1


def single_contacts(located: LocateResult, max_contacts: int = 1,
                    chi2: FloatArray | None = None, penalty: float = 0.0) -> Contacts:
    """The ``Contacts`` of no search: ``count`` 1 where ``located.best`` ≥ 0, else 0; P = 0.

    ``chi2 (N, K+1)``: the χ² columns to carry (NaN where None)."""
    n = len(located)
    k = max_contacts
    count = (np.asarray(located.best) >= 0).astype(np.int64)
    table = np.full((n, k + 1), np.nan) if chi2 is None else np.asarray(chi2, dtype=float)
    return Contacts(tuple(located.links), count, np.zeros(n, dtype=bool), table,
                    np.full((n, 0, k), -1, dtype=np.int64), np.full((n, 0), np.nan),
                    np.full((n, 0, k, 3), np.nan), np.full((n, 0, k, 3), np.nan),
                    np.full((n, 0, k, 3), np.nan), np.zeros((n, 0), dtype=bool),
                    float(penalty))


CHUNK = 128
"""Tested samples searched at once (memory ∝ chunk · (6L)² for the Gram matrices)."""


class Weights(NamedTuple):
    """The rows' whitener ``W (nv, nv)`` (``WᵀW`` the relative precision ``locate`` fits
    with) and the noise unit [N·m] a weighted square is divided by to be a χ²."""

    whitener: FloatArray
    unit: float


def row_weights(delta_E: FloatArray, force_world: FloatArray, locate: LocateParams,
                noise: NoiseModel | None) -> Weights:
    """``locate``'s own weights (``weights="covariance"``: ``covariance_weights``; else the
    diagonal ``row_scales_all``). The unit is 1 N·m where ``locate``'s is unknown (uniform
    weights, an exact residual)."""
    weights = (covariance_weights(delta_E, force_world, locate, noise)
               if locate.weights == "covariance" else None)
    if weights is not None:
        factor = np.linalg.cholesky(weights.precision)  # P = C Cᵀ, W = Cᵀ
        return Weights(np.ascontiguousarray(factor.T), weights.unit)
    scale = row_scales_all(delta_E, force_world, locate)
    unit = row_unit(delta_E, force_world, locate) if locate.weights != "uniform" else np.nan
    return Weights(np.diag(1.0 / scale), float(unit) if np.isfinite(unit) else 1.0)


def single_chi2(located: LocateResult, unit: float) -> FloatArray:
    """``(N, L)`` χ² of each link's single point force: ``(e1/u)² + (gap/σ_g)²`` (NaN where
    not located)."""
    return np.asarray((located.e1 / unit) ** 2 + (located.gap / located.geometry_sigma) ** 2)


def run_contacts(robot: RobotModel, q: FloatArray, delta_E: FloatArray, force_world: FloatArray,
                 located: LocateResult, params: ContactsParams, locate: LocateParams,
                 noise: NoiseModel | None = None, t: FloatArray | None = None,
                 state_terms: StateTerms | None = None, reference: bool = False) -> Contacts:
    """``contacts`` on N samples (see the module docstring): ``q (N, nq)``, ``delta_E (N, nv)``
    [N, N·m], ``force_world (N, 3)`` [N] world, ``located`` the ``locate`` result of the same
    samples with ``locate`` its parameters, ``noise`` the wrench stage's noise model.

    ``state_terms``: the run's frame terms of ``q`` (``dynamics.StateTerms``): the search
    reads their Jacobians, the ones ``locate`` used, instead of computing its own.

    No search (the single selection, P = 0) with ``max_contacts = 1``, with ``locate``'s
    ``line="paper"`` or a foot without an F/T sensor (one contact only there).

    The single fit's χ² (columns 0 and 1, ``single_chi2``) come from one compiled pass over
    the samples (``_single_fit``); ``reference``: from numpy (a whitening product, the
    per-link χ² and their ``nanmin``), the reference it is tested against."""
    k_max = params.max_contacts
    if k_max == 1 or locate.line != "wrench" or unsensed_contacts(robot):
        return single_contacts(located, k_max, penalty=params.penalty)
    delta_E = np.asarray(delta_E, dtype=float)
    force_world = np.asarray(force_world, dtype=float)
    n = len(delta_E)
    if len(located) != n or force_world.shape != (n, 3) or len(q) != n:
        raise PipelineError(f"contacts: delta_E {delta_E.shape}, force_world "
                            f"{force_world.shape}, q {np.shape(q)} and locate ({len(located)} "
                            "samples) disagree on samples")
    weights = row_weights(delta_E, force_world, locate, noise)
    W, unit = weights
    chi2 = np.full((n, k_max + 1), np.nan)
    located_mask = np.asarray(located.best) >= 0
    if reference:
        finite = np.all(np.isfinite(delta_E), axis=1)
        white = np.where(finite[:, None], delta_E, 0.0) @ W.T
        chi2[:, 0] = np.where(finite, np.sum(white * white, axis=1) / unit**2, np.nan)
        per_link = single_chi2(located, unit)
        chi2[located_mask, 1] = np.nanmin(per_link[located_mask], axis=1)
    else:
        per_link = np.empty(located.e1.shape)
        W = np.ascontiguousarray(W, dtype=float)
        _single_fit(np.ascontiguousarray(delta_E), W, not np.tril(W, -1).any(), float(unit),
                    np.ascontiguousarray(located.e1, dtype=float),
                    np.ascontiguousarray(located.gap, dtype=float),
                    np.ascontiguousarray(located.geometry_sigma, dtype=float),
                    np.ascontiguousarray(located_mask), chi2, per_link)
    tested = _lasting(located_mask & (chi2[:, 1] > params.test_chi2), t, params.min_tested_s)
    p_keep = params.hypotheses
    hyp_links = np.full((n, p_keep, k_max), -1, dtype=np.int64)
    hyp_chi2 = np.full((n, p_keep), np.nan)
    hyp_force = np.full((n, p_keep, k_max, 3), np.nan)
    hyp_world = np.full((n, p_keep, k_max, 3), np.nan)
    hyp_link_points = np.full((n, p_keep, k_max, 3), np.nan)
    hyp_separable = np.zeros((n, p_keep), dtype=bool)
    links = tuple(located.links)
    chosen = np.flatnonzero(tested)
    if len(chosen):  # no sample searched (a single push): every hypothesis row stays unused
        _search_tested(robot, q, delta_E, located, params, locate, W, unit, per_link, chi2,
                       chosen, (hyp_links, hyp_chi2, hyp_force, hyp_world, hyp_link_points,
                                hyp_separable), state_terms)
    if reference:
        chi2 = np.where(np.isfinite(chi2), chi2, np.nan)
        scores = chi2[:, 1:] + params.penalty * np.arange(1, k_max + 1)
        scores = np.where(np.isfinite(scores), scores, np.inf)
        count = np.where(located_mask, 1 + np.argmin(scores, axis=1), 0).astype(np.int64)
    else:
        count = np.zeros(n, dtype=np.int64)
        _select_count(chi2, float(params.penalty), np.ascontiguousarray(located_mask), count)
    return Contacts(links, count, tested, chi2, hyp_links, hyp_chi2, hyp_force, hyp_world,
                    hyp_link_points, hyp_separable, float(params.penalty))


_WHITE_BLOCK = 128
"""Samples whitened side by side in ``_single_fit``."""


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _single_fit(delta_E: FloatArray, W: FloatArray, upper: bool, unit: float, e1: FloatArray,
                gap: FloatArray, sigma: FloatArray, located: BoolArray, chi2: FloatArray,
                per_link: FloatArray) -> None:
    """``run_contacts``' single-fit columns (compiled), sample by sample: ``chi2[:, 0]`` the
    whitened ``|W δE|² / unit²`` (NaN: a non-finite row), ``per_link (N, L)``
    (``single_chi2``) and, at the ``located (N,)`` samples, their smallest in ``chi2[:, 1]``
    (NaN: none). ``upper``: ``W (nv, nv)`` is upper triangular (its zeros are skipped)."""
    n, nv = delta_E.shape
    n_links = e1.shape[1]
    unit_squared = unit**2
    # |W δE|² over a block of samples side by side (the samples innermost: independent sums,
    # each row's in the order of c, then the rows' squares in the order of r)
    block = _WHITE_BLOCK
    values = np.empty((nv, block))  # the block's δE, transposed (0: a non-finite sample)
    finite = np.empty(block, dtype=np.bool_)
    row = np.empty(block)
    total = np.empty(block)
    for start in range(0, n, block):
        m = min(block, n - start)
        for i in range(m):
            finite[i] = True
            for c in range(nv):
                if not np.isfinite(delta_E[start + i, c]):
                    finite[i] = False
                    break
        for c in range(nv):
            for i in range(m):
                values[c, i] = delta_E[start + i, c] if finite[i] else 0.0
        total[:m] = 0.0
        for r in range(nv):
            row[:m] = 0.0
            for c in range(r if upper else 0, nv):
                weight = W[r, c]
                for i in range(m):
                    row[i] += weight * values[c, i]
            for i in range(m):
                total[i] += row[i] * row[i]
        for i in range(m):
            chi2[start + i, 0] = total[i] / unit_squared if finite[i] else np.nan
    for i in range(n):
        for j in range(n_links):
            torque = e1[i, j] / unit
            surface = gap[i, j] / sigma[j]
            per_link[i, j] = torque * torque + surface * surface
        if located[i]:
            smallest = np.nan
            for j in range(n_links):
                value = per_link[i, j]
                if value == value and not smallest <= value:  # np.nanmin: NaN skipped
                    smallest = value
            chi2[i, 1] = smallest


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _select_count(chi2: FloatArray, penalty: float, located: BoolArray, count: IntArray
                  ) -> None:
    """``run_contacts``' model selection (compiled): ``chi2 (N, K+1)``'s infinities made NaN
    in place, and at the ``located (N,)`` samples ``count (N,)`` the K' ∈ 1..K of smallest
    ``χ²_K' + K'·penalty`` (the first of ties; 1 when none is finite)."""
    n, columns = chi2.shape
    for i in range(n):
        best, best_score = 0, np.inf
        for k in range(columns):
            value = chi2[i, k]
            if not np.isfinite(value):
                chi2[i, k] = np.nan
            elif k >= 1:
                score = value + penalty * float(k)
                if np.isfinite(score) and score < best_score:
                    best, best_score = k - 1, score
        if located[i]:
            count[i] = 1 + best


def _search_tested(robot: RobotModel, q: FloatArray, delta_E: FloatArray,
                   located: LocateResult, params: ContactsParams, locate: LocateParams,
                   W: FloatArray, unit: float, per_link: FloatArray, chi2: FloatArray,
                   chosen: IntArray, hypotheses: tuple[Any, ...],
                   state_terms: StateTerms | None) -> None:
    """The search of the tested samples ``chosen``, in chunks: their χ² columns 2..K of
    ``chi2`` and their rows of the six ``hypotheses`` arrays (``run_contacts``' ``hyp_*``)
    filled, unused rows −1 / NaN. ``state_terms``: the run's frame terms of ``q``, whose
    Jacobians ``locate`` used (none: one Pinocchio loop per chunk here)."""
    hyp_links, hyp_chi2, hyp_force, hyp_world, hyp_link_points, hyp_separable = hypotheses
    k_max, p_keep = params.max_contacts, params.hypotheses
    links = tuple(located.links)
    geometries = [robot.geometry[name] for name in links]
    trees = [vertex_tree(g) for g in geometries] if locate.geometry == "mesh" else None
    ellipsoids = EllipsoidStack.of([g.ellipsoid for g in geometries])
    q = np.asarray(q)
    J_all = state_terms.check(robot, q).world_jacobian() if state_terms is not None else None
    support = link_support(robot, links)
    for start in range(0, len(chosen), CHUNK):
        idx = chosen[start: start + CHUNK]
        if J_all is None:
            kin = kinematics(robot, q[idx], links)
        else:
            R, p = link_poses(robot, q[idx], links)
            kin = Kinematics(J_all[idx], support, R, p)
        system = multi.design(kin.J_world, kin.support, delta_E[idx], kin.p_world_link, W)
        found = [_search(system, per_link[idx], size, params, unit, kin, geometries, locate,
                         trees, located.geometry_sigma, k_max, ellipsoids, chi2[idx, 1])
                 for size in range(2, k_max + 1)]
        for size, result in zip(range(2, k_max + 1), found, strict=True):
            chi2[idx, size] = np.min(result.chi2, axis=1)
        # the ratio test: a count k needs its χ² lowered, from k − 1, by ratio × what is
        # left; the hypotheses of a count that fails it are dropped before the P best are
        # kept (a sample whose every count ≥ 2 fails looks unsearched to track)
        for size in range(2, k_max + 1):
            with np.errstate(invalid="ignore"):  # inf − inf: a count already dropped
                failed = ~(chi2[idx, size - 1] - chi2[idx, size]
                           >= params.ratio * chi2[idx, size])
            chi2[idx[failed], size:] = np.inf
            for later in found[size - 2:]:
                later.chi2[failed] = np.inf
        merged = _Found(*(np.concatenate([getattr(r, f) for r in found], axis=1)
                          for f in _Found._fields))
        score = merged.chi2 + params.penalty * np.sum(merged.links >= 0, axis=2)
        order = np.argsort(score, axis=1, kind="stable")[:, :p_keep]
        take = min(p_keep, order.shape[1])
        rows = np.arange(len(idx))[:, None]
        hyp_links[idx, :take] = merged.links[rows, order]
        hyp_chi2[idx, :take] = merged.chi2[rows, order]
        hyp_force[idx, :take] = merged.force[rows, order]
        hyp_world[idx, :take] = merged.point_world[rows, order]
        hyp_link_points[idx, :take] = merged.point_link[rows, order]
        hyp_separable[idx, :take] = merged.condition[rows, order] < params.condition
    # rows left unused (fewer hypotheses than P, or dropped): −1 links, NaN values
    unused = ~np.isfinite(hyp_chi2)
    hyp_links[unused] = -1
    hyp_separable[unused] = False
    hyp_chi2[unused] = np.nan
    for values in (hyp_force, hyp_world, hyp_link_points):
        values[unused] = np.nan


def _lasting(flags: BoolArray, t: FloatArray | None, duration: float) -> BoolArray:
    """``flags (N,)`` without the runs of True that last less than ``duration`` [s] at the
    sample times ``t (N,)`` [s] (first to last sample; ``t`` None: all kept)."""
    if t is None or duration <= 0.0 or not flags.any():
        return flags
    t = np.asarray(t, dtype=float)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], flags.astype(np.int8), [0]])))
    out = flags.copy()
    for start, stop in zip(edges[0::2], edges[1::2], strict=True):
        if t[stop - 1] - t[start] < duration:
            out[start:stop] = False
    return out


class _Found(NamedTuple):
    """Every searched hypothesis of one size for a chunk of samples, padded to ``k_max``
    contacts, strongest first: ``links (n, H, K)``, ``chi2 (n, H)`` (inf: dropped),
    ``force``, ``point_world``, ``point_link (n, H, K, 3)``."""

    links: IntArray
    chi2: FloatArray
    force: FloatArray
    point_world: FloatArray
    point_link: FloatArray
    condition: FloatArray


def _search(system: multi.Design, per_link: FloatArray, size: int, params: ContactsParams,
            unit: float, kin: Kinematics, geometries: list[LinkGeometry],
            locate: LocateParams, trees: list[Any] | None, sigma: FloatArray,
            k_max: int, ellipsoids: EllipsoidStack, single: FloatArray) -> _Found:
    """The hypotheses of ``size`` contacts of a chunk: candidates, joint fits, points, χ².

    ``single (n,)``: each sample's single-contact χ². The linear relaxation screens the
    samples: one whose best relaxed hypothesis does not pass the penalty and ratio tests
    against ``single`` (to first order a lower bound of what the point forces reach) is not
    fitted further
    (every hypothesis dropped)."""
    hyp = multi.candidate_hypotheses(
        per_link, size, params.candidates if size == 2 else params.triple_candidates)
    dropped = hyp[..., 0] < 0
    safe = np.where(dropped[..., None], np.arange(size), hyp)
    # the screen: the linear wrench fit (a relaxation of the point forces) of every hypothesis,
    # the ``refine`` best of it fitted as point forces
    linear = multi.fit_hypotheses(system, safe)
    screen = np.where(dropped, np.inf, linear.chi2_wrench + linear.couple)
    best = np.min(screen, axis=1) / unit**2
    gain = single - best
    hopeful = (gain >= params.penalty) & (gain >= params.ratio * best)
    n_all, n_keep = len(screen), min(params.refine, screen.shape[1])
    found = _Found(np.full((n_all, n_keep, k_max), -1, dtype=np.int64),
                   np.full((n_all, n_keep), np.inf), np.full((n_all, n_keep, k_max, 3), np.nan),
                   np.full((n_all, n_keep, k_max, 3), np.nan),
                   np.full((n_all, n_keep, k_max, 3), np.nan), np.full((n_all, n_keep), np.inf))
    go = np.flatnonzero(hopeful)
    if go.size == 0:
        return found
    # only the hopeful samples are fitted as point forces
    system = multi.Design(system.gram[go], system.b[go], system.base[go])
    kin = Kinematics(kin.J_world[go], kin.support, kin.R_world_link[go], kin.p_world_link[go])
    linear = multi.Fits(*(v[go] for v in linear))
    screen, dropped, safe = screen[go], dropped[go], safe[go]
    keep = np.argsort(screen, axis=1, kind="stable")[:, :params.refine]
    dropped = np.take_along_axis(dropped, keep, axis=1)
    safe = np.take_along_axis(safe, keep[..., None], axis=1)
    chosen = multi.Fits(*(np.take_along_axis(v, keep.reshape(keep.shape + (1,) * (v.ndim - 2)),
                                             axis=1) for v in linear))
    fits = multi.fit_point_forces(system, safe, kin.R_world_link, ellipsoids, sigma, unit,
                                  chosen)
    points = multi.contact_points(fits.force, fits.moment, safe, kin.R_world_link,
                                  kin.p_world_link, geometries, locate.geometry, locate.contact,
                                  trees)
    gap_chi2 = np.sum((points.gap / sigma[safe]) ** 2, axis=2)
    line_point = kin.p_world_link[np.arange(len(safe))[:, None, None], safe] + fits.offset
    occlusion_chi2 = np.sum(np.nan_to_num(multi.occlusion_chi2(
        line_point, fits.force, safe, kin.R_world_link, kin.p_world_link, ellipsoids, sigma)),
        axis=2)
    chi2 = fits.chi2_wrench / unit**2 + gap_chi2 + (occlusion_chi2 if params.occlusion else 0.0)
    chi2 = np.where(dropped | ~np.isfinite(chi2), np.inf, chi2)
    # contacts strongest first
    strength = np.linalg.norm(fits.force, axis=-1)
    order = np.argsort(-strength, axis=2, kind="stable")
    n, n_hyp = chi2.shape
    pad = k_max - size
    links = np.take_along_axis(safe, order, axis=2)
    links = np.where(dropped[..., None], -1, links)

    def arrange(values: FloatArray) -> FloatArray:
        ordered = np.take_along_axis(values, order[..., None], axis=2)
        return np.concatenate([ordered, np.full((n, n_hyp, pad, 3), np.nan)], axis=2)

    part = _Found(np.concatenate([links, np.full((n, n_hyp, pad), -1)], axis=2).astype(np.int64),
                  chi2, arrange(fits.force), arrange(points.point_world),
                  arrange(points.point_link), fits.condition)
    for whole, values in zip(found, part, strict=True):
        whole[go] = values
    return found
