"""Compiled parts of the simulator's per-step work (numba): the balancing controller's step, the sensor draw.

``assemble_kkt`` is the part of ``ReferenceBalanceController.torques`` between the
Pinocchio calls and the solve: task rows ``A``, ``b``, the normal equations ``H``, ``c``
and the KKT matrix and right-hand side. It runs the same array expressions in the same order
(elementwise IEEE operations; the products through BLAS). ``solve_active_set`` solves the
same KKT systems as the reference's ``_solve`` by block elimination (a Cholesky factor of
the normal matrix, the Schur complement on the equalities and its Cholesky factor, grown by
one row per active wrench limit); it agrees with the reference's LU to rounding (≤ 1e-9 N·m
in torque, tests/data/sim/test_sim_speed.py). ``control_step`` is the whole step after the
Pinocchio calls: the mass matrix mirrored, the orientation errors (``log3_between``),
``observe``, ``assemble_kkt``, ``solve_active_set`` and the torques. ``sensor_sample`` is
the arithmetic of ``SensorModel.sample`` on its block of standard normals (bit for bit the
numpy code).

numba is imported, and each kernel compiled (or loaded from numba's cache), at the first
call, so that importing the simulator stays cheap (a CLI checks its arguments first). A
kernel calls the others of this module as compiled functions.
"""

from __future__ import annotations

import functools
import types
from collections.abc import Callable
from typing import Any

import numpy as np

from virtualskin.models.conventions import FloatArray, IntArray


class _Compiled:
    """A function compiled with ``numba.njit`` at its first call (``py_func``: the Python one)."""

    def __init__(self, py_func: Callable[..., Any]) -> None:
        self.py_func = py_func
        functools.update_wrapper(self, py_func)

    @functools.cached_property
    def compiled(self) -> Callable[..., Any]:
        """The njit dispatcher (imports numba). The other kernels of this module that the
        function calls are compiled too and called as compiled functions."""
        import numba

        func = self.py_func
        scope = dict(func.__globals__)
        for name in func.__code__.co_names:
            kernel = scope.get(name)
            if isinstance(kernel, _Compiled) and kernel is not self:
                scope[name] = kernel.compiled
        clone = types.FunctionType(func.__code__, scope, func.__name__, func.__defaults__,
                                   func.__closure__)
        clone.__module__, clone.__qualname__ = func.__module__, func.__qualname__
        return numba.njit(cache=True, error_model="numpy")(clone)  # type: ignore[no-any-return]

    def __call__(self, *args: Any) -> Any:
        return self.compiled(*args)


def _njit(py_func: Callable[..., Any]) -> _Compiled:
    return _Compiled(py_func)


@_njit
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


@_njit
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


@_njit
def _cholesky_row(S: FloatArray, L: FloatArray, i: int, start: IntArray) -> None:
    """Row ``i`` of the Cholesky factor ``L`` of ``S`` (rows ``0..i-1`` of ``L`` done): the
    factor of ``S[:i+1, :i+1]`` (Cholesky–Banachiewicz). ``start[k]``: the first column of
    row ``k`` that may be non-zero (``S``'s envelope; zeros for a dense ``S``). Raises
    ``LinAlgError`` where ``S`` is not positive definite (e.g. a singular Schur complement)."""
    for j in range(start[i], i + 1):
        t = S[i, j]
        for p in range(max(start[i], start[j]), j):
            t -= L[i, p] * L[j, p]
        if i == j:
            if not t > 0.0:
                raise np.linalg.LinAlgError("the matrix is not positive definite")
            L[i, i] = np.sqrt(t)
        else:
            L[i, j] = t / L[j, j]


