"""Batches of logs: convert ► estimate ► evaluate ► report per log, in parallel, resumable.

``run_batch(logs, robot, outdir)`` is what ``vskin batch run`` does. Every log gets its own
dataset folder ``OUTDIR/<stem>-<hash8>`` (``dataset_name``: the file name's stem and a
short hash of the log's absolute path, so two ``walk.mcap`` in different folders never
collide) with its stage cache, and, when it finishes, a record
``OUTDIR/records/<name>.json`` written atomically (``status`` ``ok`` or ``failed``, the
error's one-line message, the source log's sha256, the robot's hash, the parameters'
hash, what was reused and computed, events, metrics, wall and CPU time). An error message
starts with the step that failed: ``setup``, ``convert``, ``estimate``, ``evaluate`` or
``report``.

Resuming: a log whose record is ``ok`` and whose source sha256, robot hash and parameters
hash (options, virtualskin version, the stages' code versions) are unchanged, with its
outputs still present, is *reused* without any work (checked in this process, before any
worker starts). Otherwise it runs again, and even then
reuses what it can: the dataset when the log, robot and conversion options are unchanged
(``DATASET/batch-convert.json``), and every estimation stage whose cache key is unchanged.
So a batch interrupted (Ctrl-C) or crashed anywhere resumes by running the same command:
only unfinished, failed or changed logs do work.

Outputs, rewritten at the end of every run (also after an interrupt) in input order:
``OUTDIR/summary.parquet`` and ``summary.csv`` (``SUMMARY_COLUMNS``, then per estimate
label ``<label>.events`` and, with truth, ``<label>.<metric>`` of ``vskin evaluate``) and
``OUTDIR/events.csv`` (every contact event of every log: ``path``, ``dataset``,
``variant`` and the columns of ``track.EVENT_COLUMNS``).

Where the work runs: ``jobs == 1`` in this process; ``jobs > 1`` in a pool of that many
spawned worker processes, each limited to one BLAS/OpenMP thread (``WORKER_ENV`` is set in
the children's environment before numpy loads, and Pinocchio's parallel RNEA is set to one
thread), with at most ``jobs`` logs in flight; a worker that dies (segfault, out of memory)
fails only the log it was running (suspects rerun one at a time, in a fresh pool).
A script that calls ``run_batch`` with ``jobs > 1`` must do so under
``if __name__ == "__main__":`` (spawned workers re-import the main module).
``scheduler="tcp://host:8786"``: on a ``dask.distributed`` cluster (``Client(address)``,
``client.map``, ``as_completed``); logs and OUTDIR must then be on a file system that every
worker sees at the same path. Either way the outputs are the same.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from virtualskin.errors import PipelineError, VirtualSkinError
from virtualskin.files import atomic_write

if TYPE_CHECKING:
    import pandas as pd

    from virtualskin.models.config import RobotConfig
    from virtualskin.models.robot import RobotModel

RECORDS_DIR = "records"
"""Folder of OUTDIR holding one result record per log."""
SUMMARY_PARQUET = "summary.parquet"
SUMMARY_CSV = "summary.csv"
EVENTS_CSV = "events.csv"
CAMPAIGN_PDF = "campaign.pdf"
LOCK_FILE = ".batch.lock"
CONVERT_MARKER = "batch-convert.json"
"""Written into a dataset after its conversion: what it was converted from and how."""
REPORT_FILE = "report.pdf"
"""A log's own PDF report inside its dataset (``--report``)."""
RECORD_FORMAT = 1
HASH_LENGTH = 8
"""Hex digits of the path hash in a dataset name."""

STATUS_OK = "ok"
STATUS_FAILED = "failed"
STATUS_INTERRUPTED = "interrupted"
"""Status of a log that had not finished when the batch was interrupted (summary only)."""

SUMMARY_COLUMNS = ("path", "dataset", "status", "error", "reused", "duration_s", "samples",
                   "warnings")
