"""The motor model of g1-stock against MuJoCo: tau_est, joint friction, creep of the soft dry friction."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.data.sim.stock_logs import LowStates, Probe, moving_scenario, read_lowstates
from virtualskin.data.sim import SimulationOptions, simulate
from virtualskin.data.sim.motors import MotorModel, creep_velocity
from virtualskin.models.mujoco_model import FRICTION_SOLIMP
from virtualskin.models.robot import RobotModel

DURATION = 1.6
"""[s] of the moving runs (the motion is faded in from 0.2 s to 0.7 s)."""
MOVING = 0.05
"""[rad/s] A joint faster than this slides: its dry friction is saturated."""


@pytest.fixture(scope="module")
def stock() -> RobotModel:
    return RobotModel.load("g1-stock")


def _run(robot: RobotModel, path: Path, friction: bool) -> tuple[dict[str, np.ndarray],
                                                                  LowStates]:
    probe = Probe(robot)
    simulate(robot, moving_scenario(), path,
             SimulationOptions(noise="ideal", duration=DURATION, friction=friction),
             probe=probe)
    return probe.arrays(), read_lowstates(path)


@pytest.fixture(scope="module")
def frictionless(stock: RobotModel, tmp_path_factory: pytest.TempPathFactory
                 ) -> tuple[dict[str, np.ndarray], LowStates]:
    return _run(stock, tmp_path_factory.mktemp("motors") / "frictionless.mcap", False)


@pytest.fixture(scope="module")
def with_friction(stock: RobotModel, tmp_path_factory: pytest.TempPathFactory
                  ) -> tuple[dict[str, np.ndarray], LowStates]:
    return _run(stock, tmp_path_factory.mktemp("motors") / "friction.mcap", True)


def _model_order(stock: RobotModel, logged: np.ndarray) -> np.ndarray:
    """LowState slot columns ``(n, 35)`` → model joint order ``(n, n_joints)``."""
    assert stock.config.lowstate is not None
    slot = {name: k for k, name in enumerate(stock.config.lowstate.motors)}
    return logged[:, [slot[name] for name in stock.joint_names]]


def test_tau_est_is_qfrc_actuator_without_friction_and_error(
        stock: RobotModel, frictionless: tuple[dict[str, np.ndarray], LowStates]) -> None:
    probe, log = frictionless
    assert len(log.tick) == len(probe["samples"]) == round(DURATION * 500)
    tau_est = _model_order(stock, log.tau_est)
    assert np.max(np.abs(probe["actuator"])) > 10.0  # the legs carry the robot
    np.testing.assert_allclose(tau_est, probe["actuator"], rtol=0, atol=1e-4)
    # and without friction MuJoCo's joints pass the actuator torque on whole: the probe's
    # independent net torque (M q̈ + c − Jᵀ f) is the same (the check of the next test)
    np.testing.assert_allclose(probe["net"], probe["actuator"], rtol=0, atol=1e-6)
    assert not np.any(probe["friction"]) and not np.any(probe["damping"])


def test_tau_est_minus_net_torque_is_the_friction(
        stock: RobotModel, with_friction: tuple[dict[str, np.ndarray], LowStates]) -> None:
    probe, log = with_friction
    priors = stock.config.joint_torque
    coulomb = np.array([priors.coulomb_of(n) for n in stock.joint_names])
    viscous = np.array([priors.viscous_of(n) for n in stock.joint_names])
    tau_est = _model_order(stock, log.tau_est)
    difference = tau_est - probe["net"]  # what lies between the motor and the joint
    speed = np.abs(probe["qvel"])
    bound = coulomb + viscous * speed
    assert np.all(np.abs(difference) <= bound + 1e-4)
    moving = speed > MOVING
    assert moving.sum() > 2000, moving.sum()
    np.testing.assert_array_equal(np.sign(difference[moving]), np.sign(probe["qvel"][moving]))
    # sliding saturates the dry friction: the difference is the whole bound
    np.testing.assert_allclose(np.abs(difference[moving]), bound[moving], rtol=0.02, atol=0.02)
    # the friction rows of efc_force and MuJoCo's damper are that difference
    np.testing.assert_allclose(probe["friction"] + probe["damping"], -difference, atol=1e-4)
    # at standstill the truth is indeterminate within ±Coulomb: the friction rows are not 0
    resting = speed < 1e-3
    assert resting.sum() > 1000
    assert np.max(np.abs(probe["friction"][resting]) / coulomb[None].repeat(
        len(speed), 0)[resting]) > 0.1


def test_torque_constant_error_is_drawn_per_joint_as_configured() -> None:
    sigma = 0.05
    drawn = np.concatenate([MotorModel(29, sigma, 0.0, seed).constant_error
                            for seed in range(300)])
    assert abs(np.std(drawn) / sigma - 1.0) < 0.05  # 8700 draws: 1σ of the ratio ≈ 0.8 %
    assert np.max(np.abs(drawn)) <= 3 * sigma
    model = MotorModel(29, sigma, 0.0, seed=7)
    torque = np.linspace(-50.0, 50.0, 29)
    np.testing.assert_allclose(model.tau_est(torque), (1 + model.constant_error) * torque)
    np.testing.assert_array_equal(MotorModel(29, 0.0, 0.0, 7).tau_est(torque), torque)


def test_realistic_tau_est_carries_the_configured_error(stock: RobotModel,
                                                        tmp_path: Path) -> None:
    probe = Probe(stock)
    path = tmp_path / "real.mcap"
    simulate(stock, moving_scenario(), path,
             SimulationOptions(noise="realistic", duration=0.3, seed=4), probe=probe)
    log = read_lowstates(path)
    actuator = np.array(probe.actuator)
    received = (log.tick - log.tick[0]) // 2  # 2 ms per sample; seed 4 drops none first
    assert len(received) < len(actuator) or np.all(received == np.arange(len(actuator)))
    tau_est = _model_order(stock, log.tau_est)
    big = np.abs(actuator[received]) > 5.0
    ratio = tau_est[big] / actuator[received][big] - 1.0
    sigma = stock.config.joint_torque.torque_constant_error
    assert 0.2 * sigma < np.std(ratio) < 3 * sigma


def test_creep_of_the_soft_dry_friction(stock: RobotModel) -> None:
    default = creep_velocity(stock, 0.5, solref=(0.02, 1.0), solimp=(0.9, 0.95, 0.001, 0.5, 2))
    short = creep_velocity(stock, 0.5, solref=(0.002, 1.0), solimp=(0.9, 0.95, 0.001, 0.5, 2))
    tuned = creep_velocity(stock, 0.5)
    mean = {k: float(np.mean(np.abs(v))) for k, v in
            (("default", default), ("0.002 1", short), ("tuned", tuned))}
    worst = {k: float(np.max(np.abs(v))) for k, v in
             (("default", default), ("0.002 1", short), ("tuned", tuned))}
    print(f"creep at half the Coulomb level [rad/s]: mean {mean}, worst {worst} "
          f"(tuned: solreffriction 2 steps, solimpfriction {FRICTION_SOLIMP})")
    # the numbers for MuJoCo's default and for "0.002 1"
    assert 0.02 < mean["default"] < 0.08 and 0.002 < mean["0.002 1"] < 0.008
    # creep ∝ time constant × (1 − d)/d: 10× shorter, then 11× from d = 0.9 → 0.99
    assert 8 < mean["default"] / mean["0.002 1"] < 12
    assert 9 < mean["0.002 1"] / mean["tuned"] < 13
    assert worst["tuned"] < 2e-3
    assert np.all(np.sign(tuned) == 1.0)  # it creeps along the load



def test_torque_constant_errors_belong_to_the_robot_not_the_run(stock: RobotModel,
                                                                tmp_path: Path) -> None:
    """Two runs of one simulated robot (same --mismatch-seed, other --seed) share their drives'
    torque constants, as a calibration log and a push log of one robot must; another
    --mismatch-seed is another robot."""
    from virtualskin.data import convert_log
    from virtualskin.data.sim.scenarios import load_scenario

    def scales(seed: int, mismatch_seed: int) -> np.ndarray:
        path = tmp_path / f"r{seed}-{mismatch_seed}.mcap"
        simulate(stock, load_scenario("stand"), path,
                 SimulationOptions(duration=0.3, seed=seed, mismatch_seed=mismatch_seed))
        meta = convert_log(path, stock, tmp_path / f"d{seed}-{mismatch_seed}").meta
        joints = meta["truth_joints"]["joints"]
        return np.array([joints[name]["scale"] for name in stock.joint_names])

    one, same_robot, other_robot = scales(1, 7), scales(2, 7), scales(1, 8)
    np.testing.assert_array_equal(one, same_robot)
    assert np.max(np.abs(one - other_robot)) > 0.01  # σ 5 %: another robot's drives
    a = MotorModel(29, 0.05, 0.1, seed=1, error_seed=7)
    b = MotorModel(29, 0.05, 0.1, seed=2, error_seed=7)
    np.testing.assert_array_equal(a.constant_error, b.constant_error)
    assert not np.array_equal(a.tau_est(np.ones(29)), b.tau_est(np.ones(29)))  # noise per run
