"""``run_batch``: every log of a batch through the chain into OUTDIR, then the summary and reports."""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from virtualskin.errors import PipelineError
from virtualskin.files import Marker, check_output
from virtualskin.models.config import load_config
from virtualskin.pipeline.batch.jobs import (
    WORKER_THREADS,
    BatchOptions,
    LogTask,
    ReportWriters,
    plan_jobs,
)
from virtualskin.pipeline.batch.lock import LOCK_FILE, outdir_lock
from virtualskin.pipeline.batch.records import (
    RECORDS_DIR,
    STATUS_FAILED,
    STATUS_INTERRUPTED,
    LogResult,
    record_path,
)
from virtualskin.pipeline.batch.reuse import params_hash, reuse_record, robot_hash
from virtualskin.pipeline.batch.summary import SUMMARY_PARQUET, write_outputs
from virtualskin.pipeline.batch.workers import run_dask, run_here, run_pool

CAMPAIGN_PDF = "campaign.pdf"


def _is_batch_folder(path: Path) -> bool:
    """An empty folder, or one holding a batch's ``records/``, summary or lock (no links)."""
    marks = (path / RECORDS_DIR, path / SUMMARY_PARQUET, path / LOCK_FILE)
    return path.is_dir() and not path.is_symlink() and (
        not any(path.iterdir())
        or any(mark.exists() and not mark.is_symlink() for mark in marks))


BATCH_MARKER = Marker("batch folder", f"{RECORDS_DIR}/, {SUMMARY_PARQUET} or {LOCK_FILE} of "
                      "a batch, and not empty", _is_batch_folder)
"""What ``run_batch`` writes into: a new or empty folder, or a batch's own OUTDIR (its
summary, events and dataset folders are replaced there, nowhere else)."""


@dataclass(frozen=True)
class BatchResult:
    """What ``run_batch`` did: one ``LogResult`` per log in input order, the files written."""

    outdir: Path
    results: tuple[LogResult, ...]
    summary_parquet: Path
    summary_csv: Path
    events_csv: Path
    campaign_pdf: Path | None
    wall_s: float
    interrupted: bool = False

    @property
    def failed(self) -> tuple[LogResult, ...]:
        return tuple(r for r in self.results if r.status == STATUS_FAILED)

    @property
    def reused(self) -> tuple[LogResult, ...]:
        return tuple(r for r in self.results if r.reused == "record")


