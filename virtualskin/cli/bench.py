"""``vskin bench``: per-sample time of each estimator stage, the floor and the solver baseline."""

from __future__ import annotations

import json
from typing import Any

import click


@click.command("bench")
@click.option("--robot", default="g1", show_default=True, help="Built-in robot or config path.")
@click.option("--samples", type=click.IntRange(min=100), default=2000, show_default=True,
              help="Synthetic samples timed.")
@click.option("--cvxpy-samples", type=click.IntRange(min=10), default=200, show_default=True,
              help="Samples re-solved by cvxpy + Clarabel (it is slow).")
@click.option("--repeats", type=click.IntRange(min=1), default=10, show_default=True,
              help="Runs of each measurement; the best is kept.")
@click.option("--multi-samples", type=click.IntRange(min=100), default=500, show_default=True,
              help="Synthetic samples of two pushes at once, on which the multi-contact "
                   "search is timed per tested sample (K = 2 and 3).")
@click.option("--simulate", "simulate_s", type=click.FloatRange(min=0), default=0.0,
              help="Also time simulating this many seconds of a push at 1 kHz: simulate_speed "
                   "(simulated s per wall s, best of 2 after a warm-up) and the reference "
                   "implementation's, in one process.")
@click.option("--convert", "convert_s", type=click.FloatRange(min=0), default=0.0,
              help="Also time converting synthetic 1 kHz logs of S/2 and S seconds against a "
                   "plain rosbags AnyReader loop (messages/s, peak memory), and a 3 s log "
                   "onto --rate 1 kHz and 10 kHz clocks (peak memory of the resampling).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def bench_cmd(robot: str, samples: int, cvxpy_samples: int, repeats: int, multi_samples: int,
              simulate_s: float, convert_s: float, as_json: bool) -> None:
    """Time the default pipeline per sample against the floor and the cvxpy baseline."""
    from virtualskin.pipeline.experiments.bench_pipeline import MULTI_KS, run_bench

    result = run_bench(robot, samples, cvxpy_samples, repeats,
                       log=lambda line: click.echo(line, err=True), multi_samples=multi_samples)
    extra: list[str] = []
    if simulate_s > 0:
        result["simulate"] = _simulate_bench(robot, simulate_s)
        sim = result["simulate"]
        result["simulate_speed"] = sim["simulate_speed"]
        extra.append(f"  simulate {sim['duration_s']:.0f} s at 1 kHz: wall {sim['wall_s']:.2f} s "
                     f"(ratio {sim['wall_ratio']:.2f}), CPU {sim['cpu_s']:.2f} s "
                     f"(ratio {sim['cpu_ratio']:.2f}); {sim['simulate_speed']:.2f} simulated s "
                     "per wall s")
    if convert_s > 0:
        from virtualskin.pipeline.experiments.bench_convert import convert_bench

        report = convert_bench(convert_s, robot=robot)
        result["convert"] = report.as_dict()
        result["convert_over_naive"] = report.convert_over_naive
        extra.extend(f"  {line}" for line in report.lines())
    if as_json:
        click.echo(json.dumps(result, indent=1))
        return
    click.echo(f"{result['robot']}: {result['samples']} samples, "
               f"{result['searched_links']} searched links, best of {result['repeats']} "
               "(µs/sample: wall, CPU)")
    cpu = result["stages_cpu_us_per_sample"]
    for stage, value in result["stages_us_per_sample"].items():
        click.echo(f"  {stage:20s} {value:9.1f} {cpu[stage]:9.1f}")
    click.echo(f"  {'pipeline':20s} {result['pipeline_us_per_sample']:9.1f} "
               f"{result['pipeline_cpu_us_per_sample']:9.1f}")
    click.echo(f"  {'floor':20s} {result['floor_us_per_sample']:9.1f} "
               f"{result['floor_cpu_us_per_sample']:9.1f}   "
               f"pipeline / floor = {result['pipeline_over_floor']:.2f} "
               f"(CPU {result['pipeline_over_floor_cpu']:.2f})")
    click.echo(f"  {'pipeline, K = 1':20s} {result['pipeline_k1_us_per_sample']:9.1f} "
               f"{result['pipeline_k1_cpu_us_per_sample']:9.1f}   "
               f"default (K = {result['contacts_default_k']}) / K = 1 = "
               f"{result['pipeline_k2_over_k1']:.3f} (CPU {result['pipeline_k2_over_k1_cpu']:.3f}); "
               f"search ran on {100 * result['contacts_tested_share']:.1f} % of the samples")
    multi = result["multi"]
    click.echo(f"  multi-contact search on {multi['samples']} samples of two pushes at once "
               f"({' + '.join(multi['links'])}); locate {multi['locate_us_per_sample']:.1f} "
               "µs/sample:")
    for k in MULTI_KS:
        entry = multi[f"k{k}"]
        cost = entry["us_per_tested_sample"]
        click.echo(f"    K = {k}: " + ("no sample tested" if cost is None else
                   f"{cost:9.1f} µs per tested sample ({entry['tested']} tested), "
                   f"{entry['over_locate']:.1f}× locate's per sample"))
    click.echo(f"  {'frame terms':20s} {result['frame_terms_us_per_sample']:9.1f}   "
               "(part of accel: the run's Pinocchio loop, mass matrix included)")
    click.echo(f"  {'locate reference':20s} {result['locate_reference_us_per_sample']:9.1f}   "
               f"closed form / numpy reference = {result['locate_fast_over_reference']:.2f}; "
               f"warm-up {result['warm_up_s']:.1f} s (the compiled kernels' first calls)")
    click.echo(f"  located: {100 * result['located_share_min_force']:.1f} % of the samples "
               f"(|F| ≥ locate's min_force), {100 * result['located_share_track_off']:.1f} % "
               f"≥ track's off threshold; of the quiet samples "
               f"{100 * result['quiet_located_share_min_force']:.1f} % and "
               f"{100 * result['quiet_located_share_track_off']:.1f} %")
    click.echo(f"  {'accel numpy solve':20s} {result['accel_numpy_us_per_sample']:9.1f}")
    click.echo(f"  {'accel cvxpy solve':20s} {result['accel_cvxpy_us_per_sample']:9.1f}   "
               f"cvxpy / numpy = {result['cvxpy_over_numpy']:.0f}×")
    for line in extra:
        click.echo(line)
    for key in ("convert_over_naive", "simulate_speed"):  # --convert, --simulate
        value = result.get(key, result.get("simulate", {}).get(key))
        if value is not None:
            click.echo(f"  {key} = {value:.2f}")


