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
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from virtualskin.data.schema import EVENTS_COLUMNS
from virtualskin.errors import PipelineError
from virtualskin.models.conventions import BoolArray, FloatArray, IntArray
from virtualskin.pipeline.stages import observability
from virtualskin.pipeline.stages.locate import LocateResult

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel
    from virtualskin.pipeline.stages.contacts import Contacts

OBSERVABILITY_POSES = 3
"""Samples of an event at which ``flag_observability`` tests what can explain its link."""

BIAS_RATIO = 0.055
"""Default ``TrackParams.bias_ratio`` (fitted: docs/estimator-locate.md, "Link posterior")."""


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

    def __post_init__(self) -> None:
        if not self.on_threshold_n >= self.off_threshold_n >= 0.0:
            raise PipelineError("track needs on_threshold_n ≥ off_threshold_n ≥ 0, got "
                                f"{self.on_threshold_n} and {self.off_threshold_n}")
        for name in ("min_on_s", "min_off_s", "switch_penalty"):
            if not getattr(self, name) >= 0.0:
                raise PipelineError(f"track {name} must be ≥ 0, got {getattr(self, name)}")
        for name in ("max_evidence", "noise_floor_nm"):
            if not getattr(self, name) > 0.0:
                raise PipelineError(f"track {name} must be > 0, got {getattr(self, name)}")
        if not 0.0 < self.confidence <= 1.0:
            raise PipelineError(f"track confidence must be in (0, 1], got {self.confidence}")
        if not (np.isfinite(self.bias_ratio) and self.bias_ratio >= 0.0):
            raise PipelineError(f"track bias_ratio must be ≥ 0, got {self.bias_ratio}")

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


@dataclass(frozen=True)
class Track:
    """Output of ``track`` for N samples.

    ``contact (N,)`` bool; ``link (N,)`` int64 index into the locate result's ``links``
    (−1 outside contacts, and in a contact none of whose samples could be located);
    ``events``: one row per event (``data.schema.EVENTS_COLUMNS``).
    """

    contact: BoolArray
    link: IntArray
    events: pd.DataFrame


