"""The campaign report of a batch: one PDF across every log of ``vskin batch run``'s OUTDIR.

``write_campaign_report(outdir, output)`` reads ``OUTDIR/summary.parquet`` and
``OUTDIR/events.csv`` (``pipeline.batch.summary``) and writes an A4 PDF atomically (temporary
sibling, then rename), one section a page:

1. ``summary``: counts (logs ok / failed / interrupted, logged time, events per variant),
   one row per log (number ``#``, dataset, status, duration, events, wall time) and the
   failed logs with their error (real, searchable text);
2. ``events-per-link``: contact events per link and variant, and per link and log;
3. ``forces``: distributions of the events' mean |F| [N] per variant and per link, and of
   their durations [s];
4. ``metrics`` (when some log has truth): force, direction, link and point errors per log
   and variant, then the table of those metrics.

Logs are numbered in the summary's order; plots name them by that number.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from virtualskin.errors import ReportError
from virtualskin.files import atomic_write

if TYPE_CHECKING:
    from matplotlib.figure import Figure

A4_LANDSCAPE = (11.69, 8.27)
"""Page size of the plot pages [in]."""
MAX_HEATMAP_LOGS = 60
"""Above this many logs the per-log event map is left out (unreadable)."""
METRICS = (("force_err_median_n", "median force error [N]"),
           ("direction_err_median_deg", "median direction error [deg]"),
           ("link_accuracy", "link accuracy (tracked)"),
           ("point_err_median_m", "median point error [m]"))
"""The metrics plotted per log (keys of ``pipeline.evaluate``)."""


@dataclass(frozen=True)
class Campaign:
    """A batch's outputs: the summary (one row per log, ``pipeline.batch.summary.summary_table``)
    and every contact event (``events.csv``), with ``variants`` in column order."""

    outdir: Path
    summary: pd.DataFrame
    events: pd.DataFrame
    variants: tuple[str, ...]

    @property
    def metric_variants(self) -> tuple[str, ...]:
        return tuple(v for v in self.variants
                     if any(f"{v}.{key}" in self.summary.columns for key, _ in METRICS)
                     and self.summary[[c for c in self.summary.columns
                                       if c.startswith(f"{v}.")]].notna().any().any())


@dataclass(frozen=True)
class CampaignReportResult:
    """What ``write_campaign_report`` wrote: the PDF and its page names in order."""

    pdf: Path
    pages: tuple[str, ...]


def load_campaign(outdir: str | Path) -> Campaign:
    """The summary and events of a batch OUTDIR (``ReportError`` when it has none)."""
    outdir = Path(outdir)
    summary_path, events_path = outdir / "summary.parquet", outdir / "events.csv"
    if not summary_path.exists():
        raise ReportError(f"{outdir} has no summary.parquet: not a batch output folder (run "
                          "vskin batch run first)")
    try:
        summary = pd.read_parquet(summary_path)
        events = (pd.read_csv(events_path, keep_default_na=False, na_values=[""])
                  if events_path.exists() else pd.DataFrame())
    except (OSError, ValueError) as err:
        raise ReportError(f"cannot read the batch outputs in {outdir}: {err}") from err
    for column in ("path", "dataset", "status"):
        if column not in summary.columns:
            raise ReportError(f"{summary_path} has no column '{column}'; columns: "
                              + ", ".join(map(str, summary.columns)))
    variants = tuple(c[: -len(".events")] for c in summary.columns if c.endswith(".events"))
    if len(events):
        for column in ("variant", "dataset", "link"):
            if column not in events.columns:
                raise ReportError(f"{events_path} has no column '{column}'")
        events["link"] = events["link"].fillna("").astype(str)
    return Campaign(outdir, summary.reset_index(drop=True), events, variants)


# =========================================================================== pages
def _figure(size: tuple[float, float] = A4_LANDSCAPE) -> Figure:
    from matplotlib.figure import Figure

    return Figure(figsize=size)


def _fmt(value: Any, digits: int = 4) -> str:
    from virtualskin.reports.report import fmt

    if value is None or (isinstance(value, float) and np.isnan(value)) or value is pd.NA:
        return "-"
    return fmt(value, digits)


def _shorten(text: str, width: int) -> str:
    return text if len(text) <= width else text[: width - 1] + "…"


def _log_numbers(campaign: Campaign) -> dict[str, int]:
    return {str(name): k + 1 for k, name in enumerate(campaign.summary["dataset"])}


def summary_pages(campaign: Campaign) -> list[Figure]:
    """Counts, the table of logs and the failures (page 1 and its continuations)."""
    from virtualskin.reports.report import PageFlow

    summary = campaign.summary
    status = summary["status"].astype(str)
    flow = PageFlow(f"virtualskin campaign: {campaign.outdir.resolve().name}", _figure)
    duration = (pd.to_numeric(summary["duration_s"], errors="coerce").to_numpy(dtype=float)
                if "duration_s" in summary.columns else np.zeros(0))
    lines = [f"batch folder: {campaign.outdir.resolve()}",
             f"logs: {len(summary)} — {int((status == 'ok').sum())} ok, "
             f"{int((status == 'failed').sum())} failed, "
             f"{int((status == 'interrupted').sum())} interrupted",
             f"logged time: {float(np.nansum(duration)):.1f} s"]
    for variant in campaign.variants:
        count = pd.to_numeric(summary[f"{variant}.events"], errors="coerce")
        lines.append(f"contact events ({variant}): {int(np.nansum(count))}")
    if "reused" in summary.columns:
        lines.append(f"reused from an earlier run: {int((summary['reused'] == 'record').sum())}")
    flow.heading("Campaign")
    flow.lines(lines)
    flow.heading("Logs" + (" (contact events per variant)" if campaign.variants else ""))
    header = ["#", "dataset", "status", "duration [s]", *campaign.variants, "wall [s]"]
    rows = []
    for k, row in enumerate(summary.itertuples(index=False)):
        values = row._asdict()
        rows.append([str(k + 1), _shorten(str(values["dataset"]), 48), str(values["status"]),
                     _fmt(summary.at[k, "duration_s"] if "duration_s" in summary else None),
                     *(_fmt(summary.at[k, f"{v}.events"]) for v in campaign.variants),
                     _fmt(summary.at[k, "wall_s"] if "wall_s" in summary else None, 3)])
    n_var = len(campaign.variants)
    widths = [0.05, 0.43, 0.1, 0.12, *([0.2 / max(n_var, 1)] * n_var), 0.1]
    if not n_var:
        widths[1] += 0.2
    flow.table(header, rows, widths)
    exports = export_lines(campaign)
    if exports:
        flow.heading("View in Foxglove (vskin export)")
        flow.lines([_shorten(line, 118) for line in exports])
    failed = summary[status == "failed"]
    if len(failed):
        import textwrap

        flow.heading(f"Failed logs ({len(failed)})")
        numbers = _log_numbers(campaign)
        for r in failed.itertuples(index=False):
            flow.lines([f"#{numbers[str(r.dataset)]}  {_shorten(str(r.path), 120)}",
                        *("      " + line for line in textwrap.wrap(str(r.error), 112))])
    return flow.pages


def export_lines(campaign: Campaign) -> list[str]:
    """``#k  vskin export ...``: the export command of each log whose dataset has estimates
    (status ok), numbered as in the summary."""
    from virtualskin.reports.report import export_command

    if not campaign.variants:
        return []
    summary = campaign.summary
    return [f"#{k + 1}  {export_command(campaign.outdir / str(summary.at[k, 'dataset']))}"
            for k in range(len(summary)) if str(summary.at[k, "status"]) == "ok"]


def _no_data(ax: Any, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=10)
    ax.set_xticks([])
    ax.set_yticks([])


def _title(fig: Figure, text: str) -> None:
    fig.suptitle(text, fontsize=12, weight="bold", x=0.05, ha="left")


def _contact_events(campaign: Campaign) -> pd.DataFrame:
    events = campaign.events
    if not len(events):
        return events
    return events[events["link"] != ""]


def events_page(campaign: Campaign) -> Figure:
    """Events per link and variant (bars), and per link and log (a count map)."""
    from virtualskin.reports import figures as F

    fig = _figure()
    _title(fig, "Contact events per link")
    events = _contact_events(campaign)
    grid = fig.add_gridspec(1, 2, width_ratios=(1, 1.3), left=0.2, right=0.97, wspace=0.5,
                            top=0.9, bottom=0.1)
    ax = fig.add_subplot(grid[0, 0])
    if not len(events):
        _no_data(ax, "no contact events in the campaign")
        return fig
    counts = events.groupby(["link", "variant"]).size().unstack(fill_value=0)
    counts = counts.loc[counts.sum(axis=1).sort_values().index]
    variants = [v for v in campaign.variants if v in counts.columns] or list(counts.columns)
    height = 0.8 / max(len(variants), 1)
    y = np.arange(len(counts))
    for k, variant in enumerate(variants):
        ax.barh(y + (k - (len(variants) - 1) / 2) * height, counts[variant], height=height,
                color=F.variant_colour(variant, k), label=variant)
    ax.set_yticks(y, [str(i) for i in counts.index], fontsize=7)
    ax.set_xlabel("events")
    ax.legend(loc="lower right")
    ax.set_title("events per link and variant")
    numbers = _log_numbers(campaign)
    first = variants[0]
    mine = events[events["variant"] == first]
    ax2 = fig.add_subplot(grid[0, 1])
    if len(numbers) > MAX_HEATMAP_LOGS:
        _no_data(ax2, f"{len(numbers)} logs: per-log map left out (> {MAX_HEATMAP_LOGS})")
        return fig
    table = (mine.assign(log=mine["dataset"].map(numbers)).groupby(["link", "log"]).size()
             .unstack(fill_value=0).reindex(index=counts.index, columns=range(1, len(numbers) + 1),
                                            fill_value=0))
    image = ax2.imshow(table.to_numpy(), aspect="auto", cmap="Blues", origin="lower",
                       interpolation="nearest")
    ax2.set_yticks(np.arange(len(table)), [str(i) for i in table.index], fontsize=7)
    ax2.set_xticks(np.arange(len(table.columns)), [str(c) for c in table.columns], fontsize=7)
    ax2.set_xlabel("log #")
    ax2.set_title(f"events per link and log ({first})")
    fig.colorbar(image, ax=ax2, label="events", shrink=0.8)
    return fig


def forces_page(campaign: Campaign) -> Figure:
    """Distributions of the events' mean |F| (per variant, per link) and durations."""
    fig = _figure()
    _title(fig, "Contact forces and durations")
    events = _contact_events(campaign)
    axes = fig.subplots(1, 3, gridspec_kw={"left": 0.06, "right": 0.98, "wspace": 0.45,
                                           "top": 0.88, "bottom": 0.28})
    if not len(events):
        for ax in axes:
            _no_data(ax, "no contact events")
        return fig
    from virtualskin.reports import figures as F

    magnitude = _magnitudes(events)
    variants = [v for v in campaign.variants if v in set(events["variant"])] or sorted(
        set(events["variant"]))
    bins = np.histogram_bin_edges(magnitude[np.isfinite(magnitude)], bins=20) \
        if np.isfinite(magnitude).any() else 10
    for k, variant in enumerate(variants):
        values = magnitude[(events["variant"] == variant).to_numpy()]
        axes[0].hist(values[np.isfinite(values)], bins=bins, histtype="step", linewidth=1.4,
                     color=F.variant_colour(variant, k), label=variant)
    for ax in axes:
        ax.ticklabel_format(axis="both", useOffset=False, style="plain")
    axes[0].set_xlabel("event mean |F| [N]")
    axes[0].set_ylabel("events")
    axes[0].legend()
    axes[0].set_title("mean |F| per event")
    first = (events["variant"] == variants[0]).to_numpy()
    links = events.loc[first, "link"].to_numpy()
    names = sorted(set(links), key=lambda name: -int((links == name).sum()))[:15]
    data = [magnitude[first][links == name] for name in names]
    axes[1].boxplot(data)
    axes[1].set_xticks(np.arange(1, len(names) + 1), names, rotation=70, ha="right",
                       fontsize=7)
    axes[1].set_ylabel("event mean |F| [N]")
    axes[1].set_title(f"mean |F| per link ({variants[0]})")
    durations = pd.to_numeric(events["duration"], errors="coerce").to_numpy(dtype=float) \
        if "duration" in events.columns else np.array([])
    for k, variant in enumerate(variants):
        values = durations[(events["variant"] == variant).to_numpy()] if len(durations) else []
        axes[2].hist(np.asarray(values)[np.isfinite(values)], bins=20, histtype="step",
                     linewidth=1.4, color=F.variant_colour(variant, k), label=variant)
    axes[2].set_xlabel("event duration [s]")
    axes[2].set_ylabel("events")
    axes[2].set_title("durations")
    return fig


