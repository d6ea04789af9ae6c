"""The paper's Figs. 4, 5 and 7 remade on the G1: simulate → convert → estimate → evaluate → figures.

``reproduce(["fig4", "fig5", "fig7"], out)`` runs, per figure, one simulated experiment
(pulls, as in the paper's simulations; the estimator runs with ``contact="pull"``), then
writes ``out/figN.png``, ``out/figN.pdf`` and ``out/summary.md``, which states with numbers
whether each of the paper's claims held:

- fig4 (Sec. III-A, ``sweep-links``): one pull per link, the robot balancing; per link,
  after it stabilized (second half of the hold): was the link right, force and point error.
  Claims: forces on upper links and on larger links are easier to attribute and locate.
- fig5 (Sec. III-B, ``thigh-directions``): 20 N pulls on the left thigh in eight
  directions. Claim: they are attributed to the thigh except near-degenerate directions
  (force nearly along the link's axis, or a runner-up link explaining the data as well).
- fig7 (Sec. III-C, ``dynamic``): squats and yaw turns with four pulls, estimated by the
  dynamic, static and momentum variants and by the dynamic one with the paper's literal
  slack weights (``weights="paper"``). Claim: the dynamic estimator beats the static one
  during motion (force RMS error, link stability).

Every stage is cached: the log and the dataset under ``out/runs/<experiment>/`` with a
stamp of what made them (``experiments.chain.run_chain``: scenario, options, robot, code),
the estimator's stages by its own stage cache; a second run reuses them all. The analysis
functions (``fig4_results``, ``fig5_results``, ``fig7_results``, the ``*_claims`` and
``*_figure`` functions, ``write_summary``) take plain tables, so they run on canned data
too. Beside each figure's claims, summary.md gives its run's episode accuracy per label
(``vskin evaluate``: strict, set and the share of "A or B", ``episode_lines``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from virtualskin.errors import ReportError
from virtualskin.files import Marker, check_output
from virtualskin.reports import figures as F

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from virtualskin.data.sim import Scenario
    from virtualskin.models.robot import RobotModel

ROBOT = "g1"
THIGH = "left_hip_yaw_link"
"""The G1's left thigh: the body after the hip yaw joint (paper Fig. 5)."""
QUICK_LINKS = ("torso_link", "pelvis", "left_hip_yaw_link", "right_knee_link",
               "left_hip_roll_link", "left_shoulder_roll_link", "right_shoulder_yaw_link",
               "left_elbow_link", "right_wrist_yaw_link", "waist_yaw_link")
"""fig4 --quick: ten links over the whole body (torso to shank, shoulder to hand); links the
robot does not search are left out."""
AMBIGUOUS_MARGIN_M = 0.003
"""[m] a runner-up cost margin below this makes an attribution near-degenerate (the
estimator's own warning threshold)."""
DEGENERATE_LEVER_M = 0.05
"""[m] a wrong link is a near-degenerate answer when the true line of action passes within
this lever arm of every joint axis that tells the two links apart (root-sum-square): the
wrong link's cost is then at most this much higher, the size of the lever-arm errors that
sensor noise makes in these runs (median point errors of a few centimetres)."""
AXIAL_ANGLE_DEG = 30.0
"""[deg] a force within this angle of a link's long axis is near-degenerate: its line of
action passes close to the joint axes, so the torques it makes hardly tell links apart."""
LINK_ACCURACY_TIE = 0.02
"""Link accuracies closer than this (2 percentage points) count as equal in fig7's claim."""
SETTLE_RAMP_S = 0.3
"""[s] ramp-out excluded from the end of each force's window."""


# =========================================================================== experiments
@dataclass(frozen=True)
class Experiment:
    """One simulated run and the estimator runs on it.

    ``runs``: ``(label, variant, weights)`` per estimator run (weights None: the
    estimator's default); ``rate``: log rate [Hz]; ``mismatch``, ``mismatch_seed``: the
    simulated robot's mass mismatch (``SimulationOptions``); ``contact``: the estimator's
    ``--contact`` (None: its default); ``max_contacts``: the estimator's ``--max-contacts``
    (None: its default; the paper's figures: 1, the paper's single-contact method).
    """

    figure: str
    scenario: Scenario
    rate: float
    runs: tuple[tuple[str, str, str | None], ...]
    seed: int = 0
    mismatch: float = 0.0
    mismatch_seed: int = 0
    contact: str | None = "pull"
    max_contacts: int | None = 1


def _pulls(episodes: Sequence[Any], hold: float | None = None, gap: float | None = None,
           start: float = 1.0) -> tuple[Any, ...]:
    """Episodes as pulls, re-timed back to back when ``hold``/``gap`` [s] are given."""
    out, t = [], start
    for episode in episodes:
        timed = replace(episode, direction="pull")
        if hold is not None and gap is not None:
            timed = replace(timed, start=t, hold=hold)
            t += 2 * timed.ramp + hold + gap
        out.append(timed)
    return tuple(out)


def _fig4_experiment(robot: RobotModel, quick: bool, seed: int) -> Experiment:
    from virtualskin.data.sim import load_scenario
    from virtualskin.data.sim.scenarios import Sweep

    base = load_scenario("sweep-links")
    links = tuple(n for n in QUICK_LINKS if n in robot.search_links) if quick else ()
    sweep = replace(base.sweep or Sweep(), links=links, direction="pull",
                    **({"hold": 1.5, "gap": 0.8} if quick else {}))
    scenario = replace(base, sweep=sweep).expand(robot)
    return Experiment("fig4", scenario, _rate(quick), (("dynamic", "dynamic", "noise"),), seed)


def _fig5_experiment(robot: RobotModel, quick: bool, seed: int) -> Experiment:
    from virtualskin.data.sim import load_scenario

    base = load_scenario("thigh-directions")
    episodes = _pulls(base.episodes, *((1.5, 0.8) if quick else (None, None)))
    scenario = replace(base, episodes=episodes, duration=None)
    return Experiment("fig5", scenario, _rate(quick), (("dynamic", "dynamic", "noise"),), seed)


def _fig7_experiment(robot: RobotModel, quick: bool, seed: int) -> Experiment:
    from virtualskin.data.sim import load_scenario

    base = load_scenario("dynamic")
    scenario = replace(base, episodes=_pulls(base.episodes))
    return Experiment("fig7", scenario, _rate(quick), (
        ("dynamic", "dynamic", "noise"), ("static", "static", "noise"),
        ("momentum", "momentum", "noise"), ("paper-weights", "dynamic", "paper")), seed)


TWO_HANDS_MISMATCH = 0.05
"""Relative std of the simulated bodies' masses in ``two-hands`` (``--mismatch 0.05``)."""
TWO_HANDS_QUICK_HOLD = 0.5
"""``two-hands --quick``: each episode's hold is this share of the built-in one
(``quick_two_hands``)."""


def quick_two_hands(scenario: Scenario, share: float = TWO_HANDS_QUICK_HOLD) -> Scenario:
    """A scenario shortened: every hold scaled by ``share``; an episode starts earlier by
    as much as the latest end of the episodes that ended before it moved, so overlapping
    episodes still overlap and the gaps between the phases keep their length; the duration
    is the default one (the last end plus the tail)."""
    episodes: list[Any] = []
    moved: list[tuple[float, float]] = []  # (end in the full scenario, how much earlier)
    for episode in scenario.episodes:
        shift = max((d for end, d in moved if end <= episode.start), default=0.0)
        episodes.append(replace(episode, start=round(episode.start - shift, 6),
                                hold=share * episode.hold))
        moved.append((episode.end, shift + (1.0 - share) * episode.hold))
    return replace(scenario, episodes=tuple(episodes), duration=None)


