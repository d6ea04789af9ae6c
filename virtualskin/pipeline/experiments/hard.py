"""The hard localization campaign: every searched link in turn, small forces, episode accuracy per link.

``run_hard_campaign(config, workdir)`` simulates, for each seed of ``config.seeds``, one
sweep log of the campaign's kind (``KINDS``): ``stand``, a 10 N push on every searched link
in turn while standing; ``motion``, a 15 N pull on every searched link in turn during the
``dynamic`` scenario's squats and yaw, in logs of four links (``HardKind.group``: the whole
sweep in one moving log falls). Each log goes through the one chain
(``experiments.chain.run_chain``) for every variant of ``config.variants``; the sensors are
``config.noise`` with ``config.ideal_sensors`` exact (``vskin simulate --ideal-sensor``), the
simulated robot's masses off by ``config.mismatch`` with the seed as its mismatch seed.

Scores are ``vskin evaluate``'s, read from each dataset's ``metrics-<label>.json``, never
recomputed: its ``episodes`` (an episode per contact, its majority link on the plateau,
strict and set) and ``reliability`` bins, and its plateau medians ``point_err_median_m`` and
``force_rel_err_median``. Pooled over the seeds (``HardVariant``): episode accuracy strict
and set and the ambiguous share over all episodes, the share whose majority link is the
truth link whether reported ambiguous or not (``majority``: the score of issue 16's first
table, from the same per-episode rows), strict accuracy per truth link, the share of
plateau samples right (``link_accuracy`` weighted by ``plateau_samples``), the point and
force medians as the median of the per-log medians (one log per seed: its own), and the
reliability table with each bin's events and right ones summed. ``check_hard``
lists the issue's bars (``HardBars``) a result misses; ``format_hard`` renders markdown
tables. Everything lives in ``workdir/<name>/`` (one folder per log, ``seed-<seed>/`` or
``seed-<seed>-part<k>/``); ``campaign.json`` records the result (written atomically). A log
whose ``stamp.json`` matches what would be simulated is reused (``reuse``): the estimator
runs again on it.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from virtualskin.data.sim import Scenario, SimulationOptions
from virtualskin.data.sim.scenarios import Sweep, builtin_scenario
from virtualskin.data.sim.sensors import IDEAL_SENSORS
from virtualskin.errors import PipelineError
from virtualskin.files import atomic_write_text
from virtualskin.models.robot import RobotModel
from virtualskin.pipeline.experiments.chain import Estimation, run_chain, scalar_metrics

Progress = Callable[[str], None]

CAMPAIGN_FILE = "campaign.json"
"""The result of a campaign in ``workdir/<name>/``."""


# =========================================================================== configuration
@dataclass(frozen=True)
class HardKind:
    """One kind of hard campaign: a force of ``magnitude`` [N] in ``direction`` (``push`` or
    ``pull``, also the estimator's ``contact``) held ``hold`` [s] on every searched link in
    turn; ``moving``: during the ``dynamic`` scenario's squat-and-yaw motion (else standing)."""

    magnitude: float
    direction: str
    hold: float
    moving: bool
    description: str
    group: int = 0
    """Links per log (0: every link in one log). The ``motion`` sweep in one log falls (the
    robot went down at 54.7 s and 55.8 s on seeds 301 and 302, in the 12th pull), while each
    link alone and every group of four stands, so a moving seed is several logs."""


KINDS: dict[str, HardKind] = {
    "stand": HardKind(10.0, "push", 2.0, False,
                      "10 N push on every searched link in turn, standing"),
    "motion": HardKind(15.0, "pull", 2.0, True,
                       "15 N pull on every searched link in turn during the squat-and-yaw "
                       "motion", group=4),
}
"""The campaigns of issue 16, "Deliver" 5."""


@dataclass(frozen=True)
class HardCampaignConfig:
    """One hard campaign.

    ``kind``: a key of ``KINDS``; ``seeds``: one sweep log per seed (its sensor noise, the
    drawn points and directions, and its simulated robot: the seed is the mismatch seed);
    ``noise``: ``ideal`` or ``realistic``; ``ideal_sensors``: sensors kept exact (keys of
    ``data.sim.sensors.IDEAL_SENSORS``); ``mismatch``: relative std of the simulated masses;
    ``geometry``: ``ellipsoid`` or ``mesh``; ``variants``: estimator variants; ``rate`` [Hz]:
    log rate; ``links``: the links swept (empty: the robot's searched links); ``hold``,
    ``ramp``, ``gap`` [s] of each force (None: the kind's and ``data.sim.scenarios.Sweep``'s).
    ``name``: the folder in the workdir ("" : ``hard-<kind>``, with ``-ideal-<sensors>``).
    """

    kind: str = "stand"
    seeds: tuple[int, ...] = (201,)
    noise: str = "realistic"
    ideal_sensors: tuple[str, ...] = ()
    mismatch: float = 0.05
    geometry: str = "ellipsoid"
    variants: tuple[str, ...] = ("dynamic",)
    rate: float = 1000.0
    links: tuple[str, ...] = ()
    hold: float | None = None
    ramp: float | None = None
    gap: float | None = None
    name: str = ""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise PipelineError(f"unknown hard campaign kind '{self.kind}'; kinds: "
                                + ", ".join(KINDS))
        if not self.seeds:
            raise PipelineError("a hard campaign needs at least one seed")
        unknown = [s for s in self.ideal_sensors if s not in IDEAL_SENSORS]
        if unknown:
            raise PipelineError(f"unknown ideal sensor '{unknown[0]}'; sensors: "
                                + ", ".join(IDEAL_SENSORS))
        if not self.variants:
            raise PipelineError("a hard campaign needs at least one variant")
        for key in ("hold", "ramp", "gap"):
            value = getattr(self, key)
            if value is not None and not (math.isfinite(value) and value >= 0.0):
                raise PipelineError(f"{key} must be finite and ≥ 0 s, got {value}")

    @property
    def exact(self) -> tuple[str, ...]:
        """``ideal_sensors`` once each, in the order of ``IDEAL_SENSORS``."""
        return tuple(s for s in IDEAL_SENSORS if s in self.ideal_sensors)

    @property
    def folder(self) -> str:
        """The campaign's folder name in the workdir."""
        if self.name:
            return self.name
        return f"hard-{self.kind}" + ("-ideal-" + "+".join(self.exact) if self.exact else "")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class HardBars:
    """The bars of issue 16 on a hard campaign (None: not checked)."""

    episode_strict_min: float | None = 0.9
    point_err_median_max_m: float | None = 0.03
    force_rel_err_median_max: float | None = 0.10


def link_groups(config: HardCampaignConfig, robot: RobotModel) -> list[tuple[str, ...]]:
    """The links of each log of one seed: ``config.links`` (empty: the robot's searched
    links) in groups of the kind's ``group`` (one group when it is 0)."""
    links = tuple(config.links) or tuple(robot.search_links)
    size = KINDS[config.kind].group or len(links)
    return [links[k: k + size] for k in range(0, len(links), size)]


def hard_scenario(config: HardCampaignConfig, links: Sequence[str] | None = None) -> Scenario:
    """The sweep ``Scenario`` of ``config``: the kind's force on every link of ``links``
    (None: ``config.links``) in turn, with the ``dynamic`` scenario's motion for a moving
    kind."""
    kind = KINDS[config.kind]
    sweep = Sweep(links=tuple(config.links if links is None else links),
                  magnitude=kind.magnitude,
                  direction=kind.direction, hold=kind.hold if config.hold is None else config.hold)
    if config.ramp is not None:
        sweep = replace(sweep, ramp=config.ramp)
    if config.gap is not None:
        sweep = replace(sweep, gap=config.gap)
    scenario = Scenario(f"hard-{config.kind}", sweep=sweep, description=kind.description)
    if kind.moving:
        scenario = replace(scenario, motion=builtin_scenario("dynamic").motion)
    return scenario


def simulation_options(config: HardCampaignConfig, seed: int) -> SimulationOptions:
    """The simulation options of ``seed``'s log (the seed is also the mismatch seed)."""
    return SimulationOptions(rate=config.rate, noise=config.noise, ideal_sensors=config.exact,
                             mismatch=config.mismatch, mismatch_seed=seed, seed=seed,
                             overwrite=True)


# =========================================================================== results
@dataclass
class HardRun:
    """One seed's log: where its dataset is, whether it was ``reused`` or the robot ``fell``,
    the wall time [s], and per variant the scalar metrics of ``vskin evaluate``."""

    seed: int
    dataset: str
    reused: bool
    fell: bool
    seconds: float
    metrics: dict[str, dict[str, Any]] = field(default_factory=dict)
    part: int = 0
    """Which log of the seed (``HardKind.group``): 0 when the seed is one log."""


@dataclass
class HardVariant:
    """One variant pooled over the seeds (module docstring). ``majority``: the share of
    episodes whose ``link`` is the truth link, ambiguous or not. ``per_link``: truth link →
    ``{"right", "total", "strict"}``; ``reliability``: the summed bins; ``rows``: every
    episode of ``metrics["episodes"]["per_episode"]`` with its ``seed``."""

    episodes: int
    strict: float | None
    set: float | None
    ambiguous_share: float | None
    majority: float | None
    plateau_right: float | None
    point_err_median_m: float | None
    force_rel_err_median: float | None
    per_link: dict[str, dict[str, Any]]
    reliability: list[dict[str, Any]]
    rows: list[dict[str, Any]]


@dataclass
class HardCampaign:
    """A hard campaign's config, runs, pooled results per variant and wall time [s]."""

    config: HardCampaignConfig
    runs: list[HardRun]
    variants: dict[str, HardVariant]
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"config": self.config.to_dict(), "seconds": self.seconds,
                "runs": [asdict(r) for r in self.runs],
                "variants": {k: asdict(v) for k, v in self.variants.items()}}