"""The first columns of the summary: the log's absolute path, its dataset's name under
OUTDIR, ``ok``/``failed``/``interrupted``, the error's one-line message (``""`` when ok),
what was reused (``record``: the whole log; else a comma-separated list of ``dataset`` and
stage names; ``""``: nothing), the dataset's span [s] and rows, the number of warnings.
The last two columns are ``wall_s`` and ``cpu_s``: this run's wall-clock and CPU time [s]
for the log (CPU of the process that ran it, which other load on the machine does not
inflate)."""
TIME_COLUMNS = ("wall_s", "cpu_s")
EVENT_PREFIX = ("path", "dataset", "variant")
"""The first columns of ``events.csv``; the event's own columns follow."""

WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "VECLIB_MAXIMUM_THREADS": "1", "NUMEXPR_NUM_THREADS": "1"}
"""Environment of the local worker processes: one BLAS/OpenMP thread each."""
ESTIMATE_CHOICES = ("solver", "weights", "tare_s", "contact", "geometry", "links")
"""Keys ``BatchOptions.estimate`` may hold (those of ``pipeline.estimate.make_params``)."""


# =========================================================================== values
@dataclass(frozen=True)
class LogJob:
    """One log of a batch: its absolute ``path`` and its dataset's ``name`` under OUTDIR."""

    path: Path
    name: str


@dataclass(frozen=True)
class BatchOptions:
    """What every log's result depends on besides its bytes and the robot.

    ``variants``: estimator variants (``pipeline.estimate.VARIANTS``). ``estimate``: the
    estimator's command-line choices as ``(key, value)`` pairs (``ESTIMATE_CHOICES``).
    ``salvage``: convert the readable part of truncated logs instead of failing them.
    ``report``: also write each log's PDF report (``DATASET/report.pdf``).
    """

    variants: tuple[str, ...] = ("dynamic",)
    estimate: tuple[tuple[str, Any], ...] = ()
    salvage: bool = False
    report: bool = False

    def __post_init__(self) -> None:
        from virtualskin.pipeline.estimate import VARIANTS

        if not self.variants:
            raise PipelineError("no variant given; variants: " + ", ".join(VARIANTS))
        for variant in self.variants:
            if variant not in VARIANTS:
                raise PipelineError(f"variant '{variant}' does not exist; variants: "
                                    + ", ".join(VARIANTS))
        for key, _ in self.estimate:
            if key not in ESTIMATE_CHOICES:
                raise PipelineError(f"estimate option '{key}' does not exist; options: "
                                    + ", ".join(ESTIMATE_CHOICES))
        object.__setattr__(self, "variants", tuple(dict.fromkeys(self.variants)))

    def to_dict(self) -> dict[str, Any]:
        return {"variants": list(self.variants),
                "estimate": {k: list(v) if isinstance(v, tuple) else v for k, v in self.estimate},
                "salvage": self.salvage, "report": self.report}


@dataclass(frozen=True)
class LogTask:
    """Everything a worker needs to run one log (picklable; paths absolute)."""

    job: LogJob
    outdir: Path
    robot: str
    options: BatchOptions
    force: bool = False


@dataclass(frozen=True)
class LogResult:
    """One log's outcome in this run: ``status`` (``ok``, ``failed``, ``interrupted``),
    ``error`` (one line), ``reused`` (see ``SUMMARY_COLUMNS``), this run's ``wall_s`` and
    ``cpu_s`` [s], and the full ``record`` (``{}`` when interrupted)."""

    job: LogJob
    status: str
    error: str
    reused: str
    wall_s: float
    cpu_s: float
    record: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_record(cls, job: LogJob, record: Mapping[str, Any]) -> LogResult:
        return cls(job, str(record.get("status", STATUS_FAILED)), str(record.get("error", "")),
                   str(record.get("reused", "")), float(record.get("wall_s", 0.0)),
                   float(record.get("cpu_s", 0.0)), dict(record))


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


# =========================================================================== job list
def _absolute(path: str | Path) -> Path:
    """``path`` made absolute and normalized (``..`` removed), symbolic links kept."""
    return Path(os.path.abspath(Path(path).expanduser()))


def dataset_name(log: str | Path) -> str:
    """The dataset folder name of a log: its stem (safe characters only) and the first
    ``HASH_LENGTH`` hex digits of the sha256 of its absolute, normalized path."""
    path = _absolute(log)
    stem = path.name
    for suffix in (".mcap", ".bag", ".db3"):
        if stem.endswith(suffix):
            stem = stem[: -len(suffix)]
            break
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in stem).strip("._") or "log"
    digest = hashlib.sha256(str(path).encode()).hexdigest()[:HASH_LENGTH]
    return f"{safe[:60]}-{digest}"