@_njit
def _cholesky_columns(S: FloatArray, L: FloatArray, start: IntArray) -> None:
    """``L`` ← the Cholesky factor of ``S`` (n, n) in its envelope (``start`` as for
    ``_cholesky_row``; ``L`` zero outside it): every entry by the same operations as
    ``_cholesky_row`` row by row (bit for bit), computed column by column, four rows of a
    column at a time where their envelopes start alike (their sums run side by side
    instead of one after the other). Raises ``LinAlgError`` at the same diagonal entry."""
    n = S.shape[0]
    for j in range(n):
        t = S[j, j]
        for p in range(start[j], j):
            t -= L[j, p] * L[j, p]
        if not t > 0.0:
            raise np.linalg.LinAlgError("the matrix is not positive definite")
        d = np.sqrt(t)
        L[j, j] = d
        i = j + 1
        while i + 3 < n:
            first = max(start[i], start[j])
            if not (first < j and max(start[i + 1], start[j]) == first
                    and max(start[i + 2], start[j]) == first
                    and max(start[i + 3], start[j]) == first):
                break
            t0, t1, t2, t3 = S[i, j], S[i + 1, j], S[i + 2, j], S[i + 3, j]
            for p in range(first, j):
                ljp = L[j, p]
                t0 -= L[i, p] * ljp
                t1 -= L[i + 1, p] * ljp
                t2 -= L[i + 2, p] * ljp
                t3 -= L[i + 3, p] * ljp
            L[i, j] = t0 / d
            L[i + 1, j] = t1 / d
            L[i + 2, j] = t2 / d
            L[i + 3, j] = t3 / d
            i += 4
        for k in range(i, n):
            if j >= start[k]:
                t = S[k, j]
                for p in range(max(start[k], start[j]), j):
                    t -= L[k, p] * L[j, p]
                L[k, j] = t / d


@_njit
def _cholesky_solve(L: FloatArray, m: int, b: FloatArray, out: FloatArray) -> None:
    """``out[:m]`` ← ``(L Lᵀ)⁻¹ b`` with ``L`` the leading (m, m) Cholesky factor."""
    for i in range(m):
        t = b[i]
        for p in range(i):
            t -= L[i, p] * out[p]
        out[i] = t / L[i, i]
    for i in range(m - 1, -1, -1):
        t = out[i]
        for p in range(i + 1, m):
            t -= L[p, i] * out[p]
        out[i] = t / L[i, i]


