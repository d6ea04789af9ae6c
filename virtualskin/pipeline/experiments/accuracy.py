"""Accuracy campaigns: many simulated pushes, the whole chain on each, metrics per run and pooled.

The estimator's accuracy targets on simulated logs as a Python API:

- ``run_push_campaign(robot, config, workdir)``: ``config.runs`` single-push scenarios, each
  a push of ``magnitude`` ∈ U(15, 30) N held ``hold`` ∈ U(2, 3) s on a random searched link
  (drawn from ``config.seed``), at a random reachable surface point, in a direction within
  45° of the inward normal (both drawn by the simulator from the run's seed); then the
  chain (``experiments.chain.run_chain``) for every variant.
  Optionally (``quiet_run``) one quiet-standing log (scenario ``stand``) measures the false
  force alone.
- ``run_dynamic_campaign(robot, config, workdir)``: the built-in ``dynamic`` scenario (squats
  and yaw with four forces) for ``config.runs`` seeds, variants ``dynamic``, ``static`` and
  ``momentum``: the force-magnitude RMS error of each and ``dynamic / static``.
- ``check_push``, ``check_dynamic``: the targets (``PushTargets``, ``DynamicTargets``;
  ``IDEAL_MESH_TARGETS``, ``REALISTIC_TARGETS``) against a result: a list of what missed,
  empty when every target holds.

Pooled metrics (``PushCampaign.pooled``) are over all plateau samples of all runs (the
plateau of ``virtualskin.pipeline.evaluate``): ``link_accuracy`` the share of plateau
samples whose tracked link is the truth link; ``point_err_median_m`` the median over
plateau samples with a reported point; ``force_rel_err_median`` the median of |F̂ − F|/|F|;
``false_force_rms_n`` the RMS of |F̂| over the quiet samples of every run (and of the
quiet-standing run, reported apart as ``stand_false_force_rms_n``). Per run, the metrics of
``evaluate_dataset`` plus what was drawn (link, link-frame point, world force) and what was
reported over the plateau (the dominant tracked link and its share, the dominant runner-up,
the median margin). ``format_push``/``format_dynamic`` render a result as text tables.

Every run lives in ``workdir/<name>/run-<i>/`` (log ``push.mcap``, dataset ``push/``); a
rerun reuses nothing (the simulation is the cost, and it is what is measured).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from virtualskin.errors import SimulationError

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel

Log = Callable[[str], None]

MAGNITUDE_RANGE = (15.0, 30.0)
"""[N] push strength, uniform."""
HOLD_RANGE = (2.0, 3.0)
"""[s] time at full force, uniform."""


# =========================================================================== configuration
@dataclass(frozen=True)
class PushCampaignConfig:
    """One campaign of single pushes.

    ``runs``: number of pushes; ``seed``: draws the links, strengths and hold times, and
    seeds each run's simulation (``seed * 1000 + i``: noise, point, direction, and with
    ``mismatch`` the simulated robot's masses); ``noise``: ``ideal`` or ``realistic``;
    ``mismatch``: relative std of the simulated bodies' masses; ``geometry``: ``ellipsoid``
    or ``mesh``; ``contact``: ``push`` or ``pull``; ``rate`` [Hz]: log rate; ``links``: the
    links to draw from (empty: the robot's searched links); ``variants``: estimator variants
    evaluated; ``quiet_run``: also simulate quiet standing (``stand_duration`` [s]) for the
    false force; ``ramp`` [s], ``start`` [s]: of each push (``None``: the scenario defaults).
    """

    name: str = "push"
    runs: int = 10
    seed: int = 0
    noise: str = "realistic"
    mismatch: float = 0.0
    geometry: str = "ellipsoid"
    contact: str = "push"
    rate: float = 1000.0
    links: tuple[str, ...] = ()
    variants: tuple[str, ...] = ("dynamic",)
    magnitude: tuple[float, float] = MAGNITUDE_RANGE
    hold: tuple[float, float] = HOLD_RANGE
    quiet_run: bool = False
    stand_duration: float = 5.0
    ramp: float | None = None
    start: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class DynamicCampaignConfig:
    """Runs of the built-in ``dynamic`` scenario: ``runs`` seeds from ``seed``."""

    name: str = "dynamic"
    runs: int = 2
    seed: int = 0
    noise: str = "realistic"
    mismatch: float = 0.0
    geometry: str = "ellipsoid"
    contact: str = "push"
    rate: float = 1000.0
    duration: float | None = None
    variants: tuple[str, ...] = ("dynamic", "static", "momentum")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class PushTargets:
    """Targets of a push campaign (None: not checked). Pooled values are checked."""

    link_accuracy_min: float | None = None
    point_err_median_max_m: float | None = None
    force_rel_err_median_max: float | None = None
    false_force_rms_max_n: float | None = None


IDEAL_MESH_TARGETS = PushTargets(link_accuracy_min=0.95, point_err_median_max_m=0.01,
                                 force_rel_err_median_max=0.03)
"""The targets with ``--noise ideal``, ``--geometry mesh``."""
REALISTIC_TARGETS = PushTargets(link_accuracy_min=0.80, point_err_median_max_m=0.05,
                                force_rel_err_median_max=0.15, false_force_rms_max_n=3.0)
"""The targets with ``--noise realistic --mismatch 0.05``, ellipsoids."""


@dataclass(frozen=True)
class DynamicTargets:
    """``dynamic`` scenario: RMS |F| error of ``dynamic`` ≤ ``ratio_max`` × that of ``static``."""

    ratio_max: float = 0.5


# =========================================================================== results
@dataclass
class PushRun:
    """One push: what was drawn, how the simulation went, the metrics per variant, and what
    was reported over the plateau (``reported[variant]``)."""

    index: int
    seed: int
    link: str
    magnitude: float
    hold: float
    point_link: list[float] = field(default_factory=list)
    force_world: list[float] = field(default_factory=list)
    normal_link: list[float] = field(default_factory=list)
    fell: bool = False
    error: str = ""
    metrics: dict[str, dict[str, Any]] = field(default_factory=dict)
    reported: dict[str, dict[str, Any]] = field(default_factory=dict)
    seconds: float = 0.0
    dataset: str = ""

    @property
    def direction(self) -> list[float]:
        f = np.asarray(self.force_world, dtype=float)
        n = float(np.linalg.norm(f))
        return (f / n).tolist() if n > 0 else [math.nan] * 3


@dataclass
class PushCampaign:
    """A push campaign's runs, pooled metrics per variant, and the quiet-standing metrics."""

    config: PushCampaignConfig
    runs: list[PushRun]
    pooled: dict[str, dict[str, Any]]
    stand: dict[str, dict[str, Any]] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"config": self.config.to_dict(), "pooled": self.pooled, "stand": self.stand,
                "skipped": self.skipped, "seconds": self.seconds,
                "runs": [asdict(r) for r in self.runs]}


