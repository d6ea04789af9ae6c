"""The several-contacts campaign (issue 17): two-hands accuracy, and no phantom contacts on single pushes.

Two checks, each in its own folder of ``workdir``:

- ``run_two_hands(config, workdir)`` simulates the built-in ``two-hands`` scenario (both
  forearms pushed at once, then the torso pushed while a forearm is pulled) for every seed
  of ``config.seeds`` (``config.noise`` sensors, the simulated masses off by
  ``config.mismatch`` with the seed as its mismatch seed) and runs the one chain
  (``experiments.chain.run_chain``) on it for every variant of ``config.variants`` at the
  estimator's defaults (``contacts.max_contacts`` 2). Pooled over the seeds
  (``TwoHandsVariant``): the two-contact episodes with both links right (the rows of every
  log's ``metrics["contacts"]["multi_episodes"]["per_episode"]``), the share of plateau
  samples with the number of contacts right, the median force and point errors per matched
  contact (the median of the per-log medians), and the phantom share.
- ``run_no_phantoms(config, workdir)`` takes single-push datasets by path (the hard
  campaigns' logs, ``experiments.hard``), copies each (``meta.json`` and
  ``signals.parquet``: nothing is written into the given dataset) into the workdir and
  estimates every variant twice on the copy: at the defaults (label ``<variant>``) and with
  ``max_contacts = 1`` forced (label ``<variant>-k1``). Pooled over the datasets
  (``PhantomVariant``): the phantom share (single-contact plateau samples with ≥ 2
  estimated contacts) and the single-contact episode accuracy, strict and majority
  (``hard.pool_variant``), of both labels and their difference.

Scores are ``vskin evaluate``'s, read from ``metrics-<label>.json``, never recomputed. A
share of samples pooled over logs is weighted by each log's number of those samples
(``SHARE_SAMPLES``).
``check_two_hands`` and ``check_no_phantoms`` list the issue's bars (``ContactsBars``) a
result misses; ``format_two_hands`` and ``format_no_phantoms`` render markdown.

Outputs: ``workdir/<name>/`` is a new or empty folder, or one a campaign of this module
wrote (``CAMPAIGN_MARKER``: its ``campaign.json`` carries ``CAMPAIGN_FORMAT``; it is
written first, marked unfinished, then replaced atomically by the result). A two-hands log
whose ``stamp.json`` matches what would be simulated is reused; a copied dataset whose
checksum matches its source is reused (the estimator runs again on it, from its cache).
``python -m virtualskin.pipeline.experiments.contacts two-hands|no-phantoms ...`` runs one
check and prints its tables.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shutil
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from virtualskin.data.schema import check_label
from virtualskin.data.sim import SimulationOptions
from virtualskin.data.sim.scenarios import builtin_scenario
from virtualskin.errors import PipelineError, VirtualSkinError
from virtualskin.files import (
    Marker,
    atomic_write_text,
    check_output,
    filesystem_error,
    move_into_place,
    read_json_file,
    temp_dir,
)
from virtualskin.models.robot import RobotModel
from virtualskin.pipeline.estimate import VARIANTS, EstimateParams, estimate, make_params
from virtualskin.pipeline.evaluate import evaluate_dataset
from virtualskin.pipeline.experiments.chain import Estimation, run_chain, scalar_metrics
from virtualskin.pipeline.experiments.hard import KINDS, pool_variant

Progress = Callable[[str], None]

CAMPAIGN_FILE = "campaign.json"
"""The result of a check in ``workdir/<name>/``."""
CAMPAIGN_FORMAT = "virtualskin-contacts-campaign"
"""The ``format`` of a ``campaign.json`` this module wrote (the marker of its folder)."""
SINGLE_SUFFIX = "-k1"
"""The label suffix of the estimate with ``max_contacts = 1`` forced (``run_no_phantoms``)."""
CONTACT_CHOICES = ("auto", "push", "pull")
"""``PhantomConfig.contact``: the estimator's contact direction, or ``auto`` (module doc)."""
DATASET_FILES = ("meta.json", "signals.parquet")
"""What ``run_no_phantoms`` copies of a given dataset."""


