"""``vskin demo``: the main job end to end on the G1 — simulate, convert, estimate, report, export."""

from __future__ import annotations

import time
from pathlib import Path

import click


@click.command("demo")
@click.option("-o", "--output", "output", type=click.Path(file_okay=False, path_type=Path),
              default=Path("out/demo"), show_default=True, help="Folder for the log, dataset, report.")
@click.option("--robot", default="g1", show_default=True, help="Built-in robot name or config path.")
@click.option("--seed", default=0, show_default=True, help="Noise and draws of the simulation.")
def demo_cmd(output: Path, robot: str, seed: int) -> None:
    """Simulate a push on the robot, convert the log, estimate, evaluate, write a PDF report and
    an MCAP for Foxglove (view.mcap and its layout, on the log's clock: open it beside push.mcap)."""
    from virtualskin.data.sim import SimulationOptions, load_scenario
    from virtualskin.models.robot import RobotModel
    from virtualskin.pipeline.experiments.chain import Estimation, run_chain
    from virtualskin.pipeline.stages.feet import unsensed_contacts
    from virtualskin.reports.export import export_dataset
    from virtualskin.reports.report import write_report

    output.mkdir(parents=True, exist_ok=True)
    model = RobotModel.load(robot)
    log = output / "push.mcap"
    dataset = output / "push"
    # fused (issue 16) needs every foot's F/T sensor
    variants = ("dynamic", "static") + (() if unsensed_contacts(model) else ("fused",))
    start = time.perf_counter()
    steps = {
        "simulate": f"[1/6] simulate: a push on {model.name}, realistic sensors -> {log}",
        "convert": f"[2/6] convert -> {dataset}",
        "estimate": f"[3/6] estimate (variants {', '.join(variants)})",
        "evaluate": "[4/6] evaluate against the simulation's truth",
    }

    def err(line: str) -> None:
        click.echo(line, err=True)

    options = SimulationOptions(noise="realistic", seed=seed, overwrite=True)
    chain = run_chain(model, load_scenario("push"), output, options, [Estimation(variants)],
                      log_name=log.name, dataset_name=dataset.name, log=err,
                      on_step=lambda step: err(steps[step]))
    metrics = chain.metrics
    report = output / "report.pdf"
    click.echo(f"[5/6] report -> {report}", err=True)
    write_report(dataset, report, robot=model)
    view = output / "view.mcap"
    click.echo(f"[6/6] export for Foxglove -> {view}", err=True)
    exported = export_dataset(dataset, view, overwrite=True)  # replaces only its own export

    click.echo(f"demo done in {time.perf_counter() - start:.0f} s")
    for variant, values in metrics.items():
        shown = {k: values.get(k) for k in ("force_rel_err_median", "link_accuracy",
                                            "point_err_median_m", "false_force_rms_n")}
        click.echo(f"  {variant:8s} " + "  ".join(
            f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in shown.items()))
    click.echo(f"report: {report.resolve()}")
    click.echo(f"Foxglove: {exported.output.resolve()} (layout {exported.layout.name}; open "
               f"it with {log.name} beside it)")