def _two_hands_experiment(robot: RobotModel, quick: bool, seed: int) -> Experiment:
    from virtualskin.data.sim import load_scenario

    base = load_scenario("two-hands")
    scenario = quick_two_hands(base) if quick else base
    return Experiment("two-hands", scenario, _rate(quick), (
        ("fused", "fused", None), ("dynamic", "dynamic", None)), seed,
        mismatch=TWO_HANDS_MISMATCH, mismatch_seed=seed, contact=None, max_contacts=None)


def _rate(quick: bool) -> float:
    return 200.0 if quick else 500.0


EXPERIMENTS: dict[str, Callable[[RobotModel, bool, int], Experiment]] = {
    "fig4": _fig4_experiment, "fig5": _fig5_experiment, "fig7": _fig7_experiment,
    "two-hands": _two_hands_experiment}
"""The experiment behind each figure, ``(robot, quick, seed) -> Experiment``."""

FIGURES = tuple(EXPERIMENTS)
PAPER_FIGURES = ("fig4", "fig5", "fig7")
"""The paper's figures: what ``vskin reproduce all`` remakes (``two-hands`` is run by its
name). Their forces are all pulls, estimated with ``--contact pull`` (the paper's
simulations pull)."""


def experiment(figure: str, robot: RobotModel, *, quick: bool = False, seed: int = 0) -> Experiment:
    """The experiment behind ``figure`` (``FIGURES``), full or ``quick``."""
    if figure not in EXPERIMENTS:
        raise ReportError(f"figure '{figure}' does not exist; figures: " + ", ".join(FIGURES))
    return EXPERIMENTS[figure](robot, quick, seed)


@dataclass(frozen=True)
class RunData:
    """What the figures of one experiment read: the dataset's signals (with truth) and the
    estimates table of every estimator run, by label."""

    figure: str
    dataset: Path | None
    signals: pd.DataFrame
    estimates: dict[str, pd.DataFrame]
    notes: tuple[str, ...] = ()
    metrics: dict[str, dict[str, Any]] = field(default_factory=dict)
    """``vskin evaluate``'s metrics per label (empty for canned data)."""


def run_experiment(exp: Experiment, workdir: Path, robot: RobotModel, *, force: bool = False,
                   log: Callable[[str], None] = print) -> RunData:
    """Simulate, convert, estimate and evaluate one experiment, reusing what is cached
    (``experiments.chain.run_chain`` with ``reuse``)."""
    from virtualskin.data.sim import SimulationOptions
    from virtualskin.pipeline.experiments.chain import Estimation, run_chain
    from virtualskin.reports.report import read_signals

    options = SimulationOptions(rate=exp.rate, seed=exp.seed, overwrite=True,
                                mismatch=exp.mismatch, mismatch_seed=exp.mismatch_seed)
    estimations = [Estimation((variant,), label, (
        *((("contact", exp.contact),) if exp.contact is not None else ()),
        *((("max_contacts", exp.max_contacts),) if exp.max_contacts is not None else ()),
        *((("weights", weights),) if weights is not None else ())))
        for label, variant, weights in exp.runs]
    chain = run_chain(robot, exp.scenario, workdir, options, estimations, reuse=True,
                      force=force)
    if chain.simulation is None:
        log(f"{exp.figure}: simulate, convert: reused ({workdir})")
    else:
        sim = chain.simulation
        log(f"{exp.figure}: simulated {sim.duration:.1f} s of '{exp.scenario.name}' in "
            f"{sim.wall_time:.1f} s" + ("  (the robot FELL)" if sim.fell else ""))
        log(f"{exp.figure}: converted in {chain.convert_s:.1f} s")
    notes = ["the robot fell during the simulation"] if chain.fell else []
    estimates: dict[str, pd.DataFrame] = {}
    for (label, variant, weights), result, seconds in zip(
            exp.runs, chain.tail.results, chain.tail.estimate_s, strict=True):
        if result.estimates is None:
            raise ReportError(f"estimate wrote no table for {label}")
        estimates[label] = result.estimates
        log(f"{exp.figure}: estimate {label} ({variant}, weights {weights or 'default'}): "
            f"{seconds:.1f} s")
    log(f"evaluated {', '.join(label for label, _, _ in exp.runs)}")
    signals, _ = read_signals(chain.dataset)
    return RunData(exp.figure, chain.dataset, signals, estimates, tuple(notes), chain.metrics)


# =========================================================================== analysis
@dataclass(frozen=True)
class ForceWindow:
    """One true force: ``link``, its span ``t0``-``t1`` [s] and the settled part of it."""

    link: str
    t0: float
    t1: float
    settled_t0: float
    settled_t1: float


def force_windows(signals: pd.DataFrame) -> list[ForceWindow]:
    """The true forces of a simulated dataset, from ``truth.link`` (one per contiguous span).

    The settled part is the second half of the span without the last ``SETTLE_RAMP_S``:
    "after the robot stabilized" (paper Fig. 4).
    """
    if not F.has_truth(signals) or "truth.link" not in signals.columns:
        raise ReportError("reproduce needs a simulated dataset with truth.* columns")
    t = signals["t"].to_numpy(dtype=float)
    labels = F.link_labels(signals["truth.link"])
    windows = []
    edges = np.flatnonzero(labels[1:] != labels[:-1]) + 1
    for a, b in zip(np.concatenate([[0], edges]), np.concatenate([edges, [len(t)]]), strict=True):
        if labels[a] == F.NO_LINK:
            continue
        t0, t1 = float(t[a]), float(t[b - 1])
        windows.append(ForceWindow(str(labels[a]), t0, t1, 0.5 * (t0 + t1),
                                   max(0.5 * (t0 + t1), t1 - SETTLE_RAMP_S)))
    return windows


def _window_stats(robot: RobotModel | None, signals: pd.DataFrame, estimate: pd.DataFrame,
                  w: ForceWindow) -> dict[str, Any]:
    t = estimate["t"].to_numpy(dtype=float)
    inside = (t >= w.settled_t0) & (t <= w.settled_t1)
    part = estimate[inside]
    view = F.summarize_window("", estimate, w.settled_t0, w.settled_t1)
    truth = F.truth_window(signals, w.settled_t0, w.settled_t1)
    true_force = truth[2] if truth else np.zeros(3)
    labels = F.link_labels(part["link"])
    errors = F.point_error(part, signals)
    margin = part["margin"].to_numpy(dtype=float) if "margin" in part.columns else np.array([])
    finite_margin = margin[np.isfinite(margin)]
    return {
        "link": w.link, "reported": view.link or "(none)", "correct": view.link == w.link,
        "share_correct": float(np.mean(labels == w.link)) if len(labels) else float("nan"),
        "force_true_n": float(np.linalg.norm(true_force)),
        "force_err_n": float(np.linalg.norm(view.force_world - true_force)),
        "point_err_mm": float(np.nanmedian(errors) * 1e3) if np.isfinite(errors).any()
        else float("nan"),
        "margin_mm": float(np.median(finite_margin) * 1e3) if len(finite_margin) else float("nan"),
        "t_settled": w.settled_t1,
    }


