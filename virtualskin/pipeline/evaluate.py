"""Estimates against truth: force, direction, link and point errors over the truth plateau.

The *plateau* is where the truth force is established: samples with |F_truth| ≥
``plateau_fraction`` (95 %) of the largest |F_truth| of the contact event it belongs to (a
maximal run of samples with a truth link), so ramps up and down are left out and each
push of a log with several counts at its own strength. Metrics (medians unless said):

- ``force_err_median_n`` [N]: |F̂ − F|; ``force_rel_err_median``: |F̂ − F| / |F|;
  ``direction_err_median_deg`` [°]: angle between F̂ and F; ``force_mag_rms_err_n`` [N]:
  RMS of |F̂| − |F|. F̂ is the ungated force (``fx fy fz``).
- ``link_accuracy``: share of plateau samples whose tracked ``link`` is the truth link
  ("" counts wrong). ``link_raw_accuracy``: the same for the single-sample ``link_raw``.
- ``point_err_median_m`` [m]: distance between the reported point and the truth point,
  over plateau samples with a reported point (``point_samples`` of them).
- ``false_force_rms_n`` [N]: RMS of |F̂| over samples with no truth force, outside the tare
  window and at least ``quiet_guard_s`` from any truth force and from any payload event
  (``quiet_samples``).
- Payloads: the truth never includes a payload (DESIGN.md), so the events of kind
  ``payload`` (``data.schema.EVENT_KINDS``: a load the track judged carried) are neither
  false force nor false events, and count in none of the event metrics below.
  ``payload_events``: how many there are; ``payload_duration_s`` [s]: the time they cover
  (overlaps once); ``payload_samples``: their samples. An events table written before
  ``kind`` has none.

Each metric comes with its sample count; a metric without samples is None.

Episodes and events (``evaluate_frames(..., events=)``, the events table of the same run):

- An *episode* is a maximal run of samples with the same non-empty truth link. Its ``link``
  is the majority of the estimates' per-sample ``link`` over its plateau ("" — no contact —
  takes part; a tie goes to the link seen first on the plateau). Its ``link_set``,
  ``probability`` and ``ambiguous`` are those of the event covering most of its plateau
  samples (a tie goes to the earlier event); an episode no event covers has probability
  None, is not ambiguous and its set is its ``link``. ``right_strict``: ``link`` is the
  truth link and the episode is not ambiguous ("A or B" counts wrong); ``right_set``: the
  truth link is in ``link_set``. ``episodes`` holds ``count``, ``strict`` and ``set`` (the
  shares right, None without episodes), ``ambiguous_share`` and ``per_episode``.
- ``reliability``: ten bins of ``link_probability``, [0, 0.1), …, [0.9, 1.0], each with its
  ``events``, the ``right`` ones, their ``fraction`` and ``mean_probability`` (None when
  empty). An event is right when its ``link`` is the truth link held by most of its samples
  that have one (a tie goes to the truth link seen first); events without any truth link
  over them are false contacts, left out of the bins and counted as ``false_events``.
- Events tables written before the confidence columns (no ``link_probability``) evaluate as
  probability NaN, not ambiguous, set = {``link``}; events with a NaN probability stay out
  of the bins (``unrated_events`` counts them).

Several contacts (``contacts``), from the true slots ``truth.<k>.*`` (without them, the
single truth columns as one slot) and the estimated slots ``c<k>.*`` with their number
``contacts`` (without them, ``link``, ``px py pz`` and the total ``fx fy fz`` as one slot,
the ``contact`` flag as the number); ``truth_slots`` and ``slots`` say how many were read:

- A true contact is *active* where its slot has a link and |F| > 0; its *episode* is a
  maximal run of its slot on one link, and it is on its plateau at ≥ ``plateau_fraction``
  of its episode's peak |F|. A *plateau sample* has ≥ 1 active contact, every one on its
  plateau; it is *single* with one, *multi* with two or more (``plateau_samples``,
  ``single_samples``, ``multi_samples``).
- ``count_right``: share of plateau samples whose estimated ``contacts`` equals the number
  of active true contacts. ``phantom``: share of single plateau samples with ≥ 2 estimated.
- Matching, per sample: the estimated contacts (slots with a link) to the active true ones
  by a Hungarian assignment (``match_contacts``) of cost (``match_cost``)
  ``LINK_MISMATCH_COST_M`` when the links differ plus the point distance [m], so links
  pair first and the point distance decides among wrong links; min(true, estimated) pairs.
- Over multi plateau samples: ``links_right``, the share of the true contacts
  (``multi_contacts`` of them) matched to an estimate on their link;
  ``force_rel_err_median``, the median of |F̂_k − F_k| / |F_k| over the matched pairs
  (``matched_contacts``); ``point_err_median_m`` [m], the median point distance over the
  pairs with both points (``point_matches``). A missed contact has no pair: it shows in
  ``count_right`` and ``links_right``, not in the errors.
- ``multi_episodes``: an episode of several contacts is a maximal run of samples with the
  same set of ≥ 2 active true links (those without a multi plateau sample are left out).
  It is ``right`` when more than half of its multi plateau samples have exactly the true
  set as their estimated links; ``links`` is the estimated set seen most often there (a tie:
  the first seen). ``count``, ``both_right`` (the share right, None without episodes) and
  ``per_episode`` (``truth_links``, ``start``, ``end`` [s], ``links``, ``right``,
  ``plateau_samples``).
"""

