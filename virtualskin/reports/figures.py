"""Shared plotting pieces: force, link and point error over time, 3-D event snapshots with arrows.

Every function here draws on axes it is given (it never creates a figure, saves or shows),
so the PDF report and the paper-figure reproduction compose the same pieces. Inputs are the
dataset tables of DESIGN.md: ``estimates`` maps a variant name to its
``estimates-<variant>.parquet`` frame (``t``, ``fx fy fz``, ``link``, ``px py pz``,
``lx ly lz``, ``margin``, ``contact``, ...); ``signals`` is ``signals.parquet``, whose
``truth.*`` columns exist only for simulated logs — every function accepts a dataset
without truth and then draws the estimates alone.

Arrows: every force arrow has its **tail at the contact point** and points along the force
acting *on the robot*; a pull therefore points away from the link's surface, a push into
it. Estimated arrows are green, true ones red (the paper's Fig. 4 and 5 colours).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import pandas as pd

from virtualskin.data import schema
from virtualskin.errors import ReportError
from virtualskin.models.conventions import FloatArray, quat_wxyz_to_matrix
from virtualskin.reports.robot_plot import (
    base_pose_from_row,
    configuration_from_row,
    draw_robot,
    link_poses,
    points_in_link,
    robot_points,
)

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel

ESTIMATE_ARROW = "tab:green"
TRUTH_ARROW = "tab:red"
REPORTED_LINK = "tab:orange"
TRUE_LINK = "tab:red"
TRUTH_LINE = "black"
VARIANT_COLOURS = {"dynamic": "tab:blue", "static": "tab:orange", "momentum": "tab:purple"}
_SPARE_COLOURS = ("tab:cyan", "tab:brown", "tab:olive", "tab:pink", "tab:gray")
ESTIMATE_SLOT_ARROWS = (ESTIMATE_ARROW, "tab:cyan", "tab:olive")
"""Colour of the estimated contact in slot k (``c<k>.*``); slot 0 is the single contact's."""
TRUTH_SLOT_ARROWS = (TRUTH_ARROW, "tab:purple", "tab:brown")
"""Colour of the true contact in slot k (``truth.<k>.*``); slot 0 is the single truth's."""
NO_LINK = "(none)"
"""Row label of the link timeline for samples without a reported contact."""
ROBUST_PERCENTILE = 99.5
"""Time-series y axes cover this percentile of the data (see ``robust_ylim``)."""
MAX_LINE_POINTS = 6000
"""Time series longer than this are strided before plotting (keeps PDFs small)."""


def slot_colour(palette: Sequence[str], slot: int) -> str:
    """The colour of contact slot ``slot`` in ``palette`` (``ESTIMATE_SLOT_ARROWS``,
    ``TRUTH_SLOT_ARROWS``), cycling past its end."""
    return palette[slot % len(palette)]


def variant_colour(variant: str, index: int = 0) -> str:
    """The colour of a variant's curves: fixed for the known variants, else a spare one."""
    return VARIANT_COLOURS.get(variant, _SPARE_COLOURS[index % len(_SPARE_COLOURS)])


# =========================================================================== data helpers
def has_truth(signals: pd.DataFrame | None) -> bool:
    """Whether a signals table carries the simulation truth (``truth.fx``, ``truth.link``)."""
    return signals is not None and {"truth.fx", "truth.fy", "truth.fz"} <= set(signals.columns)


def _zorder(index: int, count: int) -> float:
    """Line z-order: the first variant (the main one, ``dynamic``) on top of the others."""
    return 2.0 + 0.1 * (count - index)


def _stride(n: int) -> int:
    return max(1, int(np.ceil(n / MAX_LINE_POINTS)))


def vectors(frame: pd.DataFrame, prefix: str, names: str = "xyz") -> FloatArray:
    """Columns ``<prefix>x <prefix>y <prefix>z`` of a frame as ``(N, 3)`` floats."""
    columns = [f"{prefix}{c}" for c in names]
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise ReportError(f"table has no column(s) {', '.join(missing)}; columns: "
                          + ", ".join(map(str, frame.columns)))
    return np.asarray(frame[columns].to_numpy(dtype=float))


def link_labels(values: pd.Series | Sequence[Any]) -> Any:
    """Link names with ``""``/None/NaN replaced by ``NO_LINK`` (``(N,)`` object array)."""
    array = np.asarray(pd.Series(values, dtype=object).fillna("").astype(str).to_numpy(),
                       dtype=object)
    array[(array == "") | (array == "nan") | (array == "None")] = NO_LINK
    return array


def truth_at(signals: pd.DataFrame, t: FloatArray) -> pd.DataFrame:
    """The ``truth.*`` columns of ``signals`` at times ``t`` [s] (nearest sample), index 0..N-1.

    ``signals`` is sorted by ``t`` (DESIGN.md: one row per reference-clock sample).
    """
    return signals_at(signals, t, [c for c in signals.columns if str(c).startswith("truth.")])


def row_at(signals: pd.DataFrame, t: float) -> pd.Series:
    """The signals row nearest to time ``t`` [s]."""
    times = signals["t"].to_numpy(dtype=float)
    return signals.iloc[int(np.argmin(np.abs(times - t)))]


