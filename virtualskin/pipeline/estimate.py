"""The staged estimator on a dataset: the stages of each variant (``stages.registry``), each cached.

``estimate(dataset, variants)`` is what ``vskin estimate`` does. Per variant it writes
``DATASET/estimates-<label>.parquet`` (one row per sample, the columns of DESIGN.md plus
``runner_up`` and ``cost_link``, then the tracked number of ``contacts`` and each contact
slot's ``c<k>.*``), ``DATASET/events-<label>.parquet`` (one row per contact event; events
overlap when contacts do) and ``DATASET/estimates-<label>.json`` (every stage's parameters and cache key, the
warnings). ``label`` is the variant, or ``--name`` (``<name>-<variant>`` with several
variants).

Variants (``VARIANTS``, graphs of stages): ``dynamic`` (the paper: accelerations from stage
``accel``), ``static`` (accelerations zero, the paper's comparison), ``momentum`` (the
generalized-momentum observer instead of ``accel`` + ``wrench``), ``fused`` (the dynamic and
static residuals combined row by row, ``stages.fused``). A stage whose key is the
same for several variants (``state``; ``accel`` for ``dynamic`` only) runs once.

The estimates and events tables' columns, with units and frames, are named once in
``data.schema`` (``ESTIMATES_COLUMNS``, ``EVENTS_COLUMNS``).
"""

from __future__ import annotations

import hashlib
import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from virtualskin.data import schema
from virtualskin.data.dataset import CHECKSUMS, robot_entry, table_checksums
from virtualskin.errors import PipelineError
from virtualskin.files import atomic_write, atomic_write_text
from virtualskin.models.joints import PARAMETERS
from virtualskin.pipeline import dynamics as dyn
from virtualskin.pipeline.cache import StageCache, StageRun, code_version, file_sha256, stage_key
from virtualskin.pipeline.stages.accel import AccelParams
from virtualskin.pipeline.stages.contacts import ContactsParams
from virtualskin.pipeline.stages.fused import FusedParams
from virtualskin.pipeline.stages.locate import LocateParams, LocateResult
from virtualskin.pipeline.stages.momentum import MomentumParams
from virtualskin.pipeline.stages.registry import (
    CONTACT_CHOICES,
    GEOMETRY_CHOICES,
    SIGNALS,
    SOLVER_CHOICES,
    STAGES,
    WEIGHT_CHOICES,
    StageContext,
    check_variant,
    provider,
)
from virtualskin.pipeline.stages.registry import VARIANTS as _VARIANT_GRAPHS
from virtualskin.pipeline.stages.state import StateParams
from virtualskin.pipeline.stages.track import Track, TrackParams
from virtualskin.pipeline.stages.wrench import TARE_S, WrenchParams

if TYPE_CHECKING:
    from virtualskin.data import Dataset
    from virtualskin.models.joints import JointCalibration
    from virtualskin.models.robot import RobotModel

VARIANTS = tuple(_VARIANT_GRAPHS)
"""The estimator variants (the keys of ``stages.registry.VARIANTS``)."""

__all__ = ["CONTACT_CHOICES", "GEOMETRY_CHOICES", "SOLVER_CHOICES", "VARIANTS", "WEIGHT_CHOICES",
           "EstimateParams", "VariantResult", "estimate", "make_params"]

MOMENT_WARN_M = 0.03
"""[m] ``estimate`` warns when, over the samples in contact, the median residual moment
divided by |F| exceeds this: a single force at the point does not explain the data."""

CHOICES = ("solver", "weights", "tare_s", "contact", "geometry", "links", "max_contacts")
"""The command line's choices ``estimate`` accepts as keywords (see ``make_params``)."""

AMBIGUOUS_MARGIN_M = 0.003
"""[m] ``estimate`` warns about an event whose median margin is below this: the runner-up
link explains the data about as well (a degenerate line of action)."""


