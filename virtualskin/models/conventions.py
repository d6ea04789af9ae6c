"""Frame, quaternion and state conventions, written once: Pinocchio, MuJoCo and ROS.

Conventions (DESIGN.md):

- World frame W: z up, gravity ``GRAVITY_WORLD`` = (0, 0, -9.81) m/s².
- Pinocchio free-flyer: ``q = [p_WB (3), quat x y z w (4), joints]``,
  ``v = [linear velocity of B in B (3), angular velocity in B (3), joint rates]``.
  ``v̇[0:3]`` is not the classical acceleration of the base origin: classical =
  ``v̇[0:3] + ω × v[0:3]`` (both in B).
- MuJoCo free joint: ``qpos = [p (3), quat w x y z (4), ...]``,
  ``qvel = [linear velocity in WORLD (3), angular velocity in BODY (3), ...]``.
- ROS messages: quaternions x y z w.

Every function here accepts a leading batch dimension where it says ``(..., k)``.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from virtualskin.errors import ModelError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

GRAVITY_WORLD: FloatArray = np.array([0.0, 0.0, -9.81])
"""Gravity in the world frame [m/s²]."""


# --------------------------------------------------------------------------- quaternions
def quat_wxyz_to_xyzw(quat_wxyz: FloatArray) -> FloatArray:
    """Reorder quaternions ``(..., 4)`` from w x y z (MuJoCo) to x y z w (Pinocchio, ROS)."""
    quat_wxyz = np.asarray(quat_wxyz, dtype=float)
    return np.concatenate([quat_wxyz[..., 1:4], quat_wxyz[..., 0:1]], axis=-1)


def quat_xyzw_to_wxyz(quat_xyzw: FloatArray) -> FloatArray:
    """Reorder quaternions ``(..., 4)`` from x y z w (Pinocchio, ROS) to w x y z (MuJoCo)."""
    quat_xyzw = np.asarray(quat_xyzw, dtype=float)
    return np.concatenate([quat_xyzw[..., 3:4], quat_xyzw[..., 0:3]], axis=-1)


def quat_normalize(quat: FloatArray) -> FloatArray:
    """Unit quaternions ``(..., 4)`` in either order; raises on a zero quaternion."""
    quat = np.asarray(quat, dtype=float)
    norm = np.linalg.norm(quat, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ValueError("cannot normalize a zero quaternion")
    return quat / norm


def quat_wxyz_to_matrix(quat_wxyz: FloatArray) -> FloatArray:
    """Rotation matrices ``(..., 3, 3)`` from unit quaternions ``(..., 4)`` w x y z.

    The matrix maps coordinates in the rotated frame to the reference frame
    (``R_world_body`` from the body's orientation quaternion).
    """
    w, x, y, z = np.moveaxis(quat_normalize(quat_wxyz), -1, 0)
    matrix = np.empty((*w.shape, 3, 3))
    matrix[..., 0, 0] = 1 - 2 * (y * y + z * z)
    matrix[..., 0, 1] = 2 * (x * y - z * w)
    matrix[..., 0, 2] = 2 * (x * z + y * w)
    matrix[..., 1, 0] = 2 * (x * y + z * w)
    matrix[..., 1, 1] = 1 - 2 * (x * x + z * z)
    matrix[..., 1, 2] = 2 * (y * z - x * w)
    matrix[..., 2, 0] = 2 * (x * z - y * w)
    matrix[..., 2, 1] = 2 * (y * z + x * w)
    matrix[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return matrix


def matrix_to_quat_wxyz(matrix: FloatArray) -> FloatArray:
    """Unit quaternions ``(..., 4)`` w x y z, with w ≥ 0, from rotation matrices ``(..., 3, 3)``."""
    matrix = np.asarray(matrix, dtype=float)
    m = matrix.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    trace = np.trace(m, axis1=1, axis2=2)
    # Shepperd's method: choose the largest of w, x, y, z for numerical stability.
    cand = np.stack(
        [trace, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1
    )
    pick = np.argmax(cand, axis=1)
    for k in range(4):
        sel = pick == k
        if not np.any(sel):
            continue
        r = m[sel]
        if k == 0:
            s = np.sqrt(1.0 + trace[sel]) * 2
            out[sel] = np.stack(
                [0.25 * s, (r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s,
                 (r[:, 1, 0] - r[:, 0, 1]) / s], axis=1)
        elif k == 1:
            s = np.sqrt(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2]) * 2
            out[sel] = np.stack(
                [(r[:, 2, 1] - r[:, 1, 2]) / s, 0.25 * s, (r[:, 0, 1] + r[:, 1, 0]) / s,
                 (r[:, 0, 2] + r[:, 2, 0]) / s], axis=1)
        elif k == 2:
            s = np.sqrt(1.0 + r[:, 1, 1] - r[:, 0, 0] - r[:, 2, 2]) * 2
            out[sel] = np.stack(
                [(r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 0, 1] + r[:, 1, 0]) / s, 0.25 * s,
                 (r[:, 1, 2] + r[:, 2, 1]) / s], axis=1)
        else:
            s = np.sqrt(1.0 + r[:, 2, 2] - r[:, 0, 0] - r[:, 1, 1]) * 2
            out[sel] = np.stack(
                [(r[:, 1, 0] - r[:, 0, 1]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s,
                 (r[:, 1, 2] + r[:, 2, 1]) / s, 0.25 * s], axis=1)
    out *= np.where(out[:, :1] < 0, -1.0, 1.0)
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    return out.reshape(*matrix.shape[:-2], 4)


def quat_slerp(quat_a: FloatArray, quat_b: FloatArray, fraction: FloatArray) -> FloatArray:
    """Spherical interpolation between unit quaternions ``(..., 4)`` (either order, same for both).

    ``fraction`` ``(...)`` in [0, 1]: 0 gives ``quat_a``, 1 gives ``quat_b``; the short arc is taken.
    """
    a = quat_normalize(quat_a)
    b = quat_normalize(quat_b)
    frac = np.asarray(fraction, dtype=float)[..., None]
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0, -b, b)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    small = sin_theta < 1e-9
    safe = np.where(small, 1.0, sin_theta)
    w_a = np.where(small, 1.0 - frac, np.sin((1.0 - frac) * theta) / safe)
    w_b = np.where(small, frac, np.sin(frac * theta) / safe)
    return quat_normalize(w_a * a + w_b * b)


def skew(vector: FloatArray) -> FloatArray:
    """Skew-symmetric matrices ``(..., 3, 3)`` with ``skew(a) @ b == cross(a, b)``."""
    a = np.asarray(vector, dtype=float)
    out = np.zeros((*a.shape[:-1], 3, 3))
    out[..., 0, 1] = -a[..., 2]
    out[..., 0, 2] = a[..., 1]
    out[..., 1, 0] = a[..., 2]
    out[..., 1, 2] = -a[..., 0]
    out[..., 2, 0] = -a[..., 1]
    out[..., 2, 1] = a[..., 0]
    return out


# --------------------------------------------------------------------------- mass matrix
def symmetrized_from_upper(M: FloatArray, out: FloatArray | None = None) -> FloatArray:
    """Mass matrices ``(..., n, n)`` with the lower triangle mirrored from the upper one.

    ``pin.crba`` (pin 4) fills the whole matrix, but ``computeAllTerms`` leaves the lower
    triangle unset: every mass matrix goes through this one function. ``out``: where to
    write (``M`` itself for in place); a new array when None. Upper-triangle entries are
    returned unchanged, bit for bit.
    """
    M = np.asarray(M, dtype=float)
    if M.ndim < 2 or M.shape[-1] != M.shape[-2]:
        raise ModelError(f"mass matrices must have shape (..., n, n), got {M.shape}")
    if out is None:
        out = M.copy()
    elif out is not M:
        out[...] = M
    rows, cols = _strict_lower(M.shape[-1])
    out[..., rows, cols] = out[..., cols, rows]
    return out


@lru_cache(maxsize=8)
def _strict_lower(n: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Row and column indices of the strict lower triangle of an ``n × n`` matrix
    (``np.tril_indices`` costs more than the mirroring it indexes)."""
    rows, cols = np.tril_indices(n, -1)
    rows.flags.writeable = False
    cols.flags.writeable = False
    return rows, cols


# --------------------------------------------------------------------------- MuJoCo <-> Pinocchio
class JointIndexMap(NamedTuple):
    """Where each Pinocchio joint (model order, 1-DoF joints only) sits in MuJoCo's vectors.

    ``mj_qpos[i]`` is the ``qpos`` address and ``mj_dof[i]`` the ``qvel`` address of the
    i-th actuated joint of the Pinocchio model. The free joint sits at qpos 0:7, qvel 0:6
    in both. Built by matching joint names, never by position.
    """

    mj_qpos: NDArray[np.int64]
    mj_dof: NDArray[np.int64]


def mujoco_to_pin_q(qpos_mujoco: FloatArray, index: JointIndexMap) -> FloatArray:
    """Pinocchio ``q`` ``(..., nq)`` from MuJoCo ``qpos``: quaternion reordered, joints by name."""
    qpos = np.asarray(qpos_mujoco, dtype=float)
    return np.concatenate(
        [qpos[..., 0:3], quat_wxyz_to_xyzw(qpos[..., 3:7]), qpos[..., index.mj_qpos]], axis=-1
    )


def pin_to_mujoco_q(q_pin: FloatArray, index: JointIndexMap, nq_mujoco: int) -> FloatArray:
    """MuJoCo ``qpos`` ``(..., nq_mujoco)`` from Pinocchio ``q``."""
    q = np.asarray(q_pin, dtype=float)
    out = np.zeros((*q.shape[:-1], nq_mujoco))
    out[..., 0:3] = q[..., 0:3]
    out[..., 3:7] = quat_xyzw_to_wxyz(q[..., 3:7])
    out[..., index.mj_qpos] = q[..., 7:]
    return out


def mujoco_to_pin_v(
    qpos_mujoco: FloatArray, qvel_mujoco: FloatArray, index: JointIndexMap
) -> FloatArray:
    """Pinocchio ``v`` ``(..., nv)`` from MuJoCo ``qvel``: base linear velocity rotated into B."""
    qpos = np.asarray(qpos_mujoco, dtype=float)
    qvel = np.asarray(qvel_mujoco, dtype=float)
    R_world_base = quat_wxyz_to_matrix(qpos[..., 3:7])
    v_base = np.einsum("...ji,...j->...i", R_world_base, qvel[..., 0:3])
    return np.concatenate([v_base, qvel[..., 3:6], qvel[..., index.mj_dof]], axis=-1)


def pin_to_mujoco_v(q_pin: FloatArray, v_pin: FloatArray, index: JointIndexMap, nv_mujoco: int
                    ) -> FloatArray:
    """MuJoCo ``qvel`` ``(..., nv_mujoco)`` from Pinocchio ``q``, ``v``."""
    q = np.asarray(q_pin, dtype=float)
    v = np.asarray(v_pin, dtype=float)
    R_world_base = quat_wxyz_to_matrix(quat_xyzw_to_wxyz(q[..., 3:7]))
    out = np.zeros((*v.shape[:-1], nv_mujoco))
    out[..., 0:3] = np.einsum("...ij,...j->...i", R_world_base, v[..., 0:3])
    out[..., 3:6] = v[..., 3:6]
    out[..., index.mj_dof] = v[..., 6:]
    return out


def velocity_map(qpos_mujoco: FloatArray, index: JointIndexMap, nv_mujoco: int) -> FloatArray:
    """The matrix T ``(nv, nv_mujoco)`` with ``v_pin = T qvel``, hence ``M_mujoco = Tᵀ M_pin T``.

    Generalized forces map the other way: ``qfrc_mujoco = Tᵀ tau_pin``. With a moving base
    T changes in time, so MuJoCo's bias is ``Tᵀ (h_pin + M_pin Ṫ qvel)`` where
    ``Ṫ qvel = [-ω × v_B, 0, ...]`` (see ``mujoco_bias_from_pin``).
    """
    qpos = np.asarray(qpos_mujoco, dtype=float)
    n_joints = len(index.mj_dof)
    T = np.zeros((6 + n_joints, nv_mujoco))
    T[0:3, 0:3] = quat_wxyz_to_matrix(qpos[3:7]).T
    T[3:6, 3:6] = np.eye(3)
    T[6 + np.arange(n_joints), index.mj_dof] = 1.0
    return T


def mujoco_bias_from_pin(
    qpos_mujoco: FloatArray,
    qvel_mujoco: FloatArray,
    mass_matrix_pin: FloatArray,
    bias_pin: FloatArray,
    index: JointIndexMap,
    nv_mujoco: int,
) -> FloatArray:
    """MuJoCo's ``qfrc_bias`` predicted from Pinocchio's M and h: ``Tᵀ (h + M Ṫ qvel)``."""
    T = velocity_map(qpos_mujoco, index, nv_mujoco)
    v_pin = T @ np.asarray(qvel_mujoco, dtype=float)
    tdot_qvel = np.zeros_like(v_pin)
    tdot_qvel[0:3] = -np.cross(v_pin[3:6], v_pin[0:3])
    return T.T @ (bias_pin + mass_matrix_pin @ tdot_qvel)


def classical_base_acceleration(v_pin: FloatArray, vdot_pin: FloatArray) -> FloatArray:
    """Classical linear acceleration of the base origin in B ``(..., 3)``: ``v̇[0:3] + ω × v``."""
    v = np.asarray(v_pin, dtype=float)
    vdot = np.asarray(vdot_pin, dtype=float)
    return vdot[..., 0:3] + np.cross(v[..., 3:6], v[..., 0:3])