def contact_spans(t: FloatArray, active: Any) -> list[tuple[float, float]]:
    """Maximal intervals ``[(t0, t1), ...]`` [s] over which the boolean ``active`` holds."""
    active = np.asarray(active, dtype=bool)
    if not active.any():
        return []
    edges = np.diff(np.concatenate([[0], active.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    return [(float(t[a]), float(t[b])) for a, b in zip(starts, ends, strict=True)]


def truth_points_in_estimate_world(estimate: pd.DataFrame, signals: pd.DataFrame) -> FloatArray:
    """``(N, 3)`` true contact points [m] at the estimate rows' times, in the estimator's world.

    The truth is in the simulator's world, the estimate in the world of the robot's own
    base estimate (``base.*``); a point on the body maps through the base:
    ``p = R_world_base R_trueworld_baseᵀ (p_true − p_trueworld_base) + p_world_base``.
    Without both base poses the two worlds are taken as one.
    """
    t = estimate["t"].to_numpy(dtype=float)
    truth = truth_at(signals, t)
    p_true = vectors(truth, "truth.p")
    base_columns = [f"{b}.{c}" for b in ("base", "truth.base")
                    for c in ("px", "py", "pz", "qw", "qx", "qy", "qz")]
    if not set(base_columns) <= set(signals.columns):
        return p_true
    rows = pd.concat([truth, signals_at(signals, t, base_columns[:7])], axis=1)
    R_w = quat_wxyz_to_matrix(vectors(rows, "base.q", "wxyz"))
    R_t = quat_wxyz_to_matrix(vectors(rows, "truth.base.q", "wxyz"))
    local = np.einsum("nji,nj->ni", R_t, p_true - vectors(rows, "truth.base.p"))
    return np.asarray(np.einsum("nij,nj->ni", R_w, local) + vectors(rows, "base.p"))


def signals_at(signals: pd.DataFrame, t: FloatArray, columns: Sequence[str]) -> pd.DataFrame:
    """``columns`` of ``signals`` at times ``t`` [s] (nearest sample), index 0..N-1."""
    times = signals["t"].to_numpy(dtype=float)
    idx = np.clip(np.searchsorted(times, np.asarray(t, dtype=float)), 0, len(times) - 1)
    prev = np.clip(idx - 1, 0, len(times) - 1)
    rows = np.where(np.abs(times[prev] - t) <= np.abs(times[idx] - t), prev, idx)
    return signals.iloc[rows][list(columns)].reset_index(drop=True)


def point_error(estimate: pd.DataFrame, signals: pd.DataFrame) -> FloatArray:
    """``(N,)`` distance [m] between the estimated and the true contact point, per estimate row.

    NaN where either side reports no contact (estimate ``link`` or ``truth.link`` empty).
    The true point is first mapped into the estimator's world
    (``truth_points_in_estimate_world``), so a drift of the base estimate is not counted.
    """
    truth = truth_at(signals, estimate["t"].to_numpy(dtype=float))
    p_true = truth_points_in_estimate_world(estimate, signals)
    error = np.linalg.norm(vectors(estimate, "p") - p_true, axis=1)
    both = (link_labels(estimate["link"]) != NO_LINK) & (link_labels(truth["truth.link"]) != NO_LINK)
    return np.where(both, error, np.nan)


def force_error(estimate: pd.DataFrame, signals: pd.DataFrame) -> FloatArray:
    """``(N,)`` norm [N] of estimated minus true world force, per estimate row (ungated)."""
    truth = truth_at(signals, estimate["t"].to_numpy(dtype=float))
    return np.asarray(np.linalg.norm(vectors(estimate, "f") - vectors(truth, "truth.f"), axis=1))


def used_links(robot: RobotModel | None, columns: Sequence[pd.Series | Sequence[Any]]) -> list[str]:
    """The link names that occur in ``columns``, in the robot's kinematic order, then the rest."""
    seen: set[str] = set()
    for values in columns:
        seen.update(str(v) for v in link_labels(values))
    seen.discard(NO_LINK)
    order = [link.name for link in robot.links] if robot is not None else []
    return [n for n in order if n in seen] + sorted(seen - set(order))


# =========================================================================== time series
class TimeSpan(NamedTuple):
    """A labelled interval of the force timeline: ``start``, ``end`` [s] (dataset time) and
    the ``label`` written over it."""

    start: float
    end: float
    label: str


PAYLOAD_EVENT_COLOUR = "tab:olive"
"""Shading of the track's payload events (events of kind ``payload``) on the timeline."""
PAYLOAD_SEGMENT_COLOUR = "tab:purple"
"""Outline of the payload segments of an identify document (``[[segments]]``)."""


def shade_spans(axes: Sequence[Any], spans: Sequence[TimeSpan], colour: str, *,
                outline: bool = False, label_y: float = 0.97) -> None:
    """Each of ``spans`` over every one of ``axes``: a light band (``outline``: a dashed
    frame instead), its label written once, at the top of the first axis (``label_y``: the
    height, a share of that axis)."""
    for ax in axes:
        for span in spans:
            if outline:
                ax.axvspan(span.start, span.end, facecolor="none", edgecolor=colour,
                           linestyle="--", linewidth=0.9)
            else:
                ax.axvspan(span.start, span.end, color=colour, alpha=0.14, linewidth=0)
    if not len(axes):
        return
    for span in spans:
        axes[0].text(0.5 * (span.start + span.end), label_y, span.label, color=colour,
                     fontsize=7, ha="center", va="top", clip_on=True, zorder=10,
                     bbox={"facecolor": "white", "alpha": 0.85, "edgecolor": colour,
                           "linewidth": 0.5, "pad": 1.5},
                     transform=axes[0].get_xaxis_transform())


PAYLOAD_JOIN_S = 0.1
"""[s] Payload events closer than this are one span on the timeline (the events of one
carried load, which the tracker split where its link changed)."""


def payload_event_spans(events: pd.DataFrame, variant: str = "") -> list[TimeSpan]:
    """The events of kind ``payload`` of an events table as ``TimeSpan``, those within
    ``PAYLOAD_JOIN_S`` of each other joined, labelled ``payload`` (with ``variant`` in
    brackets when given)."""
    if schema.EVENTS_KIND not in events.columns or not len(events):
        return []
    label = f"payload ({variant})" if variant else "payload"
    rows = events[events[schema.EVENTS_KIND].astype(str) == "payload"]
    spans: list[TimeSpan] = []
    for start, end in sorted(zip(rows["start"].astype(float), rows["end"].astype(float),
                                 strict=True)):
        if spans and start <= spans[-1].end + PAYLOAD_JOIN_S:
            spans[-1] = spans[-1]._replace(end=max(spans[-1].end, end))
        else:
            spans.append(TimeSpan(start, end, label))
    return spans


def _shade_truth(ax: Any, signals: pd.DataFrame | None) -> None:
    if not has_truth(signals) or signals is None or "truth.link" not in signals.columns:
        return
    t = signals["t"].to_numpy(dtype=float)
    for t0, t1 in contact_spans(t, link_labels(signals["truth.link"]) != NO_LINK):
        ax.axvspan(t0, t1, color="0.5", alpha=0.12, linewidth=0)


def robust_ylim(ax: Any, series: Sequence[Any], *, floor: float | None = None,
                percentile: float = ROBUST_PERCENTILE) -> None:
    """Y limits covering ``percentile`` % of the values in ``series`` (arrays), padded:
    a start-up transient of one estimator does not flatten every other curve."""
    values = np.concatenate([np.ravel(np.asarray(v, dtype=float)) for v in series]) \
        if series else np.array([])
    values = values[np.isfinite(values)]
    if len(values) == 0:
        return
    lo, hi = (float(v) for v in np.percentile(values, [100 - percentile, percentile]))
    if floor is not None:
        lo = floor
    pad = 0.08 * max(hi - lo, 1e-6)
    ax.set_ylim(lo if floor is not None else lo - pad, hi + pad)


def plot_force(axes: Sequence[Any], estimates: Mapping[str, pd.DataFrame],
               signals: pd.DataFrame | None, *, payloads: Sequence[TimeSpan] = (),
               segments: Sequence[TimeSpan] = ()) -> None:
    """Force over time on four axes: |F|, then fx, fy, fz [N], world frame.

    Each variant's ungated estimate is a coloured line, the truth (if any) a black dashed
    one; grey bands mark when a true force acts. ``payloads``: the track's payload events,
    shaded (``PAYLOAD_EVENT_COLOUR``) and labelled at the top; ``segments``: payload
    segments of an identification, framed (``PAYLOAD_SEGMENT_COLOUR``) and labelled low.
    """
    if len(axes) != 4:
        raise ReportError(f"plot_force needs 4 axes (|F|, fx, fy, fz), got {len(axes)}")
    truth = has_truth(signals)
    plotted: list[list[Any]] = [[], [], [], []]
    alpha = 1.0 if len(estimates) == 1 else 0.75
    for k, (variant, frame) in enumerate(estimates.items()):
        step = _stride(len(frame))
        t = frame["t"].to_numpy(dtype=float)[::step]
        force = vectors(frame, "f")[::step]
        colour = variant_colour(variant, k)
        magnitude = np.linalg.norm(force, axis=1)
        on_top = _zorder(k, len(estimates))
        axes[0].plot(t, magnitude, color=colour, linewidth=0.8, alpha=alpha, label=variant,
                     zorder=on_top)
        plotted[0].append(magnitude)
        for i in range(3):
            axes[i + 1].plot(t, force[:, i], color=colour, linewidth=0.8, alpha=alpha,
                             zorder=on_top)
            plotted[i + 1].append(force[:, i])
    if truth and signals is not None:
        step = _stride(len(signals))
        t = signals["t"].to_numpy(dtype=float)[::step]
        force = vectors(signals, "truth.f")[::step]
        axes[0].plot(t, np.linalg.norm(force, axis=1), color=TRUTH_LINE, linestyle="--",
                     linewidth=1.0, label="truth")
        plotted[0].append(np.linalg.norm(force, axis=1))
        for i in range(3):
            axes[i + 1].plot(t, force[:, i], color=TRUTH_LINE, linestyle="--", linewidth=1.0)
            plotted[i + 1].append(force[:, i])
    for i, ax in enumerate(axes):
        robust_ylim(ax, plotted[i], floor=0.0 if i == 0 else None)
    for ax, name in zip(axes, ("|F| [N]", "fx [N]", "fy [N]", "fz [N]"), strict=True):
        ax.set_ylabel(name)
        ax.grid(True, linewidth=0.3)
        _shade_truth(ax, signals)
    shade_spans(axes, payloads, PAYLOAD_EVENT_COLOUR)
    shade_spans(axes, segments, PAYLOAD_SEGMENT_COLOUR, outline=True, label_y=0.2)
    axes[-1].set_xlabel("time [s]")
    axes[0].legend(loc="upper right", fontsize="small", ncol=len(estimates) + int(truth))


def plot_link_timeline(ax: Any, estimate: pd.DataFrame, signals: pd.DataFrame | None,
                       order: Sequence[str], *, colour: str = "tab:blue",
                       label: str = "reported") -> None:
    """Reported link over time as dots on a categorical axis (link names), truth overlaid.

    ``order``: the links to list on the y axis, bottom to top (``NO_LINK`` is added at the
    bottom). The truth is a thick grey band at its link's row.
    """
    rows = [NO_LINK, *order]
    index = {name: i for i, name in enumerate(rows)}
    step = _stride(len(estimate))
    t = estimate["t"].to_numpy(dtype=float)[::step]
    labels = link_labels(estimate["link"])[::step]
    y = np.array([index.get(str(n), 0) for n in labels], dtype=float)
    if has_truth(signals) and signals is not None and "truth.link" in signals.columns:
        tstep = _stride(len(signals))
        tt = signals["t"].to_numpy(dtype=float)[::tstep]
        true_y = np.array([index.get(str(n), np.nan)
                           for n in link_labels(signals["truth.link"])[::tstep]], dtype=float)
        true_y[true_y == 0] = np.nan
        ax.plot(tt, true_y, color="0.35", linewidth=6, alpha=0.35, solid_capstyle="butt",
                label="truth")
    ax.scatter(t, y, s=3, color=colour, label=label, zorder=3, linewidths=0)
    ax.set_yticks(range(len(rows)), rows)
    ax.set_ylim(-0.6, len(rows) - 0.4)
    ax.grid(True, axis="y", linewidth=0.3)
    ax.tick_params(axis="y", labelsize="small")


def plot_margin(ax: Any, estimates: Mapping[str, pd.DataFrame]) -> None:
    """Margin to the runner-up link (runner-up cost − best cost) [m] over time, log scale,
    where the variant reports a contact (elsewhere the margin means nothing)."""
    drawn = False
    for k, (variant, frame) in enumerate(estimates.items()):
        if "margin" not in frame.columns:
            continue
        step = _stride(len(frame))
        margin = frame["margin"].to_numpy(dtype=float)[::step]
        reported = link_labels(frame["link"])[::step] != NO_LINK
        margin = np.where(np.isfinite(margin) & (margin > 0) & reported, margin, np.nan)
        ax.plot(frame["t"].to_numpy(dtype=float)[::step], margin, color=variant_colour(variant, k),
                linewidth=0.8, label=variant, zorder=_zorder(k, len(estimates)))
        drawn = drawn or bool(np.isfinite(margin).any())
    if drawn:
        ax.set_yscale("log")
    ax.set_ylabel("margin to runner-up [m]")
    ax.set_xlabel("time [s]")
    ax.grid(True, linewidth=0.3)
    if estimates:  # above the axes: the margins fill the plot
        ax.legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), fontsize="small",
                  ncol=len(estimates), frameon=False)


def plot_point_error(ax: Any, estimates: Mapping[str, pd.DataFrame],
                     signals: pd.DataFrame | None) -> None:
    """Distance between estimated and true contact point [mm] over time (truth only)."""
    _plot_truth_error(ax, estimates, signals, lambda frame: point_error(frame, signals) * 1e3,
                      "point error [mm]")


def plot_force_error(ax: Any, estimates: Mapping[str, pd.DataFrame],
                     signals: pd.DataFrame | None) -> None:
    """|F_estimate − F_true| [N] over time (truth only)."""
    _plot_truth_error(ax, estimates, signals, lambda frame: force_error(frame, signals),
                      "|F est − F true| [N]")


def _plot_truth_error(ax: Any, estimates: Mapping[str, pd.DataFrame],
                      signals: pd.DataFrame | None,
                      error_of: Callable[[pd.DataFrame], np.ndarray], ylabel: str) -> None:
    """One error-against-truth curve per variant over time, truth forces shaded."""
    if not has_truth(signals) or signals is None:
        ax.text(0.5, 0.5, "no truth in this dataset", transform=ax.transAxes, ha="center")
        return
    plotted = []
    for k, (variant, frame) in enumerate(estimates.items()):
        step = _stride(len(frame))
        error = error_of(frame)[::step]
        ax.plot(frame["t"].to_numpy(dtype=float)[::step], error,
                color=variant_colour(variant, k), linewidth=0.9, label=variant,
                zorder=_zorder(k, len(estimates)))
        plotted.append(error)
    robust_ylim(ax, plotted, floor=0.0)
    _shade_truth(ax, signals)
    ax.set_ylabel(ylabel)
    ax.set_xlabel("time [s]")
    ax.grid(True, linewidth=0.3)
    ax.legend(loc="upper right", fontsize="small", ncol=len(estimates))


SLOT_LINESTYLES = ("-", "--", ":")
"""Line style of the estimated contact in slot k on the several-contacts plots."""
SLOT_MARKERS = ("o", "s", "^")
"""Marker of the estimated contact in slot k on the several-contacts link timelines."""


class SlotSeries(NamedTuple):
    """One contact slot over time: its ``slot``, ``link`` per sample ``(N,)`` (``NO_LINK``
    while empty) and ``force`` ``(N, 3)`` [N], world frame."""

    slot: int
    link: Any
    force: FloatArray


def estimated_slots(estimate: pd.DataFrame) -> list[SlotSeries]:
    """The estimated contacts of an estimates table, one series per ``c<k>.*`` slot
    (``schema.contact_slots``); without slot columns, ``link`` and the total force as slot 0."""
    return [SlotSeries(k, link_labels(estimate[columns.link]),
                       estimate[list(columns.force)].to_numpy(dtype=float))
            for k, columns in enumerate(schema.estimate_slot_columns(estimate.columns))]


def true_slots(signals: pd.DataFrame) -> list[SlotSeries]:
    """The true contacts of a signals table, one series per ``truth.<k>.*`` slot
    (``schema.truth_contact_slots``); without slot columns, the single truth as slot 0;
    none without truth (or without ``truth.link``)."""
    if not has_truth(signals):
        return []
    groups = schema.truth_slot_columns(signals.columns)
    if groups[0].link not in signals.columns:
        return []
    return [SlotSeries(k, link_labels(signals[columns.link]),
                       signals[list(columns.force)].to_numpy(dtype=float))
            for k, columns in enumerate(groups)]


def link_colours(links: Sequence[str]) -> dict[str, Any]:
    """A colour per link name (tab10, then tab20), in the order given."""
    return dict(zip(links, _line_colours(len(links)), strict=True))


def plot_contact_forces(ax: Any, estimate: pd.DataFrame, signals: pd.DataFrame | None,
                        colours: Mapping[str, Any]) -> None:
    """|F| [N] of every contact over time: each true contact (``true_slots``) a thick pale
    line, each estimated one (``estimated_slots``) a thin line in its slot's style
    (``SLOT_LINESTYLES``), both coloured by the link the contact is on (``colours``). The
    lines of slot k have the gid ``truth k`` and ``estimate ck``."""
    t = estimate["t"].to_numpy(dtype=float)
    plotted = []
    if signals is not None:
        ts = signals["t"].to_numpy(dtype=float)
        step = _stride(len(ts))
        for series in true_slots(signals):
            magnitude = np.linalg.norm(series.force, axis=1)
            for link in sorted(set(series.link[series.link != NO_LINK])):
                y = np.where(series.link == link, magnitude, np.nan)[::step]
                ax.plot(ts[::step], y, color=colours.get(link, "0.5"), linewidth=5, alpha=0.3,
                        solid_capstyle="butt", gid=f"truth {series.slot}")
                plotted.append(y)
    step = _stride(len(t))
    for series in estimated_slots(estimate):
        magnitude = np.linalg.norm(series.force, axis=1)
        style = SLOT_LINESTYLES[series.slot % len(SLOT_LINESTYLES)]
        for link in sorted(set(series.link[series.link != NO_LINK])):
            y = np.where(series.link == link, magnitude, np.nan)[::step]
            ax.plot(t[::step], y, color=colours.get(link, "0.5"), linewidth=1.1,
                    linestyle=style, gid=f"estimate c{series.slot}", zorder=3)
            plotted.append(y)
    robust_ylim(ax, plotted, floor=0.0)
    ax.set_ylabel("|F| per contact [N]")
    ax.grid(True, linewidth=0.3)


def plot_contact_links(ax: Any, estimate: pd.DataFrame, signals: pd.DataFrame | None,
                       order: Sequence[str]) -> None:
    """The link of every contact over time on a categorical axis (``order``, bottom to top,
    ``NO_LINK`` below): each true contact a thick grey band at its link's row (gid ``truth
    k``), each estimated one dots in its slot's colour and marker (gid ``estimate ck``)."""
    rows = [NO_LINK, *order]
    index = {name: i for i, name in enumerate(rows)}
    if signals is not None:
        ts = signals["t"].to_numpy(dtype=float)
        step = _stride(len(ts))
        for series in true_slots(signals):
            y = np.array([index.get(str(n), np.nan) for n in series.link[::step]], dtype=float)
            y[y == 0] = np.nan
            ax.plot(ts[::step], y, color="0.35", linewidth=6, alpha=0.3, solid_capstyle="butt",
                    gid=f"truth {series.slot}")
    t = estimate["t"].to_numpy(dtype=float)
    step = _stride(len(t))
    for series in estimated_slots(estimate):
        labels = series.link[::step]
        on = labels != NO_LINK
        y = np.array([index.get(str(n), 0) for n in labels[on]], dtype=float)
        ax.scatter(t[::step][on], y, s=4, linewidths=0, zorder=3,
                   color=slot_colour(ESTIMATE_SLOT_ARROWS, series.slot),
                   marker=SLOT_MARKERS[series.slot % len(SLOT_MARKERS)],
                   gid=f"estimate c{series.slot}", label=f"c{series.slot}")
    ax.set_yticks(range(len(rows)), rows)
    ax.set_ylim(-0.6, len(rows) - 0.4)
    ax.grid(True, axis="y", linewidth=0.3)
    ax.tick_params(axis="y", labelsize="small")


def rated_bins(reliability: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """The bins of a ``reliability`` table (``metrics-<label>.json``) that hold events."""
    return [b for b in reliability if int(b.get("events") or 0) > 0]


def plot_reliability(ax: Any, counts_ax: Any | None,
                     tables: Mapping[str, Sequence[Mapping[str, Any]]]) -> None:
    """Reliability diagram: per variant, each bin's mean stated link probability against the
    fraction of its events that were right, the bin's event count beside its point, and the
    diagonal of a calibrated estimator; ``counts_ax`` (optional) gets the events per bin as
    bars. ``tables`` maps a variant to its ``reliability`` bins (``pipeline.evaluate``)."""
    ax.plot([0, 1], [0, 1], color="0.5", linestyle="--", linewidth=0.8, label="calibrated")
    width = 0.8 / max(len(tables), 1) / 10
    for k, (variant, bins) in enumerate(tables.items()):
        colour = variant_colour(variant, k)
        rated = rated_bins(bins)
        x = [float(b["mean_probability"]) for b in rated]
        y = [float(b["fraction"]) for b in rated]
        ax.plot(x, y, marker="o", color=colour, linewidth=0.9, markersize=4, label=variant)
        for b, xi, yi in zip(rated, x, y, strict=True):
            ax.annotate(f"{b['right']}/{b['events']}", (xi, yi), textcoords="offset points",
                        xytext=(4, -9 - 8 * k), fontsize=6.5, color=colour)
        if counts_ax is not None:
            low = np.array([float(b["low"]) for b in bins])
            counts_ax.bar(low + 0.01 + k * width, [int(b["events"]) for b in bins], width=width,
                          align="edge", color=colour, label=variant)
    ax.set_xlim(0, 1)
    ax.set_ylim(-0.02, 1.05)
    ax.set_xlabel("stated link probability (bin mean)")
    ax.set_ylabel("fraction of events right")
    ax.set_aspect("equal")
    ax.grid(True, linewidth=0.3)
    ax.legend(loc="upper left", fontsize="small")
    if counts_ax is not None:
        counts_ax.set_xlim(0, 1)
        counts_ax.set_xticks(np.arange(11) / 10)
        counts_ax.set_xlabel("link probability bin")
        counts_ax.set_ylabel("events")
        counts_ax.yaxis.get_major_locator().set_params(integer=True)
        counts_ax.grid(True, axis="y", linewidth=0.3)


# =========================================================================== 3-D snapshots
class Arrow(NamedTuple):
    """A force arrow to draw: tail at ``point_world`` (3,) [m], force ``force_world`` (3,) [N]."""

    point_world: FloatArray
    force_world: FloatArray
    colour: str
    label: str


class ContactView(NamedTuple):
    """What one variant reports over a time window: the content of one snapshot panel.

    ``link``: reported link ("" when none). ``point_link``: (3,) mean point in that link's
    frame [m]. ``force_world``: (3,) mean force [N], world frame. ``t0``, ``t1`` [s].
    """

    variant: str
    link: str
    point_link: FloatArray
    force_world: FloatArray
    t0: float
    t1: float
    slot: int = 0
    """The estimate's contact slot (``c<slot>.*``; 0 for a single contact)."""


class TrueContact(NamedTuple):
    """One true contact over a time window: its ``slot`` (``truth.<slot>.*``; 0 for the single
    truth columns), ``link``, mean ``point`` (3,) [m] and ``force`` (3,) [N], true world."""

    slot: int
    link: str
    point: FloatArray
    force: FloatArray


class Snapshot(NamedTuple):
    """What ``snapshot`` drew: camera azimuth [deg], the arrows (drawn frame), scale [m/N]."""

    azim: float
    arrows: tuple[Arrow, ...]
    scale: float


def summarize_window(variant: str, estimate: pd.DataFrame, t0: float, t1: float) -> ContactView:
    """A variant's estimate over ``[t0, t1]`` [s]: the link reported most often (ignoring
    no-contact samples), the mean link-frame point over the samples on that link, and the
    mean force over the window."""
    t = estimate["t"].to_numpy(dtype=float)
    inside = (t >= t0) & (t <= t1)
    if not inside.any():
        inside = np.zeros(len(t), dtype=bool)
        inside[int(np.argmin(np.abs(t - 0.5 * (t0 + t1))))] = True
    window = estimate[inside]
    labels = link_labels(window["link"])
    reported = labels[labels != NO_LINK]
    force = vectors(window, "f").mean(axis=0)
    if len(reported) == 0:
        return ContactView(variant, "", np.full(3, np.nan), force, t0, t1)
    names, counts = np.unique(reported.astype(str), return_counts=True)
    link = str(names[int(np.argmax(counts))])
    on_link = labels == link
    point = np.nanmean(vectors(window[on_link], "l"), axis=0)
    return ContactView(variant, link, point, force, t0, t1)


def truth_window(signals: pd.DataFrame, t0: float, t1: float
                 ) -> tuple[str, FloatArray, FloatArray] | None:
    """The true contact over ``[t0, t1]`` [s]: ``(link, mean point (3,) [m], mean force (3,)
    [N])`` in the true world frame, over the samples where a true force acts; None if none."""
    if not has_truth(signals) or "truth.link" not in signals.columns:
        return None
    t = signals["t"].to_numpy(dtype=float)
    window = signals[(t >= t0) & (t <= t1)]
    labels = link_labels(window["truth.link"])
    active = labels != NO_LINK
    if not active.any():
        return None
    names, counts = np.unique(labels[active].astype(str), return_counts=True)
    link = str(names[int(np.argmax(counts))])
    sel = window[labels == link]
    return link, vectors(sel, "truth.p").mean(axis=0), vectors(sel, "truth.f").mean(axis=0)


def _nanmean(values: FloatArray) -> FloatArray:
    """The mean ``(3,)`` of the rows of ``values`` ``(N, 3)`` with every entry finite (NaN
    when none is)."""
    finite = np.all(np.isfinite(values), axis=1)
    return values[finite].mean(axis=0) if finite.any() else np.full(values.shape[1], np.nan)


def _majority(labels: Any) -> str:
    names, counts = np.unique(np.asarray(labels).astype(str), return_counts=True)
    return str(names[int(np.argmax(counts))])


def truth_contacts(signals: pd.DataFrame, t0: float, t1: float) -> list[TrueContact]:
    """Every true contact over ``[t0, t1]`` [s], one per ``truth.<k>.*`` slot that acts in the
    window (``schema.truth_contact_slots``): its majority link, the mean point and force over
    the samples on that link; without slot columns, the single truth (``truth_window``) as
    slot 0. Empty without truth or force."""
    if not has_truth(signals):
        return []
    slots = schema.truth_contact_slots(signals.columns)
    if slots == 0:
        single = truth_window(signals, t0, t1)
        return [] if single is None else [TrueContact(0, *single)]
    t = signals["t"].to_numpy(dtype=float)
    window = signals[(t >= t0) & (t <= t1)]
    out = []
    for k, columns in enumerate(schema.truth_slot_columns(signals.columns)):
        labels = link_labels(window[columns.link])
        if not (labels != NO_LINK).any():
            continue
        link = _majority(labels[labels != NO_LINK])
        on = window[labels == link]
        out.append(TrueContact(k, link, on[list(columns.point)].to_numpy(dtype=float).mean(axis=0),
                               on[list(columns.force)].to_numpy(dtype=float).mean(axis=0)))
    return out


def estimated_contacts(variant: str, estimate: pd.DataFrame, t0: float, t1: float,
                       robot: RobotModel | None = None,
                       signals: pd.DataFrame | None = None) -> list[ContactView]:
    """Every estimated contact over ``[t0, t1]`` [s], one ``ContactView`` per ``c<k>.*`` slot
    that holds a contact in the window (``schema.contact_slots``), in slot order.

    A window with at most one contact (or a table without slot columns) gives
    ``summarize_window``'s one view, as for a single contact (its link ``""`` when none).
    With several, each slot's view is its majority link, the mean of ``c<k>.fx fy fz`` over
    its samples on that link, and the mean point in that link's frame: slot 0's from
    ``lx ly lz`` where ``link`` is that link, the others' world points mapped through the
    link's pose at each sample (``robot_plot.points_in_link``, the robot at ``q.*`` and
    ``base.*`` of ``signals``; NaN without ``robot`` and ``signals``).
    """
    single = summarize_window(variant, estimate, t0, t1)
    slots = schema.contact_slots(estimate.columns)
    if slots == 0:
        return [single]
    t = estimate["t"].to_numpy(dtype=float)
    window = estimate[(t >= t0) & (t <= t1)]
    active = [(k, link_labels(window[schema.contact_columns(k)[0]])) for k in range(slots)]
    active = [(k, labels) for k, labels in active if (labels != NO_LINK).any()]
    if len(active) <= 1:
        return [single._replace(slot=active[0][0]) if active else single]
    views = []
    for k, labels in active:
        columns = schema.contact_columns(k)  # link fx fy fz px py pz
        link = _majority(labels[labels != NO_LINK])
        on = window[labels == link]
        force = _nanmean(on[list(columns[1:4])].to_numpy(dtype=float))
        if k == 0 and {"lx", "ly", "lz"} <= set(on.columns) and \
                (link_labels(on["link"]) == link).any():
            same = on[link_labels(on["link"]) == link]
            point = _nanmean(vectors(same, "l"))
        elif robot is not None and signals is not None and link in {n.name for n in robot.links}:
            rows = signals_at(signals, on["t"].to_numpy(dtype=float), list(signals.columns))
            point = _nanmean(points_in_link(robot, rows, link,
                                            on[list(columns[4:7])].to_numpy(dtype=float)))
        else:
            point = np.full(3, np.nan)
        views.append(ContactView(variant, link, point, force, t0, t1, k))
    return views


def true_to_drawn(row: Mapping[str, Any]) -> FloatArray:
    """``T_drawn_trueworld`` ``(4, 4)``: maps true-world points into the frame the robot is drawn in.

    The robot is drawn at the estimator's base pose (``base.*``) while ``truth.p*`` are in the
    simulator's world; the map goes through the base: ``T_world_base · T_trueworld_base⁻¹``.
    Identity when either base pose is missing (then the two worlds are taken as one).
    """
    T_world_base = base_pose_from_row(row, "base")
    T_true_base = base_pose_from_row(row, "truth.base")
    if T_world_base is None or T_true_base is None:
        return np.eye(4)
    return np.asarray(T_world_base @ np.linalg.inv(T_true_base))


def arrow_scale(forces: Sequence[FloatArray], length: float = 0.35) -> float:
    """Metres per newton so that the largest of ``forces`` is drawn ``length`` [m] long."""
    largest = max((float(np.linalg.norm(f)) for f in forces if np.all(np.isfinite(f))), default=0.0)
    return length / largest if largest > 1e-9 else 0.0


def view_azimuth(yaw: float, offset_world: FloatArray, force_world: FloatArray) -> float:
    """A camera azimuth [deg] that sees the contact: on the side of the robot where the point
    lies (``offset_world``, from the base, (3,)), and across the force (arrow not foreshortened).

    ``yaw``: the base's heading [rad]; candidates are every 30° around it, 15° off the
    robot's axes (an orthographic view along a world axis collapses that axis).
    """
    best, best_score = np.degrees(yaw), -np.inf
    for delta in range(-165, 180, 30):
        azim = np.degrees(yaw) + delta
        camera = np.array([np.cos(np.radians(azim)), np.sin(np.radians(azim)), 0.0])
        offset = offset_world.copy()
        offset[2] = 0
        force = force_world / max(float(np.linalg.norm(force_world)), 1e-9)
        score = (0.5 * float(camera @ offset) / max(float(np.linalg.norm(offset)), 0.05)
                 - 1.0 * abs(float(camera @ force)) + 0.3 * np.cos(np.radians(delta)))
        if score > best_score:
            best, best_score = azim, score
    return float(best)


def draw_arrows(ax: Any, arrows: Sequence[Arrow], scale: float) -> None:
    """Force arrows on a 3-D axis, tail at the contact point, ``scale`` [m/N], drawn on top."""
    for arrow in arrows:
        p, f = np.asarray(arrow.point_world), np.asarray(arrow.force_world) * scale
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(f))) or np.linalg.norm(f) < 1e-6:
            continue
        ax.quiver(p[0], p[1], p[2], f[0], f[1], f[2], color=arrow.colour, linewidth=2.2,
                  arrow_length_ratio=0.22, label=arrow.label, zorder=10)
        ax.scatter([p[0]], [p[1]], [p[2]], s=18, color=arrow.colour, edgecolors="black",
                   linewidths=0.5, zorder=11, depthshade=False)


