"""``vskin robots`` and ``vskin robot show``: the built-in robots and what virtualskin knows of one."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click

from virtualskin.models.config import builtin_names, load_config


@click.command("robots")
def robots_cmd() -> None:
    """List the built-in robots."""
    for name in builtin_names():
        config = load_config(name)
        click.echo(f"{name:8s} {config.description}")


@click.group("robot")
def robot_group() -> None:
    """Inspect one robot description."""


def robot_summary(name_or_path: str) -> dict[str, Any]:
    """Everything ``robot show`` prints, as one JSON-ready dict."""
    from virtualskin.models.robot import RobotModel

    robot = RobotModel.load(name_or_path)
    geometry = robot.geometry
    links = []
    for name in robot.search_links:
        geo = geometry[name]
        links.append({
            "name": name,
            "fused": list(robot.link(name).fused),
            "mass": float(robot.model.inertias[robot.link(name).joint_id].mass),
            "ellipsoid": {
                "center": geo.ellipsoid.center.tolist(),
                "rotation": geo.ellipsoid.rotation.tolist(),
                "semi_axes": geo.ellipsoid.semi_axes.tolist(),
            },
            "geometry_source": geo.source,
            "coverage": _finite(geo.coverage),
            "volume_ratio": _finite(geo.volume_ratio),
        })
    lower, upper = robot.joint_limits()
    config = robot.config
    return {
        "name": robot.name,
        "description": config.description,
        "urdf": str(config.urdf),
        "nq": robot.nq,
        "nv": robot.nv,
        "mass": robot.mass,
        "base_link": config.base_link,
        "joints": [
            {"name": j, "lower": float(lo), "upper": float(hi), "armature": config.armature_of(j)}
            for j, lo, hi in zip(robot.joint_names, lower, upper, strict=True)
        ],
        "links": links,
        "ft": [{"name": s.name, "frame": s.frame, "contact": s.contact, "topic": s.topic,
                "sign": s.sign} for s in config.ft_sensors],
        "imu": {"frame": config.imu_frame, "topic": config.topics.imu},
        "contacts": [{"name": c.name, "frame": c.frame} for c in config.contacts],
        "geometry": config.geometry,
        "repairs": list(robot.repairs),
    }


def _finite(value: float) -> float | None:
    return None if value != value else float(value)  # NaN -> null in JSON


def observability_summary(name_or_path: str, stance: str = "both",
                          plot_path: Path | None = None) -> dict[str, Any]:
    """What ``robot show --observability`` prints, as one JSON-ready dict: ``{"robot",
    "stance", "unknown", "links": {NAME: {"observable", "condition", "confused_with",
    "reason", ...}}}`` (``pipeline.stages.observability``); with ``plot_path``, the body
    figure of the observable region is written there (PNG or PDF)."""
    from virtualskin.models.robot import RobotModel
    from virtualskin.pipeline.stages.observability import analyse
    from virtualskin.reports.robot_plot import plot_observability

    robot = RobotModel.load(name_or_path)
    result = analyse(robot, stance)
    if plot_path is not None:
        plot_observability(robot, result, plot_path)
    return {"robot": robot.name, "stance": "+".join(result.stance),
            "unknown": list(result.unknown), "poses": result.n_poses,
            "links": result.links_report()}


def _print_observability(summary: dict[str, Any]) -> None:
    links = summary["links"]
    count = sum(1 for link in links.values() if link["observable"])
    unknown = ", ".join(summary["unknown"]) or "none (every stance foot has F/T)"
    click.echo(f"{summary['robot']}: stance {summary['stance'] or 'none'}; unknown foot "
               f"wrenches: {unknown}; {summary['poses']} poses")
    click.echo(f"  {count} of {len(links)} searched links observable")
    click.echo(f"    {'link':28s} {'observable':10s} {'force σ/σ_τ':>11s} {'margin':>9s}  "
               "confused with")
    for name, link in links.items():
        condition = "-" if link["condition"] is None else f"{link['condition']:.1f}"
        confused = ", ".join(c or "(no contact)" for c in link["confused_with"]) or "-"
        click.echo(f"    {name:28s} {'yes' if link['observable'] else 'NO':10s} "
                   f"{condition:>11s} {link['margin_nm']:7.3f} N·m  {confused}")
    click.echo("  force σ/σ_τ: force standard deviation [N] per N·m of residual noise; margin: "
               "the closest other hypothesis leaves this much of a 20 N push (docs/without-ft.md)")


@robot_group.command("show")
@click.argument("robot")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@click.option("--plot", "plot_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Draw the robot standing with its ellipsoids (FILE.png or FILE.pdf); with "
                   "--observability, its observable region.")
@click.option("--observability", is_flag=True,
              help="Which links' contacts the residual can tell apart, for the robot's "
                   "sensors and --stance (docs/without-ft.md).")
@click.option("--stance", default=None,
              help="With --observability: the feet in stance, both (double support, the "
                   "default), left, right, none, or contact names joined by '+'.")
def robot_show(robot: str, as_json: bool, plot_path: Path | None, observability: bool,
               stance: str | None) -> None:
    """Joints, links, sensors, mass and ellipsoid sizes of ROBOT (a built-in name or a TOML path)."""
    if stance is not None and not observability:
        raise click.UsageError("--stance applies to --observability only")
    stance = "both" if stance is None else stance
    if observability:
        result = observability_summary(robot, stance, plot_path)
        if as_json:
            click.echo(json.dumps(result, indent=2))
            return
        _print_observability(result)
        if plot_path is not None:
            click.echo(f"  plot written to {plot_path}")
        return
    summary = robot_summary(robot)
    if plot_path is not None:
        from virtualskin.models.robot import RobotModel
        from virtualskin.reports.robot_plot import plot_robot

        plot_robot(RobotModel.load(robot), plot_path)
    if as_json:
        click.echo(json.dumps(summary, indent=2))
        return
    click.echo(f"{summary['name']}: {summary['description']}")
    click.echo(f"  urdf      {summary['urdf']}")
    click.echo(f"  nq {summary['nq']}, nv {summary['nv']}, mass {summary['mass']:.3f} kg, "
               f"base {summary['base_link']}")
    click.echo(f"  imu       {summary['imu']['frame']} on {summary['imu']['topic']}")
    for ft in summary["ft"]:
        click.echo(f"  f/t       {ft['name']}: frame {ft['frame']}, contact {ft['contact']}, "
                   f"topic {ft['topic']}")
    for contact in summary["contacts"]:
        click.echo(f"  contact   {contact['name']}: frame {contact['frame']}")
    click.echo(f"  joints ({len(summary['joints'])}):")
    for joint in summary["joints"]:
        click.echo(f"    {joint['name']:28s} [{joint['lower']:+.3f}, {joint['upper']:+.3f}] rad"
                   f"  armature {joint['armature']:.4f} kg·m²")
    source = "fitted to the visual meshes" if summary["geometry"] == "mesh" else \
        "from the URDF inertias (no usable meshes)"
    click.echo(f"  searched links ({len(summary['links'])}), ellipsoids {source}:")
    for link in summary["links"]:
        a, b, c = (100 * x for x in link["ellipsoid"]["semi_axes"])
        cover = "" if link["coverage"] is None else \
            f"  covers {100 * link['coverage']:.0f} % of vertices"
        click.echo(f"    {link['name']:28s} {link['mass']:6.3f} kg  semi-axes "
                   f"{a:5.1f} {b:5.1f} {c:5.1f} cm{cover}")
    for note in summary["repairs"]:
        click.echo(f"  note: {note}")
    if plot_path is not None:
        click.echo(f"  plot written to {plot_path}")
