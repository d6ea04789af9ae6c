"""``vskin identify --joints`` and ``vskin estimate --joints`` on a synthetic hanging log (known answer)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.cli_helpers import one_error_line, run_cli
from tests.pipeline.identify.test_joints import COULOMB, draw_truth, write_weld_dataset
from virtualskin.models.joints import JointCalibration
from virtualskin.models.robot import RobotModel


@pytest.fixture(scope="module")
def stock() -> RobotModel:
    return RobotModel.load("g1-stock")


@pytest.fixture(scope="module")
def hanging(stock, tmp_path_factory):
    truth = draw_truth(stock, 5)
    path = write_weld_dataset(tmp_path_factory.mktemp("cli") / "hang", stock, truth, duration=12.0, seed=5,
                              gap=None)
    return path, truth


def test_identify_joints_prints_the_table_and_writes_the_file(hanging, stock, tmp_path):
    dataset, truth = hanging
    out = tmp_path / "cal" / "joints.toml"
    result = run_cli("identify", dataset, "--joints", "-o", out)
    assert result.exit_code == 0, result.output + result.stderr
    text = result.output
    assert "support: weld" in text and "coulomb err" in text and f"wrote {out}" in text
    knee = next(line for line in text.splitlines() if line.startswith("left_knee_joint"))
    assert "OCV" in knee
    cal = JointCalibration.load(out, stock)
    i = stock.joint_names.index("left_knee_joint")
    expected = truth[i, COULOMB] * cal.scale[i] / truth[i, 3]
    assert cal.coulomb_nm[i] == pytest.approx(expected, rel=0.03)
    err = float(knee.split()[-6])  # the Coulomb error column [%]
    assert err == pytest.approx(100 * (cal.coulomb_nm[i] / truth[i, COULOMB] - 1), abs=0.06)
    # a second run replaces the file virtualskin wrote
    again = run_cli("identify", dataset, "--joints", "-o", out)
    assert again.exit_code == 0, again.stderr


def test_identify_joints_refuses_a_file_it_did_not_write(hanging, tmp_path):
    dataset, _ = hanging
    mine = tmp_path / "joints.toml"
    mine.write_text("my notes\n")
    line = one_error_line(run_cli("identify", dataset, "--joints", "-o", mine))
    assert "not a joint calibration that virtualskin wrote" in line
    assert mine.read_text() == "my notes\n"


@pytest.mark.parametrize("args, message", [
    (("--link", "torso_link"), "--link apply to payload identification, not --joints"),
    (("--support", "hover"), "hover"),
    (("--sign-velocity", "0"), "not a finite number > 0"),
])
def test_identify_joints_bad_options(hanging, tmp_path, args, message):
    dataset, _ = hanging
    result = run_cli("identify", dataset, "--joints", *args, "-o", tmp_path / "j.toml")
    assert result.exit_code != 0 and message in result.stderr
    assert not (tmp_path / "j.toml").exists()


def test_joint_options_need_joints(hanging, tmp_path):
    dataset, _ = hanging
    result = run_cli("identify", dataset, "--support", "weld", "-o", tmp_path / "p.toml")
    assert result.exit_code != 0 and "--support need --joints" in result.stderr


def test_estimate_joints_of_another_robot_is_one_error(hanging, tmp_path):
    dataset, _ = hanging
    g1 = RobotModel.load("g1")
    other = JointCalibration.prior(g1)
    other.write(tmp_path / "g1.toml")
    line = one_error_line(run_cli("estimate", dataset, "--joints", tmp_path / "g1.toml"))
    assert "for robot 'g1', not 'g1-stock'" in line


def test_estimate_joints_missing_joints_is_one_error(hanging, stock, tmp_path):
    dataset, _ = hanging
    prior = JointCalibration.prior(stock)
    keep = np.arange(len(prior.joints)) != prior.joints.index("right_elbow_joint")
    partial = JointCalibration(prior.robot, tuple(np.array(prior.joints)[keep]), prior.values[keep],
                               prior.std[keep], prior.identifiable[keep])
    partial.write(tmp_path / "partial.toml")
    line = one_error_line(run_cli("estimate", dataset, "--joints", tmp_path / "partial.toml"))
    assert "right_elbow_joint" in line


def test_estimate_joints_is_passed_to_the_estimator(hanging, stock, tmp_path):
    """The calibration reaches ``estimate(joints=)``: accepted for the dataset's robot (a dry
    run: nothing is computed or written)."""
    dataset, _ = hanging
    JointCalibration.prior(stock).write(tmp_path / "j.toml")
    result = run_cli("estimate", dataset, "--joints", tmp_path / "j.toml", "--dry-run")
    assert result.exit_code == 0, result.stderr
    assert "dry run, nothing written" in result.output
