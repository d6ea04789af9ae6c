"""``vskin estimate``, ``vskin evaluate`` and ``vskin cache``: the staged estimator on a dataset."""

from __future__ import annotations

import math
from typing import Any

import click
from click.core import ParameterSource

from virtualskin.cli.params import POSITIVE, LibraryChoice, LibraryDefault


def _variants() -> tuple[str, ...]:
    from virtualskin.pipeline.estimate import VARIANTS

    return VARIANTS


def _solvers() -> tuple[str, ...]:
    from virtualskin.pipeline.estimate import SOLVER_CHOICES

    return SOLVER_CHOICES


def _weights() -> tuple[str, ...]:
    from virtualskin.pipeline.estimate import WEIGHT_CHOICES

    return WEIGHT_CHOICES


def _contacts() -> tuple[str, ...]:
    from virtualskin.pipeline.estimate import CONTACT_CHOICES

    return CONTACT_CHOICES


def _geometries() -> tuple[str, ...]:
    from virtualskin.pipeline.estimate import GEOMETRY_CHOICES

    return GEOMETRY_CHOICES


def _default(stage: str, name: str) -> LibraryDefault:
    """The library's default of ``stage``'s parameter ``name`` (what ``estimate`` uses)."""

    def read() -> Any:
        from virtualskin.pipeline.estimate import make_params

        return getattr(getattr(make_params(), stage), name)

    return LibraryDefault(read)


def _threads_default() -> int:
    from virtualskin.pipeline.dynamics import RNEA_THREADS

    return RNEA_THREADS


def _stderr(line: str) -> None:
    click.echo(line, err=True)


@click.command("estimate")
@click.argument("dataset", type=click.Path(file_okay=False))
@click.option("--variant", "variants", multiple=True, type=LibraryChoice(_variants),
              help="Estimator variant; repeat for several [default: dynamic].")
@click.option("--solver", type=LibraryChoice(_solvers), default=_default("accel", "solver"),
              show_default=True, help="Solver of the accel stage's least squares.")
@click.option("--weights", type=LibraryChoice(_weights), default=_default("accel", "weights"),
              show_default=True, help="accel slack weights: inverse noise variances (noise), or "
                                      "the paper's constants (paper).")
@click.option("--tare", "tare_s", type=POSITIVE, default=_default("wrench", "tare_s"),
              show_default=True, metavar="SECONDS",
              help="Subtract the median residual of the first SECONDS, assumed force-free "
                   "(the momentum variant: the mean of ds/dt).")
@click.option("--no-tare", is_flag=True, help="Do not tare the residual.")
@click.option("--contact", type=LibraryChoice(_contacts), default=_default("locate", "contact"),
              show_default=True, help="Which crossing of the line of action with the surface.")
@click.option("--geometry", type=LibraryChoice(_geometries),
              default=_default("locate", "geometry"), show_default=True,
              help="Link surfaces: fitted ellipsoids or exact meshes.")
@click.option("--link", "links", multiple=True,
              help="Search only these links (repeat); default: the robot's search links.")
@click.option("--max-contacts", "max_contacts", type=click.IntRange(1, 3),
              default=_default("contacts", "max_contacts"), show_default=True,
              help="Most simultaneous contacts per sample (1: one contact, no pair search).")
@click.option("--name", default=None, help="Label of the outputs instead of the variant.")
@click.option("--joints", "joints_file", type=click.Path(dir_okay=False), default=None, metavar="FILE",
              help="A joint calibration (vskin identify --joints) to correct the measured joint "
                   "torques with: offset, friction and torque-constant scale per joint.")
@click.option("--threads", type=click.IntRange(min=1), default=LibraryDefault(_threads_default),
              show_default=True, metavar="N",
              help="Threads of the compiled dynamics kernels and Pinocchio's parallel RNEA "
                   "(the results do not depend on it; the cache is shared).")