# =========================================================================== pooling
def _median(values: Sequence[float | None]) -> float | None:
    finite = [float(v) for v in values if v is not None and math.isfinite(v)]
    return float(np.median(finite)) if finite else None


def pool_reliability(tables: Sequence[Sequence[Mapping[str, Any]]]) -> list[dict[str, Any]]:
    """The reliability bins of several datasets summed: events and right per bin, the
    fraction right, and the events-weighted mean probability (None when a bin is empty)."""
    if not tables:
        return []
    edges = [(b["low"], b["high"]) for b in tables[0]]
    for table in tables[1:]:
        if [(b["low"], b["high"]) for b in table] != edges:
            raise PipelineError("reliability tables with different bins cannot be pooled")
    pooled = []
    for k, (low, high) in enumerate(edges):
        events = sum(int(t[k]["events"]) for t in tables)
        right = sum(int(t[k]["right"]) for t in tables)
        weighted = sum(int(t[k]["events"]) * float(t[k]["mean_probability"])
                       for t in tables if t[k]["events"])
        pooled.append({"low": low, "high": high, "events": events, "right": right,
                       "fraction": right / events if events else None,
                       "mean_probability": weighted / events if events else None})
    return pooled


def pool_variant(metrics: Mapping[int | str, Mapping[str, Any]]) -> HardVariant:
    """Pool one variant's ``vskin evaluate`` metrics by seed (``metrics[seed]``, each with
    ``episodes`` and ``reliability``) into a ``HardVariant``."""
    missing = [seed for seed, m in metrics.items()
               if "episodes" not in m or "reliability" not in m]
    if missing:
        raise PipelineError("the metrics of seed " + ", ".join(map(str, missing)) + " have "
                            "no 'episodes' or 'reliability' (evaluate them again with this "
                            "version of virtualskin)")
    rows = [{"seed": seed, **row} for seed, m in metrics.items()
            for row in m["episodes"]["per_episode"]]
    n = len(rows)

    def share(key: str) -> float | None:
        return float(np.mean([bool(r[key]) for r in rows])) if n else None

    per_link: dict[str, dict[str, Any]] = {}
    for row in rows:
        entry = per_link.setdefault(row["truth_link"], {"right": 0, "total": 0})
        entry["right"] += int(bool(row["right_strict"]))
        entry["total"] += 1
    for entry in per_link.values():
        entry["strict"] = entry["right"] / entry["total"]
    samples = sum(int(m.get("plateau_samples") or 0) for m in metrics.values())
    right = sum(int(m.get("plateau_samples") or 0) * float(m["link_accuracy"])
                for m in metrics.values() if m.get("link_accuracy") is not None)
    return HardVariant(
        episodes=n, strict=share("right_strict"), set=share("right_set"),
        ambiguous_share=share("ambiguous"),
        majority=float(np.mean([r["link"] == r["truth_link"] for r in rows])) if n else None,
        plateau_right=right / samples if samples else None,
        point_err_median_m=_median([m.get("point_err_median_m") for m in metrics.values()]),
        force_rel_err_median=_median([m.get("force_rel_err_median")
                                      for m in metrics.values()]),
        per_link=per_link,
        reliability=pool_reliability([m["reliability"] for m in metrics.values()]),
        rows=rows)