@_njit
def solve_active_set(K: FloatArray, rhs: FloatArray, nx: int, nv: int, G1: FloatArray,
                     offset: FloatArray, iterations: int, x: FloatArray) -> int:
    """``x`` (nx,) ← the solution of ``ReferenceBalanceController._solve``'s KKT systems
    ``[[H, Eᵀ], [E, 0]] [x; λ] = [c; e]`` (``K`` (n, n), ``rhs`` (n,) as assembled, ``H``
    its upper-left (nx, nx) block, symmetric positive definite) by block elimination:
    ``H = L Lᵀ``, ``W = L⁻¹ Eᵀ``, the Schur complement ``S = Wᵀ W`` solved for ``λ``, then
    ``x = L⁻ᵀ (L⁻¹ c − W λ)``. The same primal active set: while a foot's worst wrench limit
    (``G1`` (k, 6) ``w + offset ≤ 0``) is violated by more than 1e-6 and not yet active, it
    joins as an equality row (on that foot's six wrench entries, right-hand side
    ``−offset``), at most ``iterations`` times; ``S`` and its Cholesky factor grow by its
    row. The final system gets one step of iterative refinement against the assembled
    rows. Returns the number of active limits. Raises ``LinAlgError`` where ``H`` or ``S``
    is not positive definite."""
    n = K.shape[0]
    m0 = n - nx
    n_feet = (nx - nv) // 6
    n_rows = G1.shape[0]
    max_rows = m0 + n_feet * iterations
    H = np.ascontiguousarray(K[:nx, :nx])
    L = np.zeros((nx, nx))
    start = np.empty(nx, dtype=np.int64)  # each row's first non-zero column: L's envelope
    for i in range(nx):
        j = 0
        while j < i and H[i, j] == 0.0:
            j += 1
        start[i] = j
    _cholesky_columns(H, L, start)  # H = L Lᵀ in the envelope
    E0 = np.ascontiguousarray(K[nx:, :nx])
    B = np.empty((nx, m0 + 1))  # [Eᵀ, c] ← L⁻¹ [Eᵀ, c] (forward substitution, row updates)
    for i in range(nx):
        for j in range(m0):
            B[i, j] = E0[j, i]
        B[i, m0] = rhs[i]
    for i in range(nx):
        for p in range(start[i], i):
            lip = L[i, p]
            if lip != 0.0:
                for j in range(m0 + 1):
                    B[i, j] -= lip * B[p, j]
        d = L[i, i]
        for j in range(m0 + 1):
            B[i, j] /= d
    Wt = np.zeros((max_rows, nx))  # rows: L⁻¹ of each equality row of E (then the limits)
    Wt[:m0] = B[:, :m0].T
    wc = np.ascontiguousarray(B[:, m0])
    e = np.zeros(max_rows)
    for j in range(m0):
        e[j] = rhs[nx + j]
    S = np.zeros((max_rows, max_rows))
    g = np.zeros(max_rows)
    W0 = Wt[:m0]
    S[:m0, :m0] = W0 @ W0.T
    g[:m0] = W0 @ wc
    Ls = np.zeros((max_rows, max_rows))  # S = Ls Lsᵀ, grown by a row per active limit
    dense = np.zeros(max_rows, dtype=np.int64)
    for i in range(m0):
        _cholesky_row(S, Ls, i, dense)
    active_foot = np.empty(n_feet * iterations, dtype=np.int64)
    active_row = np.empty(n_feet * iterations, dtype=np.int64)
    n_active = 0
    m = m0
    y = np.empty(nx)
    lam = np.zeros(max_rows)

    def back(y: FloatArray, out: FloatArray) -> None:
        for i in range(nx - 1, -1, -1):  # out ← L⁻ᵀ y (back substitution)
            t = y[i]
            for p in range(i + 1, nx):
                t -= L[p, i] * out[p]
            out[i] = t / L[i, i]

    for it in range(iterations + 1):
        _cholesky_solve(Ls, m, g[:m] - e[:m], lam)
        y[:] = wc - Wt[:m].T @ lam[:m]
        back(y, x)
        if it == iterations:
            break
        added = False
        for foot in range(n_feet):
            best = 0
            best_v = -np.inf
            for r in range(n_rows):
                viol = 0.0
                for c in range(6):
                    viol += x[nv + 6 * foot + c] * G1[r, c]
                viol += offset[r]
                if viol > best_v:
                    best_v = viol
                    best = r
            if best_v > 1e-6:
                seen = False
                for a in range(n_active):
                    if active_foot[a] == foot and active_row[a] == best:
                        seen = True
                if not seen:
                    active_foot[n_active] = foot
                    active_row[n_active] = best
                    n_active += 1
                    first = nv + 6 * foot
                    row = Wt[m]
                    for c in range(6):
                        row[first + c] = G1[best, c]
                    for i in range(first, nx):  # L⁻¹ of the limit row: zero above its foot
                        t = row[i]
                        for p in range(first, i):
                            t -= L[i, p] * row[p]
                        row[i] = t / L[i, i]
                    e[m] = -offset[best]
                    g[m] = row @ wc
                    for b in range(m + 1):
                        S[m, b] = row @ Wt[b]
                        S[b, m] = S[m, b]
                    _cholesky_row(S, Ls, m, dense)
                    m += 1
                    added = True
        if not added:
            break
    # one step of iterative refinement: r = [c; e] − K_active [x; λ], with the assembled
    # rows E of K and the active limits
    rx = rhs[:nx] - H @ x - E0.T @ lam[:m0]
    re = e[:m].copy()
    re[:m0] -= E0 @ x
    for a in range(n_active):
        first = nv + 6 * active_foot[a]
        gx = 0.0
        for c in range(6):
            gv = G1[active_row[a], c]
            rx[first + c] -= gv * lam[m0 + a]
            gx += gv * x[first + c]
        re[m0 + a] -= gx
    for i in range(nx):  # L⁻¹ rx
        t = rx[i]
        for p in range(start[i], i):
            t -= L[i, p] * rx[p]
        rx[i] = t / L[i, i]
    dlam = np.empty(m)
    _cholesky_solve(Ls, m, Wt[:m] @ rx - re, dlam)
    y[:] = rx - Wt[:m].T @ dlam
    dx = np.empty(nx)
    back(y, dx)
    x += dx
    return n_active


