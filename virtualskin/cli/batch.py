"""``vskin batch run`` and ``vskin batch report``: many logs at once, resumable, local or on Dask."""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from virtualskin.cli.params import LibraryChoice

if TYPE_CHECKING:
    from virtualskin.pipeline.batch import BatchResult, LogResult

EXIT_INTERRUPTED = 130


def _variants() -> tuple[str, ...]:
    from virtualskin.pipeline.estimate import VARIANTS

    return VARIANTS


@click.group("batch")
def batch_group() -> None:
    """Run the whole chain over many logs (convert, estimate, evaluate, report)."""


@batch_group.command("run")
@click.argument("logs", nargs=-1, type=click.Path(exists=True, path_type=Path))
@click.option("--from-list", "log_list", type=click.Path(exists=True, dir_okay=False,
                                                          path_type=Path),
              help="Text file of log paths, one a line ('#' comments; relative to the file).")
@click.option("--robot", required=True, help="Built-in robot name or robot config (TOML) path.")
@click.option("-o", "--output", "outdir", required=True,
              type=click.Path(file_okay=False, path_type=Path),
              help="Folder of the datasets, records, summary and events.")
@click.option("-j", "--jobs", type=click.IntRange(min=1), default=None,
              help="Local worker processes [default: the CPUs available divided by --threads].")
@click.option("--threads", type=click.IntRange(min=1), default=None, metavar="N",
              help="Threads of each log's compiled dynamics kernels [default: the CPUs "
                   "divided by the workers]. Workers × threads must not exceed the CPUs.")
@click.option("--scheduler", metavar="ADDRESS", default=None,
              help="Run on this dask.distributed scheduler (e.g. tcp://host:8786) instead.")
@click.option("--variant", "variants", multiple=True, type=LibraryChoice(_variants),
              help="Estimator variant; repeat for several [default: dynamic].")
@click.option("--report", is_flag=True,
              help="Also write each log's PDF report and OUTDIR/campaign.pdf.")
@click.option("--salvage", is_flag=True, help="Convert the readable part of truncated logs.")
@click.option("--force", is_flag=True, help="Recompute everything; reuse nothing.")
def batch_run_cmd(logs: tuple[Path, ...], log_list: Path | None, robot: str, outdir: Path,
                  jobs: int | None, threads: int | None, scheduler: str | None,
                  variants: tuple[str, ...],
                  report: bool, salvage: bool, force: bool) -> None:
    """Convert, estimate and (with truth) evaluate every LOG into OUTDIR.

    One dataset per log (OUTDIR/<stem>-<hash>), a record per finished log
    (OUTDIR/records/), OUTDIR/summary.parquet, summary.csv and events.csv. Rerunning the
    same command reuses every log already done and unchanged, so an interrupted batch
    resumes. Exits 1 when any log failed.
    """
    from virtualskin.models.config import load_config
    from virtualskin.pipeline.batch import (
        BatchOptions,
        ReportWriters,
        plan_jobs,
        read_log_list,
        run_batch,
    )
    from virtualskin.reports.campaign import write_campaign_report
    from virtualskin.reports.report import write_report

    if jobs is not None and scheduler is not None:
        raise click.UsageError("give --jobs (local processes) or --scheduler, not both")
    paths: list[Path] = list(logs)
    if log_list is not None:
        paths += read_log_list(log_list)
    if not paths:
        raise click.UsageError("no logs: pass LOG arguments or --from-list FILE")
    options = BatchOptions(variants=variants or ("dynamic",), salvage=salvage, report=report)
    writers = ReportWriters(write_report, write_campaign_report)
    load_config(robot)  # bad input fails before the progress bar starts (run_batch checks too)
    count = len(plan_jobs(paths))
    lines: list[str] = []
    with contextlib.ExitStack() as stack:
        bars: list[Any] = []  # the bar starts with the first finished log, so that an error
        # raised before any log runs (the lock, the output folder) stays one line

        def on_result(result: LogResult) -> None:
            if not bars:
                bars.append(stack.enter_context(click.progressbar(
                    length=count, label="logs", file=sys.stderr, show_pos=True,
                    item_show_func=_show)))
            lines.append(_line(result))
            bars[0].update(1, f"{result.job.name}: {_state(result)}")

        try:
            outcome = run_batch(paths, robot, outdir, options=options, jobs=jobs,
                                threads=threads, scheduler=scheduler, force=force,
                                reports=writers,
                                on_result=on_result)
        except KeyboardInterrupt:
            click.echo("", err=True)
            for line in lines:
                click.echo(line)
            click.echo(f"interrupted after {len(lines)} of {count} logs; the summary lists "
                       "the others as interrupted; rerun the same command to resume", err=True)
            click.get_current_context().exit(EXIT_INTERRUPTED)
    for result in outcome.results:
        click.echo(_line(result))
    click.echo(_totals(outcome))
    if outcome.failed:
        click.get_current_context().exit(1)


def _show(item: str | None) -> str | None:
    return item


def _state(result: LogResult) -> str:
    if result.status != "ok":
        return result.status
    return "reused" if result.reused == "record" else "done"


def _line(result: LogResult) -> str:
    record: dict[str, Any] = result.record
    if result.status != "ok":
        return f"{result.status:6s}  {result.job.name}  {result.error}"
    events = ", ".join(f"{label} {info.get('events', 0)}"
                       for label, info in (record.get("labels") or {}).items())
    reused = ("reused" if result.reused == "record"
              else f"reused {result.reused}" if result.reused else "computed")
    return (f"{result.status:6s}  {result.job.name}  {result.wall_s:.1f} s  events: {events}  "
            f"({reused})")


def _totals(outcome: BatchResult) -> str:
    n = len(outcome.results)
    ok = sum(r.status == "ok" for r in outcome.results)
    reused = len(outcome.reused)
    failed = len(outcome.failed)
    text = (f"{n} log(s): {ok} ok ({reused} reused), {failed} failed in "
            f"{outcome.wall_s:.1f} s → {outcome.summary_csv}, {outcome.events_csv.name}")
    if outcome.campaign_pdf is not None:
        text += f", {outcome.campaign_pdf.name}"
    return text


@batch_group.command("report")
@click.argument("outdir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="The PDF to write [default: OUTDIR/campaign.pdf].")
def batch_report_cmd(outdir: Path, output: Path | None) -> None:
    """Write the campaign report of a batch OUTDIR: events per link, force distributions,
    metrics per log."""
    from virtualskin.reports.campaign import export_lines, load_campaign, write_campaign_report

    result = write_campaign_report(outdir, output or outdir / "campaign.pdf")
    click.echo(f"{result.pdf} ({len(result.pages)} pages: {', '.join(result.pages)})")
    for line in export_lines(load_campaign(outdir)):
        click.echo(f"view in Foxglove: {line}")
