"""The stage registry: every stage as a ``Stage`` spec, and the variants as graphs of stages.

A ``Stage`` names the slot it fills (``provides``), the slots it reads (``inputs``, in
cache-key order; ``signals`` is the dataset itself), its parameters (a field of
``EstimateParams``), its output type and its run function. A variant is a tuple of stage
names; each stage's inputs are the slots filled by the stages before it in that tuple, so
``momentum`` (which provides ``wrench``) replaces ``accel`` + ``wrench``,
``accel-static`` (zero accelerations) replaces ``accel``, and ``wrench-fused`` (which
provides ``wrench`` from the dynamic and static residuals combined) replaces ``wrench``.
Every graph ends ``locate ► contacts ► track``: ``contacts`` selects the number of contacts
per sample (0..K) and searches the multi-contact hypotheses where one contact does not
explain the residual; ``track`` reads both.

``estimate`` iterates ``VARIANTS[variant]``; the CLI's choices are the keys of
``VARIANTS`` and of the parameter registries below, the same names as the library's.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from virtualskin.errors import PipelineError
from virtualskin.pipeline.stages import accel, contacts, fused, momentum, state, track, wrench
from virtualskin.pipeline.stages import locate as locate_stage

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel
    from virtualskin.pipeline.dynamics import Signals, StateTerms

SIGNALS = "signals"
"""The root slot: the dataset's signals (its cache key is the dataset key)."""


@dataclass(frozen=True)
class StageContext:
    """What a stage's run function is handed besides its parameters.

    ``outputs``: the upstream outputs by slot; ``state_terms``: the run's frame terms of the
    state (``dynamics.StateTerms``, built once per run, never persisted); ``progress``:
    receives progress lines.
    """

    robot: RobotModel
    signals: Signals
    outputs: Mapping[str, Any]
    state_terms: StateTerms | None
    progress: Callable[[str], None]
    params: Any = None
    """The run's ``EstimateParams`` (a stage that reads another stage's parameters:
    ``contacts`` crosses its lines with the surfaces as ``locate``'s parameters say)."""


def _as_dict(params: Any) -> dict[str, Any]:
    return dict(params.to_dict())


@dataclass(frozen=True)
class Stage:
    """One stage of the estimator (see the module docstring).

    ``name``: the cache's name of its artifacts; ``provides``: the slot it fills;
    ``inputs``: the slots it reads; ``params``: the ``EstimateParams`` field of its
    parameters; ``output``: its output dataclass; ``run(context, params) -> output``;
    ``module``: the module whose code (with everything it imports) versions its artifacts;
    ``tag``: ``""``, ``"variant"`` or ``"label"``, what its artifacts are labelled with;
    ``key_params``: the parameters that enter the cache key (default: all of them);
    ``key_extra``: further key inputs from the robot and parameters (``locate``: the
    fitted geometry of the searched links).
    """

    name: str
    provides: str
    inputs: tuple[str, ...]
    params: str
    output: type
    run: Callable[[StageContext, Any], Any]
    module: str
    tag: str = ""
    key_params: Callable[[Any], dict[str, Any]] = field(default=_as_dict)
    key_extra: Callable[[RobotModel, Any], list[str]] | None = None


def _locate_geometry_key(robot: RobotModel, params: locate_stage.LocateParams) -> list[str]:
    links = locate_stage.searched_links(robot, params)
    return ["geometry:" + locate_stage.geometry_key([robot.geometry[name] for name in links])]


def _event_noise(robot: RobotModel, output: wrench.Wrench) -> track.EventNoise | None:
    """The events' stance and force uncertainty from the wrench stage's output (None when it
    carries none: ``momentum``)."""
    n = len(output.force_world)
    if output.force_std_white.shape != (n,) or output.stance.shape[0] != n:
        return None
    return track.EventNoise(output.stance, tuple(c.name for c in robot.config.contacts),
                            output.force_std_white, output.force_std_band,
                            output.noise_correlation)