def _is_campaign_folder(path: Path) -> bool:
    """A folder (not a link) that is empty or holds this module's ``campaign.json``."""
    if path.is_symlink() or not path.is_dir():
        return False
    if not any(path.iterdir()):
        return True
    record = read_json_file(path / CAMPAIGN_FILE)
    return isinstance(record, dict) and record.get("format") == CAMPAIGN_FORMAT


CAMPAIGN_MARKER = Marker("contacts campaign folder",
                         f'campaign.json with "format": "{CAMPAIGN_FORMAT}", or empty',
                         _is_campaign_folder)
"""Where a check writes: a new or empty folder, or one a check of this module wrote."""


# =========================================================================== configuration
@dataclass(frozen=True)
class ContactsBars:
    """The bars of issue 17 (None: not checked): on ``two-hands``, the share of two-contact
    episodes with both links right, the median force error per matched contact and the
    share of plateau samples with the number of contacts right; on single pushes, the
    phantom share and the largest drop [share] of the single-contact episode accuracy
    (strict and majority) from ``max_contacts = 1`` to the default."""

    both_right_min: float | None = 0.8
    force_rel_err_median_max: float | None = 0.20
    count_right_min: float | None = 0.9
    phantom_max: float | None = 0.03
    episode_drop_max: float | None = 0.02


