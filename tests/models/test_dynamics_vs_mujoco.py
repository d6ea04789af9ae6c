"""Pinocchio's mass matrix and bias forces equal MuJoCo's through the velocity map."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from tests.states import random_state
from virtualskin.models import conventions as cv
from virtualskin.models.mujoco_model import build_world, full_mass_matrix

N_STATES = 50


@pytest.mark.parametrize("name", ["g1", "talos", "icub"])
def test_mass_matrix_and_bias_match_mujoco(robots, name):
    robot = robots[name]
    world = build_world(robot, floor=False)
    model = world.model
    data = mujoco.MjData(model)
    pdata = robot.model.createData()
    rng = np.random.default_rng(1234)
    worst_m = worst_h = 0.0
    for _ in range(N_STATES):
        q, v = random_state(robot, rng)
        qpos = cv.pin_to_mujoco_q(q, world.index, model.nq)
        qvel = cv.pin_to_mujoco_v(q, v, world.index, model.nv)
        data.qpos[:] = qpos
        data.qvel[:] = qvel
        mujoco.mj_forward(model, data)
        M_mj = full_mass_matrix(model, data)
        M_pin = robot.mass_matrix(pdata, q)
        h_pin = robot.bias_forces(pdata, q, v)
        T = cv.velocity_map(qpos, world.index, model.nv)
        worst_m = max(worst_m, np.linalg.norm(T.T @ M_pin @ T - M_mj) / np.linalg.norm(M_mj))
        bias = cv.mujoco_bias_from_pin(qpos, qvel, M_pin, h_pin, world.index, model.nv)
        worst_h = max(worst_h, np.linalg.norm(bias - data.qfrc_bias)
                      / np.linalg.norm(data.qfrc_bias))
    assert worst_m <= 1e-6
    assert worst_h <= 1e-6


@pytest.mark.parametrize("name", ["g1", "talos", "icub"])
def test_total_masses_equal(robots, name):
    robot = robots[name]
    world = build_world(robot, floor=False)
    assert float(np.sum(world.model.body_mass)) == pytest.approx(robot.mass, rel=1e-9)


def test_armature_enters_both_models(g1):
    world = build_world(g1, floor=False)
    knee = g1.joint_names.index("left_knee_joint")
    assert world.model.dof_armature[world.index.mj_dof[knee]] == pytest.approx(0.0251)
    assert g1.model.armature[6 + knee] == pytest.approx(0.0251)


def test_joints_matched_by_name_not_position(robots):
    """TALOS orders joints differently in the two libraries: names must line up."""
    for robot in robots.values():
        world = build_world(robot, floor=False)
        for i, name in enumerate(robot.joint_names):
            jid = int(np.nonzero(world.model.jnt_dofadr == world.index.mj_dof[i])[0][0])
            assert world.model.joint(jid).name == name


def test_inverse_dynamics_agree_with_mujoco(g1):
    """RNEA(q, v, v̇) in Pinocchio equals MuJoCo's mj_inverse mapped through Tᵀ."""
    world = build_world(g1, floor=False)
    model, data = world.model, mujoco.MjData(world.model)
    pdata = g1.model.createData()
    rng = np.random.default_rng(7)
    for _ in range(10):
        q, v = random_state(g1, rng)
        qpos = cv.pin_to_mujoco_q(q, world.index, model.nq)
        qvel = cv.pin_to_mujoco_v(q, v, world.index, model.nv)
        qacc = rng.normal(size=model.nv)
        data.qpos[:], data.qvel[:], data.qacc[:] = qpos, qvel, qacc
        mujoco.mj_inverse(model, data)
        T = cv.velocity_map(qpos, world.index, model.nv)
        vdot = T @ qacc
        vdot[0:3] -= np.cross(v[3:6], v[0:3])  # Ṫ qvel term: v̇_pin = T q̈ + Ṫ q̇
        tau = pin.rnea(g1.model, pdata, q, v, vdot)
        np.testing.assert_allclose(T.T @ tau, data.qfrc_inverse, rtol=1e-8, atol=1e-8)
