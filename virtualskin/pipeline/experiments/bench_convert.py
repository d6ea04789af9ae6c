"""Benchmarks of the log tool chain: LogWriter µs/message, convert speed and peak memory.

Convert is compared with a plain rosbags AnyReader + deserialize + DataFrame loop, at two
log lengths, and a short log is converted onto uniform clocks of rising rate (the
resampling's memory, which must stay flat in the rate).

``convert_over_naive`` is measured in one process: after one conversion that pays the
imports, convert and the loop alternate ``SPEED_REPEATS`` times on the same log, and the
best wall time of each is kept (a busy machine slows both alike). It is measured on the
synthetic log of each format (``SPEED_FORMATS``); the MCAP one is the headline figure.

Each conversion runs in a fresh subprocess so that its peak resident memory
(``ru_maxrss``) is its own; the figure reported is the peak above the memory the process
held once its imports were done (``rss_peak_mb``), over the whole conversion: reading,
sorting, resampling and writing.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from virtualskin.errors import DataError


@dataclass(frozen=True)
class RunFigures:
    """One measured run: messages handled, wall and CPU time [s], messages per wall
    second and per CPU second (steadier on a busy machine), peak memory [MB], and the rows
    a conversion wrote (0 for the AnyReader loop)."""

    messages: int
    seconds: float
    cpu_seconds: float
    messages_per_s: float
    messages_per_cpu_s: float
    rss_peak_mb: float
    rows: int = 0


@dataclass(frozen=True)
class ConvertBench:
    """Convert vs the AnyReader loop on one synthetic MCAP of ``log_seconds`` at 1 kHz."""

    log_seconds: float
    log_mb: float
    convert: RunFigures
    anyreader_loop: RunFigures


@dataclass(frozen=True)
class RateBench:
    """Convert of one synthetic 1 kHz MCAP of ``log_seconds`` onto a uniform clock of
    ``rate_hz`` [Hz] (``--rate``)."""

    log_seconds: float
    rate_hz: float
    convert: RunFigures


@dataclass(frozen=True)
class SpeedRatio:
    """Convert against the AnyReader loop in one process, on one log of ``log_seconds``:
    best wall times [s] of ``repeats`` interleaved runs, the first conversion's (imports
    included), messages, ``ratio`` = loop / convert; the same of CPU times [s]
    (``ratio_cpu``: steadier when other work shares the machine)."""

    format: str
    log_seconds: float
    messages: int
    repeats: int
    convert_s: float
    first_convert_s: float
    anyreader_loop_s: float
    ratio: float
    convert_cpu_s: float
    anyreader_loop_cpu_s: float
    ratio_cpu: float


@dataclass(frozen=True)
class BenchReport:
    """All figures of ``convert_bench``."""

    writer_us_per_message: dict[str, float]
    runs: tuple[ConvertBench, ...]
    rates: tuple[RateBench, ...] = ()
    speed: tuple[SpeedRatio, ...] = ()

    @property
    def convert_over_naive(self) -> float | None:
        """Convert's speed over the AnyReader loop's on the MCAP log (None: not measured)."""
        mcap = [s.ratio for s in self.speed if s.format == "mcap"]
        return mcap[0] if mcap else None

    def lines(self) -> list[str]:
        """Human-readable report."""
        out = ["LogWriter, CPU µs per message (standard types, g1 joint states): " + ", ".join(
            f"{fmt} {us:.1f}" for fmt, us in self.writer_us_per_message.items())]
        out.append(f"{'log':>6} {'size':>7} | {'convert: msg/s':>14} {'msg/cpu-s':>9} "
                   f"{'peak MB':>7} | {'AnyReader loop: msg/s':>21} {'msg/cpu-s':>9} "
                   f"{'peak MB':>7}")
        for run in self.runs:
            c, a = run.convert, run.anyreader_loop
            out.append(f"{run.log_seconds:>4.0f} s {run.log_mb:>5.1f}MB | "
                       f"{c.messages_per_s:>14.0f} {c.messages_per_cpu_s:>9.0f} "
                       f"{c.rss_peak_mb:>7.1f} | {a.messages_per_s:>21.0f} "
                       f"{a.messages_per_cpu_s:>9.0f} {a.rss_peak_mb:>7.1f}")
        for rate in self.rates:
            c = rate.convert
            out.append(f"{rate.log_seconds:>4.0f} s log --rate {rate.rate_hz:>7.0f} Hz: "
                       f"{c.rows:>7d} rows in {c.seconds:5.2f} s, peak {c.rss_peak_mb:6.1f} MB")
        for speed in self.speed:
            out.append(f"{speed.format:>8} {speed.log_seconds:.0f} s, one process, best of "
                       f"{speed.repeats}: convert {speed.convert_s:.3f} s (first "
                       f"{speed.first_convert_s:.3f} s), AnyReader loop "
                       f"{speed.anyreader_loop_s:.3f} s: convert / naive = {speed.ratio:.2f} "
                       f"(CPU {speed.ratio_cpu:.2f})")
        return out

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form (with ``convert_over_naive``)."""
        return {**asdict(self), "convert_over_naive": self.convert_over_naive}


