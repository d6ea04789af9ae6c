"""The built-in g1-stock config: the G1 as it ships (LowState, motor-current torques, no F/T)."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from virtualskin.cli import main
from virtualskin.errors import ModelError
from virtualskin.models.config import builtin_names, load_config
from virtualskin.models.robot import RobotModel

STOCK_TOML = (Path(__file__).parents[2]
              / "virtualskin/models/configs/g1-stock.toml").read_text()

# unitree_sdk2 example/g1/low_level/g1_ankle_swing_example.cpp, G1JointIndex 0..28.
G1_JOINT_INDEX = [
    "left_hip_pitch", "left_hip_roll", "left_hip_yaw", "left_knee", "left_ankle_pitch",
    "left_ankle_roll", "right_hip_pitch", "right_hip_roll", "right_hip_yaw", "right_knee",
    "right_ankle_pitch", "right_ankle_roll", "waist_yaw", "waist_roll", "waist_pitch",
    "left_shoulder_pitch", "left_shoulder_roll", "left_shoulder_yaw", "left_elbow",
    "left_wrist_roll", "left_wrist_pitch", "left_wrist_yaw", "right_shoulder_pitch",
    "right_shoulder_roll", "right_shoulder_yaw", "right_elbow", "right_wrist_roll",
    "right_wrist_pitch", "right_wrist_yaw"]


@pytest.fixture(scope="module")
def stock() -> RobotModel:
    return RobotModel.load("g1-stock")


def test_g1_stock_is_a_builtin_with_g1s_model(stock, g1):
    assert "g1-stock" in builtin_names()
    assert stock.joint_names == g1.joint_names
    assert stock.mass == pytest.approx(g1.mass, rel=1e-12)
    assert stock.config.imu_frame == g1.config.imu_frame == "imu_in_pelvis"
    assert [stock.config.armature_of(j) for j in stock.joint_names] == [
        g1.config.armature_of(j) for j in g1.joint_names]
    assert [c.frame for c in stock.config.contacts] == [c.frame for c in g1.config.contacts]


def test_g1_stock_sensor_suite(stock):
    config = stock.config
    assert config.ft_sensors == ()
    assert config.joint_torque.source == "motor_current"
    assert config.joint_torque.torque_constant_error == 0.05
    assert config.lowstate is not None
    assert config.lowstate.type == "unitree_hg/msg/LowState"
    assert (config.lowstate.mode_pr, config.lowstate.mode_machine) == (0, 5)
    assert config.lowstate.rate_hz == 500.0 and config.lowstate.time == "tick"
    # The motor order of LowState is G1JointIndex, which is also the URDF's joint order.
    assert list(config.lowstate.motors) == [f"{n}_joint" for n in G1_JOINT_INDEX]
    assert config.lowstate.motors == stock.joint_names
    for foot in ("left_ankle_roll_link", "right_ankle_roll_link"):
        assert foot not in stock.search_links
    assert "pelvis" in stock.search_links and "torso_link" in stock.search_links


@pytest.mark.parametrize(("joint", "coulomb", "viscous"), [
    ("left_hip_pitch_joint", 1.6, 0.16), ("waist_yaw_joint", 1.6, 0.16),   # N7520-14.3
    ("right_hip_roll_joint", 2.4, 0.24), ("left_knee_joint", 2.4, 0.24),   # N7520-22.5
    ("left_shoulder_yaw_joint", 0.6, 0.06), ("right_wrist_roll_joint", 0.6, 0.06),  # N5020
    ("left_ankle_pitch_joint", 1.2, 0.12), ("waist_pitch_joint", 1.2, 0.12),  # 2 x N5020
    ("right_wrist_yaw_joint", 0.6, 0.06),                                  # W4010-25
])
def test_friction_priors_per_motor_family(stock, joint, coulomb, viscous):
    torque = stock.config.joint_torque
    assert torque.coulomb_of(joint) == coulomb
    assert torque.viscous_of(joint) == viscous


def test_every_joint_has_a_friction_prior(stock):
    torque = stock.config.joint_torque
    assert set(torque.coulomb_nm) == set(torque.viscous_nms) == set(stock.joint_names)


def test_research_configs_keep_torque_sensors(g1):
    assert g1.config.joint_torque.source == "sensor"
    assert g1.config.lowstate is None
    assert g1.config.joint_torque.coulomb_of("left_knee_joint") == 0.0


def _write(tmp_path: Path, old: str, new: str) -> Path:
    assert old in STOCK_TOML, old
    path = tmp_path / "stock.toml"
    path.write_text(STOCK_TOML.replace(old, new, 1))
    return path


@pytest.mark.parametrize(("old", "new", "message"), [
    ("left_knee_joint = 2.4", "left_knee_joint = -2.4",
     r"joint_torque\.coulomb_nm\.left_knee_joint must be ≥ 0 N·m, got -2.4"),
    ("left_knee_joint = 0.24", "left_knee_joint = nan",
     r"viscous_nms\.left_knee_joint must be a finite number"),
    ("torque_constant_error = 0.05", "torque_constant_error = -0.05",
     r"torque_constant_error must be in \[0, 1\), got -0.05"),
    ('source = "motor_current"', 'source = "current"',
     r"source is 'current' \(did you mean motor_current\?\); choices: sensor, motor_current"),
    ("mode_pr = 0", "mode_pr = 0.0", r"mode_pr must be an integer, got 0\.0"),
    ("mode_machine = 5", "mode_machine = 300", r"mode_machine must be in \[0, 255\], got 300"),
    ("mode_machine = 5", "mode_machine = true", r"mode_machine must be an integer, got True"),
    ("rate_hz = 500.0", "rate_hz = 0.0", r"rate_hz must be > 0 Hz, got 0\.0"),
    ('time = "tick"', 'time = "ticks"', r"time is 'ticks' \(did you mean tick\?\)"),
    ('topic = "/lowstate"', 'topc = "/lowstate"', r"unknown field 'topc' \(did you mean topic"),
    ('mode_machine = 5\n', '', r"missing field 'mode_machine'"),
    ('    "waist_yaw_joint",', '    "left_knee_joint",',
     r"lowstate.motors\[12\] 'left_knee_joint' is also motor 3"),
])
def test_bad_schema_values_are_one_model_error(tmp_path, old, new, message):
    with pytest.raises(ModelError, match=message):
        load_config(_write(tmp_path, old, new))


@pytest.mark.parametrize(("old", "new", "message"), [
    ("left_knee_joint = 2.4", "left_kne_joint = 2.4",
     r"joint_torque\.coulomb_nm: unknown joint 'left_kne_joint' \(did you mean "
     r"left_knee_joint"),
    ('    "waist_yaw_joint",', '    "waist_yaw",',
     r"lowstate\.motors: unknown joint 'waist_yaw' \(did you mean waist_yaw_joint"),
    ('    "waist_yaw_joint",', '',
     r"motors gives no motor slot to 1 of the URDF's 29 joints: waist_yaw_joint"),
])
def test_joints_must_exist_in_the_urdf(tmp_path, old, new, message):
    with pytest.raises(ModelError, match=message):
        RobotModel.load(_write(tmp_path, old, new))


def test_cli_lists_and_shows_g1_stock():
    runner = CliRunner()
    listed = runner.invoke(main, ["robots"])
    assert listed.exit_code == 0 and "g1-stock" in listed.output
    shown = runner.invoke(main, ["robot", "show", "g1-stock"])
    assert shown.exit_code == 0, shown.output
    assert "imu_in_pelvis on /lowstate" in shown.output and "f/t" not in shown.output