def fig4_results(robot: RobotModel, signals: pd.DataFrame, estimate: pd.DataFrame) -> pd.DataFrame:
    """Per pulled link, after stabilizing: reported link, correct?, force and point error.

    Columns: ``link``, ``reported``, ``correct``, ``share_correct`` (share of settled samples
    on the true link), ``force_true_n``, ``force_err_n`` [N] (mean estimate vs mean truth),
    ``point_err_mm`` (median distance to the true point), ``margin_mm`` (median runner-up
    margin), ``height_m`` (the true point's mean height), ``volume_l`` (the link's ellipsoid
    volume [litre]), ``lever_mm`` (for a wrong link, how well it could mimic the true one:
    ``separating_lever``), ``t_settled`` [s].
    """
    rows = []
    for w in force_windows(signals):
        row = _window_stats(robot, signals, estimate, w)
        truth = F.truth_window(signals, w.settled_t0, w.settled_t1)
        row["height_m"] = float(truth[1][2]) if truth else float("nan")
        geometry = robot.geometry.get(w.link)
        row["volume_l"] = geometry.ellipsoid.volume * 1e3 if geometry is not None else float("nan")
        row["lever_mm"] = _lever_of_miss(robot, signals, w, str(row["reported"])) * 1e3
        rows.append(row)
    return pd.DataFrame(rows)


def separating_lever(robot: RobotModel, q: Any, true_link: str, other_link: str,
                     point_world: Any, force_world: Any) -> float:
    """How well a force on ``other_link`` could mimic the true one [m].

    The joints that tell the two links apart are those supporting exactly one of them; a
    force on one link makes no torque on the joints that only support the other. The true
    force therefore explains the data on ``other_link`` only as far as its line of action
    (through ``point_world`` along ``force_world``, world frame, at configuration ``q``)
    passes through those joints' axes: this returns the root-sum-square of its moment arms
    about them (0 for links on one rigid body, NaN for an unknown link).
    """
    import pinocchio as pin

    names = [link.name for link in robot.links]
    if true_link not in names or other_link not in names:
        return float("nan")
    model = robot.model
    ja, jb = robot.link(true_link).joint_id, robot.link(other_link).joint_id
    a, b = set(model.supports[ja]), set(model.supports[jb])
    separating = sorted((a ^ b) - {0, 1})
    if not separating:
        return 0.0
    data = model.createData()
    pin.computeJointJacobians(model, data, np.asarray(q, dtype=float))
    unit = np.asarray(force_world, dtype=float)
    unit = unit / max(float(np.linalg.norm(unit)), 1e-12)
    arms = []
    for joint in separating:
        column = pin.getJointJacobian(model, data, joint, pin.LOCAL_WORLD_ALIGNED)
        axis = column[3:, model.joints[joint].idx_v]
        origin = data.oMi[joint].translation
        arms.append(float(axis @ np.cross(np.asarray(point_world) - origin, unit)))
    return float(np.sqrt(np.sum(np.square(arms))))


def _lever_of_miss(robot: RobotModel, signals: pd.DataFrame, w: ForceWindow, reported: str
                   ) -> float:
    from virtualskin.reports.robot_plot import configuration_from_row

    truth = F.truth_window(signals, w.settled_t0, w.settled_t1)
    if truth is None or reported in ("", "(none)") or reported == w.link:
        return float("nan")
    q = configuration_from_row(robot, F.row_at(signals, w.settled_t1), "truth.base")
    return separating_lever(robot, q, w.link, reported, truth[1], truth[2])


def fig5_results(robot: RobotModel, signals: pd.DataFrame, estimate: pd.DataFrame) -> pd.DataFrame:
    """Per thigh pull: direction, reported link, and how degenerate the direction is.

    Columns as ``fig4_results`` plus ``direction`` (unit force, world, as text),
    ``axis_angle_deg`` (angle between the force and the link's long ellipsoid axis, 0-90°),
    ``lever_mm`` (for a wrong link: ``separating_lever``) and ``degenerate`` (lever below
    ``DEGENERATE_LEVER_M``, axis angle below ``AXIAL_ANGLE_DEG`` or margin below
    ``AMBIGUOUS_MARGIN_M``).
    """
    from virtualskin.reports.robot_plot import configuration_from_row, link_poses

    rows = []
    for w in force_windows(signals):
        row = _window_stats(robot, signals, estimate, w)
        truth = F.truth_window(signals, w.settled_t0, w.settled_t1)
        force = truth[2] if truth else np.zeros(3)
        unit = force / max(float(np.linalg.norm(force)), 1e-9)
        row["direction"] = "(" + ", ".join(f"{v:+.2f}" for v in unit) + ")"
        angle = float("nan")
        geometry = robot.geometry.get(w.link)
        if geometry is not None:
            pose = link_poses(robot, configuration_from_row(
                robot, F.row_at(signals, w.settled_t1), "truth.base"))[w.link]
            e = geometry.ellipsoid
            axis = pose.rotation @ e.rotation[:, int(np.argmax(e.semi_axes))]
            angle = float(np.degrees(np.arccos(min(1.0, abs(float(axis @ unit))))))
        row["axis_angle_deg"] = angle
        lever = _lever_of_miss(robot, signals, w, str(row["reported"]))
        row["lever_mm"] = lever * 1e3
        margin = row["margin_mm"]
        row["degenerate"] = bool(angle < AXIAL_ANGLE_DEG
                                 or (np.isfinite(lever) and lever < DEGENERATE_LEVER_M)
                                 or (np.isfinite(margin) and margin < AMBIGUOUS_MARGIN_M * 1e3))
        rows.append(row)
    return pd.DataFrame(rows)


def fig7_results(signals: pd.DataFrame, estimates: Mapping[str, pd.DataFrame],
                 settle_s: float = 1.0) -> pd.DataFrame:
    """Per estimator run over the dynamic motion (after ``settle_s`` [s]).

    Columns: ``label``; ``rms_all_n``, ``rms_free_n``, ``rms_force_n`` [N]: RMS of
    |F_est − F_true| over all samples, those without a true force, those with one;
    ``link_accuracy``: share of samples with a true force whose reported link is the true
    one; ``link_switches``: changes of the reported link while a true force acts;
    ``false_contact``: share of force-free samples reported in contact.
    """
    rows = []
    for label, frame in estimates.items():
        t = frame["t"].to_numpy(dtype=float)
        keep = t >= settle_s
        part = frame[keep]
        truth = F.truth_at(signals, part["t"].to_numpy(dtype=float))
        error = np.linalg.norm(F.vectors(part, "f") - F.vectors(truth, "truth.f"), axis=1)
        true_links = F.link_labels(truth["truth.link"])
        reported = F.link_labels(part["link"])
        acting = true_links != F.NO_LINK
        switches = 0
        for a, b in F.contact_spans(np.arange(len(acting), dtype=float), acting):
            seq = reported[int(a): int(b) + 1]
            switches += int(np.sum(seq[1:] != seq[:-1]))

        def rms(x: Any) -> float:
            return float(np.sqrt(np.mean(np.square(x)))) if len(x) else float("nan")

        rows.append({
            "label": label, "rms_all_n": rms(error), "rms_free_n": rms(error[~acting]),
            "rms_force_n": rms(error[acting]),
            "link_accuracy": float(np.mean(reported[acting] == true_links[acting]))
            if acting.any() else float("nan"),
            "link_switches": switches,
            "false_contact": float(np.mean(reported[~acting] != F.NO_LINK))
            if (~acting).any() else float("nan"),
        })
    return pd.DataFrame(rows)


EVALUATE_COLUMNS = {"link_accuracy": "eval_link_accuracy",
                    "force_err_median_n": "eval_force_err_median_n",
                    "point_err_median_m": "eval_point_err_median_m"}
"""``vskin evaluate`` metrics (over the truth plateau) added to fig7's table."""


def with_evaluation(results: pd.DataFrame, metrics: Mapping[str, Mapping[str, Any]]
                    ) -> pd.DataFrame:
    """``results`` (one row per ``label``) with ``EVALUATE_COLUMNS`` from each label's
    metrics (NaN where a label was not evaluated)."""
    out = results.copy()
    for key, column in EVALUATE_COLUMNS.items():
        out[column] = [float(metrics.get(label, {}).get(key) or np.nan)
                       for label in out["label"]]
    return out


