"""``vskin inspect`` and ``vskin convert``: look into robot logs and turn them into datasets."""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import click

from virtualskin.cli.params import POSITIVE
from virtualskin.cli.progress import StderrProgress


def _human_bytes(size: int) -> str:
    value = float(size)
    for unit in ("B", "kB", "MB", "GB"):
        if value < 1000 or unit == "GB":
            return f"{value:.0f} {unit}" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1000
    return f"{value:.1f} GB"


def _log_size(path: Path) -> int:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return path.stat().st_size if path.exists() else 0


@click.command("inspect")
@click.argument("log", type=click.Path(path_type=Path))
@click.option("--robot", default=None, metavar="NAME|PATH",
              help="Robot config (built-in name or TOML): say which of its topics are present.")
@click.option("--topic-map", "topic_map", default=None, type=click.Path(path_type=Path),
              help="Topic map (TOML) whose topics to look for instead of the config's.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def inspect_cmd(log: Path, robot: str | None, topic_map: Path | None, as_json: bool) -> None:
    """Topics, message types, counts, rates and time span of LOG (MCAP, ROS 1 bag, ROS 2 bag).

    A truncated or damaged log is read as far as it goes (past a damaged chunk where the
    format allows) and the damage reported on a ``damaged:`` line; counts that differ from a
    ROS 2 bag's metadata.yaml are warnings.
    """
    from virtualskin.data.logs import open_log
    from virtualskin.data.topicmap import counter_clocks

    with open_log(log, salvage=True) as reader:
        summary = reader.summary()
        warnings = reader.warnings
        clocks = counter_clocks(reader)
    expected = _expected(robot, topic_map, summary.topics) if robot else None
    for warning in warnings:
        click.echo(f"warning: {warning}", err=True)
    if as_json:
        click.echo(json.dumps({**_summary_dict(summary, expected), "warnings": warnings,
                               "clocks": {t: vars(f) for t, f in clocks.items()}}, indent=2))
        return
    click.echo(f"log:      {summary.path} ({summary.format}, {_human_bytes(_log_size(log))})")
    click.echo(f"span:     {summary.duration_s:.3f} s, {summary.message_count} messages"
               + (f", from stamp {summary.start_ns} ns" if summary.start_ns is not None else ""))
    if summary.truncation is not None:
        click.echo(f"damaged:  {summary.truncation.describe()}")
    rows = [("topic", "type", "count", "rate [Hz]", "span [s]", "encoding")]
    for topic in sorted(summary.topics):
        info = summary.topics[topic]
        stats = summary.stats.get(topic)
        count = stats.count if stats else 0
        rate = f"{stats.rate_hz:.1f}" if stats else "-"
        span = f"{(stats.last_ns - stats.first_ns) / 1e9:.3f}" if stats else "-"
        rows.append((topic, info.msgtype, str(count), rate, span, info.encoding))
    _table(rows, right=(2, 3, 4))
    for topic, fit in clocks.items():  # headerless topics with a tick counter
        click.echo(f"clock:    {topic}: receive-time jitter {fit.receive_jitter_ns / 1e6:.3f} ms"
                   f" (interval, robust std), tick-fit jitter {fit.tick_jitter_ns / 1e6:.3f} "
                   f"ms; tick period {fit.period_ns / 1e6:.4f} ms, receive time about the "
                   f"fit {fit.residual_std_ns / 1e6:.3f} ms; {fit.wraps} wraps, "
                   f"{fit.jumps_back} jumps back, {fit.jumps_forward} jumps forward")
    if expected is not None:
        click.echo(f"\nrobot {expected['robot']}:")
        table = [("stream", "topic", "needs", "status")]
        for entry in expected["streams"]:
            table.append((entry["stream"], entry["topic"],
                          "required" if entry["required"] else "optional", entry["status"]))
        _table(table)


def _table(rows: Sequence[Sequence[str]], right: tuple[int, ...] = ()) -> None:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for row in rows:
        cells = [c.rjust(w) if i in right else c.ljust(w)
                 for i, (c, w) in enumerate(zip(row, widths, strict=True))]
        click.echo("  ".join(cells).rstrip())


def _expected(robot: str, topic_map: Path | None, topics: dict[str, Any]) -> dict[str, Any]:
    from virtualskin.data.convert import required_topics
    from virtualskin.data.topicmap import load_topic_map
    from virtualskin.models.robot import RobotModel

    model = RobotModel.load(robot)
    tmap = load_topic_map(topic_map) if topic_map else None
    streams = []
    for spec in required_topics(model, tmap):
        info = topics.get(spec.topic)
        if info is None:
            status = "MISSING" if spec.required else "absent"
        else:
            status = f"present ({info.msgtype})"
        streams.append({"stream": spec.key, "topic": spec.topic, "required": spec.required,
                        "present": info is not None, "status": status})
    return {"robot": model.name, "streams": streams}


def _summary_dict(summary: Any, expected: dict[str, Any] | None) -> dict[str, Any]:
    return {
        "path": str(summary.path), "format": summary.format,
        "messages": summary.message_count, "start_ns": summary.start_ns,
        "end_ns": summary.end_ns, "duration_s": summary.duration_s,
        "truncation": summary.truncation.as_dict() if summary.truncation else None,
        "topics": {
            topic: {"msgtype": info.msgtype, "encoding": info.encoding,
                    "count": summary.stats[topic].count if topic in summary.stats else 0,
                    "rate_hz": summary.stats[topic].rate_hz if topic in summary.stats else 0.0}
            for topic, info in sorted(summary.topics.items())},
        "robot": expected,
    }


@click.command("convert")
@click.argument("log", type=click.Path(path_type=Path))
@click.option("--robot", required=True, metavar="NAME|PATH",
              help="Robot config: a built-in name (g1) or a TOML file.")
@click.option("-o", "--output", required=True, type=click.Path(path_type=Path),
              help="Dataset folder to write (signals.parquet + meta.json).")
@click.option("--reference", default=None, metavar="TOPIC",
              help="Topic whose stamps are the clock (default: the joint states).")
@click.option("--rate", "rate_hz", type=POSITIVE, default=None, metavar="HZ",
              help="Resample onto a uniform clock at HZ instead of a topic's stamps (at "
                   "most 10 × the fastest stream's rate).")
@click.option("--topic-map", "topic_map", default=None, type=click.Path(path_type=Path),
              help="TOML topic map: other topics, or fields of vendor messages "
                   "(docs/dataset.md).")
@click.option("--salvage", is_flag=True, help="Convert the readable part of a truncated log.")
@click.option("--allow-nan", is_flag=True, help="Keep NaN / non-finite values as NaN.")
@click.option("--overwrite", is_flag=True, help="Replace an existing dataset.")
def convert_cmd(log: Path, robot: str, output: Path, reference: str | None,
                rate_hz: float | None, topic_map: Path | None, salvage: bool, allow_nan: bool,
                overwrite: bool) -> None:
    """Convert LOG (MCAP, ROS 1 bag, ROS 2 bag) into a dataset for ROBOT."""
    from virtualskin.data.convert import convert_log

    started = time.perf_counter()
    bar = StderrProgress("converting")
    try:
        result = convert_log(log, robot, output, reference=reference, rate_hz=rate_hz,
                             topic_map=topic_map, salvage=salvage, allow_nan=allow_nan,
                             overwrite=overwrite, progress=bar.fraction)
    finally:
        bar.close()
    elapsed = time.perf_counter() - started
    for warning in result.warnings:
        click.echo(f"warning: {warning}", err=True)
    click.echo(f"wrote {result.path}: {result.rows} rows, {result.duration_s:.3f} s, from "
               f"{result.messages} messages in {elapsed:.1f} s "
               f"({result.messages / max(elapsed, 1e-9):.0f} messages/s)")
