"""vskin simulate --ideal-sensor: the named sensors exact (against MuJoCo), the others' noise unchanged."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

from virtualskin.cli import main
from virtualskin.data.sim import SimulationOptions, simulate
from virtualskin.data.sim.scenarios import Episode, Scenario
from virtualskin.data.sim.sensors import (
    IDEAL_SENSORS,
    REALISTIC,
    NoiseSpec,
    SensorModel,
    with_ideal_sensors,
)
from virtualskin.errors import SimulationError
from virtualskin.models.robot import RobotModel

CHOICES = ("joint_torque", "joint_velocity", "encoders", "ft", "imu_acc", "gyro",
           "imu_orientation", "odometry")
RATE = 500.0
DURATION = 1.2


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.load("g1")


# --------------------------------------------------------------------------- the registry
def test_registry_names_are_the_choices_and_cover_every_noise_field() -> None:
    assert tuple(IDEAL_SENSORS) == CHOICES
    names = {f.name for f in fields(NoiseSpec)} - {"name"}
    covered = [key for keys in IDEAL_SENSORS.values() for key in keys]
    assert len(covered) == len(set(covered)), "a field belongs to one sensor"
    assert set(covered) == names, "every noise number belongs to a sensor"
    exact = with_ideal_sensors(REALISTIC, CHOICES)
    assert exact.name == REALISTIC.name
    for name in names:
        value = getattr(exact, name)
        assert (all(v == 0 for v in value) if isinstance(value, tuple) else value == 0), name


@pytest.mark.parametrize("sensor", CHOICES)
def test_one_ideal_sensor_zeroes_its_fields_only(sensor: str) -> None:
    spec = with_ideal_sensors(REALISTIC, [sensor])
    for f in fields(NoiseSpec):
        value = getattr(spec, f.name)
        if f.name in IDEAL_SENSORS[sensor]:
            assert not np.any(value), f.name
        else:
            assert value == getattr(REALISTIC, f.name), f.name


def test_unknown_sensor_is_refused_with_the_choices() -> None:
    with pytest.raises(SimulationError, match="unknown ideal sensor 'sonar'; sensors: "
                       + ", ".join(CHOICES)):
        with_ideal_sensors(REALISTIC, ["ft", "sonar"])


def test_cli_unknown_sensor_one_error_line(tmp_path: Path) -> None:
    out = tmp_path / "x.mcap"
    result = CliRunner().invoke(main, ["simulate", "stand", "-o", str(out), "--duration",
                                       "0.1", "--ideal-sensor", "sonar"])
    assert result.exit_code == 1
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "'sonar'" in errors[0]
    assert all(f"'{c}'" in errors[0] for c in CHOICES)
    assert not out.exists()


def _streams(model: SensorModel, k: int) -> dict[str, Any]:
    """Every reading of one sample from fixed inputs varying with ``k``."""
    x = np.linspace(-1.0, 1.0, 29) + 0.01 * k
    pos, vel, eff = model.joints(x, 0.5 * x, 3.0 * x)
    ft = model.ft(np.full((2, 6), 1.0 + k))
    acc, gyr, R_imu = model.imu(np.array([0.1, 0.0, 9.8]), np.array([0.0, 0.1, 0.2]),
                                np.eye(3))
    p, R, lin, ang = model.odometry(np.array([0.0, 0.0, 0.7 + 0.001 * k]), np.eye(3),
                                    np.zeros(3), np.zeros(3))
    return {"encoders": pos, "joint_velocity": vel, "joint_torque": eff, "ft": ft,
            "imu_acc": acc, "gyro": gyr, "imu_orientation": R_imu,
            "odometry": np.concatenate([p, R.ravel(), lin, ang])}


def _truth(k: int) -> dict[str, Any]:
    return _streams(SensorModel(with_ideal_sensors(REALISTIC, CHOICES), 29, 2, 1000.0, 0), k)


@pytest.mark.parametrize("sensor", CHOICES)
def test_ideal_sensor_is_exact_and_the_others_draw_the_same_noise(sensor: str) -> None:
    """Same seed: the named stream equals its input, every other stream is bit for bit the
    one without the flag (and differs from its input)."""
    noisy = SensorModel(REALISTIC, 29, 2, 1000.0, seed=4)
    ideal = SensorModel(with_ideal_sensors(REALISTIC, [sensor]), 29, 2, 1000.0, seed=4)
    for k in range(50):
        a, b, exact = _streams(noisy, k), _streams(ideal, k), _truth(k)
        for name in CHOICES:
            if name == sensor:
                np.testing.assert_array_equal(b[name], exact[name], err_msg=name)
            else:
                np.testing.assert_array_equal(b[name], a[name], err_msg=name)
                assert np.any(b[name] != exact[name]), name


# --------------------------------------------------------------------------- against MuJoCo
@pytest.fixture(scope="module")
def runs(robot: RobotModel, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Short pushes (same seed) without the flag and with each of three ideal sensors,
    with MuJoCo's exact values of every logged sample recorded by the probe."""
    import mujoco

    from virtualskin.data.sim.world import foot_wrench_sensors

    folder = tmp_path_factory.mktemp("ideal")
    scenario = Scenario("push", episodes=(Episode("torso_link", magnitude=20.0, start=0.2,
                                                  ramp=0.3, hold=0.4),), duration=DURATION)
    sites = foot_wrench_sensors(robot)
    signs = np.array([ft.sign for ft in robot.config.ft_sensors])
    out: dict[str, Any] = {}
    for label, ideal in (("none", ()), ("joint_torque", ("joint_torque",)),
                         ("ft", ("ft",)), ("encoders", ("encoders",))):
        truth: dict[str, list[np.ndarray]] = {"tau": [], "q": [], "ft": []}

        def probe(sample: int, model: Any, data: Any, qpos: np.ndarray, qvel: np.ndarray,
                  truth: dict[str, list[np.ndarray]] = truth) -> None:
            dofs = [model.joint(n).dofadr[0] for n in robot.joint_names]
            qadr = [model.joint(n).qposadr[0] for n in robot.joint_names]
            truth["tau"].append(np.array(data.qfrc_actuator[dofs]))
            truth["q"].append(np.array(qpos[qadr]))
            wrench = []
            for site, sign in zip(sites, signs, strict=True):
                f = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, f"{site}_force")
                t = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, f"{site}_torque")
                fa, ta = model.sensor_adr[f], model.sensor_adr[t]
                wrench.append(-sign * np.concatenate([data.sensordata[fa:fa + 3],
                                                      data.sensordata[ta:ta + 3]]))
            truth["ft"].append(np.array(wrench))

        path = folder / f"{label}.mcap"
        simulate(robot, scenario, path, SimulationOptions(
            noise="realistic", ideal_sensors=ideal, rate=RATE, seed=7, mismatch=0.05,
            mismatch_seed=7), probe=probe)
        out[label] = (_read(path), {k: np.array(v) for k, v in truth.items()})
    return out


