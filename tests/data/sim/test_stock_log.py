"""Simulated g1-stock logs: what the stock G1 publishes (LowState at 500 Hz, received late), with truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from tests.data.sim.stock_logs import LowStates, Probe, read_lowstates
from virtualskin.cli import main
from virtualskin.data.convert import convert_log
from virtualskin.data.sim import SimulationOptions, load_scenario, simulate
from virtualskin.data.sim.lowstate import MOTOR_SLOTS, TRANSPORTS, Transport, rpy_zyx
from virtualskin.data.sim.run import TRUTH_TOPICS
from virtualskin.models.conventions import quat_wxyz_to_matrix
from virtualskin.models.robot import RobotModel

PERIOD_NS = 2_000_000
"""500 Hz: the config's ``[lowstate] rate_hz``."""


@pytest.fixture(scope="module")
def stock() -> RobotModel:
    return RobotModel.load("g1-stock")


@pytest.fixture(scope="module")
def ideal_push(stock: RobotModel, tmp_path_factory: pytest.TempPathFactory
               ) -> tuple[Path, dict[str, np.ndarray], LowStates]:
    path = tmp_path_factory.mktemp("stock") / "push.mcap"
    probe = Probe(stock)
    push = load_scenario("push")
    push = push.__class__(push.name, episodes=(push.episodes[0].__class__(
        "torso_link", start=0.1, ramp=0.2, hold=0.3),))
    simulate(stock, push, path, SimulationOptions(noise="ideal", duration=1.0), probe=probe)
    return path, probe.arrays(), read_lowstates(path)


def _model_order(stock: RobotModel, logged: np.ndarray) -> np.ndarray:
    assert stock.config.lowstate is not None
    slot = {name: k for k, name in enumerate(stock.config.lowstate.motors)}
    return logged[:, [slot[name] for name in stock.joint_names]]


def test_stock_log_has_lowstate_and_truth_only(
        ideal_push: tuple[Path, dict[str, np.ndarray], LowStates]) -> None:
    _, probe, log = ideal_push
    expected = {"/lowstate", *(TRUTH_TOPICS[k] for k in ("odom", "wrench", "point", "link",
                                                           "contacts"))}
    # no /joint_states, /imu, /odom, /ft/*; /truth/joints once
    assert set(log.topics) == expected | {TRUTH_TOPICS["joints"]}
    n = len(probe["samples"])
    assert n == 500 and all(log.topics[t] == n for t in expected)
    assert log.topics[TRUTH_TOPICS["joints"]] == 1
    assert np.all(log.mode_pr == 0) and np.all(log.mode_machine == 5)
    assert np.all(log.mode[:, :29] == 1) and not np.any(log.mode[:, 29:])
    assert log.q.shape[1] == MOTOR_SLOTS
    for column in (log.q, log.dq, log.tau_est):
        assert not np.any(column[:, 29:])
    assert not np.any(log.ddq)
    # ideal transport: received when published, every 2 ms; tick counts milliseconds
    np.testing.assert_array_equal(np.diff(log.log_ns), PERIOD_NS)
    np.testing.assert_array_equal(np.diff(log.tick), 2)
    assert 60_000 <= log.tick[0] <= 3_600_000


