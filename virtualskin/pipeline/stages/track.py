"""Stage ``track``: contact on/off with hysteresis on |F|, the link decided by evidence over time.

Single-sample decisions are fragile: with a few tenths of N·m of noise in δE a quarter of
the per-sample winners of a 30 N push are wrong (DESIGN.md), while the true link wins *on
average* over the hundreds of samples a contact lasts. So this stage never votes on
per-sample winners. Instead:

1. **Contact** (``contact_hysteresis``): on when |F| stays ≥ ``on_threshold_n`` for
   ``min_on_s``; off when it stays < ``off_threshold_n`` for ``min_off_s``. Start and end are
   dated to the first sample of the run that confirmed them.
2. **Link** (``viterbi_links``): within each contact, the most likely link sequence of a
   hidden Markov model over links, found by Viterbi (offline, so the whole contact is
   evidence). The emission of link l at sample t is a Gaussian negative log-likelihood of
   ``locate``'s two misfits, ``e1²/2σ² + gap²/2(σ_g² + σ²·spread²)``: the torque residual
   on the link's line (σ: noise per torque row [N·m]) and the distance of that line to the
   link's surface model, whose tolerance is the model's own (σ_g,
   ``locate.geometry_sigmas``) plus the noisy line's position uncertainty — that
   is, the per-link costs accumulated over the contact, squared as a likelihood wants. Only
   the excess over the sample's best link counts, capped at ``max_evidence`` nats so that
   no single wild sample decides. σ is estimated per contact from the data (median over the
   contact of the best link's ``e1² / dof``, at least ``noise_floor_nm``), so the same
   parameters serve exact and noisy logs. A switch of link costs ``switch_penalty`` nats.
   Samples without a location (|F| below ``locate``'s ``min_force``) carry no evidence.
3. **Events**: one row per contact and tracked link (a contact whose link switches makes
   several events), with means over the event's samples, the stance it was estimated
   under (the majority) and the 1σ of its mean force ``force_std_n`` (``EventNoise``): the
   white part of the per-sample force variance averaged and divided by the event's
   effective samples (samples / the noise's correlation time), plus the mean friction-band
   variance, not divided (a bias does not average out); the root of the sum, a vector norm.
4. **Posterior** (``event_posterior``): the Viterbi evidence summed over samples as if they
   were independent is overconfident (the residual's noise is correlated, and biased over a
   contact). Each event's posterior over the searched links takes the mean per-sample
   evidence ``ē_l`` of its located samples and counts it as ``w = n_eff / (1 + n_eff·b)``
   samples (``effective_evidence``): ``n_eff`` the effective samples (the noise's
   correlation time), ``b`` the share of the per-sample variance that is a bias over the
   event (``bias_ratio`` + the friction band's share); ``p(l) ∝ exp(−w·ē_l)`` (uniform
   prior). The event's ``link`` is its argmax, ``ambiguous`` when its probability is below
   ``confidence``, with the smallest ``link_set`` reaching ``confidence``.
5. **Several contacts** (``contacts``, the stage of that name; docs/several-contacts.md,
   "Tracking"): within a contact, the number of contacts by Viterbi over 1…K on the
   penalized χ² (``tracked_count``, with a minimum duration); in a run of several, the link
   set by Viterbi over the kept hypotheses (``stretch_hypotheses``), each contact's force
   and point from the chosen set; runs of one contact are tracked by 1–4 alone. An event is
   then a maximal run in which one link is tracked (events overlap), each keeps one slot for
   its life (``contact_events``: by decreasing mean |F|, the lowest slot free), and a pair
   not separable or a rival set near-tied makes its events ``ambiguous``.
6. **Payloads** (``payload_runs``): a contact that lasts long, pulls along gravity and
   stays steady is a load the robot carries (a backpack strapped on, a box put into its
   hands), not something touching it: its events are of ``kind`` ``"payload"``, and its
   samples report no contact (the force itself is kept; ``pipeline.identify`` explains it).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numba
import numpy as np
import pandas as pd

from virtualskin.data.schema import EVENT_KINDS, EVENTS_COLUMNS
from virtualskin.errors import PipelineError
from virtualskin.models.conventions import BoolArray, FloatArray, IntArray
from virtualskin.pipeline.stages import observability
from virtualskin.pipeline.stages.locate import LocateResult

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel
    from virtualskin.pipeline.stages.contacts import Contacts

OBSERVABILITY_POSES = 3
"""Samples of an event at which ``flag_observability`` tests what can explain its link."""

_jit = numba.njit(cache=True, error_model="numpy", nogil=True)
"""The sample loops' compilation (cached on disk; numpy's float semantics)."""

BIAS_RATIO = 0.055
"""Default ``TrackParams.bias_ratio`` (fitted: docs/estimator-locate.md, "Link posterior")."""

PAYLOAD_MIN_S = 6.0
"""Default ``TrackParams.payload_min_s`` [s]: longer than any force of the built-in scenarios
(the longest, ``push``'s and ``two-hands``' 3 s holds with their 0.8 s ramps, last 4.6 s)."""

GRAVITY_DIRECTION = np.array([0.0, 0.0, -1.0])
"""The direction of gravity in the world frame (z up, DESIGN.md)."""

EVENT_CONTACT, EVENT_PAYLOAD = EVENT_KINDS
"""The events' ``kind`` values (``data.schema.EVENT_KINDS``)."""

PosteriorMemo = dict[tuple[int, int], FloatArray]
"""``event_posterior``'s posteriors by span ``(start, stop)`` within one ``run_track``."""