def _read(path: Path) -> dict[str, np.ndarray]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    rows: dict[str, list[list[float]]] = {}
    with path.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _, channel, _, m in reader.iter_decoded_messages():
            topic = channel.topic
            if topic == "/joint_states":
                for key in ("position", "velocity", "effort"):
                    rows.setdefault(key, []).append(list(m.__getattribute__(key)))
            elif topic.startswith("/ft/"):
                w = m.wrench
                rows.setdefault(topic, []).append([w.force.x, w.force.y, w.force.z,
                                                   w.torque.x, w.torque.y, w.torque.z])
            elif topic == "/imu":
                o, a, g = m.orientation, m.linear_acceleration, m.angular_velocity
                rows.setdefault(topic, []).append([o.x, o.y, o.z, o.w, a.x, a.y, a.z,
                                                   g.x, g.y, g.z])
            elif topic == "/odom":
                p, o = m.pose.pose.position, m.pose.pose.orientation
                lin, ang = m.twist.twist.linear, m.twist.twist.angular
                rows.setdefault(topic, []).append([p.x, p.y, p.z, o.x, o.y, o.z, o.w, lin.x,
                                                   lin.y, lin.z, ang.x, ang.y, ang.z])
    return {k: np.array(v) for k, v in rows.items()}


def _ft(log: dict[str, np.ndarray]) -> np.ndarray:
    """F/T readings ``(n, 2, 6)`` in the config's order (left, right)."""
    return np.stack([log["/ft/left_foot"], log["/ft/right_foot"]], axis=1)