def contact_hysteresis(t: FloatArray, magnitude: FloatArray, params: TrackParams) -> BoolArray:
    """Contact flags ``(N,)`` from |F| ``(N,)`` [N] at times ``t (N,)`` [s] (see module doc)."""
    t = np.asarray(t, dtype=float)
    magnitude = np.nan_to_num(np.asarray(magnitude, dtype=float), nan=0.0)
    contact = np.zeros(len(t), dtype=bool)
    on = False
    run_start = -1  # first sample of the current run beyond the switching threshold
    for i in range(len(t)):
        beyond = magnitude[i] < params.off_threshold_n if on else (
            magnitude[i] >= params.on_threshold_n)
        if not beyond:
            run_start = -1
        else:
            if run_start < 0:
                run_start = i
            if t[i] - t[run_start] >= (params.min_off_s if on else params.min_on_s):
                on = not on
                contact[run_start: i + 1] = on
                run_start = -1
                continue
        contact[i] = on
    return contact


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
    log_likelihood = -weight * torque.mean(axis=0) - np.asarray(geometry).mean(axis=0)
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
    sample's best link, so the forward pass keeps, per sample, that link, its value plus the
    penalty and the path values (three numpy calls per sample, vectorized over links); which
    links switched is then one comparison over all samples.
    """
    n, n_links = evidence.shape
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    evidence = np.ascontiguousarray(evidence, dtype=float)
    values = np.empty((n, n_links))  # values[i]: the path values after sample i
    values[0] = evidence[0]
    value = values[0]
    best = np.zeros(n, dtype=np.int64)  # best[i]: the best link at sample i − 1
    threshold = np.empty(n)  # threshold[i]: that link's value + the switch penalty
    for i in range(1, n):
        k = int(value.argmin())
        best[i] = k
        threshold[i] = limit = value[k] + switch_penalty
        value = np.minimum(value, limit, out=values[i])
        value += evidence[i]
    # switched[i, l]: link l at sample i came from best[i] (its own path cost more)
    switched = np.zeros((n, n_links), dtype=bool)
    np.greater(values[:-1], threshold[1:, None], out=switched[1:])
    path = np.empty(n, dtype=np.int64)
    path[-1] = int(np.argmin(value))
    for i in range(n - 1, 0, -1):
        path[i - 1] = best[i] if switched[i, path[i]] else path[i]
    return path


def _most_probable(path: IntArray, evidence: tuple[FloatArray, FloatArray],
                   noise: EventNoise | None, params: TrackParams, offset: int) -> IntArray:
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
                                      params)
        if np.isfinite(probability).all():
            out[start:stop] = int(np.argmax(probability))
    return out


def true_runs(flags: BoolArray) -> list[tuple[int, int]]:
    """Runs of True as ``(start, stop)`` index pairs (stop exclusive)."""
    padded = np.concatenate([[False], np.asarray(flags, dtype=bool), [False]]).astype(np.int8)
    change = np.flatnonzero(np.diff(padded))
    return list(zip(change[0::2].tolist(), change[1::2].tolist(), strict=True))


def run_track(t: FloatArray, force_world: FloatArray, located: LocateResult,
              params: TrackParams, noise: EventNoise | None = None,
              robot: RobotModel | None = None, q: FloatArray | None = None,
              contacts: Contacts | None = None) -> Track:
    """``track`` on N samples: ``t (N,)`` [s], ``force_world (N, 3)`` [N] (ungated, world),
    ``located`` the ``locate`` result of the same samples; ``noise``: the events' stance and
    force uncertainty (None: empty stance, NaN ``force_std_n``); ``robot`` and the state's
    ``q (N, nq)``: the events' observability (``flag_observability``; None: not flagged);
    ``contacts``: the ``contacts`` stage's model selection and multi-contact hypotheses of the
    same samples (None: one contact at most)."""
    t = np.asarray(t, dtype=float)
    force_world = np.asarray(force_world, dtype=float)
    if force_world.shape != (len(t), 3) or len(located) != len(t):
        raise PipelineError(f"track: t {t.shape}, force_world {force_world.shape} and locate "
                            f"({len(located)} samples) disagree")
    magnitude = np.linalg.norm(force_world, axis=1)
    contact = contact_hysteresis(t, magnitude, params)
    sigma_g = (located.geometry_sigma if len(located.geometry_sigma) == len(located.links)
               else np.full(len(located.links), 0.01))
    link = np.full(len(t), -1, dtype=np.int64)
    # the posterior's evidence parts; NaN: not in a contact or not located
    torque, geometry = np.full(located.e1.shape, np.nan), np.full(located.e1.shape, np.nan)
    for start, stop in true_runs(contact):
        part = located.e1[start:stop]
        if np.isfinite(part).any():  # no location at all: no link ("")
            spread = (located.spread[start:stop] if located.spread.shape == located.e1.shape
                      else None)
            gap = located.gap[start:stop]
            path = viterbi_links(link_evidence(part, gap, sigma_g, located.dof, params, spread),
                                 params.switch_penalty)
            torque[start:stop], geometry[start:stop] = evidence_parts(
                part, gap, sigma_g, located.dof, params, spread)
            # an unsplit contact takes its posterior's argmax; a switch Viterbi found stands
            link[start:stop] = (_most_probable(path, (torque, geometry), noise, params, start)
                                if np.all(path == path[0]) else path)
    events = events_table(t, force_world, located, contact, link, noise, (torque, geometry),
                          params)
    if robot is not None and q is not None:
        events = flag_observability(events, robot, t, q)
    return Track(contact, link, events)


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
                    part: slice, params: TrackParams) -> FloatArray:
    """The posterior ``(L,)`` over links of the event ``part`` from the per-sample evidence
    parts ``(torque, geometry)``, ``(N, L)`` each (``evidence_parts``; NaN rows: not
    located): its located samples' mean torque evidence counted with ``effective_evidence``
    of their effective number (``noise``; None: independent samples) and the bias share
    ``params.bias_ratio`` + the friction band's (``EventNoise.bias_share``), its mean
    geometric evidence once (``link_posterior``)."""
    torque, geometry = evidence[0][part], evidence[1][part]
    rows = np.isfinite(torque).all(axis=1) & np.isfinite(geometry).all(axis=1)
    n = int(rows.sum())
    effective = noise.effective_samples(n) if noise is not None else float(n)
    bias = params.bias_ratio + (noise.bias_share(part) if noise is not None else 0.0)
    return link_posterior(torque[rows], geometry[rows], effective_evidence(effective, bias))


def events_table(t: FloatArray, force_world: FloatArray, located: LocateResult,
                 contact: BoolArray, link: IntArray, noise: EventNoise | None = None,
                 evidence: tuple[FloatArray, FloatArray] | None = None,
                 params: TrackParams | None = None) -> pd.DataFrame:
    """One row per contact event (a maximal run of samples in contact on one tracked link).

    ``start``, ``end`` [s]: first and last sample times; ``duration`` [s]; ``link``;
    ``fx fy fz`` [N]: mean world force; ``force_mean_n`` [N]: mean |F|; ``px py pz`` [m]:
    mean point in the world; ``lx ly lz`` [m]: mean point in the link frame;
    ``cost_mean`` [m]: mean cost of that link; ``samples``; ``stance``, ``force_std_n``
    (``EventNoise``), ``unobservable`` (False) and ``candidates`` (``""``): the observability
    of the link is decided elsewhere. With the per-sample ``evidence`` parts (``torque,
    geometry``, ``(N, L)`` [nats] each, ``evidence_parts``; NaN: not located) and
    ``params``: ``link_probability``, ``runner_up``, ``runner_up_probability``, ``ambiguous``
    and ``link_set`` from ``event_posterior`` (without: NaN, ``""``, NaN, False, ``""``; and
    so for an event without a link or a located sample).
    """
    keyed = np.where(contact, link, -2)
    boundaries = np.flatnonzero(np.diff(keyed)) + 1
    starts = np.concatenate([[0], boundaries]).astype(np.int64)
    stops = np.concatenate([boundaries, [len(t)]]).astype(np.int64)
    chosen = (stops > starts) & contact[np.minimum(starts, len(t) - 1)] if len(t) else \
        np.zeros(0, dtype=bool)
    starts, stops = starts[chosen], stops[chosen]
    columns: dict[str, list[Any]] = {name: [] for name in EVENTS_COLUMNS}
    magnitude = np.linalg.norm(force_world, axis=1)
    for start, stop in zip(starts.tolist(), stops.tolist(), strict=True):
        k = int(link[start])
        part = slice(start, stop)
        mean_world = mean_link = np.full(3, np.nan)
        cost_mean = np.nan
        if k >= 0:
            with np.errstate(all="ignore"):
                point_world = located.point_world[part, k]
                point_link = located.point_link[part, k]
                if np.isfinite(point_world).any():
                    mean_world = np.nanmean(point_world, axis=0)
                if np.isfinite(point_link).any():
                    mean_link = np.nanmean(point_link, axis=0)
                costs = located.cost[part, k]
                if np.isfinite(costs).any():
                    cost_mean = float(np.nanmean(costs))
        # no posterior: the link alone is its set (``data.schema``)
        posterior: tuple[Any, ...] = (float("nan"), "", float("nan"), False,
                                      located.links[k] if k >= 0 else "")
        if k >= 0 and evidence is not None and params is not None:
            probability = event_posterior(evidence, noise, part, params)
            if np.isfinite(probability[k]):
                rivals = np.where(np.arange(len(probability)) == k, -np.inf, probability)
                other = int(np.argmax(rivals)) if len(probability) > 1 else -1
                ambiguous = bool(probability[k] < params.confidence)
                members = link_set(probability, located.links, params.confidence)
                posterior = (float(probability[k]), located.links[other] if other >= 0 else "",
                             float(probability[other]) if other >= 0 else float("nan"),
                             ambiguous,
                             ";".join(members) if ambiguous else located.links[k])
        force = force_world[part].mean(axis=0)
        values = (float(t[start]), float(t[stop - 1]), float(t[stop - 1] - t[start]),
                  located.links[k] if k >= 0 else "", *force.tolist(),
                  float(magnitude[part].mean()), *mean_world.tolist(), *mean_link.tolist(),
                  cost_mean, stop - start,
                  noise.stance_name(part) if noise is not None else "",
                  noise.force_std(part) if noise is not None else float("nan"), False, "",
                  *posterior)
        for name, value in zip(EVENTS_COLUMNS, values, strict=True):
            columns[name].append(value)
    typed: dict[str, Any] = {"link": str, "samples": np.int64, "stance": str,
                             "unobservable": bool, "candidates": str, "runner_up": str,
                             "ambiguous": bool, "link_set": str}
    return pd.DataFrame({name: (pd.Series(columns[name], dtype=typed[name]) if name in typed
                                and typed[name] is str else
                                np.asarray(columns[name], dtype=typed.get(name, float)))
                         for name in EVENTS_COLUMNS})