def _simulate_bench(robot: str, seconds: float, repeats: int = 2) -> dict[str, float]:
    """Simulate a torso push for ``seconds`` at a 1 kHz log rate: the best of ``repeats``
    runs of the default (fast) implementation, after a 0.3 s warm-up run (the compiled
    kernels' first calls load or build their cache), and one run of the reference
    implementation in the same process; wall and CPU time."""
    import tempfile
    from pathlib import Path

    from virtualskin.data.sim import SimulationOptions, load_scenario, simulate
    from virtualskin.models.robot import RobotModel

    model = RobotModel.load(robot)
    scenario = load_scenario("push")

    def run(duration: float, implementation: str) -> Any:
        with tempfile.TemporaryDirectory() as tmp:
            return simulate(model, scenario, Path(tmp) / "bench.mcap",
                            SimulationOptions(duration=duration, noise="realistic",
                                              implementation=implementation))

    run(0.3, "fast")
    result = min((run(seconds, "fast") for _ in range(max(repeats, 1))),
                 key=lambda r: r.wall_time)
    reference = run(seconds, "reference")
    return {"duration_s": result.duration, "wall_s": result.wall_time,
            "cpu_s": result.cpu_time, "wall_ratio": result.wall_time / result.duration,
            "cpu_ratio": result.cpu_time / result.duration,
            "simulate_speed": result.duration / result.wall_time,
            "simulate_speed_cpu": result.duration / result.cpu_time,
            "reference_simulate_speed": reference.duration / reference.wall_time,
            "fast_over_reference": reference.wall_time / result.wall_time}
