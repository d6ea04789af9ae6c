"""The one chain simulate → convert → estimate → evaluate, and its tail convert → estimate → evaluate.

``run_chain`` is what ``vskin demo``, ``vskin reproduce`` and the accuracy campaigns run
on a scenario; ``estimate_and_evaluate`` is the part that ``vskin batch`` runs on a log
that already exists (after its own conversion). A run lives in one folder: the log
(``log_name``), the dataset (``dataset_name``) and, when the simulation may be reused,
``stamp.json``, which records the key of what made the log and the dataset: the scenario,
the simulation options, the robot's config hash, the virtualskin version and the
simulator's and converter's code version (``cache.code_version``). The estimator's stages
are cached by the estimator itself (``pipeline.estimate``).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from virtualskin.pipeline.cache import code_version
from virtualskin.pipeline.dynamics import RNEA_THREADS

if TYPE_CHECKING:
    from virtualskin.data.sim import Scenario, SimulationOptions, SimulationResult
    from virtualskin.models.robot import RobotModel
    from virtualskin.pipeline.estimate import VariantResult

Log = Callable[[str], None]
OnStep = Callable[[str], None]
"""Called with a step's name (``STEPS``) just before the step runs."""

STEPS = ("simulate", "convert", "estimate", "evaluate")
STAMP_FILE = "stamp.json"
"""A run folder's record of what made its log and dataset (``run_chain(reuse=True)``)."""
SIMULATION_MODULES = ("virtualskin.data.sim", "virtualskin.data.convert")
"""The code that makes a run's log and dataset: its version is part of the stamp key."""


@dataclass(frozen=True)
class Estimation:
    """One call of the estimator: ``variants`` (``pipeline.estimate.VARIANTS``), the outputs'
    ``name`` (None: each variant's own name) and the command line's ``choices`` as
    ``(key, value)`` pairs (``pipeline.estimate.CHOICES``)."""

    variants: tuple[str, ...] = ("dynamic",)
    name: str | None = None
    choices: tuple[tuple[str, Any], ...] = ()


@dataclass(frozen=True)
class Tail:
    """What the estimator and the evaluation did: every ``VariantResult`` (in the order of
    the estimations), ``metrics`` by output label (``vskin evaluate``'s; empty without
    truth), ``estimate_s`` the wall time [s] of each estimation, ``evaluate_s`` of all
    evaluations."""

    results: tuple[VariantResult, ...]
    metrics: dict[str, dict[str, Any]]
    estimate_s: tuple[float, ...] = ()
    evaluate_s: float = 0.0

    @property
    def labels(self) -> list[str]:
        return [result.label for result in self.results]


@dataclass(frozen=True)
class ChainResult:
    """One run of the chain: where the ``log`` and ``dataset`` are, the ``simulation``
    (None when ``reused``), the ``stamp`` (``fell``, ``simulated_s``, ``wall_s`` of the
    simulation that made the log), the wall time [s] of conversion, and the ``tail``."""

    log: Path
    dataset: Path
    simulation: SimulationResult | None
    reused: bool
    stamp: dict[str, Any]
    convert_s: float
    tail: Tail

    @property
    def metrics(self) -> dict[str, dict[str, Any]]:
        return self.tail.metrics

    @property
    def fell(self) -> bool:
        return bool(self.stamp.get("fell"))


def has_truth(dataset: str | Path) -> bool:
    """Whether the dataset's signals carry the simulation's truth (``evaluate.TRUTH_COLUMNS``)."""
    import pyarrow.parquet as pq

    from virtualskin.pipeline.evaluate import TRUTH_COLUMNS

    names = set(pq.read_schema(Path(dataset) / "signals.parquet").names)
    return all(c in names for c in TRUTH_COLUMNS)