def episode_lines(metrics: Mapping[str, Mapping[str, Any]]) -> tuple[str, ...]:
    """Per evaluated label, its episode accuracy as a line of text: episodes right strict
    ("A or B" wrong) and set (right when the truth is in it), and the share of "A or B"
    (``vskin evaluate``'s ``episodes``; labels without them are left out)."""
    lines = []
    for label, values in metrics.items():
        episodes = values.get("episodes")
        if not isinstance(episodes, Mapping) or not episodes.get("count"):
            continue
        n = int(episodes["count"])

        def part(key: str, what: str, episodes: Mapping[str, Any] = episodes, n: int = n) -> str:
            share = float(episodes.get(key) or 0.0)
            return f"{what} {round(share * n)}/{n} ({100 * share:.0f} %)"

        ambiguous = part("ambiguous_share", '"A or B"')
        lines.append(f"{label}: episodes right {part('strict', 'strict')}, "
                     f"{part('set', 'set')}; {ambiguous}")
    return tuple(lines)


def two_hands_bars() -> dict[str, float]:
    """The issue's bars on ``two-hands`` (realistic sensors, 5 % mismatch), the campaign's
    (``experiments.contacts.ContactsBars``): both links right in at least 80 % of the
    episodes of several contacts, each force within 20 % (median), the number of contacts
    right on at least 90 % of the plateau samples."""
    from virtualskin.pipeline.experiments.contacts import ContactsBars

    bars = ContactsBars()
    values = {"both_right": bars.both_right_min,
              "force_rel_err_median": bars.force_rel_err_median_max,
              "count_right": bars.count_right_min}
    return {key: float(value) for key, value in values.items() if value is not None}


def contacts_values(metrics: Mapping[str, Any] | None) -> dict[str, float]:
    """The numbers of ``vskin evaluate``'s ``contacts`` block (``metrics-<label>.json``) that
    ``two-hands`` shows, NaN where absent: ``count_right``, ``phantom``, ``episodes``,
    ``both_right``, ``links_right``, ``force_rel_err_median``, ``point_err_median_m``."""
    block = (metrics or {}).get("contacts")
    block = block if isinstance(block, Mapping) else {}
    episodes = block.get("multi_episodes")
    episodes = episodes if isinstance(episodes, Mapping) else {}

    def number(value: Any) -> float:
        return float(value) if isinstance(value, int | float) and not isinstance(value, bool) \
            else float("nan")

    return {"count_right": number(block.get("count_right")),
            "phantom": number(block.get("phantom")),
            "episodes": number(episodes.get("count")),
            "both_right": number(episodes.get("both_right")),
            "links_right": number(block.get("links_right")),
            "force_rel_err_median": number(block.get("force_rel_err_median")),
            "point_err_median_m": number(block.get("point_err_median_m"))}


def two_hands_results(labels: Sequence[str], metrics: Mapping[str, Mapping[str, Any]]
                      ) -> pd.DataFrame:
    """One row per estimator label: ``label`` and ``contacts_values`` of its metrics."""
    return pd.DataFrame([{"label": label, **contacts_values(metrics.get(label))}
                         for label in labels])


def contacts_line(label: str, values: Mapping[str, float]) -> str:
    """One label's several-contacts numbers as text ("n/a" where absent): count right,
    both links right (episodes), force error (median), point error (median), phantom."""
    def pct(value: float) -> str:
        return f"{100 * value:.0f} %" if np.isfinite(value) else "n/a"

    episodes = values.get("episodes", float("nan"))
    both = values.get("both_right", float("nan"))
    both_text = (f"{round(both * episodes)}/{int(episodes)} ({pct(both)})"
                 if np.isfinite(both) and np.isfinite(episodes) else "n/a")
    force = values.get("force_rel_err_median", float("nan"))
    point = values.get("point_err_median_m", float("nan"))
    return (f"{label}: count right {pct(values.get('count_right', float('nan')))}, both links "
            f"right {both_text} of the episodes of several contacts, force error "
            + (f"{100 * force:.1f} %" if np.isfinite(force) else "n/a") + " (median), point "
            "error " + (f"{100 * point:.1f} cm" if np.isfinite(point) else "n/a")
            + f" (median), phantom {pct(values.get('phantom', float('nan')))}")


# =========================================================================== claims
@dataclass(frozen=True)
class Claim:
    """One of the paper's claims and whether the reproduction supports it, with numbers."""

    figure: str
    statement: str
    held: bool | None
    evidence: str

    @property
    def verdict(self) -> str:
        return {True: "held", False: "did not hold", None: "undecided"}[self.held]


def _group_line(name: str, frame: pd.DataFrame) -> str:
    return (f"{name}: {int(frame['correct'].sum())}/{len(frame)} correct, "
            f"{100 * frame['share_correct'].mean():.0f} % of settled samples on the true link, "
            f"median point error "
            f"{frame['point_err_mm'].median():.0f} mm, median force error "
            f"{frame['force_err_n'].median():.1f} N")


def _easier(a: pd.DataFrame, b: pd.DataFrame) -> bool:
    """Whether group ``a`` is easier than ``b``: a larger mean share of settled samples on
    the true link (the attribution), or the same share and a smaller median point error."""
    share_a, share_b = float(a["share_correct"].mean()), float(b["share_correct"].mean())
    if abs(share_a - share_b) > 1e-9:
        return share_a > share_b
    return bool(a["point_err_mm"].median() <= b["point_err_mm"].median())


def fig4_claims(results: pd.DataFrame) -> list[Claim]:
    """Upper links easier than lower ones; larger links easier than smaller ones (median splits)."""
    claims = []
    for column, hi_name, lo_name, statement in (
            ("height_m", "upper half", "lower half",
             "forces on upper links are easier to estimate than on lower links"),
            ("volume_l", "larger half", "smaller half",
             "forces on larger links are easier to estimate than on smaller links")):
        valid = results[np.isfinite(results[column])]
        if len(valid) < 2:
            claims.append(Claim("fig4", statement, None, "fewer than two links pulled"))
            continue
        order = valid.sort_values(column, ascending=False)
        half = len(order) // 2
        hi, lo = order.iloc[:half], order.iloc[half:]
        threshold = 0.5 * (float(hi[column].min()) + float(lo[column].max()))
        unit = "m" if column == "height_m" else "l"
        tie = abs(float(hi["share_correct"].mean()) - float(lo["share_correct"].mean())) <= 1e-9
        evidence = (f"split at {column.split('_')[0]} {threshold:.2f} {unit}. "
                    f"{_group_line(hi_name, hi)}; {_group_line(lo_name, lo)}"
                    + (" (attribution tied: decided by the point error alone)" if tie else ""))
        claims.append(Claim("fig4", statement, _easier(hi, lo), evidence))
    wrong = results[~results["correct"]]
    located = wrong[wrong["reported"] != "(none)"]
    levers = located["lever_mm"].to_numpy(dtype=float)
    near = np.isfinite(levers) & (levers < DEGENERATE_LEVER_M * 1e3)
    claims.append(Claim(
        "fig4", "the reported links match the pulled links, except near-degenerate cases",
        bool(len(results)) and bool(near.all()) and len(located) == len(wrong),
        f"{int(results['correct'].sum())}/{len(results)} pulled links reported correctly"
        + ("; misses: " + "; ".join(
            f"{r.link} -> {r.reported}" + (f" (lever {r.lever_mm:.0f} mm)"
                                          if np.isfinite(r.lever_mm) else "")
            for r in wrong.itertuples()) if len(wrong) else "")
        + f". Near-degenerate: the true line of action within {DEGENERATE_LEVER_M * 1e3:.0f} "
          "mm of the joint axes separating the true and the reported link; a pull reported "
          "on no link counts against the claim"))
    torso = results[results["link"] == "torso_link"]
    if len(torso):
        row = torso.iloc[0]
        by_margin = int((results["margin_mm"] > row["margin_mm"]).sum()) + 1
        by_error = int((results["point_err_mm"] < row["point_err_mm"]).sum()) + 1
        claims.append(Claim(
            "fig4", "the torso is the easiest link", bool(row["correct"]) and by_margin <= 2,
            f"torso: reported {row['reported']}, runner-up margin {row['margin_mm']:.0f} mm "
            f"(rank {by_margin} of {len(results)}, the clearest attribution when 1), point "
            f"error {row['point_err_mm']:.0f} mm (rank {by_error}), force error "
            f"{row['force_err_n']:.1f} N. Rule: held when correct and its margin ranks in the "
            f"top two"))
    return claims