def read_log_list(path: str | Path) -> list[Path]:
    """The logs listed in a text file: one path a line, blank lines and ``#`` comments
    ignored, relative paths relative to the list's folder."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise PipelineError(f"cannot read the log list {path}: {err}") from err
    out = []
    for line in text.splitlines():
        entry = line.split("#", 1)[0].strip()
        if entry:
            log = Path(entry).expanduser()
            out.append(log if log.is_absolute() else path.parent / log)
    return out


def plan_jobs(logs: Sequence[str | Path]) -> list[LogJob]:
    """One ``LogJob`` per distinct log (absolute paths, input order). Raises
    ``PipelineError`` naming every log that does not exist, before any work."""
    if not logs:
        raise PipelineError("no logs given (pass LOG arguments or --from-list FILE)")
    paths = list(dict.fromkeys(_absolute(p) for p in logs))
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5
                                          else "")
        raise PipelineError(f"{len(missing)} of {len(paths)} logs do not exist: {shown}")
    jobs = [LogJob(p, dataset_name(p)) for p in paths]
    names: dict[str, Path] = {}
    for job in jobs:  # a 32-bit prefix collision: practically never, but never silently
        if job.name in names:
            raise PipelineError(f"{job.path} and {names[job.name]} map to the same dataset "
                                f"name {job.name}; rename one of them")
        names[job.name] = job.path
    return jobs


# =========================================================================== hashes
def _digest(value: Any) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()


def code_versions() -> dict[str, str]:
    """The virtualskin version, the dataset format and every stage's code ``VERSION``."""
    import importlib

    from virtualskin import __version__
    from virtualskin.data.convert import DATASET_FORMAT_VERSION

    out = {"virtualskin": __version__, "dataset": str(DATASET_FORMAT_VERSION)}
    for stage in ("dynamics", "state", "accel", "wrench", "momentum", "locate", "track"):
        module = importlib.import_module(f"virtualskin.pipeline.{stage}")
        out[stage] = str(getattr(module, "VERSION", "?"))
    return out


def robot_hash(config: RobotConfig) -> str:
    """sha256 of the robot's config file and of its URDF file (cheap: no model is built)."""
    from virtualskin.pipeline.cache import file_sha256

    return _digest({"config": config.sha256, "urdf": file_sha256(Path(config.urdf))})


def params_hash(options: BatchOptions) -> str:
    """sha256 of the options and of ``code_versions``: what a reused record must match."""
    return _digest({"options": options.to_dict(), "code": code_versions()})


# =========================================================================== files
def _write_json(path: Path, value: Any) -> None:
    text = json.dumps(value, indent=1, default=str, allow_nan=True) + "\n"

    def write(target: Path) -> None:
        target.write_text(text)

    atomic_write(path, write)


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return value if isinstance(value, dict) else None


def record_path(outdir: str | Path, name: str) -> Path:
    """Where the record of dataset ``name`` lives."""
    return Path(outdir) / RECORDS_DIR / f"{name}.json"


def read_record(outdir: str | Path, name: str) -> dict[str, Any] | None:
    """The record of dataset ``name``, or None (missing or unreadable)."""
    return _read_json(record_path(outdir, name))


def one_line(err: BaseException) -> str:
    """An error as one line: its message's first line (with its type unless it is one of
    virtualskin's own errors, whose messages stand alone)."""
    text = next((line.strip() for line in str(err).splitlines() if line.strip()), "")
    if isinstance(err, VirtualSkinError) and text:
        return text
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


# =========================================================================== one log
_MODELS: dict[str, Any] = {}


def _robot(spec: str) -> RobotModel:
    """The robot model of ``spec``, loaded once per process."""
    from virtualskin.models.robot import RobotModel

    if spec not in _MODELS:
        _MODELS[spec] = RobotModel.load(spec)
    return _MODELS[spec]  # type: ignore[no-any-return]


def _labels(options: BatchOptions) -> list[str]:
    return list(options.variants)  # estimate() labels each output by its variant


