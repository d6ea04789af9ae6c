"""The PDF report of one dataset's estimation runs: tables, force/link/error plots, event snapshots.

``write_report(dataset, output)`` reads a dataset folder (DESIGN.md: ``signals.parquet``,
``meta.json``, ``estimates-<variant>.parquet`` with the JSON of its parameters beside it,
``events-<variant>.parquet``, ``metrics-<variant>.json``, ``cache/*.json``, and
``payload.toml`` after identification) and writes an A4 multi-page PDF, one page per
section (the summary may run over several when its tables are long):

1. summary: log, robot, duration, variants and their parameters, stage cache keys, the
   contact-event table of every variant (an ambiguous event's link as "A or B", with its
   link probability; a payload event, kind ``payload``, as "payload: LINK"), the payload
   segments of an identify document (``--payload FILE.toml``, or ``payload.toml``'s
   ``[[segments]]``) and, with truth, the metrics table, the episode accuracy (strict,
   set, share of "A or B", one row per episode) and the reliability table (real text,
   TrueType fonts: searchable);
2. force magnitude and components over time, every variant against the truth, the payload
   events shaded and labelled "payload", the identified payload segments framed and
   labelled with their link and mass;
3. reported link over time (one panel per variant, truth overlaid) and margin to the
   runner-up link;
4. with truth: point error and force error over time; where events carry a link
   probability, the reliability diagram (stated probability against fraction right per
   bin, the bin counts, the diagonal);
5. with ``payload.toml``: the identified payload against the truth, and the residual before
   and after identification;
6. one page per contact event of the first variant: the robot in its pose at the event's
   mid-time, whole and close-up, the reported link highlighted, estimated (green) and true
   (red) force arrows, tail at the contact point; one column per variant.

A dataset without estimates (a stock G1 log, which cannot be estimated yet) gets a signals
report instead: the summary (saying why there are no estimates), then the recorded streams
over time (``SIGNAL_PAGES``): joint positions, rates and torques, one panel per kinematic
chain; the IMU (proper acceleration, angular velocity, orientation as roll/pitch/yaw); the
F/T sensors and the odometry when the dataset has them.
"""

from __future__ import annotations

import json
import shlex
import tomllib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from virtualskin import __version__
from virtualskin.data import schema
from virtualskin.data.dataset import robot_entry
from virtualskin.errors import ReportError
from virtualskin.files import Marker, atomic_write, check_output
from virtualskin.pipeline.evaluate import event_confidence
from virtualskin.reports import figures as F
from virtualskin.reports.robot_plot import events_stance, observability_page

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from virtualskin.models.robot import RobotModel

A4_PORTRAIT = (8.27, 11.69)
"""Page size [in]."""
A4_LANDSCAPE = (11.69, 8.27)
MAX_WARNINGS = 6
"""Warnings of each variant's estimate listed on the summary page (the rest are counted)."""
CLOSE_UP_M = 0.16
"""Half-width [m] of the close-up views of the event pages."""
VARIANT_ORDER = ("dynamic", "static", "momentum")
"""Variants are listed in this order, then alphabetically; the first one's events get pages."""
RC_PARAMS: Any = {
    "pdf.fonttype": 42, "ps.fonttype": 42, "font.size": 9, "axes.titlesize": 10,
    "axes.labelsize": 9, "legend.fontsize": 8, "xtick.labelsize": 8, "ytick.labelsize": 8,
    "figure.dpi": 100,
}
"""Matplotlib settings of every report page: TrueType (searchable) text, A4-legible sizes."""


# =========================================================================== inputs
@dataclass(frozen=True)
class VariantResult:
    """One estimator variant's outputs in a dataset folder.

    ``estimates``: the per-sample table; ``events``: one row per contact event (``start``,
    ``end`` [s], ``link``, mean force ``fx fy fz`` [N] world, mean point ``px py pz`` [m]
    world and ``lx ly lz`` [m] link frame); ``metrics``: ``metrics-<variant>.json`` (None
    without truth or evaluation); ``params``: the JSON beside the estimates (None if absent).
    """

    name: str
    estimates: pd.DataFrame
    events: pd.DataFrame
    metrics: dict[str, Any] | None
    params: dict[str, Any] | None


@dataclass(frozen=True)
class ReportInputs:
    """Everything a report shows, read from one dataset folder."""

    dataset: Path
    signals: pd.DataFrame
    meta: dict[str, Any]
    variants: tuple[VariantResult, ...]
    cache_keys: tuple[tuple[str, str, str], ...] = ()
    """``(manifest file, stage, key)`` per stage cache manifest."""
    payload: dict[str, Any] | None = None
    """``payload.toml`` when identification ran."""
    segments: tuple[PayloadSegment, ...] = ()
    """The payload segments shown on the force timeline (``payload_segments``)."""
    segments_source: str = ""
    """The identify document the segments come from."""

    @property
    def truth(self) -> bool:
        return F.has_truth(self.signals)

    @property
    def estimates(self) -> dict[str, pd.DataFrame]:
        return {v.name: v.estimates for v in self.variants}


@dataclass(frozen=True)
class PayloadSegment:
    """One ``[[segments]]`` table of an identify document (``vskin identify --detect``,
    docs/identify.md): ``start``, ``end`` [s] dataset time, ``link``, ``mass`` [kg], and
    ``explained_share``, ``condition_number`` (None when the table lacks them)."""

    start: float
    end: float
    link: str
    mass: float
    explained_share: float | None = None
    condition_number: float | None = None


SEGMENT_KEYS = ("start", "end", "link", "mass")
"""The keys of a ``[[segments]]`` table the report needs."""


