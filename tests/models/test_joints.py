"""JointCalibration: the joints.toml round trip, the correction's convention, validation, the mark."""

from __future__ import annotations

import math

import numpy as np
import pytest

from virtualskin.errors import DataError, ModelError
from virtualskin.models.joints import (
    JOINTS_MARKER,
    PARAMETERS,
    JointCalibration,
    sign_smooth,
)
from virtualskin.models.robot import RobotModel


@pytest.fixture(scope="module")
def stock() -> RobotModel:
    return RobotModel.load("g1-stock")


def calibration(robot: RobotModel, seed: int = 0) -> JointCalibration:
    rng = np.random.default_rng(seed)
    nj = len(robot.joint_names)
    values = np.column_stack([rng.normal(0, 0.2, nj), rng.uniform(0.3, 2.5, nj),
                              rng.uniform(0.02, 0.3, nj), rng.uniform(0.9, 1.1, nj)])
    std = np.abs(rng.normal(0, 0.01, (nj, 4)))
    ident = rng.random((nj, 4)) > 0.3
    return JointCalibration(robot.name, tuple(robot.joint_names), values, std, ident, 0.03,
                            {"dataset": "x", "samples": 12})


def test_round_trip_is_exact_and_marked(stock, tmp_path):
    cal = calibration(stock)
    path = tmp_path / "joints.toml"
    cal.write(path)
    back = JointCalibration.load(path, stock)
    assert back.joints == cal.joints and back.robot == "g1-stock"
    assert np.array_equal(back.values, cal.values) and np.array_equal(back.std, cal.std)
    assert np.array_equal(back.identifiable, cal.identifiable)
    assert back.sign_velocity == 0.03 and back.meta["samples"] == 12
    assert back.digest() == cal.digest()
    assert JOINTS_MARKER.found(path)
    foreign = tmp_path / "notes.toml"
    foreign.write_text('title = "mine"\n')
    assert not JOINTS_MARKER.found(foreign)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left


def test_digest_follows_content_not_meta(stock):
    cal = calibration(stock)
    same = JointCalibration(cal.robot, cal.joints, cal.values, cal.std, cal.identifiable, cal.sign_velocity,
                            {"dataset": "elsewhere"})
    assert same.digest() == cal.digest()
    values = cal.values.copy()
    values[3, 1] += 1e-9
    moved = JointCalibration(cal.robot, cal.joints, values, cal.std, cal.identifiable, cal.sign_velocity)
    assert moved.digest() != cal.digest()


def test_correct_is_the_convention(stock):
    """tau = scale tau_m − offset − coulomb tanh(dq / v_s) − viscous dq, joint by joint."""
    cal = calibration(stock)
    rng = np.random.default_rng(4)
    tau_m = rng.normal(0, 5, (7, len(cal.joints)))
    dq = rng.normal(0, 0.5, (7, len(cal.joints)))
    out = cal.correct(tau_m, dq)
    i, n = 5, 3
    offset, coulomb, viscous, scale = cal.values[i]
    expected = scale * tau_m[n, i] - offset - coulomb * math.tanh(dq[n, i] / 0.03) - viscous * dq[n, i]
    assert out[n, i] == pytest.approx(expected, rel=1e-12)
    assert sign_smooth(np.array([1.0, -1.0]), 0.01) == pytest.approx([1.0, -1.0])
    with pytest.raises(ModelError, match="must both be"):
        cal.correct(tau_m[:, :3], dq[:, :3])


def test_order_follows_the_robot(stock, tmp_path):
    cal = calibration(stock)
    order = list(reversed(range(len(cal.joints))))
    shuffled = JointCalibration(cal.robot, tuple(cal.joints[i] for i in order), cal.values[order],
                                cal.std[order], cal.identifiable[order], cal.sign_velocity)
    shuffled.write(tmp_path / "j.toml")
    back = JointCalibration.load(tmp_path / "j.toml", stock)
    assert back.joints == stock.joint_names and np.array_equal(back.values, cal.values)


def test_another_robots_file_names_both(stock, tmp_path):
    other = JointCalibration("g1", stock.joint_names, np.ones((29, 4)), np.zeros((29, 4)),
                             np.ones((29, 4), dtype=bool))
    other.write(tmp_path / "j.toml")
    with pytest.raises(ModelError, match="for robot 'g1', not 'g1-stock'"):
        JointCalibration.load(tmp_path / "j.toml", stock)


def test_missing_and_unknown_joints_are_named(stock, tmp_path):
    cal = calibration(stock)
    keep = [i for i, j in enumerate(cal.joints) if j != "left_knee_joint"]
    names = (*(cal.joints[i] for i in keep[:-1]), "tail_joint")
    partial = JointCalibration(cal.robot, names, cal.values[keep], cal.std[keep], cal.identifiable[keep])
    partial.write(tmp_path / "j.toml")
    with pytest.raises(ModelError) as err:
        JointCalibration.load(tmp_path / "j.toml", stock)
    text = str(err.value)
    assert "left_knee_joint" in text and "right_wrist_yaw_joint" in text and "tail_joint" in text
    assert str(tmp_path / "j.toml") in text


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace("coulomb_nm = ", "coulomb_nm = nan #", 1), "non-finite value"),
    (lambda t: t.replace("scale_std = ", "scale_std = inf #", 1), "non-finite 1σ"),
    (lambda t: t.replace("viscous_nms = ", 'viscous_nms = "x" #', 1), "must be a number"),
    (lambda t: t.replace('format = "virtualskin.joints"', 'format = "other"'), "not a virtualskin joint"),
    (lambda t: t.replace("sign_velocity_rads = ", "sign_velocity_rads = -1 #"), "sign_velocity"),
    (lambda t: t + "\n[[[", "not valid TOML"),
])
def test_bad_files_are_clear_errors(stock, tmp_path, edit, message):
    path = tmp_path / "j.toml"
    calibration(stock).write(path)
    path.write_text(edit(path.read_text()))
    with pytest.raises((ModelError, DataError), match=message):
        JointCalibration.load(path, stock)


def test_missing_file(stock, tmp_path):
    with pytest.raises(DataError, match="no such file"):
        JointCalibration.load(tmp_path / "none.toml", stock)


def test_prior_is_the_config(stock):
    prior = JointCalibration.prior(stock)
    i = stock.joint_names.index("left_knee_joint")
    assert prior.values[i].tolist() == [0.0, 2.4, 0.24, 1.0]
    assert prior.std[i, PARAMETERS.index("scale")] == 0.05
    assert not prior.identifiable.any()


@pytest.mark.parametrize("column, value, message", [
    (3, -1.0, r"torque scale outside \[0\.5, 2\] for"),
    (3, 3.0, r"torque scale outside \[0\.5, 2\] for"),
    (2, -5.0, r"negative viscous friction"),
])
def test_physically_impossible_values_are_refused(column: int, value: float, message: str
                                                  ) -> None:
    from virtualskin.models.joints import JointCalibration
    from virtualskin.models.robot import RobotModel

    prior = JointCalibration.prior(RobotModel.load("g1-stock"))
    values = prior.values.copy()
    values[4, column] = value
    with pytest.raises(ModelError, match=message) as info:
        JointCalibration(prior.robot, prior.joints, values, prior.std, prior.identifiable,
                         prior.sign_velocity, prior.meta)
    assert prior.joints[4] in str(info.value)
    values[4, column] = -0.001 if column == 2 else 0.97  # a hair below zero, percents: fine
    JointCalibration(prior.robot, prior.joints, values, prior.std, prior.identifiable,
                     prior.sign_velocity, prior.meta)