def _outputs_present(dataset: Path, options: BatchOptions, record: Mapping[str, Any]) -> bool:
    needed = [dataset / "meta.json", dataset / "signals.parquet"]
    for label in _labels(options):
        needed += [dataset / f"estimates-{label}.parquet", dataset / f"events-{label}.parquet"]
        if record.get("truth"):
            needed.append(dataset / f"metrics-{label}.json")
    if options.report:
        needed.append(dataset / REPORT_FILE)
    return all(p.exists() for p in needed)


def _has_truth(dataset: Path) -> bool:
    import pyarrow.parquet as pq

    from virtualskin.pipeline.evaluate import TRUTH_COLUMNS

    names = set(pq.read_schema(dataset / "signals.parquet").names)
    return all(c in names for c in TRUTH_COLUMNS)


def _scalar_metrics(metrics: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in metrics.items()
            if k not in ("params", "label", "path") and (v is None or isinstance(v, int | float))}


def _matches(previous: Mapping[str, Any], current: Mapping[str, Any], dataset: Path,
             options: BatchOptions) -> bool:
    """Whether a stored record stands for the current log: ok, same hashes, outputs there."""
    return (previous.get("status") == STATUS_OK
            and all(previous.get(k) == current[k]
                    for k in ("source_sha256", "robot_sha256", "params_sha256"))
            and _outputs_present(dataset, options, previous))


def _reused(previous: dict[str, Any], wall0: float, cpu0: float) -> dict[str, Any]:
    return {**previous, "reused": "record", "wall_s": time.perf_counter() - wall0,
            "cpu_s": time.process_time() - cpu0}


def reuse_record(task: LogTask, robot_sha256: str, params_sha256: str) -> dict[str, Any] | None:
    """The stored record of ``task``'s log when it can be reused as is (marked ``reused:
    record``), else None. Hashes the log only when an ok record exists."""
    wall0, cpu0 = time.perf_counter(), time.process_time()
    previous = None if task.force else read_record(task.outdir, task.job.name)
    if previous is None or previous.get("status") != STATUS_OK:
        return None
    from virtualskin.data.convert import sha256_of

    try:
        source = sha256_of(task.job.path)
    except OSError:
        return None  # the worker will fail it with its own message
    current = {"source_sha256": source, "robot_sha256": robot_sha256,
               "params_sha256": params_sha256}
    if not _matches(previous, current, task.outdir / task.job.name, task.options):
        return None
    return _reused(previous, wall0, cpu0)


def run_log(task: LogTask) -> dict[str, Any]:
    """Run one log through the chain and return its record (also written to
    ``OUTDIR/records/<name>.json``, atomically, as the log finishes).

    Never raises for a failure of the log itself: the record then has ``status`` ``failed``
    and the error's one-line message. Interrupts (``KeyboardInterrupt``) propagate and
    leave no record, so the log counts as unfinished.
    """
    wall0, cpu0 = time.perf_counter(), time.process_time()
    job, options = task.job, task.options
    dataset = task.outdir / job.name
    record: dict[str, Any] = {
        "format": RECORD_FORMAT, "path": str(job.path), "dataset": job.name,
        "status": STATUS_FAILED, "error": "", "reused": "", "robot": task.robot,
        "options": options.to_dict(), "host": socket.gethostname(), "pid": os.getpid(),
        "thread_env": {k: os.environ.get(k) for k in WORKER_ENV}}
    try:
        from virtualskin.data.convert import sha256_of

        record["source_sha256"] = sha256_of(job.path)
        model = _robot(task.robot)
        record["robot_sha256"] = robot_hash(model.config)
        record["params_sha256"] = params_hash(options)
        record["code"] = code_versions()
        previous = None if task.force else read_record(task.outdir, job.name)
        if previous is not None and _matches(previous, record, dataset, options):
            return _reused(previous, wall0, cpu0)
        record.update(_compute(task, model, record, dataset))
        record["status"] = STATUS_OK
    except Exception as err:  # one log's failure never stops the batch
        record["status"] = STATUS_FAILED
        record["error"] = f"{record.get('step', 'setup')}: {one_line(err)}"
        record["traceback"] = traceback.format_exc(limit=20)
    record["wall_s"] = time.perf_counter() - wall0
    record["cpu_s"] = time.process_time() - cpu0
    record["finished"] = time.time()
    _write_json(record_path(task.outdir, job.name), record)
    return record