def fig5_claims(results: pd.DataFrame, link: str = THIGH) -> list[Claim]:
    """Thigh pulls attributed to the thigh, except near-degenerate directions."""
    wrong = results[~results["correct"]]
    statement = "pulls on the left thigh are attributed to the thigh except near-degenerate directions"
    details = "; ".join(f"{r.direction} -> {r.reported} (lever {r.lever_mm:.0f} mm, axis angle "
                        f"{r.axis_angle_deg:.0f} deg, margin {r.margin_mm:.1f} mm: "
                        f"{'near-degenerate' if r.degenerate else 'not degenerate'})"
                        for r in wrong.itertuples())
    evidence = (f"{int(results['correct'].sum())}/{len(results)} attributed to {link}"
                + (f"; misses: {details}" if len(wrong) else "")
                + f". Near-degenerate: the true line of action passes within "
                  f"{DEGENERATE_LEVER_M * 1e3:.0f} mm of the joint axes separating the links "
                  f"(lever), or lies within {AXIAL_ANGLE_DEG:.0f} deg of the thigh's axis, or "
                  f"the runner-up margin is < {AMBIGUOUS_MARGIN_M * 1e3:.0f} mm. (Paper: one "
                  f"pull of its Fig. 5 went to the shank.)")
    held = bool(len(results)) and bool(wrong["degenerate"].all())
    return [Claim("fig5", statement, held if len(results) else None, evidence)]


def fig7_claims(results: pd.DataFrame) -> list[Claim]:
    """The dynamic estimator beats the static one during motion."""
    by = {r.label: r for r in results.itertuples()}
    statement = "the dynamic estimator beats the static one during motion"
    if "dynamic" not in by or "static" not in by:
        return [Claim("fig7", statement, None, "both dynamic and static runs are needed")]
    d, s = by["dynamic"], by["static"]
    better_force = d.rms_all_n < s.rms_all_n
    better_link = d.link_accuracy >= s.link_accuracy - LINK_ACCURACY_TIE
    evidence = (f"force RMS error dynamic {d.rms_all_n:.2f} N vs static {s.rms_all_n:.2f} N "
                f"(without force {d.rms_free_n:.2f} vs {s.rms_free_n:.2f} N, under force "
                f"{d.rms_force_n:.2f} vs {s.rms_force_n:.2f} N); link accuracy under force "
                f"{100 * d.link_accuracy:.0f} % vs {100 * s.link_accuracy:.0f} %; link switches "
                f"{d.link_switches} vs {s.link_switches}. Rule: held when the dynamic force "
                f"RMS error is lower and its link accuracy is not lower by more than "
                f"{100 * LINK_ACCURACY_TIE:.0f} points")
    others = [f"{r.label}: RMS {r.rms_all_n:.2f} N, link accuracy {100 * r.link_accuracy:.0f} %"
              for label, r in by.items() if label not in ("dynamic", "static")]
    if others:
        evidence += ". Also " + "; ".join(others)
    return [Claim("fig7", statement, bool(better_force and better_link), evidence)]


def two_hands_claims(results: pd.DataFrame, label: str = "fused") -> list[Claim]:
    """The issue's three bars on ``two-hands`` (``two_hands_bars``), for ``label`` (the
    first row's label when it is absent); undecided where the metrics lack the number."""
    if not len(results):
        return []
    by = {str(r["label"]): r for _, r in results.iterrows()}
    row = by.get(label, results.iloc[0])
    name = str(row["label"])
    others = "; ".join(contacts_line(str(r["label"]), r.to_dict()) for _, r in results.iterrows())
    claims = []
    bars = two_hands_bars()
    for key, statement, higher in (
            ("both_right", f"both links right in >= {100 * bars['both_right']:.0f} % "
             f"of the two-contact episodes ({name})", True),
            ("force_rel_err_median", f"each force within "
             f"{100 * bars['force_rel_err_median']:.0f} % (median, {name})", False),
            ("count_right", f"the number of contacts right in >= "
             f"{100 * bars['count_right']:.0f} % of the plateau samples ({name})",
             True)):
        value = float(row[key])
        bar = bars[key]
        held = None if not np.isfinite(value) else bool(value >= bar if higher else value <= bar)
        claims.append(Claim("two-hands", statement, held,
                            (f"{key} {value:.3f} against {bar:g}" if np.isfinite(value)
                             else f"{key}: n/a (no contacts block in the metrics)")
                            + f". {others}"))
    return claims


# =========================================================================== figures
def _new_figure(size: tuple[float, float]) -> Figure:
    from matplotlib.figure import Figure

    return Figure(figsize=size)