@dataclass
class DynamicRun:
    seed: int
    metrics: dict[str, dict[str, Any]] = field(default_factory=dict)
    fell: bool = False
    error: str = ""
    seconds: float = 0.0
    dataset: str = ""

    def ratio(self, numerator: str = "dynamic", denominator: str = "static") -> float | None:
        a = self.metrics.get(numerator, {}).get("force_mag_rms_err_n")
        b = self.metrics.get(denominator, {}).get("force_mag_rms_err_n")
        if a is None or b is None or b <= 0:
            return None
        return float(a / b)


@dataclass
class DynamicCampaign:
    config: DynamicCampaignConfig
    runs: list[DynamicRun]
    pooled: dict[str, dict[str, Any]]
    seconds: float = 0.0

    def ratio(self, numerator: str = "dynamic", denominator: str = "static") -> float | None:
        """Pooled RMS of ``numerator`` over pooled RMS of ``denominator``."""
        a = self.pooled.get(numerator, {}).get("force_mag_rms_err_n")
        b = self.pooled.get(denominator, {}).get("force_mag_rms_err_n")
        if a is None or b is None or b <= 0:
            return None
        return float(a / b)

    def to_dict(self) -> dict[str, Any]:
        return {"config": self.config.to_dict(), "pooled": self.pooled,
                "ratio_dynamic_static": self.ratio(),
                "ratio_momentum_static": self.ratio("momentum"),
                "seconds": self.seconds, "runs": [asdict(r) for r in self.runs]}


