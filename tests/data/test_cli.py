"""``vskin inspect`` and ``vskin convert`` through click's CliRunner, bad input included."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner, Result

from tests.data.helpers import leftovers, truncate
from virtualskin.cli import main
from virtualskin.data import load_dataset
from virtualskin.models.robot import RobotModel
from virtualskin.pipeline.experiments.synthetic_log import write_synthetic_log


def run(command: str, *args: str | Path) -> Result:
    """``vskin COMMAND ARGS...`` through the group, whose handler turns errors into one line."""
    return CliRunner().invoke(main, [command, *(str(a) for a in args)])


def assert_fails(result: Result, *fragments: str) -> str:
    """Exit 1 with exactly one line, ``error: ...``, on stderr; returns it."""
    assert result.exit_code == 1, (result.output, result.exception)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


def test_inspect_lists_topics_and_the_robot_s_expectations(logs: dict[str, Path]) -> None:
    result = run("inspect", logs["bag"], "--robot", "g1")
    assert result.exit_code == 0, result.output
    out = result.stdout
    assert "(bag," in out and "2.499 s, 22501 messages" in out
    assert "/joint_states" in out and "sensor_msgs/msg/JointState" in out and "1000.0" in out
    assert "ft.left_foot /ft/left_foot" in " ".join(out.split())  # columns padded
    assert "present (geometry_msgs/msg/WrenchStamped)" in out
    summary = json.loads(run("inspect", logs["mcap"], "--json", "--robot", "g1").stdout)
    assert summary["topics"]["/imu"]["count"] == 2500
    assert all(s["present"] for s in summary["robot"]["streams"]
               if s["stream"] not in ("truth.joints", "truth.contacts"))  # not in the
    # synthetic log: no joint truth, no per-contact truth


def test_inspect_reports_damage(logs: dict[str, Path], tmp_path: Path) -> None:
    cut = truncate(logs["mcap"], 0.6, tmp_path / "cut.mcap")
    result = run("inspect", cut)
    assert result.exit_code == 0
    assert "damaged:" in result.stdout and "readable:" in result.stdout


def test_convert_writes_a_dataset(logs: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "ds"
    result = run("convert", logs["rosbag2"], "--robot", "g1", "-o", out, "--rate", "200")
    assert result.exit_code == 0, result.output
    assert "wrote" in result.stdout and "500 rows" in result.stdout
    assert len(load_dataset(out).signals) == 500


def test_missing_file(tmp_path: Path) -> None:
    assert_fails(run("convert", tmp_path / "nope.mcap", "--robot", "g1", "-o", tmp_path / "ds"),
                 "does not exist")
    assert list(tmp_path.iterdir()) == []
    assert_fails(run("inspect", tmp_path / "nope.mcap"), "does not exist")


@pytest.mark.parametrize("key,fraction", [("mcap", 0.6), ("bag", 0.7)])
def test_truncated_log_fails_and_salvage_converts_the_readable_part(
        logs: dict[str, Path], tmp_path: Path, key: str, fraction: float) -> None:
    cut = truncate(logs[key], fraction, tmp_path / logs[key].name)
    out = tmp_path / "ds"
    line = assert_fails(run("convert", cut, "--robot", "g1", "-o", out),
                        "truncated", "readable:", "--salvage")
    assert not out.exists() and leftovers(tmp_path) == []
    readable_s = float(line.split(" messages, ")[1].split(" s of log")[0])
    result = run("convert", cut, "--robot", "g1", "-o", out, "--salvage")
    assert result.exit_code == 0, result.output
    assert "warning: salvaged:" in result.stderr
    ds = load_dataset(out)
    assert 0 < ds.t[-1] <= readable_s
    assert ds.meta["source"]["truncation"]["readable_s"] == pytest.approx(readable_s, abs=1e-3)


def test_log_without_the_joint_topic_lists_its_topics(g1: RobotModel, tmp_path: Path) -> None:
    log = write_synthetic_log(tmp_path / "x.mcap", g1.joint_names, seconds=0.2,
                              mutate=lambda topic, i, m: None if topic == "/joint_states" else m)
    assert_fails(run("convert", log, "--robot", "g1", "-o", tmp_path / "ds"),
                 "/joint_states (joints)", "topics in the log:", "/imu [sensor_msgs/msg/Imu]",
                 "/ft/left_foot")
    assert leftovers(tmp_path) == [] and not (tmp_path / "ds").exists()


def test_joints_that_do_not_match_the_robot(g1: RobotModel, tmp_path: Path) -> None:
    names = [f"other_{i}" for i in range(len(g1.joint_names))]
    log = write_synthetic_log(tmp_path / "x.bag", names, seconds=0.2, truth=False)
    assert_fails(run("convert", log, "--robot", "g1", "-o", tmp_path / "ds"),
                 "lack 29 of the robot's 29 joints", "left_hip_pitch_joint",
                 "the log's joint names:", "other_0")
    assert leftovers(tmp_path) == [] and not (tmp_path / "ds").exists()


def test_nan_values_are_reported_or_kept(g1: RobotModel, tmp_path: Path) -> None:
    def mutate(topic: str, i: int, msg: dict[str, Any]) -> dict[str, Any]:
        if topic == "/ft/left_foot" and i in (100, 101, 150):
            msg["wrench"]["force"]["x"] = math.nan
        if topic == "/imu" and i == 150:
            msg["orientation"] = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 0.0}
        return msg

    log = write_synthetic_log(tmp_path / "x.mcap", g1.joint_names, seconds=0.3, truth=False,
                              mutate=mutate)
    out = tmp_path / "ds"
    assert_fails(run("convert", log, "--robot", "g1", "-o", out),
                 "7 NaN or non-numeric values", "ft.left_foot.fx (3)", "imu.qw (1)",
                 "0.100 s into the log", "--allow-nan")
    assert not out.exists() and leftovers(tmp_path) == []
    result = run("convert", log, "--robot", "g1", "-o", out, "--allow-nan")
    assert result.exit_code == 0, result.output
    ds = load_dataset(out)
    fx = ds.signals["ft.left_foot.fx"]
    assert fx.isna().sum() == 3 and math.isnan(fx.iloc[100]) and not math.isnan(fx.iloc[99])
    assert ds.signals["imu.qw"].isna().sum() == 1
    assert ds.meta["streams"]["ft.left_foot"]["nan_values"] == 3


def test_bad_robot_and_topic_map(logs: dict[str, Path], tmp_path: Path) -> None:
    assert_fails(run("convert", logs["mcap"], "--robot", "r2d2", "-o", tmp_path / "ds"),
                 "built-ins:")
    (tmp_path / "map.toml").write_text("[arms]\ntopic = '/x'\n")
    assert_fails(run("convert", logs["mcap"], "--robot", "g1", "-o", tmp_path / "ds",
                     "--topic-map", tmp_path / "map.toml"), "unknown section [arms]")
    assert not (tmp_path / "ds").exists()
