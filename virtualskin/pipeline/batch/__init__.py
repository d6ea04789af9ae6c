"""Batches of logs: convert ► estimate ► evaluate ► report per log, in parallel, resumable.

``run_batch(logs, robot, outdir)`` is what ``vskin batch run`` does. Every log gets its own
dataset folder ``OUTDIR/<stem>-<hash8>`` (``jobs.dataset_name``: the file name's stem and
a short hash of the log's absolute path, so two ``walk.mcap`` in different folders never
collide) with its stage cache, and, when it finishes, a record
``OUTDIR/records/<name>.json`` written atomically (``records``: ``status`` ``ok`` or
``failed``, the error's one-line message, the source log's sha256, the robot's hash, the
parameters' hash, what was reused and computed, events, metrics, wall and CPU time). An
error message starts with the step that failed: ``setup``, ``convert``, ``estimate``,
``evaluate`` or ``report``. One log runs in ``one_log`` (the chain's tail,
``experiments.chain.estimate_and_evaluate``, after the conversion).

Resuming (``reuse``): a log whose record is ``ok`` and whose source sha256, robot hash and
parameters hash are unchanged, with every output still holding the bytes whose sha256 the
record lists, is *reused* without any work (checked in this process, before any worker
starts). Otherwise it runs again, and even then reuses what it can: the dataset when the
log, robot and conversion are unchanged (``DATASET/batch-convert.json``) and its tables
match their checksums in ``meta.json``, and every estimation stage whose cache key is
unchanged. So a batch interrupted (Ctrl-C) or crashed anywhere resumes by running the same
command: only unfinished, failed or changed logs do work.

Outputs (``summary``), rewritten at the end of every run (also after an interrupt) in
input order: ``OUTDIR/summary.parquet`` and ``summary.csv`` and ``OUTDIR/events.csv``
(every contact event of every log). Reports: ``reports`` sits above ``pipeline``, so the
caller hands the report writers in (``ReportWriters``); with ``options.report`` each log
gets ``DATASET/report.pdf`` and the batch ``OUTDIR/campaign.pdf``.

Where the work runs (``workers``): ``jobs == 1`` in this process; ``jobs > 1`` in a pool
of that many spawned worker processes, each limited to one BLAS/OpenMP thread
(``WORKER_ENV`` is set in the children's environment before numpy loads) and running
Pinocchio's parallel RNEA and the compiled kernels on ``threads`` threads, with at most
``jobs`` logs in flight (the workers divide the CPUs: ``jobs × threads ≤`` the CPUs,
``plan_threads``); a worker
that dies (segfault, out of memory) fails only the log it was running (suspects rerun one
at a time, in a fresh pool). A script that calls ``run_batch`` with ``jobs > 1`` must do
so under ``if __name__ == "__main__":`` (spawned workers re-import the main module).
``scheduler="tcp://host:8786"``: on a ``dask.distributed`` cluster; logs and OUTDIR must
then be on a file system that every worker sees at the same path. Either way the outputs
are the same. Local workers die with the batch process, even when it is SIGKILLed
(``virtualskin.lifeline.die_with_parent``). Only one batch may write an OUTDIR at a time (``lock``: it
names the batch and its workers, and is taken over only when all of them are dead).
"""

from __future__ import annotations

from virtualskin.pipeline.batch.jobs import (
    HASH_LENGTH,
    WORKER_ENV,
    BatchOptions,
    LogJob,
    LogTask,
    ReportWriters,
    dataset_name,
    plan_jobs,
    read_log_list,
)
from virtualskin.pipeline.batch.lock import LOCK_FILE, outdir_lock
from virtualskin.pipeline.batch.one_log import RobotCache, run_log
from virtualskin.pipeline.batch.records import (
    STATUS_FAILED,
    STATUS_INTERRUPTED,
    STATUS_OK,
    LogResult,
    read_record,
    record_path,
)
from virtualskin.pipeline.batch.reuse import CONVERT_MARKER, REPORT_FILE, code_versions
from virtualskin.pipeline.batch.run import (
    CAMPAIGN_PDF,
    BatchResult,
    default_jobs,
    plan_threads,
    run_batch,
)
from virtualskin.pipeline.batch.summary import (
    EVENTS_CSV,
    SUMMARY_COLUMNS,
    SUMMARY_CSV,
    SUMMARY_PARQUET,
    TIME_COLUMNS,
    summary_table,
)
from virtualskin.pipeline.batch.workers import worker_environment

__all__ = [
    "CAMPAIGN_PDF", "CONVERT_MARKER", "EVENTS_CSV", "HASH_LENGTH", "LOCK_FILE", "REPORT_FILE",
    "STATUS_FAILED", "STATUS_INTERRUPTED", "STATUS_OK", "SUMMARY_COLUMNS", "SUMMARY_CSV",
    "SUMMARY_PARQUET", "TIME_COLUMNS", "WORKER_ENV", "BatchOptions", "BatchResult", "LogJob",
    "LogResult", "LogTask", "ReportWriters", "RobotCache", "code_versions", "dataset_name",
    "default_jobs", "outdir_lock", "plan_jobs", "plan_threads", "read_log_list", "read_record",
    "record_path", "run_batch", "run_log", "summary_table", "worker_environment",
]