def default_jobs() -> int:
    """The CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def plan_threads(jobs: int | None, threads: int | None, logs: int,
                 cpus: int | None = None) -> tuple[int, int]:
    """``(workers, threads)`` for ``logs`` logs on ``cpus`` CPUs (default: ``default_jobs``):
    the workers divide the CPUs between them, ``workers × threads ≤ cpus``.

    ``jobs`` (workers) and ``threads`` (of each log's compiled kernels) default to what the
    other leaves: no ``jobs``, ``cpus // threads`` workers; no ``threads``,
    ``cpus // workers`` threads (at least 1 each). Never more workers than logs. Both given
    and oversubscribing the CPUs: ``PipelineError``.
    """
    cpus = default_jobs() if cpus is None else cpus
    if jobs is not None and jobs < 1:
        raise PipelineError(f"jobs must be at least 1, got {jobs}")
    if threads is not None and threads < 1:
        raise PipelineError(f"threads must be at least 1, got {threads}")
    if jobs is not None and threads is not None and jobs * threads > cpus:
        raise PipelineError(f"{jobs} workers × {threads} threads exceed the {cpus} CPUs "
                            f"available: give at most {max(1, cpus // threads)} jobs for "
                            f"{threads} threads (or leave one of them to its default)")
    workers = jobs if jobs is not None else max(1, cpus // (threads or 1))
    workers = max(1, min(workers, logs))
    return workers, threads if threads is not None else max(1, cpus // workers)


def run_batch(logs: Sequence[str | Path], robot: str | Path, outdir: str | Path, *,
              options: BatchOptions | None = None, jobs: int | None = None,
              threads: int | None = None, scheduler: str | None = None, force: bool = False,
              reports: ReportWriters | None = None,
              on_result: Callable[[LogResult], None] | None = None) -> BatchResult:
    """Run every log of ``logs`` through the chain into ``outdir``; what ``vskin batch
    run`` does (package docstring).

    ``robot``: a built-in name or a config path. ``jobs``: local worker processes (default:
    the CPUs available divided by ``threads``; 1 runs in this process). ``threads``: of each
    log's compiled dynamics kernels (default: the CPUs divided by the workers; on dask
    ``WORKER_THREADS``); ``jobs × threads`` must not exceed the CPUs (``plan_threads``);
    results and records do not depend on it. ``scheduler``: a dask.distributed
    scheduler address instead. ``force``: recompute everything (no record, dataset or stage
    is reused). ``reports``: the report writers, needed with ``options.report``.
    ``on_result``: called in this process with each log's ``LogResult`` as it finishes
    (completion order). Writes the summary and events files, also when interrupted
    (unfinished logs have status ``interrupted``), and ``campaign.pdf`` when
    ``options.report``. A ``KeyboardInterrupt`` propagates after the summary is written.
    """
    wall0 = time.perf_counter()
    options = options or BatchOptions()
    if scheduler is None:  # bad jobs or threads fail before any work
        plan_threads(jobs, threads, 1)
    elif threads is not None and threads < 1:
        raise PipelineError(f"threads must be at least 1, got {threads}")
    if jobs is not None and scheduler is not None:
        raise PipelineError("give jobs (local processes) or a scheduler address, not both")
    if options.report and reports is None:
        raise PipelineError("report=True needs the report writers (reports=ReportWriters(...))")
    write_report = reports.log if options.report and reports is not None else None
    robot_spec = str(robot)
    if Path(robot_spec).expanduser().exists():
        robot_spec = str(Path(robot_spec).expanduser().absolute())
    config = load_config(robot_spec)  # a wrong robot fails here, before any work
    planned = plan_jobs(logs)
    out = Path(outdir).expanduser().absolute()
    check_output(out, BATCH_MARKER, overwrite=True)  # never a folder of the user's own
    out.mkdir(parents=True, exist_ok=True)
    tasks = [LogTask(job, out, robot_spec, options, force, write_report=write_report)
             for job in planned]
    results: list[LogResult | None] = [None] * len(tasks)

    def done(index: int, record: dict[str, Any]) -> None:
        result = LogResult.from_record(tasks[index].job, record)
        results[index] = result
        if on_result is not None:
            on_result(result)

    def final() -> tuple[LogResult, ...]:
        return tuple(r if r is not None else LogResult(t.job, STATUS_INTERRUPTED, "", "", 0.0,
                                                       0.0)
                     for r, t in zip(results, tasks, strict=True))

    with outdir_lock(out) as lock:
        try:
            # logs whose record stands are reused here, without starting any worker
            hashes: list[str] = []
            todo = []
            for index, task in enumerate(tasks):
                record = None
                if not force and record_path(out, task.job.name).exists():
                    if not hashes:  # params_hash reads every stage's source: only when needed
                        hashes = [robot_hash(config), params_hash(options, write_report)]
                    record = reuse_record(task, *hashes)
                if record is not None:
                    done(index, record)
                else:
                    todo.append(index)
            rest = [tasks[i] for i in todo]

            def done_rest(k: int, record: dict[str, Any]) -> None:
                done(todo[k], record)

            if scheduler is not None:
                workers, per_log = 0, threads if threads is not None else WORKER_THREADS
            else:
                workers, per_log = plan_threads(jobs, threads, len(rest))
            in_workers = [replace(task, threads=per_log) for task in rest]
            if not rest:
                pass
            elif scheduler is not None:
                run_dask(in_workers, scheduler, done_rest)
            elif workers <= 1:
                run_here(in_workers, done_rest)
            else:
                run_pool(in_workers, workers, done_rest, on_workers=lock.add_workers)
        except KeyboardInterrupt:
            write_outputs(out, final())  # what finished, and which logs did not
            raise
        finished = final()
        paths = write_outputs(out, finished)
        campaign = None
        if options.report and reports is not None:
            campaign = out / CAMPAIGN_PDF
            reports.campaign(out, campaign)
    return BatchResult(out, finished, *paths, campaign, time.perf_counter() - wall0)
