"""Compiled assembly of the balancing controller's KKT system (numba), the reference's operations in order.

``assemble_kkt`` is the part of ``ReferenceBalanceController.torques`` between the
Pinocchio calls and the solve: task rows ``A``, ``b``, the normal equations ``H``, ``c``
and the KKT matrix and right-hand side. It runs the same array expressions in the same order
(elementwise IEEE operations; the products through the same BLAS routines), so its results
equal the numpy code's bit for bit (tests/data/sim/test_sim_speed.py). numba removes the
per-call overhead of about sixty small numpy calls per control step.
"""

from __future__ import annotations

import numba
import numpy as np

from virtualskin.models.conventions import FloatArray


@numba.njit(cache=True, error_model="numpy")
def assemble_kkt(K: FloatArray, rhs: FloatArray, A: FloatArray, b: FloatArray,
                 M: FloatArray, h: FloatArray, com: FloatArray, J_com: FloatArray,
                 com_acc_drift: FloatArray, J_c: FloatArray, drift_c: FloatArray,
                 J_torso: FloatArray, torso_acc_drift: FloatArray, R_world_pelvis: FloatArray,
                 q: FloatArray, v: FloatArray, err_torso: FloatArray, err_pelvis: FloatArray,
                 z_t: float, dz_t: float, ddz_t: float, rates: FloatArray,
                 has_posture: bool, posture: FloatArray, d_post: FloatArray,
                 dd_post: FloatArray, scalars: FloatArray, com_ref: FloatArray,
                 lean: FloatArray, kj: FloatArray, q_ref_j: FloatArray,
                 posture_weight: FloatArray, w: FloatArray, H_const: FloatArray,
                 c_const: FloatArray, wrench_ext_base: FloatArray) -> None:
    """Fill ``K`` (n, n) and ``rhs`` (n,) of one control step in place (``A`` (6, nx),
    ``b`` (6,) are work rows). ``rates`` (4, 3): the pelvis rate and acceleration targets,
    then the torso's; ``scalars``: com_stiffness, CoM damping, mass, pelvis height kp and
    kd, pelvis z reference, torso kp and kd, pelvis orientation kp and kd, 2 ζ, pelvis
    orientation weight, foot damping (``BalanceController._kernel_scalars``)."""
    nv = v.shape[0]
    nx = A.shape[1]
    (com_stiffness, d_com, mass, kp_h, kd_h, z_ref, kp_t, kd_t, kp_p, kd_p, two_zeta,
     w_pelvis, foot_damping) = (scalars[0], scalars[1], scalars[2], scalars[3], scalars[4],
                                scalars[5], scalars[6], scalars[7], scalars[8], scalars[9],
                                scalars[10], scalars[11], scalars[12])
    A[0:2, :nv] = J_com[0:2]
    com_vel = J_com[0:2] @ v
    b[0:2] = ((com_stiffness * (com_ref + lean - com[0:2]) - d_com * com_vel) / mass
              - com_acc_drift[0:2])
    # rows and slices that are contiguous in memory, typed so (the same BLAS calls)
    z_axis = np.ascontiguousarray(R_world_pelvis[2])
    v_lin = np.ascontiguousarray(v[0:3])
    w_base = np.ascontiguousarray(v[3:6])
    vel_world_z = z_axis @ v_lin
    A[2, 0:3] = z_axis
    cross = np.empty(3)
    cross[0] = w_base[1] * v_lin[2] - w_base[2] * v_lin[1]
    cross[1] = w_base[2] * v_lin[0] - w_base[0] * v_lin[2]
    cross[2] = w_base[0] * v_lin[1] - w_base[1] * v_lin[0]
    drift_z = z_axis @ cross
    b[2] = (ddz_t + kp_h * (z_ref + z_t - q[2]) + kd_h * (dz_t - vel_world_z) - drift_z)
    A[3:6, :nv] = J_torso
    w_p_t, a_p_t, w_t_t, a_t_t = rates[0], rates[1], rates[2], rates[3]
    b[3:6] = (a_t_t + kp_t * err_torso + kd_t * (w_t_t - J_torso @ v) - torso_acc_drift)
    a_pelvis = R_world_pelvis.T @ (
        a_p_t + kp_p * err_pelvis + kd_p * (w_p_t - R_world_pelvis @ w_base))
    diagM = np.empty(nv - 6)
    for i in range(nv - 6):
        diagM[i] = M[6 + i, 6 + i]
    dj = two_zeta * np.sqrt(kj * diagM)
    q_j = q[7:]
    v_j = v[6:]
    if has_posture:
        e_post = q_ref_j + posture - q_j
        a_post = dd_post + (kj * e_post + dj * (d_post - v_j)) / diagM
    else:
        a_post = (kj * (q_ref_j - q_j) - dj * v_j) / diagM
    Aw = A.T * w
    K[:nx, :nx] = H_const + Aw @ A
    c = c_const + A.T @ (w * b)
    c[3:6] += w_pelvis * a_pelvis
    c[6:nv] += posture_weight * a_post
    rhs[:nx] = c
    K[nx: nx + 6, :nv] = M[0:6]
    K[:nv, nx: nx + 6] = M[0:6].T
    K[nx: nx + 6, nv:nx] = -J_c[:, 0:6].T
    K[nv:nx, nx: nx + 6] = -J_c[:, 0:6]
    K[nx + 6:, :nv] = J_c
    K[:nv, nx + 6:] = J_c.T
    rhs[nx: nx + 6] = -h[0:6] + wrench_ext_base
    rhs[nx + 6:] = -drift_c - foot_damping * (J_c @ v)


