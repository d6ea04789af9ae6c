"""A batch's outputs: ``summary.parquet``, ``summary.csv`` and ``events.csv``, in input order."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from virtualskin.data.schema import EVENTS_COLUMNS, with_event_defaults
from virtualskin.errors import PipelineError
from virtualskin.files import atomic_write
from virtualskin.pipeline.batch.records import STATUS_OK, LogResult

if TYPE_CHECKING:
    import pandas as pd

SUMMARY_PARQUET = "summary.parquet"
SUMMARY_CSV = "summary.csv"
EVENTS_CSV = "events.csv"
SUMMARY_COLUMNS = ("path", "dataset", "status", "error", "reused", "duration_s", "samples",
                   "warnings")
"""The first columns of the summary: the log's absolute path, its dataset's name under
OUTDIR, ``ok``/``failed``/``interrupted``, the error's one-line message (``""`` when ok),
what was reused (``record``: the whole log; else a comma-separated list of ``dataset`` and
stage names; ``""``: nothing), the dataset's span [s] and rows, the number of warnings.
Per estimate label ``<label>.events`` and, with truth, ``<label>.<metric>`` of ``vskin
evaluate`` follow. The last two columns are ``TIME_COLUMNS``: this run's wall-clock and
CPU time [s] for the log (CPU of the process that ran it)."""
TIME_COLUMNS = ("wall_s", "cpu_s")
EVENT_PREFIX = ("path", "dataset", "variant")
"""The first columns of ``events.csv``; the columns of ``data.schema.EVENTS_COLUMNS`` follow."""


def summary_row(result: LogResult) -> dict[str, Any]:
    """One summary row (``SUMMARY_COLUMNS``, per-label columns, ``TIME_COLUMNS``)."""
    record = result.record
    row: dict[str, Any] = {
        "path": str(result.job.path), "dataset": result.job.name, "status": result.status,
        "error": result.error, "reused": result.reused,
        "duration_s": record.get("duration_s"), "samples": record.get("samples"),
        "warnings": len(record["warnings"]) if "warnings" in record else None}
    for label, info in (record.get("labels") or {}).items():
        row[f"{label}.events"] = info.get("events")
        for key, value in (info.get("metrics") or {}).items():
            row[f"{label}.{key}"] = value
    row["wall_s"] = result.wall_s
    row["cpu_s"] = result.cpu_s
    return row


def summary_table(results: Sequence[LogResult]) -> pd.DataFrame:
    """The summary: one row per log in input order (``summary_row``)."""
    import pandas as pd

    rows = [summary_row(r) for r in results]
    columns: list[str] = list(SUMMARY_COLUMNS)
    for row in rows:
        columns += [k for k in row if k not in columns and k not in TIME_COLUMNS]
    columns += list(TIME_COLUMNS)
    frame = pd.DataFrame(rows, columns=columns)
    for column in frame.columns:
        if column in ("samples", "warnings") or column.endswith((".events", "samples")):
            frame[column] = frame[column].astype("Int64")
        elif column not in ("path", "dataset", "status", "error", "reused"):
            frame[column] = pd.to_numeric(frame[column], errors="coerce").astype(float)
    return frame


def events_table(outdir: Path, results: Sequence[LogResult]) -> pd.DataFrame:
    """Every contact event of every finished log, read from the datasets' events files."""
    import pandas as pd

    frames = []
    for result in results:
        if result.status != STATUS_OK:
            continue
        for label in result.record.get("labels") or {}:
            path = outdir / result.job.name / f"events-{label}.parquet"
            try:
                events = pd.read_parquet(path)
            except (OSError, ValueError) as err:
                raise PipelineError(f"cannot read {path}: {err}") from err
            events = with_event_defaults(events)  # a table written before its posterior
            events.insert(0, "variant", label)
            events.insert(0, "dataset", result.job.name)
            events.insert(0, "path", str(result.job.path))
            frames.append(events)
    columns = [*EVENT_PREFIX, *EVENTS_COLUMNS]
    if not frames:
        return pd.DataFrame(columns=columns)
    table = pd.concat(frames, ignore_index=True)
    return table[[*columns, *(c for c in table.columns if c not in columns)]]


def write_outputs(outdir: Path, results: Sequence[LogResult]) -> tuple[Path, Path, Path]:
    """Write ``summary.parquet``, ``summary.csv`` and ``events.csv`` atomically."""
    summary = summary_table(results)
    events = events_table(outdir, results)
    paths = (outdir / SUMMARY_PARQUET, outdir / SUMMARY_CSV, outdir / EVENTS_CSV)
    atomic_write(paths[0], lambda p: summary.to_parquet(p, index=False))
    atomic_write(paths[1], lambda p: summary.to_csv(p, index=False))
    atomic_write(paths[2], lambda p: events.to_csv(p, index=False))
    return paths
