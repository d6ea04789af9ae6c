"""Batched dynamics: the estimator model, RNEA over samples, frame terms, Ṁ = C + Cᵀ, signals."""

from __future__ import annotations

import threading
import time
from dataclasses import replace

import numpy as np
import pandas as pd
import pinocchio as pin
import pytest

from tests.pipeline import mujoco_truth as mt
from virtualskin.data import schema
from virtualskin.errors import PipelineError
from virtualskin.pipeline import dynamics as dyn


def _random_states(robot, n, seed):
    rng = np.random.default_rng(seed)
    q = np.array([mt.random_configuration(robot, rng) for _ in range(n)])
    v = rng.normal(size=(n, robot.nv))
    a = rng.normal(size=(n, robot.nv)) * 3
    return q, v, a


def test_estimator_model_removes_the_mass_below_each_sensor(robots):
    """G1: the whole ankle-roll body (the foot); iCub: the foot links fused into the ankle body.

    The truth is MuJoCo's body masses (fusestatic off keeps every URDF link a body).
    """
    for name in ("g1", "icub"):
        robot = robots[name]
        world = mt.world_of(robot)
        est = dyn.estimator_model(robot)
        for i, sensor in enumerate(robot.config.ft_sensors):
            links = sensor.below or robot.link_of_frame(sensor.frame).fused
            expected = sum(world.model.body_mass[world.model.body(link).id] for link in links)
            assert est.removed_mass[i] == pytest.approx(expected, rel=1e-9)
            assert est.removed_mass[i] > 0.1
        total = sum(est.model.inertias[j].mass for j in range(est.model.njoints))
        assert total == pytest.approx(robot.mass - est.removed_mass.sum(), rel=1e-9)
        # What is left of a body is still a physical inertia.
        for j in range(1, est.model.njoints):
            assert np.all(np.linalg.eigvalsh(est.model.inertias[j].matrix()) > -1e-9)


def test_rnea_batch_equals_per_sample_rnea(g1):
    est = dyn.estimator_model(g1)
    q, v, a = _random_states(g1, 40, 1)
    batch = dyn.rnea(est, q, v, a)
    data = est.model.createData()
    loop = np.array([pin.rnea(est.model, data, q[k], v[k], a[k]) for k in range(len(q))])
    np.testing.assert_allclose(batch, loop, rtol=1e-12, atol=1e-9)


def test_frame_terms_match_finite_differences(g1):
    """``J v`` and ``J v̇ + drift`` against the frame's twist differentiated along a motion."""
    est = dyn.estimator_model(g1)
    q, v, a = _random_states(g1, 5, 2)
    frames = (*dyn.stage_frames(g1, est), g1.imu_frame_id)
    terms = dyn.frame_terms(est, q, v, frames, with_mass=True)
    model, data = est.model, est.model.createData()
    eps = 1e-6
    for k in range(len(q)):
        def twist(s, k=k):
            qs = pin.integrate(model, q[k], v[k] * s + 0.5 * a[k] * s**2)
            pin.forwardKinematics(model, data, qs, v[k] + a[k] * s)
            return np.array([pin.getFrameVelocity(model, data, f, pin.LOCAL).vector
                             for f in frames])
        twist_dot = (twist(eps) - twist(-eps)) / (2 * eps)
        np.testing.assert_allclose(np.einsum("frv,v->fr", terms.jacobian[k], v[k]), twist(0.0),
                                   atol=1e-10)
        predicted = np.einsum("frv,v->fr", terms.jacobian[k], a[k]) + terms.drift[k]
        np.testing.assert_allclose(predicted, twist_dot, rtol=1e-5, atol=1e-5)
        M = terms.mass_matrix[k]
        np.testing.assert_allclose(M, M.T, atol=0)
        np.testing.assert_allclose(M, pin.crba(model, data, q[k]), atol=1e-12)


def test_state_terms_are_computed_once_and_keep_no_mass_matrix(g1):
    """A run's frame terms: one loop for every stage, the mass matrix handed out, not kept."""
    est = dyn.estimator_model(g1)
    q, v, _ = _random_states(g1, 3, 3)
    terms = dyn.StateTerms(est, q, v)
    first = terms.frames(with_mass=True)
    assert first.mass_matrix is not None
    again = terms.frames()
    assert again.mass_matrix is None
    assert again.jacobian is first.jacobian
    assert terms.world_jacobian() is first.J_world
    direct = dyn.frame_terms(est, q, v, dyn.stage_frames(g1, est))
    np.testing.assert_array_equal(direct.jacobian, first.jacobian)
    moved = dyn.StateTerms(est, q + 1e-3 * (np.arange(q.shape[1]) > 6), v).frames()
    assert not np.array_equal(moved.jacobian, first.jacobian)


def test_estimator_model_threads_are_a_parameter(g1):
    """RNEA on one thread and on two gives the same numbers; zero threads is refused."""
    q, v, a = _random_states(g1, 7, 4)
    one, two = dyn.estimator_model(g1, threads=1), dyn.estimator_model(g1, threads=2)
    np.testing.assert_array_equal(dyn.rnea(one, q, v, a), dyn.rnea(two, q, v, a))
    with pytest.raises(PipelineError, match="threads"):
        dyn.estimator_model(g1, threads=0)