SENSOR_STREAMS = {"joint_torque": ("effort",), "encoders": ("position",),
                  "ft": ("/ft/left_foot", "/ft/right_foot")}


def test_ideal_joint_torque_is_mujocos_actuator_torque_ft_still_noisy(runs: dict) -> None:
    log, truth = runs["joint_torque"]
    assert len(log["effort"]) == round(DURATION * RATE)
    np.testing.assert_allclose(log["effort"], truth["tau"], rtol=1e-12, atol=1e-9)
    noisy, _ = runs["none"]
    error = noisy["effort"] - truth["tau"]
    assert 0.15 < float(np.std(error - error.mean(axis=0))) < 0.25  # 0.2 N·m white noise
    ft_error = _ft(log) - truth["ft"]
    assert 0.2 < float(np.std(ft_error[:, :, 2] - ft_error[:, :, 2].mean(axis=0))) < 0.3


def test_ideal_ft_is_mujocos_wrench_torques_still_noisy(runs: dict) -> None:
    log, truth = runs["ft"]
    np.testing.assert_allclose(_ft(log), truth["ft"], rtol=1e-12, atol=1e-9)
    noisy, _ = runs["none"]
    assert float(np.max(np.abs(_ft(noisy) - truth["ft"]))) > 0.5  # bias + 0.25 N noise
    error = log["effort"] - truth["tau"]
    assert 0.15 < float(np.std(error - error.mean(axis=0))) < 0.25


def test_ideal_encoders_are_mujocos_positions_velocities_still_noisy(runs: dict) -> None:
    log, truth = runs["encoders"]
    np.testing.assert_allclose(log["position"], truth["q"], rtol=0, atol=1e-15)
    noisy, _ = runs["none"]
    step = 2 * np.pi / 2**14
    np.testing.assert_allclose(noisy["position"] / step, np.round(noisy["position"] / step),
                               atol=1e-6)  # without the flag: quantized
    assert 0.5 * step < float(np.std(noisy["position"] - truth["q"])) < 2 * step
    assert float(np.max(np.abs(log["velocity"] - noisy["velocity"]))) == 0.0


@pytest.mark.parametrize("sensor", ["joint_torque", "ft", "encoders"])
def test_the_other_sensors_are_bit_for_bit_the_run_without_the_flag(runs: dict, sensor: str
                                                                     ) -> None:
    """Same seed: the physics and every other sensor's noise are the same draws."""
    log, truth = runs[sensor]
    noisy, noisy_truth = runs["none"]
    for key in noisy_truth:
        np.testing.assert_array_equal(truth[key], noisy_truth[key], err_msg=key)
    for key in noisy:
        if key in SENSOR_STREAMS[sensor]:
            assert np.any(log[key] != noisy[key]), key
        else:
            np.testing.assert_array_equal(log[key], noisy[key], err_msg=key)


def test_ideal_joint_torque_makes_the_drives_torque_constant_exact() -> None:
    """A drive reporting ``tau_est`` (g1-stock): its torque-constant error is part of the
    torque reading, so it is zero with the flag; the other sensors keep the config's."""
    assert REALISTIC.torque_constant == 1.0
    assert with_ideal_sensors(REALISTIC, ["joint_torque"]).torque_constant == 0.0
    assert with_ideal_sensors(REALISTIC, ["ft"]).torque_constant == 1.0