from __future__ import annotations

import itertools
import json
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment

from virtualskin.data import schema
from virtualskin.data.dataset import load_dataset
from virtualskin.errors import PipelineError
from virtualskin.files import atomic_write_text
from virtualskin.pipeline.stages.registry import provider
from virtualskin.pipeline.stages.wrench import TARE_S

TRUTH_COLUMNS = (*schema.TRUTH_FORCE_COLUMNS, *schema.TRUTH_POINT_COLUMNS, schema.TRUTH_LINK)
"""The truth columns a dataset needs to be evaluated (``data.schema``)."""
EVENT_COLUMNS = ("start", "end", "link")
"""The events columns episodes and reliability need; ``link_probability``, ``ambiguous``
and ``link_set`` are read when present (old tables lack them)."""
RELIABILITY_BINS = 10
"""Bins of ``link_probability`` in the reliability table, each 1/10 wide."""
ESTIMATE_COLUMNS = (schema.TIME, *schema.ESTIMATE_FORCE_COLUMNS, "link", "link_raw",
                    *schema.ESTIMATE_POINT_COLUMNS, "contact")
"""The estimates columns the metrics read (``data.schema.ESTIMATES_COLUMNS``)."""


@dataclass(frozen=True)
class EvaluateParams:
    """``plateau_fraction``: share of an event's peak |F_truth| that marks the plateau.
    ``tare_s`` [s]: initial window left out of the false-force metric (the tare's).
    ``quiet_guard_s`` [s]: margin around truth forces also left out of it."""

    plateau_fraction: float = 0.95
    tare_s: float = TARE_S
    quiet_guard_s: float = 0.2

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _median(values: np.ndarray) -> float | None:
    return float(np.median(values)) if len(values) else None


def _rms(values: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(values**2))) if len(values) else None


def plateau_mask(truth_force: np.ndarray, truth_link: np.ndarray, fraction: float) -> np.ndarray:
    """``(N,)`` bool: samples at ≥ ``fraction`` of their own event's peak |F_truth|."""
    magnitude = np.linalg.norm(truth_force, axis=1)
    active = (truth_link != "") & (magnitude > 0)
    mask = np.zeros(len(magnitude), dtype=bool)
    padded = np.concatenate([[False], active, [False]]).astype(np.int8)
    change = np.flatnonzero(np.diff(padded))
    for start, stop in zip(change[0::2], change[1::2], strict=True):
        peak = magnitude[start:stop].max()
        mask[start:stop] = magnitude[start:stop] >= fraction * peak
    return mask


