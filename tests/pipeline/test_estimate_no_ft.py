"""Robots without foot F/T: estimate fits the stance-foot wrenches as unknowns.

Against MuJoCo's truth: a simulated ``g1-stock`` push (LowState, torques from the motor
model; ideal sensors and no joint friction, so the answer is known to a fraction of a N),
a one-sensor suite (the golden ``g1`` log with the right foot's F/T sensor removed), and a
hanging robot (no foot ever in stance), which must say that it cannot estimate.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from virtualskin.data.schema import EVENTS_COLUMNS
from virtualskin.errors import PipelineError

GOLDEN_LOG = Path(__file__).parents[1] / "golden" / "push.mcap"
G1_TOML = (Path(__file__).parents[2] / "virtualskin/models/configs/g1.toml").read_text()


def _truth_mean(dataset: Path, event: pd.Series) -> np.ndarray:
    signals = pd.read_parquet(dataset / "signals.parquet")
    t = signals["t"].to_numpy()
    inside = (t >= event["start"]) & (t <= event["end"])
    return np.asarray(signals.loc[inside, ["truth.fx", "truth.fy", "truth.fz"]].mean())


@pytest.fixture(scope="module")
def stock_push(tmp_path_factory) -> Path:
    from virtualskin.data import convert_log
    from virtualskin.data.sim import SimulationOptions, simulate
    from virtualskin.data.sim.scenarios import Episode, Scenario
    from virtualskin.models.robot import RobotModel

    robot = RobotModel.load("g1-stock")
    folder = tmp_path_factory.mktemp("stock")
    log = folder / "push.mcap"
    scenario = Scenario("push", episodes=(Episode("torso_link", magnitude=20.0, start=0.8,
                                                  ramp=0.3, hold=1.0),), duration=2.8)
    simulate(robot, scenario, log, SimulationOptions(noise="ideal", friction_scale=0.0))
    dataset = folder / "ds"
    convert_log(log, robot, dataset, rate_hz=500.0)
    return dataset


def test_g1_stock_push_is_found_with_unknown_foot_wrenches(stock_push: Path) -> None:
    from virtualskin.pipeline.estimate import estimate

    (result,) = estimate(stock_push, ("dynamic",), log=None)
    events = result.events
    assert list(events.columns) == list(EVENTS_COLUMNS)
    assert list(events["link"]) == ["torso_link"]
    event = events.iloc[0]
    error = np.linalg.norm(event[["fx", "fy", "fz"]].to_numpy(dtype=float)
                           - _truth_mean(stock_push, event))
    assert error < 1.0
    assert event["stance"] == "left_foot+right_foot"
    assert np.isfinite(event["force_std_n"]) and event["force_std_n"] > 0.0
    assert not event["unobservable"] and event["candidates"] == ""


def test_momentum_is_refused_without_foot_sensors(stock_push: Path) -> None:
    from virtualskin.pipeline.estimate import estimate

    with pytest.raises(PipelineError, match="variant 'momentum' needs an F/T sensor"):
        estimate(stock_push, ("momentum",), log=None)


def test_a_mixed_suite_fits_only_the_unsensed_foot(tmp_path: Path) -> None:
    """The golden g1 push with the right foot's sensor removed: the left foot's wrench is
    measured, the right one's fitted; the elbow push is still found, within 2 N."""
    from virtualskin.data import convert_log
    from virtualskin.models.robot import RobotModel
    from virtualskin.pipeline.estimate import estimate

    head, first, rest = G1_TOML.partition("[[ft_sensors]]")
    second = rest.index("[[ft_sensors]]")
    text = head + first + rest[:second] + rest[rest.index("[[contacts]]"):]
    config = tmp_path / "onefoot.toml"
    config.write_text(text.replace('name = "g1"', 'name = "onefoot"', 1))
    robot = RobotModel.load(config)
    assert [s.contact for s in robot.config.ft_sensors] == ["left_foot"]
    dataset = tmp_path / "ds"
    convert_log(GOLDEN_LOG, robot, dataset)
    (result,) = estimate(dataset, ("dynamic",), log=None, robot=robot)
    events = result.events
    assert "left_elbow_link" in set(events["link"])
    main = events.iloc[int(np.argmax(events["samples"].to_numpy()))]
    assert main["link"] == "left_elbow_link"
    error = np.linalg.norm(main[["fx", "fy", "fz"]].to_numpy(dtype=float)
                           - _truth_mean(dataset, main))
    assert error < 2.0
    assert main["stance"] == "left_foot+right_foot"


