"""Link forward kinematics batched over samples: link poses and each link's supporting velocity columns."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from virtualskin.models.conventions import (
    BoolArray,
    FloatArray,
    quat_wxyz_to_matrix,
    quat_xyzw_to_wxyz,
    skew,
)
from virtualskin.models.robot import RobotModel


def link_support(robot: RobotModel, links: tuple[str, ...]) -> BoolArray:
    """``(L, nv)`` bool: the velocity columns on each link's path to the root."""
    return joint_support(robot.model, [robot.link(name).joint_id for name in links])


def joint_support(model: pin.Model, joints: list[int]) -> BoolArray:
    """``(L, nv)`` bool: the velocity columns on each joint's path to the root (the columns a
    Jacobian of a frame on that joint can have nonzero)."""
    parents, idx_v, nv = list(model.parents), list(model.idx_vs), list(model.nvs)
    support = np.zeros((len(joints), model.nv), dtype=bool)  # vectors read once: µs per access
    for k, joint in enumerate(joints):
        while joint > 0:
            support[k, idx_v[joint]: idx_v[joint] + nv[joint]] = True
            joint = parents[joint]
    return support


def link_poses(robot: RobotModel, q: FloatArray, links: tuple[str, ...]
               ) -> tuple[FloatArray, FloatArray]:
    """Forward kinematics batched over samples: ``R_world_link (N, L, 3, 3)``, ``p_world_link
    (N, L, 3)`` [m] of each link's joint frame for configurations ``q (N, nq)``, sample-major
    and contiguous.

    ``links``: link names, the order of the L columns. numpy over samples, one joint at a
    time (``robot.joint_axes`` gives each joint's axis); the same poses as Pinocchio's
    ``data.oMi`` to rounding. A joint about ±e_k mixes two columns of its parent's rotation
    (no matrix product); an identity placement rotation is skipped.
    """
    model = robot.model
    axes, prismatic = robot.joint_axes
    n = len(q)
    R = np.empty((model.njoints, n, 3, 3))
    p = np.empty((model.njoints, n, 3))
    R[1] = quat_wxyz_to_matrix(quat_xyzw_to_wxyz(q[:, 3:7]))
    p[1] = q[:, 0:3]
    for joint in range(2, model.njoints):
        parent = model.parents[joint]
        placement = model.jointPlacements[joint]
        rotation = np.asarray(placement.rotation)
        # every product with a constant 3×3 matrix is one GEMM over the (N·3, 3) rows
        rows_parent = R[parent].reshape(-1, 3)
        R_before = (R[parent] if np.array_equal(rotation, np.eye(3))
                    else (rows_parent @ rotation).reshape(n, 3, 3))
        p[joint] = p[parent] + (rows_parent @ np.asarray(placement.translation)).reshape(n, 3)
        angle = q[:, model.joints[joint].idx_q]
        axis = axes[joint]
        if prismatic[joint]:
            R[joint] = R_before
            p[joint] += (R_before @ axis) * angle[:, None]
            continue
        k = int(np.argmax(np.abs(axis)))
        if abs(axis[k]) == 1.0:  # about ±e_k (the usual URDF joint): mix two columns
            a, b = (k + 1) % 3, (k + 2) % 3
            cos, sin = np.cos(angle)[:, None], np.copysign(1.0, axis[k]) * np.sin(angle)[:, None]
            R[joint][:, :, k] = R_before[:, :, k]
            R[joint][:, :, a] = cos * R_before[:, :, a] + sin * R_before[:, :, b]
            R[joint][:, :, b] = cos * R_before[:, :, b] - sin * R_before[:, :, a]
            continue
        K = skew(axis)
        rows = R_before.reshape(-1, 3)
        R[joint] = (R_before + np.sin(angle)[:, None, None] * (rows @ K).reshape(n, 3, 3)
                    + (1.0 - np.cos(angle))[:, None, None] * (rows @ (K @ K)).reshape(n, 3, 3))
    R_out = np.empty((n, len(links), 3, 3))
    p_out = np.empty((n, len(links), 3))
    for column, name in enumerate(links):
        joint = robot.link(name).joint_id
        R_out[:, column] = R[joint]
        p_out[:, column] = p[joint]
    return R_out, p_out