def _first_majority(values: np.ndarray) -> str:
    """The most frequent string of ``values`` (a tie goes to the one seen first; "" if none)."""
    if not len(values):
        return ""
    names, first, counts = np.unique(values, return_index=True, return_counts=True)
    best = counts == counts.max()
    return str(names[best][np.argmin(first[best])])


def _runs(labels: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` index ranges of the maximal runs of one non-empty label."""
    change = np.flatnonzero(labels[1:] != labels[:-1]) + 1
    bounds = np.concatenate([[0], change, [len(labels)]])
    return [(int(a), int(b)) for a, b in itertools.pairwise(bounds)
            if b > a and labels[a] != ""]


def event_confidence(events: pd.DataFrame) -> pd.DataFrame:
    """``events`` with ``link_probability`` (float), ``ambiguous`` (bool), ``link_set``
    (str) and ``kind`` (str) filled in the way an events table without them (written before
    they existed) reads: probability NaN, not ambiguous, set = the link, kind
    ``"contact"``."""
    missing = [c for c in EVENT_COLUMNS if c not in events.columns]
    if missing:
        raise PipelineError("the events table lacks " + ", ".join(missing))
    out = events.copy()
    out["link"] = out["link"].fillna("").astype(str)
    if "link_probability" in out.columns:
        out["link_probability"] = pd.to_numeric(out["link_probability"]).astype(float)
    else:
        out["link_probability"] = np.nan
    if "ambiguous" in out.columns:
        out["ambiguous"] = out["ambiguous"].fillna(False).astype(bool)
    else:
        out["ambiguous"] = False
    if "link_set" in out.columns:
        sets = out["link_set"].fillna("").astype(str)
        out["link_set"] = sets.where(sets != "", out["link"])
    else:
        out["link_set"] = out["link"]
    default = schema.EVENTS_DEFAULTS[schema.EVENTS_KIND]
    out[schema.EVENTS_KIND] = (out[schema.EVENTS_KIND].fillna(default).astype(str)
                               if schema.EVENTS_KIND in out.columns else default)
    return out


def split_payload_events(events: pd.DataFrame | None
                         ) -> tuple[pd.DataFrame | None, pd.DataFrame | None]:
    """``(contacts, payloads)``: the rows of ``events`` (as ``event_confidence`` returns it;
    None: no events table, then both None) of kind ``"contact"`` and of kind ``"payload"``."""
    if events is None:
        return None, None
    payload = events[schema.EVENTS_KIND].to_numpy() == "payload"
    return (events[~payload].reset_index(drop=True), events[payload].reset_index(drop=True))


def event_mask(t: np.ndarray, events: pd.DataFrame | None, margin: float = 0.0) -> np.ndarray:
    """``(N,)`` bool: the samples at times ``t`` [s] (N,) within ``margin`` [s] of an event's
    ``[start, end]`` (None or no rows: none)."""
    inside = np.zeros(len(t), dtype=bool)
    for start, end in (zip(events["start"].to_numpy(dtype=float),
                           events["end"].to_numpy(dtype=float), strict=True)
                       if events is not None else ()):
        inside |= (t >= start - margin - 1e-9) & (t <= end + margin + 1e-9)
    return inside


def covered_duration(events: pd.DataFrame | None) -> float:
    """[s] the time the events' ``[start, end]`` spans cover, overlaps counted once."""
    if events is None or not len(events):
        return 0.0
    spans = sorted(zip(events["start"].to_numpy(dtype=float),
                       events["end"].to_numpy(dtype=float), strict=True))
    total, (lo, hi) = 0.0, spans[0]
    for start, end in spans[1:]:
        if start > hi:
            total, lo = total + hi - lo, start
        hi = max(hi, end)
    return float(total + hi - lo)


def _optional(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def episode_metrics(t: np.ndarray, truth_link: np.ndarray, plateau: np.ndarray,
                    link: np.ndarray, events: pd.DataFrame | None) -> dict[str, Any]:
    """The ``episodes`` metrics (module docstring): ``t`` [s] (N,), ``truth_link`` (N,),
    ``plateau`` (N,) bool, ``link`` (N,) the estimates' tracked link, ``events`` as
    ``event_confidence`` returns it (or None: no events)."""
    starts = events["start"].to_numpy(dtype=float) if events is not None else np.zeros(0)
    ends = events["end"].to_numpy(dtype=float) if events is not None else np.zeros(0)
    rows = []
    for a, b in _runs(truth_link):
        on = np.flatnonzero(plateau[a:b]) + a
        if not len(on):
            continue
        truth = str(truth_link[a])
        majority = _first_majority(link[on])
        covered = ((t[on][None, :] >= starts[:, None] - 1e-9)
                   & (t[on][None, :] <= ends[:, None] + 1e-9)).sum(axis=1)
        if events is not None and len(covered) and covered.max() > 0:
            event = events.iloc[int(np.argmax(covered))]
            link_set = str(event["link_set"])
            probability = _optional(float(event["link_probability"]))
            ambiguous = bool(event["ambiguous"])
        else:
            link_set, probability, ambiguous = majority, None, False
        rows.append({"truth_link": truth, "start": float(t[a]), "end": float(t[b - 1]),
                     "link": majority, "link_set": link_set, "probability": probability,
                     "right_strict": majority == truth and not ambiguous,
                     "right_set": truth in link_set.split(";"), "ambiguous": ambiguous})
    count = len(rows)

    def share(key: str) -> float | None:
        return float(np.mean([row[key] for row in rows])) if count else None

    return {"count": count, "strict": share("right_strict"), "set": share("right_set"),
            "ambiguous_share": share("ambiguous"), "per_episode": rows}


def reliability_table(t: np.ndarray, truth_link: np.ndarray,
                      events: pd.DataFrame | None) -> tuple[list[dict[str, Any]], int, int]:
    """The ``reliability`` bins (module docstring), the number of false events and of
    events without a probability, from ``t`` [s] (N,), ``truth_link`` (N,) and ``events``
    as ``event_confidence`` returns it."""
    edges = np.arange(RELIABILITY_BINS + 1) / RELIABILITY_BINS
    probability: list[float] = []
    right: list[bool] = []
    false_events = unrated = 0
    for event in (events.itertuples(index=False) if events is not None else ()):
        inside = (t >= event.start - 1e-9) & (t <= event.end + 1e-9)
        truths = truth_link[inside]
        truths = truths[truths != ""]
        if not len(truths):
            false_events += 1
            continue
        if not np.isfinite(event.link_probability):
            unrated += 1
            continue
        probability.append(float(event.link_probability))
        right.append(event.link == _first_majority(truths))
    p = np.asarray(probability, dtype=float)
    ok = np.asarray(right, dtype=bool)
    index = np.clip(np.searchsorted(edges, p, side="right") - 1, 0, RELIABILITY_BINS - 1)
    bins = []
    for k in range(RELIABILITY_BINS):
        member = index == k
        n = int(member.sum())
        bins.append({"low": float(edges[k]), "high": float(edges[k + 1]), "events": n,
                     "right": int(ok[member].sum()),
                     "fraction": float(ok[member].mean()) if n else None,
                     "mean_probability": float(p[member].mean()) if n else None})
    return bins, false_events, unrated


# ----------------------------------------------------------------------- several contacts
LINK_MISMATCH_COST_M = 1000.0
"""[m] cost of matching an estimated contact to a true one on another link: larger than
any point distance on a robot, so the matching pairs links first."""
UNKNOWN_POINT_COST_M = 10.0
"""[m] the point-distance part of a match cost where a point is NaN (larger than any
distance on a robot, smaller than a link mismatch)."""
_TRUTH_SLOT_COLUMN = re.compile(r"truth\.(\d+)\.")
_ESTIMATE_SLOT_COLUMN = re.compile(r"c(\d+)\.")


@dataclass(frozen=True)
class ContactSlots:
    """Contacts of a table, N samples by K slots; a slot is empty where its link is ""."""

    link: np.ndarray
    """(N, K) str: each slot's link ("" when empty)."""
    force: np.ndarray
    """(N, K, 3) [N] world: each slot's force."""
    point: np.ndarray
    """(N, K, 3) [m] world: each slot's point (NaN when unknown)."""


def _incomplete_slots(columns: Any, pattern: re.Pattern[str], complete: int,
                      slot_columns: Any) -> list[str]:
    """The columns missing from slots that a table has some, not all, columns of."""
    partial = sorted({int(m.group(1)) for c in map(str, columns)
                      if (m := pattern.match(c)) and int(m.group(1)) >= complete})
    present = set(map(str, columns))
    return [c for k in partial for c in slot_columns(k) if c not in present]


def _slot_arrays(table: pd.DataFrame, names: list[schema.SlotColumns],
                 what: str) -> ContactSlots:
    """``ContactSlots`` from ``names``: per slot, its link column, force and point columns."""
    try:
        link = np.stack([table[k].fillna("").astype(str).to_numpy() for k, _, _ in names],
                        axis=1)
        force = np.stack([table[list(f)].to_numpy(dtype=float) for _, f, _ in names], axis=1)
        point = np.stack([table[list(p)].to_numpy(dtype=float) for _, _, p in names], axis=1)
    except (ValueError, TypeError) as err:
        raise PipelineError(f"the {what}'s contact columns are not numbers: {err}") from err
    return ContactSlots(link=link, force=force, point=point)


def truth_contacts(signals: pd.DataFrame) -> ContactSlots:
    """The true contacts of a dataset: its ``truth.<k>.*`` slots (``data.schema``), or,
    without them, the single truth columns as one slot."""
    slots = schema.truth_contact_slots(signals.columns)
    missing = _incomplete_slots(signals.columns, _TRUTH_SLOT_COLUMN, slots,
                                schema.truth_contact_columns)
    if missing:
        raise PipelineError("the dataset's truth contact columns are incomplete (missing "
                            + ", ".join(missing) + "); convert the log again")
    return _slot_arrays(signals, schema.truth_slot_columns(signals.columns), "dataset")


def estimated_contacts(estimates: pd.DataFrame) -> tuple[ContactSlots, np.ndarray]:
    """The estimated contacts of an estimates table and its ``(N,)`` int number of contacts:
    its ``c<k>.*`` slots and ``contacts`` column (``data.schema``), or, without them, the
    tracked ``link``, ``px py pz`` and the total ``fx fy fz`` as one slot and the ``contact``
    flag as the number."""
    slots = schema.contact_slots(estimates.columns)
    missing = _incomplete_slots(estimates.columns, _ESTIMATE_SLOT_COLUMN, slots,
                                schema.contact_columns)
    if slots and schema.CONTACT_COUNT not in estimates.columns:
        missing.append(schema.CONTACT_COUNT)
    if missing:
        raise PipelineError("the estimates table's contact columns are incomplete (missing "
                            + ", ".join(missing) + "); estimate again with --force")
    contacts = _slot_arrays(estimates, schema.estimate_slot_columns(estimates.columns),
                            "estimates table")
    if not slots:
        count = estimates["contact"].fillna(False).astype(bool).to_numpy().astype(np.int64)
        return contacts, count
    try:
        count = pd.to_numeric(estimates[schema.CONTACT_COUNT]).fillna(0).to_numpy(
            dtype=np.int64)
    except (ValueError, TypeError) as err:
        raise PipelineError(f"the estimates table's {schema.CONTACT_COUNT} column is not "
                            f"a count: {err}") from err
    return contacts, count


def match_cost(truth_link: np.ndarray, truth_point: np.ndarray, link: np.ndarray,
               point: np.ndarray) -> np.ndarray:
    """``(..., M, L)`` [m] the cost of pairing each of M true contacts (``truth_link``
    (..., M), ``truth_point`` (..., M, 3) [m] world) with each of L estimated ones (``link``
    (..., L), ``point`` (..., L, 3) [m] world): ``LINK_MISMATCH_COST_M`` when the links
    differ, plus the point distance (``UNKNOWN_POINT_COST_M`` where a point is NaN)."""
    distance = np.linalg.norm(truth_point[..., :, None, :] - point[..., None, :, :], axis=-1)
    return (np.where(truth_link[..., :, None] != link[..., None, :], LINK_MISMATCH_COST_M, 0.0)
            + np.where(np.isfinite(distance), distance, UNKNOWN_POINT_COST_M))


def match_contacts(cost: np.ndarray) -> list[tuple[int, int]]:
    """``(true, estimated)`` index pairs of one sample's Hungarian matching under ``cost``
    (M, L) (``match_cost``): min(M, L) pairs of the least total cost, sorted by true index."""
    if not cost.size:
        return []
    rows, cols = linear_sum_assignment(cost)
    return sorted(zip(rows.tolist(), cols.tolist(), strict=True))


def contact_plateau(truth: ContactSlots, fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """``(active, on)``, both ``(N, K)`` bool: a true slot is active where it has a link and
    |F| > 0, and on its plateau where |F| ≥ ``fraction`` of the peak of its own episode (a
    maximal run of the slot on one link)."""
    magnitude = np.linalg.norm(truth.force, axis=2)
    active = (truth.link != "") & (magnitude > 0)
    on = np.zeros_like(active)
    for k in range(active.shape[1]):
        for a, b in _runs(np.where(active[:, k], truth.link[:, k], "")):
            peak = magnitude[a:b, k].max()
            on[a:b, k] = magnitude[a:b, k] >= fraction * peak
    return active, on


def _link_sets(link: np.ndarray, present: np.ndarray) -> np.ndarray:
    """``(N,)`` str: each sample's links where ``present`` ((N, K) bool), sorted, ``;``-joined."""
    names = np.sort(np.where(present, link, ""), axis=1)
    return np.array([";".join(n for n in row if n) for row in names.tolist()], dtype=object)


def contact_metrics(t: np.ndarray, truth: ContactSlots, estimate: ContactSlots,
                    count: np.ndarray, fraction: float) -> dict[str, Any]:
    """The ``contacts`` metrics (module docstring) of the estimated contacts ``estimate``
    and their number ``count`` (N,) against the true ``truth``, ``t`` [s] (N,)."""
    active, on = contact_plateau(truth, fraction)
    true_count = active.sum(axis=1)
    plateau = (true_count >= 1) & np.all(on | ~active, axis=1)
    single = plateau & (true_count == 1)
    multi = plateau & (true_count >= 2)
    present = estimate.link != ""
    truth_sets = _link_sets(truth.link, active)
    estimate_sets = _link_sets(estimate.link, present)

    matched = np.full(active.shape, -1)  # (N, K_true) the estimated slot paired, −1: none
    samples = np.flatnonzero(multi)
    cost = match_cost(truth.link[samples], truth.point[samples], estimate.link[samples],
                      estimate.point[samples])
    for i, sample_cost in zip(samples, cost, strict=True):
        true_slots, slots = np.flatnonzero(active[i]), np.flatnonzero(present[i])
        for j, m in match_contacts(sample_cost[np.ix_(true_slots, slots)]):
            matched[i, true_slots[j]] = slots[m]
    rows, true_slot = np.nonzero(multi[:, None] & active)
    slot = matched[rows, true_slot]
    paired = slot >= 0
    link_right = paired & (estimate.link[rows, np.maximum(slot, 0)] == truth.link[rows, true_slot])
    rows, true_slot, slot = rows[paired], true_slot[paired], slot[paired]
    force_true, force = truth.force[rows, true_slot], estimate.force[rows, slot]
    with_force = np.all(np.isfinite(force), axis=1)
    relative = (np.linalg.norm(force - force_true, axis=1)[with_force]
                / np.linalg.norm(force_true[with_force], axis=1))
    point_true, point = truth.point[rows, true_slot], estimate.point[rows, slot]
    with_point = np.all(np.isfinite(point), axis=1) & np.all(np.isfinite(point_true), axis=1)
    distance = np.linalg.norm(point[with_point] - point_true[with_point], axis=1)

    episodes = []
    for a, b in _runs(np.where(true_count >= 2, truth_sets, "")):
        on_plateau = np.flatnonzero(multi[a:b]) + a
        if not len(on_plateau):
            continue
        same = estimate_sets[on_plateau] == truth_sets[a]
        episodes.append({"truth_links": str(truth_sets[a]).split(";"), "start": float(t[a]),
                         "end": float(t[b - 1]),
                         "links": [n for n in _first_majority(
                             estimate_sets[on_plateau].astype(str)).split(";") if n],
                         "right": bool(same.mean() > 0.5),
                         "plateau_samples": len(on_plateau)})

    def share(values: np.ndarray) -> float | None:
        return float(np.mean(values)) if len(values) else None

    return {
        "truth_slots": int(truth.link.shape[1]),
        "slots": int(estimate.link.shape[1]),
        "plateau_samples": int(plateau.sum()),
        "count_right": share(count[plateau] == true_count[plateau]),
        "single_samples": int(single.sum()),
        "phantom": share(count[single] >= 2),
        "multi_samples": int(multi.sum()),
        "multi_episodes": {"count": len(episodes),
                           "both_right": share(np.array([e["right"] for e in episodes])),
                           "per_episode": episodes},
        "links_right": share(link_right),
        "multi_contacts": len(link_right),
        "matched_contacts": len(relative),
        "force_rel_err_median": _median(relative),
        "point_matches": len(distance),
        "point_err_median_m": _median(distance),
    }


def evaluate_frames(estimates: pd.DataFrame, signals: pd.DataFrame,
                    params: EvaluateParams | None = None,
                    events: pd.DataFrame | None = None) -> dict[str, Any]:
    """The metrics (module docstring) of an estimates table (and the events table of the
    same run, for episodes and reliability) against a dataset's truth."""
    params = params or EvaluateParams()
    missing = [c for c in TRUTH_COLUMNS if c not in signals.columns]
    if missing:
        raise PipelineError("the dataset has no truth to evaluate against (missing "
                            + ", ".join(missing) + "); only simulated logs carry truth.*")
    missing = [c for c in ESTIMATE_COLUMNS if c not in estimates.columns]
    if missing:
        raise PipelineError("the estimates table lacks " + ", ".join(missing))
    if len(estimates) != len(signals) or not np.allclose(
            estimates["t"].to_numpy(), signals["t"].to_numpy(), atol=1e-9):
        raise PipelineError(f"estimates ({len(estimates)} rows) and dataset ({len(signals)} "
                            "rows) are not on the same samples; rerun vskin estimate")
    t = signals["t"].to_numpy(dtype=float)
    truth_force = signals[list(schema.TRUTH_FORCE_COLUMNS)].to_numpy(dtype=float)
    truth_point = signals[list(schema.TRUTH_POINT_COLUMNS)].to_numpy(dtype=float)
    truth_link = signals[schema.TRUTH_LINK].fillna("").astype(str).to_numpy()
    force = estimates[list(schema.ESTIMATE_FORCE_COLUMNS)].to_numpy(dtype=float)
    point = estimates[list(schema.ESTIMATE_POINT_COLUMNS)].to_numpy(dtype=float)
    link = estimates["link"].fillna("").astype(str).to_numpy()
    link_raw = estimates["link_raw"].fillna("").astype(str).to_numpy()

    plateau = plateau_mask(truth_force, truth_link, params.plateau_fraction)
    error = np.linalg.norm(force[plateau] - truth_force[plateau], axis=1)
    truth_magnitude = np.linalg.norm(truth_force[plateau], axis=1)
    magnitude = np.linalg.norm(force[plateau], axis=1)
    cosine = np.einsum("ij,ij->i", force[plateau], truth_force[plateau]) / np.maximum(
        magnitude * truth_magnitude, 1e-12)
    direction = np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))
    has_point = plateau & np.all(np.isfinite(point), axis=1) & np.all(
        np.isfinite(truth_point), axis=1)
    point_error = np.linalg.norm(point[has_point] - truth_point[has_point], axis=1)

    touched = np.linalg.norm(truth_force, axis=1) > 0
    near = np.zeros(len(t), dtype=bool)
    if touched.any():
        times = t[touched]
        index = np.searchsorted(times, t)
        before = np.abs(t - times[np.clip(index - 1, 0, len(times) - 1)])
        after = np.abs(times[np.clip(index, 0, len(times) - 1)] - t)
        near = np.minimum(before, after) <= params.quiet_guard_s
    rated, payloads = split_payload_events(event_confidence(events) if events is not None
                                           else None)
    near |= event_mask(t, payloads, params.quiet_guard_s)  # the truth has no payload
    quiet = ~near & (t >= t[0] + params.tare_s)
    n_plateau = int(plateau.sum())
    reliability, false_events, unrated = reliability_table(t, truth_link, rated)
    return {
        "plateau_samples": n_plateau,
        "force_err_median_n": _median(error),
        "force_rel_err_median": _median(error / np.maximum(truth_magnitude, 1e-12)),
        "direction_err_median_deg": _median(direction),
        "force_mag_rms_err_n": _rms(magnitude - truth_magnitude),
        "link_accuracy": float(np.mean(link[plateau] == truth_link[plateau]))
        if n_plateau else None,
        "link_raw_accuracy": float(np.mean(link_raw[plateau] == truth_link[plateau]))
        if n_plateau else None,
        "point_err_median_m": _median(point_error),
        "point_samples": int(has_point.sum()),
        "false_force_rms_n": _rms(np.linalg.norm(force[quiet], axis=1)),
        "quiet_samples": int(quiet.sum()),
        "samples": len(t),
        "episodes": episode_metrics(t, truth_link, plateau, link, rated),
        "reliability": reliability,
        "false_events": false_events,
        "unrated_events": unrated,
        "payload_events": len(payloads) if payloads is not None else 0,
        "payload_duration_s": covered_duration(payloads),
        "payload_samples": int(event_mask(t, payloads).sum()),
        "contacts": contact_metrics(t, truth_contacts(signals), *estimated_contacts(estimates),
                                    params.plateau_fraction),
        "params": params.to_dict(),
    }


def evaluate_dataset(dataset_path: str | Path, label: str = "dynamic") -> dict[str, Any]:
    """Evaluate ``DATASET/estimates-<label>.parquet`` against the dataset's truth and write
    ``DATASET/metrics-<label>.json``; returns the metrics (with ``label`` and ``path``).

    The false-force metric leaves out the tare window the estimate used (read from
    ``estimates-<label>.json``); episodes and reliability read ``events-<label>.parquet``
    (without it, no episode is covered by an event and the bins are empty).
    """
    dataset = load_dataset(dataset_path)
    directory = Path(dataset.path)
    estimates_path = schema.estimates_path(directory, label)
    if not estimates_path.exists():
        present = schema.estimate_labels(directory)
        raise PipelineError(f"no estimates for '{label}' in {directory} (run vskin estimate "
                            f"first); estimates present: {', '.join(present) or 'none'}")
    params = EvaluateParams()
    record_path = schema.params_path(directory, label)
    if record_path.exists():
        try:
            record = json.loads(record_path.read_text())
            variant = record.get("variant", "dynamic")
            tare = record["params"][provider(variant, "wrench").params].get("tare_s")
            params = EvaluateParams(tare_s=float(tare) if tare is not None else 0.0)
        except (ValueError, KeyError, TypeError, PipelineError) as err:
            raise PipelineError(f"{record_path.name} is unreadable: {err}") from err
    events_path = schema.events_path(directory, label)
    try:
        events = pd.read_parquet(events_path) if events_path.exists() else None
        estimates = pd.read_parquet(estimates_path)
    except (OSError, ValueError) as err:  # pyarrow's errors are both
        raise PipelineError(f"{estimates_path.name} or {events_path.name} in {directory} is "
                            f"unreadable ({err}); estimate again with --force") from err
    metrics = evaluate_frames(estimates, dataset.signals, params, events)
    metrics["label"] = label
    out = schema.metrics_path(directory, label)
    atomic_write_text(out, json.dumps(metrics, indent=1))
    metrics["path"] = str(out)
    return metrics