def test_no_force_sensor_and_no_stance_cannot_be_estimated(tmp_path: Path) -> None:
    """A hanging g1-stock (pelvis welded in the air): neither F/T nor a stance foot, so one
    clear PipelineError and no output."""
    from virtualskin.data import convert_log
    from virtualskin.data.sim import SimulationOptions, simulate
    from virtualskin.data.sim.scenarios import load_scenario
    from virtualskin.models.robot import RobotModel
    from virtualskin.pipeline.estimate import estimate

    robot = RobotModel.load("g1-stock")
    log = tmp_path / "hang.mcap"
    simulate(robot, load_scenario("calibrate-hanging"), log,
             SimulationOptions(noise="ideal", duration=1.0))
    dataset = tmp_path / "ds"
    convert_log(log, robot, dataset, rate_hz=500.0)
    with pytest.raises(PipelineError, match="no foot is ever in stance"):
        estimate(dataset, ("dynamic",), log=None)
    assert not list(dataset.glob("estimates-*"))


def test_a_joint_calibration_corrects_the_torques_and_sets_the_band() -> None:
    """``with_joints``: the measured torques become ``scale τ − offset − C sign − b q̇``; the
    noise band takes |C| (an identified Coulomb of −0.001 N·m on a frictionless joint is no
    error) with the moving friction compensated."""
    import numpy as np

    from virtualskin.models.joints import JointCalibration
    from virtualskin.models.robot import RobotModel
    from virtualskin.pipeline import dynamics as dyn
    from virtualskin.pipeline.estimate import EstimateParams, with_joints

    robot = RobotModel.load("g1-stock")
    prior = JointCalibration.prior(robot)
    values = prior.values.copy()
    values[:, 0] = 0.1  # offset
    values[3, 1] = -0.001  # a Coulomb a hair below zero
    values[:, 3] = 0.95  # scale
    joints = JointCalibration(prior.robot, prior.joints, values, prior.std,
                              prior.identifiable, prior.sign_velocity, prior.meta)
    n, nj = 5, len(robot.joint_names)
    rng = np.random.default_rng(0)
    tau, dq = rng.normal(size=(n, nj)), rng.normal(size=(n, nj))
    signals = dyn.Signals(t=np.arange(n) * 0.002, q_joints=np.zeros((n, nj)), dq_joints=dq,
                          tau_joints=tau, ft=np.zeros((n, 0, 6)), imu_acc=np.zeros((n, 3)),
                          imu_gyro=np.zeros((n, 3)), imu_quat_wxyz=np.tile([1.0, 0, 0, 0], (n, 1)),
                          base=None)
    corrected, params = with_joints(signals, EstimateParams(), joints)
    expected = (0.95 * tau - 0.1 - values[:, 1] * np.tanh(dq / joints.sign_velocity)
                - values[:, 2] * dq)
    np.testing.assert_allclose(corrected.tau_joints, expected, rtol=0, atol=1e-12)
    assert params.wrench.noise.friction_compensated == tuple(
        bool(c) for c in prior.identifiable[:, 1] & prior.identifiable[:, 2])
    identified = prior.identifiable.copy()
    identified[:, 1:3] = True
    identified[0, 2] = False  # the first joint's viscous friction not identified
    partly = JointCalibration(prior.robot, prior.joints, values, prior.std, identified,
                              prior.sign_velocity, prior.meta)
    _, params = with_joints(signals, EstimateParams(), partly)
    assert params.wrench.noise.friction_compensated == (False,) + (True,) * (nj - 1)
    from virtualskin.pipeline.stages.noise import friction_band

    moving = np.full((1, nj), 1.0)  # every joint sliding at 1 rad/s
    band = friction_band(moving, np.ones(nj), np.full(nj, 0.5), params.wrench.noise)
    np.testing.assert_allclose(band[0], [1.5] + [0.0] * (nj - 1))  # C + b|q̇| where unknown
    assert params.wrench.noise.coulomb_nm[3] == 0.001
    np.testing.assert_allclose(params.wrench.noise.coulomb_nm, np.abs(values[:, 1]))