def _cube(ax: Any, centre: FloatArray, half: float) -> None:
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1), zoom=1.1)


def style_3d(ax: Any, fontsize: float = 7) -> None:
    """Light 3-D axes: transparent panes, thin grid, small tick labels, labels with units."""
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_pane_color((0.97, 0.97, 0.97, 0.6))
    ax.set_xlabel("x [m]", labelpad=-6, fontsize=fontsize)
    ax.set_ylabel("y [m]", labelpad=-6, fontsize=fontsize)
    ax.set_zlabel("z [m]", labelpad=-6, fontsize=fontsize)
    ax.tick_params(labelsize=fontsize - 1, pad=-2)


def snapshot(ax: Any, robot: RobotModel, row: Mapping[str, Any], view: ContactView | None,
             truth: tuple[str, FloatArray, FloatArray] | None = None, *,
             scale: float | None = None, zoom: float | None = None,
             mesh_points: int = 250, azim: float | None = None, elev: float = 12.0,
             title: str | None = None) -> Snapshot:
    """The paper's Fig. 4 panel: the robot at one dataset row with the reported link highlighted.

    ``row``: a signals row (``q.*``, ``base.*`` and, in simulation, ``truth.base.*``); the
    robot is drawn at the estimator's base pose. ``view``: the estimate (its point, in the
    link frame, is placed on the drawn link, so the green arrow starts on that link's
    surface). ``truth``: ``(link, point, force)`` in the true world (``truth_window``), drawn
    red; the true link is drawn red when it differs from the reported one (orange).
    ``scale`` [m/N] for the arrows (default: the largest arrow 0.35 m long, or 0.6 ``zoom``
    in a close-up). ``zoom``: half-width [m] of a close-up cube centred on the contact
    point (the estimated one, else the true one) instead of the whole robot. ``azim``
    [deg]: camera azimuth (default: chosen to see the contact, ``view_azimuth``).
    Returns the azimuth used and the arrows drawn (world points of the drawing).
    ``snapshot_contacts`` draws several contacts.
    """
    return snapshot_contacts(ax, robot, row, [view] if view is not None else [],
                             [TrueContact(0, *truth)] if truth is not None else [], scale=scale,
                             zoom=zoom, mesh_points=mesh_points, azim=azim, elev=elev,
                             title=title)


