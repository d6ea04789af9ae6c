"""Payloads on a robot without foot F/T (g1-stock): the stance feet's wrenches as per-sample unknowns.

Known answers on synthetic residuals: the external force read back through the legs whatever
the (large, changing) foot wrenches, a payload's segment and mass found through them with the
drives' friction in the joint torques, and the payload identified with the feet projected.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from tests.pipeline.identify import synthetic_payload as sp
from virtualskin.models.joints import DEFAULT_SIGN_VELOCITY, sign_smooth
from virtualskin.models.robot import RobotModel
from virtualskin.pipeline.identify import detect as det
from virtualskin.pipeline.identify import series as series_module
from virtualskin.pipeline.identify.identification import IdentifyParams, identify_payload

BENT = {"hip_pitch": -0.3, "knee": 0.6, "ankle_pitch": -0.3}
"""[rad] Added to the legs' joints of the synthetic motion: a standing robot's bent knees (the
straight-legged neutral pose is a singularity of the legs)."""


@pytest.fixture(scope="module")
def stock():
    return RobotModel.load("g1-stock")


def _stock_series(robot, *, seed, duration, rate_hz=50.0, amplitude=0.3, offset_std=1.0):
    series = sp.excitation_series(robot, seed=seed, duration=duration, rate_hz=rate_hz,
                                  amplitude=amplitude, offset_std=offset_std)
    q = series.q.copy()
    for j, joint in enumerate(robot.joint_names):
        for key, angle in BENT.items():
            if key in joint:
                q[:, 7 + j] += angle
    state = SimpleNamespace(q=q, v=series.v, stance=np.ones((len(series.t), 2), dtype=bool))
    columns = series_module.foot_columns(robot, state)
    return series._replace(q=q, sample_nuisance=columns)


def _with_foot_wrenches(series, seed, scale=150.0):
    """δE plus smooth random wrenches of both feet (N, 12) through their columns."""
    rng = np.random.default_rng(seed)
    k = series.sample_nuisance.shape[2]
    freq = rng.uniform(0.1, 1.0, size=k)
    phase = rng.uniform(0, 2 * np.pi, size=k)
    wrench = scale * (rng.uniform(-1, 1, size=k) + 0.5 * np.sin(2 * np.pi * freq * series.t[:, None] + phase))
    added = np.einsum("nvk,nk->nv", series.sample_nuisance, wrench)
    return series._replace(residual=series.residual + added)


def test_foot_columns_are_the_stance_feet_only(stock, g1):
    series = _stock_series(stock, seed=0, duration=2.0)
    assert series.sample_nuisance.shape == (len(series.t), stock.nv, 12)
    state = SimpleNamespace(q=series.q, v=series.v, stance=np.array([[True, False]] * len(series.t)))
    one = series_module.foot_columns(stock, state)
    np.testing.assert_array_equal(one[:, :, 6:], 0.0)
    np.testing.assert_allclose(one[:, :, :6], series.sample_nuisance[:, :, :6])
    assert series_module.foot_columns(g1, state) is None  # every foot of the G1 has its F/T


def test_world_load_reads_the_force_through_the_legs(stock):
    """A push on the torso or an arm reads back whole from the base and leg rows whatever the
    feet carry; the base rows alone are off by the feet's wrenches."""
    base = _stock_series(stock, seed=1, duration=4.0)
    quiet = _with_foot_wrenches(base._replace(residual=np.zeros_like(base.residual)), seed=2)
    force = np.array([12.0, -7.0, 25.0])
    on = (base.t > 1.1) & (base.t < 2.9)
    for link in ("torso_link", "left_elbow_link"):
        pushed = sp.inject_force(stock, quiet, link, force, 1.0, 3.0, ramp_s=0.1)
        load = det.world_load(stock, pushed)
        np.testing.assert_allclose(load[on], np.broadcast_to(force, (on.sum(), 3)), atol=1e-6)
        np.testing.assert_allclose(load[base.t < 0.9], 0.0, atol=1e-6)
        plain = det.world_load(stock, pushed._replace(sample_nuisance=None))
        assert np.min(np.abs(plain[on] - force).max(axis=1)) > 10.0