def _compute(task: LogTask, model: RobotModel, record: dict[str, Any], dataset: Path
             ) -> dict[str, Any]:
    """Convert (unless the dataset is current), estimate (stage cache), evaluate, report;
    ``record["step"]`` says which step is running (the prefix of an error message)."""
    from virtualskin.data.convert import convert_log
    from virtualskin.pipeline.estimate import estimate

    options = task.options
    reused: list[str] = []
    warnings: list[str] = []
    record["step"] = "convert"
    marker = {"source_sha256": record["source_sha256"], "robot_sha256": record["robot_sha256"],
              "salvage": options.salvage, "code": record["code"]["dataset"]}
    current = None if task.force else _read_json(dataset / CONVERT_MARKER)
    if (current == marker and (dataset / "meta.json").exists()
            and (dataset / "signals.parquet").exists()):
        reused.append("dataset")
        meta = _read_json(dataset / "meta.json") or {}
        warnings += [f"convert: {w}" for w in meta.get("warnings", [])]
    else:
        converted = convert_log(task.job.path, model, dataset, salvage=options.salvage,
                                overwrite=True)
        meta = converted.meta
        warnings += [f"convert: {w}" for w in converted.warnings]
        _write_json(dataset / CONVERT_MARKER, marker)
    clock = meta.get("clock", {})
    record["step"] = "estimate"
    results = estimate(dataset, options.variants, robot=model, force=task.force, log=None,
                       **dict(options.estimate))
    stages: dict[str, str] = {}
    out: dict[str, Any] = {"duration_s": clock.get("duration_s"), "samples": clock.get("rows"),
                           "labels": {}}
    for result in results:
        for run in result.runs:
            label = f"{run.stage}[{run.tag}]" if run.tag else run.stage
            stages[label] = run.status
            if run.status == "reused" and label not in reused:
                reused.append(label)
        warnings += [f"{result.label}: {w}" for w in result.warnings]
        events = result.events
        out["labels"][result.label] = {"variant": result.variant,
                                       "events": 0 if events is None else len(events)}
    out["truth"] = _has_truth(dataset)
    if out["truth"]:
        from virtualskin.pipeline.evaluate import evaluate_dataset

        record["step"] = "evaluate"
        for label in out["labels"]:
            out["labels"][label]["metrics"] = _scalar_metrics(evaluate_dataset(dataset, label))
    if options.report:
        from virtualskin.reports.report import write_report

        record["step"] = "report"
        write_report(dataset, dataset / REPORT_FILE, robot=model)
    out.update(stages=stages, warnings=warnings, reused=", ".join(reused), step="done")
    return out