def snapshot_contacts(ax: Any, robot: RobotModel, row: Mapping[str, Any],
                      views: Sequence[ContactView], truths: Sequence[TrueContact] = (), *,
                      scale: float | None = None, zoom: float | None = None,
                      mesh_points: int = 250, azim: float | None = None, elev: float = 12.0,
                      title: str | None = None) -> Snapshot:
    """``snapshot`` with every contact: one arrow per estimated contact of ``views`` and per
    true contact of ``truths``, each in its slot's colour (``ESTIMATE_SLOT_ARROWS``,
    ``TRUTH_SLOT_ARROWS``; slot 0 green and red as for a single contact). Every reported
    link is orange, every true link that no view reports red. The close-up and the camera
    follow the first view with a link (the contact the panel is about), else the first
    true contact.
    """
    q = configuration_from_row(robot, row)
    poses = link_poses(robot, q)
    arrows: list[Arrow] = []
    highlight: dict[str, str] = {}
    centre: FloatArray | None = None
    target: Arrow | None = None
    T = true_to_drawn(row) if truths else np.eye(4)
    for true in truths:
        point = T[:3, :3] @ true.point + T[:3, 3]
        label = f"true ({true.link})" if len(truths) == 1 else f"true {true.slot} ({true.link})"
        arrows.append(Arrow(point, T[:3, :3] @ true.force,
                            slot_colour(TRUTH_SLOT_ARROWS, true.slot), label))
        if true.link in robot.geometry:
            highlight[true.link] = TRUE_LINK
        if centre is None:
            centre, target = point, arrows[-1]
    estimated_centre: FloatArray | None = None
    first_view = True
    for view in views:
        if not view.link:
            continue
        if view.link not in poses:
            raise ReportError(f"estimate reports link '{view.link}', which {robot.name} lacks")
        T_world_link = poses[view.link]
        point = T_world_link.rotation @ view.point_link + T_world_link.translation
        label = (f"estimate ({view.link})" if len(views) == 1
                 else f"estimate c{view.slot} ({view.link})")
        arrows.append(Arrow(point, view.force_world,
                            slot_colour(ESTIMATE_SLOT_ARROWS, view.slot), label))
        if view.link in robot.geometry:
            highlight[view.link] = REPORTED_LINK
        if first_view:
            target, first_view = arrows[-1], False
            if np.all(np.isfinite(point)):
                estimated_centre = point
    if estimated_centre is not None:
        centre = estimated_centre
    if scale is None:
        scale = arrow_scale([a.force_world for a in arrows],
                            0.35 if zoom is None else 0.6 * zoom)
    close_up = zoom is not None and centre is not None and bool(np.all(np.isfinite(centre)))
    if close_up and centre is not None and zoom is not None:
        _cube(ax, centre, zoom)
    else:
        points = robot_points(robot, q)
        tips = [np.atleast_2d(a.point_world + a.force_world * scale) for a in arrows
                if np.all(np.isfinite(a.point_world)) and np.all(np.isfinite(a.force_world))]
        everything = np.concatenate([points, *tips])
        lo, hi = everything.min(axis=0) - 0.03, everything.max(axis=0) + 0.03
        _cube(ax, (lo + hi) / 2, float(np.max(hi - lo)) / 2)
    near = (np.asarray(centre), float(np.sqrt(3.0) * zoom)) if close_up and centre is not None \
        and zoom is not None else None
    draw_robot(ax, robot, q, highlight=highlight, mesh_points=mesh_points, skeleton=True,
               resolution=28 if close_up else 16, clip=close_up, near=near)
    draw_arrows(ax, arrows, scale)
    ax.computed_zorder = False
    if azim is None:
        R_world_base = poses[robot.links[0].name].rotation
        yaw = float(np.arctan2(R_world_base[1, 0], R_world_base[0, 0]))
        if target is None and arrows:
            target = arrows[-1]
        azim = view_azimuth(yaw, (target.point_world - q[:3]) if target else np.zeros(3),
                            target.force_world if target else np.zeros(3))
    ax.view_init(elev=elev, azim=azim)
    # orthographic: parallel arrows stay parallel, lengths compare across the figure
    ax.set_proj_type("ortho")
    style_3d(ax)
    if title:
        ax.set_title(title, fontsize=9, pad=0)
    return Snapshot(float(azim), tuple(arrows), scale)