@click.option("--force", is_flag=True, help="Recompute every stage.")
@click.option("--dry-run", is_flag=True, help="Say what would be reused or computed; do nothing.")
@click.pass_context
def estimate_cmd(ctx: click.Context, dataset: str, variants: tuple[str, ...], solver: str,
                 weights: str, tare_s: float, no_tare: bool, contact: str, geometry: str,
                 links: tuple[str, ...], max_contacts: int, name: str | None,
                 joints_file: str | None, threads: int, force: bool, dry_run: bool) -> None:
    """Estimate the external force, its link and point, on every sample of DATASET.

    Writes DATASET/estimates-<variant>.parquet, events-<variant>.parquet and the parameters
    in estimates-<variant>.json; each stage's artifact is cached under DATASET/cache/.
    """
    from virtualskin.pipeline.estimate import estimate

    if no_tare and ctx.get_parameter_source("tare_s") is not ParameterSource.DEFAULT:
        raise click.UsageError("--tare and --no-tare exclude each other")
    chosen: dict[str, Any] = {"variants": variants} if variants else {}  # none: the default
    if joints_file is not None:
        chosen["joints"] = _joint_calibration(dataset, joints_file)
    results = estimate(dataset, **chosen, solver=solver, weights=weights,
                       tare_s=None if no_tare else tare_s, contact=contact, geometry=geometry,
                       links=links, max_contacts=max_contacts, name=name, force=force,
                       dry_run=dry_run, threads=threads, log=_stderr)
    for result in results:
        if result.estimates is None:
            click.echo(f"{result.label}: dry run, nothing written")
            continue
        click.echo(f"{result.label}: {result.estimates_path}")
        events = result.events
        if events is not None and len(events):
            click.echo(events[["start", "end", "link", "kind", "force_mean_n", "px", "py", "pz"]]
                       .to_string(index=False, float_format=lambda v: f"{v:.3f}"))
        else:
            click.echo("  no contact events")


def _joint_calibration(dataset: str, path: str) -> Any:
    """The calibration in ``path`` checked against the robot ``dataset``'s meta.json names
    (``JointCalibration.load``: another robot's file or missing joints are errors)."""
    from virtualskin.data.dataset import read_meta, robot_entry
    from virtualskin.models.joints import JointCalibration
    from virtualskin.models.robot import RobotModel

    robot = RobotModel.load(robot_entry(read_meta(dataset)))
    return JointCalibration.load(path, robot)


def _format(value: Any) -> str:
    if value is None:
        return "—"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.4g}"
    return str(value)


METRIC_ROWS = (
    ("force_err_median_n", "median force error [N]", "plateau_samples"),
    ("force_rel_err_median", "median relative force error", "plateau_samples"),
    ("direction_err_median_deg", "median direction error [deg]", "plateau_samples"),
    ("force_mag_rms_err_n", "RMS |F| error [N]", "plateau_samples"),
    ("link_accuracy", "link accuracy (tracked)", "plateau_samples"),
    ("link_raw_accuracy", "link accuracy (single sample)", "plateau_samples"),
    ("point_err_median_m", "median point error [m]", "point_samples"),
    ("false_force_rms_n", "false force RMS [N]", "quiet_samples"),
    ("payload_duration_s", "payload events [s]", "payload_samples"),
)


@click.command("evaluate")
@click.argument("dataset", type=click.Path(file_okay=False))
@click.option("--variant", "labels", multiple=True,
              help="Estimates to evaluate (variant or --name label; repeat) [default: dynamic].")
def evaluate_cmd(dataset: str, labels: tuple[str, ...]) -> None:
    """Compare DATASET's estimates with its truth; writes DATASET/metrics-<variant>.json."""
    from virtualskin.pipeline.evaluate import evaluate_dataset

    chosen = labels or ("dynamic",)
    metrics = [evaluate_dataset(dataset, label) for label in chosen]
    width = max(len(row[1]) for row in METRIC_ROWS)
    click.echo(f"{'metric':{width}s}  " + "  ".join(f"{m['label']:>12s}" for m in metrics)
               + "  samples")
    for key, title, count in METRIC_ROWS:
        values = "  ".join(f"{_format(m[key]):>12s}" for m in metrics)
        click.echo(f"{title:{width}s}  {values}  {metrics[0][count]}")
    for key, title in EPISODE_ROWS:
        values = "  ".join(f"{_format(m['episodes'][key]):>12s}" for m in metrics)
        click.echo(f"{title:{width}s}  {values}  {metrics[0]['episodes']['count']}")
    _echo_contacts(metrics, width)
    for m in metrics:
        _echo_reliability(m)
    for m in metrics:
        click.echo(f"→ {m['path']}", err=True)