# =========================================================================== parameters
@dataclass(frozen=True)
class EstimateParams:
    """The parameters of every stage, one field per ``Stage.params`` of the registry."""

    state: StateParams = field(default_factory=StateParams)
    accel: AccelParams = field(default_factory=AccelParams)
    wrench: WrenchParams = field(default_factory=WrenchParams)
    momentum: MomentumParams = field(default_factory=MomentumParams)
    fused: FusedParams = field(default_factory=FusedParams)
    locate: LocateParams = field(default_factory=LocateParams)
    contacts: ContactsParams = field(default_factory=ContactsParams)
    track: TrackParams = field(default_factory=TrackParams)

    def to_dict(self) -> dict[str, Any]:
        return {name: getattr(self, name).to_dict()
                for name in ("state", "accel", "wrench", "momentum", "fused", "locate",
                             "contacts", "track")}


def make_params(*, solver: str = "numpy", weights: str | None = None,
                tare_s: float | None = TARE_S, contact: str = "push",
                geometry: str = "ellipsoid", links: Sequence[str] = (),
                max_contacts: int | None = None) -> EstimateParams:
    """``EstimateParams`` from the command line's choices (``weights`` None: the accel
    stage's own default; ``tare_s`` None: no tare; ``max_contacts`` None: the contacts
    stage's default K)."""
    base = EstimateParams()
    accel = replace(base.accel, solver=solver) if weights is None else replace(
        base.accel, solver=solver, weights=weights)
    return EstimateParams(
        state=base.state, accel=accel,
        wrench=replace(base.wrench, tare_s=tare_s),
        momentum=replace(base.momentum, tare_s=tare_s),
        fused=replace(base.fused, wrench=replace(base.fused.wrench, tare_s=tare_s)),
        locate=LocateParams(contact=contact, geometry=geometry, links=tuple(links)),
        contacts=(base.contacts if max_contacts is None
                  else replace(base.contacts, max_contacts=max_contacts)),
        track=base.track)


# =========================================================================== dataset
def load(dataset_path: str | Path) -> Dataset:
    """The dataset at ``dataset_path`` (``virtualskin.data.load_dataset``: checked on load)."""
    from virtualskin.data import load_dataset

    return load_dataset(dataset_path)


def robot_of(meta: dict[str, Any]) -> RobotModel:
    """The ``RobotModel`` a dataset's ``meta.json`` names (``robot_entry``), loaded anew: a
    caller that estimates many datasets of one robot loads it once and passes ``robot=``."""
    from virtualskin.models.robot import RobotModel

    return RobotModel.load(robot_entry(meta))


def dataset_key(dataset: Any, robot: Any) -> str:
    """Key of the stages' root input: the signals file's bytes and the robot description.

    The file's sha256 is the one ``load_dataset`` verified as it read the file
    (``Dataset.signals_sha256``), so the key reads nothing more; a dataset built in memory
    is keyed by its table's contents."""
    signals_path = Path(dataset.path) / schema.SIGNALS_FILE
    verified = getattr(dataset, "signals_sha256", "")
    digest = hashlib.sha256()
    digest.update(verified.encode() if verified else
                  file_sha256(signals_path).encode() if signals_path.exists() else
                  pd.util.hash_pandas_object(dataset.signals).values.tobytes())
    digest.update(robot.urdf_text.encode())
    digest.update(repr(robot.config).encode())
    return "dataset:" + digest.hexdigest()[:16]


# =========================================================================== results
@dataclass(frozen=True)
class VariantResult:
    """What ``estimate`` produced for one variant (tables are None in a dry run)."""

    variant: str
    label: str
    estimates: pd.DataFrame | None
    events: pd.DataFrame | None
    estimates_path: Path
    events_path: Path
    params_path: Path
    warnings: tuple[str, ...]
    runs: tuple[StageRun, ...]


