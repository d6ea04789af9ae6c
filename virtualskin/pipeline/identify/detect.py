"""Payload segments of a log: when a rigid load comes and goes, from the residual's world-vertical force.

The residual δE on the floating base's rows is the total external wrench in the base frame
(Eq. 4: the base's translation rows of any ``J_Pᵀ`` are ``R_world_baseᵀ``), so
``world_load`` rotates its force part to the world frame. A payload fixed on the robot pulls
it down by its weight for as long as it is carried (its generalized force ``J_Lᵀ Y_L π`` is
−δE: the load is ``m (g − a_c)``), plus its small inertial terms; a push is short and often
horizontal. ``detect_segments`` (docs/identify.md, "Finding payload segments"):

1. **Levels.** The downward load ``d = −F_z`` [N], low-passed (``lowpass_hz``) and decimated
   (``rate_hz``), is fitted by a piecewise-constant function: optimal partitioning with
   pieces of at least ``min_piece_s`` and a penalty per change equal to the squared-error
   gain of a step of ``min_step / 2`` between two such pieces. Adjacent pieces whose levels
   differ by less than ``min_step`` are merged. Pieces shorter than ``min_duration_s``
   (``min_end_s`` at the log's two ends) are not levels (a push, a ramp); the levels around
   them are merged again if they agree.
2. **Free level.** The lowest level is the payload-free one, unless its untared load is at
   least ``untared_min_kg`` g: the robot's own model error is a constant of either sign
   and a few newtons on a calibrated robot, so only a level above that threshold says that
   a payload was there from the log's start to its end.
3. **Segments.** Runs of levels at least ``min_step`` above the free level; a level change
   inside a run is a ``change`` (two payloads overlap). Each transition's midpoint is where
   the load (low-passed at ``transition_lowpass_hz``) crosses half-way between the two
   levels, the crossing nearest the fitted change. A segment shorter than
   ``min_duration_s``, whose load (at ``transition_lowpass_hz``) stays above half its lowest
   level on less than ``persistence`` of its steady samples, or whose mean load change points
   further than ``max_angle_deg`` from straight down is no payload: its levels are dropped
   and the fit is redone.
4. **Transients and the free mask.** The load less the levels (a step function changing at
   the transition midpoints; zero within ``guard_s`` of a transition), low-passed at
   ``transient_lowpass_hz``, goes through ``track``'s hysteresis (``contact_hysteresis``)
   on its magnitude: the transient contacts; each level is then taken again without them
   (``TRANSIENT_PASSES``). The free samples are those outside every segment widened by
   ``guard_s`` and every transient widened by ``transient_guard_s``.

Feet without an F/T sensor (``series.sample_nuisance``, docs/identify.md, "Stock robots (no
foot F/T)"): the load is the base wrench fitted jointly with the feet's wrenches per sample,
read through the stance legs' joint torques; the drives' friction in those torques is fitted
on the free samples and taken off (``BIAS_PASSES``), and the samples where the legs stand
still (``still_rad_s``: stiction) are not read.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from virtualskin.errors import PipelineError
from virtualskin.models import conventions as cv
from virtualskin.models.conventions import BoolArray, FloatArray, IntArray
from virtualskin.pipeline.identify.filters import lowpass
from virtualskin.pipeline.identify.series import ResidualSeries
from virtualskin.pipeline.stages import feet as feet_model
from virtualskin.pipeline.stages.track import TrackParams, angle_from_down, contact_hysteresis, true_runs

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel

G = float(-cv.GRAVITY_WORLD[2])
"""Standard gravity [m/s²] (the thresholds in kg are these many newtons per kg)."""
MAX_FIT_POINTS = 4000
"""The piecewise-constant fit runs on at most this many points (quadratic cost): a long log
is decimated further than ``rate_hz``."""
BASE_RCOND = 1e-8
"""Directions of the base wrench that the per-sample columns absorb to within this share
(``base_wrench``'s eigenvalues of ``Eᵀ P⊥ E``) are not fitted (minimum norm)."""
LOAD_BIAS_PREFIXES = ("friction.",)
"""The constant-bias columns (``series.nuisance_names`` prefixes) fitted out of the load read
through the legs: the drives' friction. The accelerometer's columns are left out: read as
load they are nearly constant, and with the constant force beside them the fit on a short
free stretch diverges (hundreds of N on the pickup log)."""
MIN_BIAS_FREE_S = 4.0
"""[s] A detection with fewer free seconds than this does not refit the biases."""
BIAS_PASSES = 3
"""With unsensed feet, the constant biases' part of the load is fitted on the previous
detection's free samples (every sample first) and the detection redone, at most this many
times (``detect_segments``)."""
TRANSIENT_PASSES = 3
"""Transients are found on the load less its levels, the levels then taken again without the
transients' samples, this many times (many pushes would otherwise move a level)."""


@dataclass(frozen=True)
class DetectParams:
    """Thresholds of ``detect_segments`` (module docstring; docs/identify.md).

    ``min_step_kg`` [kg]: smallest payload, as a step of the downward load of
    ``min_step_kg`` × g [N]; ``min_duration_s`` [s]: shortest payload segment (and shortest
    level: anything shorter is a transient); ``max_angle_deg`` [deg]: largest angle from
    straight down of a segment's mean load change; ``persistence``: smallest share of a
    segment's steady samples whose load stays above half its lowest level;
    ``untared_min_kg`` [kg]: untared load of the lowest level from which a payload counts as
    present for the whole log;
    ``lowpass_hz`` [Hz]: low-pass of the load for the level fit; ``rate_hz`` [Hz]: rate of
    the level fit; ``min_piece_s`` [s]: shortest piece of the level fit; ``min_end_s`` [s]:
    shortest level at the log's start or end (elsewhere: ``min_duration_s``);
    ``transition_lowpass_hz`` [Hz]: low-pass of the load for the midpoints;
    ``search_s`` [s]: how far from the fitted change a midpoint is searched; ``guard_s`` [s]:
    half-width of a transition (half the ramp plus the filters), out of the steady parts
    and of the free samples; ``transient_on_n``, ``transient_off_n`` [N], ``transient_min_on_s``,
    ``transient_min_off_s`` [s]: the hysteresis of the transients (``track``'s rule) on the
    load less its levels low-passed at ``transient_lowpass_hz`` [Hz]; ``transient_guard_s``
    [s]: the widening of a transient, out of the free samples; ``still_rad_s`` [rad/s]: with
    unsensed feet, the RMS joint speed of the stance legs (low-passed at
    ``transition_lowpass_hz``) below which the load read through them is not read (the
    drives' stiction holds any torque up to their Coulomb level).
    """

    min_step_kg: float = 0.5
    min_duration_s: float = 4.0
    max_angle_deg: float = 30.0
    persistence: float = 0.9
    untared_min_kg: float = 2.0
    lowpass_hz: float = 1.0
    rate_hz: float = 10.0
    min_piece_s: float = 1.0
    min_end_s: float = 2.0
    transition_lowpass_hz: float = 2.0
    search_s: float = 1.5
    guard_s: float = 0.6
    transient_on_n: float = 8.0
    transient_off_n: float = 5.0
    transient_min_on_s: float = 0.1
    transient_min_off_s: float = 0.2
    transient_lowpass_hz: float = 2.0
    transient_guard_s: float = 0.3
    still_rad_s: float = 0.05

    def __post_init__(self) -> None:
        for name in ("min_step_kg", "min_duration_s", "lowpass_hz", "rate_hz", "min_piece_s", "min_end_s",
                     "transition_lowpass_hz", "search_s", "transient_lowpass_hz"):
            if not getattr(self, name) > 0:
                raise PipelineError(f"detection {name} must be > 0, got {getattr(self, name)}")
        for name in ("guard_s", "transient_guard_s", "untared_min_kg", "still_rad_s"):
            if not getattr(self, name) >= 0:
                raise PipelineError(f"detection {name} must be >= 0, got {getattr(self, name)}")
        if not 0 < self.persistence <= 1:
            raise PipelineError(f"detection persistence must be in (0, 1], got {self.persistence}")
        if not 0 < self.max_angle_deg <= 90:
            raise PipelineError(f"detection max_angle_deg must be in (0, 90], got {self.max_angle_deg}")
        if self.min_piece_s > self.min_duration_s:
            raise PipelineError(f"detection min_piece_s ({self.min_piece_s} s) must not exceed "
                                f"min_duration_s ({self.min_duration_s} s)")
        self.hysteresis()  # checks the transient thresholds

    @property
    def min_step_n(self) -> float:
        """The smallest payload step of the downward load [N]."""
        return self.min_step_kg * G

    def hysteresis(self) -> TrackParams:
        """The transients' contact rule as ``track``'s parameters."""
        return TrackParams(on_threshold_n=self.transient_on_n, off_threshold_n=self.transient_off_n,
                           min_on_s=self.transient_min_on_s, min_off_s=self.transient_min_off_s)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Segment:
    """One payload segment.

    ``start``, ``end`` [s, dataset time]: the transitions' midpoints, or the log's first /
    last sample when ``open_start`` / ``open_end``; ``i0``, ``i1``: sample indices of the
    segment's steady part (``i1`` exclusive: ``slice(i0, i1)``), ``guard_s`` inside the
    transitions; ``load_n`` [N]: mean downward world load over the steady part less the free
    level (about m·g); ``changes`` [s]: midpoints of level changes inside the segment
    (non-empty: two payloads overlap).
    """

    start: float
    end: float
    i0: int
    i1: int
    open_start: bool
    open_end: bool
    load_n: float
    changes: tuple[float, ...] = ()

    @property
    def mass_kg(self) -> float:
        """``load_n`` / g [kg]: the payload's mass as its weight says."""
        return self.load_n / G


@dataclass(frozen=True)
class Detection:
    """What ``detect_segments`` found: ``segments`` in time order; ``free`` (N,): samples usable
    as a payload-free baseline; ``transient``: ``(start, stop)`` sample spans (stop exclusive)
    of transient contacts; ``free_level_n`` [N]: the untared downward load of the free level;
    ``free_untared`` False when even the lowest level is a payload (``untared_min_kg``)."""

    segments: tuple[Segment, ...]
    free: BoolArray
    transient: tuple[tuple[int, int], ...]
    free_level_n: float = math.nan
    free_untared: bool = True


def world_load(robot: RobotModel, series: ResidualSeries) -> FloatArray:
    """The external force (N, 3) [N, world frame] that the residual implies: ``R_world_base``
    times the force of the base wrench ``w`` (``series.q``'s base quaternion, x y z w).

    Every foot sensed (``series.sample_nuisance`` None): ``w`` is the base's rows of δE.
    Otherwise the unsensed stance feet's wrenches are unknowns free at every sample
    (``sample_nuisance``: their columns ``U``), fitted jointly with ``w`` on the base's six
    columns ``E``: ``[w, f] = argmin |δE − E w − U f|²``, so ``w = (Eᵀ P⊥ E)⁺ Eᵀ P⊥ δE`` with
    ``P⊥`` the projector off ``U`` (``base_wrench_map``). The base and leg rows then read the
    total external wrench through the stance legs' joint torques (the feet's six unknowns
    each are pinned by the leg's six joints).
    """
    q, residual = _checked(robot, series)
    if series.sample_nuisance is None:
        return _to_world(q, residual[:, 0:3])
    gain = base_wrench_map(np.asarray(series.sample_nuisance, dtype=float))
    return _to_world(q, np.einsum("nij,nj->ni", gain[:, 0:3], residual))


def bias_loads(robot: RobotModel, series: ResidualSeries) -> tuple[FloatArray, FloatArray]:
    """``world_load`` (N, 3) and the same of each of the series' constant-bias columns
    (``series.nuisance``): (N, 3, n_b) [N per unit bias, world frame], (N, 3, 0) without
    them; the per-sample fit of the feet computed once for both."""
    q, residual = _checked(robot, series)
    n_b = 0 if series.nuisance is None else series.nuisance.shape[2]
    nuisance = np.asarray(series.nuisance, dtype=float) if n_b else np.zeros((len(q), robot.nv, 0))
    if series.sample_nuisance is None:
        force, columns = residual[:, 0:3], nuisance[:, 0:3, :]
    else:
        gain = base_wrench_map(np.asarray(series.sample_nuisance, dtype=float))[:, 0:3]
        force = np.einsum("nij,nj->ni", gain, residual)
        columns = np.einsum("nij,njk->nik", gain, nuisance)
    R_world_base = cv.quat_wxyz_to_matrix(cv.quat_xyzw_to_wxyz(q[:, 3:7]))
    world = np.asarray(np.einsum("nij,njk->nik", R_world_base, columns))
    return _to_world(q, force), world


def _checked(robot: RobotModel, series: ResidualSeries) -> tuple[FloatArray, FloatArray]:
    q = np.asarray(series.q, dtype=float)
    residual = np.asarray(series.residual, dtype=float)
    if q.ndim != 2 or q.shape[1] != robot.nq or residual.shape != (q.shape[0], robot.nv):
        raise PipelineError(f"the series must hold q (N, {robot.nq}) and residual (N, {robot.nv}); "
                            f"got {q.shape} and {residual.shape}")
    return q, residual


def _to_world(q: FloatArray, force: FloatArray) -> FloatArray:
    R_world_base = cv.quat_wxyz_to_matrix(cv.quat_xyzw_to_wxyz(q[:, 3:7]))
    return np.asarray(np.einsum("nij,nj->ni", R_world_base, force))


def base_wrench_map(columns: FloatArray) -> FloatArray:
    """The map ``G`` (N, 6, nv) from a residual to the floating base's wrench ``w = G r``
    [N, N·m; base frame, Pinocchio's order] fitted per sample jointly with unknowns on
    ``columns`` (N, nv, k): the least squares of ``r ≈ E w + columns f``, ``E`` the base's six
    rows (``world_load``); the minimum-norm ``w`` where the columns absorb part of the base's
    rows (``BASE_RCOND``)."""
    columns = np.asarray(columns, dtype=float)
    if columns.ndim != 3 or columns.shape[1] < 6:
        raise PipelineError(f"the per-sample columns must be (N, nv, k), got {columns.shape}")
    basis = feet_model.foot_basis(columns)
    base = basis[:, 0:6, :]
    complement = -np.einsum("nim,njm->nij", base, basis)  # rows 0..5 of P⊥ = I − Q Qᵀ
    complement[:, :, 0:6] += np.eye(6)[None]
    normal = complement[:, :, 0:6]  # Eᵀ P⊥ E
    inverse = np.linalg.pinv(normal, rcond=BASE_RCOND, hermitian=True)
    return np.asarray(np.einsum("nij,njk->nik", inverse, complement))


# --------------------------------------------------------------------------- level fit
def piecewise_constant(y: FloatArray, min_len: int, penalty: float) -> list[tuple[int, int]]:
    """Optimal partition of ``y`` (n,) into pieces ``(lo, hi)`` (hi exclusive) of at least
    ``min_len`` samples minimizing the squared error about each piece's mean plus
    ``penalty`` per piece (exact dynamic programming, O(n²))."""
    y = np.asarray(y, dtype=float)
    n = len(y)
    min_len = max(1, int(min_len))
    if n < 2 * min_len:
        return [(0, n)]
    s1 = np.concatenate([[0.0], np.cumsum(y)])
    s2 = np.concatenate([[0.0], np.cumsum(y * y)])
    best = np.full(n + 1, np.inf)
    best[0] = 0.0
    back = np.zeros(n + 1, dtype=np.int64)
    for j in range(min_len, n + 1):
        i = np.arange(0, j - min_len + 1)
        width = j - i
        cost = best[i] + (s2[j] - s2[i]) - (s1[j] - s1[i]) ** 2 / width + penalty
        k = int(np.argmin(cost))
        best[j], back[j] = cost[k], i[k]
    bounds = [n]
    while bounds[-1] > 0:
        bounds.append(int(back[bounds[-1]]))
    bounds.reverse()
    return list(itertools.pairwise(bounds))


def merge_close(pieces: list[list[tuple[int, int]]], y: FloatArray, min_step: float
                ) -> list[list[tuple[int, int]]]:
    """Groups of pieces (each group one level: the mean of ``y`` over its pieces), adjacent
    groups merged, closest first, while their levels differ by less than ``min_step``."""
    groups = [list(g) for g in pieces]

    def level(group: list[tuple[int, int]]) -> float:
        return float(np.mean(np.concatenate([y[lo:hi] for lo, hi in group])))

    while len(groups) > 1:
        levels = [level(g) for g in groups]
        gaps = np.abs(np.diff(levels))
        k = int(np.argmin(gaps))
        if gaps[k] >= min_step:
            break
        groups[k: k + 2] = [groups[k] + groups[k + 1]]
    return groups


def _crossing(t: FloatArray, y: FloatArray, level: float, lo: int, hi: int, centre: float) -> float:
    """The time [s] in ``t[lo:hi]`` where ``y`` crosses ``level`` nearest ``centre``
    (linear interpolation); ``centre`` if it never does."""
    seg = y[lo:hi] - level
    sign = np.signbit(seg)
    k = np.flatnonzero(sign[1:] != sign[:-1])
    if k.size == 0:
        return float(centre)
    a, b = seg[k], seg[k + 1]
    times = t[lo + k] + (t[lo + k + 1] - t[lo + k]) * a / (a - b)
    return float(times[np.argmin(np.abs(times - centre))])


# --------------------------------------------------------------------------- detection
@dataclass(frozen=True)
class _Loads:
    """The world load of one series as the steps read it: ``t`` (N,) [s]; ``smooth`` (N, 3)
    low-passed at ``lowpass_hz``; ``fine`` (N,) the downward load low-passed at
    ``transition_lowpass_hz``; ``quick`` (N, 3) low-passed at ``transient_lowpass_hz``;
    ``grid`` the samples of the level fit, ``y`` the downward ``smooth`` on them [N] and
    ``dt_grid`` their period [s]."""

    t: FloatArray
    smooth: FloatArray
    fine: FloatArray
    quick: FloatArray
    grid: IntArray
    y: FloatArray
    dt_grid: float


def detect_segments(robot: RobotModel, series: ResidualSeries,
                    params: DetectParams | None = None, *, load: FloatArray | None = None) -> Detection:
    """Payload segments, transient contacts and free samples of ``series`` (module docstring).

    Works on whatever residual it is given (untared, or corrected for the robot's own model
    errors). ``params``: ``DetectParams()`` when None. ``load``: the external force (N, 3)
    [N, world frame] to read; None: ``world_load(robot, series)`` (the base rows, with the
    unsensed feet's wrenches fitted out when the series carries their columns).
    """
    params = params or DetectParams()
    t = np.asarray(series.t, dtype=float)
    n = len(t)
    if n < 3 or not np.all(np.diff(t) > 0):
        raise PipelineError(f"payload detection needs at least 3 samples in increasing time, got {n}")
    if load is not None:
        if np.shape(load) != (n, 3):
            raise PipelineError(f"the load must be (N, 3) = ({n}, 3) [N, world frame], got {np.shape(load)}")
        return _detect_load(t, np.asarray(load, dtype=float), params)
    if series.sample_nuisance is None or series.nuisance is None or not series.nuisance.shape[2]:
        return _detect_load(t, world_load(robot, series), params)
    # Unsensed feet: the load is read through the legs' joint torques, which carry the drives'
    # friction and the other constant biases: fitted on the free samples and taken off.
    raw, columns = bias_loads(robot, series)
    chosen = [k for k, name in enumerate(series.nuisance_names) if name.startswith(LOAD_BIAS_PREFIXES)]
    columns = columns[:, :, chosen]
    dt = float(np.median(np.diff(t)))
    readable = legs_moving(series, params)
    if not np.any(readable):
        readable = np.ones(n, dtype=bool)

    def detect(free: BoolArray) -> Detection:
        return _detect_readable(t, raw - bias_load(raw, columns, free & readable), readable, params)

    free = np.ones(n, dtype=bool)
    detection = detect(free)
    for _ in range(BIAS_PASSES - 1):
        if np.sum(detection.free) * dt < MIN_BIAS_FREE_S or np.array_equal(detection.free, free):
            break
        free = detection.free
        detection = detect(free)
    return detection


def legs_moving(series: ResidualSeries, params: DetectParams) -> BoolArray:
    """The samples (N,) where the joints the unsensed feet's columns reach (the stance legs)
    move: their RMS speed, low-passed at ``transition_lowpass_hz``, at least ``still_rad_s``.
    Every sample without such columns."""
    n = len(series.t)
    if series.sample_nuisance is None:
        return np.ones(n, dtype=bool)
    reach = np.any(np.asarray(series.sample_nuisance) != 0, axis=(0, 2))
    reach[0:6] = False
    if not np.any(reach):
        return np.ones(n, dtype=bool)
    speed = np.sqrt(np.mean(np.asarray(series.v, dtype=float)[:, reach] ** 2, axis=1))
    dt = float(np.median(np.diff(series.t)))
    return np.asarray(lowpass(speed, dt, params.transition_lowpass_hz) >= params.still_rad_s)


def _detect_readable(t: FloatArray, load: FloatArray, readable: BoolArray, params: DetectParams) -> Detection:
    """``_detect_load`` on the ``readable`` samples (N,) alone, its indices mapped back to the
    whole log: the unreadable samples are neither free nor steady (a segment's steady part
    then starts and ends on readable samples), and a transition between two readable
    stretches has its midpoint in the gap, where the load crosses half-way on the straight
    line between them (the attach or detach lies somewhere in the gap)."""
    if np.all(readable):
        return _detect_load(t, load, params)
    index = np.flatnonzero(readable)
    sub = _detect_load(t[index], load[index], params)
    free = np.zeros(len(t), dtype=bool)
    free[index] = sub.free

    def span(lo: int, hi: int) -> tuple[int, int]:
        if hi > lo:
            return int(index[lo]), int(index[hi - 1]) + 1
        at = int(index[min(lo, len(index) - 1)])
        return at, at

    segments = tuple(replace(seg, i0=i0, i1=i1) for seg in sub.segments
                     for i0, i1 in [span(seg.i0, seg.i1)])
    transient = tuple(span(lo, hi) for lo, hi in sub.transient)
    return replace(sub, segments=segments, free=free, transient=transient)


def bias_load(load: FloatArray, columns: FloatArray, free: BoolArray) -> FloatArray:
    """The part (N, 3) of ``load`` (N, 3) [N] that the constant biases explain: the least
    squares of ``load ≈ columns β + c`` on the ``free`` samples (N,), ``columns`` (N, 3, n_b)
    (``bias_loads``), ``c`` a constant force; returns ``columns β + c`` on every sample (the
    accelerometer's columns are nearly constant, so only the sum is determined: the free
    samples then read zero load)."""
    free = np.asarray(free, dtype=bool)
    m = int(np.sum(free))
    design = np.concatenate([columns[free].reshape(3 * m, -1), np.tile(np.eye(3), (m, 1))], axis=1)
    finite = np.all(np.isfinite(design), axis=1) & np.isfinite(load[free].reshape(-1))
    beta = np.linalg.lstsq(design[finite], load[free].reshape(-1)[finite], rcond=None)[0]
    return np.asarray(columns @ beta[:-3] + beta[-3:])


def _detect_load(t: FloatArray, load: FloatArray, params: DetectParams) -> Detection:
    """Steps 1–4 on the external force ``load`` (N, 3) [N, world frame] at times ``t``."""
    n = len(t)
    load = np.nan_to_num(np.asarray(load, dtype=float))
    dt = float(np.median(np.diff(t)))
    stride = max(1, round(1.0 / (dt * params.rate_hz)), math.ceil(n / MAX_FIT_POINTS))
    grid = np.arange(0, n, stride, dtype=np.int64)
    smooth = lowpass(load, dt, params.lowpass_hz)
    loads = _Loads(t, smooth, -lowpass(load[:, 2], dt, params.transition_lowpass_hz),
                   lowpass(load, dt, params.transient_lowpass_hz), grid, -smooth[grid, 2], dt * stride)
    min_len = max(1, round(params.min_piece_s / loads.dt_grid))
    step = params.min_step_n
    # A change pays for itself when it beats a step of step / 2 between two shortest pieces.
    penalty = min_len * (step / 2) ** 2 / 2
    pieces = merge_close([[p] for p in piecewise_constant(loads.y, min_len, penalty)], loads.y, step)
    dropped: set[tuple[int, int]] = set()
    while True:
        outcome = _detect_pass(loads, pieces, dropped, params)
        if isinstance(outcome, Detection):
            return outcome
        dropped |= outcome


def _detect_pass(loads: _Loads, pieces: list[list[tuple[int, int]]], dropped: set[tuple[int, int]],
                 params: DetectParams) -> Detection | set[tuple[int, int]]:
    """Steps 2–4 with the level-fit pieces in ``dropped`` not counted as levels: the
    detection, or the pieces of a rejected segment (to drop, and the pass redone)."""
    t, grid, y = loads.t, loads.grid, loads.y
    n = len(t)
    step = params.min_step_n
    n_grid = len(grid)

    def duration(group: list[tuple[int, int]]) -> float:
        return sum(hi - lo for lo, hi in group) * loads.dt_grid

    kept = []
    for group in pieces:
        group = [p for p in group if p not in dropped]
        at_end = bool(group) and (group[0][0] == 0 or group[-1][1] == n_grid)
        if group and (duration(group) >= params.min_duration_s
                      or (at_end and duration(group) >= params.min_end_s)):
            kept.append(group)
    if not kept:  # nothing lasts: one level over the whole log
        kept = [[(0, n_grid)]]
    runs = [sorted(g) for g in merge_close(kept, y, step)]
    # A run's level is its median: a push within it does not move it.
    levels = np.array([np.median(np.concatenate([y[lo:hi] for lo, hi in g])) for g in runs])
    levels3 = np.array([np.median(np.concatenate([loads.smooth[grid[lo:hi]] for lo, hi in g]), axis=0)
                        for g in runs])
    free_level = float(np.min(levels))
    free_untared = free_level < params.untared_min_kg * G
    loaded = (levels - free_level >= step) if free_untared else np.ones(len(runs), dtype=bool)
    mids = [_midpoint(loads, runs[k], runs[k + 1], 0.5 * (levels[k] + levels[k + 1]), params)
            for k in range(len(runs) - 1)]
    free3 = np.mean(levels3[~loaded], axis=0) if np.any(~loaded) else np.zeros(3)
    segments: list[Segment] = []
    for first, last in true_runs(loaded):
        last -= 1
        open_start, open_end = first == 0, last == len(runs) - 1
        start = float(t[0]) if open_start else mids[first - 1]
        end = float(t[-1]) if open_end else mids[last]
        i0 = 0 if open_start else int(np.searchsorted(t, start + params.guard_s, side="left"))
        i1 = n if open_end else int(np.searchsorted(t, end - params.guard_s, side="right"))
        members = {p for r in runs[first:last + 1] for p in r}
        change3 = np.mean(loads.smooth[i0:i1], axis=0) - free3 if i1 > i0 else np.zeros(3)
        half = free_level + 0.5 * (float(np.min(levels[first:last + 1])) - free_level)
        held = float(np.mean(loads.fine[i0:i1] >= half)) if i1 > i0 else 0.0
        if free_untared and (end - start < params.min_duration_s or held < params.persistence
                             or angle_from_down(change3) > params.max_angle_deg):
            if not members <= dropped:
                return members
            continue
        segments.append(Segment(start, end, i0, i1, open_start, open_end, math.nan,
                                tuple(mids[first:last])))
    return _finish(loads, levels3, mids, segments, free_level, free_untared, params)


def _midpoint(loads: _Loads, run_a: list[tuple[int, int]], run_b: list[tuple[int, int]], half: float,
              params: DetectParams) -> float:
    """The transition's midpoint [s] between two consecutive runs of the level fit: where the
    ``fine`` load crosses ``half`` [N], nearest the fitted change."""
    t, grid = loads.t, loads.grid
    end_a = int(grid[run_a[-1][1] - 1])
    start_b = int(grid[run_b[0][0]])
    lo = int(np.searchsorted(t, t[end_a] - params.search_s, side="left"))
    hi = int(np.searchsorted(t, t[start_b] + params.search_s, side="right"))
    return _crossing(t, loads.fine, half, lo, hi, 0.5 * (t[end_a] + t[start_b]))


def _finish(loads: _Loads, levels3: FloatArray, mids: list[float], segments: list[Segment],
            free_level: float, free_untared: bool, params: DetectParams) -> Detection:
    """Step 4: the transients on the load less its levels, the free mask, and each segment's
    ``load_n`` (its steady samples outside the transients less the free level)."""
    t = loads.t
    n = len(t)
    level_of = np.empty((n, 3))
    bounds = [0, *(int(np.searchsorted(t, m)) for m in mids), n]
    for r in range(len(levels3)):
        level_of[bounds[r]:bounds[r + 1]] = levels3[r]
    near_transition = np.zeros(n, dtype=bool)
    for m in mids:
        near_transition |= np.abs(t - m) < params.guard_s
    quiet = ~near_transition
    for _ in range(TRANSIENT_PASSES):
        rest = np.linalg.norm(loads.quick - level_of, axis=1)
        rest[near_transition] = 0.0
        spans = true_runs(contact_hysteresis(t, rest, params.hysteresis()))
        quiet = ~near_transition
        for a, b in spans:
            quiet[a:b] = False
        for r in range(len(levels3)):  # each level again, without the transients' samples
            part = slice(bounds[r], bounds[r + 1])
            if np.any(quiet[part]):
                level_of[part] = np.median(loads.quick[part][quiet[part]], axis=0)
    transient = tuple((int(a), int(b)) for a, b in spans)
    reference = free_level if free_untared else 0.0
    out = []
    for seg in segments:
        steady = np.arange(seg.i0, seg.i1)
        steady = steady[quiet[steady]] if np.any(quiet[steady]) else steady
        out.append(replace(seg, load_n=float(np.mean(-loads.smooth[steady, 2]) - reference)))
    free = np.full(n, free_untared)
    for seg in segments:
        lo = 0 if seg.open_start else int(np.searchsorted(t, seg.start - params.guard_s, side="left"))
        hi = n if seg.open_end else int(np.searchsorted(t, seg.end + params.guard_s, side="right"))
        free[lo:hi] = False
    free &= ~near_transition
    for a, b in transient:
        lo = int(np.searchsorted(t, t[a] - params.transient_guard_s, side="left"))
        hi = int(np.searchsorted(t, t[b - 1] + params.transient_guard_s, side="right"))
        free[lo:hi] = False
    return Detection(tuple(out), free, transient, free_level, free_untared)