def _number(value: Any) -> float | None:
    """``value`` as a finite float (None: not a finite number)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if np.isfinite(value) else None


def payload_segments(document: Mapping[str, Any], source: str) -> tuple[PayloadSegment, ...]:
    """The ``[[segments]]`` of an identify document (parsed TOML) read from ``source``; a
    document without them has none. A segment without a finite ``start ≤ end``, a ``link``
    or a finite ``mass`` is a ``ReportError`` naming it."""
    tables = document.get("segments", [])
    if not isinstance(tables, list) or not all(isinstance(x, Mapping) for x in tables):
        raise ReportError(f"{source}: 'segments' must be an array of tables ([[segments]]) "
                          f"with {', '.join(SEGMENT_KEYS)}")
    out = []
    for k, table in enumerate(tables):
        start, end, mass = (_number(table.get(key)) for key in ("start", "end", "mass"))
        link = table.get("link")
        if start is None or end is None or mass is None or not isinstance(link, str) \
                or not link or start > end:
            raise ReportError(f"{source}: segment {k + 1} needs start ≤ end [s], a link and a "
                              f"mass [kg] (numbers), got " + ", ".join(
                                  f"{key}={table.get(key)!r}" for key in SEGMENT_KEYS))
        out.append(PayloadSegment(start, end, link, mass, _number(table.get("explained_share")),
                                  _number(table.get("condition_number"))))
    return tuple(out)


def read_payload_segments(path: str | Path) -> tuple[PayloadSegment, ...]:
    """The payload segments of the identify document ``path`` (``payload_segments``); a
    missing or unreadable file, or a TOML that is no identify document with ``[[segments]]``,
    is a ``ReportError``."""
    path = Path(path)
    if not path.is_file():
        raise ReportError(f"payload file {path} does not exist (give the payload.toml that "
                          "`vskin identify DATASET --detect` wrote)")
    try:
        document = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise ReportError(f"cannot read payload file {path}: {err}") from err
    if "segments" not in document:
        if "link" in document and "mass" in document:
            raise ReportError(f"payload file {path} has no [[segments]]: it was identified "
                              "without --detect (run `vskin identify DATASET --detect`)")
        raise ReportError(f"payload file {path} is not an identify document: it has no "
                          f"[[segments]] tables ({', '.join(SEGMENT_KEYS)}); keys: "
                          + (", ".join(sorted(document)) or "none"))
    return payload_segments(document, str(path))


EVENT_ALIASES: dict[str, tuple[str, ...]] = {
    "start": ("start", "t_start", "t0"), "end": ("end", "t_end", "t1"), "link": ("link",),
    **{f"{k}{c}": (f"{k}{c}", f"mean_{k}{c}", f"{k}{c}_mean")
       for k in ("f", "p", "l") for c in "xyz"},
}
"""Column names of an events table accepted for each field the report uses."""


CONFIDENCE_COLUMNS = ("link_probability", "ambiguous", "link_set")
"""The events' confidence columns the report shows (``pipeline.evaluate.event_confidence``
fills them for tables written before they existed)."""


def normalize_events(events: pd.DataFrame, source: str) -> pd.DataFrame:
    """An events table with the columns ``start end link fx fy fz px py pz lx ly lz``
    (and ``force_mean_n``, the mean |F| [N], when the source has it), ``slot`` and
    ``partners`` (0 and ``""`` when the source predates them), ``kind`` (``"contact"``
    when it predates it), and ``link_probability``, ``ambiguous`` and ``link_set`` (NaN,
    False and the link when the source predates them)."""
    out = {}
    for name, aliases in EVENT_ALIASES.items():
        found = next((a for a in aliases if a in events.columns), None)
        if found is None:
            if name.startswith("p"):  # world point: not needed for the report's drawing
                out[name] = np.full(len(events), np.nan)
                continue
            raise ReportError(f"{source}: events table has no column '{name}' (or "
                              f"{', '.join(aliases[1:]) or 'alias'}); columns: "
                              + ", ".join(map(str, events.columns)))
        out[name] = events[found].to_numpy()
    if "force_mean_n" in events.columns:
        out["force_mean_n"] = events["force_mean_n"].to_numpy()
    frame = pd.DataFrame(out)
    frame["link"] = frame["link"].fillna("").astype(str)
    contacts = schema.with_event_defaults(events.reset_index(drop=True).assign(
        link=frame["link"].to_numpy()))
    # the several-contacts columns, at their defaults for a table written before them
    for name in schema.EVENTS_CONTACT_COLUMNS:
        column = contacts[name]
        frame[name] = (column.fillna(0).astype(np.int64) if name == "slot"
                       else column.fillna("").astype(str)).to_numpy()
    frame[schema.EVENTS_KIND] = contacts[schema.EVENTS_KIND].fillna(
        schema.EVENTS_DEFAULTS[schema.EVENTS_KIND]).astype(str).to_numpy()
    confidence = events[[c for c in CONFIDENCE_COLUMNS if c in events.columns]]
    return event_confidence(pd.concat([frame, confidence.reset_index(drop=True)], axis=1))


def _read_json(path: Path) -> dict[str, Any]:
    try:
        value = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ReportError(f"cannot read {path}: {err}") from err
    return value if isinstance(value, dict) else {"value": value}


def _read_parquet(path: Path) -> pd.DataFrame:
    try:
        return pd.read_parquet(path)
    except Exception as err:  # pyarrow raises a family of its own
        raise ReportError(f"cannot read {path}: {err}") from err


def read_signals(dataset: Path) -> tuple[pd.DataFrame, dict[str, Any]]:
    """``signals`` and ``meta`` of a dataset folder, through ``virtualskin.data.load_dataset``
    (which checks the schema and raises ``DataError`` naming what is wrong)."""
    from virtualskin.data import load_dataset

    loaded = load_dataset(dataset)
    return loaded.signals, dict(loaded.meta)


def _variant_sort_key(name: str) -> tuple[int, str]:
    return (VARIANT_ORDER.index(name) if name in VARIANT_ORDER else len(VARIANT_ORDER), name)


def available_variants(dataset: Path) -> list[str]:
    """Variants with an ``estimates-<variant>.parquet`` in ``dataset``, in report order."""
    names = [p.name[len("estimates-"):-len(".parquet")] for p in dataset.glob("estimates-*.parquet")]
    return sorted(names, key=_variant_sort_key)


def load_report_inputs(dataset: str | Path, variants: Sequence[str] = (),
                       payload: str | Path | None = None) -> ReportInputs:
    """Read what ``write_report`` shows from a dataset folder.

    ``variants``: which estimates to include (default: all, ``dynamic static momentum``
    first). ``payload``: an identify document whose ``[[segments]]`` the force timeline
    shows (``read_payload_segments``; None: those of ``DATASET/payload.toml``, if any).
    A dataset without estimates gives inputs without variants (a signals report).
    Raises ``ReportError`` when the folder is no dataset or a requested variant is missing
    (naming the available ones).
    """
    dataset = Path(dataset)
    if not dataset.is_dir():
        raise ReportError(f"dataset folder {dataset} does not exist")
    segments = read_payload_segments(payload) if payload is not None else ()
    signals, meta = read_signals(dataset)
    available = available_variants(dataset)
    if variants and not available:
        raise ReportError(f"{dataset} has no estimates-<variant>.parquet, so variant "
                          f"'{variants[0]}' cannot be shown; run `vskin estimate {dataset}` "
                          "first, or leave out --variant for a report of the signals alone")
    chosen = list(variants) or available
    for name in chosen:
        if name not in available:
            raise ReportError(f"variant '{name}' was not estimated in {dataset}; variants: "
                              + ", ".join(available))
    results = []
    for name in chosen:
        estimates = _read_parquet(dataset / f"estimates-{name}.parquet")
        for column in ("t", "fx", "fy", "fz", "link"):
            if column not in estimates.columns:
                raise ReportError(f"{dataset}/estimates-{name}.parquet has no column '{column}'")
        events_path = dataset / f"events-{name}.parquet"
        events = (normalize_events(_read_parquet(events_path), str(events_path))
                  if events_path.exists() else normalize_events(pd.DataFrame(
                      {c: [] for c in ("start", "end", "link", "fx", "fy", "fz",
                                       "lx", "ly", "lz")}), str(events_path)))
        metrics_path = dataset / f"metrics-{name}.json"
        params_path = dataset / f"estimates-{name}.json"
        results.append(VariantResult(
            name, estimates, events,
            _read_json(metrics_path) if metrics_path.exists() else None,
            _read_json(params_path) if params_path.exists() else None))
    cache_keys = []
    for manifest in sorted((dataset / "cache").glob("*.json")):
        content = _read_json(manifest)
        cache_keys.append((manifest.name, str(content.get("stage", manifest.stem)),
                           str(content.get("key", content.get("cache_key", "?")))))
    document = None
    payload_path = dataset / "payload.toml"
    if payload_path.exists():
        try:
            document = tomllib.loads(payload_path.read_text())
        except (OSError, tomllib.TOMLDecodeError) as err:
            raise ReportError(f"cannot read {payload_path}: {err}") from err
    source = str(payload) if payload is not None else ""
    if payload is None and document is not None:
        segments, source = payload_segments(document, str(payload_path)), str(payload_path)
    return ReportInputs(dataset, signals, meta, tuple(results), tuple(cache_keys), document,
                        segments, source if segments else "")


# =========================================================================== formatting
def flatten(value: Any, prefix: str = "") -> list[tuple[str, Any]]:
    """``[(dotted.key, leaf), ...]`` of a nested dict; lists of scalars stay one leaf."""
    if isinstance(value, Mapping):
        out: list[tuple[str, Any]] = []
        for key, sub in value.items():
            out.extend(flatten(sub, f"{prefix}.{key}" if prefix else str(key)))
        return out
    return [(prefix, value)]


def fmt(value: Any, digits: int = 4) -> str:
    """A short text for a table cell: numbers to ``digits`` significant figures."""
    if value is None:
        return "-"
    if isinstance(value, bool | np.bool_):
        return "yes" if value else "no"
    if isinstance(value, int | np.integer):
        return str(int(value))
    if isinstance(value, float | np.floating):
        if not np.isfinite(value):
            return "-"
        return f"{float(value):.{digits}g}"
    if isinstance(value, list | tuple | np.ndarray):
        return "[" + ", ".join(fmt(v, digits) for v in value) + "]"
    return str(value)


def _shorten(text: str, width: int) -> str:
    return text if len(text) <= width else text[: width - 1] + "…"


def _shorten_path(path: str, width: int) -> str:
    """``path`` in at most ``width`` characters, its end (the file's name) kept."""
    return path if len(path) <= width else "…" + path[-(width - 1):]


# =========================================================================== page flow
class PageFlow:
    """Lays text blocks and tables top to bottom on A4 pages, starting a page when one is full."""

    def __init__(self, title: str, new_figure: Callable[[tuple[float, float]], Figure]) -> None:
        self.title = title
        self.new_figure = new_figure
        self.pages: list[Figure] = []
        self.top = 0.0
        self.size = A4_PORTRAIT
        self.margin = 0.55  # [in]
        self.line = 0.155  # [in] per table row at 7.5 pt
        self._page()

    def _page(self) -> None:
        fig = self.new_figure(self.size)
        suffix = f" (continued, page {len(self.pages) + 1})" if self.pages else ""
        fig.text(self.margin / self.size[0], 1 - 0.45 / self.size[1], self.title + suffix,
                 fontsize=13, weight="bold", va="top")
        self.pages.append(fig)
        self.top = self.size[1] - 0.85

    @property
    def fig(self) -> Figure:
        return self.pages[-1]

    def _need(self, height: float) -> None:
        if self.top - height < self.margin:
            self._page()

    def heading(self, text: str) -> None:
        self._need(0.5 + 2 * self.line)  # a heading starts a page rather than end one
        self.top -= 0.1
        self.fig.text(self.margin / self.size[0], self.top / self.size[1], text, fontsize=10.5,
                      weight="bold", va="top")
        self.top -= 0.25

    def lines(self, rows: Sequence[str], fontsize: float = 8) -> None:
        for row in rows:
            self._need(self.line)
            self.fig.text(self.margin / self.size[0], self.top / self.size[1], row,
                          fontsize=fontsize, va="top")
            self.top -= self.line * fontsize / 7.5

    def table(self, header: Sequence[str], rows: Sequence[Sequence[str]],
              widths: Sequence[float]) -> None:
        """A ruled table; ``widths``: column shares of the text width (sum 1)."""
        remaining = list(rows)
        while True:
            self._need(3 * self.line)
            fit = max(1, int((self.top - self.margin) / self.line) - 1)
            chunk, remaining = remaining[:fit], remaining[fit:]
            height = self.line * (len(chunk) + 1)
            width = self.size[0] - 2 * self.margin
            ax = self.fig.add_axes((self.margin / self.size[0], (self.top - height) / self.size[1],
                                    width / self.size[0], height / self.size[1]))
            ax.axis("off")
            from matplotlib.transforms import Bbox

            cells = [list(r) for r in chunk] or [["(none)"] + [""] * (len(header) - 1)]
            table = ax.table(cellText=cells, colLabels=list(header), colWidths=list(widths),
                             cellLoc="left", colLoc="left", loc="upper left",
                             bbox=Bbox.from_bounds(0, 0, 1, 1))
            table.auto_set_font_size(False)
            table.set_fontsize(7.5)
            for (r, _), cell in table.get_celld().items():
                cell.set_linewidth(0.3)
                cell.PAD = 0.02
                if r == 0:
                    cell.set_facecolor("0.9")
                    cell.get_text().set_fontweight("bold")
            self.top -= height + 0.12
            if not remaining:
                return
            self._page()


# =========================================================================== pages
def _new_figure(size: tuple[float, float]) -> Figure:
    from matplotlib.figure import Figure

    return Figure(figsize=size)


LINK_CELL = 44
"""Characters of an event's link ("A or B") in the event tables (longer ones end in "…")."""


def probability_text(value: Any) -> str:
    """A link probability for a table cell: two decimals, "-" when there is none."""
    return f"{float(value):.2f}" if value is not None and np.isfinite(float(value)) else "-"


def event_link_text(event: Any) -> str:
    """An event's link as the report writes it: "A or B" (its ``link_set``, most probable
    first) when it is ambiguous, "-" when it has none; a payload event's (kind ``payload``)
    after "payload: "."""
    text = (" or ".join(str(event.link_set).split(";"))
            if bool(event.ambiguous) and str(event.link_set) else str(event.link) or "-")
    return f"payload: {text}" if is_payload(event) else text


def is_payload(event: Any) -> bool:
    """Whether an event row is of kind ``payload`` (a load carried, not a contact)."""
    return str(getattr(event, schema.EVENTS_KIND, "contact")) == "payload"


def payload_event_lines(events: pd.DataFrame) -> list[str]:
    """The summary's line on an events table's payload events (none: no line)."""
    spans = F.payload_event_spans(events)
    if not spans:
        return []
    total = sum(span.end - span.start for span in spans)
    count = int((events[schema.EVENTS_KIND] == "payload").sum())
    return [f"{count} payload event(s), {total:.1f} s: a load carried (long, steady, "
            "along gravity), not a contact; shaded on the force page"]


def segment_rows(segments: Sequence[PayloadSegment]) -> list[list[str]]:
    """The payload segments as text rows: #, start, end, link, mass, explained share,
    condition number."""
    return [[str(k + 1), f"{s.start:.2f}", f"{s.end:.2f}", s.link, f"{s.mass:.3f}",
             _share(s.explained_share), fmt(s.condition_number, 3)]
            for k, s in enumerate(segments)]


def segment_spans(segments: Sequence[PayloadSegment]) -> list[F.TimeSpan]:
    """The payload segments as the force timeline labels them: link and mass."""
    return [F.TimeSpan(s.start, s.end, f"{s.link} {s.mass:.2f} kg") for s in segments]


def several_contacts(events: pd.DataFrame) -> bool:
    """Whether an events table holds several contacts at once: some event in a slot above 0
    or with partners (then the event table shows its ``slot`` and ``with`` columns)."""
    return bool(len(events)) and (bool((events["slot"] > 0).any())
                                  or bool((events["partners"] != "").any()))


PARTNERS_TITLE = 48
"""Characters of an event's partners in its page's title (longer ones end in "…")."""
PARTNERS_CELL = 26
"""Characters of an event's partners (the links overlapping it) in the event tables."""
MULTI_LINK_CELL = 34
"""Characters of an event's link in an event table with the ``slot`` and ``with`` columns."""


def event_true_link(signals: pd.DataFrame, event: Any) -> str:
    """The true link of an event: the event's own link when a true contact acts on it during
    the event (``figures.truth_contacts``: every true contact), else the link the single
    truth names most over the event (its strongest contact), ``"(none)"`` without force."""
    t0, t1 = float(event.start), float(event.end)
    if str(event.link) in {c.link for c in F.truth_contacts(signals, t0, t1)}:
        return str(event.link)
    truth = F.truth_window(signals, t0, t1)
    return truth[0] if truth else "(none)"


def event_rows(inputs: ReportInputs, variant: VariantResult) -> list[list[str]]:
    """The event table of one variant as text rows (with the true link when truth exists;
    with the event's slot and partners when the table holds several contacts at once)."""
    rows = []
    multi = several_contacts(variant.events)
    for k, event in enumerate(variant.events.itertuples(index=False)):
        force = np.array([event.fx, event.fy, event.fz], dtype=float)
        point = np.array([event.lx, event.ly, event.lz], dtype=float)
        magnitude = float(getattr(event, "force_mean_n", np.linalg.norm(force)))
        row = [str(k + 1), f"{event.start:.2f}", f"{event.end:.2f}",
               _shorten(event_link_text(event), MULTI_LINK_CELL if multi else LINK_CELL),
               probability_text(event.link_probability), f"{magnitude:.1f}",
               "(" + ", ".join(f"{v:+.3f}" for v in point) + ")"]
        if multi:
            row.insert(3, f"c{int(event.slot)}")
            row.append(_shorten(", ".join(p for p in str(event.partners).split(";") if p)
                                or "-", PARTNERS_CELL))
        if inputs.truth:
            row.append(event_true_link(inputs.signals, event))
        rows.append(row)
    return rows


def event_table_layout(truth: bool, multi: bool) -> tuple[list[str], list[float]]:
    """Header and column widths (shares of the text width) of an event table, with the true
    link when ``truth``, with the slot and partners (``with``) when ``multi``."""
    header = ["#", "start [s]", "end [s]", "link", "p(link)", "mean |F| [N]",
              "mean point (link) [m]"]
    if multi:
        header.insert(3, "slot")
        header.append("with")
        widths = ([0.03, 0.06, 0.06, 0.04, 0.24, 0.055, 0.085, 0.18, 0.13, 0.12] if truth
                  else [0.03, 0.06, 0.06, 0.04, 0.3, 0.06, 0.09, 0.2, 0.16])
    else:
        widths = ([0.03, 0.065, 0.065, 0.3, 0.06, 0.1, 0.2, 0.18] if truth
                  else [0.03, 0.065, 0.065, 0.43, 0.06, 0.1, 0.25])
    if truth:
        header.append("true link")
    return header, widths


def dataset_title(dataset: Path) -> str:
    """The dataset's folder name, with its parent's when the name alone says little."""
    name = dataset.resolve().name
    return f"{dataset.resolve().parent.name}/{name}" if name in ("dataset", "data", "ds") else name


EXPORT_SUFFIX = "-view.mcap"
"""The end of the name of the export the reports suggest beside a dataset folder."""


def export_command(dataset: str | Path) -> str:
    """The command line that writes ``dataset``'s MCAP for Foxglove beside its folder
    (``vskin export DIR/NAME -o DIR/NAME-view.mcap``; an output inside the dataset is
    refused), as the reports print it."""
    folder = Path(dataset)
    view = folder.with_name(folder.name + EXPORT_SUFFIX)
    return f"vskin export {shlex.quote(str(folder))} -o {shlex.quote(str(view))}"


def _meta_source(meta: Mapping[str, Any]) -> tuple[str, str]:
    source = meta.get("source")
    if isinstance(source, Mapping):
        return str(source.get("path", "?")), str(source.get("sha256") or "")
    return (str(source) if source else "?"), str(meta.get("sha256") or "")


def stage_key_rows(inputs: ReportInputs) -> list[list[str]]:
    """``[variant, stage, key]`` rows: each variant's stage keys from its parameter JSON,
    or, when no variant records them, the manifests found in ``DATASET/cache``."""
    rows = []
    for variant in inputs.variants:
        stages = (variant.params or {}).get("stages")
        if isinstance(stages, Mapping):
            rows += [[variant.name, str(stage), str(key)] for stage, key in stages.items()]
    if not rows:
        rows = [["(cache)", f"{stage} ({manifest})", key]
                for manifest, stage, key in inputs.cache_keys]
    return rows


def summary_pages(inputs: ReportInputs, robot: RobotModel) -> list[Figure]:
    """Page 1 (and continuations): log, robot, events, metrics, cache keys, parameters."""
    meta, signals = inputs.meta, inputs.signals
    t = signals["t"].to_numpy(dtype=float)
    duration = float(t[-1] - t[0]) if len(t) else 0.0
    rate = (len(t) - 1) / duration if duration > 0 else float("nan")
    flow = PageFlow(f"virtualskin report: {dataset_title(inputs.dataset)}", _new_figure)
    source, sha = _meta_source(meta)
    robot_meta = meta.get("robot") if isinstance(meta.get("robot"), Mapping) else {}
    robot_sha = str((robot_meta or {}).get("sha256") or "")
    gaps = meta.get("gaps") if isinstance(meta.get("gaps"), list) else []
    flow.heading("Log")
    lines = [
        f"dataset: {inputs.dataset.resolve()}",
        f"source log: {_shorten_path(source, 110)}",
        *([f"source sha256: {sha}"] if sha else []),
        f"robot: {robot.name}, {robot.mass:.1f} kg, {len(robot.joint_names)} joints, "
        f"{len(robot.geometry)} searched links"
        + (f" (config sha256 {robot_sha[:16]}...)" if robot_sha else ""),
        f"duration: {duration:.2f} s, {len(t)} samples ({rate:.0f} Hz reference clock); "
        f"{len(gaps or [])} gap(s) in the streams",
        "truth: " + ("yes (simulated log)" if inputs.truth else "no"),
        "variants: " + (", ".join(v.name for v in inputs.variants) or "none"),
        *([_shorten(f"view in Foxglove: {export_command(inputs.dataset.resolve())}", 118)]
          if inputs.variants else []),
    ]
    if "virtualskin_version" in meta:
        lines.append(f"converted by virtualskin {meta['virtualskin_version']}")
    for variant in inputs.variants:
        warnings = list((variant.params or {}).get("warnings") or [])
        for warning in warnings[:MAX_WARNINGS]:
            lines.append(_shorten(f"warning ({variant.name}): {warning}", 118))
        if len(warnings) > MAX_WARNINGS:
            lines.append(f"... and {len(warnings) - MAX_WARNINGS} more warnings ({variant.name}) "
                         f"in estimates-{variant.name}.json")
    flow.lines(lines)
    if not inputs.variants:
        flow.heading("Signals only: no estimates")
        flow.lines(signals_only_lines(inputs, robot))
        streams = stream_rows(meta)
        if streams:
            flow.heading("Streams (meta.json)")
            flow.table(["stream", "topic", "type", "rate [Hz]", "kept / received", "gaps",
                        "stamp"], streams, [0.12, 0.2, 0.25, 0.09, 0.13, 0.06, 0.15])
        return flow.pages
    for variant in inputs.variants:
        flow.heading(f"Contact events: {variant.name} ({len(variant.events)})")
        multi = several_contacts(variant.events)
        if multi:
            flow.lines(["several contacts at once: slot c<k> keeps its contact while it "
                        "lasts (c0 the strongest); with: the links of the events overlapping "
                        "it"])
        header, widths = event_table_layout(inputs.truth, multi)
        flow.lines(payload_event_lines(variant.events))
        flow.table(header, event_rows(inputs, variant), widths)
    if inputs.segments:
        flow.heading(f"Payload segments: {_shorten_path(inputs.segments_source, 80)} "
                     f"({len(inputs.segments)})")
        flow.table(["#", "start [s]", "end [s]", "link", "mass [kg]", "explained",
                    "condition number"], segment_rows(inputs.segments),
                   [0.04, 0.1, 0.1, 0.34, 0.12, 0.12, 0.18])
    with_metrics = [v for v in inputs.variants if v.metrics]
    if with_metrics:
        flow.heading("Metrics (vskin evaluate)")
        flow.table(*_key_value_table([(v.name, {k: m for k, m in (v.metrics or {}).items()
                                                if k not in EPISODE_KEYS})
                                      for v in with_metrics], "metric"))
        episode_tables(flow, with_metrics)
        contacts_tables(flow, with_metrics)
    keys = stage_key_rows(inputs)
    if keys:
        flow.heading("Stage cache keys")
        flow.table(["variant", "stage", "key"], keys, [0.2, 0.25, 0.55])
    with_params = [(v.name, (v.params or {}).get("params", v.params or {}))
                   for v in inputs.variants]
    flow.heading("Variants and their parameters (estimates-<variant>.json)")
    flow.table(*_key_value_table(with_params, "parameter"))
    return flow.pages


EPISODE_KEYS = ("episodes", "reliability", "contacts")
"""Keys of ``metrics-<label>.json`` shown as their own tables, not in the metrics table."""


def _share(value: Any) -> str:
    return "-" if value is None else f"{100 * float(value):.0f} %"


def episode_tables(flow: PageFlow, variants: Sequence[VariantResult]) -> None:
    """The episode accuracy of each variant (strict, set, share of "A or B"), its episodes
    one per row, and its reliability table where events carry a link probability."""
    scored = [v for v in variants if isinstance((v.metrics or {}).get("episodes"), Mapping)]
    if not scored:
        return
    flow.heading("Episodes: majority link on the plateau")
    flow.lines(["strict: \"A or B\" counts wrong; set: right when the true link is A or B; "
                "\"A or B\": the share of episodes reported so"])
    rows = []
    for v in scored:
        episodes, metrics = (v.metrics or {})["episodes"], v.metrics or {}
        rows.append([v.name, fmt(episodes.get("count")), _share(episodes.get("strict")),
                     _share(episodes.get("set")), _share(episodes.get("ambiguous_share")),
                     fmt(metrics.get("false_events"))])
    flow.table(["variant", "episodes", "right (strict)", "right (set)", "\"A or B\"",
                "false events"], rows, [0.2, 0.14, 0.17, 0.17, 0.16, 0.16])
    for v in scored:
        per_episode = (v.metrics or {})["episodes"].get("per_episode") or []
        if per_episode:
            flow.heading(f"Episodes: {v.name}")
            flow.table(["true link", "start [s]", "end [s]", "reported", "p(link)", "strict",
                        "set"],
                       [[str(e["truth_link"]), f"{e['start']:.2f}", f"{e['end']:.2f}",
                         _shorten(" or ".join(str(e["link_set"]).split(";")) if e["ambiguous"]
                                  else (str(e["link"]) or "-"), 3 * LINK_CELL // 2),
                         probability_text(e["probability"]),
                         fmt(bool(e["right_strict"])), fmt(bool(e["right_set"]))]
                        for e in per_episode],
                       [0.19, 0.07, 0.07, 0.43, 0.06, 0.09, 0.09])
    for v in scored:
        bins = (v.metrics or {}).get("reliability") or []
        if F.rated_bins(bins):
            flow.heading(f"Reliability: {v.name} (events by stated link probability)")
            flow.table(["link probability", "events", "right", "fraction right",
                        "mean probability"],
                       [[f"[{b['low']:.1f}, {b['high']:.1f}" + ("]" if b["high"] >= 1 else ")"),
                         fmt(b["events"]), fmt(b["right"]), fmt(b["fraction"], 3),
                         fmt(b["mean_probability"], 3)] for b in bins],
                       [0.24, 0.19, 0.19, 0.19, 0.19])


def contacts_block(metrics: Mapping[str, Any] | None) -> Mapping[str, Any] | None:
    """The ``contacts`` block of a variant's metrics when its truth or its estimate has
    several contact slots (None otherwise: a single-contact log shows no such table)."""
    block = (metrics or {}).get("contacts")
    if not isinstance(block, Mapping):
        return None
    slots = max(int(block.get("truth_slots") or 0), int(block.get("slots") or 0))
    return block if slots >= 2 else None


def _median_text(value: Any, unit: str, scale: float = 1.0) -> str:
    return "-" if value is None else f"{scale * float(value):.1f} {unit}"


def contacts_tables(flow: PageFlow, variants: Sequence[VariantResult]) -> None:
    """Several contacts per variant (``vskin evaluate``'s ``contacts`` block): the share of
    plateau samples with the right number of contacts, phantom second contacts, the
    episodes of several contacts with both links right, the errors per matched contact;
    then one row per episode of several contacts."""
    scored = [(v, block) for v in variants if (block := contacts_block(v.metrics)) is not None]
    if not scored:
        return
    flow.heading("Several contacts (matched to the truth by link, then point distance)")
    flow.lines(["count right: plateau samples with the true number of contacts; phantom: "
                "single-contact plateau samples with two or more; errors per matched contact "
                "over samples of several contacts"])
    rows = []
    for v, block in scored:
        episodes = block.get("multi_episodes") or {}
        rows.append([v.name, f"{fmt(block.get('truth_slots'))} / {fmt(block.get('slots'))}",
                     _share(block.get("count_right")), _share(block.get("phantom")),
                     fmt(episodes.get("count")), _share(episodes.get("both_right")),
                     _median_text(block.get("force_rel_err_median"), "%", 100.0),
                     _median_text(block.get("point_err_median_m"), "cm", 100.0)])
    flow.table(["variant", "slots (true / est.)", "count right", "phantom", "episodes",
                "both right", "force error", "point error"], rows,
               [0.16, 0.14, 0.11, 0.1, 0.1, 0.11, 0.14, 0.14])
    for v, block in scored:
        per_episode = (block.get("multi_episodes") or {}).get("per_episode") or []
        if per_episode:
            flow.heading(f"Episodes of several contacts: {v.name}")
            flow.table(["true links", "start [s]", "end [s]", "estimated links", "right"],
                       [[_shorten(" + ".join(map(str, e.get("truth_links") or [])), 50),
                         f"{float(e['start']):.2f}", f"{float(e['end']):.2f}",
                         _shorten(" + ".join(map(str, e.get("links") or [])) or "-", 50),
                         fmt(bool(e.get("right")))] for e in per_episode],
                       [0.34, 0.08, 0.08, 0.38, 0.12])


def reliability_tables(inputs: ReportInputs) -> dict[str, list[Mapping[str, Any]]]:
    """Each variant's ``reliability`` bins, for the variants whose events carry a link
    probability (empty when none does)."""
    return {v.name: list((v.metrics or {}).get("reliability") or [])
            for v in inputs.variants
            if F.rated_bins((v.metrics or {}).get("reliability") or [])}


def reliability_page(inputs: ReportInputs) -> Figure:
    """Reliability diagram: stated link probability against the fraction of events right."""
    fig = _new_figure(A4_PORTRAIT)
    grid = fig.add_gridspec(2, 1, height_ratios=[3, 1], hspace=0.3)
    ax, counts = fig.add_subplot(grid[0]), fig.add_subplot(grid[1])
    F.plot_reliability(ax, counts, reliability_tables(inputs))
    _page_title(fig, "Reliability of the link probability",
                "Events binned by the probability they state for their link (bins of 0.1); "
                "each point: the bin's mean probability against the fraction of its events "
                "whose link is the true link of most of their samples (right/events beside "
                "it). Dashed: calibrated. Bottom: events per bin. False contacts (no truth "
                "link) are left out.")
    fig.subplots_adjust(left=0.12, right=0.95, top=0.9, bottom=0.06)
    return fig


def signals_only_lines(inputs: ReportInputs, robot: RobotModel) -> list[str]:
    """The summary's text of a report without estimates: why, and which streams follow."""
    columns = set(inputs.signals.columns)
    n_ft = len({c.split(".")[1] for c in columns if c.startswith("ft.")})
    lines = [f"{inputs.dataset.name} has no estimates-<variant>.parquet: the pages below show "
             "the recorded streams."]
    lines += [f"`vskin estimate {inputs.dataset}` computes them."]
    if not robot.config.ft_sensors:
        lines += [f"robot {robot.name} has no force/torque sensors: its stance feet's wrenches "
                  "are fitted with each contact (docs/without-ft.md), and `vskin robot show "
                  f"{robot.name} --observability` says which links it can tell apart."]
    lines += [f"streams: {len(robot.joint_names)} joints (q, dq, tau), IMU"
              + (f", {n_ft} F/T sensor(s)" if n_ft else ", no F/T")
              + (", odometry" if "base.px" in columns else ", no odometry")
              + (", truth" if inputs.truth else "")]
    return lines


def stream_rows(meta: Mapping[str, Any]) -> list[list[str]]:
    """One text row per stream that ``meta.json`` records: name, topic, message type, rate,
    samples kept of those received, gaps and what stamped them."""
    streams = meta.get("streams")
    if not isinstance(streams, Mapping):
        return []
    rows = []
    for name, stream in streams.items():
        if not isinstance(stream, Mapping):
            continue
        rows.append([str(name), _shorten(str(stream.get("topic", "?")), 30),
                     _shorten(str(stream.get("msgtype", "?")), 36), fmt(stream.get("rate_hz")),
                     f"{fmt(stream.get('kept'))} / {fmt(stream.get('received'))}",
                     fmt(stream.get("gap_count")), str(stream.get("stamp_source", "-"))])
    return rows


def _key_value_table(tables: Sequence[tuple[str, Mapping[str, Any]]], what: str
                     ) -> tuple[list[str], list[list[str]], list[float]]:
    """Header, rows and widths of a table with one row per flattened key, a column per table."""
    keys: list[str] = []
    values = []
    for _, table in tables:
        flat = dict(flatten(table))
        values.append(flat)
        keys += [k for k in flat if k not in keys]
    n = max(len(tables), 1)
    rows = [[_shorten(key, 60), *(_shorten(fmt(v.get(key)), int(70 / n)) for v in values)]
            for key in keys]
    return [what, *(name for name, _ in tables)], rows, [0.42, *([0.58 / n] * n)]


def _page_title(fig: Figure, text: str, subtitle: str = "") -> None:
    import textwrap

    width_in = fig.get_size_inches()[0]
    fig.text(0.6 / width_in, 1 - 0.3 / fig.get_size_inches()[1], text, fontsize=12,
             weight="bold", va="top")
    if subtitle:
        wrapped = textwrap.fill(subtitle, width=int(width_in * 15))
        fig.text(0.6 / width_in, 1 - 0.62 / fig.get_size_inches()[1], wrapped, fontsize=8,
                 va="top", color="0.25")


def force_page(inputs: ReportInputs) -> Figure:
    """Force magnitude and components over time, every variant against the truth."""
    fig = _new_figure(A4_PORTRAIT)
    axes = fig.subplots(4, 1, sharex=True, gridspec_kw={"height_ratios": [1.4, 1, 1, 1]})
    several = len(inputs.variants) > 1
    payloads = [span for v in inputs.variants
                for span in F.payload_event_spans(v.events, v.name if several else "")]
    F.plot_force(list(axes), inputs.estimates, inputs.signals, payloads=payloads,
                 segments=segment_spans(inputs.segments))
    _page_title(fig, "External force over time (world frame)",
                "Ungated estimates; " + ("dashed: truth; grey bands: a true force acts. "
                                         if inputs.truth else "no truth in this dataset. ")
                + ("Olive bands: payload events (a load carried, not a contact). "
                   if payloads else "")
                + ("Dashed frames: the identified payload segments (link, mass). "
                   if inputs.segments else "")
                + f"Y axes cover {F.ROBUST_PERCENTILE:g} % of the samples (start-up "
                  "transients may leave the plot).")
    fig.subplots_adjust(left=0.1, right=0.96, top=0.91, bottom=0.06, hspace=0.12)
    return fig


def link_page(inputs: ReportInputs, robot: RobotModel) -> Figure:
    """Reported link over time per variant (truth overlaid) and margin to the runner-up."""
    fig = _new_figure(A4_PORTRAIT)
    n = len(inputs.variants)
    truth_links = [inputs.signals["truth.link"]] if inputs.truth and \
        "truth.link" in inputs.signals.columns else []
    order = F.used_links(robot, [v.estimates["link"] for v in inputs.variants] + truth_links)
    heights = [max(2.4, 0.22 * (len(order) + 1))] * n + [2.4]  # [in]-like ratios
    axes = fig.subplots(n + 1, 1, sharex=True, gridspec_kw={"height_ratios": heights})
    for k, (ax, variant) in enumerate(zip(axes[:-1], inputs.variants, strict=True)):
        F.plot_link_timeline(ax, variant.estimates, inputs.signals, order,
                             colour=F.variant_colour(variant.name, k), label=variant.name)
        ax.set_title(f"reported link: {variant.name}", fontsize=9, loc="left")
    F.plot_margin(axes[-1], inputs.estimates)
    _page_title(fig, "Reported link over time",
                "Dots: the link each variant reports after tracking"
                + ("; grey band: the true link" if inputs.truth else "")
                + ". Bottom: margin to the runner-up link (runner-up cost - best cost; cost = "
                  "e1/|F| + gap, in m) while a contact is reported.")
    fig.subplots_adjust(left=0.27, right=0.97, top=0.895, bottom=0.06, hspace=0.3)
    return fig


def error_page(inputs: ReportInputs) -> Figure:
    """Point and force error over time (truth only)."""
    fig = _new_figure(A4_PORTRAIT)
    axes = fig.subplots(2, 1, sharex=True)
    F.plot_point_error(axes[0], inputs.estimates, inputs.signals)
    F.plot_force_error(axes[1], inputs.estimates, inputs.signals)
    axes[0].set_xlabel("")
    _page_title(fig, "Errors against the truth",
                "Point error: distance between estimated and true point, where both report a "
                "contact. Grey bands: a true force acts.")
    fig.subplots_adjust(left=0.1, right=0.96, top=0.91, bottom=0.06, hspace=0.12)
    return fig


PAYLOAD_ROWS: tuple[tuple[str, int | None, str, str], ...] = (
    ("mass", None, "mass", "kg"),
    *(("com", i, f"com {a}", "m") for i, a in enumerate("xyz")),
    *(("inertia", i, name, "kg m^2")
      for i, name in enumerate(("ixx", "iyy", "izz", "ixy", "ixz", "iyz"))),
)
"""Rows of the identification table: (payload.toml key, index, label, unit); inertia about
the CoM in the link frame (docs/identify.md)."""


def _pick(table: Mapping[str, Any], key: str, index: int | None) -> float | None:
    value = table.get(key)
    if index is not None:
        value = value[index] if isinstance(value, list) and len(value) > index else None
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


def identification_page(inputs: ReportInputs) -> Figure:
    """The identified payload (``payload.toml``) against the truth, residual before/after."""
    payload = inputs.payload or {}
    truth: Mapping[str, Any] = payload.get("truth") or {}
    if not truth:
        meta_truth = inputs.meta.get("truth")
        candidate = meta_truth.get("payload") if isinstance(meta_truth, Mapping) else None
        truth = candidate if isinstance(candidate, Mapping) else {}
    std: Mapping[str, Any] = payload.get("uncertainty") or {}
    fig = _new_figure(A4_PORTRAIT)
    _page_title(fig, "Payload identification (payload.toml)",
                "Identified against the truth (from the simulation, where known). Inertia "
                "about the payload's CoM, link frame. Bottom: held-out residual RMS before and "
                "after subtracting the identified payload's generalized force.")
    selection = payload.get("selection") or {}
    info = [f"link: {payload.get('link', '?')}"
            + (f"  (best of the links, runner-up {selection.get('runner_up')}, confidence "
               f"{fmt(selection.get('confidence'), 3)})" if selection else "")
            + (f";  true link: {truth.get('link')}" if truth.get("link") else ""),
            f"method: {payload.get('method', '?')};  window: {fmt(payload.get('window'))} s;  "
            f"condition number {fmt(payload.get('condition_number'), 3)};  "
            f"{fmt(payload.get('n_samples_fit'))} samples fitted, "
            f"{fmt(payload.get('n_samples_heldout'))} held out"]
    for k, line in enumerate(info):
        fig.text(0.07, 0.91 - 0.018 * k, line, fontsize=8, va="top")
    rows = []
    for key, index, label, unit in PAYLOAD_ROWS:
        value, true = _pick(payload, key, index), _pick(truth, key, index)
        rows.append([label, unit, fmt(value), fmt(_pick(std, key, index), 2), fmt(true),
                     fmt(value - true, 3) if value is not None and true is not None else "-"])
    from matplotlib.transforms import Bbox

    ax = fig.add_axes((0.07, 0.52, 0.86, 0.33))
    ax.axis("off")
    table = ax.table(cellText=rows, colLabels=["parameter", "unit", "identified", "± std",
                                               "truth", "error"],
                     colWidths=[0.2, 0.12, 0.17, 0.17, 0.17, 0.17], cellLoc="left",
                     loc="upper left", bbox=Bbox.from_bounds(0, 0, 1, 1))
    table.auto_set_font_size(False)
    table.set_fontsize(8.5)
    groups = payload.get("heldout_groups") or {}
    names = [k[: -len("_before")] for k in groups if k.endswith("_before")]
    pairs = [("all rows", payload.get("heldout_rms_before"), payload.get("heldout_rms_after"))]
    pairs += [(n, groups.get(f"{n}_before"), groups.get(f"{n}_after")) for n in names]
    bars: list[tuple[str, float, float]] = [
        (n, float(b), float(a)) for n, b, a in pairs
        if isinstance(b, int | float) and isinstance(a, int | float)]
    ax = fig.add_axes((0.1, 0.08, 0.85, 0.34))
    if bars:
        x = np.arange(len(bars))
        ax.bar(x - 0.2, [b for _, b, _ in bars], 0.4, color="0.6", label="before")
        ax.bar(x + 0.2, [a for _, _, a in bars], 0.4, color="tab:blue", label="after")
        ax.set_xticks(x, [n for n, _, _ in bars], fontsize=8)
        ax.set_ylabel("held-out residual RMS [N or N m]")
        reduction = payload.get("heldout_reduction")
        ax.set_title("Residual before and after identification"
                     + (f" ({100 * float(reduction):.1f} % reduction)"
                        if isinstance(reduction, int | float) else ""), fontsize=9, loc="left")
        ax.legend(fontsize=8)
        ax.grid(True, axis="y", linewidth=0.3)
    else:
        ax.axis("off")
        ax.text(0, 0.5, "payload.toml has no held-out residuals", fontsize=8)
    return fig


def event_views(inputs: ReportInputs, event: Any) -> list[F.ContactView]:
    """One ``ContactView`` per variant for an event of the first variant."""
    first = inputs.variants[0]
    views = [F.ContactView(first.name, str(event.link),
                           np.array([event.lx, event.ly, event.lz], dtype=float),
                           np.array([event.fx, event.fy, event.fz], dtype=float),
                           float(event.start), float(event.end), int(event.slot))]
    for variant in inputs.variants[1:]:
        views.append(F.summarize_window(variant.name, variant.estimates, float(event.start),
                                        float(event.end)))
    return views


def event_contacts(inputs: ReportInputs, event: Any, robot: RobotModel | None = None
                   ) -> list[list[F.ContactView]]:
    """Per variant, every estimated contact during an event of the first variant: the
    first variant's event itself (``event_views``) and, when other contacts overlap it, each
    other slot's contact over the event (``figures.estimated_contacts``); every other
    variant's contacts over the event. A single contact gives ``event_views``' one view."""
    t0, t1 = float(event.start), float(event.end)
    own = event_views(inputs, event)
    out = []
    for k, variant in enumerate(inputs.variants):
        found = F.estimated_contacts(variant.name, variant.estimates, t0, t1, robot,
                                     inputs.signals)
        if k == 0:
            others = [v for v in found if v.link and v.slot != own[0].slot] if len(found) > 1 \
                else []
            out.append([own[0], *others])
        else:
            out.append(found if len(found) > 1 else [own[k]])
    return out


def event_page(inputs: ReportInputs, robot: RobotModel, index: int, event: Any) -> Figure:
    """One contact event: the robot at the event's mid-time, whole and close-up, per variant.

    One variant: A4 portrait, the whole robot on top, close-up and numbers below. Several:
    A4 landscape, one column per variant (whole, close-up, numbers). Every estimated
    contact during the event (``event_contacts``) and every true one
    (``figures.truth_contacts``) is drawn, each slot in its colour, with a legend per slot.
    """
    columns = event_contacts(inputs, event, robot)
    n = len(columns)
    t0, t1 = float(event.start), float(event.end)
    row = F.row_at(inputs.signals, 0.5 * (t0 + t1))
    truths = F.truth_contacts(inputs.signals, t0, t1) if inputs.truth else []
    forces = [v.force_world for views in columns for v in views] + [c.force for c in truths]
    scale, close_scale = F.arrow_scale(forces), F.arrow_scale(forces, 0.6 * CLOSE_UP_M)
    fig = _new_figure(A4_PORTRAIT if n == 1 else A4_LANDSCAPE)
    if n == 1:
        grid = fig.add_gridspec(2, 2, height_ratios=[1.45, 1.0], width_ratios=[1.25, 1.0],
                                hspace=0.04, wspace=0.0, left=0.0, right=0.98, top=0.88,
                                bottom=0.02)
        cells = [(grid[0, :], grid[1, 0], grid[1, 1])]
    else:
        grid = fig.add_gridspec(3, n, height_ratios=[1.5, 1.0, 0.36], hspace=0.03, wspace=0.0,
                                left=0.0, right=1.0, top=0.86, bottom=0.01)
        cells = [(grid[0, k], grid[1, k], grid[2, k]) for k in range(n)]
    azim: float | None = None  # chosen by the first column, shared by all for comparison
    for views, (whole_cell, close_cell, text_cell) in zip(columns, cells, strict=True):
        named = " + ".join(v.link for v in views if v.link) or "no contact reported"
        whole = fig.add_subplot(whole_cell, projection="3d")
        azim = F.snapshot_contacts(whole, robot, row, views, truths, scale=scale, azim=azim,
                                   title=f"{views[0].variant}: {named}").azim
        close = fig.add_subplot(close_cell, projection="3d")
        F.snapshot_contacts(close, robot, row, views, truths, scale=close_scale,
                            zoom=CLOSE_UP_M, mesh_points=700, azim=azim)
        close.text2D(0.03, 0.97, "close-up", transform=close.transAxes, fontsize=8, va="top")
        text = fig.add_subplot(text_cell)
        text.axis("off")
        text.text(0.04 if n == 1 else 0.08, 0.5 if n == 1 else 0.95,
                  _contacts_text(views, truths), fontsize=8 if n == 1 else 7.5,
                  va="center" if n == 1 else "top", family="monospace",
                  transform=text.transAxes)
    handles = _legend_handles(columns, truths)
    if len(handles) <= 3:  # one contact: beside the title, as ever
        fig.legend(handles=handles, loc="upper right", fontsize=7.5, frameon=False,
                   bbox_to_anchor=(0.99, 0.99 if n > 1 else 0.885))
    else:  # one entry per slot: in the free corner below the drawings
        fig.legend(handles=handles, loc="lower right", fontsize=7.5, frameon=False,
                   bbox_to_anchor=(0.99, 0.01))
    named = event_link_text(event) if event.link else "(no link)"
    probability = (f" (p = {float(event.link_probability):.2f})"
                   if np.isfinite(float(event.link_probability)) else "")
    partners = _shorten(", ".join(p for p in str(event.partners).split(";") if p),
                        PARTNERS_TITLE)
    slot = (f", slot c{int(event.slot)}" + (f" with {partners}" if partners else "")
            if int(event.slot) > 0 or partners else "")
    _page_title(fig, f"Contact event {index + 1}: {named}{probability}{slot}, "
                f"{t0:.2f}-{t1:.2f} s",
                f"Robot at t = {0.5 * (t0 + t1):.2f} s (joints q.* and base pose base.* of the "
                f"dataset). Arrows start at the contact point (tail on the surface) and point "
                f"along the force on the robot: a pull points out of the link, a push into it. "
                f"Arrow scale {scale * 100:.2f} cm/N (close-up {close_scale * 100:.2f} cm/N).")
    return fig


def _legend_patch(colour: str, label: str) -> Any:
    from matplotlib.lines import Line2D

    return Line2D([0], [0], color=colour, linewidth=3, label=label)


def _legend_handles(columns: Sequence[Sequence[F.ContactView]],
                    truths: Sequence[F.TrueContact]) -> list[Any]:
    """The event page's legend: the estimated and the true force (one entry per slot when
    several contacts are drawn) and the reported link."""
    slots = sorted({v.slot for views in columns for v in views if v.link})
    several = (len(slots) > 1 or len(truths) > 1 or any(k > 0 for k in slots)
               or any(c.slot > 0 for c in truths))
    if not several:
        handles = [_legend_patch(F.ESTIMATE_ARROW, "estimated force"),
                   _legend_patch(F.REPORTED_LINK, "reported link")]
        if truths:
            handles.append(_legend_patch(F.TRUTH_ARROW, "true force (true link, if other)"))
        return handles
    handles = [_legend_patch(F.slot_colour(F.ESTIMATE_SLOT_ARROWS, k), f"estimated force c{k}")
               for k in slots]
    handles.append(_legend_patch(F.REPORTED_LINK, "reported links"))
    handles += [_legend_patch(F.slot_colour(F.TRUTH_SLOT_ARROWS, c.slot),
                              f"true force {c.slot} ({c.link})") for c in truths]
    if truths:
        handles.append(_legend_patch(F.TRUE_LINK, "true link, if not reported"))
    return handles


def _view_text(view: F.ContactView, truth: tuple[str, Any, Any] | None) -> str:
    force = view.force_world
    point = ", ".join(f"{v:+.3f}" if np.isfinite(v) else "-" for v in view.point_link)
    lines = [f"|F| {np.linalg.norm(force):.1f} N, F (" + ", ".join(f"{v:+.1f}" for v in force)
             + ") N world",
             f"point ({point}) m, link frame"]
    if truth is not None:
        link, _, true_force = truth
        lines += [f"truth: {link} ({'correct' if link == view.link else 'WRONG link'}),",
                  f"  |F| {np.linalg.norm(true_force):.1f} N, "
                  f"|F est - F true| {np.linalg.norm(force - true_force):.1f} N"]
    return "\n".join(lines)


def _contacts_text(views: Sequence[F.ContactView], truths: Sequence[F.TrueContact]) -> str:
    """The numbers under an event's drawing: as ``_view_text`` for one contact; with
    several, per estimated contact its slot, link, force and point, per true contact its
    link, |F| and the error of the estimate on that link."""
    reported = [v for v in views if v.link]
    if len(reported) <= 1 and len(truths) <= 1:
        view = reported[0] if reported else views[0]
        truth = truths[0] if truths else None
        return _view_text(view, None if truth is None else (truth.link, truth.point,
                                                             truth.force))
    def newton(value: float) -> str:
        return f"{value:.1f} N" if np.isfinite(value) else "- N"

    lines = []
    for view in reported:
        point = ", ".join(f"{v:+.3f}" if np.isfinite(v) else "-" for v in view.point_link)
        lines += [f"c{view.slot} {view.link}: |F| {newton(float(np.linalg.norm(view.force_world)))}",
                  f"  point ({point}) m, link frame"]
    by_link = {v.link: v for v in reported}
    for true in truths:
        match = by_link.get(true.link)
        error = (", |F est - F true| "
                 + newton(float(np.linalg.norm(match.force_world - true.force)))
                 if match is not None else ", NOT reported")
        lines.append(f"truth {true.slot} {true.link}: |F| {np.linalg.norm(true.force):.1f} N"
                     + error)
    return "\n".join(lines)


# =========================================================================== writing
@dataclass(frozen=True)
class ReportResult:
    """What ``write_report`` wrote: the PDF, its page names in order, the PNGs, timings [s]."""

    pdf: Path
    pages: tuple[str, ...]
    pngs: tuple[Path, ...] = ()
    seconds: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)


def _chain_page(inputs: ReportInputs, robot: RobotModel, prefix: str, title: str,
                unit: str) -> Figure | None:
    """One panel per kinematic chain of the joint columns ``<prefix><joint>``."""
    signals = inputs.signals
    groups = [(label, [n for n in names if f"{prefix}{n}" in signals.columns])
              for label, names in F.joint_groups(robot)]
    groups = [(label, names) for label, names in groups if names]
    if not groups:
        return None
    fig = _new_figure(A4_PORTRAIT)
    axes = fig.subplots(len(groups), 1, sharex=True, squeeze=False)[:, 0]
    t = signals["t"].to_numpy(dtype=float)
    for ax, (label, names) in zip(axes, groups, strict=True):
        values = signals[[f"{prefix}{n}" for n in names]].to_numpy(dtype=float)
        F.plot_signals(ax, t, values, [F.short_joint_name(n) for n in names], unit, label)
    axes[-1].set_xlabel("time [s]")
    _page_title(fig, title, f"Columns {prefix}<joint> of signals.parquet, one panel per "
                "kinematic chain. Y axes cover "
                f"{F.ROBUST_PERCENTILE:g} % of the samples.")
    fig.subplots_adjust(left=0.1, right=0.78, top=0.91, bottom=0.05, hspace=0.3)
    return fig


def _vector_page(inputs: ReportInputs, title: str, subtitle: str,
                 panels: Sequence[tuple[str, Sequence[str], Sequence[str], str, float]]
                 ) -> Figure | None:
    """Panels ``(title, columns, labels, unit, scale)`` of the columns present."""
    signals = inputs.signals
    panels = [p for p in panels if set(p[1]) <= set(signals.columns)]
    if not panels:
        return None
    fig = _new_figure(A4_PORTRAIT)
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    t = signals["t"].to_numpy(dtype=float)
    for ax, (name, columns, labels, unit, scale) in zip(axes, panels, strict=True):
        values = signals[list(columns)].to_numpy(dtype=float) * scale
        if name == "orientation":
            values = np.degrees(F.euler_zyx(signals[list(columns)].to_numpy(dtype=float)))
        F.plot_signals(ax, t, values, labels, unit, name)
    axes[-1].set_xlabel("time [s]")
    _page_title(fig, title, subtitle)
    fig.subplots_adjust(left=0.1, right=0.84, top=0.91, bottom=0.05, hspace=0.3)
    return fig


def imu_page(inputs: ReportInputs, robot: RobotModel) -> Figure | None:
    """The IMU: proper acceleration, angular velocity (sensor frame), orientation."""
    return _vector_page(inputs, "IMU", f"The IMU at {robot.config.imu_frame}: proper "
                        "acceleration and angular velocity in the sensor frame; orientation as "
                        "roll, pitch, yaw (ZYX) of imu.qw qx qy qz.", [
                            ("proper acceleration", ("imu.ax", "imu.ay", "imu.az"),
                             ("ax", "ay", "az"), "[m/s^2]", 1.0),
                            ("angular velocity", ("imu.wx", "imu.wy", "imu.wz"),
                             ("wx", "wy", "wz"), "[rad/s]", 1.0),
                            ("orientation", ("imu.qw", "imu.qx", "imu.qy", "imu.qz"),
                             ("roll", "pitch", "yaw"), "[deg]", 1.0)])


def ft_page(inputs: ReportInputs, robot: RobotModel) -> Figure | None:
    """Each F/T sensor's force and torque (sensor frame)."""
    panels = []
    for sensor in robot.config.ft_sensors:
        base = f"ft.{sensor.name}."
        panels += [(f"{sensor.name}: force", [base + c for c in ("fx", "fy", "fz")],
                    ("fx", "fy", "fz"), "[N]", 1.0),
                   (f"{sensor.name}: torque", [base + c for c in ("tx", "ty", "tz")],
                    ("tx", "ty", "tz"), "[N m]", 1.0)]
    return _vector_page(inputs, "Force/torque sensors", "Wrench below-on-above in each "
                        "sensor's frame (columns ft.<sensor>.*).", panels)


def odometry_page(inputs: ReportInputs, robot: RobotModel) -> Figure | None:
    """The log's own base-state estimate (``base.*``)."""
    return _vector_page(inputs, "Odometry", "The robot's own base-state estimate: position in "
                        "the world, velocities in the base frame (columns base.*).", [
                            ("base position", ("base.px", "base.py", "base.pz"),
                             ("px", "py", "pz"), "[m]", 1.0),
                            ("base linear velocity", ("base.vx", "base.vy", "base.vz"),
                             ("vx", "vy", "vz"), "[m/s]", 1.0),
                            ("base angular velocity", ("base.wx", "base.wy", "base.wz"),
                             ("wx", "wy", "wz"), "[rad/s]", 1.0)])


SIGNAL_PAGES: dict[str, Callable[[ReportInputs, RobotModel], Figure | None]] = {
    "joints": lambda i, r: _chain_page(i, r, "q.", "Joint positions", "[rad]"),
    "joint-rates": lambda i, r: _chain_page(i, r, "dq.", "Joint velocities", "[rad/s]"),
    "torques": lambda i, r: _chain_page(i, r, "tau.", "Joint torques", "[N m]"),
    "imu": imu_page,
    "ft": ft_page,
    "odometry": odometry_page,
}
"""The pages of a report without estimates, after the summary, in order; a page whose
columns the dataset lacks is left out."""


def report_pages(inputs: ReportInputs, robot: RobotModel) -> Iterator[tuple[str, Figure]]:
    """``(name, figure)`` per page in order; figures are built one at a time (lazily)."""
    for k, page in enumerate(summary_pages(inputs, robot)):
        yield ("summary" if k == 0 else f"summary-{k + 1}"), page
    if not inputs.variants:
        for name, build in SIGNAL_PAGES.items():
            figure = build(inputs, robot)
            if figure is not None:
                yield name, figure
        return
    yield "force", force_page(inputs)
    yield "links", link_page(inputs, robot)
    if inputs.truth:
        yield "errors", error_page(inputs)
    if reliability_tables(inputs):
        yield "reliability", reliability_page(inputs)
    if inputs.payload is not None:
        yield "identification", identification_page(inputs)
    body = observability_page(robot, events_stance([v.events for v in inputs.variants]))
    if body is not None:  # a foot without F/T: the observable region (docs/without-ft.md)
        yield "observability", body
    for k, event in enumerate(inputs.variants[0].events.itertuples(index=False)):
        yield f"event-{k + 1:02d}", event_page(inputs, robot, k, event)


def save_figure(fig: Figure, path: Path, dpi: int = 150) -> None:
    """Write one figure (format from the suffix) atomically: temp file, then rename."""
    import matplotlib

    def write(target: Path) -> None:
        with matplotlib.rc_context(RC_PARAMS):
            fig.savefig(target, dpi=dpi)

    atomic_write(path, write)


PDF_CREATOR = "virtualskin"
"""The ``/Creator`` of every PDF virtualskin writes: its mark (docs/dataset.md, "Outputs")."""

_PDF_TAIL = 1 << 16
"""Bytes at the end of a PDF searched for its info dictionary (matplotlib writes it last)."""


def is_virtualskin_pdf(path: Path) -> bool:
    """Whether ``path`` is a PDF that virtualskin wrote: a regular file starting ``%PDF-``
    whose info dictionary (in its last 64 kB) names virtualskin as ``/Creator`` or, from
    versions before the mark, as its report or campaign ``/Title``."""
    if path.is_symlink() or not path.is_file():
        return False
    with path.open("rb") as stream:
        if stream.read(5) != b"%PDF-":
            return False
        stream.seek(max(0, path.stat().st_size - _PDF_TAIL))
        tail = stream.read()
    return any(mark in tail for mark in (f"/Creator ({PDF_CREATOR}".encode(),
                                         b"/Title (virtualskin report:",
                                         b"/Title (virtualskin campaign:"))


PDF_MARKER = Marker("report", f"PDF with /Creator ({PDF_CREATOR} ...)", is_virtualskin_pdf)
"""What a report may replace: only a PDF that virtualskin wrote."""


def write_report(dataset: str | Path, output: str | Path, *, variants: Sequence[str] = (),
                 png_dir: str | Path | None = None, robot: RobotModel | str | None = None,
                 png_dpi: int = 110, payload: str | Path | None = None) -> ReportResult:
    """Write the PDF report of a dataset folder to ``output`` (atomically), PNGs to ``png_dir``.

    ``variants``: which estimates to show (default all). ``robot``: a loaded model or a robot
    name/config path (default: the one ``meta.json`` names). ``png_dpi``: PNG resolution
    (110 keeps A4 text sharp on screen). ``payload``: an identify document whose
    ``[[segments]]`` the force timeline and the summary show (``load_report_inputs``).
    """
    import time

    import matplotlib
    from matplotlib.backends.backend_pdf import PdfPages

    from virtualskin.models.robot import RobotModel

    start = time.perf_counter()
    inputs = load_report_inputs(dataset, variants, payload)
    model = robot if isinstance(robot, RobotModel) else RobotModel.load(robot or robot_entry(inputs.meta))
    output = Path(output)
    target = check_output(output, PDF_MARKER, overwrite=True)  # replaces only its own PDFs
    png = Path(png_dir) if png_dir is not None else None
    if png is not None:
        png.mkdir(parents=True, exist_ok=True)
    names: list[str] = []
    pngs: list[Path] = []
    timings: dict[str, float] = {}

    def write(tmp: Path) -> None:
        with matplotlib.rc_context(RC_PARAMS), PdfPages(tmp) as pdf:
            info = pdf.infodict()
            info["Title"] = f"virtualskin report: {dataset_title(inputs.dataset)}"
            info["Creator"] = f"{PDF_CREATOR} {__version__}"
            info["Subject"] = ("external force estimation" if inputs.variants
                               else "recorded signals")
            pages = report_pages(inputs, model)
            k = 0
            while True:
                t_page = time.perf_counter()
                try:
                    name, fig = next(pages)
                except StopIteration:
                    break
                pdf.savefig(fig)
                if png is not None:
                    path = png / f"{k + 1:02d}-{name}.png"
                    save_figure(fig, path, dpi=png_dpi)
                    pngs.append(path)
                names.append(name)
                timings[name] = time.perf_counter() - t_page
                k += 1

    atomic_write(target, write)
    return ReportResult(output, tuple(names), tuple(pngs), time.perf_counter() - start, timings)