@_njit
def sensor_sample(z: FloatArray, position: FloatArray, velocity: FloatArray,
                  effort: FloatArray, wrenches: FloatArray, accel: FloatArray,
                  gyro: FloatArray, R_world_imu: FloatArray, base_position: FloatArray,
                  R_world_base: FloatArray, linear: FloatArray, angular: FloatArray,
                  scalars: FloatArray, torque_offset: FloatArray, ft_bias: FloatArray,
                  ft_sigma: FloatArray, accel_bias: FloatArray, gyro_bias: FloatArray,
                  odom_position_drift: FloatArray, imu_yaw_drift: float,
                  odom_yaw_drift: float, out: FloatArray) -> tuple[float, float]:
    """The arithmetic of ``SensorModel.sample`` on its block of standard normals ``z``,
    the same operations in the same order: the eleven readings of ``Readings`` into
    ``out`` one after the other (``SENSOR_BLOCK``: the matrices row by row), returns the
    new IMU yaw drift and odometry yaw drift [rad]; ``odom_position_drift`` (3,) is
    updated in place. ``scalars``: joint position, velocity and torque noise, encoder
    step, accelerometer and gyro sigma, orientation yaw walk, √dt, orientation yaw and
    tilt, odometry position walk, yaw walk, position noise, tilt, linear and angular
    noise (``SensorModel._kernel_scalars``)."""
    (s_pos, s_vel, s_tau, step, accel_sigma, gyro_sigma, yaw_walk, sqrt_dt, s_yaw, s_tilt,
     odom_walk, odom_yaw_walk, odom_pos, odom_tilt, odom_lin, odom_ang) = (
        scalars[0], scalars[1], scalars[2], scalars[3], scalars[4], scalars[5],
        scalars[6], scalars[7], scalars[8], scalars[9], scalars[10], scalars[11],
        scalars[12], scalars[13], scalars[14], scalars[15])

    def rotation(x: float, y: float, z: float) -> FloatArray:
        # sensors._small_rotation: the rotation vector's matrix, the same scalar operations
        angle = np.sqrt(x * x + y * y + z * z)
        R = np.zeros((3, 3))
        if angle < 1e-12:
            R[0, 0] = R[1, 1] = R[2, 2] = 1.0
            return R
        kx, ky, kz = x / angle, y / angle, z / angle
        s, c = np.sin(angle), np.cos(angle)
        t = 1.0 - c
        R[0, 0] = c + t * kx * kx
        R[0, 1] = t * kx * ky - s * kz
        R[0, 2] = t * kx * kz + s * ky
        R[1, 0] = t * kx * ky + s * kz
        R[1, 1] = c + t * ky * ky
        R[1, 2] = t * ky * kz - s * kx
        R[2, 0] = t * kx * kz - s * ky
        R[2, 1] = t * ky * kz + s * kx
        R[2, 2] = c + t * kz * kz
        return R

    n = position.shape[0]
    n_ft = wrenches.size
    pos = position + s_pos * z[0:n]
    if step:
        pos = np.round(pos / step) * step
    vel = velocity + s_vel * z[n: 2 * n]
    eff = effort + torque_offset + s_tau * z[2 * n: 3 * n]
    k = 3 * n
    ft = wrenches + ft_bias + z[k: k + n_ft].reshape(wrenches.shape) * ft_sigma
    k += n_ft
    acc = accel + accel_bias + accel_sigma * z[k: k + 3]
    gyr = gyro + gyro_bias + gyro_sigma * z[k + 3: k + 6]
    imu_yaw_drift += yaw_walk * sqrt_dt * z[k + 6]
    yaw = imu_yaw_drift + s_yaw * z[k + 9]
    R_imu = rotation(s_tilt * z[k + 7], s_tilt * z[k + 8], yaw) @ R_world_imu
    odom_position_drift += odom_walk * sqrt_dt * z[k + 10: k + 13]
    odom_yaw_drift += odom_yaw_walk * sqrt_dt * z[k + 13]
    c, s = np.cos(odom_yaw_drift), np.sin(odom_yaw_drift)
    R_drift = np.zeros((3, 3))
    R_drift[0, 0] = c
    R_drift[0, 1] = -s
    R_drift[1, 0] = s
    R_drift[1, 1] = c
    R_drift[2, 2] = 1.0
    odom_position = (R_drift @ base_position + odom_position_drift
                     + odom_pos * z[k + 14: k + 17])
    R_odom = (rotation(odom_tilt * z[k + 17], odom_tilt * z[k + 18], 0.0)
              @ R_drift @ R_world_base)
    lin = linear + odom_lin * z[k + 19: k + 22]
    ang = angular + odom_ang * z[k + 22: k + 25]
    out[0:n] = pos
    out[n: 2 * n] = vel
    out[2 * n: 3 * n] = eff
    k = 3 * n
    out[k: k + n_ft] = ft.reshape(n_ft)
    k += n_ft
    out[k: k + 3] = acc
    out[k + 3: k + 6] = gyr
    out[k + 6: k + 15] = R_imu.reshape(9)
    out[k + 15: k + 18] = odom_position
    out[k + 18: k + 27] = R_odom.reshape(9)
    out[k + 27: k + 30] = lin
    out[k + 30: k + 33] = ang
    return imu_yaw_drift, odom_yaw_drift