# =========================================================================== campaign
def run_hard_campaign(config: HardCampaignConfig, workdir: str | Path,
                      progress: Progress | None = None, *, robot: RobotModel | None = None,
                      reuse: bool = True) -> HardCampaign:
    """Run ``config`` (module docstring) in ``workdir/<config.folder>/`` and write its
    ``campaign.json``. ``progress``: one line per seed (None: silent); ``robot``: the robot
    (None: ``g1``, the robot of the issue's bars); ``reuse``: keep a seed's log and dataset
    when its ``stamp.json`` matches (the estimate and evaluation run again)."""
    say = progress or (lambda line: None)
    robot = robot or RobotModel.load("g1")
    root = Path(workdir) / config.folder
    root.mkdir(parents=True, exist_ok=True)
    begin = time.perf_counter()
    groups = link_groups(config, robot)
    contact = KINDS[config.kind].direction
    estimation = Estimation(tuple(config.variants), None,
                            (("geometry", config.geometry), ("contact", contact)))
    runs: list[HardRun] = []
    by_variant: dict[str, dict[int | str, dict[str, Any]]] = {v: {} for v in config.variants}
    for seed in config.seeds:
        for part, links in enumerate(groups):
            start = time.perf_counter()
            folder = f"seed-{seed}" if len(groups) == 1 else f"seed-{seed}-part{part}"
            key: int | str = seed if len(groups) == 1 else f"{seed}.{part}"
            chain = run_chain(robot, hard_scenario(config, links), root / folder,
                              simulation_options(config, seed), [estimation], reuse=reuse)
            run = HardRun(seed=seed, dataset=str(chain.dataset), reused=chain.reused,
                          fell=chain.fell, seconds=time.perf_counter() - start, part=part)
            for variant in config.variants:
                metrics = chain.metrics[variant]
                by_variant[variant][key] = metrics
                run.metrics[variant] = scalar_metrics(metrics)
            runs.append(run)
            first = by_variant[config.variants[0]][key]
            say(f"  seed {key}: {config.variants[0]} episodes "
                f"{_count(first['episodes'])}, point {_fmt(first['point_err_median_m'], 100)} "
                f"cm, force {_fmt(first['force_rel_err_median'], 100)} %"
                + (" (log reused)" if chain.reused else "") + (" FELL" if chain.fell else "")
                + f"  [{run.seconds:.0f} s]")
    variants = {v: pool_variant(by_variant[v]) for v in config.variants}
    campaign = HardCampaign(config, runs, variants, time.perf_counter() - begin)
    atomic_write_text(root / CAMPAIGN_FILE, json.dumps(campaign.to_dict(), indent=1,
                                                        default=float))
    return campaign


