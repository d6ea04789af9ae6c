"""``vskin simulate``: run a MuJoCo experiment on a balancing robot and write a log with truth."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any

import click

from virtualskin.cli.params import NON_NEGATIVE, POSITIVE, LibraryChoice, LibraryDefault
from virtualskin.errors import ModelError


def _formats() -> tuple[str, ...]:
    from virtualskin.data.logs import BACKENDS

    return tuple(BACKENDS)


def _storages() -> tuple[str, ...]:
    from virtualskin.data.logs.rosbag2 import STORAGES

    return STORAGES


def _noise_models() -> tuple[str, ...]:
    from virtualskin.data.sim.sensors import NOISE_MODELS

    return tuple(NOISE_MODELS)


def _ideal_sensors() -> tuple[str, ...]:
    from virtualskin.data.sim.sensors import IDEAL_SENSORS

    return tuple(IDEAL_SENSORS)


def _directions() -> tuple[str, ...]:
    from virtualskin.data.sim.scenarios import DIRECTIONS

    return DIRECTIONS


def _default(name: str) -> LibraryDefault:
    """The library's default of ``SimulationOptions.<name>``."""

    def read() -> object:
        from virtualskin.data.sim.run import SimulationOptions

        return getattr(SimulationOptions(), name)

    return LibraryDefault(read)



@click.command("simulate")
@click.argument("scenario")
@click.argument("scenario_toml", required=False, type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(),
              help="Log to write (.mcap, .bag, or a folder for rosbag2).")
@click.option("--format", "log_format", type=LibraryChoice(_formats),
              default=None, help="Log format (default: from the name, else mcap).")
@click.option("--robot", default="g1", show_default=True,
              help="Built-in robot name or robot config TOML.")
@click.option("--seed", default=_default("seed"), show_default=True, type=int,
              help="Seed of sensor noise and of the scenario's random draws.")
@click.option("--duration", default=None, type=POSITIVE,
              help="Simulated time [s] (default: the scenario's).")
@click.option("--noise", type=LibraryChoice(_noise_models), default=_default("noise"),
              show_default=True, help="Sensor model.")
@click.option("--ideal-sensor", "ideal_sensors", type=LibraryChoice(_ideal_sensors),
              multiple=True,
              help="Keep this sensor exact whatever --noise says (repeatable); the other "
                   "sensors' noise stays the same for one --seed.")
@click.option("--mismatch", default=_default("mismatch"), show_default=True, type=NON_NEGATIVE,
              help="Relative std of the simulated link masses (and CoM shifts) vs the URDF.")
@click.option("--mismatch-seed", default=_default("mismatch_seed"), show_default=True, type=int,
              help="Seed of the mass mismatch (same seed, same robot).")
@click.option("--rate", default=None, type=POSITIVE,
              help="Log rate [Hz], at most 10000 (default: the robot's; 1000, g1-stock's "
                   "LowState 500); duration × rate at most 10^7 samples.")
@click.option("--link", default=None, help="push: link to push (default torso_link).")
@click.option("--magnitude", default=None, type=POSITIVE, help="push: force magnitude [N] (25).")
@click.option("--start", default=None, type=NON_NEGATIVE, help="push: start of the ramp-in [s] (1).")
@click.option("--hold", default=None, type=NON_NEGATIVE, help="push: time at full force [s] (3).")
@click.option("--ramp", default=None, type=NON_NEGATIVE, help="push: duration of each ramp [s] (0.3).")
@click.option("--direction", type=LibraryChoice(_directions), default=None,
              help="push: push (into the surface), pull (out of it) or random.")
@click.option("--payload", "payload_mode", type=click.Choice(["default", "none"]),
              default="default", show_default=True,
              help="backpack, pickup, tool, box-in-hands: 'none' runs the same motion "
                   "without the payload.")
@click.option("--payload-mass", default=None, type=POSITIVE, help="Payload mass [kg].")
@click.option("--payload-com", default=None, type=(float, float, float),
              help="Payload CoM in the link frame [m].")
@click.option("--payload-size", default=None, type=(float, float, float),
              help="Payload box edges x y z [m] (its inertia).")
@click.option("--payload-link", default=None, help="Link the payload is welded to.")
@click.option("--storage", type=LibraryChoice(_storages), default=_default("storage"),
              show_default=True, help="Storage of a rosbag2 log (mcap or sqlite3).")
@click.option("--friction-scale", default=_default("friction_scale"), show_default=True,
              type=NON_NEGATIVE,
              help="Factor on every joint's Coulomb and viscous friction prior (world and "
                   "/truth/joints).")
@click.option("--leg-friction-scale", default=_default("leg_friction_scale"),
              show_default=True, type=NON_NEGATIVE,
              help="Further factor on the leg joints' friction priors (legs get both).")