# =========================================================================== drawing
def draw_pushes(robot: RobotModel, config: PushCampaignConfig) -> list[tuple[str, float, float]]:
    """``config.runs`` draws of (link, magnitude [N], hold [s]) from ``config.seed``."""
    links = list(config.links or robot.search_links)
    rng = np.random.default_rng(config.seed)
    out = []
    for _ in range(config.runs):
        link = links[int(rng.integers(len(links)))]
        magnitude = float(rng.uniform(*config.magnitude))
        hold = float(rng.uniform(*config.hold))
        out.append((link, magnitude, hold))
    return out


def push_scenario(link: str, magnitude: float, hold: float, direction: str = "push",
                  ramp: float | None = None, start: float | None = None) -> Any:
    """A ``Scenario`` with one push (random point and direction drawn by the simulator)."""
    from virtualskin.data.sim.scenarios import RAMP, SETTLE, Episode, Scenario

    episode = Episode(link=link, magnitude=magnitude, direction=direction, hold=hold,
                      ramp=RAMP if ramp is None else ramp,
                      start=SETTLE if start is None else start)
    return Scenario(f"push-{link}", episodes=(episode,),
                    description=f"{magnitude:.1f} N {direction} on {link}, {hold:.2f} s")


PUSH_GAP = 1.5
"""[s] from one push's end to the next one's start in a log of several pushes: longer than
the tracker's off time and the evaluation's quiet guard, so events do not merge."""


def pushes_scenario(name: str, pushes: Sequence[tuple[str, float, float]],
                    direction: str = "push", ramp: float | None = None,
                    start: float | None = None, gap: float = PUSH_GAP) -> Any:
    """A ``Scenario`` with one push per ``(link, magnitude [N], hold [s])`` in turn, the
    first at ``start`` [s], each next one ``gap`` [s] after the previous one ends (random
    points and directions drawn by the simulator)."""
    from virtualskin.data.sim.scenarios import RAMP, SETTLE, Episode, Scenario

    ramp = RAMP if ramp is None else ramp
    t = SETTLE if start is None else start
    episodes = []
    for link, magnitude, hold in pushes:
        episodes.append(Episode(link=link, magnitude=magnitude, direction=direction,
                                hold=hold, ramp=ramp, start=t))
        t = episodes[-1].end + gap
    return Scenario(name, episodes=tuple(episodes),
                    description="; ".join(f"{m:.1f} N {direction} on {link}, {h:.2f} s"
                                          for link, m, h in pushes))


# =========================================================================== one run
def _chain(robot: RobotModel, scenario: Any, directory: Path, sim_options: Any,
           variants: Sequence[str], geometry: str, contact: str
           ) -> tuple[Any, Path, dict[str, dict[str, Any]]]:
    """``run_chain`` with every stage recomputed; (SimulationResult, dataset, metrics)."""
    from virtualskin.pipeline.experiments.chain import Estimation, run_chain

    estimation = Estimation(tuple(variants), None, (("geometry", geometry), ("contact", contact)))
    chain = run_chain(robot, scenario, directory, sim_options, [estimation], force=True)
    metrics = {}
    for variant in variants:
        m = dict(chain.metrics[variant])
        m.pop("path", None)
        metrics[variant] = m
    return chain.simulation, chain.dataset, metrics