# =========================================================================== workers
def _limit_threads() -> None:
    """In a worker: one thread for BLAS (when threadpoolctl is present) and for
    Pinocchio's parallel RNEA (``pipeline.dynamics.N_THREADS``)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        pass
    else:
        threadpool_limits(1)
    from virtualskin.pipeline import dynamics

    dynamics.N_THREADS = 1


def run_log_in_worker(task: LogTask) -> dict[str, Any]:
    """``run_log`` in a worker process (local pool or dask): one compute thread."""
    _limit_threads()
    return run_log(task)


@contextmanager
def worker_environment(env: Mapping[str, str] = WORKER_ENV) -> Iterator[None]:
    """Set ``env`` in this process's environment for the block (so that spawned children
    inherit it before they import numpy), then restore it."""
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


Done = Callable[[int, dict[str, Any]], None]


def crash_record(task: LogTask, why: str) -> dict[str, Any]:
    """The record of a log whose worker died or could not run it (written by the parent)."""
    record = {"format": RECORD_FORMAT, "path": str(task.job.path), "dataset": task.job.name,
              "status": STATUS_FAILED, "error": why, "reused": "", "robot": task.robot,
              "options": task.options.to_dict(), "wall_s": 0.0, "cpu_s": 0.0,
              "finished": time.time()}
    _write_json(record_path(task.outdir, task.job.name), record)
    return record


def _prefetch_summary_imports() -> None:
    """Import what the summary writer needs while the workers run, not after them."""
    import pandas  # noqa: F401
    import pyarrow.parquet  # noqa: F401


def _run_here(tasks: Sequence[LogTask], done: Done) -> None:
    for index, task in enumerate(tasks):
        done(index, run_log(task))


def _run_pool(tasks: Sequence[LogTask], jobs: int, done: Done) -> None:
    """At most ``jobs`` logs in flight in spawned single-threaded workers. When the pool
    breaks (a worker died), the logs that were in flight are *suspects*: each reruns alone
    in a fresh pool, and the one that breaks it alone is recorded failed."""
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    context = multiprocessing.get_context("spawn")
    pending = deque(range(len(tasks)))
    suspects: deque[int] = deque()
    with worker_environment():
        while pending or suspects:
            executor = ProcessPoolExecutor(max_workers=jobs, mp_context=context)
            running: dict[Future[dict[str, Any]], int] = {}
            solo = False
            try:
                while pending or suspects or running:
                    broken = False
                    try:
                        if suspects and not running:
                            index = suspects.popleft()
                            solo = True
                            running[executor.submit(run_log_in_worker, tasks[index])] = index
                        while not suspects and not solo and pending and len(running) < jobs:
                            index = pending.popleft()
                            running[executor.submit(run_log_in_worker, tasks[index])] = index
                    except BrokenProcessPool:  # a worker died since the last wait
                        (suspects if solo else pending).appendleft(index)
                        solo = False
                        suspects.extend(running.values())
                        running.clear()
                        break
                    _prefetch_summary_imports()
                    if not running:
                        continue
                    finished, _ = wait(running, return_when=FIRST_COMPLETED)
                    for future in finished:
                        index = running.pop(future)
                        try:
                            record = future.result()
                        except BrokenProcessPool:
                            broken = True
                            if solo:
                                done(index, crash_record(
                                    tasks[index], "the worker process died while running this "
                                    "log (crash or out of memory)"))
                            else:
                                suspects.append(index)
                            continue
                        except Exception as err:  # e.g. the task could not be sent
                            record = crash_record(tasks[index], one_line(err))
                        done(index, record)
                    solo = False
                    if broken:
                        suspects.extend(running.values())  # the pool is gone: all in flight
                        running.clear()
                        break
            except BaseException:
                executor.shutdown(wait=False, cancel_futures=True)
                raise
            executor.shutdown(wait=True)


def _run_dask(tasks: Sequence[LogTask], address: str, done: Done) -> None:
    """The same work on a ``dask.distributed`` cluster; a task the cluster gives up on
    (``KilledWorker``, ...) is recorded failed."""
    try:
        from dask.distributed import Client, as_completed
    except ImportError as err:
        raise PipelineError("--scheduler needs dask.distributed: pip install "
                            "'virtualskin[cluster]'") from err
    try:
        client = Client(address, timeout="20s")
    except (OSError, TimeoutError, ValueError) as err:
        raise PipelineError(f"cannot connect to the dask scheduler at {address}: {err}") from err
    with client:
        futures = client.map(run_log_in_worker, list(tasks), pure=False)
        _prefetch_summary_imports()
        index = {future.key: i for i, future in enumerate(futures)}
        try:
            for future in as_completed(futures):
                i = index[future.key]
                try:
                    record = future.result()
                except Exception as err:
                    record = crash_record(tasks[i], f"on the dask cluster: {one_line(err)}")
                done(i, record)
        except BaseException:
            client.cancel(futures)
            raise


# =========================================================================== the batch
@contextmanager
def outdir_lock(outdir: Path) -> Iterator[None]:
    """Hold ``OUTDIR/.batch.lock`` for the block: two batches must not write one OUTDIR.
    A lock left by a dead process on this host is taken over."""
    path = outdir / LOCK_FILE
    me = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time()}
    for _ in range(2):
        try:
            handle = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            owner = _read_json(path) or {}
            if owner.get("host") == me["host"] and not _alive(int(owner.get("pid", 0))):
                path.unlink(missing_ok=True)
                continue
            raise PipelineError(f"{outdir} is in use by another batch (pid {owner.get('pid')} "
                                f"on {owner.get('host')}); if it is gone, delete {path}"
                                ) from None
        with os.fdopen(handle, "w") as stream:
            json.dump(me, stream)
        break
    try:
        yield
    finally:
        path.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def default_jobs() -> int:
    """The CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def run_batch(logs: Sequence[str | Path], robot: str | Path, outdir: str | Path, *,
              options: BatchOptions | None = None, jobs: int | None = None,
              scheduler: str | None = None, force: bool = False,
              on_result: Callable[[LogResult], None] | None = None) -> BatchResult:
    """Run every log of ``logs`` through the chain into ``outdir``; what ``vskin batch
    run`` does (module docstring).

    ``robot``: a built-in name or a config path. ``jobs``: local worker processes (default:
    the CPUs available; 1 runs in this process). ``scheduler``: a dask.distributed
    scheduler address instead. ``force``: recompute everything (no record, dataset or stage
    is reused). ``on_result``: called in this process with each log's ``LogResult`` as it
    finishes (completion order). Writes the summary and events files, also when
    interrupted (unfinished logs have status ``interrupted``), and ``campaign.pdf`` when
    ``options.report``. A ``KeyboardInterrupt`` propagates after the summary is written.
    """
    from virtualskin.models.config import load_config

    wall0 = time.perf_counter()
    options = options or BatchOptions()
    if jobs is not None and jobs < 1:
        raise PipelineError(f"jobs must be at least 1, got {jobs}")
    if jobs is not None and scheduler is not None:
        raise PipelineError("give jobs (local processes) or a scheduler address, not both")
    robot_spec = str(robot)
    if Path(robot_spec).expanduser().exists():
        robot_spec = str(Path(robot_spec).expanduser().absolute())
    config = load_config(robot_spec)  # a wrong robot fails here, before any work
    planned = plan_jobs(logs)
    out = Path(outdir).expanduser().absolute()
    out.mkdir(parents=True, exist_ok=True)
    tasks = [LogTask(job, out, robot_spec, options, force) for job in planned]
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

    with outdir_lock(out):
        try:
            # logs whose record stands are reused here, without starting any worker
            hashes: list[str] = []
            todo = []
            for index, task in enumerate(tasks):
                record = None
                if not force and record_path(out, task.job.name).exists():
                    if not hashes:  # params_hash imports every stage: only when needed
                        hashes = [robot_hash(config), params_hash(options)]
                    record = reuse_record(task, *hashes)
                if record is not None:
                    done(index, record)
                else:
                    todo.append(index)
            rest = [tasks[i] for i in todo]

            def done_rest(k: int, record: dict[str, Any]) -> None:
                done(todo[k], record)

            workers = min(jobs if jobs is not None else default_jobs(), len(rest))
            if not rest:
                pass
            elif scheduler is not None:
                _run_dask(rest, scheduler, done_rest)
            elif workers <= 1:
                _run_here(rest, done_rest)
            else:
                _run_pool(rest, workers, done_rest)
        except KeyboardInterrupt:
            write_outputs(out, final())  # what finished, and which logs did not
            raise
        finished = final()
        paths = write_outputs(out, finished)
        campaign = None
        if options.report:
            from virtualskin.reports.campaign import write_campaign_report

            campaign = write_campaign_report(out, out / CAMPAIGN_PDF).pdf
    return BatchResult(out, finished, *paths, campaign, time.perf_counter() - wall0)


# =========================================================================== summary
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

    from virtualskin.pipeline.track import EVENT_COLUMNS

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
            events.insert(0, "variant", label)
            events.insert(0, "dataset", result.job.name)
            events.insert(0, "path", str(result.job.path))
            frames.append(events)
    columns = [*EVENT_PREFIX, *EVENT_COLUMNS]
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


def load_summary(outdir: str | Path) -> pd.DataFrame:
    """``OUTDIR/summary.parquet`` (raises ``PipelineError`` when there is none)."""
    import pandas as pd

    path = Path(outdir) / SUMMARY_PARQUET
    if not path.exists():
        raise PipelineError(f"{outdir} has no {SUMMARY_PARQUET}; run vskin batch run first")
    return pd.read_parquet(path)