def writer_bench(messages: int = 20_000, workdir: Path | None = None) -> dict[str, float]:
    """CPU µs per ``LogWriter.write`` for each format, on a mix like the simulator's."""
    import numpy as np

    from virtualskin.data.logs import LogWriter

    names = [f"joint_{i}_joint" for i in range(29)]
    header = {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": "pelvis"}
    vec = {"x": 1.0, "y": 2.0, "z": 3.0}
    quat = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    mix: list[tuple[str, str, dict[str, Any]]] = [
        ("/joint_states", "sensor_msgs/msg/JointState", {
            "header": header, "name": names, "position": np.zeros(29),
            "velocity": np.zeros(29), "effort": np.zeros(29)}),
        ("/ft/left_foot", "geometry_msgs/msg/WrenchStamped",
         {"header": header, "wrench": {"force": vec, "torque": vec}}),
        ("/imu", "sensor_msgs/msg/Imu", {"header": header, "orientation": quat,
                                         "angular_velocity": vec, "linear_acceleration": vec}),
        ("/odom", "nav_msgs/msg/Odometry", {
            "header": header, "child_frame_id": "pelvis",
            "pose": {"pose": {"position": vec, "orientation": quat}},
            "twist": {"twist": {"linear": vec, "angular": vec}}}),
        ("/truth/contact_point", "geometry_msgs/msg/PointStamped", {"header": header,
                                                                    "point": vec}),
        ("/truth/contact_link", "std_msgs/msg/String", {"data": "torso_link"}),
    ]
    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        for fmt, name in (("mcap", "w.mcap"), ("rosbag2", "w2"), ("bag", "w.bag")):
            with LogWriter(Path(tmp) / name, fmt) as writer:  # type: ignore[arg-type]
                rounds = max(1, messages // len(mix))
                started = time.process_time()
                for i in range(rounds):
                    for topic, msgtype, msg in mix:
                        writer.write(topic, msgtype, i * 1_000_000, msg)
                elapsed = time.process_time() - started
            out[fmt] = elapsed / (rounds * len(mix)) * 1e6
    return out


SPEED_FORMATS: tuple[str, ...] = ("mcap", "rosbag2", "bag")
"""Formats whose synthetic log of S seconds the one-process ratio is measured on."""
SPEED_REPEATS = 3
"""Interleaved runs of convert and of the AnyReader loop in the one-process ratio."""
SPEED_SUFFIXES = {"mcap": ".mcap", "bag": ".bag"}
"""File suffix of each format's synthetic log (a ROS 2 bag is a folder)."""
RATE_LOG_SECONDS = 3.0
"""Length of the log converted at rising ``--rate`` [s]."""
RATES_HZ = (1000.0, 10_000.0)
"""Uniform clock rates of the rate runs [Hz] (up to 10 × the log's 1 kHz, the bound)."""


def convert_bench(seconds: float = 60.0, lengths: Sequence[float] | None = None,
                  workdir: Path | None = None, robot: str = "g1",
                  rates_hz: Sequence[float] = RATES_HZ,
                  speed_formats: Sequence[str] = SPEED_FORMATS,
                  repeats: int = SPEED_REPEATS) -> BenchReport:
    """Convert synthetic MCAP logs of ``lengths`` seconds (default: seconds/2 and seconds)
    at 1 kHz and time a plain AnyReader loop over the same files, each in a fresh process
    (peak memory); then convert a ``RATE_LOG_SECONDS`` log onto uniform clocks of
    ``rates_hz``; then the one-process ratio (``speed_ratio``) on a log of ``seconds`` in
    each of ``speed_formats``."""
    from virtualskin.models.robot import RobotModel
    from virtualskin.pipeline.experiments.synthetic_log import write_synthetic_log

    lengths = tuple(lengths) if lengths else (seconds / 2, seconds)
    joints = RobotModel.load(robot).joint_names
    runs = []
    writer = writer_bench(workdir=workdir)
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        for length in lengths:
            log = write_synthetic_log(Path(tmp) / f"bench_{length:g}s.mcap", joints,
                                      seconds=length)
            size_mb = log.stat().st_size / 1e6
            convert = _child("convert", log, Path(tmp) / f"ds_{length:g}", robot)
            loop = _child("anyreader", log, None, robot)
            runs.append(ConvertBench(length, size_mb, convert, loop))
        rates = []
        if rates_hz:
            log = write_synthetic_log(Path(tmp) / "bench_rate.mcap", joints,
                                      seconds=RATE_LOG_SECONDS)
            for rate in rates_hz:
                rates.append(RateBench(RATE_LOG_SECONDS, rate, measure_convert(
                    log, Path(tmp) / f"ds_rate_{rate:g}", robot, rate_hz=rate)))
        speed = []
        for fmt in speed_formats:
            log = write_synthetic_log(Path(tmp) / f"speed{SPEED_SUFFIXES.get(fmt, '')}", joints,
                                      seconds=max(lengths), format=fmt)  # type: ignore[arg-type]
            speed.append(speed_ratio(log, Path(tmp) / f"ds_speed_{fmt}", robot, fmt,
                                     max(lengths), repeats))
    return BenchReport(writer, tuple(runs), tuple(rates), tuple(speed))


def speed_ratio(log: Path, output: Path, robot: str, fmt: str, log_seconds: float,
                repeats: int = SPEED_REPEATS) -> SpeedRatio:
    """Convert ``log`` into ``output`` and run the AnyReader loop over it in this process:
    one conversion first (imports, caches), then ``repeats`` interleaved runs of each; the
    best wall time of each [s]."""
    from virtualskin.data.convert import convert_log
    from virtualskin.models.robot import RobotModel

    model = RobotModel.load(robot)
    started = time.perf_counter()
    result = convert_log(log, model, output, overwrite=True)
    first = time.perf_counter() - started
    best = {"convert": [math.inf, math.inf], "loop": [math.inf, math.inf]}  # wall, CPU [s]
    runs = {"convert": lambda: convert_log(log, model, output, overwrite=True),
            "loop": lambda: anyreader_loop(log)}
    for _ in range(repeats):
        for name, run in runs.items():
            started, cpu_started = time.perf_counter(), time.process_time()
            run()
            wall, cpu = time.perf_counter() - started, time.process_time() - cpu_started
            best[name] = [min(best[name][0], wall), min(best[name][1], cpu)]
    (convert_s, convert_cpu), (loop_s, loop_cpu) = best["convert"], best["loop"]
    return SpeedRatio(fmt, log_seconds, result.messages, repeats, convert_s, first, loop_s,
                      loop_s / convert_s, convert_cpu, loop_cpu, loop_cpu / convert_cpu)


def measure_convert(log: Path, output: Path, robot: str, rate_hz: float | None = None
                    ) -> RunFigures:
    """Convert ``log`` into ``output`` in a fresh process (``rate_hz``: a uniform clock
    [Hz]); its time and peak memory."""
    return _child("convert", log, output, robot, rate_hz)


def _child(kind: str, log: Path, output: Path | None, robot: str,
           rate_hz: float | None = None) -> RunFigures:
    args = json.dumps({"kind": kind, "log": str(log), "rate_hz": rate_hz,
                       "output": None if output is None else str(output), "robot": robot})
    proc = subprocess.run([sys.executable, "-m", "virtualskin.pipeline.experiments.bench_convert", args],
                          capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise DataError(f"benchmark child '{kind}' failed: {proc.stderr.strip()[-500:]}")
    figures = json.loads(proc.stdout.strip().splitlines()[-1])
    return RunFigures(**figures)


def _run_child(spec: dict[str, Any]) -> RunFigures:

    import pandas as pd  # noqa: F401 - imported before the baseline measure
    import pyarrow.parquet  # noqa: F401

    from virtualskin.data.convert import convert_log
    from virtualskin.models.robot import RobotModel

    model = RobotModel.load(spec["robot"])
    from rosbags.highlevel import AnyReader  # noqa: F401

    base_kb = _reset_peak_rss_kb()
    cpu_started = time.process_time()
    started = time.perf_counter()
    rows = 0
    if spec["kind"] == "convert":
        result = convert_log(spec["log"], model, spec["output"], overwrite=True,
                             rate_hz=spec.get("rate_hz"))
        messages, rows = result.messages, result.rows
    else:
        messages = anyreader_loop(Path(spec["log"]))
    elapsed = time.perf_counter() - started
    cpu = time.process_time() - cpu_started
    peak_kb = _peak_rss_kb()
    return RunFigures(messages, elapsed, cpu, messages / elapsed, messages / max(cpu, 1e-9),
                      (peak_kb - base_kb) / 1024, rows)


def _reset_peak_rss_kb() -> float:
    """Reset the kernel's peak-RSS mark (Linux ``clear_refs`` 5) and return the RSS now [kB].

    Without the reset, ``ru_maxrss`` keeps the peak of the imports, which hides a smaller
    conversion entirely; elsewhere it falls back to ``ru_maxrss``.
    """
    import resource

    try:
        Path("/proc/self/clear_refs").write_text("5")
        return _status_kb("VmRSS")
    except OSError:
        return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def _peak_rss_kb() -> float:
    import resource

    try:
        return _status_kb("VmHWM")
    except OSError:
        return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def _status_kb(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return float(line.split()[1])
    raise OSError(f"no {field} in /proc/self/status")


def anyreader_loop(path: Path) -> int:
    """The plain approach: rosbags' AnyReader, deserialize every message, collect the numbers
    per topic into lists, build one DataFrame per topic. Returns the messages read."""
    import numpy as np
    import pandas as pd
    from rosbags.highlevel import AnyReader

    def stamp(m: Any) -> int:
        return int(m.header.stamp.sec) * 1_000_000_000 + int(m.header.stamp.nanosec)

    def vec(v: Any) -> list[float]:
        return [v.x, v.y, v.z]

    def quat(q: Any) -> list[float]:
        return [q.w, q.x, q.y, q.z]

    extract = {
        "sensor_msgs/msg/JointState": lambda m: [stamp(m), *np.concatenate(
            [m.position, m.velocity, m.effort])],
        "geometry_msgs/msg/WrenchStamped": lambda m: [stamp(m), *vec(m.wrench.force),
                                                      *vec(m.wrench.torque)],
        "sensor_msgs/msg/Imu": lambda m: [stamp(m), *vec(m.linear_acceleration),
                                          *vec(m.angular_velocity), *quat(m.orientation)],
        "nav_msgs/msg/Odometry": lambda m: [stamp(m), *vec(m.pose.pose.position),
                                            *quat(m.pose.pose.orientation),
                                            *vec(m.twist.twist.linear),
                                            *vec(m.twist.twist.angular)],
        "geometry_msgs/msg/PointStamped": lambda m: [stamp(m), *vec(m.point)],
        "std_msgs/msg/String": lambda m: [m.data],
    }
    rows: dict[str, list[list[Any]]] = {}
    count = 0
    with AnyReader([path]) as reader:
        for connection, _, raw in reader.messages():
            msg = reader.deserialize(raw, connection.msgtype)
            rows.setdefault(connection.topic, []).append(extract[connection.msgtype](msg))
            count += 1
    frames = {topic: pd.DataFrame(values) for topic, values in rows.items()}
    assert sum(len(f) for f in frames.values()) == count
    return count


if __name__ == "__main__":
    print(json.dumps(asdict(_run_child(json.loads(sys.argv[1])))))