def _reported(dataset: Path, variant: str, truth_link: str) -> dict[str, Any]:
    """What a variant reported over the plateau, and per-sample errors for pooling."""
    import pandas as pd

    from virtualskin.data import load_dataset
    from virtualskin.pipeline.evaluate import EvaluateParams, plateau_mask

    signals = load_dataset(dataset).signals
    estimates = pd.read_parquet(dataset / f"estimates-{variant}.parquet")
    truth_force = signals[["truth.fx", "truth.fy", "truth.fz"]].to_numpy(dtype=float)
    truth_point = signals[["truth.px", "truth.py", "truth.pz"]].to_numpy(dtype=float)
    links = signals["truth.link"].fillna("").astype(str).to_numpy()
    plateau = plateau_mask(truth_force, links, EvaluateParams().plateau_fraction)
    link = estimates["link"].fillna("").astype(str).to_numpy()[plateau]
    link_raw = estimates["link_raw"].fillna("").astype(str).to_numpy()[plateau]
    runner = estimates["runner_up"].fillna("").astype(str).to_numpy()[plateau]
    margin = estimates["margin"].to_numpy(dtype=float)[plateau]
    force = estimates[["fx", "fy", "fz"]].to_numpy(dtype=float)[plateau]
    point = estimates[["px", "py", "pz"]].to_numpy(dtype=float)[plateau]
    f_true = truth_force[plateau]
    p_true = truth_point[plateau]

    def dominant(values: np.ndarray) -> tuple[str, float]:
        if not len(values):
            return "", 0.0
        names, counts = np.unique(values, return_counts=True)
        k = int(np.argmax(counts))
        return str(names[k]), float(counts[k] / len(values))

    top, share = dominant(link)
    raw_top, raw_share = dominant(link_raw)
    run_top, run_share = dominant(runner)
    has_point = np.all(np.isfinite(point), axis=1)
    point_error = np.linalg.norm(point[has_point] - p_true[has_point], axis=1)
    rel = np.linalg.norm(force - f_true, axis=1) / np.maximum(
        np.linalg.norm(f_true, axis=1), 1e-12)
    shares = {str(n): float(c / len(link)) for n, c in zip(*np.unique(link, return_counts=True),
                                                           strict=True)} if len(link) else {}
    return {
        "link": top, "link_share": share, "link_shares": shares,
        "link_raw": raw_top, "link_raw_share": raw_share,
        "runner_up": run_top, "runner_up_share": run_share,
        "margin_median_m": float(np.nanmedian(margin)) if np.isfinite(margin).any() else None,
        "correct": int(np.sum(link == truth_link)),
        "plateau": len(link),
        "_point_error": point_error,
        "_rel_error": rel,
    }


def _pool_push(runs: list[PushRun], samples: dict[str, dict[str, list[np.ndarray]]],
               variants: Sequence[str]) -> dict[str, dict[str, Any]]:
    pooled: dict[str, dict[str, Any]] = {}
    for variant in variants:
        done = [r for r in runs if variant in r.metrics]
        correct = sum(r.reported[variant]["correct"] for r in done)
        plateau = sum(r.reported[variant]["plateau"] for r in done)
        point = np.concatenate(samples[variant]["point"]) if samples[variant]["point"] else \
            np.zeros(0)
        rel = np.concatenate(samples[variant]["rel"]) if samples[variant]["rel"] else np.zeros(0)
        quiet_n = sum(r.metrics[variant]["quiet_samples"] for r in done)
        quiet_ss = sum(r.metrics[variant]["quiet_samples"]
                       * (r.metrics[variant]["false_force_rms_n"] or 0.0) ** 2 for r in done)
        per_run_acc = [r.metrics[variant]["link_accuracy"] for r in done
                       if r.metrics[variant]["link_accuracy"] is not None]
        per_run_point = [r.metrics[variant]["point_err_median_m"] for r in done
                         if r.metrics[variant]["point_err_median_m"] is not None]
        per_run_rel = [r.metrics[variant]["force_rel_err_median"] for r in done
                       if r.metrics[variant]["force_rel_err_median"] is not None]
        pooled[variant] = {
            "runs": len(done),
            "plateau_samples": plateau,
            "link_accuracy": correct / plateau if plateau else None,
            "point_err_median_m": float(np.median(point)) if len(point) else None,
            "point_err_p90_m": float(np.percentile(point, 90)) if len(point) else None,
            "point_samples": len(point),
            "force_rel_err_median": float(np.median(rel)) if len(rel) else None,
            "force_rel_err_p90": float(np.percentile(rel, 90)) if len(rel) else None,
            "false_force_rms_n": math.sqrt(quiet_ss / quiet_n) if quiet_n else None,
            "quiet_samples": quiet_n,
            "runs_link_accuracy_min": min(per_run_acc) if per_run_acc else None,
            "runs_point_err_median_max_m": max(per_run_point) if per_run_point else None,
            "runs_force_rel_err_median_max": max(per_run_rel) if per_run_rel else None,
        }
    return pooled