@dataclass(frozen=True)
class TwoHandsConfig:
    """The two-hands check: ``seeds`` (one log each: its sensor noise and its simulated
    robot), ``noise`` (``ideal`` or ``realistic``), ``mismatch`` (relative std of the
    simulated masses), ``variants`` (estimator variants, at their defaults), ``rate`` [Hz]
    of the log, ``scenario`` (a built-in scenario), ``name`` (the folder in the workdir)."""

    seeds: tuple[int, ...] = (401, 402)
    noise: str = "realistic"
    mismatch: float = 0.05
    variants: tuple[str, ...] = ("fused", "dynamic")
    rate: float = 1000.0
    scenario: str = "two-hands"
    name: str = "two-hands"

    def __post_init__(self) -> None:
        if not self.seeds:
            raise PipelineError("the two-hands check needs at least one seed")
        _check_variants(self.variants)
        if not (math.isfinite(self.mismatch) and self.mismatch >= 0.0):
            raise PipelineError(f"mismatch must be finite and ≥ 0, got {self.mismatch}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class PhantomConfig:
    """The no-phantoms check: ``datasets`` (paths of single-push datasets with truth),
    ``variants``, ``contact`` (``push``, ``pull``, or ``auto``: the direction of the hard
    campaign kind named by the ``stamp.json`` of the dataset's run folder, else ``push``),
    ``geometry`` of the searched links, ``name`` (the folder in the workdir)."""

    datasets: tuple[str, ...]
    variants: tuple[str, ...] = ("fused",)
    contact: str = "auto"
    geometry: str = "ellipsoid"
    name: str = "no-phantoms"

    def __post_init__(self) -> None:
        if not self.datasets:
            raise PipelineError("the no-phantoms check needs at least one dataset")
        _check_variants(self.variants)
        if self.contact not in CONTACT_CHOICES:
            raise PipelineError(f"unknown contact '{self.contact}'; choices: "
                                + ", ".join(CONTACT_CHOICES))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _check_variants(variants: Sequence[str]) -> None:
    if not variants:
        raise PipelineError("a contacts check needs at least one variant")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise PipelineError(f"unknown variant '{unknown[0]}'; variants: " + ", ".join(VARIANTS))


def two_hands_options(config: TwoHandsConfig, seed: int) -> SimulationOptions:
    """The simulation options of ``seed``'s log (the seed is also the mismatch seed)."""
    return SimulationOptions(rate=config.rate, noise=config.noise, mismatch=config.mismatch,
                             mismatch_seed=seed, seed=seed, overwrite=True)


def single_contact_params(params: EstimateParams) -> EstimateParams:
    """``params`` with the contacts stage held to one contact (``max_contacts = 1``)."""
    return replace(params, contacts=replace(params.contacts, max_contacts=1))


def contact_of(dataset: str | Path, contact: str = "auto") -> str:
    """The estimator's contact direction for ``dataset``: ``contact`` itself unless
    ``auto``; then the direction of the hard campaign kind (``hard.KINDS``) that the
    ``stamp.json`` beside the dataset names (``scenario`` ``hard-<kind>``), else ``push``."""
    if contact != "auto":
        return contact
    try:
        stamp = read_json_file(Path(dataset).parent / "stamp.json")
    except (OSError, ValueError):
        return "push"
    scenario = str(stamp.get("scenario", "")) if isinstance(stamp, dict) else ""
    kind = KINDS.get(scenario.removeprefix("hard-"))
    return kind.direction if kind is not None else "push"


# =========================================================================== results
@dataclass
class ContactsRun:
    """One log: its ``key`` (the seed, or the dataset's folder name), where its dataset is,
    whether it was ``reused`` or the robot ``fell``, the wall time [s], and per label the
    scalar metrics of ``vskin evaluate`` with its ``contacts`` entry (without episode rows)."""

    key: str
    dataset: str
    reused: bool
    fell: bool
    seconds: float
    metrics: dict[str, dict[str, Any]] = field(default_factory=dict)


@dataclass
class TwoHandsVariant:
    """One variant pooled over the two-hands logs (module docstring). ``rows``: every
    two-contact episode of ``metrics["contacts"]["multi_episodes"]["per_episode"]`` with
    its log's ``key``."""

    multi_episodes: int
    both_right: float | None
    count_right: float | None
    phantom: float | None
    force_rel_err_median: float | None
    point_err_median_m: float | None
    single_strict: float | None
    rows: list[dict[str, Any]]


@dataclass
class PhantomVariant:
    """One variant pooled over the single-push datasets: the phantom share at the defaults
    (and with ``max_contacts = 1``: 0 unless the stage ignores it), the single-contact
    episode accuracy strict and majority of both, and the drops ``k1 − default``."""

    episodes: int
    phantom: float | None
    phantom_k1: float | None
    strict: float | None
    strict_k1: float | None
    majority: float | None
    majority_k1: float | None

    @property
    def strict_drop(self) -> float | None:
        return _difference(self.strict_k1, self.strict)

    @property
    def majority_drop(self) -> float | None:
        return _difference(self.majority_k1, self.majority)


@dataclass
class ContactsCampaign:
    """One check's ``kind`` (``two-hands`` or ``no-phantoms``), config, runs, pooled
    variants (``TwoHandsVariant`` or ``PhantomVariant``) and wall time [s]."""

    kind: str
    config: TwoHandsConfig | PhantomConfig
    runs: list[ContactsRun]
    variants: dict[str, Any]
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        variants = {}
        for name, v in self.variants.items():
            entry = asdict(v)
            if isinstance(v, PhantomVariant):
                entry.update(strict_drop=v.strict_drop, majority_drop=v.majority_drop)
            variants[name] = entry
        return {"format": CAMPAIGN_FORMAT, "kind": self.kind, "done": True,
                "config": self.config.to_dict(), "seconds": self.seconds,
                "runs": [asdict(r) for r in self.runs], "variants": variants}


def _difference(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else a - b


# =========================================================================== pooling
def _median(values: Sequence[float | None]) -> float | None:
    finite = [float(v) for v in values if v is not None and math.isfinite(v)]
    return float(np.median(finite)) if finite else None


def _contacts(metrics: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    entry = metrics.get("contacts")
    if not isinstance(entry, Mapping):
        raise PipelineError(f"the metrics of {key} have no 'contacts' entry (evaluate them "
                            "again with this version of virtualskin)")
    return entry


SHARE_SAMPLES = {"count_right": "plateau_samples", "phantom": "single_samples"}
"""The samples each share of ``metrics["contacts"]`` is taken over (its pooling weight)."""


def weighted_share(metrics: Mapping[str, Mapping[str, Any]], name: str) -> float | None:
    """``metrics[key]["contacts"][name]`` (a share of samples: ``SHARE_SAMPLES``) pooled
    over the logs, each weighted by its number of those samples (a log with none, or whose
    share is None, does not count)."""
    total = weight = 0.0
    for key, m in metrics.items():
        entry = _contacts(m, str(key))
        value = entry.get(name)
        samples = float(entry.get(SHARE_SAMPLES[name]) or 0)
        if value is None or samples <= 0 or not math.isfinite(float(value)):
            continue
        total += samples * float(value)
        weight += samples
    return total / weight if weight > 0 else None


def pool_two_hands(metrics: Mapping[str, Mapping[str, Any]]) -> TwoHandsVariant:
    """Pool one variant's ``vskin evaluate`` metrics by log key (each with ``contacts``)
    into a ``TwoHandsVariant``."""
    rows = [{"key": key, **row} for key, m in metrics.items()
            for row in _contacts(m, str(key))["multi_episodes"]["per_episode"]]
    single = [bool(r["right_strict"]) for m in metrics.values()
              for r in m.get("episodes", {}).get("per_episode", [])]
    return TwoHandsVariant(
        multi_episodes=len(rows),
        both_right=float(np.mean([bool(r["right"]) for r in rows])) if rows else None,
        count_right=weighted_share(metrics, "count_right"),
        phantom=weighted_share(metrics, "phantom"),
        force_rel_err_median=_median([_contacts(m, str(k)).get("force_rel_err_median")
                                      for k, m in metrics.items()]),
        point_err_median_m=_median([_contacts(m, str(k)).get("point_err_median_m")
                                    for k, m in metrics.items()]),
        single_strict=float(np.mean(single)) if single else None,
        rows=rows)


def pool_no_phantoms(default: Mapping[str, Mapping[str, Any]],
                     single: Mapping[str, Mapping[str, Any]]) -> PhantomVariant:
    """Pool one variant's metrics by dataset key at the defaults (``default``) and with
    ``max_contacts = 1`` (``single``, the same keys) into a ``PhantomVariant``."""
    if set(default) != set(single):
        raise PipelineError("the default and single-contact metrics cover different datasets")
    by_default: dict[int | str, Mapping[str, Any]] = {k: m for k, m in default.items()}
    by_single: dict[int | str, Mapping[str, Any]] = {k: m for k, m in single.items()}
    a, b = pool_variant(by_default), pool_variant(by_single)
    return PhantomVariant(episodes=a.episodes,
                          phantom=weighted_share(default, "phantom"),
                          phantom_k1=weighted_share(single, "phantom"),
                          strict=a.strict, strict_k1=b.strict,
                          majority=a.majority, majority_k1=b.majority)


def _brief(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """The scalar metrics with the ``contacts`` entry less its episode rows."""
    out = scalar_metrics(metrics)
    entry = metrics.get("contacts")
    if isinstance(entry, Mapping):
        brief = {k: v for k, v in entry.items() if k != "multi_episodes"}
        multi = entry.get("multi_episodes")
        if isinstance(multi, Mapping):
            brief["multi_episodes"] = {k: v for k, v in multi.items() if k != "per_episode"}
        out["contacts"] = brief
    return out


# =========================================================================== bars
def _at_least(misses: list[str], value: float | None, bound: float | None, what: str) -> None:
    if bound is not None and (value is None or value < bound):
        misses.append(f"{what} {_fmt(value)} < {bound:g}")


def _at_most(misses: list[str], value: float | None, bound: float | None, what: str) -> None:
    if bound is not None and (value is None or value > bound):
        misses.append(f"{what} {_fmt(value)} > {bound:g}")


def check_two_hands(campaign: ContactsCampaign, bars: ContactsBars | None = None,
                    variant: str = "fused") -> list[str]:
    """What of ``bars`` the pooled two-hands ``variant`` misses (empty: every bar holds)."""
    bars = bars or ContactsBars()
    v = campaign.variants[variant]
    misses: list[str] = []
    _at_least(misses, v.both_right, bars.both_right_min,
              "two-contact episodes with both links right")
    _at_most(misses, v.force_rel_err_median, bars.force_rel_err_median_max,
             "median force error per contact")
    _at_least(misses, v.count_right, bars.count_right_min,
              "plateau samples with the count right")
    if not v.multi_episodes:
        misses.append("no two-contact episode in the truth")
    fell = [r.key for r in campaign.runs if r.fell]
    if fell:
        misses.append("fell: seeds " + ", ".join(fell))
    return misses


def check_no_phantoms(campaign: ContactsCampaign, bars: ContactsBars | None = None,
                      variant: str = "fused") -> list[str]:
    """What of ``bars`` the pooled single-push ``variant`` misses (empty: every bar holds)."""
    bars = bars or ContactsBars()
    v = campaign.variants[variant]
    misses: list[str] = []
    _at_most(misses, v.phantom, bars.phantom_max, "phantom share")
    _at_most(misses, v.strict_drop, bars.episode_drop_max, "strict episode accuracy drop")
    _at_most(misses, v.majority_drop, bars.episode_drop_max, "majority episode accuracy drop")
    return misses


# =========================================================================== the checks
def _open_root(workdir: str | Path, kind: str, config: TwoHandsConfig | PhantomConfig,
               inputs: Sequence[str | Path] = ()) -> Path:
    """``workdir/<config.name>`` after the marker check, with an unfinished ``campaign.json``
    (so that a check interrupted before its end can run again in the same folder). The name
    is one folder inside ``workdir`` (``schema.LABEL_RULE``), never a path out of it."""
    try:
        check_label(config.name)
    except VirtualSkinError as err:
        raise PipelineError(f"check name: {err}") from err
    root = check_output(Path(workdir) / config.name, CAMPAIGN_MARKER, overwrite=True,
                        inputs=list(inputs))
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise filesystem_error(err, f"create {root}") from err
    record = {"format": CAMPAIGN_FORMAT, "kind": kind, "done": False,
              "config": config.to_dict()}
    if not (root / CAMPAIGN_FILE).exists():
        atomic_write_text(root / CAMPAIGN_FILE, json.dumps(record, indent=1))
    return root


def _finish(root: Path, campaign: ContactsCampaign) -> ContactsCampaign:
    atomic_write_text(root / CAMPAIGN_FILE, json.dumps(campaign.to_dict(), indent=1,
                                                       default=float))
    return campaign


def run_two_hands(config: TwoHandsConfig, workdir: str | Path, progress: Progress | None = None,
                  *, robot: RobotModel | None = None, reuse: bool = True) -> ContactsCampaign:
    """Run the two-hands check (module docstring) in ``workdir/<config.name>/``.
    ``progress``: one line per seed; ``robot``: None for ``g1``; ``reuse``: keep a seed's
    log and dataset when its ``stamp.json`` matches."""
    say = progress or (lambda line: None)
    robot = robot or RobotModel.load("g1")
    scenario = builtin_scenario(config.scenario)
    root = _open_root(workdir, "two-hands", config)
    begin = time.perf_counter()
    runs: list[ContactsRun] = []
    by_variant: dict[str, dict[str, dict[str, Any]]] = {v: {} for v in config.variants}
    for seed in config.seeds:
        start = time.perf_counter()
        chain = run_chain(robot, scenario, root / f"seed-{seed}",
                          two_hands_options(config, seed),
                          [Estimation(tuple(config.variants))], reuse=reuse)
        run = ContactsRun(key=str(seed), dataset=str(chain.dataset), reused=chain.reused,
                          fell=chain.fell, seconds=time.perf_counter() - start)
        for variant in config.variants:
            by_variant[variant][str(seed)] = chain.metrics[variant]
            run.metrics[variant] = _brief(chain.metrics[variant])
        runs.append(run)
        first = _contacts(chain.metrics[config.variants[0]], str(seed))
        multi = first["multi_episodes"]
        right = sum(bool(r["right"]) for r in multi["per_episode"])
        say(f"  seed {seed}: {config.variants[0]} both links right {right}/"
            f"{len(multi['per_episode'])}, count right {_fmt(first.get('count_right'), 100)} %, "
            f"force {_fmt(first.get('force_rel_err_median'), 100)} %"
            + (" (log reused)" if chain.reused else "") + (" FELL" if chain.fell else "")
            + f"  [{run.seconds:.0f} s]")
    variants = {v: pool_two_hands(by_variant[v]) for v in config.variants}
    return _finish(root, ContactsCampaign("two-hands", config, runs, variants,
                                          time.perf_counter() - begin))


def dataset_key(path: str | Path) -> str:
    """A folder name for a given dataset: its run folder's path parts (``hard-stand/seed-301``
    of ``.../hard-stand/seed-301/dataset``) joined by ``-``, letters, digits, ``._-`` only."""
    parts = [p for p in Path(path).resolve().parts if p not in ("/", "")]
    if parts and parts[-1] == "dataset":
        parts = parts[:-1]
    text = "-".join(parts[-2:]) or "dataset"
    return re.sub(r"[^A-Za-z0-9._-]", "_", text)


def copy_dataset(source: str | Path, target: Path) -> bool:
    """Copy ``source``'s ``DATASET_FILES`` to the dataset folder ``target`` (built beside it,
    then moved into place); a ``target`` whose ``meta.json`` checksums equal the source's is
    kept. Returns whether it was kept. The copy is checked on load (``estimate``)."""
    source = Path(source)
    try:
        meta = read_json_file(source / "meta.json", limit=64 << 20)
    except (OSError, ValueError) as err:
        raise PipelineError(f"{source} is not a dataset (no readable meta.json); give the "
                            "folder that `vskin convert` wrote") from err
    if not isinstance(meta, dict) or not (source / "signals.parquet").is_file():
        raise PipelineError(f"{source} is not a dataset (no signals.parquet)")
    try:
        kept = read_json_file(target / "meta.json", limit=64 << 20)
    except (OSError, ValueError):
        kept = None
    if (isinstance(kept, dict) and kept.get("checksums") == meta.get("checksums")
            and (target / "signals.parquet").is_file()):
        return True
    built = temp_dir(target)
    try:
        for name in DATASET_FILES:
            shutil.copyfile(source / name, built / name)
        move_into_place(built, target)
    except BaseException as err:  # interrupted too: no half-copied dataset left behind
        shutil.rmtree(built, ignore_errors=True)
        if isinstance(err, OSError):
            raise filesystem_error(err, f"copy {source} into {target}") from err
        raise
    return False


def run_no_phantoms(config: PhantomConfig, workdir: str | Path, progress: Progress | None = None,
                    *, robot: RobotModel | None = None) -> ContactsCampaign:
    """Run the no-phantoms check (module docstring) in ``workdir/<config.name>/``.
    ``progress``: one line per dataset; ``robot``: None for each dataset's own."""
    say = progress or (lambda line: None)
    keys = [dataset_key(path) for path in config.datasets]
    repeated = sorted({k for k in keys if keys.count(k) > 1})
    if repeated:
        raise PipelineError(f"two datasets share the folder name '{repeated[0]}' (from their "
                            "run folders); give each dataset once")
    root = _open_root(workdir, "no-phantoms", config, inputs=config.datasets)
    begin = time.perf_counter()
    runs: list[ContactsRun] = []
    default: dict[str, dict[str, dict[str, Any]]] = {v: {} for v in config.variants}
    single: dict[str, dict[str, dict[str, Any]]] = {v: {} for v in config.variants}
    for source, key in zip(config.datasets, keys, strict=True):
        start = time.perf_counter()
        copy = root / key / "dataset"
        try:
            copy.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise filesystem_error(err, f"create {copy.parent}") from err
        reused = copy_dataset(source, copy)
        params = make_params(contact=contact_of(source, config.contact),
                             geometry=config.geometry)
        run = ContactsRun(key=key, dataset=str(copy), reused=reused, fell=False, seconds=0.0)
        for variant in config.variants:
            for label, chosen, table in ((variant, params, default),
                                         (variant + SINGLE_SUFFIX, single_contact_params(params),
                                          single)):
                estimate(copy, (variant,), params=chosen, name=label, robot=robot, log=None)
                metrics = evaluate_dataset(copy, label)
                table[variant][key] = metrics
                run.metrics[label] = _brief(metrics)
        run.seconds = time.perf_counter() - start
        runs.append(run)
        first = config.variants[0]
        a, b = default[first][key], single[first][key]
        say(f"  {key}: {first} phantom {_fmt(_contacts(a, key).get('phantom'), 100)} %, "
            f"strict {_fmt(a['episodes'].get('strict'), 100)} % "
            f"(k1 {_fmt(b['episodes'].get('strict'), 100)} %)"
            + (" (copy reused)" if reused else "") + f"  [{run.seconds:.0f} s]")
    variants = {v: pool_no_phantoms(default[v], single[v]) for v in config.variants}
    return _finish(root, ContactsCampaign("no-phantoms", config, runs, variants,
                                          time.perf_counter() - begin))


# =========================================================================== text
def _fmt(value: Any, scale: float = 1.0, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    return f"{value * scale:.{digits}g}"


def _bars_lines(names: Sequence[str], check: Callable[[str], list[str]]) -> list[str]:
    lines = []
    for name in names:
        misses = check(name)
        lines += ["", f"Bars ({name}): " + ("all hold" if not misses
                                             else "MISSED: " + "; ".join(misses))]
    return lines


def format_two_hands(campaign: ContactsCampaign, bars: ContactsBars | None = None) -> str:
    """Markdown: the pooled two-hands results per variant, the two-contact episodes."""
    c = campaign.config
    assert isinstance(c, TwoHandsConfig)
    lines = [f"Two-hands check (`{c.scenario}`): seeds " + ", ".join(map(str, c.seeds))
             + f"; noise {c.noise}; mismatch {c.mismatch:g}; {c.rate:g} Hz; "
             f"{campaign.seconds:.0f} s", "",
             "| variant | two-contact episodes, both links right | count right (plateau) | "
             "force (median) | point (median) | phantom | single episodes strict |",
             "|---|---|---|---|---|---|---|"]
    for name, v in campaign.variants.items():
        right = sum(bool(r["right"]) for r in v.rows)
        lines.append(f"| {name} | {right} / {v.multi_episodes} ({_fmt(v.both_right, 100)} %) | "
                     f"{_fmt(v.count_right, 100)} % | {_fmt(v.force_rel_err_median, 100, 2)} % | "
                     f"{_fmt(v.point_err_median_m, 100, 2)} cm | {_fmt(v.phantom, 100, 2)} % | "
                     f"{_fmt(v.single_strict, 100)} % |")
    for name, v in campaign.variants.items():
        lines += ["", f"Two-contact episodes ({name})", "",
                  "| seed | truth links | start [s] | end [s] | estimated links | right |",
                  "|---|---|---|---|---|---|"]
        for r in v.rows:
            lines.append(f"| {r['key']} | {_links(r['truth_links'])} | {r['start']:.2f} | "
                         f"{r['end']:.2f} | {_links(r['links'])} | "
                         f"{'yes' if r['right'] else 'no'} |")
    if bars is not None:
        lines += _bars_lines(list(campaign.variants),
                             lambda name: check_two_hands(campaign, bars, name))
    return "\n".join(lines)


def _links(value: Any) -> str:
    return value if isinstance(value, str) else " + ".join(map(str, value))


def format_no_phantoms(campaign: ContactsCampaign, bars: ContactsBars | None = None) -> str:
    """Markdown: the phantom share and the episode accuracy with and without the search."""
    c = campaign.config
    assert isinstance(c, PhantomConfig)
    lines = ["No-phantoms check: " + ", ".join(r.key for r in campaign.runs)
             + f"; contact {c.contact}; geometry {c.geometry}; {campaign.seconds:.0f} s", "",
             "| variant | episodes | phantom (default) | phantom (K = 1) | strict (default) | "
             "strict (K = 1) | majority (default) | majority (K = 1) |",
             "|---|---|---|---|---|---|---|---|"]
    for name, v in campaign.variants.items():
        lines.append(f"| {name} | {v.episodes} | {_fmt(v.phantom, 100, 2)} % | "
                     f"{_fmt(v.phantom_k1, 100, 2)} % | {_fmt(v.strict, 100)} % | "
                     f"{_fmt(v.strict_k1, 100)} % | {_fmt(v.majority, 100)} % | "
                     f"{_fmt(v.majority_k1, 100)} % |")
    if bars is not None:
        lines += _bars_lines(list(campaign.variants),
                             lambda name: check_no_phantoms(campaign, bars, name))
    return "\n".join(lines)


# =========================================================================== entry
def main(argv: Sequence[str] | None = None) -> int:
    """``python -m virtualskin.pipeline.experiments.contacts two-hands|no-phantoms``: run one
    check, print its tables with the bars; exit 1 on bad input (one ``error:`` line)."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    sub = parser.add_subparsers(dest="check", required=True)
    two = sub.add_parser("two-hands", help="simulate two-hands and score it")
    two.add_argument("--workdir", required=True)
    two.add_argument("--seeds", type=int, nargs="+", default=list(TwoHandsConfig.seeds))
    two.add_argument("--variants", nargs="+", default=list(TwoHandsConfig.variants))
    two.add_argument("--noise", default=TwoHandsConfig.noise)
    two.add_argument("--mismatch", type=float, default=TwoHandsConfig.mismatch)
    two.add_argument("--rate", type=float, default=TwoHandsConfig.rate)
    two.add_argument("--name", default=TwoHandsConfig.name)
    one = sub.add_parser("no-phantoms", help="single-push datasets, default against K = 1")
    one.add_argument("datasets", nargs="+")
    one.add_argument("--workdir", required=True)
    one.add_argument("--variants", nargs="+", default=list(PhantomConfig.variants))
    one.add_argument("--contact", choices=CONTACT_CHOICES, default=PhantomConfig.contact)
    one.add_argument("--geometry", default=PhantomConfig.geometry)
    one.add_argument("--name", default=PhantomConfig.name)
    args = parser.parse_args(argv)
    bars = ContactsBars()
    try:
        if args.check == "two-hands":
            config = TwoHandsConfig(seeds=tuple(args.seeds), variants=tuple(args.variants),
                                    noise=args.noise, mismatch=args.mismatch, rate=args.rate,
                                    name=args.name)
            campaign = run_two_hands(config, args.workdir, print)
            print(format_two_hands(campaign, bars))
        else:
            phantoms = PhantomConfig(datasets=tuple(args.datasets),
                                     variants=tuple(args.variants), contact=args.contact,
                                     geometry=args.geometry, name=args.name)
            campaign = run_no_phantoms(phantoms, args.workdir, print)
            print(format_no_phantoms(campaign, bars))
    except VirtualSkinError as err:  # one clear line, as the CLI's handler prints
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
