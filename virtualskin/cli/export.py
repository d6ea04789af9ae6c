"""``vskin export``: a dataset's estimates as one MCAP file (and its layout) for Foxglove."""

from __future__ import annotations

import time
from pathlib import Path

import click

from virtualskin.cli.params import POSITIVE
from virtualskin.cli.progress import StderrProgress


@click.command("export")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(path_type=Path),
              help="MCAP file to write (…/view.mcap); its Foxglove layout goes beside it "
                   "(…/view.layout.json).")
@click.option("--variant", default=None,
              help="Estimates to draw (an estimates-<variant>.parquet of DATASET; default: "
                   "dynamic, or the only one).")
@click.option("--with-log", "with_log", is_flag=True,
              help="Also copy every message of the log DATASET was converted from, byte for "
                   "byte (its sha256 is checked first).")
@click.option("--rate", "rate_hz", type=POSITIVE, default=100.0, show_default=True,
              metavar="HZ", help="Most transforms and arrows drawn per second.")
@click.option("--overwrite", is_flag=True,
              help="Replace an earlier export of virtualskin at OUTPUT.")
def export_cmd(dataset: Path, output: Path, variant: str | None, with_log: bool,
               rate_hz: float, overwrite: bool) -> None:
    """Write DATASET's estimates (robot, force arrows, force plots) as an MCAP for Foxglove.

    The file is stamped on the log's own clock, so it opens beside the original log; with
    --with-log the log's topics are inside it too.
    """
    from virtualskin.data.logs.raw import iter_raw_messages, source_log
    from virtualskin.errors import DataError
    from virtualskin.files import check_output
    from virtualskin.reports.export import (
        EXPORT_MARKER,
        LAYOUT_MARKER,
        export_dataset,
        layout_suffix_path,
    )

    if not dataset.is_dir():
        raise DataError(f"dataset {dataset} does not exist (or is not a folder); convert a "
                        "log into it first (vskin convert LOG -o DATASET)")
    log = source_log(dataset) if with_log else None
    logs = [log] if log is not None else []
    inputs = [dataset, *logs]  # the export is never written into the dataset's folder
    # refused before anything is written or the log is read (export_dataset checks again)
    check_output(output, EXPORT_MARKER, overwrite=overwrite, inputs=inputs)
    check_output(layout_suffix_path(output), LAYOUT_MARKER, overwrite=overwrite, inputs=inputs)
    started = time.perf_counter()
    bar = StderrProgress("exporting")
    try:
        summary = export_dataset(
            dataset, output, variant=variant, rate_hz=rate_hz,
            log_messages=iter_raw_messages(log) if log is not None else None,
            overwrite=overwrite, progress=bar.counted, inputs=logs)
    finally:
        bar.close()
    elapsed = time.perf_counter() - started
    copied = (f", and {summary.log_messages} messages of {log}" if log is not None else "")
    click.echo(f"wrote {summary.output}: {summary.label}, {summary.samples} samples "
               f"({summary.duration_s:.1f} s){copied} in {elapsed:.1f} s")
    click.echo(f"wrote {summary.layout} (Foxglove: Layouts > Import from file)")