@dataclass(frozen=True)
class TrackParams:
    """Parameters of ``track``.

    ``on_threshold_n``, ``off_threshold_n``: [N] hysteresis on |F| (on ≥ off).
    ``min_on_s``, ``min_off_s``: [s] how long |F| must stay beyond a threshold to switch.
    ``switch_penalty``: [nats] log-likelihood a change of link within a contact must earn.
    ``max_evidence``: [nats] cap of one sample's evidence against a link.
    ``noise_floor_nm``: [N·m] smallest torque noise σ the likelihood assumes.
    ``confidence``: an event whose link's posterior is below this is ``ambiguous`` and names
    the smallest set of links whose posteriors reach it (``link_set``).
    ``bias_ratio``: variance of the residual's part that does not average over a contact
    (biases: posture, F/T, model), relative to its per-sample variance, beyond the friction
    band the noise model carries; it caps the effective samples of an event's evidence
    (``effective_evidence``). Fitted on simulated g1 campaigns (docs/estimator-locate.md).
    ``count_switch_penalty``: [nats] log-likelihood a change of the number of contacts must
    earn (``tracked_count``). ``min_count_s``: [s] a run of one number of contacts shorter
    than this joins a neighbour. ``separable_share``: an event of several contacts whose
    chosen hypothesis the Jacobians separate on less than this share of its samples is
    ``ambiguous`` (docs/several-contacts.md, "Tracking").
    ``payload_min_s`` [s], ``payload_max_angle_deg`` [°], ``payload_max_spread``: a contact
    (a run of the hysteresis) is a payload carried by the robot, not a contact, when it
    lasts at least ``payload_min_s``, its mean world force points down within
    ``payload_max_angle_deg`` of gravity, and its world-vertical force is steady: its
    standard deviation over the contact at most ``payload_max_spread`` times its mean's
    magnitude (room for the payload's inertial terms as the robot moves, and the ramps of
    its attach and detach) (``payload_runs``, docs/estimator-locate.md, "Payload events").
    """

    on_threshold_n: float = 8.0
    off_threshold_n: float = 5.0
    min_on_s: float = 0.05
    min_off_s: float = 0.1
    switch_penalty: float = 100.0
    max_evidence: float = 20.0
    noise_floor_nm: float = 0.01
    confidence: float = 0.8
    bias_ratio: float = BIAS_RATIO
    count_switch_penalty: float = 60.0
    min_count_s: float = 0.15
    separable_share: float = 0.5
    payload_min_s: float = PAYLOAD_MIN_S
    payload_max_angle_deg: float = 30.0
    payload_max_spread: float = 0.35

    def __post_init__(self) -> None:
        if not self.on_threshold_n >= self.off_threshold_n >= 0.0:
            raise PipelineError("track needs on_threshold_n ≥ off_threshold_n ≥ 0, got "
                                f"{self.on_threshold_n} and {self.off_threshold_n}")
        for name in ("min_on_s", "min_off_s", "switch_penalty", "count_switch_penalty",
                     "min_count_s"):
            if not getattr(self, name) >= 0.0:
                raise PipelineError(f"track {name} must be ≥ 0, got {getattr(self, name)}")
        for name in ("max_evidence", "noise_floor_nm"):
            if not getattr(self, name) > 0.0:
                raise PipelineError(f"track {name} must be > 0, got {getattr(self, name)}")
        if not 0.0 < self.confidence <= 1.0:
            raise PipelineError(f"track confidence must be in (0, 1], got {self.confidence}")
        if not (np.isfinite(self.bias_ratio) and self.bias_ratio >= 0.0):
            raise PipelineError(f"track bias_ratio must be ≥ 0, got {self.bias_ratio}")
        if not 0.0 <= self.separable_share <= 1.0:
            raise PipelineError("track separable_share must be in [0, 1], got "
                                f"{self.separable_share}")
        if not self.payload_min_s > 0.0:
            raise PipelineError(f"track payload_min_s must be > 0, got {self.payload_min_s}")
        if not 0.0 <= self.payload_max_angle_deg <= 180.0:
            raise PipelineError("track payload_max_angle_deg must be in [0, 180], got "
                                f"{self.payload_max_angle_deg}")
        if not self.payload_max_spread >= 0.0:
            raise PipelineError("track payload_max_spread must be ≥ 0, got "
                                f"{self.payload_max_spread}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class EventNoise:
    """What the events need from ``wrench`` besides the force: ``stance (N, n_contacts)``,
    ``contacts`` their names, ``white (N,)`` and ``band (N,)`` [N] the per-sample 1σ of the
    force from white noise and from the friction band, ``correlation`` [samples] the
    white noise's correlation time."""

    stance: BoolArray
    contacts: tuple[str, ...]
    white: FloatArray
    band: FloatArray
    correlation: float = 1.0

    def stance_name(self, part: slice) -> str:
        """The majority stance over ``part`` as ``+``-joined contact names."""
        rows = self.stance[part]
        if rows.size == 0:
            return ""
        patterns, counts = np.unique(rows, axis=0, return_counts=True)
        chosen = patterns[int(np.argmax(counts))]
        return "+".join(name for name, on in zip(self.contacts, chosen, strict=True) if on)

    def effective_samples(self, n: int) -> float:
        """Independent samples [count] in a mean over ``n`` consecutive samples: ``n`` over the
        correlation time, at least 1 (0 for ``n = 0``)."""
        return 0.0 if n <= 0 else max(n / max(self.correlation, 1.0), 1.0)

    def bias_share(self, part: slice) -> float:
        """The friction band's share of the per-sample force variance over ``part``:
        ``mean(band²) / mean(white² + band²)`` (0 when unknown), the part that does not
        average."""
        with np.errstate(all="ignore"):
            band = float(np.nanmean(self.band[part] ** 2)) if self.band[part].size else 0.0
            white = float(np.nanmean(self.white[part] ** 2)) if self.white[part].size else 0.0
        total = band + white
        return band / total if np.isfinite(total) and total > 0.0 else 0.0

    def force_std(self, part: slice) -> float:
        """1σ [N] of the mean force over ``part`` (see the module docstring)."""
        white, band = self.white[part], self.band[part]
        if white.size == 0 or not (np.isfinite(white).any() or np.isfinite(band).any()):
            return float("nan")
        effective = self.effective_samples(white.size)
        with np.errstate(all="ignore"):
            variance = (float(np.nanmean(white**2)) / effective
                        + float(np.nanmean(band**2)))
        return float(np.sqrt(variance))


def _no_slots_int() -> IntArray:
    return np.zeros(0, dtype=np.int64)


def _no_slots_float() -> FloatArray:
    return np.zeros(0)


@dataclass(frozen=True)
class Track:
    """Output of ``track`` for N samples, S contact slots.

    ``contact (N,)`` bool; ``link (N,)`` int64 index into the locate result's ``links`` of
    the lowest occupied slot's contact (−1 outside contacts, and in a contact none of whose
    samples could be located); ``events``: one row per event (``data.schema.EVENTS_COLUMNS``).
    ``count (N,)`` int64: the tracked contacts (occupied slots) at each sample;
    ``slot_link (N, S)`` int64: the link index of each slot's contact (−1: empty), S the
    slots the events use (≥ 1); ``slot_force (N, S, 3)`` [N] world: its force (at a
    single-contact sample the total force; NaN where empty, or where the chosen hypothesis
    was not among the sample's kept ones); ``slot_point_world``, ``slot_point_link
    (N, S, 3)`` [m]: its point, world and link frames. Built without the slot arrays, they
    are the single-contact ones (``link`` in slot 0, force and points NaN). The samples of a
    payload event (``payload_runs``) are no contact: ``contact`` False, ``link`` −1, slots
    empty, ``count`` 0.
    """

    contact: BoolArray
    link: IntArray
    events: pd.DataFrame
    count: IntArray = field(default_factory=_no_slots_int)
    slot_link: IntArray = field(default_factory=_no_slots_int)
    slot_force: FloatArray = field(default_factory=_no_slots_float)
    slot_point_world: FloatArray = field(default_factory=_no_slots_float)
    slot_point_link: FloatArray = field(default_factory=_no_slots_float)

    def __post_init__(self) -> None:
        if self.slot_link.ndim == 2:
            return
        n = len(self.contact)
        on = np.asarray(self.contact, dtype=bool) & (np.asarray(self.link) >= 0)
        object.__setattr__(self, "count", on.astype(np.int64))
        object.__setattr__(self, "slot_link",
                           np.where(on, self.link, -1).astype(np.int64)[:, None])
        for name in ("slot_force", "slot_point_world", "slot_point_link"):
            object.__setattr__(self, name, np.full((n, 1, 3), np.nan))

    @property
    def slots(self) -> int:
        """S, the contact slots (the estimates table's ``c<k>.*`` columns)."""
        return int(self.slot_link.shape[1])


def contact_hysteresis(t: FloatArray, magnitude: FloatArray, params: TrackParams) -> BoolArray:
    """Contact flags ``(N,)`` from |F| ``(N,)`` [N] at times ``t (N,)`` [s] (see module doc)."""
    t = np.ascontiguousarray(t, dtype=float)
    magnitude = np.nan_to_num(np.asarray(magnitude, dtype=float), nan=0.0)
    contact = np.zeros(len(t), dtype=bool)
    _hysteresis(t, np.ascontiguousarray(magnitude), float(params.on_threshold_n),
                float(params.off_threshold_n), float(params.min_on_s), float(params.min_off_s),
                contact)
    return contact


@_jit
def _hysteresis(t: FloatArray, magnitude: FloatArray, on_threshold: float,
                off_threshold: float, min_on_s: float, min_off_s: float,
                contact: BoolArray) -> None:
    """``contact_hysteresis``' sample loop (compiled), into ``contact``."""
    on = False
    run_start = -1  # first sample of the current run beyond the switching threshold
    for i in range(len(t)):
        beyond = magnitude[i] < off_threshold if on else magnitude[i] >= on_threshold
        if not beyond:
            run_start = -1
        else:
            if run_start < 0:
                run_start = i
            if t[i] - t[run_start] >= (min_off_s if on else min_on_s):
                on = not on
                contact[run_start: i + 1] = on
                run_start = -1
                continue
        contact[i] = on


def payload_runs(t: FloatArray, force_world: FloatArray, contact: BoolArray,
                 params: TrackParams) -> BoolArray:
    """``(N,)`` bool: the samples of the contacts (runs of ``contact (N,)``, at times ``t
    (N,)`` [s]) that are payloads carried by the robot rather than contacts, judged on the
    ungated world force ``force_world (N, 3)`` [N] over each run (``TrackParams``): the run
    lasts ≥ ``payload_min_s``, its mean force is within ``payload_max_angle_deg`` of gravity,
    and the standard deviation of its downward force is ≤ ``payload_max_spread`` times that
    force's mean (samples with a non-finite force are left out of the means)."""
    t = np.asarray(t, dtype=float)
    payload = np.zeros(len(t), dtype=bool)
    for start, stop in true_runs(contact):
        if t[stop - 1] - t[start] < params.payload_min_s:
            continue
        force = np.asarray(force_world[start:stop], dtype=float)
        force = force[np.isfinite(force).all(axis=1)]
        if not len(force):
            continue
        down = force @ GRAVITY_DIRECTION  # [N] the downward component of each sample
        if (angle_from_down(force.mean(axis=0)) <= params.payload_max_angle_deg
                and float(down.std()) <= params.payload_max_spread * float(down.mean())):
            payload[start:stop] = True
    return payload


def angle_from_down(force: FloatArray) -> float:
    """Angle [deg] of ``force`` (3,) [N, world frame] from ``GRAVITY_DIRECTION`` (180 for a
    zero force)."""
    norm = float(np.linalg.norm(force))
    if not norm > 0.0:
        return 180.0
    return float(np.degrees(np.arccos(np.clip(float(force @ GRAVITY_DIRECTION) / norm, -1.0, 1.0))))


def link_evidence(e1: FloatArray, gap: FloatArray, geometry_sigma: FloatArray, dof: int,
                  params: TrackParams, spread: FloatArray | None = None,
                  variance: float | None = None) -> FloatArray:
    """Per-sample negative log-likelihoods ``(n, L)`` [nats] of each link, relative to the
    sample's best, over one contact.

    ``e1 (n, L)`` [N·m]: torque residual on each link's line (NaN: no location);
    ``gap (n, L)`` [m]: distance of the line to the surface; ``geometry_sigma (L,)`` [m]:
    each link's geometric tolerance; ``dof``: degrees of freedom of ``e1²`` under noise;
    ``spread (n, L)`` [m per N·m]: the line's position uncertainty per unit of noise (None:
    0). Evidence ``e1²/2σ² + gap²/2(σ_g² + σ² spread²)`` minus the sample's smallest, capped
    at ``max_evidence``, with ``σ² = max(median_t min_l e1² / dof, noise_floor²)``: a gap
    measured from a noisy line counts less (``variance`` [N²·m²]: a known σ² instead). Rows
    without any location are 0.
    """
    squared = np.where(np.isfinite(e1), e1**2, np.inf)
    best_torque = squared.min(axis=1)
    located = np.isfinite(best_torque)
    if not np.any(located):
        return np.zeros(e1.shape)
    if variance is None:
        variance = _torque_variance(best_torque[located], dof, params)
    sigma_g = np.broadcast_to(np.asarray(geometry_sigma, dtype=float), e1.shape[1:])
    line = 0.0 if spread is None else variance * np.nan_to_num(spread, nan=0.0) ** 2
    with np.errstate(invalid="ignore"):
        total = (squared / (2.0 * variance)
                 + np.nan_to_num(gap, nan=0.0) ** 2 / (2.0 * (sigma_g**2 + line)))
        excess = total - np.min(total, axis=1, keepdims=True)
    evidence = np.minimum(np.where(np.isfinite(excess), excess, params.max_evidence),
                          params.max_evidence)
    evidence[~located] = 0.0
    return np.asarray(evidence)


def _torque_variance(best_torque: FloatArray, dof: int, params: TrackParams) -> float:
    """σ² [N²·m²] of one torque row: ``median(best e1²) / dof``, floored."""
    return max(float(np.median(best_torque)) / max(dof, 1), params.noise_floor_nm**2)


def evidence_parts(e1: FloatArray, gap: FloatArray, geometry_sigma: FloatArray, dof: int,
                   params: TrackParams, spread: FloatArray | None = None,
                   variance: float | None = None) -> tuple[FloatArray, FloatArray]:
    """The two parts of ``link_evidence`` apart, ``(n, L)`` each [nats], for the posterior:
    the torque part ``e1²/2σ²`` less the sample's smallest, capped at ``max_evidence``, and
    the geometric part ``gap²/2(σ_g² + σ² spread²)`` (``max_evidence`` for a link without a
    location). Rows without any location are NaN (same arguments and σ² as
    ``link_evidence``)."""
    squared = np.where(np.isfinite(e1), e1**2, np.inf)
    best_torque = squared.min(axis=1)
    located = np.isfinite(best_torque)
    torque = np.full(e1.shape, np.nan)
    geometry = np.full(e1.shape, np.nan)
    if not np.any(located):
        return torque, geometry
    if variance is None:
        variance = _torque_variance(best_torque[located], dof, params)
    sigma_g = np.broadcast_to(np.asarray(geometry_sigma, dtype=float), e1.shape[1:])
    line = 0.0 if spread is None else variance * np.nan_to_num(spread, nan=0.0) ** 2
    with np.errstate(invalid="ignore"):
        excess = (squared - best_torque[:, None]) / (2.0 * variance)
        misfit = np.nan_to_num(gap, nan=0.0) ** 2 / (2.0 * (sigma_g**2 + line))
    torque = np.minimum(np.where(np.isfinite(excess), excess, params.max_evidence),
                        params.max_evidence)
    geometry = np.where(np.isfinite(e1), misfit, params.max_evidence)
    torque[~located] = np.nan
    geometry[~located] = np.nan
    return np.asarray(torque), np.asarray(geometry)


def stretch_evidence(e1: FloatArray, gap: FloatArray, geometry_sigma: FloatArray, dof: int,
                     params: TrackParams, spread: FloatArray | None = None,
                     parts: tuple[FloatArray, FloatArray] | None = None
                     ) -> FloatArray | None:
    """``link_evidence`` ``(n, L)`` [nats] of one contact, with ``evidence_parts`` written into
    ``parts`` (two ``(n, L)`` arrays; None: not kept), both from the one σ² they share, in one
    compiled pass (``_evidence``: the same operations in the same order as the two numpy
    functions, which stay the reference). None, and ``parts`` untouched, when no sample of
    the contact has a location."""
    e1 = np.ascontiguousarray(e1, dtype=float)
    best_torque = np.empty(e1.shape[0])
    _best_torque(e1, best_torque)
    located = np.isfinite(best_torque)
    if not located.any():
        return None
    variance = _torque_variance(best_torque[located], dof, params)
    sigma_g = np.ascontiguousarray(np.broadcast_to(np.asarray(geometry_sigma, dtype=float),
                                                   e1.shape[1:]))
    has_spread = spread is not None
    torque, geometry = parts if parts is not None else (np.empty(e1.shape), np.empty(e1.shape))
    evidence = np.empty(e1.shape)
    _evidence(e1, np.ascontiguousarray(gap, dtype=float),
              np.ascontiguousarray(spread, dtype=float) if has_spread else e1, has_spread,
              sigma_g, best_torque, float(variance), float(params.max_evidence), evidence,
              torque, geometry)
    return evidence


@_jit
def _best_torque(e1: FloatArray, best: FloatArray) -> None:
    """Each row's smallest finite ``e1²`` into ``best (n,)`` (inf: none)."""
    n, n_links = e1.shape
    for i in range(n):
        smallest = np.inf
        for j in range(n_links):
            value = e1[i, j]
            squared = value * value if np.abs(value) < np.inf else np.inf
            smallest = squared if squared < smallest else smallest
        best[i] = smallest


@_jit
def _evidence(e1: FloatArray, gap: FloatArray, spread: FloatArray, has_spread: bool,
              sigma_g: FloatArray, best_torque: FloatArray, variance: float,
              cap: float, evidence: FloatArray, torque: FloatArray,
              geometry: FloatArray) -> None:
    """``stretch_evidence``' sample loop (compiled): ``link_evidence`` into ``evidence``,
    ``evidence_parts`` into ``torque`` and ``geometry`` (all ``(n, L)``). Selects rather
    than branches in the loops over links, so that they vectorize."""
    n, n_links = e1.shape
    total = np.empty(n_links)
    twice = 2.0 * variance
    tolerance = sigma_g * sigma_g
    for i in range(n):
        best = best_torque[i]
        if not np.isfinite(best):  # not located: no evidence, no parts
            for j in range(n_links):
                evidence[i, j] = 0.0
                torque[i, j] = np.nan
                geometry[i, j] = np.nan
            continue
        for j in range(n_links):
            value = e1[i, j]
            finite = np.abs(value) < np.inf
            squared = value * value if finite else np.inf
            g = gap[i, j]
            g = 0.0 if g != g else g  # np.nan_to_num(nan=0): ±inf square to inf either way
            s = spread[i, j] if has_spread else 0.0
            s = 0.0 if s != s else s
            line = variance * (s * s) if has_spread else 0.0
            misfit = (g * g) / (2.0 * (tolerance[j] + line))
            total[j] = squared / twice + misfit
            excess = (squared - best) / twice
            torque[i, j] = min(excess, cap) if np.abs(excess) < np.inf else cap
            geometry[i, j] = misfit if finite else cap
        # np.min propagates NaN: a row holding one has no finite excess
        smallest = np.inf
        has_nan = False
        for j in range(n_links):
            value = total[j]
            has_nan |= value != value
            smallest = value if value < smallest else smallest
        for j in range(n_links):
            excess = total[j] - smallest if not has_nan else np.nan
            evidence[i, j] = min(excess, cap) if np.abs(excess) < np.inf else cap


def effective_evidence(effective: float, bias: float) -> float:
    """How many samples' worth [count] an event's mean evidence counts: ``n_eff / (1 + n_eff ·
    bias)``, from ``effective`` independent samples ``n_eff`` and the ``bias`` share of the
    per-sample variance that does not average (the variance of a mean is ``σ²/n_eff +
    bias·σ²``). 0 when there is no sample."""
    if not effective > 0.0:
        return 0.0
    return float(effective / (1.0 + effective * max(bias, 0.0)))


def link_posterior(torque: FloatArray, geometry: FloatArray, weight: float) -> FloatArray:
    """The posterior ``(L,)`` over links of an event from the per-sample evidence parts
    ``(n, L)`` [nats] of its located samples (``evidence_parts``): uniform prior,
    log-likelihood of link l ``−weight · mean_t torque[t, l] − mean_t geometry[t, l]``
    (``weight``: ``effective_evidence``; the geometric misfit is a bias of the surface model,
    the same over the event, so it counts once). NaN without a sample."""
    torque = np.asarray(torque, dtype=float)
    if torque.shape[0] == 0:
        return np.full(torque.shape[1], np.nan)
    return _posterior_of_means(torque.mean(axis=0), np.asarray(geometry).mean(axis=0), weight)


def _posterior_of_means(torque: FloatArray, geometry: FloatArray, weight: float) -> FloatArray:
    """``link_posterior`` from the mean evidence parts ``(L,)`` [nats]."""
    log_likelihood = -weight * torque - geometry
    log_likelihood -= log_likelihood.max()
    likelihood = np.exp(log_likelihood)
    return np.asarray(likelihood / likelihood.sum())


def link_set(probability: FloatArray, links: tuple[str, ...], confidence: float) -> list[str]:
    """The smallest set of ``links``, most probable first, whose posteriors ``(L,)`` sum to at
    least ``confidence`` (all links with a probability, if even they do not)."""
    order = np.argsort(-probability, kind="stable")
    chosen = []
    total = 0.0
    for k in order.tolist():
        if not np.isfinite(probability[k]):
            break
        chosen.append(links[k])
        total += float(probability[k])
        if total >= confidence - 1e-12:
            break
    return chosen


def viterbi_links(evidence: FloatArray, switch_penalty: float) -> IntArray:
    """The min-sum link path ``(n,)`` over per-sample evidence ``(n, L)`` [nats], each change
    of link costing ``switch_penalty`` [nats].

    With a uniform switch cost the best predecessor of a switching link is the previous
    sample's best link, so the forward pass keeps, per sample, that link (ties: the first,
    as ``argmin``) and its value plus the penalty; a link at sample i came from that link
    where its own path cost more. Compiled (``_viterbi``): the same operations in the same
    order as the numpy form, so the same path.
    """
    n = evidence.shape[0]
    path = np.zeros(n, dtype=np.int64)
    if n == 0:
        return path
    _viterbi(np.ascontiguousarray(evidence, dtype=float), float(switch_penalty), path)
    return path


@_jit
def _argmin(values: FloatArray) -> int:
    """``np.argmin``: the first NaN, else the first smallest entry."""
    k = 0
    for j in range(len(values)):
        if values[j] != values[j]:
            return j
        if values[j] < values[k]:
            k = j
    return k


@_jit
def _viterbi(evidence: FloatArray, switch_penalty: float, path: IntArray) -> None:
    """``viterbi_links``' forward pass and backtrack (compiled), into ``path``."""
    n, n_links = evidence.shape
    values = np.empty((n, n_links))  # values[i]: the path values after sample i
    values[0] = evidence[0]
    best = np.zeros(n, dtype=np.int64)  # best[i]: the best link at sample i − 1
    threshold = np.empty(n)  # threshold[i]: that link's value + the switch penalty
    for i in range(1, n):
        k = _argmin(values[i - 1])
        best[i] = k
        limit = values[i - 1, k] + switch_penalty
        threshold[i] = limit
        for j in range(n_links):
            previous = values[i - 1, j]
            # np.minimum: NaN propagates
            kept = previous if (previous <= limit or previous != previous) else limit
            values[i, j] = kept + evidence[i, j]
    path[n - 1] = _argmin(values[n - 1])
    for i in range(n - 1, 0, -1):
        # link path[i] at sample i came from best[i] when its own path cost more
        path[i - 1] = best[i] if values[i - 1, path[i]] > threshold[i] else path[i]


def _most_probable(path: IntArray, evidence: tuple[FloatArray, FloatArray],
                   noise: EventNoise | None, params: TrackParams, offset: int,
                   reference: bool = False, memo: PosteriorMemo | None = None) -> IntArray:
    """``path (n,)`` (samples ``offset`` … of the log) with each run of one link relabelled
    to its posterior's argmax (``event_posterior`` of the run) where it has one.
    ``run_track`` applies it to contacts that Viterbi did not split: in a split contact the
    runs' boundaries come from Viterbi's own evidence, and relabelling a run to its
    neighbour's link would undo the switch without moving it."""
    out = path.copy()
    boundaries = np.flatnonzero(np.diff(path)) + 1
    for start, stop in zip([0, *boundaries.tolist()], [*boundaries.tolist(), len(path)],
                           strict=True):
        probability = event_posterior(evidence, noise, slice(offset + start, offset + stop),
                                      params, reference, memo)
        if np.isfinite(probability).all():
            out[start:stop] = int(np.argmax(probability))
    return out


def true_runs(flags: BoolArray) -> list[tuple[int, int]]:
    """Runs of True as ``(start, stop)`` index pairs (stop exclusive)."""
    flags = np.asarray(flags, dtype=bool)
    padded = np.zeros(len(flags) + 2, dtype=np.int8)
    padded[1:-1] = flags
    change = np.flatnonzero(padded[1:] != padded[:-1])
    return list(zip(change[0::2].tolist(), change[1::2].tolist(), strict=True))


def count_evidence(contacts: Contacts, part: slice, params: TrackParams,
                   reference: bool = False) -> FloatArray:
    """Per-sample negative log-likelihoods ``(n, K)`` [nats] of 1, …, K contacts at the
    samples ``part`` of ``contacts``, relative to the sample's best.

    A tested sample (the single fit failed its residual test): ``(χ²_k + (k − 1)·penalty)/2``
    less its smallest, capped at ``max_evidence`` (a count without a χ²: the cap). An
    untested sample passed the test, so k contacts can fit it by at most ``(k − 1)·penalty``
    better in penalized χ²: ``(k − 1)·penalty/2``, capped. A sample without a location
    (``count`` 0) carries no evidence (0). Compiled (``_count_evidence``: the same
    operations); ``reference``: by numpy."""
    if not reference:
        chi2 = np.ascontiguousarray(contacts.chi2[part, 1:], dtype=float)
        out = np.empty(chi2.shape)
        _count_evidence(chi2, np.ascontiguousarray(contacts.tested[part], dtype=np.bool_),
                        np.ascontiguousarray(contacts.count[part], dtype=np.int64),
                        float(contacts.penalty), float(params.max_evidence), out)
        return out
    chi2 = np.asarray(contacts.chi2[part, 1:], dtype=float)
    k = chi2.shape[1]
    added = contacts.penalty * np.arange(k)
    total = np.where(np.isfinite(chi2), chi2 + added, np.inf)
    best = total.min(axis=1, initial=np.inf)
    with np.errstate(invalid="ignore"):
        excess = (total - best[:, None]) / 2.0
    evidence = np.minimum(np.where(np.isfinite(excess), excess, params.max_evidence),
                          params.max_evidence)
    untested = ~np.asarray(contacts.tested[part], dtype=bool) | ~np.isfinite(best)
    evidence[untested] = np.minimum(added / 2.0, params.max_evidence)
    evidence[np.asarray(contacts.count[part]) <= 0] = 0.0
    return np.asarray(evidence)


@_jit
def _count_evidence(chi2: FloatArray, tested: BoolArray, count: IntArray, penalty: float,
                    cap: float, evidence: FloatArray) -> None:
    """``count_evidence``' sample loop (compiled) into ``evidence (n, K)``, from the χ² of
    1..K contacts ``chi2 (n, K)`` and the samples' ``tested`` and ``count (n,)``."""
    n, k = chi2.shape
    added = penalty * np.arange(k).astype(np.float64)
    total = np.empty(k)
    for i in range(n):
        best = np.inf
        for j in range(k):
            value = chi2[i, j]
            total[j] = value + added[j] if np.isfinite(value) else np.inf
            best = total[j] if total[j] < best else best
        for j in range(k):
            if count[i] <= 0:  # not located: no evidence
                evidence[i, j] = 0.0
            elif not tested[i] or not np.isfinite(best):
                half = added[j] / 2.0
                evidence[i, j] = half if half < cap or half != half else cap  # np.minimum
            else:
                excess = (total[j] - best) / 2.0
                evidence[i, j] = min(excess, cap) if np.isfinite(excess) else cap


def hold_minimum(path: IntArray, t: FloatArray, evidence: FloatArray, min_s: float) -> IntArray:
    """``path (n,)`` of states with each run shorter than ``min_s`` [s] (``t (n,)``, first to
    last sample) joined to a neighbouring run, the one whose state costs the run less
    ``evidence (n, S)`` [nats]; the shortest run first, until none is shorter (or one is
    left)."""
    out = np.asarray(path, dtype=np.int64).copy()
    while True:
        boundaries = np.flatnonzero(np.diff(out)) + 1
        starts = np.concatenate([[0], boundaries]).astype(np.int64)
        stops = np.concatenate([boundaries, [len(out)]]).astype(np.int64)
        if len(starts) <= 1:
            return out
        durations = t[stops - 1] - t[starts]
        i = int(np.argmin(durations))
        if durations[i] >= min_s:
            return out
        start, stop = int(starts[i]), int(stops[i])
        neighbours = [int(out[j]) for j in (start - 1, stop) if 0 <= j < len(out)]
        costs = [float(evidence[start:stop, state].sum()) for state in neighbours]
        out[start:stop] = neighbours[int(np.argmin(costs))]


def tracked_count(t: FloatArray, contacts: Contacts, part: slice, params: TrackParams,
                  reference: bool = False) -> IntArray:
    """The tracked number of contacts ``(n,)``, 1..K, over the samples ``part`` of one
    contact: the Viterbi path of ``count_evidence`` with ``count_switch_penalty`` per change,
    runs shorter than ``min_count_s`` joined to a neighbour (``hold_minimum``; ``reference``:
    ``count_evidence``'s)."""
    evidence = count_evidence(contacts, part, params, reference)
    if evidence.shape[1] <= 1:
        return np.ones(evidence.shape[0], dtype=np.int64)
    path = viterbi_links(evidence, params.count_switch_penalty)
    return hold_minimum(path, t[part], evidence, params.min_count_s) + 1


@dataclass(frozen=True)
class Hypotheses:
    """The multi-contact hypotheses of one run of ``size`` tracked contacts, samples
    ``start:stop`` (n of them), H distinct link sets.

    ``keys (H, size)``: each set's link indices, ascending; ``evidence (n, H)`` [nats]: per
    sample ``(χ²_h − χ²_best)/2`` capped at ``max_evidence`` (where h was not kept, the worst
    kept set's χ²: it fits no better; 0 at a sample that kept none); ``row (n, H)``: the row
    p of ``Contacts.hyp_*`` holding h at each sample (−1: not kept); ``path (n,)``: the
    chosen set at each sample (Viterbi, ``switch_penalty`` per change); ``separable (n,)``:
    the Jacobians separate the chosen set at the sample (NaN: not kept there)."""

    start: int
    stop: int
    size: int
    keys: IntArray
    evidence: FloatArray
    row: IntArray
    path: IntArray
    separable: FloatArray

    def chosen(self, i: int) -> IntArray:
        """The link indices of the chosen set at sample ``start + i``."""
        return self.keys[self.path[i]]


def stretch_hypotheses(contacts: Contacts, start: int, stop: int, size: int,
                       params: TrackParams) -> Hypotheses | None:
    """``Hypotheses`` of the samples ``start:stop`` of ``contacts`` with ``size`` contacts
    (None: no kept hypothesis of that size)."""
    links = np.asarray(contacts.hyp_links[start:stop])  # (n, P, K)
    chi2 = np.asarray(contacts.hyp_chi2[start:stop], dtype=float)  # (n, P)
    n = stop - start
    kept = ((links >= 0).sum(axis=2) == size) & np.isfinite(chi2)
    if not kept.any():
        return None
    ordered = np.sort(np.where(links >= 0, links, np.iinfo(np.int64).max), axis=2)[..., :size]
    samples, rows = np.nonzero(kept)
    keys, inverse = np.unique(ordered[samples, rows], axis=0, return_inverse=True)
    inverse = np.asarray(inverse).reshape(-1)
    value = np.full((n, len(keys)), np.inf)
    row = np.full((n, len(keys)), -1, dtype=np.int64)
    # a set kept twice at a sample: its lowest χ² (first of its sorted group)
    order = np.lexsort((chi2[samples, rows], inverse, samples))
    cell = samples[order] * len(keys) + inverse[order]
    first = order[np.concatenate([[True], cell[1:] != cell[:-1]])]
    value[samples[first], inverse[first]] = chi2[samples[first], rows[first]]
    row[samples[first], inverse[first]] = rows[first]
    best = value.min(axis=1)
    # a set not kept at a sample fits it no better than the worst set kept there
    worst = np.where(np.isfinite(value), value, -np.inf).max(axis=1)
    with np.errstate(invalid="ignore"):
        excess = (np.where(np.isfinite(value), value, worst[:, None]) - best[:, None]) / 2.0
    evidence = np.minimum(np.where(np.isfinite(excess), excess, params.max_evidence),
                          params.max_evidence)
    evidence[~np.isfinite(best)] = 0.0
    path = viterbi_links(evidence, params.switch_penalty)
    chosen_row = row[np.arange(n), path]
    separable_rows = np.asarray(contacts.hyp_separable[start:stop], dtype=float)
    separable = np.where(chosen_row >= 0,
                         separable_rows[np.arange(n), np.maximum(chosen_row, 0)]
                         if separable_rows.shape[1] else np.nan, np.nan)
    return Hypotheses(start, stop, size, keys.astype(np.int64), np.asarray(evidence), row,
                      path, np.asarray(separable, dtype=float))


def _single_links(located: LocateResult, start: int, stop: int, params: TrackParams,
                  noise: EventNoise | None, sigma_g: FloatArray, link: IntArray,
                  evidence: tuple[FloatArray, FloatArray], reference: bool = False,
                  memo: PosteriorMemo | None = None) -> None:
    """The link of one single-contact stretch ``start:stop`` into ``link`` (N,), its
    posterior's evidence parts into ``evidence`` ((N, L) each): the Viterbi path of
    ``link_evidence``; a path without a switch takes its posterior's argmax. A stretch with
    no location keeps −1. The evidence by ``stretch_evidence`` (``reference``: by
    ``link_evidence`` and ``evidence_parts``)."""
    part = located.e1[start:stop]
    spread = (located.spread[start:stop] if located.spread.shape == located.e1.shape
              else None)
    gap = located.gap[start:stop]
    if reference:
        if not np.isfinite(part).any():  # no location at all: no link ("")
            return
        # σ² once for both (each would take the same median)
        squared = np.where(np.isfinite(part), part**2, np.inf).min(axis=1)
        variance = _torque_variance(squared[np.isfinite(squared)], located.dof, params)
        scores = link_evidence(part, gap, sigma_g, located.dof, params, spread, variance)
        evidence[0][start:stop], evidence[1][start:stop] = evidence_parts(
            part, gap, sigma_g, located.dof, params, spread, variance)
    else:
        found = stretch_evidence(part, gap, sigma_g, located.dof, params, spread,
                                 (evidence[0][start:stop], evidence[1][start:stop]))
        if found is None:  # no location at all: no link ("")
            return
        scores = found
    path = viterbi_links(scores, params.switch_penalty)
    # an unsplit contact takes its posterior's argmax; a switch Viterbi found stands
    link[start:stop] = (_most_probable(path, evidence, noise, params, start, reference, memo)
                        if np.all(path == path[0]) else path)


@dataclass(frozen=True)
class TrackedContacts:
    """The tracked contacts of N samples before slots, C = max(K, 1) columns: ``links (N, C)``
    link indices (−1: none; a single-contact sample holds its one link, or −1 unlocated, in
    column 0); ``force (N, C, 3)`` [N], ``point_world``, ``point_link (N, C, 3)`` [m];
    ``multi (N,)`` the sample is in a run of ≥ 2 tracked contacts; ``runs`` those runs'
    ``Hypotheses``."""

    links: IntArray
    force: FloatArray
    point_world: FloatArray
    point_link: FloatArray
    multi: BoolArray
    runs: tuple[Hypotheses, ...]


def run_track(t: FloatArray, force_world: FloatArray, located: LocateResult,
              params: TrackParams, noise: EventNoise | None = None,
              robot: RobotModel | None = None, q: FloatArray | None = None,
              contacts: Contacts | None = None, reference: bool = False) -> Track:
    """``track`` on N samples: ``t (N,)`` [s], ``force_world (N, 3)`` [N] (ungated, world),
    ``located`` the ``locate`` result of the same samples; ``noise``: the events' stance and
    force uncertainty (None: empty stance, NaN ``force_std_n``); ``robot`` and the state's
    ``q (N, nq)``: the events' observability (``flag_observability``; None: not flagged);
    ``contacts``: the ``contacts`` stage's model selection and multi-contact hypotheses of the
    same samples (None, or K = 1: one contact at most). ``reference``: the evidence and the
    posteriors by the numpy functions (``link_evidence``, ``evidence_parts``, numpy means)
    instead of their compiled passes, the reference these are tested against."""
    t = np.asarray(t, dtype=float)
    force_world = np.asarray(force_world, dtype=float)
    if force_world.shape != (len(t), 3) or len(located) != len(t):
        raise PipelineError(f"track: t {t.shape}, force_world {force_world.shape} and locate "
                            f"({len(located)} samples) disagree")
    if contacts is not None and (len(contacts) != len(t) or contacts.links != located.links):
        raise PipelineError(f"track: contacts ({len(contacts)} samples, "
                            f"{len(contacts.links)} links) and locate ({len(located)} "
                            f"samples, {len(located.links)} links) disagree")
    magnitude = np.linalg.norm(force_world, axis=1)
    contact = contact_hysteresis(t, magnitude, params)
    sigma_g = (located.geometry_sigma if len(located.geometry_sigma) == len(located.links)
               else np.full(len(located.links), 0.01))
    link = np.full(len(t), -1, dtype=np.int64)
    # the posterior's evidence parts; NaN: not in a single-contact stretch or not located
    evidence = (np.full(located.e1.shape, np.nan), np.full(located.e1.shape, np.nan))
    count = np.zeros(len(t), dtype=np.int64)  # tracked number of contacts, before slots
    runs: list[Hypotheses] = []
    several = contacts is not None and contacts.max_contacts >= 2
    for start, stop in true_runs(contact):
        count[start:stop] = 1
        if contacts is None or not several:
            continue
        count[start:stop] = tracked_count(t, contacts, slice(start, stop), params, reference)
        for size in range(2, contacts.max_contacts + 1):
            for first, last in true_runs(count[start:stop] == size):
                found = stretch_hypotheses(contacts, start + first, start + last, size,
                                           params)
                if found is None:  # nothing kept to name the contacts: single
                    count[start + first:start + last] = 1
                else:
                    runs.append(found)
    memo: PosteriorMemo = {}  # the posteriors by span, found once
    for start, stop in true_runs(count == 1):
        _single_links(located, start, stop, params, noise, sigma_g, link, evidence, reference,
                      memo)
    tracked = _tracked_contacts(force_world, located, contacts, link, count, runs)
    payload = payload_runs(t, force_world, contact, params)
    events, slot_of_event, spans = contact_events(t, force_world, located, contact, tracked,
                                                  noise, evidence, params, payload, reference,
                                                  memo)
    track = _with_slots(contact, tracked, events, slot_of_event, spans, payload)
    if robot is not None and q is not None:
        track = replace(track, events=flag_observability(track.events, robot, t, q))
    return track


def _tracked_contacts(force_world: FloatArray, located: LocateResult,
                      contacts: Contacts | None, link: IntArray, count: IntArray,
                      runs: list[Hypotheses]) -> TrackedContacts:
    """``TrackedContacts`` from the single stretches' ``link (N,)`` and the multi runs."""
    n = len(link)
    width = max(contacts.max_contacts if contacts is not None else 1, 1)
    links = np.full((n, width), -1, dtype=np.int64)
    force = np.full((n, width, 3), np.nan)
    point_world, point_link = force.copy(), force.copy()
    for start, stop in true_runs((count == 1) & (link >= 0)):  # the single samples
        links[start:stop, 0] = link[start:stop]
        force[start:stop, 0] = force_world[start:stop]
        point_world[start:stop, 0] = span_values(located.point_world, start, stop,
                                                 link[start:stop])
        point_link[start:stop, 0] = span_values(located.point_link, start, stop,
                                                link[start:stop])
    multi = np.zeros(n, dtype=bool)
    for run in runs:
        if contacts is None:
            break
        multi[run.start:run.stop] = True
        index = np.arange(run.stop - run.start)
        members = run.keys[run.path]  # (n, size)
        links[run.start + index, :run.size] = members
        p = run.row[index, run.path]
        kept = p >= 0
        samples, p, members = run.start + index[kept], p[kept], members[kept]
        match = contacts.hyp_links[samples, p][:, None, :] == members[:, :, None]
        column = np.argmax(match, axis=2)  # (m, size): each member's column in its row
        known = match.any(axis=2)[..., None]
        for out, source in ((force, contacts.hyp_force),
                            (point_world, contacts.hyp_point_world),
                            (point_link, contacts.hyp_point_link)):
            values = source[samples[:, None], p[:, None], column]  # (m, size, 3)
            out[samples, :run.size] = np.where(known, values, np.nan)
    return TrackedContacts(links, force, point_world, point_link, multi, tuple(runs))


def _with_slots(contact: BoolArray, tracked: TrackedContacts, events: pd.DataFrame,
                slot_of_event: list[int], spans: list[tuple[int, int, int, IntArray]],
                payload: BoolArray | None = None) -> Track:
    """The ``Track``: each event's contact written into its slot over its samples; the
    samples of ``payload (N,)`` (``payload_runs``; None: none) are no contact, their slots
    empty."""
    n = len(contact)
    if payload is not None and payload.any():
        contact = contact & ~payload
        spans = [(-1 if payload[start] else k, start, stop, column)
                 for k, start, stop, column in spans]
    slots = max([*slot_of_event, 0]) + 1
    slot_link = np.full((n, slots), -1, dtype=np.int64)
    slot_force = np.full((n, slots, 3), np.nan)
    slot_point_world, slot_point_link = slot_force.copy(), slot_force.copy()
    for slot, (k, start, stop, column) in zip(slot_of_event, spans, strict=True):
        if k < 0:
            continue
        slot_link[start:stop, slot] = k
        slot_force[start:stop, slot] = span_values(tracked.force, start, stop, column)
        slot_point_world[start:stop, slot] = span_values(tracked.point_world, start, stop,
                                                         column)
        slot_point_link[start:stop, slot] = span_values(tracked.point_link, start, stop,
                                                        column)
    occupied = slot_link >= 0
    count = occupied.sum(axis=1).astype(np.int64)
    lowest = np.argmax(occupied, axis=1)
    link = np.where(count > 0, slot_link[np.arange(n), lowest], -1).astype(np.int64)
    return Track(contact, link, events, count, slot_link, slot_force, slot_point_world,
                 slot_point_link)


def flag_observability(events: pd.DataFrame, robot: RobotModel, t: FloatArray, q: FloatArray,
                       poses: int = OBSERVABILITY_POSES) -> pd.DataFrame:
    """``events`` with ``unobservable`` and ``candidates`` decided by ``observability``.

    An event is flagged when its stance leaves a foot wrench unknown and its link, or a link
    the data cannot tell from it (``observability.confusable`` at ``poses`` of the event's
    own samples, ``q (N, nq)`` at times ``t (N,)`` [s]), is unobservable: a leg contact, and
    the pelvis, which explains every leg contact. Links whose contacts the unknown foot
    wrenches alone explain are no rivals: such a contact leaves no residual, so no event.
    ``candidates``: the event's link and the links confusable with it, ``;``-joined;
    ``unobservable`` events never name a confident link. Events without a link or whose
    stance has no unknown foot keep False / ``""``.
    """
    out = events.copy()
    flags = np.zeros(len(out), dtype=bool)
    candidates = [""] * len(out)
    for i, event in enumerate(out.itertuples(index=False)):
        if not event.link or not observability.unknown_contacts(
                robot, observability.stance_contacts(robot, str(event.stance))):
            continue
        inside = np.flatnonzero((t >= event.start) & (t <= event.end))
        if inside.size == 0:
            continue
        chosen = inside[np.linspace(0, inside.size - 1, min(poses, inside.size)).astype(int)]
        verdict = observability.analyse(robot, str(event.stance), q[chosen], point=False)
        if event.link not in verdict.links:
            continue
        confusable = verdict.confusable()
        observable = verdict.observable()
        # a contact the feet alone explain leaves no residual, so it makes no event: such
        # links are no rivals (every hypothesis 'explains' them with a zero wrench)
        rivals = [h for h in confusable[event.link] if h != observability.NO_CONTACT
                  and observability.NO_CONTACT not in verdict.explained_by(h)]
        if not observable[event.link] or any(not observable[h] for h in rivals):
            flags[i] = True
            candidates[i] = ";".join([event.link, *[h for h in rivals if h != event.link]])
    out["unobservable"] = flags
    out["candidates"] = pd.Series(candidates, dtype=str, index=out.index)
    return out


def event_posterior(evidence: tuple[FloatArray, FloatArray], noise: EventNoise | None,
                    part: slice, params: TrackParams, reference: bool = False,
                    memo: PosteriorMemo | None = None) -> FloatArray:
    """The posterior ``(L,)`` over links of the event ``part`` from the per-sample evidence
    parts ``(torque, geometry)``, ``(N, L)`` each (``evidence_parts``; NaN rows: not
    located): its located samples' mean torque evidence counted with ``effective_evidence``
    of their effective number (``noise``; None: independent samples) and the bias share
    ``params.bias_ratio`` + the friction band's (``EventNoise.bias_share``), its mean
    geometric evidence once (``link_posterior``). The means are summed in one compiled pass
    (``_located_sums``: the rows in order, as numpy's mean over them); ``reference``: by
    numpy over the selected rows. ``memo``: the posteriors already found by span within one
    ``run_track`` (the same evidence, noise and parameters), looked up and filled."""
    if memo is None:
        return _event_posterior(evidence, noise, part, params, reference)
    key = (int(part.start), int(part.stop))
    if key not in memo:
        memo[key] = _event_posterior(evidence, noise, part, params, reference)
    return memo[key].copy()


def _event_posterior(evidence: tuple[FloatArray, FloatArray], noise: EventNoise | None,
                     part: slice, params: TrackParams, reference: bool) -> FloatArray:
    """``event_posterior`` without the memo."""
    torque, geometry = evidence[0][part], evidence[1][part]
    if reference or not (torque.flags.c_contiguous and geometry.flags.c_contiguous):
        rows = np.isfinite(torque).all(axis=1) & np.isfinite(geometry).all(axis=1)
        n = int(rows.sum())
        chosen: tuple[FloatArray, FloatArray] | None = (torque[rows], geometry[rows])
    else:
        sums = np.zeros((2, torque.shape[1]))
        n = int(_located_sums(torque, geometry, sums))
        chosen = None
    effective = noise.effective_samples(n) if noise is not None else float(n)
    weight = effective_evidence(effective, params.bias_ratio
                                + (noise.bias_share(part) if noise is not None else 0.0))
    if chosen is not None:
        return link_posterior(*chosen, weight)
    if n == 0:
        return np.full(torque.shape[1], np.nan)
    return _posterior_of_means(sums[0] / n, sums[1] / n, weight)


@_jit
def _located_sums(torque: FloatArray, geometry: FloatArray, sums: FloatArray) -> int:
    """The sums over the rows of ``torque`` and ``geometry`` ``(n, L)`` finite in both into
    ``sums (2, L)``, row after row; returns how many rows."""
    n, n_links = torque.shape
    count = 0
    for i in range(n):
        finite = True
        for j in range(n_links):
            if not (np.isfinite(torque[i, j]) and np.isfinite(geometry[i, j])):
                finite = False
                break
        if not finite:
            continue
        count += 1
        for j in range(n_links):
            sums[0, j] += torque[i, j]
            sums[1, j] += geometry[i, j]
    return count


def contact_events(t: FloatArray, force_world: FloatArray, located: LocateResult,
                   contact: BoolArray, tracked: TrackedContacts,
                   noise: EventNoise | None = None,
                   evidence: tuple[FloatArray, FloatArray] | None = None,
                   params: TrackParams | None = None, payload: BoolArray | None = None,
                   reference: bool = False, memo: PosteriorMemo | None = None
                   ) -> tuple[pd.DataFrame, list[int], list[tuple[int, int, int, IntArray]]]:
    """One row per contact event: a maximal run of samples in contact in which one link is
    among the tracked contacts (a contact without any location: a run without a link).

    Events overlap in time when contacts do. Each takes a slot for its whole life, in
    decreasing order of its mean |F|, the lowest slot free over all its samples; the rows
    are ordered by ``start``, then ``slot``. Returns the table (``data.schema.
    EVENTS_COLUMNS``), each row's slot and its span ``(link index, start, stop, column
    (stop − start,))``, ``column`` the contact's column of ``tracked`` at each sample.

    Columns (``data.schema``): ``start``, ``end`` [s]; ``duration`` [s]; ``link``; ``fx fy
    fz`` [N]: the contact's mean world force; ``force_mean_n`` [N]: its mean |F|; ``px py pz``
    [m]: its mean point in the world; ``lx ly lz`` [m]: in the link frame; ``cost_mean``
    [m]: mean locate cost of that link over the event's single-contact samples; ``samples``;
    ``stance``, ``force_std_n`` (``EventNoise``), ``unobservable`` (False) and
    ``candidates`` (``""``): decided elsewhere. With the single stretches' ``evidence``
    parts (``torque, geometry``, ``(N, L)`` [nats] each, ``evidence_parts``; NaN elsewhere)
    and ``params``: ``link_probability``, ``runner_up``, ``runner_up_probability``,
    ``ambiguous`` and ``link_set`` (``event_posterior`` over its single-contact samples,
    ``_hypothesis_posterior`` over each run of several contacts it crosses; without: NaN,
    ``""``, NaN, False, the link); ``slot``; ``partners``: the links of the events
    overlapping it, ``;``-joined in order of their start; ``kind``: ``"payload"`` for an event
    within the samples of ``payload (N,)`` (``payload_runs``; None: none), else
    ``"contact"``. An event without a sample of several contacts has exactly the values of a
    single-contact track. ``reference``, ``memo``: ``event_posterior``'s.
    """
    spans: list[tuple[int, int, int, IntArray]] = []
    unlocated = contact & ~tracked.multi & (tracked.links[:, 0] < 0)
    for start, stop in true_runs(unlocated):
        spans.append((-1, start, stop, np.zeros(stop - start, dtype=np.int64)))
    # the tracked links, ascending (as np.unique)
    for k in np.flatnonzero(np.bincount(tracked.links[tracked.links >= 0])).tolist():
        present = tracked.links == k
        for start, stop in true_runs(present.any(axis=1)):
            spans.append((int(k), start, stop,
                           np.argmax(present[start:stop], axis=1).astype(np.int64)))
    magnitude = np.linalg.norm(force_world, axis=1)
    strength = np.array([_mean_magnitude(tracked, magnitude, span) for span in spans])
    slot_of_event = _assign_slots(spans, strength, len(t))
    order = sorted(range(len(spans)), key=lambda i: (spans[i][1], slot_of_event[i]))
    spans = [spans[i] for i in order]
    slot_of_event = [slot_of_event[i] for i in order]
    columns: dict[str, list[Any]] = {name: [] for name in EVENTS_COLUMNS}
    for slot, span in zip(slot_of_event, spans, strict=True):
        k, start, stop, _ = span
        partners = [located.links[other[0]] for other in spans
                    if other is not span and other[0] >= 0 and other[1] < stop
                    and start < other[2]]
        if tracked.multi[start:stop].any():
            values = _several_event_row(t, located, tracked, span, noise, evidence, params,
                                        partners, reference)
        else:
            values = _single_event_row(t, force_world, located, magnitude, k,
                                       slice(start, stop), noise, evidence, params, reference,
                                       memo)
        kind = EVENT_PAYLOAD if payload is not None and payload[start] else EVENT_CONTACT
        for name, value in zip(EVENTS_COLUMNS, (*values, slot,
                                                ";".join(dict.fromkeys(partners)), kind),
                               strict=True):
            columns[name].append(value)
    typed: dict[str, Any] = {"link": str, "samples": np.int64, "stance": str,
                             "unobservable": bool, "candidates": str, "runner_up": str,
                             "ambiguous": bool, "link_set": str, "slot": np.int64,
                             "partners": str, "kind": str}
    text = [name for name in EVENTS_COLUMNS if typed.get(name) is str]
    # the text columns as slices of one string array: one conversion instead of seven
    strings = pd.array([value for name in text for value in columns[name]], dtype="str")
    rows = len(spans)
    sliced = {name: strings[i * rows:(i + 1) * rows] for i, name in enumerate(text)}
    table = pd.DataFrame({name: (sliced[name] if name in sliced else
                                 np.asarray(columns[name], dtype=typed.get(name, float)))
                          for name in EVENTS_COLUMNS})
    return table, slot_of_event, spans


def _mean_magnitude(tracked: TrackedContacts, magnitude: FloatArray,
                    span: tuple[int, int, int, IntArray]) -> float:
    """Mean |F| [N] of one event's contact (the total force's for an unlocated one)."""
    k, start, stop, column = span
    if k < 0:
        return float(magnitude[start:stop].mean())
    norms = np.linalg.norm(span_values(tracked.force, start, stop, column), axis=1)
    return float(np.nanmean(norms)) if np.isfinite(norms).any() else 0.0


def span_values(values: FloatArray, start: int, stop: int, column: IntArray) -> FloatArray:
    """``values[start + i, column[i]]`` over a span's samples, ``(stop − start, ...)`` from
    ``values (N, C, ...)``: a view where the span keeps one column (the usual case), else
    gathered."""
    if column.size and bool((column == column[0]).all()):
        return np.asarray(values[start:stop, int(column[0])])
    return np.asarray(values[np.arange(start, stop), column])


def _assign_slots(spans: list[tuple[int, int, int, IntArray]], strength: FloatArray,
                  n: int) -> list[int]:
    """Each span's slot: in decreasing order of ``strength`` (ties: earlier first), the
    lowest slot free over its whole life."""
    busy: list[BoolArray] = []
    slots = [0] * len(spans)
    for i in sorted(range(len(spans)), key=lambda i: (-strength[i], spans[i][1])):
        _, start, stop, _ = spans[i]
        free = [s for s, taken in enumerate(busy) if not taken[start:stop].any()]
        if not free:
            busy.append(np.zeros(n, dtype=bool))
            free = [len(busy) - 1]
        slots[i] = free[0]
        busy[free[0]][start:stop] = True
    return slots


def _single_event_row(t: FloatArray, force_world: FloatArray, located: LocateResult,
                      magnitude: FloatArray, k: int, part: slice, noise: EventNoise | None,
                      evidence: tuple[FloatArray, FloatArray] | None,
                      params: TrackParams | None, reference: bool = False,
                      memo: PosteriorMemo | None = None) -> tuple[Any, ...]:
    """The values of an event of one contact alone, ``EVENTS_COLUMNS`` up to ``link_set``."""
    start, stop = int(part.start), int(part.stop)
    mean_world = mean_link = np.full(3, np.nan)
    cost_mean = np.nan
    if k >= 0:
        mean_world = nan_column_means(located.point_world[part, k])
        mean_link = nan_column_means(located.point_link[part, k])
        with np.errstate(all="ignore"):
            costs = located.cost[part, k]
            if np.isfinite(costs).any():
                cost_mean = float(np.nanmean(costs))
    # no posterior: the link alone is its set (``data.schema``)
    posterior: tuple[Any, ...] = (float("nan"), "", float("nan"), False,
                                  located.links[k] if k >= 0 else "")
    if k >= 0 and evidence is not None and params is not None:
        single = _single_posterior(evidence, noise, part, params, k, located.links, reference,
                                   memo)
        if single is not None:
            probability, runner, runner_probability, members = single
            ambiguous = bool(probability < params.confidence)
            posterior = (probability, runner, runner_probability, ambiguous,
                         ";".join(members) if ambiguous else located.links[k])
    force = force_world[part].mean(axis=0)
    return (float(t[start]), float(t[stop - 1]), float(t[stop - 1] - t[start]),
            located.links[k] if k >= 0 else "", *force.tolist(),
            float(magnitude[part].mean()), *mean_world.tolist(), *mean_link.tolist(),
            cost_mean, stop - start,
            noise.stance_name(part) if noise is not None else "",
            noise.force_std(part) if noise is not None else float("nan"), False, "",
            *posterior)


def nan_column_means(values: FloatArray) -> FloatArray:
    """``np.nanmean(values, axis=0)`` of ``values (n, c)`` where one of them is finite, else
    NaN ``(c,)``: the sums row after row, as numpy's (compiled, ``_nan_column_means``)."""
    means = np.full(values.shape[1], np.nan)
    _nan_column_means(values, means)
    return means


@_jit
def _nan_column_means(values: FloatArray, means: FloatArray) -> None:
    """``nan_column_means`` into ``means (c,)`` (NaN as allocated when nothing is finite)."""
    n, columns = values.shape
    sums = np.zeros(columns)
    counts = np.zeros(columns)
    finite = False
    for i in range(n):
        for j in range(columns):
            value = values[i, j]
            if value == value:
                sums[j] += value
                counts[j] += 1.0
                if not finite and np.isfinite(value):
                    finite = True
    if finite:
        for j in range(columns):
            means[j] = sums[j] / counts[j]


def _single_posterior(evidence: tuple[FloatArray, FloatArray], noise: EventNoise | None,
                      part: slice, params: TrackParams, k: int, links: tuple[str, ...],
                      reference: bool = False, memo: PosteriorMemo | None = None
                      ) -> tuple[float, str, float, list[str]] | None:
    """Link ``k``'s posterior over the single-contact samples of ``part``
    (``event_posterior``), the runner-up and its posterior, and the smallest link set
    reaching ``confidence`` (None: no such sample)."""
    probability = event_posterior(evidence, noise, part, params, reference, memo)
    if not np.isfinite(probability[k]):
        return None
    rivals = np.where(np.arange(len(probability)) == k, -np.inf, probability)
    other = int(np.argmax(rivals)) if len(probability) > 1 else -1
    return (float(probability[k]), links[other] if other >= 0 else "",
            float(probability[other]) if other >= 0 else float("nan"),
            link_set(probability, links, params.confidence))


def _hypothesis_posterior(run: Hypotheses, lo: int, hi: int, k: int, together: set[int]
                          ) -> tuple[float, int, dict[int, float]] | None:
    """Link ``k``'s posterior over the samples ``lo:hi`` of a multi-contact ``run``: the
    posterior of each of its link sets (``link_posterior`` of their mean evidence, counted
    once), summed over the sets holding ``k``; the samples with a kept set; and, per link of
    a set without ``k`` that is not among ``together`` (the links tracked with ``k``), the
    posterior of the sets it is in: the links that would take ``k``'s place (None: no sample
    kept a set)."""
    rows = slice(lo - run.start, hi - run.start)
    kept = (run.row[rows] >= 0).any(axis=1)
    m = int(kept.sum())
    if m == 0:
        return None
    part = run.evidence[rows][kept]
    # the sets' χ² mixes the torque residual and the surface misfit, a bias of the surface
    # model that a single event counts once: not told apart, the whole evidence counts once
    probability = link_posterior(np.zeros_like(part), part, 0.0)
    holds = (run.keys == k).any(axis=1)
    rivals: dict[int, float] = {}
    for h in np.flatnonzero(~holds).tolist():
        for other in run.keys[h].tolist():
            if other not in together:
                rivals[other] = rivals.get(other, 0.0) + float(probability[h])
    return float(probability[holds].sum()), m, rivals


def _several_event_row(t: FloatArray, located: LocateResult, tracked: TrackedContacts,
                       span: tuple[int, int, int, IntArray], noise: EventNoise | None,
                       evidence: tuple[FloatArray, FloatArray] | None,
                       params: TrackParams | None, partners: list[str],
                       reference: bool = False) -> tuple[Any, ...]:
    """The values of an event that shares samples with other contacts, ``EVENTS_COLUMNS``
    up to ``link_set``: the contact's own force and points (means over the samples where
    they are known); its posterior pieces (its single-contact samples, each multi-contact
    run it crosses: the lower of the posteriors over the event's samples and over the whole
    run) pooled by their samples, the most doubtful piece naming the runner-up;
    ``ambiguous`` when that posterior is below ``confidence`` or the Jacobians separate its
    chosen sets on less than ``separable_share`` of its samples (then ``link_set`` also
    names the links tracked with it: the pair is not told apart)."""
    k, start, stop, column = span
    part = slice(start, stop)
    rows = np.arange(start, stop)
    force = tracked.force[rows, column]
    with np.errstate(all="ignore"):
        mean_force = (np.nanmean(force, axis=0) if np.isfinite(force).any()
                      else np.full(3, np.nan))
        norms = np.linalg.norm(force, axis=1)
        force_mean = float(np.nanmean(norms)) if np.isfinite(norms).any() else float("nan")
        means = [np.nanmean(points, axis=0) if np.isfinite(points).any() else np.full(3, np.nan)
                 for points in (tracked.point_world[rows, column],
                                tracked.point_link[rows, column])]
        single = rows[~tracked.multi[part]]
        costs = located.cost[single, k] if single.size else np.zeros(0)
        cost_mean = float(np.nanmean(costs)) if np.isfinite(costs).any() else float("nan")
    posterior: tuple[Any, ...] = (float("nan"), "", float("nan"), False, located.links[k])
    if evidence is not None and params is not None:
        posterior = _several_posterior(tracked, span, located.links, noise, evidence, params,
                                       partners, reference)
    return (float(t[start]), float(t[stop - 1]), float(t[stop - 1] - t[start]),
            located.links[k], *mean_force.tolist(), force_mean, *means[0].tolist(),
            *means[1].tolist(), cost_mean, stop - start,
            noise.stance_name(part) if noise is not None else "",
            noise.force_std(part) if noise is not None else float("nan"), False, "",
            *posterior)


def _several_posterior(tracked: TrackedContacts, span: tuple[int, int, int, IntArray],
                       links: tuple[str, ...], noise: EventNoise | None,
                       evidence: tuple[FloatArray, FloatArray], params: TrackParams,
                       partners: list[str], reference: bool = False) -> tuple[Any, ...]:
    """The posterior columns of an event with partners (``_several_event_row``): each piece
    gives its link's probability, its samples and the probability of each rival link; the
    ``link_set`` is the links of every piece's smallest set reaching ``confidence``, most
    probable first, and the event's own link."""
    k, start, stop, _ = span
    pieces: list[tuple[float, int, dict[str, float]]] = []
    single = event_posterior(evidence, noise, slice(start, stop), params, reference)
    if np.isfinite(single[k]):
        rows = (np.isfinite(evidence[0][start:stop]).all(axis=1)
                & np.isfinite(evidence[1][start:stop]).all(axis=1))
        pieces.append((float(single[k]), int(rows.sum()),
                       {links[j]: float(single[j]) for j in range(len(links)) if j != k}))
    separable: list[FloatArray] = []
    for run in tracked.runs:
        lo, hi = max(start, run.start), min(stop, run.stop)
        if lo >= hi:
            continue
        separable.append(run.separable[lo - run.start:hi - run.start])
        together = set(tracked.links[lo:hi].ravel().tolist()) - {-1}
        # over the event's samples, and over the whole run: a rival set that the Viterbi
        # path kept for the neighbouring samples is a rival of this contact too
        found = [f for f in (_hypothesis_posterior(run, lo, hi, k, together),
                             _hypothesis_posterior(run, run.start, run.stop, k, together))
                 if f is not None]
        if found:
            probability, _, rivals = min(found, key=lambda f: f[0])
            pieces.append((probability, found[0][1],
                           {links[j]: mass for j, mass in rivals.items()}))
    shares = np.concatenate(separable) if separable else np.zeros(0)
    shares = shares[np.isfinite(shares)]
    inseparable = bool(shares.size and float(shares.mean()) < params.separable_share)
    mass: dict[str, float] = {}
    for probability, _, others in pieces:
        ranked: list[tuple[str, float]] = sorted([(links[k], probability), *others.items()],
                                                 key=lambda item: -item[1])
        total = 0.0
        for name, value in ranked:
            mass[name] = max(mass.get(name, 0.0), value)
            total += value
            if total >= params.confidence - 1e-12:
                break
    members = [name for name, _ in sorted(mass.items(), key=lambda item: -item[1])]
    members = list(dict.fromkeys([*members, links[k], *(partners if inseparable else [])]))
    if not pieces:
        return (float("nan"), "", float("nan"), inseparable,
                ";".join(members) if inseparable else links[k])
    weight = sum(piece[1] for piece in pieces)
    probability = (pieces[0][0] if len(pieces) == 1 else
                   float(sum(piece[0] * piece[1] for piece in pieces) / max(weight, 1)))
    doubtful = min(pieces, key=lambda piece: piece[0])
    runner = max(doubtful[2].items(), key=lambda item: item[1], default=("", float("nan")))
    ambiguous = bool(probability < params.confidence) or inseparable
    return (probability, runner[0], float(runner[1]), ambiguous,
            ";".join(members) if ambiguous else links[k])
