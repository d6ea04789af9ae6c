"""``vskin report`` and ``vskin reproduce``: a dataset's PDF report, and the paper's figures remade."""

from __future__ import annotations

from pathlib import Path

import click

from virtualskin.cli.params import LibraryChoice


def _figures() -> tuple[str, ...]:
    from virtualskin.reports.reproduce import FIGURES

    return (*FIGURES, "all")


@click.command("report")
@click.argument("dataset", type=click.Path(file_okay=False, path_type=Path))
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="PDF to write [default: DATASET/report.pdf].")
@click.option("--png", "png_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Also write every page as a PNG into this folder.")
@click.option("--variant", "variants", multiple=True,
              help="Estimates to show (repeatable; default: every estimates-<variant>.parquet).")
@click.option("--robot", default=None,
              help="Robot name or config TOML (default: the one meta.json names).")
@click.option("--payload", "payload", type=click.Path(dir_okay=False, path_type=Path),
              default=None,
              help="An identify document (payload.toml of `vskin identify --detect`) whose "
                   "[[segments]] the force timeline and the summary show [default: "
                   "DATASET/payload.toml's, if any].")
def report_cmd(dataset: Path, output: Path | None, png_dir: Path | None,
               variants: tuple[str, ...], robot: str | None, payload: Path | None) -> None:
    """Write the PDF report of DATASET's estimation runs (tables, plots, one page per event)."""
    from virtualskin.reports.report import available_variants, export_command, write_report

    target = output if output is not None else dataset / "report.pdf"
    result = write_report(dataset, target, variants=variants, png_dir=png_dir, robot=robot,
                          payload=payload)
    click.echo(f"wrote {result.pdf} ({len(result.pages)} pages: {', '.join(result.pages)}) "
               f"in {result.seconds:.1f} s")
    if available_variants(dataset):
        click.echo(f"view in Foxglove: {export_command(dataset)}")
    if result.pngs:
        click.echo(f"wrote {len(result.pngs)} PNGs into {png_dir}")


@click.command("reproduce")
@click.argument("figure", metavar="FIGURE", type=LibraryChoice(_figures))
@click.option("-o", "--output", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Folder for figN.png, figN.pdf, summary.md and the cached runs (DIR/runs).")
@click.option("--quick", is_flag=True,
              help="Shorter runs (ten links in fig4, 1.5 s holds, half holds in two-hands, "
                   "200 Hz logs).")
@click.option("--seed", default=0, show_default=True, type=int,
              help="Seed of the simulations (noise and drawn contact points).")
@click.option("--force", is_flag=True, help="Recompute every stage instead of reusing the cache.")
def reproduce_cmd(figure: str, output: Path, quick: bool, seed: int, force: bool) -> None:
    """Remake the paper's FIGURE (fig4, fig5, fig7 or all three) or two-hands on the G1.

    Runs simulate → convert → estimate → evaluate → figures, and writes DIR/<figure>.png,
    DIR/<figure>.pdf and DIR/summary.md (the numbers behind each claim). fig4, fig5 and fig7
    pull and estimate with --contact pull; fig7 also runs the dynamic estimator with the
    paper's literal weights (--weights paper). two-hands pushes both forearms at once, then
    the torso while pulling a forearm (realistic sensors, 5 % mass mismatch), estimated by
    the fused and dynamic variants with several contacts.
    """
    from virtualskin.reports.reproduce import PAPER_FIGURES, reproduce

    figures = PAPER_FIGURES if figure == "all" else (figure,)
    result = reproduce(figures, output, quick=quick, seed=seed, force=force, log=click.echo)
    for path in result.files:
        click.echo(f"wrote {path}")
    for claim in result.claims:
        click.echo(f"{claim.figure}: {claim.verdict}: {claim.statement}")
    click.echo(f"done in {result.seconds:.0f} s")
