"""The without-F/T accuracy campaign: pushes by link group, scored per event, beside a robot with F/T.

``run_without_ft_campaign(config, workdir)`` simulates groups of pushes (``PushGroup``:
forearm and wrist links, torso/pelvis/shoulder links, leg links; ``config.episodes`` per
group, magnitudes drawn per episode from ``config.magnitude`` and ``config.seed``, links
cycled over the group so that each is pushed) with realistic sensors and motor models,
several pushes per log (``config.per_log``, ``accuracy.PUSH_GAP`` apart so that their
events do not overlap), each log through the one chain (``experiments.chain.run_chain``).

On the target robot (``config.robot``, e.g. ``g1-stock``) the joint friction is calibrated
first from separate logs (the ``calibrate`` and ``calibrate-hanging`` scenarios with other
seeds, the same simulated robot, then the joint identification), and every push log is
estimated with that calibration (``estimate(joints=...)``). The leg friction level of the
simulated world is swept (``config.leg_friction_scales``) for one group
(``config.sweep_group``), each level calibrated on its own. The same pushes (same seeds,
so the same points and directions) run on ``config.reference`` (e.g. ``g1`` with F/T)
without calibration. Steps a robot without F/T needs are checked first
(``missing_requirements``): a missing one stops the campaign with a ``PipelineError``
naming it, never a stand-in result.

Scoring (``score_episodes``, pure over the events table and the truth columns): a truth
episode is a maximal run of samples with a truth link; its event is the overlapping event
with the longest overlap. Per episode: ``correct`` (its event names the truth link and is
not ``unobservable``), the relative force error ``|F̂_mean − F_mean| / |F_mean|`` (F̂_mean
the event's mean force, F_mean the truth force averaged over the event's samples), whether
``|F̂_mean − F_mean| ≤ 2 force_std_n``, and the overlapping events that name another link
confidently. ``summarize`` pools a group: the share correct, the median force error (an
episode without an event counts as error 1: no force reported), the share of events within
2σ, the count of confident wrong events, and the events outside every episode.

``check_without_ft(result)`` lists the bars (``WithoutFtBars``) a result misses;
``format_without_ft(result)`` renders the tables (links, magnitudes, seeds, leg Coulomb
levels). Everything lives in ``workdir/<name>/``; ``campaign.json`` records the result.
"""

from __future__ import annotations

import fnmatch
import importlib
import importlib.util
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from virtualskin.data import schema
from virtualskin.errors import PipelineError, SimulationError
from virtualskin.files import atomic_write_text
from virtualskin.pipeline.experiments.accuracy import PUSH_GAP, pushes_scenario

if TYPE_CHECKING:
    from virtualskin.models.joints import JointCalibration
    from virtualskin.models.robot import RobotModel

Log = Callable[[str], None]

SIGMA_BOUND = 2.0
"""The honesty check: the true mean force within this many ``force_std_n`` of the event's."""
LEG_JOINT_PATTERNS = ("*_hip_*_joint", "*_knee_joint", "*_ankle_*_joint")
"""The joints whose friction ``leg_friction_scale`` scales (the 12 leg joints of the G1)."""
LEG_FRICTION_OPTION = "leg_friction_scale"
"""``SimulationOptions`` field that scales the leg joints' simulated friction."""
CALIBRATION_SCENARIOS = ("calibrate", "calibrate-hanging")
"""The force-free scenarios the joint calibration is identified from."""
JOINT_IDENTIFICATION = ("virtualskin.pipeline.identify.joints", "identify_joints_dataset")
"""Module and function of the joint friction and torque-constant identification."""
JOINT_CALIBRATION = ("virtualskin.models.joints", "JointCalibration")
"""Module and class of a joint calibration (``write``, ``load``)."""
NO_FT_EVENT_COLUMNS = ("stance", "force_std_n", "unobservable", "candidates")
"""Event columns the scoring reads on a robot without F/T (``data.schema.EVENTS_COLUMNS``)."""


# =========================================================================== configuration
@dataclass(frozen=True)
class PushGroup:
    """A group of links pushed alike: ``name`` and fnmatch ``patterns`` over the robot's
    searched links; ``observable``: whether the bars expect its links to be named (legs of a
    robot without F/T are not: their bar is "no confident wrong link")."""

    name: str
    patterns: tuple[str, ...]
    observable: bool = True

    def links(self, robot: RobotModel) -> tuple[str, ...]:
        """The robot's searched links matching a pattern, in the robot's order."""
        return tuple(link for link in robot.search_links
                     if any(fnmatch.fnmatchcase(link, p) for p in self.patterns))


ARM = PushGroup("arm", ("*_elbow_link", "*_wrist_*_link"))
TRUNK = PushGroup("trunk", ("torso_link", "pelvis", "*_shoulder_*_link"))
LEG = PushGroup("leg", ("*_hip_*_link", "*_knee_link", "*_ankle_*_link"), observable=False)
GROUPS = (ARM, TRUNK, LEG)
"""The issue's three groups: forearm and wrist, torso/pelvis/shoulder, legs."""