EPISODE_ROWS = (
    ("strict", "episodes right (strict)"),
    ("set", "episodes right (set)"),
    ("ambiguous_share", "episodes \"A or B\""),
)


CONTACT_ROWS = (
    (("count_right",), "number of contacts right", ("plateau_samples",)),
    (("phantom",), "phantom second contact", ("single_samples",)),
    (("multi_episodes", "both_right"), "multi-contact episodes right",
     ("multi_episodes", "count")),
    (("links_right",), "links right (per contact)", ("multi_contacts",)),
    (("force_rel_err_median",), "median relative force error", ("matched_contacts",)),
    (("point_err_median_m",), "median point error [m]", ("point_matches",)),
)
"""Rows of the ``contacts:`` block: the metric's keys in ``contacts``, its title, the keys
of its sample count (the errors are per matched contact)."""


def _echo_contacts(metrics: list[dict[str, Any]], width: int) -> None:
    """The ``contacts`` metrics (``pipeline.evaluate``) of every label, titles ``width``
    wide at least, when the truth or an estimate has two slots or more."""
    blocks = [m.get("contacts") or {} for m in metrics]
    if not any(b.get("truth_slots", 0) >= 2 or b.get("slots", 0) >= 2 for b in blocks):
        return

    def read(block: Any, keys: tuple[str, ...]) -> Any:
        for key in keys:
            block = block.get(key) if isinstance(block, dict) else None
        return block

    width = max(width, *(len(row[1]) for row in CONTACT_ROWS))
    click.echo("\ncontacts:")
    for keys, title, count in CONTACT_ROWS:
        values = "  ".join(f"{_format(read(b, keys)):>12s}" for b in blocks)
        click.echo(f"{title:{width}s}  {values}  {_format(read(blocks[0], count))}")


def _echo_reliability(metrics: dict[str, Any]) -> None:
    """The reliability table of one label: of its events named with probability in a bin,
    the fraction right (``pipeline.evaluate``)."""
    rated = sum(b["events"] for b in metrics["reliability"])
    click.echo(f"\nreliability [{metrics['label']}]: {rated} event(s) with a link probability, "
               f"{metrics['false_events']} false, {metrics['unrated_events']} without one")
    if not rated:
        return
    click.echo(f"{'probability':12s}  {'events':>6s}  {'right':>5s}  {'fraction':>8s}  "
               f"{'mean p':>6s}")
    for b in metrics["reliability"]:
        close = "]" if b["high"] >= 1.0 else ")"
        click.echo(f"{'[' + format(b['low'], '.1f') + ', ' + format(b['high'], '.1f') + close:12s}"
                   f"  {b['events']:6d}  {b['right']:5d}  {_format(b['fraction']):>8s}  "
                   f"{_format(b['mean_probability']):>6s}")


@click.group("cache")
def cache_group() -> None:
    """Inspect or clear a dataset's stage cache (DATASET/cache/)."""


@cache_group.command("list")
@click.argument("dataset", type=click.Path(exists=True, file_okay=False))
def cache_list_cmd(dataset: str) -> None:
    """List the cached stage artifacts of DATASET."""
    from virtualskin.pipeline.cache import StageCache

    entries = StageCache(dataset).entries()
    if not len(entries):
        click.echo("cache is empty")
        return
    click.echo(entries.to_string(index=False))
    corrupt = int((entries["status"] != "ok").sum())
    total = entries["size"].sum() / 1e6
    click.echo(f"{len(entries)} artifact(s), {total:.1f} MB"
               + (f", {corrupt} corrupt (recomputed on the next run)" if corrupt else ""))


@cache_group.command("clear")
@click.argument("dataset", type=click.Path(exists=True, file_okay=False))
def cache_clear_cmd(dataset: str) -> None:
    """Delete every cached stage artifact of DATASET."""
    from virtualskin.pipeline.cache import StageCache

    removed = StageCache(dataset).clear()
    click.echo(f"removed {removed} file(s)")