def _snapshot_grid(fig: Figure, robot: RobotModel, signals: pd.DataFrame, estimate: pd.DataFrame,
                   windows: Sequence[ForceWindow], results: pd.DataFrame, *, rows: int,
                   top: float, bottom: float, zoom: float | None, titles: Sequence[str]) -> None:
    cols = int(np.ceil(len(windows) / rows)) if windows else 1
    grid = fig.add_gridspec(rows, cols, left=0.0, right=1.0, top=top, bottom=bottom,
                            wspace=0.0, hspace=0.16)
    forces = [F.truth_window(signals, w.settled_t0, w.settled_t1) for w in windows]
    scale = F.arrow_scale([f[2] for f in forces if f is not None], length=0.3)
    for k, (w, truth) in enumerate(zip(windows, forces, strict=True)):
        ax = fig.add_subplot(grid[k // cols, k % cols], projection="3d")
        view = F.summarize_window("dynamic", estimate, w.settled_t0, w.settled_t1)
        F.snapshot(ax, robot, F.row_at(signals, w.settled_t1), view, truth, scale=scale,
                   zoom=zoom, mesh_points=150 if zoom is None else 300, elev=10)
        correct = bool(results.iloc[k]["correct"]) if k < len(results) else False
        ax.set_title(titles[k], fontsize=7.5, pad=0, color="black" if correct else "tab:red")
        ax.tick_params(labelsize=5)
        for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
            axis.label.set_size(6)


def _legend(fig: Figure, y: float) -> None:
    from matplotlib.lines import Line2D

    handles = [Line2D([0], [0], color=F.TRUTH_ARROW, linewidth=3, label="true pull (and true link)"),
               Line2D([0], [0], color=F.ESTIMATE_ARROW, linewidth=3, label="estimated force"),
               Line2D([0], [0], color=F.REPORTED_LINK, linewidth=6, label="reported link")]
    fig.legend(handles=handles, loc="upper left", ncol=3, fontsize=8, frameon=False,
               bbox_to_anchor=(0.005, y))


def fig4_figure(robot: RobotModel, run: RunData, results: pd.DataFrame,
                max_panels: int = 10) -> Figure:
    """Paper Fig. 4: snapshots after stabilizing under a pull, and per-link errors below."""
    estimate = run.estimates["dynamic"]
    windows = force_windows(run.signals)
    # the panels: up to four misses (they are the interesting ones), then the links of the
    # quick set, then any; in time order
    misses = [k for k in range(len(windows)) if k < len(results) and not results.iloc[k]["correct"]]
    chosen = misses[:4]
    chosen += [k for k, w in enumerate(windows) if w.link in QUICK_LINKS and k not in chosen]
    chosen += [k for k in range(len(windows)) if k not in chosen]
    chosen = sorted(chosen[:max_panels])
    fig = _new_figure((14.0, 10.5))
    fig.text(0.01, 0.99, "Fig. 4 (remade): the G1 balancing, stabilized under a 20 N pull per "
             "link", fontsize=12, weight="bold", va="top")
    fig.text(0.01, 0.965, "Red: true pull and true link; green: final estimate, tail at the "
             "estimated point; orange: reported link. Titles: true -> reported link (red when "
             "wrong).", fontsize=8.5, va="top", color="0.25")
    _legend(fig, 0.948)
    titles = [f"{results.iloc[k]['link']} -> {results.iloc[k]['reported']}" for k in chosen]
    _snapshot_grid(fig, robot, run.signals, estimate, [windows[k] for k in chosen],
                   results.iloc[chosen].reset_index(drop=True), rows=2, top=0.9, bottom=0.36,
                   zoom=None, titles=titles)
    ax = fig.add_axes((0.06, 0.07, 0.87, 0.25))
    order = results.reset_index(drop=True)
    x = np.arange(len(order))
    colours = ["tab:green" if c else "tab:red" for c in order["correct"]]
    ax.bar(x - 0.2, order["point_err_mm"].fillna(0), 0.4, color=colours,
           label="point error [mm] (green: link correct, red: wrong)")
    for k, value in enumerate(order["point_err_mm"]):
        if not np.isfinite(value):
            ax.text(k - 0.2, 0, "no\ncontact", ha="center", va="bottom", fontsize=6.5,
                    color="tab:red")
    ax.set_ylabel("point error [mm]")
    ax.set_xticks(x, [str(n).replace("_link", "") for n in order["link"]], rotation=35, ha="right",
                  fontsize=7)
    ax.grid(True, axis="y", linewidth=0.3)
    twin = ax.twinx()
    twin.bar(x + 0.2, order["force_err_n"], 0.4, color="0.55", label="force error [N]")
    twin.set_ylabel("force error [N]")
    handles = ax.get_legend_handles_labels()[0] + twin.get_legend_handles_labels()[0]
    ax.legend(handles=handles, loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=2,
              fontsize=7.5, frameon=False)
    ax.set_title(f"All {len(order)} pulled links, after stabilizing: {int(order['correct'].sum())} "
                 "attributed correctly", fontsize=9, loc="left")
    return fig


def fig5_figure(robot: RobotModel, run: RunData, results: pd.DataFrame) -> Figure:
    """Paper Fig. 5: pulls on the left thigh in several directions, estimated vs true arrows."""
    estimate = run.estimates["dynamic"]
    windows = force_windows(run.signals)
    fig = _new_figure((14.0, 8.0))
    fig.text(0.01, 0.99, "Fig. 5 (remade): 20 N pulls on the G1's left thigh in "
             f"{len(windows)} directions", fontsize=12, weight="bold", va="top")
    fig.text(0.01, 0.955, "Red: true pull; green: estimated force, tail at the estimated point "
             "on the reported link (orange). Titles: force direction (world) and reported link "
             "(red when not the thigh).", fontsize=8.5, va="top", color="0.25")
    _legend(fig, 0.935)
    titles = [f"{r.direction}\n-> {r.reported}" for r in results.itertuples()]
    _snapshot_grid(fig, robot, run.signals, estimate, windows, results, rows=2, top=0.85,
                   bottom=0.0, zoom=0.3, titles=titles)
    return fig


def fig7_figure(run: RunData, results: pd.DataFrame, robot: RobotModel | None = None) -> Figure:
    """Paper Fig. 7: force magnitude and reported link over time, per estimator run.

    Top: |F| of the dynamic and static estimators against the truth (the paper's pair), then
    the other runs (momentum observer, paper weights); below, one link timeline per run.
    """
    fig = _new_figure((11.0, 14.0))
    labels = list(run.estimates)
    true_links = [run.signals["truth.link"]] if "truth.link" in run.signals.columns else []
    order = F.used_links(robot, [f["link"] for f in run.estimates.values()] + true_links)
    paper_pair = [k for k in labels if k in ("dynamic", "static")]
    others = [k for k in labels if k not in paper_pair]
    magnitude_panels = [paper_pair] + ([others] if others else [])
    heights = [2.0] * len(magnitude_panels) + [max(1.2, 0.16 * (len(order) + 1))] * len(labels)
    axes = fig.subplots(len(heights), 1, sharex=True, gridspec_kw={"height_ratios": heights})
    by = {r.label: r for r in results.itertuples()}
    colour = {k: F.variant_colour(k, i) for i, k in enumerate(labels)}
    truth_norm = np.linalg.norm(F.vectors(run.signals, "truth.f"), axis=1)
    top = 1.6 * float(np.max(truth_norm)) if len(truth_norm) and np.max(truth_norm) > 0 else None
    for ax, group in zip(axes, magnitude_panels, strict=False):
        for k in group:
            frame = run.estimates[k]
            step = F._stride(len(frame))
            label = f"{k} (RMS error {by[k].rms_all_n:.1f} N)" if k in by else k
            ax.plot(frame["t"].to_numpy()[::step],
                    np.linalg.norm(F.vectors(frame, "f"), axis=1)[::step], linewidth=0.8,
                    color=colour[k], label=label)
        ax.plot(run.signals["t"], truth_norm, color="black", linestyle="--", linewidth=1.2,
                label="truth")
        if top is not None:
            ax.set_ylim(0, top)
        ax.set_ylabel("|F| [N]")
        ax.legend(fontsize=7.5, ncol=3, loc="upper left")
        ax.grid(True, linewidth=0.3)
    for k, axis in zip(labels, axes[len(magnitude_panels):], strict=True):
        F.plot_link_timeline(axis, run.estimates[k], run.signals, order, colour=colour[k], label=k)
        axis.tick_params(axis="y", labelsize=6.5)
        r = by.get(k)
        axis.set_title(f"reported link: {k}" + (
            f"  (link accuracy under force {100 * r.link_accuracy:.0f} %, {r.link_switches} "
            f"switches; grey: true link)" if r is not None else ""), fontsize=8.5, loc="left")
    axes[-1].set_xlabel("time [s]")
    fig.text(0.02, 0.995, "Fig. 7 (remade): dynamic motion (15 cm squats, ±25° yaw) with four "
             "pulls", fontsize=12, weight="bold", va="top")
    fig.text(0.02, 0.978, "Force magnitude and reported link over time: the dynamic estimator "
             "(the paper's), the static one (accelerations zero), the momentum observer,\nand "
             "the dynamic one with the paper's literal slack weights. Grey bands: the true "
             "link while a pull acts.", fontsize=8.5, va="top", color="0.25")
    fig.subplots_adjust(left=0.2, right=0.98, top=0.95, bottom=0.035, hspace=0.32)
    return fig


def two_hands_figure(run: RunData, results: pd.DataFrame, robot: RobotModel | None = None
                     ) -> Figure:
    """``two-hands``: per estimator label, |F| of every contact over time (one line style
    per slot, coloured by link) against the true contacts (thick pale lines), and the link
    of every contact over time (dots per slot) against the true links (grey bands); on top,
    each label's several-contacts numbers (``contacts_line``)."""
    from matplotlib.lines import Line2D

    labels = list(run.estimates)
    true = F.true_slots(run.signals)
    link_columns = [s.link for s in true] + [s.link for frame in run.estimates.values()
                                             for s in F.estimated_slots(frame)]
    order = F.used_links(robot, link_columns)
    colours = F.link_colours(order)
    heights = [2.2, max(1.4, 0.22 * (len(order) + 1))] * len(labels)
    fig = _new_figure((11.0, 3.0 + 0.95 * sum(heights)))
    axes = fig.subplots(len(heights), 1, sharex=True, gridspec_kw={"height_ratios": heights},
                        squeeze=False)[:, 0]
    by = {str(r["label"]): r.to_dict() for _, r in results.iterrows()}
    for k, label in enumerate(labels):
        frame = run.estimates[label]
        force_ax, link_ax = axes[2 * k], axes[2 * k + 1]
        F.plot_contact_forces(force_ax, frame, run.signals, colours)
        force_ax.set_title(f"{label}: |F| of each contact (c0 solid, c1 dashed, c2 dotted; "
                           "thick pale: truth)", fontsize=8.5, loc="left")
        F.plot_contact_links(link_ax, frame, run.signals, order)
        link_ax.tick_params(axis="y", labelsize=6.5)
        link_ax.set_title(f"{label}: link of each contact (dots per slot; grey: true links)",
                          fontsize=8.5, loc="left")
    axes[-1].set_xlabel("time [s]")
    handles = [Line2D([0], [0], color=colours[n], linewidth=3, label=n) for n in order]
    handles += [Line2D([0], [0], color="0.2", linewidth=1.1, linestyle=style,  # type: ignore[arg-type]
                       label=f"c{k}")
                for k, style in enumerate(F.SLOT_LINESTYLES[:max(
                    (len(F.estimated_slots(f)) for f in run.estimates.values()), default=1)])]
    fig.legend(handles=handles, loc="lower left", ncol=5, fontsize=7, frameon=False,
               bbox_to_anchor=(0.2, 0.9))
    fig.text(0.02, 0.995, "two-hands: several contacts at once", fontsize=12, weight="bold",
             va="top")
    lines = [contacts_line(label, by.get(label, contacts_values(None))) for label in labels]
    fig.text(0.02, 0.975, "\n".join(["both forearms pushed (20 N, overlapping), then the "
                                     "torso pushed (25 N) while the right forearm is pulled "
                                     "(15 N); realistic sensors, 5 % mass mismatch", *lines]),
             fontsize=7.5, va="top", color="0.25")
    fig.subplots_adjust(left=0.2, right=0.98, top=0.87, bottom=0.04, hspace=0.35)
    return fig


# =========================================================================== summary
def _markdown_table(frame: pd.DataFrame, columns: Sequence[tuple[str, str, str]]) -> str:
    """``columns``: (column, header, format) with format like ``.1f``, ``pct`` or ``s``."""
    lines = ["| " + " | ".join(h for _, h, _ in columns) + " |",
             "|" + "|".join("---" for _ in columns) + "|"]
    for row in frame.itertuples(index=False):
        cells = []
        for column, _, spec in columns:
            value = getattr(row, column)
            if spec == "pct":
                cells.append(f"{100 * value:.0f} %" if np.isfinite(value) else "-")
            elif spec == "yn":
                cells.append("yes" if value else "**no**")
            elif spec == "s":
                cells.append(str(value))
            else:
                cells.append(format(value, spec) if np.isfinite(value) else "-")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


Columns = tuple[tuple[str, str, str], ...]
"""(column, header, format) per column of a summary table."""
FIG4_COLUMNS: Columns = (
    ("link", "link", "s"), ("reported", "reported", "s"), ("correct", "correct", "yn"),
    ("share_correct", "samples on true link", "pct"),
    ("force_true_n", "true |F| [N]", ".1f"), ("force_err_n", "force error [N]", ".1f"),
    ("point_err_mm", "point error [mm]", ".0f"), ("margin_mm", "margin [mm]", ".1f"),
    ("height_m", "height [m]", ".2f"), ("volume_l", "ellipsoid [l]", ".2f"),
    ("lever_mm", "lever of a miss [mm]", ".0f"))
FIG5_COLUMNS: Columns = (
    ("direction", "force direction (world)", "s"), ("reported", "reported", "s"),
    ("correct", "thigh", "yn"), ("share_correct", "samples on thigh", "pct"),
    ("force_err_n", "force error [N]", ".1f"), ("point_err_mm", "point error [mm]", ".0f"),
    ("axis_angle_deg", "angle to thigh axis [deg]", ".0f"),
    ("margin_mm", "margin [mm]", ".1f"), ("lever_mm", "lever of a miss [mm]", ".0f"),
    ("degenerate", "near-degenerate", "s"))
TWO_HANDS_COLUMNS: Columns = (
    ("label", "estimator", "s"), ("count_right", "count right (plateau)", "pct"),
    ("phantom", "phantom (single plateau)", "pct"),
    ("episodes", "episodes of several contacts", ".0f"),
    ("both_right", "both links right", "pct"), ("links_right", "contacts on their link", "pct"),
    ("force_rel_err_median", "force error (median)", "pct"),
    ("point_err_median_m", "point error [m] (median)", ".3f"))
FIG7_COLUMNS: Columns = (
    ("label", "estimator", "s"), ("rms_all_n", "RMS force error [N]", ".2f"),
    ("rms_free_n", "... without force [N]", ".2f"),
    ("rms_force_n", "... under force [N]", ".2f"),
    ("link_accuracy", "link accuracy under force", "pct"),
    ("link_switches", "link switches", "s"),
    ("false_contact", "false contact (no force)", "pct"),
    ("eval_link_accuracy", "evaluate: link accuracy (plateau)", "pct"),
    ("eval_force_err_median_n", "evaluate: median force error [N]", ".2f"),
    ("eval_point_err_median_m", "evaluate: median point error [m]", ".3f"))


@dataclass(frozen=True)
class FigureSection:
    """One figure's part of summary.md: its results table and claims."""

    figure: str
    title: str
    results: pd.DataFrame
    claims: tuple[Claim, ...]
    columns: tuple[tuple[str, str, str], ...]
    notes: tuple[str, ...] = ()
    setup: str = ""
    episodes: tuple[str, ...] = ()
    """``episode_lines`` of the figure's run (empty for canned data without metrics)."""



EPISODES_CLAIM = ("episode accuracy, majority link on the plateau (`vskin evaluate`; strict: "
                  "an \"A or B\" event counts wrong; set: right when the truth is A or B)")
"""How summary.md introduces each figure's episode lines."""


def summary_markdown(sections: Sequence[FigureSection], *, quick: bool, seconds: float) -> str:
    """The text of summary.md: per figure, its setup, the claims with verdicts, the table."""
    pulls = [s.figure for s in sections if s.figure in PAPER_FIGURES]
    forces = ("every force is a pull and the estimator runs with `--contact pull`"
              if len(pulls) == len(sections) else
              f"in {', '.join(pulls)} every force is a pull and the estimator runs with "
              "`--contact pull` (the others: their setup below)" if pulls else "")
    lines = ["# virtualskin: the paper's figures, remade", "",
             "Robot: G1 (29 DoF), simulated in MuJoCo" + (f"; {forces}" if forces else "")
             + f". Mode: {'quick' if quick else 'full'}; {seconds:.0f} s in all.", "",
             "## Claims", ""]
    for section in sections:
        for claim in section.claims:
            lines.append(f"- **{section.figure}: {claim.statement}: {claim.verdict.upper()}.** "
                         f"{claim.evidence}")
        if section.episodes:
            lines.append(f"- **{section.figure}: {EPISODES_CLAIM}:** "
                         + "; ".join(section.episodes) + ".")
    lines.append("")
    for section in sections:
        lines += [f"## {section.figure}: {section.title}", ""]
        if section.setup:
            lines += [section.setup, ""]
        lines += [_markdown_table(section.results, section.columns), ""]
        if section.episodes:
            lines += [f"Episodes ({EPISODES_CLAIM}):", "",
                      *(f"- {line}" for line in section.episodes), ""]
        for note in section.notes:
            lines.append(f"Note: {note}")
        if section.notes:
            lines.append("")
    return "\n".join(lines)


def write_summary(path: Path, sections: Sequence[FigureSection], *, quick: bool,
                  seconds: float) -> None:
    """Write summary.md atomically."""
    from virtualskin.files import atomic_write_text

    atomic_write_text(path, summary_markdown(sections, quick=quick, seconds=seconds) + "\n")


# =========================================================================== driver
@dataclass(frozen=True)
class ReproduceResult:
    """What ``reproduce`` wrote and concluded."""

    files: tuple[Path, ...]
    claims: tuple[Claim, ...]
    sections: tuple[FigureSection, ...]
    seconds: float
    timings: dict[str, float] = field(default_factory=dict)


SETUPS = {
    "fig4": "One 20 N pull per link (`sweep-links`, random reachable surface points, pull "
            "directions within 45 deg of the outward normal); per link, the second half of "
            "the hold (after the robot stabilized) is evaluated.",
    "fig5": "20 N pulls on the left thigh (`left_hip_yaw_link`) in the eight directions of "
            "`thigh-directions`; per pull, the second half of the hold.",
    "fig7": "`dynamic` scenario (15 cm squats and +-25 deg yaw turns, 2.5 s period) with its "
            "four forces turned into pulls; errors over the whole run after 1 s. "
            "`paper-weights` is the dynamic estimator with the paper's literal slack weights "
            "(`--weights paper`).",
    "two-hands": "The built-in `two-hands` scenario: both forearms pushed (20 N, overlapping "
                 "from 1.8 s), then the torso pushed (25 N) while the right forearm is pulled "
                 "(15 N, from 8.3 s); realistic sensors, 5 % mass mismatch (`--mismatch 0.05`"
                 ", mismatch seed = seed), the estimator's defaults (`--contact push`, up to "
                 "two contacts), variants fused and dynamic; `--quick` halves the holds. "
                 "Numbers: `vskin evaluate`'s `contacts` block (estimated contacts matched "
                 "to the true ones by link, then point distance).",
}
TITLES = {"fig4": "exploring the body links (paper Fig. 4)",
          "fig5": "exploring force directions on the left thigh (paper Fig. 5)",
          "fig7": "dynamic motion: dynamic vs static estimator (paper Fig. 7)",
          "two-hands": "several contacts at once (issue 17)"}

Section = tuple[pd.DataFrame, list[Claim], "Figure", Columns]
"""What a figure's analysis gives: its results table, claims, figure and table columns."""


def _fig4_section(robot: RobotModel, run: RunData) -> Section:
    results = fig4_results(robot, run.signals, run.estimates["dynamic"])
    return results, fig4_claims(results), fig4_figure(robot, run, results), FIG4_COLUMNS


def _fig5_section(robot: RobotModel, run: RunData) -> Section:
    results = fig5_results(robot, run.signals, run.estimates["dynamic"])
    return results, fig5_claims(results), fig5_figure(robot, run, results), FIG5_COLUMNS


def _fig7_section(robot: RobotModel, run: RunData) -> Section:
    results = with_evaluation(fig7_results(run.signals, run.estimates), run.metrics)
    return results, fig7_claims(results), fig7_figure(run, results, robot), FIG7_COLUMNS


def _two_hands_section(robot: RobotModel, run: RunData) -> Section:
    results = two_hands_results(list(run.estimates), run.metrics)
    return (results, two_hands_claims(results), two_hands_figure(run, results, robot),
            TWO_HANDS_COLUMNS)


SECTIONS: dict[str, Callable[[RobotModel, RunData], Section]] = {
    "fig4": _fig4_section, "fig5": _fig5_section, "fig7": _fig7_section,
    "two-hands": _two_hands_section}
"""The analysis of each figure's run: results, claims, figure, table columns."""


def figure_section(figure: str, robot: RobotModel, run: RunData) -> tuple[FigureSection, Figure]:
    """Results, claims and the figure of one experiment's data (no simulation here)."""
    if figure not in SECTIONS:
        raise ReportError(f"figure '{figure}' does not exist; figures: " + ", ".join(FIGURES))
    results, claims, fig, columns = SECTIONS[figure](robot, run)
    return FigureSection(figure, TITLES[figure], results, tuple(claims), columns, run.notes,
                         SETUPS[figure], episode_lines(run.metrics)), fig


def _is_reproduction(path: Path) -> bool:
    """An empty folder, or one holding a reproduction's ``runs/`` folder (not a link)."""
    runs = path / "runs"
    return path.is_dir() and not path.is_symlink() and (
        not any(path.iterdir()) or (runs.is_dir() and not runs.is_symlink()))


REPRODUCTION_MARKER = Marker("reproduction folder", "runs/ folder of a reproduction, and not "
                             "empty", _is_reproduction)
"""Where ``reproduce`` writes: a new or empty folder, or one it wrote before."""


def reproduce(figures: Sequence[str], output: str | Path, *, quick: bool = False, seed: int = 0,
              force: bool = False, robot: RobotModel | None = None,
              log: Callable[[str], None] = print) -> ReproduceResult:
    """Remake ``figures`` (any of ``FIGURES``) into ``output``: figN.png, figN.pdf, summary.md.

    ``quick``: shorter experiments (fig4 on ten links, shorter holds, 200 Hz logs).
    ``force``: recompute every stage. Runs and their caches live in ``output/runs``.
    """
    from virtualskin.models.robot import RobotModel
    from virtualskin.reports.report import save_figure

    for figure in figures:
        if figure not in FIGURES:
            raise ReportError(f"figure '{figure}' does not exist; figures: " + ", ".join(FIGURES))
    start = time.perf_counter()
    output = Path(output)
    check_output(output, REPRODUCTION_MARKER, overwrite=True)  # never a folder of the user's
    model = robot if robot is not None else RobotModel.load(ROBOT)
    sections, files, timings = [], [], {}
    for figure in dict.fromkeys(figures):
        t0 = time.perf_counter()
        exp = experiment(figure, model, quick=quick, seed=seed)
        workdir = output / "runs" / f"{figure}-{'quick' if quick else 'full'}-seed{seed}"
        run = run_experiment(exp, workdir, model, force=force, log=log)
        section, fig = figure_section(figure, model, run)
        for suffix in ("png", "pdf"):
            path = output / f"{figure}.{suffix}"
            save_figure(fig, path, dpi=130)
            files.append(path)
        sections.append(section)
        timings[figure] = time.perf_counter() - t0
        log(f"{figure}: done in {timings[figure]:.0f} s")
    seconds = time.perf_counter() - start
    summary = output / "summary.md"
    write_summary(summary, sections, quick=quick, seconds=seconds)
    files.append(summary)
    claims = tuple(c for s in sections for c in s.claims)
    return ReproduceResult(tuple(files), claims, tuple(sections), seconds, timings)
