"""vskin report on a dataset without estimates: the recorded signals, and why there are no estimates."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from tests.pipeline.stages import lift_truth as lt
from tests.reports.pdf import page_count, pdf_text
from virtualskin.errors import PipelineError, ReportError
from virtualskin.reports import figures as F
from virtualskin.reports.report import load_report_inputs, write_report

GOLDEN_LOG = Path(__file__).parents[1] / "golden" / "push.mcap"


@pytest.fixture(scope="module")
def stock_dataset(tmp_path_factory):
    """The golden simulated G1 log converted for the G1 without F/T: q, dq, tau, IMU (and
    the log's odometry and truth), no estimates."""
    from virtualskin.data import convert_log

    directory = tmp_path_factory.mktemp("stock")
    robot = lt.robot_without_ft(directory)
    convert_log(GOLDEN_LOG, robot, directory / "ds")
    return directory / "ds", robot


def test_a_dataset_without_estimates_shows_its_signals(stock_dataset, tmp_path):
    dataset, robot = stock_dataset
    assert not list(dataset.glob("estimates-*"))
    out = tmp_path / "signals.pdf"
    result = write_report(dataset, out, robot=robot, png_dir=tmp_path / "png")
    assert result.pages == ("summary", "joints", "joint-rates", "torques", "imu", "odometry")
    assert page_count(out) == 6 and len(result.pngs) == 6
    text = pdf_text(out)
    for heading in ("Signals only: no estimates", "has no estimates-<variant>.parquet",
                    "robot g1-noft has no force/torque sensors", "variants: none",
                    "Joint positions", "Joint velocities", "Joint torques", "IMU",
                    "proper acceleration", "orientation", "Odometry",
                    "left_hip_pitch ... left_ankle_roll", "waist_yaw ... waist_pitch",
                    "right_shoulder_pitch ... right_wrist_yaw", "Streams (meta.json)",
                    "/joint_states", "sensor_msgs/msg/JointState", "3000 / 3000"):
        assert heading in text, heading
    assert "no F/T, odometry, truth" in text
    assert "Contact events" not in text and "Force/torque sensors" not in text


def test_a_robot_with_ft_sensors_gets_their_page(g1, tmp_path):
    from virtualskin.data import convert_log

    convert_log(GOLDEN_LOG, g1, tmp_path / "ds")
    out = tmp_path / "g1.pdf"
    result = write_report(tmp_path / "ds", out, robot=g1)
    assert result.pages == ("summary", "joints", "joint-rates", "torques", "imu", "ft",
                            "odometry")
    text = pdf_text(out)
    assert "left_foot: force" in text and "right_foot: torque" in text
    assert "2 F/T sensor(s)" in text
    assert f"vskin estimate {tmp_path / 'ds'}" in text


def test_cli_report_and_estimate_on_a_stock_dataset(stock_dataset, tmp_path):
    """`report` works; `estimate --variant momentum` refuses, saying why."""
    from virtualskin.cli import main
    from virtualskin.pipeline.estimate import estimate

    dataset, robot = stock_dataset
    runner = CliRunner()
    out = tmp_path / "cli.pdf"
    config = str(dataset.parent / "g1-noft.toml")  # written by lt.robot_without_ft
    ok = runner.invoke(main, ["report", str(dataset), "-o", str(out), "--robot", config])
    assert ok.exit_code == 0, ok.output
    assert "6 pages: summary, joints, joint-rates, torques, imu, odometry" in ok.output
    bad = runner.invoke(main, ["report", str(dataset), "-o", str(out), "--variant", "dynamic",
                               "--robot", config])
    assert bad.exit_code == 1 and bad.output.count("error:") == 1
    assert "has no estimates-<variant>.parquet" in bad.output
    with pytest.raises(PipelineError) as refused:  # the fixture's robot has no stance rule
        estimate(dataset, ("momentum",), robot=robot, log=None)
    assert "variant 'momentum' needs an F/T sensor at every foot" in str(refused.value)
    with pytest.raises(ReportError, match="variant 'static' cannot be shown"):
        load_report_inputs(dataset, ["static"])


def test_joint_groups_are_the_kinematic_chains(g1):
    groups = F.joint_groups(g1)
    assert [len(names) for _, names in groups] == [6, 6, 3, 7, 7]
    assert [name for _, names in groups for name in names] == list(g1.joint_names)


def test_envelope_keeps_spikes_and_euler_angles_are_zyx():
    t = np.arange(100_000) * 0.002
    y = np.zeros((t.size, 1))
    y[54_321] = 7.0
    t_out, y_out = F.envelope(t, y, max_points=1000)
    assert t_out.size == 1000 and y_out.max() == 7.0
    import pinocchio as pin

    rpy = np.array([[0.1, -0.2, 0.3], [-0.4, 0.5, 3.0]])
    quats = []
    for r in rpy:
        q = pin.Quaternion(pin.rpy.rpyToMatrix(r)).coeffs()  # x y z w
        quats.append([q[3], q[0], q[1], q[2]])
    np.testing.assert_allclose(F.euler_zyx(np.array(quats)), rpy, atol=1e-12)


@pytest.mark.parametrize("scenario", ["stand", "push"])
def test_a_simulated_stock_g1_log_is_shown(scenario, tmp_path):
    """Issue 14's check: a stock G1 log (LowState, no F/T, no odometry) of a quiet stand and
    of a push, simulated, converted and shown in `vskin report`, then estimated."""
    from virtualskin.cli import main

    runner = CliRunner()
    log, dataset, out = tmp_path / "s.mcap", tmp_path / "s", tmp_path / "s.pdf"
    for args in (["simulate", scenario, "--robot", "g1-stock", "--duration", "2", "-o",
                  str(log)],
                 ["convert", str(log), "--robot", "g1-stock", "-o", str(dataset)],
                 ["report", str(dataset), "-o", str(out)]):
        result = runner.invoke(main, args)
        assert result.exit_code == 0, result.output
    assert "5 pages: summary, joints, joint-rates, torques, imu" in result.output
    assert page_count(out) == 5
    text = pdf_text(out)
    for heading in ("robot: g1-stock", "robot g1-stock has no force/torque sensors",
                    "no F/T, no odometry, truth", "/lowstate", "unitree_hg/msg/LowState",
                    "Joint torques", "left_hip_pitch ... left_ankle_roll", "IMU"):
        assert heading in text, heading
    estimated = runner.invoke(main, ["estimate", str(dataset)])  # the feet fitted as unknowns
    assert estimated.exit_code == 0, estimated.output
    assert (dataset / "estimates-dynamic.parquet").is_file()
    again = runner.invoke(main, ["report", str(dataset), "-o", str(out)])  # its own PDF
    assert again.exit_code == 0, again.output
    assert "observability" in again.output  # the body page of what the skin can tell apart