STAGES: dict[str, Stage] = {stage.name: stage for stage in (
    Stage("state", "state", (SIGNALS,), "state", state.State,
          lambda c, p: state.run_state(c.robot, c.signals, p), state.__name__),
    Stage("accel", "accel", (SIGNALS, "state"), "accel", accel.Accel,
          lambda c, p: accel.run_accel(c.robot, c.signals, c.outputs["state"], p, c.state_terms),
          accel.__name__),
    Stage("accel-static", "accel", (SIGNALS, "state"), "accel", accel.Accel,
          lambda c, p: accel.static_accel(c.robot, c.signals, c.outputs["state"], p,
                                          c.state_terms),
          accel.__name__,
          key_params=lambda p: {"contact_force_threshold_n": p.contact_force_threshold_n}),
    Stage("wrench", "wrench", (SIGNALS, "state", "accel"), "wrench", wrench.Wrench,
          lambda c, p: wrench.run_wrench(c.robot, c.signals, c.outputs["state"],
                                         c.outputs["accel"], p, c.state_terms),
          wrench.__name__, tag="variant"),
    Stage("wrench-fused", "wrench", (SIGNALS, "state", "accel"), "fused", wrench.Wrench,
          lambda c, p: fused.run_fused(c.robot, c.signals, c.outputs["state"],
                                       c.outputs["accel"], p, c.state_terms),
          fused.__name__, tag="variant"),
    Stage("momentum", "wrench", (SIGNALS, "state"), "momentum", wrench.Wrench,
          lambda c, p: momentum.run_momentum(c.robot, c.signals, c.outputs["state"], p,
                                             c.state_terms),
          momentum.__name__, tag="variant"),
    Stage("locate", "locate", ("state", "wrench"), "locate", locate_stage.LocateResult,
          lambda c, p: locate_stage.run_locate(
              c.robot, c.outputs["state"].q, c.outputs["wrench"].delta_E,
              c.outputs["wrench"].force_world, p, progress=c.progress,
              state_terms=c.state_terms, stance=c.outputs["wrench"].stance,
              noise=c.outputs["wrench"].noise()),
          locate_stage.__name__, tag="label", key_extra=_locate_geometry_key),
    Stage("contacts", "contacts", (SIGNALS, "state", "wrench", "locate"), "contacts",
          contacts.Contacts,
          lambda c, p: contacts.run_contacts(
              c.robot, c.outputs["state"].q, c.outputs["wrench"].delta_E,
              c.outputs["wrench"].force_world, c.outputs["locate"], p, c.params.locate,
              c.outputs["wrench"].noise(), t=c.signals.t, state_terms=c.state_terms),
          contacts.__name__, tag="label"),
    Stage("track", "track", (SIGNALS, "state", "wrench", "locate", "contacts"), "track",
          track.Track,
          lambda c, p: track.run_track(c.signals.t, c.outputs["wrench"].force_world,
                                       c.outputs["locate"], p,
                                       _event_noise(c.robot, c.outputs["wrench"]),
                                       c.robot, c.outputs["state"].q,
                                       contacts=c.outputs["contacts"]),
          track.__name__, tag="label"),
)}
"""Every stage by name."""

VARIANTS: dict[str, tuple[str, ...]] = {
    "dynamic": ("state", "accel", "wrench", "locate", "contacts", "track"),
    "static": ("state", "accel-static", "wrench", "locate", "contacts", "track"),
    "momentum": ("state", "momentum", "locate", "contacts", "track"),
    "fused": ("state", "accel", "wrench-fused", "locate", "contacts", "track"),
}
"""The estimator variants as graphs of stages: ``dynamic`` (the paper: accelerations from
``accel``), ``static`` (accelerations zero, the paper's comparison), ``momentum`` (the
generalized-momentum observer instead of ``accel`` + ``wrench``), ``fused`` (each residual
row combined from the dynamic and static residuals by their error variances,
``stages.fused``)."""

SOLVER_CHOICES = accel.SOLVER_CHOICES
"""The ``accel`` solvers: ``numpy`` (batched normal equations), ``cvxpy`` (Clarabel)."""
WEIGHT_CHOICES = accel.WEIGHT_CHOICES
"""The ``accel`` row weights: ``noise`` (inverse noise variances), ``paper`` (its constants)."""
GEOMETRY_CHOICES = locate_stage.GEOMETRY_CHOICES
"""The surface models of ``locate``: ``ellipsoid`` (Eq. (10)) or ``mesh``."""
CONTACT_CHOICES = locate_stage.CONTACT_CHOICES
"""Which crossing ``locate`` takes: ``push`` (force enters the surface) or ``pull``."""


def check_variant(name: str) -> tuple[Stage, ...]:
    """The stages of variant ``name`` in order, each input filled by an earlier stage."""
    if name not in VARIANTS:
        raise PipelineError(f"variant '{name}' does not exist; variants: " + ", ".join(VARIANTS))
    stages = tuple(STAGES[stage] for stage in VARIANTS[name])
    filled = {SIGNALS}
    for stage in stages:
        missing = [slot for slot in stage.inputs if slot not in filled]
        if missing:
            raise PipelineError(f"internal: variant '{name}': stage '{stage.name}' reads "
                                f"{', '.join(missing)}, which no earlier stage provides")
        filled.add(stage.provides)
    return stages


def provider(variant: str, slot: str) -> Stage:
    """The stage of ``variant`` that fills ``slot``."""
    return next(stage for stage in check_variant(variant) if stage.provides == slot)