# =========================================================================== campaigns
def run_push_campaign(robot: RobotModel, config: PushCampaignConfig, workdir: str | Path,
                      log: Log | None = None) -> PushCampaign:
    """Run a push campaign (module docstring); writes ``workdir/<name>/campaign.json``."""
    from virtualskin.data.sim import SimulationOptions, load_scenario

    say = log or (lambda line: None)
    root = Path(workdir) / config.name
    root.mkdir(parents=True, exist_ok=True)
    begin = time.perf_counter()
    runs: list[PushRun] = []
    skipped: list[str] = []
    samples: dict[str, dict[str, list[np.ndarray]]] = {
        v: {"point": [], "rel": []} for v in config.variants}
    draws = draw_pushes(robot, config)
    links = list(config.links or robot.search_links)
    rng = np.random.default_rng([config.seed, 1])
    for i, (link, magnitude, hold) in enumerate(draws):
        seed = config.seed * 1000 + i
        start = time.perf_counter()
        options = SimulationOptions(rate=config.rate, noise=config.noise,
                                    mismatch=config.mismatch, mismatch_seed=seed, seed=seed,
                                    overwrite=True)
        for _attempt in range(len(links)):
            run = PushRun(index=i, seed=seed, link=link, magnitude=magnitude, hold=hold)
            scenario = push_scenario(link, magnitude, hold, config.contact, config.ramp,
                                     config.start)
            try:
                result, dataset, metrics = _chain(robot, scenario, root / f"run-{i:03d}",
                                                  options, config.variants, config.geometry,
                                                  config.contact)
            except SimulationError as err:
                if "no surface point" not in str(err):
                    raise
                skipped.append(f"run {i}: {link}: {err}")
                say(f"  run {i}: {link} has no reachable point, drawing another link")
                link = links[int(rng.integers(len(links)))]
                continue
            break
        else:  # pragma: no cover - every link unreachable
            raise SimulationError("no searched link has a reachable surface point")
        episode = result.episodes[0]
        run.point_link = [float(x) for x in episode.point_link]
        run.force_world = [float(x) for x in episode.force_world]
        run.normal_link = [float(x) for x in episode.normal_link]
        run.fell = bool(result.fell)
        run.metrics = metrics
        run.dataset = str(dataset)
        for variant in config.variants:
            reported = _reported(dataset, variant, link)
            samples[variant]["point"].append(reported.pop("_point_error"))
            samples[variant]["rel"].append(reported.pop("_rel_error"))
            run.reported[variant] = reported
        run.seconds = time.perf_counter() - start
        runs.append(run)
        m = metrics[config.variants[0]]
        rep = run.reported[config.variants[0]]
        say(f"  run {i:2d} {link:26s} {magnitude:4.1f} N: link {_fmt(m['link_accuracy'])} "
            f"(-> {rep['link']} {rep['link_share']:.2f}) point "
            f"{_fmt(m['point_err_median_m'], 100)} cm force {_fmt(m['force_rel_err_median'], 100)}"
            f" % false {_fmt(m['false_force_rms_n'])} N  [{run.seconds:.0f} s]")

    stand: dict[str, dict[str, Any]] = {}
    if config.quiet_run:
        from dataclasses import replace

        seed = config.seed * 1000 + 999
        options = SimulationOptions(rate=config.rate, noise=config.noise,
                                    mismatch=config.mismatch, mismatch_seed=seed, seed=seed,
                                    overwrite=True)
        scenario = replace(load_scenario("stand"), duration=config.stand_duration)
        _, _, stand = _chain(robot, scenario, root / "stand", options, config.variants,
                             config.geometry, config.contact)
        say(f"  stand: false force {_fmt(stand[config.variants[0]]['false_force_rms_n'])} N")
    pooled = _pool_push(runs, samples, config.variants)
    for variant in config.variants:
        if variant in stand:
            pooled[variant]["stand_false_force_rms_n"] = stand[variant]["false_force_rms_n"]
    campaign = PushCampaign(config, runs, pooled, stand, skipped,
                            time.perf_counter() - begin)
    (root / "campaign.json").write_text(json.dumps(campaign.to_dict(), indent=1, default=float))
    return campaign