@dataclass(frozen=True)
class WithoutFtConfig:
    """One without-F/T campaign.

    ``robot``: the target (built-in name or config path); ``reference``: the same pushes on
    this robot, uncalibrated ("" : none); ``groups``; ``episodes``: pushes per group;
    ``per_log``: pushes per log; ``seed``: draws the links' order and the magnitudes, seeds
    each log (``seed * 1000 + 100 * group + log``: points, directions, noise) and is the
    ``mismatch_seed`` of every log (one simulated robot); ``magnitude`` [N] uniform range;
    ``hold``, ``ramp``, ``gap`` [s] of each push; ``noise``, ``mismatch``, ``rate`` [Hz]
    (None: the robot's) of the simulation; ``variant``, ``geometry`` of the estimate;
    ``calibrate``: calibrate the target's joints first (``calibration_duration`` [s] per
    scenario, None: the scenario's); ``leg_friction_scales``: the levels swept for
    ``sweep_group`` on the target (1 is the nominal level every group runs at; empty: no
    sweep); ``friction_scale``: every joint's simulated friction × this, in every log (0:
    frictionless drives, what the friction costs).
    """

    name: str = "without-ft"
    robot: str = "g1-stock"
    reference: str = "g1"
    groups: tuple[PushGroup, ...] = GROUPS
    episodes: int = 8
    per_log: int = 4
    seed: int = 0
    magnitude: tuple[float, float] = (15.0, 25.0)
    hold: float = 2.0
    ramp: float = 0.8
    gap: float = PUSH_GAP
    noise: str = "realistic"
    mismatch: float = 0.0
    rate: float | None = None
    variant: str = "dynamic"
    geometry: str = "ellipsoid"
    calibrate: bool = True
    calibration_duration: float | None = None
    leg_friction_scales: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0)
    sweep_group: str = "trunk"
    friction_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.per_log < 1:
            raise PipelineError(f"episodes ({self.episodes}) and per_log ({self.per_log}) "
                                "must be ≥ 1")
        if not 0.0 < self.magnitude[0] <= self.magnitude[1]:
            raise PipelineError(f"magnitude range {self.magnitude} must be 0 < low ≤ high")
        names = [g.name for g in self.groups]
        if len(set(names)) != len(names):
            raise PipelineError("group names repeat: " + ", ".join(names))
        if self.leg_friction_scales and self.sweep_group not in names:
            raise PipelineError(f"sweep_group '{self.sweep_group}' is not a group; groups: "
                                + ", ".join(names))
        if not (math.isfinite(self.friction_scale) and self.friction_scale >= 0.0):
            raise PipelineError(f"friction_scale {self.friction_scale} must be finite and ≥ 0")
        bad = [s for s in self.leg_friction_scales if not (math.isfinite(s) and s >= 0.0)]
        if bad:
            raise PipelineError(f"leg friction scales must be finite and ≥ 0, got {bad}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class WithoutFtBars:
    """The issue's bars on the target robot at the nominal leg friction (None: unchecked)."""

    arm_correct_min: float | None = 0.75
    arm_force_err_median_max: float | None = 0.25
    trunk_correct_min: float | None = 0.75
    trunk_within_2sigma_min: float | None = 0.90
    leg_wrong_confident_max: int | None = 0


# =========================================================================== requirements
@dataclass(frozen=True)
class Requirement:
    """A piece of the package the campaign needs: ``what`` it is, ``present()`` whether it is
    there."""

    what: str
    present: Callable[[], bool]


def _has_attribute(module: str, name: str) -> bool:
    """Whether virtualskin module ``module`` exists and defines ``name`` (a capability probe,
    not an import to use: the step that uses it imports it)."""
    try:
        if importlib.util.find_spec(module) is None:
            return False
    except ModuleNotFoundError:
        return False
    return hasattr(importlib.import_module(module), name)


def _has_scenario(name: str) -> bool:
    from virtualskin.data.sim.scenarios import BUILTINS

    return name in BUILTINS


def _has_option(name: str) -> bool:
    from virtualskin.data.sim import SimulationOptions

    return name in {f.name for f in fields(SimulationOptions)}


def _estimate_takes_joints() -> bool:
    """Whether ``estimate`` takes ``joints=`` (a keyword of its own or a choice)."""
    import inspect

    from virtualskin.pipeline.estimate import CHOICES, estimate

    return "joints" in inspect.signature(estimate).parameters or "joints" in CHOICES


def missing_requirements(robot: RobotModel, config: WithoutFtConfig) -> list[str]:
    """What the campaign needs on ``robot`` and does not find (empty: it can run).

    A sweep of leg friction levels other than 1 needs
    ``SimulationOptions.leg_friction_scale``. A robot with F/T needs nothing more; one
    without needs the no-F/T events
    (``NO_FT_EVENT_COLUMNS``), and with ``config.calibrate`` the calibration scenarios, the
    joint identification, the calibration type and ``estimate(joints=...)``.
    """
    needs: list[Requirement] = []
    if any(s != 1.0 for s in config.leg_friction_scales):
        needs.append(Requirement(f"SimulationOptions.{LEG_FRICTION_OPTION} "
                                 "(vskin simulate --leg-friction-scale)",
                                 lambda: _has_option(LEG_FRICTION_OPTION)))
    if robot.config.ft_sensors:
        return [need.what for need in needs if not need.present()]
    needs += [Requirement("event columns " + ", ".join(NO_FT_EVENT_COLUMNS)
                         + " (the estimator without F/T)",
                         lambda: all(c in schema.EVENTS_COLUMNS for c in NO_FT_EVENT_COLUMNS))]
    if config.calibrate:
        needs += [Requirement(f"scenario '{name}' (vskin simulate {name})",
                              lambda name=name: _has_scenario(name))  # type: ignore[misc]
                  for name in CALIBRATION_SCENARIOS]
        needs += [Requirement(f"{JOINT_IDENTIFICATION[0]}.{JOINT_IDENTIFICATION[1]} "
                              "(vskin identify --joints)",
                              lambda: _has_attribute(*JOINT_IDENTIFICATION)),
                  Requirement(f"{JOINT_CALIBRATION[0]}.{JOINT_CALIBRATION[1]}",
                              lambda: _has_attribute(*JOINT_CALIBRATION)),
                  Requirement("the joints keyword of pipeline.estimate.estimate "
                              "(vskin estimate --joints)", _estimate_takes_joints)]
    return [need.what for need in needs if not need.present()]


# =========================================================================== drawing
def draw_group(group_links: Sequence[str], episodes: int, magnitude: tuple[float, float],
               seed: int, group_index: int) -> list[tuple[str, float]]:
    """``episodes`` draws of (link, magnitude [N]): the links cycled over a seeded
    permutation (each link once before any twice), the magnitudes uniform."""
    if not group_links:
        return []
    rng = np.random.default_rng([seed, group_index])
    order = [group_links[int(k)] for k in rng.permutation(len(group_links))]
    return [(order[i % len(order)], float(rng.uniform(*magnitude))) for i in range(episodes)]


def leg_coulomb_levels(robot: RobotModel, scale: float | None,
                       truth: dict[str, Any] | None = None) -> dict[str, float]:
    """[N·m] Coulomb friction of each leg joint in the simulated world: the dataset's truth
    (``meta.json`` ``truth_joints``) when given, else the config's prior × ``scale``."""
    legs = [j for j in robot.joint_names
            if any(fnmatch.fnmatchcase(j, p) for p in LEG_JOINT_PATTERNS)]
    joints = (truth or {}).get("joints", {})
    if joints:
        return {j: float(joints[j]["coulomb_nm"]) for j in legs if j in joints}
    factor = 1.0 if scale is None else scale
    return {j: factor * robot.config.joint_torque.coulomb_of(j) for j in legs}


# =========================================================================== scoring
@dataclass(frozen=True)
class TruthEpisode:
    """A truth contact: ``link``, first and last sample times ``start``, ``end`` [s],
    ``force_mean`` (3,) [N] world frame over its samples, ``peak_n`` [N] max |F|."""

    link: str
    start: float
    end: float
    force_mean: tuple[float, float, float]
    peak_n: float


def truth_episodes(t: np.ndarray, truth_force: np.ndarray, truth_link: np.ndarray
                   ) -> list[TruthEpisode]:
    """The maximal runs of samples with a truth link and a nonzero truth force.

    ``t (N,)`` [s], ``truth_force (N, 3)`` [N] world frame, ``truth_link (N,)`` strings.
    A change of link without a gap starts a new episode."""
    magnitude = np.linalg.norm(truth_force, axis=1)
    active = (truth_link != "") & (magnitude > 0)
    out: list[TruthEpisode] = []
    i, n = 0, len(t)
    while i < n:
        if not active[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and active[j + 1] and truth_link[j + 1] == truth_link[i]:
            j += 1
        mean = truth_force[i:j + 1].mean(axis=0)
        out.append(TruthEpisode(str(truth_link[i]), float(t[i]), float(t[j]),
                                (float(mean[0]), float(mean[1]), float(mean[2])),
                                float(magnitude[i:j + 1].max())))
        i = j + 1
    return out


@dataclass(frozen=True)
class EpisodeScore:
    """One truth episode against the events (module docstring). ``event_link`` "" and
    ``force_rel_err`` None: no event overlaps it. ``force_std_n``/``within_2sigma`` None:
    the events carry no ``force_std_n``. ``magnitude`` [N]: the truth's peak |F|.
    Provenance: ``robot``, ``level`` (leg friction scale, None: not set), ``group``,
    ``seed`` of the log."""

    link: str
    start: float
    end: float
    force_mean: tuple[float, float, float]
    event_link: str = ""
    unobservable: bool = False
    candidates: str = ""
    stance: str = ""
    force_rel_err: float | None = None
    force_std_n: float | None = None
    within_2sigma: bool | None = None
    events: int = 0
    wrong_confident: int = 0
    robot: str = ""
    level: float | None = None
    group: str = ""
    seed: int = 0
    magnitude: float = math.nan

    @property
    def correct(self) -> bool:
        """Its event names the truth link and is not flagged unobservable."""
        return self.event_link == self.link and not self.unobservable

    @property
    def among_candidates(self) -> bool:
        """Its event is flagged unobservable and its candidates include the truth link."""
        return self.unobservable and self.link in self.candidates.split(";")


def _column(events: pd.DataFrame, name: str, default: Any) -> np.ndarray:
    if name in events.columns:
        return events[name].to_numpy()
    return np.full(len(events), default, dtype=object)


def score_episodes(events: pd.DataFrame, t: np.ndarray, truth_force: np.ndarray,
                   truth_link: np.ndarray) -> tuple[list[EpisodeScore], int]:
    """Each truth episode against the events table (``EVENTS_COLUMNS``); and the number of
    events that overlap no truth episode (false events).

    ``t (N,)`` [s], ``truth_force (N, 3)`` [N] world frame, ``truth_link (N,)``: the
    dataset's truth columns. Events without ``unobservable`` count as observable (a robot
    with F/T); without ``force_std_n`` the 2σ check is None.
    """
    t = np.asarray(t, dtype=float)
    truth_force = np.asarray(truth_force, dtype=float)
    truth_link = np.asarray(truth_link).astype(str)
    truth = truth_episodes(t, truth_force, truth_link)
    starts = events["start"].to_numpy(dtype=float)
    ends = events["end"].to_numpy(dtype=float)
    links = events["link"].fillna("").astype(str).to_numpy()
    force = events[["fx", "fy", "fz"]].to_numpy(dtype=float)
    unobservable = np.array([bool(v) if v is not None and v == v else False
                             for v in _column(events, "unobservable", False)], dtype=bool)
    candidates = _column(events, "candidates", "")
    stance = _column(events, "stance", "")
    sigma = np.array([float(v) if v is not None else math.nan
                      for v in _column(events, "force_std_n", None)], dtype=float)
    matched = np.zeros(len(events), dtype=bool)
    scores: list[EpisodeScore] = []
    for episode in truth:
        overlap = np.minimum(ends, episode.end) - np.maximum(starts, episode.start)
        hits = np.flatnonzero(overlap >= 0.0)
        matched[hits] = True
        score = EpisodeScore(episode.link, episode.start, episode.end, episode.force_mean,
                             magnitude=episode.peak_n, events=len(hits), wrong_confident=int(np.sum(
                                 (links[hits] != episode.link) & ~unobservable[hits])))
        if len(hits):
            k = int(hits[np.argmax(overlap[hits])])
            inside = (t >= starts[k]) & (t <= ends[k])
            f_true = truth_force[inside].mean(axis=0) if inside.any() else np.asarray(
                episode.force_mean)
            error = float(np.linalg.norm(force[k] - f_true))
            rel = error / max(float(np.linalg.norm(f_true)), 1e-12)
            s = float(sigma[k])
            score = replace(score, event_link=str(links[k]), unobservable=bool(unobservable[k]),
                            candidates=str(candidates[k] or ""), stance=str(stance[k] or ""),
                            force_rel_err=rel,
                            force_std_n=s if math.isfinite(s) else None,
                            within_2sigma=bool(error <= SIGMA_BOUND * s)
                            if math.isfinite(s) else None)
        scores.append(score)
    return scores, int(np.sum(~matched))


@dataclass(frozen=True)
class GroupSummary:
    """A group's pooled scores (module docstring): ``episodes``; ``with_event``; ``correct``
    share; ``force_rel_err_median`` (no event: error 1); ``within_2sigma`` share of events
    with a ``force_std_n`` (``sigma_events`` of them; None: none); ``wrong_confident`` events;
    ``unobservable`` and ``absent`` episodes; ``false_events`` of the group's logs;
    ``force_std_median_n``; ``among_candidates`` (unobservable, the truth a candidate)."""

    robot: str
    level: float | None
    group: str
    episodes: int
    with_event: int
    correct: float | None
    force_rel_err_median: float | None
    within_2sigma: float | None
    sigma_events: int
    wrong_confident: int
    unobservable: int
    absent: int
    false_events: int = 0
    force_std_median_n: float | None = None
    """[N] median ``force_std_n`` of the episodes' events (None: none carries one)."""
    among_candidates: int = 0
    """Episodes whose event is unobservable with the truth link among its candidates."""


def summarize(scores: Sequence[EpisodeScore], robot: str = "", level: float | None = None,
              group: str = "", false_events: int = 0) -> GroupSummary:
    """Pool the scores of one group (module docstring)."""
    n = len(scores)
    errors = [s.force_rel_err if s.force_rel_err is not None else 1.0 for s in scores]
    checked = [s.within_2sigma for s in scores if s.within_2sigma is not None]
    sigmas = [s.force_std_n for s in scores if s.force_std_n is not None]
    return GroupSummary(
        robot=robot, level=level, group=group, episodes=n,
        with_event=sum(s.events > 0 for s in scores),
        correct=sum(s.correct for s in scores) / n if n else None,
        force_rel_err_median=float(np.median(errors)) if n else None,
        within_2sigma=sum(checked) / len(checked) if checked else None,
        sigma_events=len(checked),
        wrong_confident=sum(s.wrong_confident for s in scores),
        unobservable=sum(s.events > 0 and s.unobservable for s in scores),
        absent=sum(s.events == 0 for s in scores),
        false_events=false_events,
        force_std_median_n=float(np.median(sigmas)) if sigmas else None,
        among_candidates=sum(s.among_candidates for s in scores))


# =========================================================================== results
@dataclass
class LogRun:
    """One simulated log of pushes: what was drawn and how it went."""

    robot: str
    level: float | None
    group: str
    index: int
    seed: int
    pushes: list[tuple[str, float, float]]
    fell: bool = False
    false_events: int = 0
    leg_coulomb_nm: dict[str, float] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)
    seconds: float = 0.0
    dataset: str = ""


@dataclass
class CalibrationRun:
    """The target's joint calibration at one leg friction level: the calibration logs'
    seeds and datasets, the calibration file, and the identified Coulomb levels."""

    level: float | None
    seeds: tuple[int, ...]
    datasets: list[str]
    joints_path: str
    seconds: float = 0.0
    summary: dict[str, Any] = field(default_factory=dict)


@dataclass
class WithoutFtCampaign:
    """A campaign's logs, per-episode scores, calibrations and wall time [s]."""

    config: WithoutFtConfig
    runs: list[LogRun]
    scores: list[EpisodeScore]
    calibrations: list[CalibrationRun] = field(default_factory=list)
    seconds: float = 0.0
    target: str = ""
    """The target robot's name ("": ``config.robot``)."""
    reference: str = ""
    """The reference robot's name ("": ``config.reference``)."""

    @property
    def target_name(self) -> str:
        return self.target or _robot_name(self.config.robot)

    @property
    def reference_name(self) -> str:
        return self.reference or _robot_name(self.config.reference)

    def summary(self, robot: str, level: float | None, group: str) -> GroupSummary:
        """The pooled scores of one (robot, leg friction level, group)."""
        scores = [s for s in self.scores
                  if s.robot == robot and s.level == level and s.group == group]
        false = sum(r.false_events for r in self.runs
                    if r.robot == robot and r.level == level and r.group == group)
        return summarize(scores, robot, level, group, false)

    def summaries(self) -> list[GroupSummary]:
        """Every (robot, level, group) that has runs, in the order they ran."""
        keys = list(dict.fromkeys((r.robot, r.level, r.group) for r in self.runs))
        return [self.summary(*key) for key in keys]

    def to_dict(self) -> dict[str, Any]:
        return {"config": self.config.to_dict(), "target": self.target_name,
                "reference": self.reference_name, "seconds": self.seconds,
                "summaries": [asdict(s) for s in self.summaries()],
                "calibrations": [asdict(c) for c in self.calibrations],
                "runs": [asdict(r) for r in self.runs],
                "scores": [asdict(s) for s in self.scores]}


# =========================================================================== running
def nominal_level(is_target: bool, config: WithoutFtConfig) -> float | None:
    """The leg friction level every group of a robot runs at: 1 on the target robot when
    the sweep is on, None (the simulator's default world) otherwise."""
    return 1.0 if is_target and config.leg_friction_scales else None


def _robot_name(spec: str) -> str:
    return Path(spec).stem if spec.endswith(".toml") else spec


def _options(config: WithoutFtConfig, seed: int, level: float | None) -> Any:
    """The simulation options of one log: the campaign's sensors, one simulated robot
    (``mismatch_seed = config.seed``), and the leg friction level (None or 1 without the
    option: the default world)."""
    from virtualskin.data.sim import SimulationOptions

    friction: dict[str, Any] = {}
    if level is not None and (level != 1.0 or _has_option(LEG_FRICTION_OPTION)):
        friction[LEG_FRICTION_OPTION] = level
    if config.friction_scale != 1.0:
        friction["friction_scale"] = config.friction_scale
    return SimulationOptions(rate=config.rate, noise=config.noise, mismatch=config.mismatch,
                             mismatch_seed=config.seed, seed=seed, overwrite=True, **friction)


def uniform_clock(robot: RobotModel, config: WithoutFtConfig) -> float | None:
    """[Hz] The clock a log is converted onto: a LowState robot's log rate (its messages
    are stamped on receipt, with jitter, drops and stalls, which the estimator's uniform
    sample period refuses: ``vskin convert --rate``), None (the log's stamps) otherwise."""
    from virtualskin.data.sim.run import log_rate

    return log_rate(robot, config.rate) if robot.config.lowstate is not None else None


def _truth_joints(dataset: Path) -> dict[str, Any] | None:
    from virtualskin.data.dataset import read_meta

    value = read_meta(dataset).get("truth_joints")
    return value if isinstance(value, dict) else None


def merge_calibrations(calibrations: Sequence[JointCalibration]) -> JointCalibration:
    """One calibration from several logs' (the same robot and joints): per joint and
    parameter the inverse-variance mean of the logs that identified it, its 1σ
    ``1/√Σσ⁻²``; where none did, the first one's value (its prior) and 1σ."""
    from virtualskin.models.joints import JointCalibration

    first = calibrations[0]
    for other in calibrations[1:]:
        if other.robot != first.robot or tuple(other.joints) != tuple(first.joints):
            raise PipelineError(f"cannot merge joint calibrations of {first.robot} and "
                                f"{other.robot} (or of other joints)")
    values = np.stack([np.asarray(c.values, dtype=float) for c in calibrations])
    std = np.stack([np.asarray(c.std, dtype=float) for c in calibrations])
    identified = np.stack([np.asarray(c.identifiable, dtype=bool) for c in calibrations])
    weight = np.where(identified, 1.0 / np.maximum(std, 1e-12) ** 2, 0.0)
    total = weight.sum(axis=0)
    some = total > 0
    merged = np.where(some, np.sum(weight * values, axis=0) / np.where(some, total, 1.0),
                      values[0])
    merged_std = np.where(some, 1.0 / np.sqrt(np.where(some, total, 1.0)), std[0])
    sources = [str(c.meta.get("dataset", "")) for c in calibrations]
    return JointCalibration(first.robot, tuple(first.joints), merged, merged_std,
                            np.asarray(identified.any(axis=0), dtype=bool), first.sign_velocity,
                            {"merged_from": sources})


def calibrate_joints(robot: RobotModel, config: WithoutFtConfig, level: float | None,
                     directory: Path, seeds: tuple[int, int], log: Log | None = None
                     ) -> tuple[JointCalibration, CalibrationRun]:
    """Simulate the calibration scenarios (``CALIBRATION_SCENARIOS``, ``seeds``) on the
    campaign's simulated robot at leg friction ``level``, convert them, identify the joints
    of each (``identify_joints_dataset``), merge (``merge_calibrations``) and write
    ``directory/joints.toml`` (replacing only a calibration virtualskin wrote); the
    calibration and its record (each log's errors against its own truth)."""
    from virtualskin.data.convert import convert_log
    from virtualskin.data.sim import load_scenario, simulate
    from virtualskin.files import check_output
    from virtualskin.models.joints import JOINTS_MARKER
    from virtualskin.pipeline.identify.joints import identify_joints_dataset

    say = log or (lambda line: None)
    begin = time.perf_counter()
    directory.mkdir(parents=True, exist_ok=True)
    joints_path = check_output(directory / "joints.toml", JOINTS_MARKER, overwrite=True)
    datasets: list[Path] = []
    fits: list[JointCalibration] = []
    errors: dict[str, Any] = {}
    for name, seed in zip(CALIBRATION_SCENARIOS, seeds, strict=True):
        scenario = load_scenario(name)
        if config.calibration_duration is not None:
            scenario = replace(scenario, duration=config.calibration_duration)
        log_path, dataset = directory / f"{name}.mcap", directory / name
        simulate(robot, scenario, log_path, _options(config, seed, level))
        convert_log(log_path, robot, dataset, rate_hz=uniform_clock(robot, config),
                    overwrite=True)
        found = identify_joints_dataset(dataset, robot=robot)
        datasets.append(dataset)
        fits.append(found.fit.calibration)
        errors[name] = _error_medians(found.errors, found.fit.calibration)
    calibration = merge_calibrations(fits)
    calibration.write(joints_path)
    run = CalibrationRun(level, seeds, [str(d) for d in datasets], str(joints_path),
                         time.perf_counter() - begin,
                         {"coulomb_nm": dict(zip(calibration.joints,
                                                 np.asarray(calibration.coulomb_nm).tolist(),
                                                 strict=True)),
                          "errors_vs_own_truth": errors})
    say(f"  calibration (leg friction {level}): {joints_path} [{run.seconds:.0f} s]")
    return calibration, run


def _push_truth_errors(calibration: JointCalibration, dataset: Path
                       ) -> dict[str, float | None] | None:
    """The calibration's median errors against a push log's own truth (its simulated
    world; None when the log has no ``truth_joints``)."""
    from virtualskin.data.dataset import read_meta
    from virtualskin.pipeline.identify.joints import errors_against_truth, truth_joints

    truth = truth_joints(read_meta(dataset))
    return _error_medians(errors_against_truth(calibration, truth), calibration) if truth \
        else None


def _error_medians(errors: dict[str, dict[str, float]], calibration: JointCalibration
                   ) -> dict[str, float | None]:
    """Median |relative error| of Coulomb, viscous and scale over the joints whose parameter
    the calibration identified (``PARAMETERS`` order of ``identifiable``)."""
    from virtualskin.models.joints import PARAMETERS

    out: dict[str, float | None] = {}
    for parameter in ("coulomb", "viscous", "scale"):
        k = PARAMETERS.index(parameter)
        values = [abs(errors[j][parameter]) for i, j in enumerate(calibration.joints)
                  if j in errors and parameter in errors[j] and calibration.identifiable[i, k]]
        out[parameter] = float(np.median(values)) if values else None
    return out


def _run_log(robot: RobotModel, config: WithoutFtConfig, pushes: list[tuple[str, float]],
             directory: Path, seed: int, level: float | None, links: list[str],
             joints: Any, rng: np.random.Generator
             ) -> tuple[Any, list[tuple[str, float, float]], list[str]]:
    """Simulate one log of ``pushes`` through the chain; a link without a reachable surface
    point is dropped from ``links`` and replaced by another draw. (chain, pushes, skipped)"""
    from virtualskin.pipeline.experiments.chain import Estimation, run_chain

    choices: list[tuple[str, Any]] = [("geometry", config.geometry), ("contact", "push")]
    if joints is not None:
        choices.append(("joints", joints))
    estimation = Estimation((config.variant,), None, tuple(choices))
    drawn = [(link, magnitude, config.hold) for link, magnitude in pushes]
    skipped: list[str] = []
    while True:
        scenario = pushes_scenario(f"{config.name}-{robot.name}", drawn, "push", config.ramp,
                                   None, config.gap)
        try:
            chain = run_chain(robot, scenario, directory, _options(config, seed, level),
                              [estimation], log_name="pushes.mcap", dataset_name="pushes",
                              force=True, convert_rate_hz=uniform_clock(robot, config))
        except SimulationError as err:
            bad = next((p[0] for p in drawn if f"link '{p[0]}' has no surface point" in
                        str(err)), None)
            if bad is None:
                raise
            skipped.append(f"{bad}: {err}")
            if bad in links:
                links.remove(bad)
            if not links:
                raise
            drawn = [(links[int(rng.integers(len(links)))], m, h) if link == bad
                     else (link, m, h) for link, m, h in drawn]
            continue
        return chain, drawn, skipped


def run_without_ft_campaign(config: WithoutFtConfig, workdir: str | Path,
                            log: Log | None = None) -> WithoutFtCampaign:
    """Run the campaign (module docstring); writes ``workdir/<name>/campaign.json``.

    Raises ``PipelineError`` naming what is missing (``missing_requirements``) before any
    simulation when the target robot lacks F/T and a step it needs is not there.
    """
    from virtualskin.data import load_dataset
    from virtualskin.models.robot import RobotModel

    say = log or (lambda line: None)
    target = RobotModel.load(config.robot)
    missing = missing_requirements(target, config)
    if missing:
        raise PipelineError(f"the without-F/T campaign on '{target.name}' cannot run yet: "
                            "missing " + "; ".join(missing))
    robots = [target] + ([RobotModel.load(config.reference)] if config.reference else [])
    root = Path(workdir) / config.name
    root.mkdir(parents=True, exist_ok=True)
    begin = time.perf_counter()
    campaign = WithoutFtCampaign(config, [], [], target=target.name,
                                 reference=robots[-1].name if config.reference else "")
    draws = {g.name: draw_group(g.links(target), config.episodes, config.magnitude,
                                config.seed, gi) for gi, g in enumerate(config.groups)}
    for robot in robots:
        is_target = robot is target
        nominal = nominal_level(is_target, config)
        levels = [nominal] + [s for s in config.leg_friction_scales
                              if is_target and s != nominal]
        for li, level in enumerate(levels):
            joints, record = None, None
            if is_target and config.calibrate and not robot.config.ft_sensors:
                base = config.seed * 1000 + 900 + 2 * li
                joints, record = calibrate_joints(robot, config, level,
                                                  root / robot.name / f"calibration-{li}",
                                                  (base, base + 1), say)
                campaign.calibrations.append(record)
            groups = [(gi, g) for gi, g in enumerate(config.groups)
                      if level == nominal or g.name == config.sweep_group]
            for gi, group in groups:
                links = list(group.links(robot))
                rng = np.random.default_rng([config.seed, gi, 1])
                pushes = draws[group.name]
                for k in range(0, len(pushes), config.per_log):
                    index = k // config.per_log
                    seed = config.seed * 1000 + 100 * gi + index
                    start = time.perf_counter()
                    where = root / robot.name / f"level-{li}" / group.name / f"log-{index:02d}"
                    chain, drawn, skipped = _run_log(robot, config,
                                                     pushes[k:k + config.per_log], where,
                                                     seed, level, links, joints, rng)
                    signals = load_dataset(chain.dataset).signals
                    (result,) = chain.tail.results
                    scores, false = score_episodes(
                        result.events, signals[schema.TIME].to_numpy(dtype=float),
                        signals[list(schema.TRUTH_FORCE_COLUMNS)].to_numpy(dtype=float),
                        signals[schema.TRUTH_LINK].fillna("").astype(str).to_numpy())
                    scores = [replace(s, robot=robot.name, level=level, group=group.name,
                                      seed=seed) for s in scores]
                    run = LogRun(robot.name, level, group.name, index, seed, drawn,
                                 fell=chain.fell, false_events=false,
                                 leg_coulomb_nm=leg_coulomb_levels(
                                     robot, level, _truth_joints(chain.dataset)),
                                 skipped=skipped, seconds=time.perf_counter() - start,
                                 dataset=str(chain.dataset))
                    campaign.runs.append(run)
                    campaign.scores.extend(scores)
                    if joints is not None and record is not None \
                            and "errors_vs_push_truth" not in record.summary:
                        record.summary["errors_vs_push_truth"] = _push_truth_errors(
                            joints, chain.dataset)
                    say(f"  {robot.name} level {level} {group.name} log {index} (seed {seed}): "
                        + ", ".join(f"{s.link}->{s.event_link or '∅'}"
                                    f"{'?' if s.unobservable else ''}" for s in scores)
                        + f"  [{run.seconds:.0f} s]")
    campaign.seconds = time.perf_counter() - begin
    atomic_write_text(root / "campaign.json",
                      json.dumps(campaign.to_dict(), indent=1, default=float))
    return campaign


# =========================================================================== checking
def check_without_ft(result: WithoutFtCampaign, bars: WithoutFtBars | None = None
                     ) -> list[str]:
    """What the result misses of the issue's bars (empty: all hold): on the target robot at
    its nominal leg friction, per group; the reference run and the sweep present when
    configured; no log fell."""
    bars = bars or WithoutFtBars()
    c = result.config
    target = result.target_name
    levels = [r.level for r in result.runs if r.robot == target]
    nominal = levels[0] if levels else None
    misses: list[str] = []

    def need(ok: bool, text: str) -> None:
        if not ok:
            misses.append(text)

    def at_least(value: float | None, bound: float | None, what: str) -> None:
        if bound is not None:
            need(value is not None and value >= bound, f"{what} {_fmt(value)} < {bound}")

    groups = {g.name for g in c.groups}
    need(bool(levels), f"no log ran on {target}")
    if "arm" in groups:
        s = result.summary(target, nominal, "arm")
        at_least(s.correct, bars.arm_correct_min, f"{target} arm: correct-link share")
        if bars.arm_force_err_median_max is not None:
            v = s.force_rel_err_median
            need(v is not None and v <= bars.arm_force_err_median_max,
                 f"{target} arm: median force error {_fmt(v)} > {bars.arm_force_err_median_max}")
    if "trunk" in groups:
        s = result.summary(target, nominal, "trunk")
        at_least(s.correct, bars.trunk_correct_min, f"{target} trunk: correct-link share")
        at_least(s.within_2sigma, bars.trunk_within_2sigma_min,
                 f"{target} trunk: share of events within 2 force_std_n")
    if "leg" in groups and bars.leg_wrong_confident_max is not None:
        s = result.summary(target, nominal, "leg")
        need(s.episodes > 0 and s.wrong_confident <= bars.leg_wrong_confident_max,
             f"{target} leg: {s.wrong_confident} events name a wrong link confidently "
             f"(of {s.episodes} episodes)")
    if c.reference:
        need(any(r.robot == result.reference_name for r in result.runs),
             f"no side-by-side run on {c.reference}")
    swept = {r.level for r in result.runs if r.robot == target and r.group == c.sweep_group}
    need(all(level in swept for level in c.leg_friction_scales),
         f"leg friction sweep incomplete: ran {sorted(x for x in swept if x is not None)}, "
         f"asked {list(c.leg_friction_scales)}")
    fell = [f"{r.robot} {r.group} log {r.index}" for r in result.runs if r.fell]
    need(not fell, "fell: " + ", ".join(fell))
    return misses


# =========================================================================== text
def _fmt(value: Any, scale: float = 1.0) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    return f"{value * scale:.3g}"


def _pct(value: float | None) -> str:
    return "—" if value is None else f"{100 * value:.3g} %"


def format_without_ft(result: WithoutFtCampaign, bars: WithoutFtBars | None = None) -> str:
    """The campaign as text: the group table per robot and level, the leg friction sweep,
    the leg Coulomb levels, every episode (link, magnitude, seed, what was reported), and
    the bars."""
    c = result.config
    lines = [f"campaign {c.name}: {c.robot}" + (f" beside {c.reference}" if c.reference else "")
             + f", {c.episodes} pushes per group of {c.magnitude[0]:g}–{c.magnitude[1]:g} N "
             f"(hold {c.hold:g} s, ramp {c.ramp:g} s, {c.per_log} per log), noise {c.noise}, "
             f"mismatch {c.mismatch:g}, seed {c.seed}, variant {c.variant}, "
             f"{result.seconds:.0f} s",
             "",
             "| robot | leg friction | group | episodes | correct link | median force error "
             "| within 2σ | median force_std_n | confident wrong | unobservable (truth a "
             "candidate) | absent | false events |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in result.summaries():
        lines.append(f"| {s.robot} | {_fmt(s.level)} | {s.group} | {s.episodes} | "
                     f"{_pct(s.correct)} | {_pct(s.force_rel_err_median)} | "
                     f"{_pct(s.within_2sigma)} ({s.sigma_events}) | "
                     f"{_fmt(s.force_std_median_n)} N | "
                     f"{s.wrong_confident} | {s.unobservable} ({s.among_candidates}) | "
                     f"{s.absent} | "
                     f"{s.false_events} |")
    target = result.target_name
    reference = result.reference_name if c.reference else ""
    if reference and any(r.robot == reference for r in result.runs):
        lines += ["", "side by side, the same pushes (what the missing F/T costs):", "",
                  f"| group | correct {target} | correct {reference} | force error {target} "
                  f"| force error {reference} |", "|---|---|---|---|---|"]
        for group in c.groups:
            mine = [s for s in result.summaries()
                    if s.robot == target and s.group == group.name][:1]
            theirs = [s for s in result.summaries()
                      if s.robot == reference and s.group == group.name][:1]
            if mine and theirs:
                a, b = mine[0], theirs[0]
                lines.append(f"| {group.name} | {_pct(a.correct)} | {_pct(b.correct)} | "
                             f"{_pct(a.force_rel_err_median)} | "
                             f"{_pct(b.force_rel_err_median)} |")
    sweep = [s for s in result.summaries() if s.robot == target and s.group == c.sweep_group]
    if len(sweep) > 1:
        lines += ["", f"{c.sweep_group} median force error against the leg friction level "
                  f"({target}):", "",
                  "| leg friction scale | leg Coulomb [N·m] | median force error | "
                  "within 2σ | correct link |", "|---|---|---|---|---|"]
        for s in sorted(sweep, key=lambda s: -1.0 if s.level is None else s.level):
            levels = [r.leg_coulomb_nm for r in result.runs if r.robot == target
                      and r.level == s.level and r.group == c.sweep_group]
            coulomb = sorted(set(np.round(list(levels[0].values()), 3))) if levels and \
                levels[0] else []
            lines.append(f"| {_fmt(s.level)} | {', '.join(f'{v:g}' for v in coulomb) or '—'} | "
                         f"{_pct(s.force_rel_err_median)} | {_pct(s.within_2sigma)} | "
                         f"{_pct(s.correct)} |")
    lines += ["", "leg Coulomb levels of the simulated worlds [N·m]:"]
    seen: set[tuple[str, float | None]] = set()
    for r in result.runs:
        if (r.robot, r.level) in seen:
            continue
        seen.add((r.robot, r.level))
        text = ", ".join(f"{j} {v:g}" for j, v in r.leg_coulomb_nm.items()) or "none"
        lines.append(f"  {r.robot} level {_fmt(r.level)}: {text}")
    for cal in result.calibrations:
        lines.append(f"  calibration level {_fmt(cal.level)}: seeds {list(cal.seeds)}, "
                     f"{cal.joints_path} [{cal.seconds:.0f} s]")
        own = cal.summary.get("errors_vs_own_truth", {})
        against = dict(own, push=cal.summary.get("errors_vs_push_truth"))
        for where, medians in against.items():
            text = ", ".join(f"{k} {_pct(v)}" for k, v in (medians or {}).items()) or "no truth"
            lines.append(f"    median |error| vs the {where} log's truth: {text}")
    lines += ["", "| robot | level | group | seed | link | F [N] | event link | "
              "unobservable (candidates) | stance | force error | force_std_n [N] | "
              "events | confident wrong |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for e in result.scores:
        lines.append(f"| {e.robot} | {_fmt(e.level)} | {e.group} | {e.seed} | {e.link} | "
                     f"{_fmt(e.magnitude)} | {e.event_link or '∅'} | "
                     f"{'yes' if e.unobservable else 'no'}"
                     + (f" ({e.candidates})" if e.candidates else "")
                     + f" | {e.stance or '—'} | {_pct(e.force_rel_err)} | "
                     f"{_fmt(e.force_std_n)} | {e.events} | {e.wrong_confident} |")
    skipped = [f"{r.robot} {r.group} log {r.index}: {x}" for r in result.runs for x in r.skipped]
    if skipped:
        lines += ["", "redrawn (no reachable surface point): " + "; ".join(skipped)]
    misses = check_without_ft(result, bars)
    lines += ["", "bars: " + ("all hold" if not misses else "MISSED: " + "; ".join(misses))]
    return "\n".join(lines)