# =========================================================================== recorded signals
def joint_groups(robot: RobotModel) -> list[tuple[str, list[str]]]:
    """The robot's joints as kinematic chains, in model order: ``[(label, joint names)]``.

    A chain starts at a joint whose parent is the floating base or has several child joints
    (G1: left leg, right leg, waist, left arm, right arm); its label names its first and
    last joint.
    """
    model = robot.model
    children: dict[int, int] = {}
    for j in range(2, model.njoints):
        children[model.parents[j]] = children.get(model.parents[j], 0) + 1
    groups: list[list[str]] = []
    for j in range(2, model.njoints):
        parent = model.parents[j]
        if parent <= 1 or children.get(parent, 0) > 1 or not groups:
            groups.append([])
        groups[-1].append(model.names[j])
    known = set(robot.joint_names)
    out = []
    for names in groups:
        names = [name for name in names if name in known]
        if names:
            first, last = (short_joint_name(n) for n in (names[0], names[-1]))
            out.append((first if len(names) == 1 else f"{first} ... {last}", names))
    return out


def short_joint_name(name: str) -> str:
    """A joint's name without a trailing ``_joint``."""
    return name[: -len("_joint")] if name.endswith("_joint") else name


def envelope(t: FloatArray, y: FloatArray, max_points: int = MAX_LINE_POINTS
             ) -> tuple[FloatArray, FloatArray]:
    """``t`` (N,), ``y`` (N, k) reduced to at most ``max_points`` samples per column by
    keeping each bin's minimum and maximum (spikes survive, unlike a stride)."""
    n = t.shape[0]
    if n <= max_points:
        return t, y
    bins = max_points // 2
    edges = np.linspace(0, n, bins + 1).astype(int)
    t_out = np.repeat(0.5 * (t[edges[:-1]] + t[np.maximum(edges[1:] - 1, 0)]), 2)
    y_out = np.empty((2 * bins, y.shape[1]))
    y_out[0::2] = np.minimum.reduceat(y, edges[:-1], axis=0)
    y_out[1::2] = np.maximum.reduceat(y, edges[:-1], axis=0)
    return t_out, y_out


