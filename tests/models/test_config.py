"""Robot configs: built-ins load, user TOMLs work, bad input fails with a helpful message."""

from __future__ import annotations

from pathlib import Path

import pytest

from virtualskin.errors import ModelError
from virtualskin.models.config import builtin_names, load_config
from virtualskin.models.robot import RobotModel

G1_TOML = (Path(__file__).parents[2] / "virtualskin/models/configs/g1.toml").read_text()


def test_builtins():
    assert {"g1", "talos", "icub"} <= set(builtin_names())


def test_g1_model(g1):
    assert g1.nv == 35 and g1.nq == 36
    assert len(g1.joint_names) == 29
    assert g1.mass == pytest.approx(33.34114202, rel=1e-9)
    assert [s.frame for s in g1.config.ft_sensors] == ["left_ankle_roll_link",
                                                      "right_ankle_roll_link"]
    assert len(g1.search_links) >= 20
    assert "pelvis" in g1.search_links  # the floating base is searched too
    torso = g1.link("torso_link")
    assert {"head_link", "logo_link", "imu_in_torso"} <= set(torso.fused)


def test_user_config_by_path(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(G1_TOML.replace('name = "g1"', 'name = "mine"'))
    robot = RobotModel.load(path)
    assert robot.name == "mine" and robot.nv == 35


def test_unknown_robot_lists_builtins():
    with pytest.raises(ModelError, match=r"built-ins: .*g1"):
        load_config("no_such_robot")


def test_missing_urdf(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(G1_TOML.replace('urdf = "erd://g1_description/urdf/g1_29dof_rev_1_0.urdf"',
                                    'urdf = "nowhere/robot.urdf"'))
    with pytest.raises(ModelError, match=r"URDF .nowhere/robot\.urdf. does not exist"):
        load_config(path)


def test_frame_missing_from_urdf(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(G1_TOML.replace('imu_frame = "imu_in_pelvis"', 'imu_frame = "imu_in_pelvs"'))
    with pytest.raises(ModelError, match=r"frame 'imu_in_pelvs' does not exist in g1 "
                                         r"\(did you mean imu_in_pelvis"):
        RobotModel.load(path)


def test_missing_and_mistyped_fields(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(G1_TOML.replace('base_link = "pelvis"\n', ""))
    with pytest.raises(ModelError, match="missing field 'base_link'"):
        load_config(path)
    path.write_text(G1_TOML.replace('base_link = "pelvis"', "base_link = 3"))
    with pytest.raises(ModelError, match="field 'base_link' must be str"):
        load_config(path)
    path.write_text('bogus = 1\n' + G1_TOML)
    with pytest.raises(ModelError, match="unknown field 'bogus'"):
        load_config(path)


def test_unknown_armature_joint(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(G1_TOML.replace("left_knee_joint = 0.0251", "left_kne_joint = 0.0251"))
    with pytest.raises(ModelError, match="joint 'left_kne_joint' does not exist"):
        RobotModel.load(path)


def test_icub_inertias_repaired_identically(robots):
    icub = robots["icub"]
    assert icub.repairs and any("l_ankle_2" in note for note in icub.repairs)


def test_links_below_foot_sensors_are_not_searched(g1):
    """A force on the foot below an F/T sensor is part of the sensor reading: undetectable."""
    assert set(g1.links_below_sensors()) == {"left_ankle_roll_link", "right_ankle_roll_link"}
    assert not set(g1.search_links) & set(g1.links_below_sensors())
    assert "left_ankle_pitch_link" in g1.search_links