LOG3_PRECISION = float(np.finfo(float).eps) ** (1.0 / 3.0)
"""Pinocchio's ``TaylorSeriesExpansion::precision<2>()``: the angle below which ``log3``
takes its series (and ``cos θ`` within it of −1, the rotation by π)."""


@_njit
def log3_between(R_a: FloatArray, R_b: FloatArray, out: FloatArray) -> None:
    """``out`` (3,) ← ``pin.log3(R_a @ R_b.T)`` [rad]: Pinocchio's ``log3`` (its
    renormalization, the series near 0 and the axis formula near π) on the product.
    Agrees with ``pin.log3`` to rounding (tests/data/sim/test_sim_speed.py)."""
    eps = 2.220446049250313e-16
    prec = LOG3_PRECISION
    E = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            E[i, j] = R_a[i, 0] * R_b[j, 0] + R_a[i, 1] * R_b[j, 1] + R_a[i, 2] * R_b[j, 2]
    R = np.empty((3, 3))  # renormalize_rotation_matrix
    n0 = np.sqrt(E[0, 0] * E[0, 0] + E[1, 0] * E[1, 0] + E[2, 0] * E[2, 0])
    n1 = np.sqrt(E[0, 1] * E[0, 1] + E[1, 1] * E[1, 1] + E[2, 1] * E[2, 1])
    for i in range(3):
        R[i, 0] = E[i, 0] / n0
        R[i, 1] = E[i, 1] / n1
    R[0, 2] = R[1, 0] * R[2, 1] - R[2, 0] * R[1, 1]
    R[1, 2] = R[2, 0] * R[0, 1] - R[0, 0] * R[2, 1]
    R[2, 2] = R[0, 0] * R[1, 1] - R[1, 0] * R[0, 1]
    R[0, 0] = R[1, 1] * R[2, 2] - R[2, 1] * R[1, 2]
    R[1, 0] = R[2, 1] * R[0, 2] - R[0, 1] * R[2, 2]
    R[2, 0] = R[0, 1] * R[1, 2] - R[1, 1] * R[0, 2]
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    cos_value = (tr - 1.0) / 2.0
    if cos_value >= -1.0 + prec:
        acos_expansion = np.sqrt(2.0 * (1.0 - cos_value) + eps * eps)
        if tr <= 3.0 - prec:
            theta = np.arccos(cos_value) if tr >= -1.0 + prec else np.pi - acos_expansion
        else:
            theta = acos_expansion
        a0 = 0.5 * (R[2, 1] - R[1, 2])
        a1 = 0.5 * (R[0, 2] - R[2, 0])
        a2 = 0.5 * (R[1, 0] - R[0, 1])
        n2 = a0 * a0 + a1 * a1 + a2 * a2
        t = (theta / np.sin(theta) if theta >= prec
             else 1.0 + n2 / 6.0 + n2 * n2 * 3.0 / 40.0)
        out[0] = t * a0
        out[1] = t * a1
        out[2] = t * a2
        return
    v0 = 2.0 * R[0, 0] - tr + 1.0  # the rotation by about π: compute_theta_axis
    v1 = 2.0 * R[1, 1] - tr + 1.0
    v2 = 2.0 * R[2, 2] - tr + 1.0
    if v0 >= v1:
        i0, val = (0, v0) if v0 >= v2 else (2, v2)
    else:
        i0, val = (1, v1) if v1 >= v2 else (2, v2)
    i1, i2 = (i0 + 1) % 3, (i0 + 2) % 3
    s = np.sqrt(val + eps + eps * eps) * (1.0 if R[i2, i1] >= R[i1, i2] else -1.0)
    axis = np.empty(3)
    axis[i0] = s / 2.0
    axis[i1] = 1.0 / (2.0 * s) * (R[i1, i0] + R[i0, i1])
    axis[i2] = 1.0 / (2.0 * s) * (R[i2, i0] + R[i0, i2])
    w = 1.0 / (2.0 * s) * (R[i2, i1] - R[i1, i2])
    norm = np.sqrt(axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2])
    angle = 2.0 * np.arctan2(norm, w)
    for k in range(3):
        out[k] = angle * (axis[k] / norm)