def estimates_table(t: np.ndarray, force_world: np.ndarray, located: LocateResult,
                    tracked: Track) -> pd.DataFrame:
    """The per-sample estimates table, columns ``data.schema.estimates_columns(S)`` for the
    track's S slots.

    ``link``, ``px py pz`` and ``lx ly lz`` are the lowest occupied slot's contact, ``fx fy
    fz`` the total force; ``contacts`` the tracked count; ``c<k>.*`` each slot's contact.
    At a sample of several contacts ``mx my mz`` and ``cost_link`` are NaN: a single force's
    residual moment and cost do not apply. A sample of one contact has exactly the values of
    a single-contact estimate."""
    n = len(t)
    links = np.array([*located.links, ""], dtype=object)  # index −1 → ""
    rows = np.arange(n)
    k = tracked.link
    on = tracked.contact & (k >= 0)
    safe = np.where(on, k, 0)
    nan3 = np.full((n, 3), np.nan)
    point_world = np.where(on[:, None], located.point_world[rows, safe], nan3)
    point_link = np.where(on[:, None], located.point_link[rows, safe], nan3)
    moment = np.where(on[:, None], located.moment_world[rows, safe], nan3)
    cost_link = np.where(on, located.cost[rows, safe], np.nan)
    several = tracked.count >= 2
    if several.any():  # the lowest occupied slot's own point; no single-force residual
        occupied = tracked.slot_link >= 0
        lowest = np.argmax(occupied, axis=1)
        point_world[several] = tracked.slot_point_world[rows, lowest][several]
        point_link[several] = tracked.slot_point_link[rows, lowest][several]
        moment[several] = np.nan
        cost_link[several] = np.nan
    best_cost = np.where(located.best >= 0, located.cost[rows, np.maximum(located.best, 0)],
                         np.nan)
    columns: dict[str, Any] = {
        "t": t,
        "fx": force_world[:, 0], "fy": force_world[:, 1], "fz": force_world[:, 2],
        "link": links[np.where(on, k, -1)].astype(str),
        "px": point_world[:, 0], "py": point_world[:, 1], "pz": point_world[:, 2],
        "lx": point_link[:, 0], "ly": point_link[:, 1], "lz": point_link[:, 2],
        "link_raw": links[located.best].astype(str),
        "cost": best_cost, "margin": located.margin,
        "contact": tracked.contact.astype(bool),
        "mx": moment[:, 0], "my": moment[:, 1], "mz": moment[:, 2],
        "runner_up": links[located.runner_up].astype(str), "cost_link": cost_link,
        schema.CONTACT_COUNT: tracked.count.astype(np.int64),
    }
    for slot in range(tracked.slots):
        names = schema.contact_columns(slot)
        values = (links[tracked.slot_link[:, slot]].astype(str),
                  *tracked.slot_force[:, slot].T, *tracked.slot_point_world[:, slot].T)
        columns.update(zip(names, values, strict=True))
    names = schema.estimates_columns(tracked.slots)
    if columns.keys() != set(names):
        raise PipelineError("internal: the estimates table and data.schema.estimates_columns "
                            "disagree")
    return pd.DataFrame({name: columns[name] for name in names})


def fit_warnings(table: pd.DataFrame, events: pd.DataFrame) -> list[str]:
    """Warnings about the fit: a large residual moment over the samples of one contact,
    ambiguous events (the posterior's "A or B", a pair of contacts not told apart, else a
    small median margin to the runner-up of an event of one contact); payload events name no
    contact, so they are not warned of."""
    out: list[str] = []
    count = (table[schema.CONTACT_COUNT].to_numpy() if schema.CONTACT_COUNT in table.columns
             else np.ones(len(table), dtype=np.int64))
    one = count <= 1
    on = table["contact"].to_numpy() & (table["link"].to_numpy() != "") & one
    if np.any(on):
        moment = np.linalg.norm(table.loc[on, ["mx", "my", "mz"]].to_numpy(), axis=1)
        force = np.linalg.norm(table.loc[on, ["fx", "fy", "fz"]].to_numpy(), axis=1)
        ratio = float(np.nanmedian(moment / np.maximum(force, 1e-9)))
        if ratio > MOMENT_WARN_M:
            out.append(f"large residual moment during contacts: median |m|/|F| = "
                       f"{ratio * 100:.1f} cm (> {MOMENT_WARN_M * 100:.0f} cm): a single force "
                       "at the reported point does not explain the data (two contacts, an "
                       "applied moment, or a link that is not searched?)")
    t = table["t"].to_numpy()
    for event in events.itertuples(index=False):
        if str(getattr(event, "kind", "contact")) == "payload":  # a load carried: no contact
            continue
        partners = str(getattr(event, "partners", "") or "")
        if bool(getattr(event, "ambiguous", False)):  # the posterior says "A or B"
            alternatives = " or ".join(repr(k) for k in event.link_set.split(";"))
            if partners:
                out.append(f"event {event.start:.2f}–{event.end:.2f} s on '{event.link}', "
                           f"with {' and '.join(repr(p) for p in partners.split(';'))}, is "
                           f"ambiguous: '{event.link}' has probability "
                           f"{event.link_probability:.2f}, the data say {alternatives} (a "
                           "pair the Jacobians do not separate, or a rival pair as likely)")
            else:
                out.append(f"event {event.start:.2f}–{event.end:.2f} s is ambiguous: "
                           f"'{event.link}' has probability {event.link_probability:.2f}, "
                           f"the data say {alternatives}")
            continue
        if partners:  # a single fit's margin says nothing about a contact among several
            continue
        inside = (t >= event.start) & (t <= event.end) & one
        margin = table["margin"].to_numpy()[inside]
        if np.isfinite(margin).any() and float(np.nanmedian(margin)) < AMBIGUOUS_MARGIN_M:
            # the rival of the event's link: the raw winner where it is another link, else
            # the runner-up (a sample's runner-up can be the tracked link itself)
            raw = table["link_raw"].to_numpy()[inside].astype(str)
            runner = table["runner_up"].to_numpy()[inside].astype(str)
            rival = np.where(raw != event.link, raw, runner)
            rival = rival[rival != event.link]
            if rival.size == 0:
                continue
            values, counts = np.unique(rival, return_counts=True)
            out.append(f"event {event.start:.2f}–{event.end:.2f} s on '{event.link}' is "
                       f"ambiguous: median margin {np.nanmedian(margin) * 1000:.1f} mm to "
                       f"'{values[np.argmax(counts)]}' (degenerate line of action?)")
    return out


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