@click.option("--overwrite", is_flag=True, help="Replace an existing output.")
def simulate_cmd(scenario: str, scenario_toml: str | None, output: str,
                 log_format: str | None, robot: str, seed: int, duration: float | None,
                 noise: str, ideal_sensors: tuple[str, ...], mismatch: float, mismatch_seed: int, rate: float,
                 link: str | None, magnitude: float | None, start: float | None,
                 hold: float | None, ramp: float | None, direction: str | None,
                 payload_mode: str, payload_mass: float | None,
                 payload_com: tuple[float, float, float] | None,
                 payload_size: tuple[float, float, float] | None,
                 payload_link: str | None, storage: str, friction_scale: float,
                 leg_friction_scale: float, overwrite: bool) -> None:
    """Simulate SCENARIO (stand, push, sweep-links, thigh-directions, dynamic, backpack,
    pickup, tool, box-in-hands, two-hands, calibrate, calibrate-hanging, or a scenario
    .toml; a TOML may also follow the name) and write a log with /truth/* topics."""
    from virtualskin.data.convert import robot_files
    from virtualskin.data.logs.writer import LOG_MARKER
    from virtualskin.data.sim.run import SimulationOptions, plan_run, simulate
    from virtualskin.data.sim.scenarios import Episode, load_scenario
    from virtualskin.data.sim.world import Payload, box_inertia
    from virtualskin.files import check_output
    from virtualskin.models.robot import RobotModel

    source = scenario_toml or scenario
    sc = load_scenario(source)
    push_flags = {"link": link, "magnitude": magnitude, "start": start, "hold": hold,
                  "ramp": ramp, "direction": direction}
    given: dict[str, Any] = {k: v for k, v in push_flags.items() if v is not None}
    if given:
        if scenario != "push":
            raise click.UsageError("--" + ", --".join(given) + " only apply to the push "
                                   "scenario")
        base = sc.episodes[0] if sc.episodes else Episode("torso_link")
        episode = dataclasses.replace(base, **given)
        if "magnitude" in given or "direction" in given:
            episode = dataclasses.replace(episode, force=None)
        if "link" in given:
            episode = dataclasses.replace(episode, point=None)
        sc = dataclasses.replace(sc, episodes=(episode,))
    payload_given = any(x is not None for x in (payload_mass, payload_com, payload_size,
                                                payload_link))
    if payload_mode == "none":
        if payload_given:
            raise click.UsageError("--payload none cannot be combined with --payload-* options")
        sc = dataclasses.replace(sc, payload=None)
    elif payload_given:
        if sc.payload is None:
            raise click.UsageError("--payload-* options apply to a scenario with a payload "
                                   "(backpack, or a TOML with [payload])")
        p = sc.payload
        mass = payload_mass if payload_mass is not None else p.mass
        inertia = (box_inertia(mass, payload_size) if payload_size is not None
                   else tuple(v * mass / p.mass for v in p.inertia))
        sc = dataclasses.replace(sc, payload=Payload(
            payload_link or p.link, mass, payload_com or p.com, inertia))  # type: ignore[arg-type]
    try:
        model = RobotModel.load(robot)
    except ModelError as err:
        raise click.BadParameter(str(err), param_hint="'--robot'") from err
    out = Path(output)
    fmt = log_format or {".mcap": "mcap", ".bag": "bag"}.get(out.suffix,
                                                             "rosbag2" if not out.suffix
                                                             else "mcap")
    options = SimulationOptions(rate=rate, duration=duration, noise=noise,
                                ideal_sensors=tuple(dict.fromkeys(ideal_sensors)),
                                mismatch=mismatch,
                                mismatch_seed=mismatch_seed, seed=seed, format=fmt,
                                storage=storage, overwrite=overwrite,
                                friction_scale=friction_scale,
                                leg_friction_scale=leg_friction_scale)
    plan_run(model, sc, options)  # bad input refused before the progress bar
    read = [*robot_files(model), *([Path(source)] if Path(source).is_file() else [])]
    check_output(out, LOG_MARKER, overwrite=overwrite, inputs=read)  # before the progress bar
    with click.progressbar(length=1, label=f"simulating {sc.name}", file=sys.stderr) as bar:

        def total(n: int) -> None:
            bar.length = n

        result = simulate(model, sc, out, options, progress=bar.update, progress_total=total)
    click.echo(f"wrote {result.path}: {result.samples} samples, {result.duration:.2f} s "
               f"simulated in {result.wall_time:.2f} s (real-time ratio "
               f"{result.realtime_ratio:.2f}, CPU {result.cpu_time:.2f} s); pelvis height "
               "deviation "
               f"{100 * result.max_height_deviation:.1f} cm, closest joint limit "
               f"{result.min_limit_margin:.2f} rad"
               + (" — the robot FELL" if result.fell else ""))