def check_hard(campaign: HardCampaign, bars: HardBars | None = None,
               variant: str = "dynamic") -> list[str]:
    """What of ``bars`` the pooled ``variant`` misses (empty: every bar holds)."""
    bars = bars or HardBars()
    p = campaign.variants[variant]
    misses: list[str] = []

    def at_most(value: float | None, bound: float | None, what: str) -> None:
        if bound is not None and (value is None or value > bound):
            misses.append(f"{what} {value} > {bound}")

    if bars.episode_strict_min is not None and (p.strict is None
                                                or p.strict < bars.episode_strict_min):
        misses.append(f"episode strict accuracy {p.strict} < {bars.episode_strict_min}")
    at_most(p.point_err_median_m, bars.point_err_median_max_m, "median point error [m]")
    at_most(p.force_rel_err_median, bars.force_rel_err_median_max, "median force error")
    fell = [r.seed for r in campaign.runs if r.fell]
    if fell:
        misses.append("fell: seeds " + ", ".join(map(str, fell)))
    return misses


# =========================================================================== text
def _fmt(value: Any, scale: float = 1.0, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    return f"{value * scale:.{digits}g}"


def _count(episodes: Mapping[str, Any]) -> str:
    rows = episodes["per_episode"]
    return f"{sum(bool(r['right_strict']) for r in rows)}/{len(rows)}"


def format_hard(campaign: HardCampaign, bars: HardBars | None = None) -> str:
    """Markdown: the pooled bars per variant, episodes right per link, the reliability bins."""
    c = campaign.config
    exact = ", ".join(c.exact) or "none"
    lines = [f"Hard campaign `{c.kind}` ({KINDS[c.kind].description}): seeds "
             + ", ".join(map(str, c.seeds)) + f"; noise {c.noise}, ideal sensors: {exact}; "
             f"mismatch {c.mismatch:g}; geometry {c.geometry}; {c.rate:g} Hz; "
             f"{campaign.seconds:.0f} s", "",
             "| variant | episodes right (strict) | set | ambiguous | majority link right "
             "| plateau samples right | point (median) | force (median) |",
             "|---|---|---|---|---|---|---|---|"]
    for name, v in campaign.variants.items():
        right = sum(bool(r["right_strict"]) for r in v.rows)
        lines.append(f"| {name} | {right} / {v.episodes} ({_fmt(v.strict, 100)} %) | "
                     f"{_fmt(v.set, 100)} % | {_fmt(v.ambiguous_share, 100)} % | "
                     f"{_fmt(v.majority, 100)} % | "
                     f"{_fmt(v.plateau_right, 1, 2)} | {_fmt(v.point_err_median_m, 100, 2)} cm | "
                     f"{_fmt(v.force_rel_err_median, 100, 2)} % |")
    names = list(campaign.variants)
    links = list(dict.fromkeys(link for v in campaign.variants.values() for link in v.per_link))
    lines += ["", "| link | " + " | ".join(names) + " |",
              "|---|" + "---|" * len(names)]
    for link in links:
        cells = []
        for v in campaign.variants.values():
            entry = v.per_link.get(link)
            cells.append(f"{entry['right']} / {entry['total']}" if entry else "—")
        lines.append(f"| {link} | " + " | ".join(cells) + " |")
    for name, v in campaign.variants.items():
        lines += ["", f"Reliability ({name}): events by stated link probability", "",
                  "| probability | events | right | fraction right | mean probability |",
                  "|---|---|---|---|---|"]
        for b in v.reliability:
            close = "]" if b["high"] >= 1.0 else ")"
            lines.append(f"| [{b['low']:.1f}, {b['high']:.1f}{close} | {b['events']} | "
                         f"{b['right']} | "
                         f"{_fmt(b['fraction'], 1, 2)} | {_fmt(b['mean_probability'], 1, 2)} |")
    if bars is not None:
        for name in names:
            misses = check_hard(campaign, bars, name)
            lines += ["", f"Bars ({name}): " + ("all hold" if not misses
                                                 else "MISSED: " + "; ".join(misses))]
    return "\n".join(lines)