def _magnitudes(events: pd.DataFrame) -> np.ndarray:
    if "force_mean_n" in events.columns:
        return pd.to_numeric(events["force_mean_n"], errors="coerce").to_numpy(dtype=float)
    force = events[["fx", "fy", "fz"]].apply(pd.to_numeric, errors="coerce").to_numpy(float)
    return np.asarray(np.linalg.norm(force, axis=1))


def metrics_page(campaign: Campaign) -> Figure:
    """Per log and variant: the ``METRICS`` as grouped bars."""
    from virtualskin.reports import figures as F

    fig = _figure()
    _title(fig, "Metrics per log (against truth)")
    axes = fig.subplots(2, 2, gridspec_kw={"left": 0.07, "right": 0.98, "hspace": 0.4,
                                           "wspace": 0.2, "top": 0.9, "bottom": 0.08})
    summary = campaign.summary
    variants = campaign.metric_variants
    x = np.arange(1, len(summary) + 1)
    width = 0.8 / max(len(variants), 1)
    for ax, (key, title) in zip(axes.ravel(), METRICS, strict=True):
        drawn = False
        for k, variant in enumerate(variants):
            column = f"{variant}.{key}"
            if column not in summary.columns:
                continue
            values = pd.to_numeric(summary[column], errors="coerce").to_numpy(dtype=float)
            ax.bar(x + (k - (len(variants) - 1) / 2) * width, values, width=width,
                   color=F.variant_colour(variant, k), label=variant)
            drawn = drawn or bool(np.isfinite(values).any())
        if not drawn:
            _no_data(ax, f"no {title}")
            continue
        ax.set_title(title)
        ax.set_xticks(x, [str(i) for i in x], fontsize=7)
        ax.set_xlabel("log #")
        ax.legend(fontsize=7)
    return fig