def run_dynamic_campaign(robot: RobotModel, config: DynamicCampaignConfig,
                         workdir: str | Path, log: Log | None = None) -> DynamicCampaign:
    """Run the ``dynamic`` scenario for ``config.runs`` seeds; writes ``campaign.json``."""
    from virtualskin.data.sim import SimulationOptions, load_scenario

    say = log or (lambda line: None)
    root = Path(workdir) / config.name
    root.mkdir(parents=True, exist_ok=True)
    begin = time.perf_counter()
    runs: list[DynamicRun] = []
    for i in range(config.runs):
        seed = config.seed * 1000 + i
        start = time.perf_counter()
        options = SimulationOptions(rate=config.rate, noise=config.noise,
                                    mismatch=config.mismatch, mismatch_seed=seed, seed=seed,
                                    duration=config.duration, overwrite=True)
        result, dataset, metrics = _chain(robot, load_scenario("dynamic"),
                                          root / f"run-{i:03d}", options, config.variants,
                                          config.geometry, config.contact)
        run = DynamicRun(seed=seed, metrics=metrics, fell=bool(result.fell),
                         seconds=time.perf_counter() - start, dataset=str(dataset))
        runs.append(run)
        say(f"  run {i}: " + "  ".join(
            f"{v} {_fmt(metrics[v]['force_mag_rms_err_n'])} N" for v in config.variants)
            + f"  dynamic/static {_fmt(run.ratio())}  [{run.seconds:.0f} s]")
    pooled: dict[str, dict[str, Any]] = {}
    for variant in config.variants:
        n = sum(r.metrics[variant]["plateau_samples"] for r in runs)
        ss = sum(r.metrics[variant]["plateau_samples"]
                 * (r.metrics[variant]["force_mag_rms_err_n"] or 0.0) ** 2 for r in runs)
        pooled[variant] = {
            "runs": len(runs), "plateau_samples": n,
            "force_mag_rms_err_n": math.sqrt(ss / n) if n else None,
            "force_rel_err_median_runs": [r.metrics[variant]["force_rel_err_median"]
                                          for r in runs],
            "link_accuracy_runs": [r.metrics[variant]["link_accuracy"] for r in runs],
            "point_err_median_m_runs": [r.metrics[variant]["point_err_median_m"]
                                        for r in runs],
            "false_force_rms_n_runs": [r.metrics[variant]["false_force_rms_n"] for r in runs],
        }
    campaign = DynamicCampaign(config, runs, pooled, time.perf_counter() - begin)
    (root / "campaign.json").write_text(json.dumps(campaign.to_dict(), indent=1, default=float))
    return campaign