def test_ideal_stock_log_is_the_simulated_state(
        stock: RobotModel, ideal_push: tuple[Path, dict[str, np.ndarray], LowStates]) -> None:
    _, probe, log = ideal_push
    np.testing.assert_allclose(_model_order(stock, log.q), probe["qpos"], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(_model_order(stock, log.dq), probe["qvel"], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(_model_order(stock, log.tau_est), probe["actuator"], atol=1e-4)
    np.testing.assert_allclose(log.accelerometer, probe["accel"], rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(log.gyroscope, probe["gyro"], rtol=1e-6, atol=1e-6)
    sign = np.sign(probe["quat"][:, :1])  # LowState's w ≥ 0
    np.testing.assert_allclose(log.quaternion, sign * probe["quat"], atol=1e-6)
    # rpy is ZYX: R = Rz(yaw) Ry(pitch) Rx(roll), from the same quaternion
    for k in (0, len(log.rpy) // 2, -1):
        roll, pitch, yaw = log.rpy[k]
        c, s = np.cos, np.sin
        Rz = np.array([[c(yaw), -s(yaw), 0], [s(yaw), c(yaw), 0], [0, 0, 1]])
        Ry = np.array([[c(pitch), 0, s(pitch)], [0, 1, 0], [-s(pitch), 0, c(pitch)]])
        Rx = np.array([[1, 0, 0], [0, c(roll), -s(roll)], [0, s(roll), c(roll)]])
        np.testing.assert_allclose(Rz @ Ry @ Rx, quat_wxyz_to_matrix(log.quaternion[k]),
                                   atol=1e-5)


def test_rpy_zyx_round_trip() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        roll, pitch, yaw = rng.uniform(-1.4, 1.4, 3)
        c, s = np.cos, np.sin
        R = (np.array([[c(yaw), -s(yaw), 0], [s(yaw), c(yaw), 0], [0, 0, 1]])
             @ np.array([[c(pitch), 0, s(pitch)], [0, 1, 0], [-s(pitch), 0, c(pitch)]])
             @ np.array([[1, 0, 0], [0, c(roll), -s(roll)], [0, s(roll), c(roll)]]))
        np.testing.assert_allclose(rpy_zyx(R), (roll, pitch, yaw), atol=1e-12)


def test_receive_times_have_jitter_drops_and_bursts() -> None:
    spec = TRANSPORTS["realistic"]
    transport = Transport(spec, seed=1)
    n = 500 * 600  # ten minutes at 500 Hz
    published = np.arange(n, dtype=np.int64) * PERIOD_NS
    received = [transport.receive(int(t)) for t in published]
    kept = np.array([r is not None for r in received])
    arrival = np.array([r for r in received if r is not None], dtype=np.int64)
    delay = (arrival - published[kept]) * 1e-9
    assert np.all(np.diff(arrival) > 0)  # FIFO: never reordered
    assert abs(transport.dropped / n - spec.drop_probability) < 0.3 * spec.drop_probability
    assert abs(transport.stalls / 600 - spec.stall_rate) < 0.4 * spec.stall_rate
    quiet = delay < spec.latency + 20 * spec.jitter
    assert np.min(delay) >= spec.latency
    assert abs(np.mean(delay[quiet]) - spec.latency - spec.jitter) < 0.1 * spec.jitter
    # a stall delivers the messages published meanwhile as a burst, burst_spacing apart
    gaps = np.diff(arrival) * 1e-9
    burst = np.isclose(gaps, spec.burst_spacing, atol=1e-7)
    assert burst.sum() > 0.5 * transport.stalls * spec.stall_min * 500
    assert np.max(delay) <= spec.stall_max + 0.01


def test_realistic_stock_log_is_received_late(stock: RobotModel, tmp_path: Path) -> None:
    path = tmp_path / "real.mcap"
    result = simulate(stock, load_scenario("stand"), path,
                      SimulationOptions(noise="realistic", duration=3.0, seed=2))
    log = read_lowstates(path)
    assert result.samples == 1500 and not result.fell
    assert np.all(np.diff(log.log_ns) > 0)
    publish_ns = (log.tick - log.tick[0]) * 1_000_000 + (log.log_ns[0] // PERIOD_NS) * PERIOD_NS
    delay = (log.log_ns - publish_ns) * 1e-9
    spec = TRANSPORTS["realistic"]
    assert np.min(delay) >= spec.latency - 1e-6
    assert np.median(delay) < spec.latency + 2 * spec.jitter
    assert len(log.tick) < result.samples or np.max(delay) > spec.stall_min  # lost or stalled
    assert set(np.diff(log.tick)) <= {2, 4, 6}  # drops leave a tick gap


@pytest.mark.parametrize("fmt,storage", [("rosbag2", "sqlite3"), ("bag", "mcap")])
def test_formats_give_the_same_dataset(stock: RobotModel, tmp_path: Path, fmt: str,
                                       storage: str) -> None:
    datasets = {}
    for name, f, st in (("mcap", "mcap", "mcap"), (fmt, fmt, storage)):
        log = tmp_path / {"mcap": "s.mcap", "bag": "s.bag", "rosbag2": "s"}[name]
        simulate(stock, load_scenario("push"), log,
                 SimulationOptions(noise="realistic", duration=0.6, seed=5, format=f,
                                   storage=st))
        convert_log(log, stock, tmp_path / f"ds-{name}")
        datasets[name] = pd.read_parquet(tmp_path / f"ds-{name}" / "signals.parquet")
    a, b = datasets["mcap"], datasets[fmt]
    assert list(a.columns) == list(b.columns) and len(a) == len(b) > 250
    numeric = [c for c in a.columns if pd.api.types.is_numeric_dtype(a[c])]  # not the links
    np.testing.assert_allclose(a[numeric].to_numpy(float), b[numeric].to_numpy(float),
                               rtol=1e-6, atol=1e-6)
    for column in set(a.columns) - set(numeric):
        assert list(a[column]) == list(b[column]), column


def test_converted_push_holds_joints_torques_imu_and_truth(
        stock: RobotModel, ideal_push: tuple[Path, dict[str, np.ndarray], LowStates],
        tmp_path: Path) -> None:
    path, probe, _ = ideal_push
    result = CliRunner().invoke(main, ["convert", str(path), "--robot", "g1-stock", "-o",
                                       str(tmp_path / "s")])
    assert result.exit_code == 0, result.output
    signals = pd.read_parquet(tmp_path / "s" / "signals.parquet")
    assert len(signals) == len(probe["samples"])
    for prefix, key, atol in (("q", "qpos", 1e-6), ("dq", "qvel", 1e-5),
                              ("tau", "actuator", 1e-4)):
        columns = [f"{prefix}.{n}" for n in stock.joint_names]
        np.testing.assert_allclose(signals[columns].to_numpy(), probe[key], atol=atol,
                                   rtol=1e-6)
    np.testing.assert_allclose(signals[["imu.ax", "imu.ay", "imu.az"]].to_numpy(),
                               probe["accel"], atol=1e-5, rtol=1e-6)
    np.testing.assert_allclose(signals[["imu.wx", "imu.wy", "imu.wz"]].to_numpy(),
                               probe["gyro"], atol=1e-6, rtol=1e-6)
    force = signals[["truth.fx", "truth.fy", "truth.fz"]].to_numpy()
    assert np.max(np.linalg.norm(force, axis=1)) > 24.0  # the 25 N push
    assert set(signals["truth.link"]) == {"", "torso_link"}
    assert not any(c.startswith(("ft.", "base.")) for c in signals.columns)


def test_cli_simulates_the_stock_robot_at_its_rate(tmp_path: Path) -> None:
    out = tmp_path / "s.mcap"
    result = CliRunner().invoke(main, ["simulate", "stand", "--robot", "g1-stock",
                                       "--duration", "0.2", "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert "100 samples" in result.output
    log = read_lowstates(out)
    assert 95 <= len(log.tick) <= 100