def metrics_table_pages(campaign: Campaign) -> list[Figure]:
    """The metric values per log and variant, as a table."""
    from virtualskin.reports.report import PageFlow

    flow = PageFlow("Metrics per log", _figure)
    summary = campaign.summary
    for variant in campaign.metric_variants:
        flow.heading(f"{variant}")
        header = ["#", "dataset", *(title.replace("median ", "") for _, title in METRICS)]
        rows = [[str(k + 1), _shorten(str(summary.at[k, "dataset"]), 40),
                 *(_fmt(summary.at[k, f"{variant}.{key}"])
                   if f"{variant}.{key}" in summary.columns else "-" for key, _ in METRICS)]
                for k in range(len(summary))]
        flow.table(header, rows, [0.05, 0.35, 0.15, 0.15, 0.15, 0.15])
    return flow.pages


def campaign_pages(campaign: Campaign) -> list[tuple[str, Figure]]:
    """``(name, figure)`` per page in order."""
    pages: list[tuple[str, Figure]] = []
    for k, page in enumerate(summary_pages(campaign)):
        pages.append(("summary" if k == 0 else f"summary-{k + 1}", page))
    pages.append(("events-per-link", events_page(campaign)))
    pages.append(("forces", forces_page(campaign)))
    if campaign.metric_variants:
        pages.append(("metrics", metrics_page(campaign)))
        for k, page in enumerate(metrics_table_pages(campaign)):
            pages.append(("metrics-table" if k == 0 else f"metrics-table-{k + 1}", page))
    return pages


def write_campaign_report(outdir: str | Path, output: str | Path,
                          pages: Sequence[str] = ()) -> CampaignReportResult:
    """Write the campaign PDF of batch folder ``outdir`` to ``output``, atomically.
    ``pages``: only these page names (default all)."""
    import matplotlib
    from matplotlib.backends.backend_pdf import PdfPages

    from virtualskin import __version__
    from virtualskin.files import check_output
    from virtualskin.reports.report import PDF_CREATOR, PDF_MARKER, RC_PARAMS

    campaign = load_campaign(outdir)
    output = Path(output)
    target = check_output(output, PDF_MARKER, overwrite=True)  # replaces only its own PDFs
    names: list[str] = []

    def write(temporary: Path) -> None:
        with matplotlib.rc_context(RC_PARAMS):
            built = campaign_pages(campaign)
            with PdfPages(temporary) as pdf:
                info = pdf.infodict()
                info["Title"] = f"virtualskin campaign: {campaign.outdir.resolve().name}"
                info["Creator"] = f"{PDF_CREATOR} {__version__}"
                for name, figure in built:
                    if pages and name not in pages:
                        continue
                    pdf.savefig(figure)
                    names.append(name)

    atomic_write(target, write)
    return CampaignReportResult(output, tuple(names))