def test_friction_columns_follow_the_torque_source(stock, g1):
    v = np.random.default_rng(0).normal(scale=0.1, size=(50, stock.nv))
    columns, names = series_module.friction_columns(stock, v)
    assert len(names) == columns.shape[2] == 2 * len(stock.joint_names)
    k = names.index("friction.left_knee_joint.coulomb")
    j = 6 + stock.joint_names.index("left_knee_joint")
    np.testing.assert_allclose(columns[:, j, k], -sign_smooth(v[:, j], DEFAULT_SIGN_VELOCITY))
    assert np.count_nonzero(columns[:, :, k]) == np.count_nonzero(columns[:, j, k])
    assert series_module.friction_columns(g1, v[:, :g1.nv])[1] == ()  # torque sensors


def _friction(robot, series, seed):
    """δE's drive friction (the reported motor torque carries it): −(C sign + b dq) per joint,
    with the friction columns' names and the true coefficients."""
    columns, names = series_module.friction_columns(robot, series.v)
    rng = np.random.default_rng(seed)
    truth = np.array([rng.uniform(1.0, 2.5) if n.endswith("coulomb") else rng.uniform(0.1, 0.3)
                      for n in names])
    return columns @ truth, columns, names


def test_a_payload_is_found_through_the_legs_despite_friction(stock):
    """The 3 kg backpack on for 10–22 s of a 32 s log: its segment and weight from the legs'
    torques, the friction (1–2.5 N·m Coulomb on every joint, about 60 N of load) fitted away."""
    series = _with_foot_wrenches(_stock_series(stock, seed=3, duration=32.0), seed=4)
    friction, columns, names = _friction(stock, series, seed=5)
    loaded = sp.inject_payload(stock, series, sp.BACKPACK, 10.0, 22.0)
    loaded = loaded._replace(residual=loaded.residual + friction, nuisance=columns, nuisance_names=names)
    detection = det.detect_segments(stock, loaded)
    assert len(detection.segments) == 1
    seg = detection.segments[0]
    assert abs(seg.start - 10.0) < 0.2 and abs(seg.end - 22.0) < 0.2
    assert seg.mass_kg == pytest.approx(3.0, rel=0.05)
    # Without the friction columns the same log's load swings by the friction: it must matter.
    raw = det.world_load(stock, loaded)
    fitted = det.bias_load(raw, det.bias_loads(stock, loaded)[1], detection.free)
    assert np.std(fitted[:, 2]) > 5.0


def test_a_payload_attached_while_the_legs_stand_still_is_bracketed(stock):
    """The legs still 8–11 s (their torques there held by stiction: +40 N of load) and the
    payload attached at 9.5 s: the still samples are neither free nor steady, the attach is
    reported at the still stretch's edge, the weight read on the moving samples."""
    series = _with_foot_wrenches(_stock_series(stock, seed=8, duration=24.0, rate_hz=25.0), seed=9)
    friction, columns, names = _friction(stock, series, seed=10)
    loaded = sp.inject_payload(stock, series, sp.BACKPACK, 9.5, 18.0)
    still = (series.t >= 8.0) & (series.t < 11.0)
    v = loaded.v.copy()
    v[still, 6:18] = 0.0
    stiction = sp.inject_force(stock, loaded._replace(residual=np.zeros_like(loaded.residual)), "pelvis",
                               (0.0, 0.0, 40.0), 8.0, 11.0, ramp_s=0.05).residual
    loaded = loaded._replace(v=v, residual=loaded.residual + friction + stiction, nuisance=columns,
                             nuisance_names=names)
    detection = det.detect_segments(stock, loaded)
    assert len(detection.segments) == 1
    seg = detection.segments[0]
    assert 7.8 <= seg.start <= 11.2 and abs(seg.end - 18.0) < 0.2
    assert seg.mass_kg == pytest.approx(3.0, rel=0.05)
    inner = (series.t >= 8.25) & (series.t < 10.75)  # the speed's low-pass blurs the edges
    assert not np.any(detection.free[inner])
    assert seg.i0 >= np.searchsorted(series.t, 10.75)


