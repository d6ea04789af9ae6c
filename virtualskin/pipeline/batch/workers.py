"""Where a batch's logs run: in this process, in a pool of spawned single-threaded workers, or on dask."""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Any

from virtualskin.errors import PipelineError
from virtualskin.lifeline import die_with_parent
from virtualskin.pipeline.batch.jobs import WORKER_ENV, LogTask
from virtualskin.pipeline.batch.one_log import RobotCache, run_log
from virtualskin.pipeline.batch.records import crash_record, one_line

Done = Callable[[int, dict[str, Any]], None]
"""Called in this process with a task's index and its record as each log finishes."""
OnWorkers = Callable[[list[int]], None]
"""Called in this process with the pids of the pool's worker processes as they start."""
def pool_workers() -> list[int]:
    """The pids of this process's live multiprocessing children (the pool's workers)."""
    import multiprocessing

    return sorted(p.pid for p in multiprocessing.active_children() if p.pid is not None)


class _WorkerProcess:
    """What a worker process keeps from one log to the next: its loaded robots (fitting a
    robot's geometry costs about a second, once per worker rather than once per log). The
    one process-level state of a batch, owned by the worker's entry point; nothing of the
    pipeline reads it."""

    robots: RobotCache | None = None


def run_log_in_worker(task: LogTask) -> dict[str, Any]:
    """``run_log`` in a worker process (local pool or dask): one BLAS thread (when
    threadpoolctl is present), the worker's robot cache; the task carries the RNEA's thread
    count."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        pass
    else:
        threadpool_limits(1)
    if _WorkerProcess.robots is None:
        _WorkerProcess.robots = RobotCache()
    return run_log(task, _WorkerProcess.robots)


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


def prefetch_summary_imports() -> None:
    """Import what the summary writer needs while the workers run, not after them."""
    import pandas  # noqa: F401
    import pyarrow.parquet  # noqa: F401


def run_here(tasks: Sequence[LogTask], done: Done) -> None:
    """One log after the other in this process, sharing the loaded robot models."""
    robots = RobotCache()
    for index, task in enumerate(tasks):
        done(index, run_log(task, robots))


def run_pool(tasks: Sequence[LogTask], jobs: int, done: Done,
             on_workers: OnWorkers | None = None) -> None:
    """At most ``jobs`` logs in flight in spawned single-threaded workers, which die with
    this process (``die_with_parent``). When the pool breaks (a worker died), the logs that
    were in flight are *suspects*: each reruns alone in a fresh pool, and the one that
    breaks it alone is recorded failed. ``on_workers``: called with the workers' pids
    whenever new ones started (the batch lock records them)."""
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    context = multiprocessing.get_context("spawn")
    pending = deque(range(len(tasks)))
    suspects: deque[int] = deque()
    with worker_environment():
        while pending or suspects:
            executor = ProcessPoolExecutor(max_workers=jobs, mp_context=context,
                                           initializer=die_with_parent,
                                           initargs=(os.getpid(),))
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
                    if on_workers is not None:
                        on_workers(pool_workers())
                    prefetch_summary_imports()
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


def run_dask(tasks: Sequence[LogTask], address: str, done: Done) -> None:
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
        prefetch_summary_imports()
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