# =========================================================================== orchestration
def estimate(dataset_path: str | Path, variants: Sequence[str] = ("dynamic",), *,
             params: EstimateParams | None = None, name: str | None = None,
             force: bool = False, dry_run: bool = False, robot: RobotModel | None = None,
             threads: int = dyn.RNEA_THREADS, log: Callable[[str], None] | None = _stderr,
             joints: JointCalibration | None = None, **choices: Any) -> list[VariantResult]:
    """Run the estimator on a dataset; what ``vskin estimate`` does.

    ``variants``: any of ``VARIANTS`` (repeats allowed, run once each). ``params``: every
    stage's parameters; or give the command line's ``choices`` (``solver``, ``weights``,
    ``tare_s``, ``contact``, ``geometry``, ``links``) to ``make_params``. ``name``: label of
    the outputs instead of the variant. ``force``: recompute every stage. ``dry_run``: say
    what would be reused or computed, compute and write nothing. ``robot``: a
    ``RobotModel`` overriding the dataset's. ``threads``: threads of Pinocchio's parallel
    RNEA and of the compiled kernels (``dynamics.frame_terms``); results and cache keys do
    not depend on it (numpy's BLAS is held to one thread meanwhile: ``dynamics.blas_threads``).
    ``log``: receives progress lines (stage status, warnings); default stderr. ``joints``: a
    joint calibration (``vskin identify --joints``, ``JointCalibration.load``) for the
    dataset's robot: the measured torques are corrected by it (``JointCalibration.correct``)
    before every stage, and the noise model takes its Coulomb amplitudes as the standstill
    friction band, with the moving friction compensated where it identified it
    (``with_joints``). Returns one
    ``VariantResult`` per variant.
    """
    chosen = list(dict.fromkeys(variants))
    if not chosen:
        raise PipelineError("no variant given; variants: " + ", ".join(VARIANTS))
    graphs = {variant: check_variant(variant) for variant in chosen}
    if params is not None and choices:
        raise PipelineError("give either params or the individual choices, not both")
    unknown = sorted(set(choices) - set(CHOICES))
    if unknown:
        raise PipelineError(f"estimate() got unknown option(s) {', '.join(unknown)}; "
                            "options: " + ", ".join(CHOICES))
    params = params or make_params(**choices)
    if name is not None:  # a given name obeys the rule, an empty one too
        schema.check_label(name)
    labels = {variant: (f"{name}-{variant}" if len(chosen) > 1 else name)
              if name is not None else variant for variant in chosen}
    for variant, label in labels.items():  # one file per artifact, all inside the dataset
        schema.check_label(label)
        if label in VARIANTS and label != variant:
            raise PipelineError(f"--name {name} is the name of a variant: the {variant} "
                                f"estimates would replace the {label} ones; choose another "
                                "label")
    say = log or (lambda line: None)
    dataset = load(dataset_path)
    directory = Path(dataset.path)
    robot = robot if robot is not None else robot_of(dataset.meta)
    unsensed = [c.name for c in robot.config.contacts
                if all(s.contact != c.name for s in robot.config.ft_sensors)]
    if unsensed and "momentum" in chosen:  # the observer needs every foot wrench measured
        raise PipelineError(f"variant 'momentum' needs an F/T sensor at every foot; robot "
                            f"'{robot.name}' has none at {', '.join(unsensed)}: use the "
                            "variants dynamic or static, which fit those foot wrenches")
    if unsensed and "fused" in chosen:  # its force-free samples are read off the base rows
        raise PipelineError(f"variant 'fused' needs an F/T sensor at every foot; robot "
                            f"'{robot.name}' has none at {', '.join(unsensed)}: use the "
                            "variants dynamic or static, which fit those foot wrenches")
    for stages in graphs.values():  # bad parameters (link names) fail before any work
        for stage in stages:
            if stage.key_extra is not None:
                stage.key_extra(robot, getattr(params, stage.params))

    signals = dyn.signals_from_frame(robot, dataset.signals)  # validates the columns
    root = dataset_key(dataset, robot)
    if joints is not None:
        joints = joints.for_robot(robot)  # another robot's, or joints missing: ModelError
        signals, params = with_joints(signals, params, joints)
        root = f"{root}+joints:{joints.digest()[:16]}"
    run = _Run(robot, signals, params, StageCache(directory, force=force, dry_run=dry_run,
                                                   log=say),
               dyn.estimator_model(robot, threads), say, root)
    with dyn.blas_threads():  # small products: BLAS threads only stall (dynamics.blas_threads)
        results = []
        for variant in chosen:
            results.append(_run_variant(run, variant, labels[variant], graphs[variant], directory,
                                        dry_run))
    return results