def estimate_and_evaluate(dataset: str | Path, estimations: Sequence[Estimation],
                          robot: RobotModel, *, force: bool = False, threads: int = RNEA_THREADS,
                          log: Log | None = None, on_step: OnStep | None = None) -> Tail:
    """Run every estimation on ``dataset``, then evaluate every output label when the
    dataset has truth (writes ``metrics-<label>.json``).

    ``force``: recompute every stage; ``threads``: of Pinocchio's parallel RNEA; ``log``:
    the estimator's progress lines (None: silent).
    """
    from virtualskin.pipeline.estimate import estimate
    from virtualskin.pipeline.evaluate import evaluate_dataset

    step = on_step or (lambda name: None)
    quiet: Log = log or (lambda line: None)
    step("estimate")
    results: list[VariantResult] = []
    seconds: list[float] = []
    for estimation in estimations:
        start = time.perf_counter()
        results += estimate(dataset, estimation.variants, robot=robot, name=estimation.name,
                            force=force, threads=threads, log=quiet,
                            **dict(estimation.choices))
        seconds.append(time.perf_counter() - start)
    metrics: dict[str, dict[str, Any]] = {}
    start = time.perf_counter()
    if has_truth(dataset):
        step("evaluate")
        metrics = {result.label: evaluate_dataset(dataset, result.label) for result in results}
    return Tail(tuple(results), metrics, tuple(seconds), time.perf_counter() - start)


def stamp_key(scenario: Scenario, options: SimulationOptions, robot: RobotModel,
              convert_rate_hz: float | None = None) -> str:
    """The key of a run's log and dataset: scenario, options, robot, version and code (and
    the conversion's uniform clock [Hz], when one is given)."""
    from virtualskin import __version__

    record: dict[str, Any] = {"scenario": repr(scenario), "options": asdict(options),
                              "robot": robot.config.sha256 or robot.name,
                              "code": code_version(*SIMULATION_MODULES),
                              "version": __version__}
    if convert_rate_hz is not None:
        record["convert_rate_hz"] = convert_rate_hz
    text = json.dumps(record, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _read_stamp(path: Path) -> dict[str, Any]:
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return value if isinstance(value, dict) else {}


def run_chain(robot: RobotModel, scenario: Scenario, directory: str | Path,
              options: SimulationOptions, estimations: Sequence[Estimation], *,
              log_name: str = "log.mcap", dataset_name: str = "dataset", reuse: bool = False,
              force: bool = False, log: Log | None = None, on_step: OnStep | None = None,
              convert_rate_hz: float | None = None) -> ChainResult:
    """Simulate ``scenario`` into ``directory/log_name``, convert it into
    ``directory/dataset_name``, run the ``estimations`` and evaluate them against the truth.

    ``reuse``: keep the log and the dataset when ``stamp.json`` holds the current
    ``stamp_key`` (and write it after a simulation). ``force``: simulate and recompute
    every stage. ``log``: the estimator's progress lines (None: silent). ``on_step``: called
    with each step's name before it runs. ``convert_rate_hz``: convert onto a uniform clock
    of this rate [Hz] (``convert_log``'s ``rate_hz``; None: the log's own stamps).
    """
    from virtualskin.data.convert import convert_log
    from virtualskin.data.sim import simulate

    step = on_step or (lambda name: None)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    log_path, dataset = directory / log_name, directory / dataset_name
    stamp_path = directory / STAMP_FILE
    key = stamp_key(scenario, options, robot, convert_rate_hz) if reuse else ""
    stamp = _read_stamp(stamp_path) if reuse else {}
    fresh = (reuse and not force and stamp.get("key") == key and log_path.exists()
             and (dataset / "signals.parquet").exists())
    simulation = None
    convert_s = 0.0
    if not fresh:
        step("simulate")
        simulation = simulate(robot, scenario, log_path, options)
        step("convert")
        start = time.perf_counter()
        convert_log(log_path, robot, dataset, rate_hz=convert_rate_hz, overwrite=True)
        convert_s = time.perf_counter() - start
        stamp = {"key": key, "scenario": scenario.name, "fell": bool(simulation.fell),
                 "simulated_s": float(simulation.duration),
                 "wall_s": float(simulation.wall_time)}
        if reuse:
            stamp_path.write_text(json.dumps(stamp, indent=1))
    tail = estimate_and_evaluate(dataset, estimations, robot, force=force, log=log,
                                 on_step=step)
    return ChainResult(log_path, dataset, simulation, fresh, stamp, convert_s, tail)


def scalar_metrics(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """The numbers of ``vskin evaluate``'s metrics (no parameters, label or path)."""
    return {k: v for k, v in metrics.items()
            if k not in ("params", "label", "path") and (v is None or isinstance(v, int | float))}