# =========================================================================== checking
def check_push(campaign: PushCampaign, targets: PushTargets, variant: str = "dynamic"
               ) -> list[str]:
    """What in ``campaign``'s pooled metrics misses ``targets`` (empty: all met)."""
    p = campaign.pooled[variant]
    misses: list[str] = []

    def need(ok: bool, text: str) -> None:
        if not ok:
            misses.append(text)

    if targets.link_accuracy_min is not None:
        v = p["link_accuracy"]
        need(v is not None and v >= targets.link_accuracy_min,
             f"link accuracy {v} < {targets.link_accuracy_min}")
    if targets.point_err_median_max_m is not None:
        v = p["point_err_median_m"]
        need(v is not None and v <= targets.point_err_median_max_m,
             f"median point error {v} m > {targets.point_err_median_max_m} m")
    if targets.force_rel_err_median_max is not None:
        v = p["force_rel_err_median"]
        need(v is not None and v <= targets.force_rel_err_median_max,
             f"median relative force error {v} > {targets.force_rel_err_median_max}")
    if targets.false_force_rms_max_n is not None:
        for key in ("false_force_rms_n", "stand_false_force_rms_n"):
            if key in p:
                v = p[key]
                need(v is not None and v <= targets.false_force_rms_max_n,
                     f"{key} {v} N > {targets.false_force_rms_max_n} N")
    if any(r.fell for r in campaign.runs):
        misses.append("fell: runs " + ", ".join(str(r.index) for r in campaign.runs if r.fell))
    return misses


def failing_runs(campaign: PushCampaign, targets: PushTargets, variant: str = "dynamic"
                 ) -> list[PushRun]:
    """Runs whose own metrics miss a link, point or force target."""
    out = []
    for run in campaign.runs:
        m = run.metrics[variant]
        bad = False
        if targets.link_accuracy_min is not None:
            bad |= (m["link_accuracy"] or 0.0) < targets.link_accuracy_min
        if targets.point_err_median_max_m is not None:
            v = m["point_err_median_m"]
            bad |= v is None or v > targets.point_err_median_max_m
        if targets.force_rel_err_median_max is not None:
            v = m["force_rel_err_median"]
            bad |= v is None or v > targets.force_rel_err_median_max
        if targets.false_force_rms_max_n is not None:
            v = m["false_force_rms_n"]
            bad |= v is not None and v > targets.false_force_rms_max_n
        if bad or run.fell:
            out.append(run)
    return out


def check_dynamic(campaign: DynamicCampaign, targets: DynamicTargets | None = None
                  ) -> list[str]:
    """Whether the pooled dynamic/static RMS ratio meets ``targets.ratio_max``."""
    targets = targets or DynamicTargets()
    ratio = campaign.ratio()
    misses = []
    if ratio is None or ratio > targets.ratio_max:
        misses.append(f"dynamic/static force-magnitude RMS ratio {ratio} > {targets.ratio_max}")
    if any(r.fell for r in campaign.runs):
        misses.append("fell: seeds " + ", ".join(str(r.seed) for r in campaign.runs if r.fell))
    return misses


# =========================================================================== text
def _fmt(value: Any, scale: float = 1.0) -> str:
    if value is None:
        return "—"
    return f"{value * scale:.3g}"