def with_joints(signals: dyn.Signals, params: EstimateParams, joints: JointCalibration
                ) -> tuple[dyn.Signals, EstimateParams]:
    """The signals with the joint output torques ``joints.correct(τ_m, q̇)`` and the
    parameters whose noise model takes the calibration's Coulomb amplitudes as the friction
    band, the moving friction compensated on the joints whose Coulomb and viscous friction
    it identified, and its 1σ of the scale and friction as biases in the band
    (``stages.noise.NoiseParams``, ``calibration_band``). ``joints`` in the
    robot's joint order (``JointCalibration.for_robot``)."""
    corrected = replace(signals, tau_joints=joints.correct(signals.tau_joints,
                                                           signals.dq_joints))
    # an identified Coulomb may come out a hair below zero on a joint without friction: the
    # band is an amplitude, |C| ≥ 0 (the correction keeps the signed estimate)
    # moving friction is compensated only where the calibration identified it; elsewhere
    # (e.g. the legs of a standing calibration, kept at their priors) it stays in the band
    identified = (joints.identifiable[:, PARAMETERS.index("coulomb")]
                  & joints.identifiable[:, PARAMETERS.index("viscous")])
    std = {name: tuple(float(v) for v in joints.std[:, PARAMETERS.index(name)])
           for name in ("coulomb", "viscous", "scale")}
    noise = replace(params.wrench.noise,
                    coulomb_nm=tuple(abs(float(c)) for c in joints.coulomb_nm),
                    friction_compensated=tuple(bool(c) for c in identified),
                    scale_std=std["scale"], coulomb_std_nm=std["coulomb"],
                    viscous_std_nms=std["viscous"])
    return corrected, replace(params, wrench=replace(params.wrench, noise=noise),
                              fused=replace(params.fused,
                                            wrench=replace(params.fused.wrench, noise=noise)))