def test_coriolis_matrix_satisfies_mdot_equals_c_plus_ct(g1):
    """The momentum observer rests on Ṁ = C + Cᵀ in the free-flyer's local coordinates."""
    est = dyn.estimator_model(g1)
    model, data = est.model, est.model.createData()
    q, v, _ = _random_states(g1, 4, 4)
    eps = 1e-6
    for k in range(len(q)):
        M_plus = pin.crba(model, data, pin.integrate(model, q[k], v[k] * eps)).copy()
        M_minus = pin.crba(model, data, pin.integrate(model, q[k], -v[k] * eps)).copy()
        M_dot = (M_plus - M_minus) / (2 * eps)
        C = pin.computeCoriolisMatrix(model, data, q[k], v[k])
        np.testing.assert_allclose(C + C.T, M_dot, atol=1e-6 * np.abs(M_dot).max())
        h = pin.nonLinearEffects(model, data, q[k], v[k])
        g = pin.computeGeneralizedGravity(model, data, q[k])
        np.testing.assert_allclose(C @ v[k] + g, h, atol=1e-9)


# --------------------------------------------------------------------------- signals
def _frame(robot, n=20, seed=5):
    rng = np.random.default_rng(seed)
    columns = {"t": np.arange(n) * 0.002, "stamp_ns": np.arange(n) * 2_000_000}
    for kind in ("q", "dq", "tau"):
        for joint in robot.joint_names:
            columns[f"{kind}.{joint}"] = rng.normal(size=n)
    for sensor in robot.config.ft_sensors:
        for axis in schema.FT_AXES:
            columns[f"ft.{sensor.name}.{axis}"] = rng.normal(size=n)
    for c in schema.IMU_AXES:
        columns[f"imu.{c}"] = rng.normal(size=n)
    return pd.DataFrame(columns)


def test_signals_from_frame_reads_design_columns(g1):
    df = _frame(g1)
    signals = dyn.signals_from_frame(g1, df)
    assert signals.q_joints.shape == (20, 29) and signals.ft.shape == (20, 2, 6)
    np.testing.assert_array_equal(signals.tau_joints[:, 3], df[f"tau.{g1.joint_names[3]}"])
    np.testing.assert_array_equal(signals.ft[:, 1, 4], df["ft.right_foot.ty"])
    np.testing.assert_allclose(np.linalg.norm(signals.imu_quat_wxyz, axis=1), 1.0)
    assert signals.base is None
    for c in schema.BASE_AXES:
        df[f"base.{c}"] = 1.0
    assert dyn.signals_from_frame(g1, df).base is not None


def test_signals_apply_the_config_sign(g1):
    from virtualskin.models.robot import RobotModel

    sensors = tuple(replace(s, sign=-1.0) for s in g1.config.ft_sensors)
    flipped = RobotModel(replace(g1.config, ft_sensors=sensors))
    df = _frame(g1)
    np.testing.assert_array_equal(dyn.signals_from_frame(flipped, df).ft,
                                  -dyn.signals_from_frame(g1, df).ft)


def test_missing_columns_are_named(g1):
    df = _frame(g1)
    no_tau = df.drop(columns=[c for c in df.columns if c.startswith("tau.")])
    with pytest.raises(PipelineError, match=r"dataset has no joint torque columns \(tau\.\*\)"):
        dyn.signals_from_frame(g1, no_tau)
    no_ft = df.drop(columns=[c for c in df.columns if c.startswith("ft.")])
    with pytest.raises(PipelineError, match=r"no force/torque columns.*it has: .*imu"):
        dyn.signals_from_frame(g1, no_ft)
    with pytest.raises(PipelineError, match=r"ft\.left_foot\.tz"):
        dyn.signals_from_frame(g1, df.drop(columns=["ft.left_foot.tz"]))
    bad = df.copy()
    bad.loc[3, "imu.ax"] = np.nan
    with pytest.raises(PipelineError, match=r"non-finite.*imu\.ax"):
        dyn.signals_from_frame(g1, bad)


def test_sample_period_rejects_gaps():
    t = np.arange(100) * 0.002
    assert dyn.sample_period(t) == pytest.approx(0.002)
    t[50:] += 0.01
    with pytest.raises(PipelineError, match="not uniform"):
        dyn.sample_period(t)


def test_blas_threads_limits_numpys_blas_inside_the_estimator():
    """``estimate`` and ``vskin bench`` run numpy's BLAS on ``BLAS_THREADS`` threads."""
    from threadpoolctl import threadpool_info

    from virtualskin.pipeline import dynamics as dyn

    np.ones((64, 64)) @ np.ones((64, 64))  # BLAS loaded
    with dyn.blas_threads():
        inside = [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]
    assert inside and all(n == dyn.BLAS_THREADS for n in inside)


def test_pulled_on_threads_returns_every_result_in_order_and_raises_the_first_error():
    calls: list[int] = []

    def square(k: int) -> int:
        time.sleep(0.0005)  # the calling thread takes some items too
        calls.append(threading.get_ident())
        return k * k

    caller: list[int] = []
    for threads in (1, 2, 5):
        calls.clear()
        caller.clear()
        got = dyn.pulled_on_threads(range(40), square, threads,
                                    lambda k: caller.append(threading.get_ident()))
        assert got == [k * k for k in range(40)]
        assert caller and set(caller) == {threading.get_ident()}
        assert len(calls) == 40

    def failing(k: int) -> int:
        if k == 3:
            raise ValueError("item 3")
        return k

    with pytest.raises(ValueError, match="item 3"):
        dyn.pulled_on_threads(range(40), failing, 2)