def format_push(campaign: PushCampaign, targets: PushTargets | None = None,
                variant: str = "dynamic") -> str:
    """The pooled metrics, one line per run, and the failing runs in detail."""
    p = campaign.pooled[variant]
    c = campaign.config
    lines = [f"campaign {c.name}: {len(campaign.runs)} pushes, noise {c.noise}, mismatch "
             f"{c.mismatch}, geometry {c.geometry}, contact {c.contact}, rate {c.rate:g} Hz, "
             f"variant {variant}, {campaign.seconds:.0f} s",
             f"  link accuracy      {_fmt(p['link_accuracy'])}  (worst run "
             f"{_fmt(p['runs_link_accuracy_min'])}; {p['plateau_samples']} plateau samples)",
             f"  point error median {_fmt(p['point_err_median_m'], 100)} cm  (p90 "
             f"{_fmt(p['point_err_p90_m'], 100)} cm; worst run "
             f"{_fmt(p['runs_point_err_median_max_m'], 100)} cm)",
             f"  force error median {_fmt(p['force_rel_err_median'], 100)} %  (p90 "
             f"{_fmt(p['force_rel_err_p90'], 100)} %; worst run "
             f"{_fmt(p['runs_force_rel_err_median_max'], 100)} %)",
             f"  false force RMS    {_fmt(p['false_force_rms_n'])} N over "
             f"{p['quiet_samples']} quiet samples"
             + (f"; quiet standing {_fmt(p.get('stand_false_force_rms_n'))} N"
                if "stand_false_force_rms_n" in p else "")]
    lines.append("  run link                       F[N]  hold  acc   ->link (share)"
                 "                  point[cm] force[%] false[N]")
    for r in campaign.runs:
        m, rep = r.metrics[variant], r.reported[variant]
        lines.append(f"  {r.index:3d} {r.link:26s} {r.magnitude:4.1f} {r.hold:5.2f} "
                     f"{_fmt(m['link_accuracy']):5s} {rep['link'] or '∅':24s} "
                     f"({rep['link_share']:.2f}) {_fmt(m['point_err_median_m'], 100):8s} "
                     f"{_fmt(m['force_rel_err_median'], 100):8s} "
                     f"{_fmt(m['false_force_rms_n']):6s}" + ("  FELL" if r.fell else ""))
    if targets is not None:
        failing = failing_runs(campaign, targets, variant)
        lines.append(f"  failing runs: {len(failing)}")
        for r in failing:
            rep = r.reported[variant]
            m = r.metrics[variant]
            lines.append(
                f"   run {r.index} (seed {r.seed}): {r.magnitude:.1f} N on {r.link} at "
                f"p_link={np.round(r.point_link, 3).tolist()} dir={np.round(r.direction, 2).tolist()}"
                f" n_link={np.round(r.normal_link, 2).tolist()}")
            lines.append(
                f"     reported: {rep['link_shares']}; raw {rep['link_raw']} "
                f"({rep['link_raw_share']:.2f}); runner-up {rep['runner_up']} "
                f"({rep['runner_up_share']:.2f}), median margin "
                f"{_fmt(rep['margin_median_m'], 1000)} mm; point "
                f"{_fmt(m['point_err_median_m'], 100)} cm, force "
                f"{_fmt(m['force_rel_err_median'], 100)} %, direction "
                f"{_fmt(m['direction_err_median_deg'])}°")
        misses = check_push(campaign, targets, variant)
        lines.append("  targets: " + ("all met" if not misses else "MISSED: " + "; ".join(misses)))
    return "\n".join(lines)


def format_dynamic(campaign: DynamicCampaign, targets: DynamicTargets | None = None) -> str:
    c = campaign.config
    lines = [f"campaign {c.name}: scenario dynamic, {len(campaign.runs)} seeds, noise "
             f"{c.noise}, mismatch {c.mismatch}, {campaign.seconds:.0f} s",
             "  variant   |F| RMS err [N]  per seed"]
    for variant in c.variants:
        lines.append(f"  {variant:9s} {_fmt(campaign.pooled[variant]['force_mag_rms_err_n']):14s}"
                     "  " + " ".join(_fmt(r.metrics[variant]['force_mag_rms_err_n'])
                                     for r in campaign.runs))
    lines.append(f"  dynamic/static {_fmt(campaign.ratio())} (per seed "
                 + " ".join(_fmt(r.ratio()) for r in campaign.runs) + ")")
    if "momentum" in c.variants:
        lines.append(f"  momentum/static {_fmt(campaign.ratio('momentum'))}")
    misses = check_dynamic(campaign, targets)
    lines.append("  targets: " + ("all met" if not misses else "MISSED: " + "; ".join(misses)))
    return "\n".join(lines)