def plot_signals(ax: Any, t: FloatArray, values: FloatArray, labels: Sequence[str],
                 ylabel: str, title: str = "") -> None:
    """Recorded streams over time on one axis: ``values`` (N, k), one line per column,
    labelled ``labels`` (k), y axis ``ylabel`` (with its unit)."""
    t_plot, y_plot = envelope(np.asarray(t, dtype=float), np.asarray(values, dtype=float))
    colours = _line_colours(len(labels))
    for k, label in enumerate(labels):
        ax.plot(t_plot, y_plot[:, k], color=colours[k], linewidth=0.7, label=label)
    robust_ylim(ax, [y_plot])
    ax.set_ylabel(ylabel)
    ax.grid(True, linewidth=0.3)
    if title:
        ax.set_title(title, fontsize=9, loc="left")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=6.5, frameon=False,
              borderaxespad=0.0, handlelength=1.2)


def _line_colours(count: int) -> list[Any]:
    import matplotlib

    cmap = matplotlib.colormaps["tab10" if count <= 10 else "tab20"]
    return [cmap(k % cmap.N) for k in range(count)]


def euler_zyx(quat_wxyz: FloatArray) -> FloatArray:
    """Roll, pitch, yaw (N, 3) [rad] of orientations (N, 4) w x y z: ``R = Rz(yaw) Ry(pitch)
    Rx(roll)``, yaw unwrapped over time."""
    R = quat_wxyz_to_matrix(np.asarray(quat_wxyz, dtype=float))
    roll = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    pitch = -np.arcsin(np.clip(R[:, 2, 0], -1.0, 1.0))
    yaw = np.unwrap(np.arctan2(R[:, 1, 0], R[:, 0, 0]))
    return np.stack([roll, pitch, yaw], axis=1)