@_njit
def control_step(K: FloatArray, rhs: FloatArray, A: FloatArray, b: FloatArray,
                 M_upper: FloatArray, M: FloatArray, h: FloatArray, com: FloatArray,
                 J_com: FloatArray, com_acc_drift: FloatArray, J_c: FloatArray,
                 drift_c: FloatArray, J_torso: FloatArray, torso_acc_drift: FloatArray,
                 R_world_pelvis: FloatArray, q: FloatArray, v: FloatArray,
                 R_torso_des: FloatArray, R_world_torso: FloatArray,
                 R_pelvis_des: FloatArray, z_t: float, dz_t: float,
                 ddz_t: float, rates: FloatArray, has_posture: bool, posture: FloatArray,
                 d_post: FloatArray, dd_post: FloatArray, scalars: FloatArray,
                 com_ref: FloatArray, lean: FloatArray, kj: FloatArray, q_ref_j: FloatArray,
                 posture_weight: FloatArray, w: FloatArray, H_const: FloatArray,
                 c_const: FloatArray, wrench_ext_base: FloatArray, observing: bool,
                 vdot: FloatArray, foot_wrenches: FloatArray, foot_z_rows: FloatArray,
                 foot_weight: FloatArray, foot_com: FloatArray, tau_last: FloatArray,
                 alpha: float, tau_ext_joint: FloatArray, floor_z: float, sole_z: float,
                 mass: float, max_lean: float, wrench_ext_world: FloatArray, G1: FloatArray,
                 offset: FloatArray, iterations: int, x: FloatArray, compensation: float,
                 effort_limit: FloatArray) -> FloatArray:
    """One step of ``BalanceController.torques`` after the Pinocchio calls: ``M`` (nv, nv)
    ← the mass matrix from the upper triangle of ``M_upper``; the observer (``observe``,
    when ``observing``); the KKT system (``assemble_kkt``); its solution ``x`` (nx,)
    (``solve_active_set``); returns the joint torques (n_joints,) [N·m] of
    ``ReferenceBalanceController._torques_of``, ``M_j v̇ + h_j − J_c,jᵀ f`` less
    ``compensation`` × the observed joint torques, within ``±effort_limit``. The
    arguments are those of the three kernels, but the orientation errors: ``err_torso``
    and ``err_pelvis`` are ``log3_between(R_torso_des, R_world_torso)`` and
    ``log3_between(R_pelvis_des, R_world_pelvis)``; ``R_world_pelvis`` is the observer's
    base rotation and ``q[0:3]`` its base position. A normal matrix that is not positive
    definite raises ``LinAlgError`` with ``M``, ``K``, ``rhs`` and the observer updated."""
    nv = M.shape[0]
    for i in range(nv):
        for j in range(i, nv):
            M[i, j] = M_upper[i, j]
            M[j, i] = M_upper[i, j]
    err_torso = np.empty(3)
    err_pelvis = np.empty(3)
    log3_between(R_torso_des, R_world_torso, err_torso)
    log3_between(R_pelvis_des, R_world_pelvis, err_pelvis)
    if observing:
        observe(M, h, J_c, vdot, foot_wrenches, foot_z_rows, foot_weight, foot_com,
                tau_last, alpha, wrench_ext_base, tau_ext_joint, R_world_pelvis, com,
                np.ascontiguousarray(q[0:3]), floor_z, sole_z, mass, max_lean, lean,
                wrench_ext_world)
    assemble_kkt(K, rhs, A, b, M, h, com, J_com, com_acc_drift, J_c, drift_c, J_torso,
                 torso_acc_drift, R_world_pelvis, q, v, err_torso, err_pelvis, z_t, dz_t,
                 ddz_t, rates, has_posture, posture, d_post, dd_post, scalars, com_ref, lean,
                 kj, q_ref_j, posture_weight, w, H_const, c_const, wrench_ext_base)
    nx = x.shape[0]
    solve_active_set(K, rhs, nx, nv, G1, offset, iterations, x)
    f = np.ascontiguousarray(x[nv:])
    tau = (np.ascontiguousarray(M[6:]) @ np.ascontiguousarray(x[:nv]) + h[6:]
           - np.ascontiguousarray(J_c[:, 6:].T) @ f - compensation * tau_ext_joint)
    return np.minimum(np.maximum(tau, -effort_limit), effort_limit)