def test_a_payload_is_identified_with_the_feet_projected(stock):
    """The backpack identified on a log whose feet carry large changing wrenches (the feet as
    per-sample unknowns), white noise on every row: mass and CoM. Without the low-pass: the
    feet's term ``J_cᵀ f`` with ``f`` free per sample does not commute with a filter; without
    per-row offsets: a constant on the base rows is no constant once the feet are projected
    (docs/identify.md, "Stock robots (no foot F/T)")."""
    series = _with_foot_wrenches(_stock_series(stock, seed=6, duration=12.0, offset_std=0.0), seed=7)
    loaded = sp.inject_payload(stock, series, sp.BACKPACK, 4.0, 9.0)
    presence = sp.presence(loaded.t, 4.0, 9.0)
    params = IdentifyParams(link="torso_link", bootstrap=0, method="ols", lowpass_hz=None)
    result = identify_payload(stock, loaded.t, loaded.q, loaded.v, loaded.a, loaded.residual, params,
                              presence=presence, sample_nuisance=loaded.sample_nuisance)
    assert result.payload.mass == pytest.approx(3.0, rel=0.02)
    assert abs(result.payload.mass - 3.0) < 3 * result.std["mass"][0]
    assert np.linalg.norm(np.asarray(result.payload.com) - np.asarray(sp.BACKPACK.com)) < 0.01


# --------------------------------------------------------------------------- simulated (slow)
@pytest.mark.slow
def test_simulated_stock_pickup(stock, tmp_path):
    """g1-stock pickup (realistic sensors, drive friction, 5 % mass mismatch, seeds 3/2): the
    segment brackets the attach and detach (the robot stands still around both), its weight
    and the fitted payload's mass within 10 %, the CoM within 1 cm (docs/identify.md, "Stock
    robots (no foot F/T)": 2.95 kg, 2.88 kg, 4.2 mm measured)."""
    from virtualskin.data.convert import convert_log
    from virtualskin.data.dataset import load_dataset, truth_payload_times
    from virtualskin.data.sim.run import SimulationOptions, simulate
    from virtualskin.data.sim.scenarios import builtin_scenario
    from virtualskin.pipeline.identify.run import truth_payload
    from virtualskin.pipeline.identify.segments import segment_window

    log = tmp_path / "pickup.mcap"
    simulate(stock, builtin_scenario("pickup"), log,
             SimulationOptions(noise="realistic", seed=3, mismatch=0.05, mismatch_seed=2))
    convert_log(log, stock, tmp_path / "pickup")
    dataset = load_dataset(tmp_path / "pickup", log=None)
    series = series_module.residual_series(stock, dataset.signals)
    truth = truth_payload(dataset.meta)
    attach, detach = truth_payload_times(dataset.meta)
    detection = det.detect_segments(stock, series)
    assert len(detection.segments) == 1
    seg = detection.segments[0]
    assert seg.start - 2.0 <= attach <= seg.start + 2.0 and seg.end - 2.0 <= detach <= seg.end + 2.0
    assert seg.mass_kg == pytest.approx(truth.mass, rel=0.10)
    window, presence, mask = segment_window(detection, 0, series.t)
    inside = np.zeros(len(series.t), dtype=bool)
    inside[window] = True
    part = series.select(inside)
    result = identify_payload(stock, part.t, part.q, part.v, part.a, part.residual,
                              IdentifyParams(link=truth.link, bootstrap=0), nuisance=part.nuisance,
                              nuisance_names=part.nuisance_names, kernel=part.kernel,
                              accel_response=part.accel_response, presence=presence, sample_mask=mask,
                              sample_nuisance=part.sample_nuisance)
    assert result.payload.mass == pytest.approx(truth.mass, rel=0.10)
    assert np.linalg.norm(np.asarray(result.payload.com) - np.asarray(truth.com)) < 0.01