class _Run:
    """One ``estimate`` call: what its variants share (the robot, the signals, the frame
    terms of the state, the outputs of stages whose key recurs)."""

    def __init__(self, robot: RobotModel, signals: dyn.Signals, params: EstimateParams,
                 cache: StageCache, est: dyn.EstimatorModel, say: Callable[[str], None],
                 root: str) -> None:
        self.robot, self.signals, self.params, self.cache = robot, signals, params, cache
        self.est, self.say, self.root = est, say, root
        self.state_terms: dyn.StateTerms | None = None
        self.done: dict[tuple[str, str], tuple[Any, StageRun]] = {}

    def stage(self, stage_name: str, variant: str, label: str, outputs: dict[str, Any],
              keys: dict[str, str]) -> StageRun:
        """Run (or reuse) one stage, filling ``outputs`` and ``keys`` at its slot."""
        stage = STAGES[stage_name]
        stage_params = getattr(self.params, stage.params)
        inputs = [keys[slot] for slot in stage.inputs]
        if stage.key_extra is not None:
            inputs += stage.key_extra(self.robot, stage_params)
        tag = {"": "", "variant": variant, "label": label}[stage.tag]
        key_params = stage.key_params(stage_params)
        version = code_version(stage.module)
        key = stage_key(stage.name, key_params, version, inputs)
        if (stage.name, key) in self.done:
            value, record = self.done[(stage.name, key)]
        else:
            context = StageContext(self.robot, self.signals, outputs, self.state_terms, self.say,
                                   self.params)
            value, key = self.cache.run(stage.name, key_params, version, inputs,
                                        lambda: stage.run(context, stage_params), stage.output,
                                        tag=tag)
            record = self.cache.runs[-1]
            if not stage.tag:
                self.done[(stage.name, key)] = (value, record)
        outputs[stage.provides] = value
        keys[stage.provides] = key
        if stage.provides == "state" and value is not None and (
                self.state_terms is None or self.state_terms.q is not value.q):
            self.state_terms = dyn.StateTerms(self.est, value.q, value.v)
        return record


def _run_variant(run: _Run, variant: str, label: str, stages: tuple[Any, ...],
                 directory: Path, dry_run: bool) -> VariantResult:
    outputs: dict[str, Any] = {}
    keys = {SIGNALS: run.root}
    runs = tuple(run.stage(stage.name, variant, label, outputs, keys) for stage in stages)
    robot, params, signals = run.robot, run.params, run.signals
    paths = (schema.estimates_path(directory, label), schema.events_path(directory, label),
             schema.params_path(directory, label))
    if dry_run:
        return VariantResult(variant, label, None, None, *paths, (), runs)
    wrench, located, tracked = outputs["wrench"], outputs["locate"], outputs["track"]
    if wrench is None or located is None or tracked is None:
        raise PipelineError("internal: a stage returned no result outside a dry run")
    table = estimates_table(signals.t, wrench.force_world, located, tracked)
    warnings = fit_warnings(table, tracked.events)
    tare_s = getattr(params, provider(variant, "wrench").params).tare_s
    if tare_s is not None and len(tracked.events):
        early = tracked.events[tracked.events["start"] < signals.t[0] + tare_s]
        if len(early):
            warnings.append(f"{len(early)} contact event(s) start within the tare window "
                            f"(first {tare_s:g} s), which the tare assumes free of external "
                            "force: check the log's start or use --tare/--no-tare")
    for warning in warnings:
        run.say(f"warning: {warning}")
    record = {"variant": variant, "label": label, "robot": robot.name,
              "dataset_key": run.root, "params": params.to_dict(),
              "stages": {stage_run.stage: stage_run.key for stage_run in runs},
              "warnings": warnings,
              "samples": len(table), "contact_samples": int(table["contact"].sum()),
              "several_contacts_samples": int((table[schema.CONTACT_COUNT] >= 2).sum()),
              "slots": tracked.slots, "events": len(tracked.events)}
    events = tracked.events
    atomic_write(paths[0], lambda p: table.to_parquet(p, index=False))
    atomic_write(paths[1], lambda p: events.to_parquet(p, index=False))
    record[CHECKSUMS] = table_checksums(directory, (paths[0].name, paths[1].name))
    atomic_write_text(paths[2], json.dumps(record, indent=1, default=str))
    run.say(f"{label}: {len(table)} samples, {int(table['contact'].sum())} in contact, "
            f"{len(events)} event(s) → {paths[0].name}, {paths[1].name}")
    return VariantResult(variant, label, table, events, *paths, tuple(warnings), runs)