@numba.njit(cache=True, error_model="numpy")
def observe(M: FloatArray, h: FloatArray, J_c: FloatArray, vdot: FloatArray,
            foot_wrenches: FloatArray, foot_z_rows: FloatArray, foot_weight: FloatArray,
            foot_com: FloatArray, tau_last: FloatArray, alpha: float,
            wrench_ext_base: FloatArray, tau_ext_joint: FloatArray,
            R_world_base: FloatArray, com: FloatArray, base_position: FloatArray,
            floor_z: float, sole_z: float, mass: float, max_lean: float,
            lean: FloatArray, wrench_ext_world: FloatArray) -> None:
    """The arithmetic of ``ReferenceBalanceController._observe``: updates
    ``wrench_ext_base`` (6,), ``tau_ext_joint``, ``wrench_ext_world`` (6,) and ``lean`` (2,)
    in place (``lean`` unchanged when the feet carry less than 30 % of the weight).
    ``foot_z_rows`` (feet, 3): the last row of each foot's rotation; ``foot_weight``
    (feet,): 9.81 × each foot's mass [N]; ``foot_com`` (feet, 3) [m] foot frame."""
    n_feet = foot_wrenches.shape[0]
    f_ground = np.empty(6 * n_feet)
    for k in range(n_feet):
        wk = foot_weight[k]
        wx = foot_z_rows[k, 0] * wk
        wy = foot_z_rows[k, 1] * wk
        wz = foot_z_rows[k, 2] * wk
        cx, cy, cz = foot_com[k, 0], foot_com[k, 1], foot_com[k, 2]
        f_ground[6 * k + 0] = foot_wrenches[k, 0] + wx
        f_ground[6 * k + 1] = foot_wrenches[k, 1] + wy
        f_ground[6 * k + 2] = foot_wrenches[k, 2] + wz
        f_ground[6 * k + 3] = foot_wrenches[k, 3] + (cy * wz - cz * wy)
        f_ground[6 * k + 4] = foot_wrenches[k, 4] + (cz * wx - cx * wz)
        f_ground[6 * k + 5] = foot_wrenches[k, 5] + (cx * wy - cy * wx)
    residual = M @ vdot + h - J_c.T @ f_ground
    residual[6:] -= tau_last
    wrench_ext_base += alpha * (residual[0:6] - wrench_ext_base)
    tau_ext_joint += alpha * (residual[6:] - tau_ext_joint)
    force = R_world_base @ np.ascontiguousarray(wrench_ext_base[0:3])
    r = base_position - com
    moment_com = R_world_base @ np.ascontiguousarray(wrench_ext_base[3:6])
    moment_com[0] += r[1] * force[2] - r[2] * force[1]
    moment_com[1] += r[2] * force[0] - r[0] * force[2]
    moment_com[2] += r[0] * force[1] - r[1] * force[0]
    wrench_ext_world[0:3] = force
    wrench_ext_world[3:6] = moment_com
    height = com[2] - floor_z - sole_z
    support = mass * 9.81 - force[2]
    if support < 0.3 * mass * 9.81:
        return
    lean_x = -(moment_com[1] + height * force[0]) / support
    lean_y = -(-moment_com[0] + height * force[1]) / support
    lean[0] = min(max(lean_x, -max_lean), max_lean)
    lean[1] = min(max(lean_y, -max_lean), max_lean)
