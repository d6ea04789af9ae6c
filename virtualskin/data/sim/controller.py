"""A compliant whole-body balancing controller: weighted inverse dynamics with two 6-D foot contacts.

Per control step it solves one small equality-constrained weighted least-squares problem over
``x = [v̇ (nv), f (6 per foot)]`` (Pinocchio velocity convention, foot wrenches in the foot
frames about their origins):

- equalities: the floating-base rows of the equation of motion,
  ``M_b v̇ + h_b = Σ J_c,bᵀ f + ŵ_ext``, and fixed feet, ``J_c v̇ + J̇_c v = −D_foot J_c v``;
- weighted tasks: CoM (x, y) as an impedance in N/m about a reference that the lean moves,
  pelvis height and orientation, torso orientation, a joint posture impedance in N·m/rad
  (accelerations scaled by the inverse diagonal of M, so that the stiffness a joint shows to
  a push on its link is the stated one), and a regularization of the foot wrenches towards an
  even split;
- contact wrench limits (unilateral normal force, a friction pyramid with a safety margin,
  the centre of pressure inside the sole with a margin, yaw torque): a primal active set that
  turns the violated limits into equalities and re-solves, at most ``ACTIVE_SET_ITERATIONS``
  times.

The torques are the actuated rows of the equation of motion, ``τ = M_j v̇ + h_j − J_c,jᵀ f``,
minus a fraction of the observed external joint torques, clipped to the URDF effort limits.

A disturbance observer (``_observe``) closes the loop on what the model does not know — a
push, the mass mismatch, a payload: its base rows enter the next solve so the feet carry the
external wrench, and they shift the CoM reference so that the robot leans against it (the
lean), which is what keeps a 33 kg robot with 17 cm feet standing under 25 N on its head.

The controller uses the nominal (URDF) model of the robot, the true simulated state and the
noise-free ankle wrenches (see docs/simulate.md): its feedback is not what the estimator is
graded on, the logged sensors are.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin

from virtualskin.data.sim.kernel import control_step, solve_active_set
from virtualskin.models.conventions import FloatArray, symmetrized_from_upper

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel

ACTIVE_SET_ITERATIONS = 4

# Nominal stance of the G1 (radians), by joint name; joints not listed are at zero.
G1_STANCE: dict[str, float] = {
    "left_hip_pitch_joint": -0.25, "left_knee_joint": 0.5, "left_ankle_pitch_joint": -0.25,
    "right_hip_pitch_joint": -0.25, "right_knee_joint": 0.5, "right_ankle_pitch_joint": -0.25,
    "left_shoulder_pitch_joint": 0.25, "left_shoulder_roll_joint": 0.3,
    "left_elbow_joint": 0.9,
    "right_shoulder_pitch_joint": 0.25, "right_shoulder_roll_joint": -0.3,
    "right_elbow_joint": 0.9,
}


@dataclass(frozen=True)
class ControllerGains:
    """Task weights and impedances of the balancing controller (defaults: docs/simulate.md).

    Stiffnesses are physical where the unit says so: ``com_stiffness`` [N/m] on the CoM in
    the horizontal plane, ``joint_stiffness_*`` [N·m/rad] per joint group; the other tasks are
    PD laws on accelerations (``*_kp`` [1/s²], damping ratio ``damping_ratio``).
    """

    com_stiffness: float = 2500.0
    com_weight: float = 10.0
    pelvis_height_kp: float = 150.0
    pelvis_height_weight: float = 10.0
    pelvis_orientation_kp: float = 400.0
    pelvis_orientation_weight: float = 10.0
    torso_orientation_kp: float = 800.0
    torso_orientation_weight: float = 5.0
    joint_stiffness_waist: float = 150.0
    joint_stiffness_arm: float = 40.0
    joint_stiffness_wrist: float = 8.0
    joint_stiffness_leg: float = 100.0
    posture_weight: float = 1.0
    leg_posture_weight: float = 1e-3
    damping_ratio: float = 1.0
    foot_damping: float = 30.0
    force_weight: float = 1e-4
    base_regularization: float = 1e-6
    friction: float = 0.5
    cop_margin: float = 0.007
    min_normal_force: float = 10.0
    yaw_torque_coefficient: float = 0.02
    sole_box: tuple[float, float, float, float, float] = (-0.05, 0.12, -0.03, 0.03, -0.035)
    """Sole ``(x_min, x_max, y_min, y_max, z)`` in the foot frame [m] (G1: its contact spheres)."""
    observer_hz: float = 10.0
    """Cut-off [Hz] of the low-pass filter on the external-wrench observer."""
    joint_disturbance_compensation: float = 0.75
    """Fraction of the observed external joint torques the controller cancels: 1 would make
    every joint rigid against a push (the feet still carry it), 0 leaves the light upper
    links to the task impedances alone (a 25 N push on the head then bends the waist past
    its limit). In between, each link yields by that remaining fraction."""
    max_lean: float = 0.08
    """Largest horizontal shift [m] of the CoM reference by the lean strategy."""


@dataclass(frozen=True)
class Targets:
    """Time-varying references (offsets from the stance captured at reset) with derivatives.

    ``pelvis_z`` [m], ``pelvis_rpy``/``torso_rpy`` [rad] (roll, pitch, yaw about world axes,
    small-angle offsets from the initial orientation), ``posture`` ``(n_joints,)`` [rad];
    each with its first and second time derivative (``d_``, ``dd_``).
    """

    pelvis_z: float = 0.0
    d_pelvis_z: float = 0.0
    dd_pelvis_z: float = 0.0
    pelvis_rpy: FloatArray = field(default_factory=lambda: np.zeros(3))
    d_pelvis_rpy: FloatArray = field(default_factory=lambda: np.zeros(3))
    dd_pelvis_rpy: FloatArray = field(default_factory=lambda: np.zeros(3))
    torso_rpy: FloatArray = field(default_factory=lambda: np.zeros(3))
    d_torso_rpy: FloatArray = field(default_factory=lambda: np.zeros(3))
    dd_torso_rpy: FloatArray = field(default_factory=lambda: np.zeros(3))
    posture: FloatArray | None = None
    d_posture: FloatArray | None = None
    dd_posture: FloatArray | None = None


def stance_configuration(robot: RobotModel, stance: dict[str, float] | None = None,
                         sole_box: tuple[float, ...] | None = None) -> FloatArray:
    """Pinocchio ``q`` ``(nq,)`` of the nominal stance: soles flat on the floor (z = 0), CoM centred.

    ``stance``: joint name → angle [rad]; defaults to ``G1_STANCE`` (names absent from the
    robot are ignored). ``sole_box``: ``(x_min, x_max, y_min, y_max, z)`` in the foot frame
    [m]. The ankle and hip pitch angles are shifted by opposite amounts (legs tilted, pelvis
    kept upright) until the CoM is above the middle of the soles; then the base is placed so
    that the soles touch the floor.
    """
    stance = G1_STANCE if stance is None else stance
    x0, x1, _, _, sole_z = GAINS_DEFAULT.sole_box if sole_box is None else sole_box
    model = robot.model
    data = model.createData()
    names = list(robot.joint_names)

    def configuration(tilt: float) -> FloatArray:
        q = robot.neutral_q()
        for i, name in enumerate(names):
            q[7 + i] = stance.get(name, 0.0)
            if name.endswith("ankle_pitch_joint"):
                q[7 + i] += tilt
            elif name.endswith("hip_pitch_joint"):
                q[7 + i] -= tilt
        pin.framesForwardKinematics(model, data, q)
        heights = [data.oMf[fid].act(np.array([0.0, 0.0, sole_z]))[2]
                   for fid in robot.contact_frame_ids]
        q[2] -= min(heights)
        return q

    def com_offset(tilt: float) -> float:
        q = configuration(tilt)
        com = pin.centerOfMass(model, data, q)
        pin.framesForwardKinematics(model, data, q)
        centre = np.mean([data.oMf[fid].act(np.array([(x0 + x1) / 2, 0.0, sole_z]))[0]
                          for fid in robot.contact_frame_ids])
        return float(com[0] - centre)

    tilt, previous, f_prev = 0.0, 0.05, com_offset(0.05)
    for _ in range(8):  # secant iterations on the tilt [rad]
        f_now = com_offset(tilt)
        if abs(f_now) < 1e-5 or f_now == f_prev:
            break
        tilt, previous, f_prev = tilt - f_now * (tilt - previous) / (f_now - f_prev), tilt, f_now
    return configuration(float(np.clip(tilt, -0.3, 0.3)))


GAINS_DEFAULT = ControllerGains()


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """Cross product of two 3-vectors (``np.cross`` costs ~50 µs of argument handling)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def _rpy_to_matrix(rpy: FloatArray) -> FloatArray:
    return np.asarray(pin.rpy.rpyToMatrix(float(rpy[0]), float(rpy[1]), float(rpy[2])))


def _joint_group(name: str) -> str:
    if "wrist" in name:
        return "wrist"
    if "shoulder" in name or "elbow" in name:
        return "arm"
    if "waist" in name or "torso" in name:
        return "waist"
    return "leg"


class ReferenceBalanceController:
    """Weighted whole-body inverse dynamics for a floating-base robot standing on two feet.

    The plain numpy implementation, kept as the reference that ``BalanceController`` (the
    one the simulator runs) is tested against: torques agree to 1e-9 N·m.

    ``robot``: the nominal model (the URDF); ``gains``: see ``ControllerGains``;
    ``torso_link``: link whose orientation is a task (G1: ``torso_link``).
    Call ``reset(q, v)`` once in the initial stance, then ``torques(q, v, targets)`` per step.
    """

    def __init__(self, robot: RobotModel, gains: ControllerGains | None = None,
                 torso_link: str = "torso_link") -> None:
        self.robot = robot
        self.gains = gains or ControllerGains()
        self.model = robot.model
        self.data = robot.model.createData()
        self.nv = robot.nv
        self.nj = robot.nv - 6
        self.foot_frames = robot.contact_frame_ids
        if len(self.foot_frames) != 2:
            raise ValueError(f"{robot.name}: the balancing controller needs two foot contacts")
        self.torso_frame = robot.frame_id(torso_link)
        self.nf = 6 * len(self.foot_frames)
        self.nx = self.nv + self.nf
        self.mass = robot.mass
        self.effort_limit = np.asarray(robot.model.effortLimit[6:], dtype=float).copy()
        self.effort_limit[self.effort_limit <= 0] = np.inf
        g = self.gains
        groups = [_joint_group(n) for n in robot.joint_names]
        stiffness = {"wrist": g.joint_stiffness_wrist, "arm": g.joint_stiffness_arm,
                     "waist": g.joint_stiffness_waist, "leg": g.joint_stiffness_leg}
        self.joint_stiffness = np.array([stiffness[k] for k in groups])
        self.posture_weight = np.array([g.leg_posture_weight if k == "leg" else g.posture_weight
                                        for k in groups])
        self._constraint_rows = self._wrench_limit_rows()
        self._limit_offset = np.zeros(self._constraint_rows.shape[0])
        self._limit_offset[0] = self.gains.min_normal_force  # −fz + f_min ≤ 0
        self._zero_v = np.zeros(self.nv)
        self._zero3 = np.zeros(3)
        self._zero_j = np.zeros(self.nj)
        self._constant_terms()
        # Mass [kg] and CoM (foot frame) [m] of each foot body, below the ankle F/T sensor.
        self.foot_mass = []
        self.foot_com = []
        for fid in self.foot_frames:
            frame = robot.model.frames[fid]
            inertia = robot.model.inertias[frame.parentJoint]
            self.foot_mass.append(float(inertia.mass))
            self.foot_com.append(np.asarray(frame.placement.actInv(inertia.lever), dtype=float))
        self.q_ref = robot.neutral_q()
        self.reference_set = False

    # ------------------------------------------------------------------ set-up
    def _wrench_limit_rows(self) -> FloatArray:
        """Rows ``G`` (k, 6) with ``G w ≤ 0`` for one foot wrench ``w = [f, τ]`` (foot frame)."""
        g = self.gains
        x0, x1, y0, y1, z = g.sole_box
        m = g.cop_margin
        mu = g.friction
        rows = [
            [0, 0, -1, 0, 0, 0],  # fz ≥ 0 (the minimum is added as an offset)
            [1, 0, -mu, 0, 0, 0], [-1, 0, -mu, 0, 0, 0],
            [0, 1, -mu, 0, 0, 0], [0, -1, -mu, 0, 0, 0],
            # CoP x = (z fx − τy) / fz within [x0 + m, x1 − m]
            [z, 0, -(x1 - m), 0, -1, 0], [-z, 0, (x0 + m), 0, 1, 0],
            # CoP y = (τx + z fy) / fz within [y0 + m, y1 − m]
            [0, z, -(y1 - m), 1, 0, 0], [0, -z, (y0 + m), -1, 0, 0],
            [0, 0, -g.yaw_torque_coefficient, 0, 0, 1], [0, 0, -g.yaw_torque_coefficient, 0, 0, -1],
        ]
        return np.array(rows, dtype=float)

    def reset(self, q: FloatArray, stance_q: FloatArray | None = None) -> None:
        """Capture the references: feet, CoM, pelvis height/orientation, torso orientation, posture.

        ``q``: current configuration; ``stance_q``: posture reference (default ``q``).
        """
        q = np.asarray(q, dtype=float)
        self.q_ref = np.array(q if stance_q is None else stance_q, dtype=float)
        data = self.data
        pin.framesForwardKinematics(self.model, data, q)
        self.com_ref = np.array(pin.centerOfMass(self.model, data, q), copy=True)
        self.pelvis_z_ref = float(q[2])
        self.R_world_pelvis_ref = np.array(pin.Quaternion(q[6], q[3], q[4], q[5]).matrix())
        self.R_world_torso_ref = np.array(data.oMf[self.torso_frame].rotation, copy=True)
        self.foot_ref = [data.oMf[f].copy() for f in self.foot_frames]
        self.lean = np.zeros(2)
        self.wrench_ext_base = np.zeros(6)
        self.wrench_ext_world = np.zeros(6)
        self.tau_ext_joint = np.zeros(self.nj)
        self._tau_last = np.zeros(self.nj)
        self.reference_set = True

    # ------------------------------------------------------------------ per step
    def _constant_terms(self) -> None:
        """The parts of the normal equations and of the KKT matrix that never change."""
        g, nv, nx, nf = self.gains, self.nv, self.nx, self.nf
        H = np.zeros((nx, nx))
        idx = np.arange(6, nv)
        H[idx, idx] = self.posture_weight
        H[np.arange(6), np.arange(6)] = g.base_regularization
        H[np.arange(3, 6), np.arange(3, 6)] += g.pelvis_orientation_weight
        fidx = np.arange(nv, nx)
        H[fidx, fidx] = g.force_weight
        self._H_const = H
        c = np.zeros(nx)
        c[nv + 2::6] = g.force_weight * self.mass * 9.81 / len(self.foot_frames)
        self._c_const = c
        self._w_var = np.array([g.com_weight, g.com_weight, g.pelvis_height_weight,
                                g.torso_orientation_weight, g.torso_orientation_weight,
                                g.torso_orientation_weight])
        self._A_var = np.zeros((6, nx))
        self._b_var = np.zeros(6)
        self._K = np.zeros((nx + 6 + nf, nx + 6 + nf))
        self._rhs = np.zeros(nx + 6 + nf)
        self._J_c = np.empty((nf, nv))
        self._drift_c = np.empty(nf)
        self._kd = {name: 2.0 * g.damping_ratio * np.sqrt(kp) for name, kp in (
            ("height", g.pelvis_height_kp), ("pelvis", g.pelvis_orientation_kp),
            ("torso", g.torso_orientation_kp))}
        self._d_com = 2.0 * g.damping_ratio * np.sqrt(g.com_stiffness * self.mass)

    def _frame_rows(self, q: FloatArray, M: FloatArray, h: FloatArray,
                    vdot: FloatArray | None, foot_wrenches: FloatArray | None, dt: float
                    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """On the placements of this step: the feet's Jacobians and drifts into ``_J_c``,
        ``_drift_c`` (LOCAL), the observer's update (with ``vdot`` and ``foot_wrenches``),
        and the torso's angular Jacobian (3, nv) and drift (3,) (LOCAL_WORLD_ALIGNED), its
        rotation and the pelvis's (3, 3)."""
        model, data = self.model, self.data
        LOCAL = pin.ReferenceFrame.LOCAL
        LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        J_c = self._J_c
        drift_c = self._drift_c
        for k, fid in enumerate(self.foot_frames):
            J_c[6 * k: 6 * k + 6] = pin.getFrameJacobian(model, data, fid, LOCAL)
            drift_c[6 * k: 6 * k + 6] = pin.getFrameAcceleration(model, data, fid, LOCAL).vector
        if vdot is not None and foot_wrenches is not None:
            self._observe(q, M, h, J_c, vdot, foot_wrenches, dt)
        J_torso = pin.getFrameJacobian(model, data, self.torso_frame, LWA)[3:6]
        torso_acc_drift = pin.getFrameAcceleration(model, data, self.torso_frame, LWA).angular
        return J_torso, torso_acc_drift, data.oMf[self.torso_frame].rotation, data.oMi[1].rotation

    def torques(self, q: FloatArray, v: FloatArray, targets: Targets | None = None,
                vdot: FloatArray | None = None, foot_wrenches: FloatArray | None = None,
                dt: float = 0.001) -> tuple[FloatArray, FloatArray]:
        """Joint torques ``(n_joints,)`` [N·m] and planned foot wrenches ``(2, 6)`` (foot frames).

        ``q`` ``(nq,)``, ``v`` ``(nv,)``: Pinocchio state the controller believes.
        ``targets``: references at this instant (``None``: hold the stance).
        ``vdot`` ``(nv,)``: the last measured acceleration and ``foot_wrenches`` ``(2, 6)``:
        the foot F/T readings (wrench of each foot on the leg, foot frame, about its origin);
        with both, the external-wrench observer runs (see ``_observe``). ``dt``: control
        period [s] (the observer's filter).
        """
        if not self.reference_set:
            raise RuntimeError(f"{type(self).__name__}.reset must be called before torques")
        model, data, g = self.model, self.data, self.gains
        nv, nx = self.nv, self.nx
        pin.computeAllTerms(model, data, q, v)
        M = symmetrized_from_upper(data.M)
        h = data.nle.copy()
        com = data.com[0].copy()
        J_com = data.Jcom.copy()
        # Drift terms J̇ v: kinematics again with zero acceleration.
        zero = self._zero_v
        pin.forwardKinematics(model, data, q, v, zero)
        pin.updateFramePlacements(model, data)
        pin.centerOfMass(model, data, q, v, zero, False)
        com_acc_drift = data.acom[0]
        J_c, drift_c = self._J_c, self._drift_c
        J_torso, torso_acc_drift, R_world_torso, R_world_pelvis = self._frame_rows(
            q, M, h, vdot, foot_wrenches, dt)
        w_base = v[3:6]

        A, b = self._A_var, self._b_var
        # CoM (x, y): impedance in N/m about the reference moved by the lean.
        A[0:2, :nv] = J_com[0:2]
        com_vel = J_com[0:2] @ v
        b[0:2] = ((g.com_stiffness * (self.com_ref[0:2] + self.lean - com[0:2])
                   - self._d_com * com_vel) / self.mass - com_acc_drift[0:2])
        # Pelvis height (world z of the base origin).
        vel_world_z = R_world_pelvis[2] @ v[0:3]
        A[2, 0:3] = R_world_pelvis[2]
        drift_z = R_world_pelvis[2] @ _cross(w_base, v[0:3])
        if targets is None:
            z_t = dz_t = ddz_t = 0.0
            R_pelvis_des = self.R_world_pelvis_ref
            R_torso_des = self.R_world_torso_ref
            w_p_t = a_p_t = w_t_t = a_t_t = self._zero3
        else:
            z_t, dz_t, ddz_t = targets.pelvis_z, targets.d_pelvis_z, targets.dd_pelvis_z
            R_pelvis_des = _rpy_to_matrix(targets.pelvis_rpy) @ self.R_world_pelvis_ref
            R_torso_des = _rpy_to_matrix(targets.torso_rpy) @ self.R_world_torso_ref
            w_p_t, a_p_t = targets.d_pelvis_rpy, targets.dd_pelvis_rpy
            w_t_t, a_t_t = targets.d_torso_rpy, targets.dd_torso_rpy
        kd = self._kd
        b[2] = (ddz_t + g.pelvis_height_kp * (self.pelvis_z_ref + z_t - q[2])
                + kd["height"] * (dz_t - vel_world_z) - drift_z)
        # Torso orientation (world-aligned angular acceleration).
        A[3:6, :nv] = J_torso
        err = pin.log3(R_torso_des @ R_world_torso.T)
        b[3:6] = (a_t_t + g.torso_orientation_kp * err
                  + kd["torso"] * (w_t_t - J_torso @ v) - torso_acc_drift)
        # Pelvis orientation (angular acceleration in the base frame = v̇[3:6]).
        err = pin.log3(R_pelvis_des @ R_world_pelvis.T)
        a_pelvis = R_world_pelvis.T @ (a_p_t + g.pelvis_orientation_kp * err
                                       + kd["pelvis"] * (w_p_t - R_world_pelvis @ w_base))
        # Posture impedance: stiffness in N·m/rad through the diagonal of M.
        diagM = M.diagonal()[6:]
        kj = self.joint_stiffness
        dj = 2.0 * g.damping_ratio * np.sqrt(kj * diagM)
        if targets is None or targets.posture is None:
            a_post = (kj * (self.q_ref[7:] - q[7:]) - dj * v[6:]) / diagM
        else:
            d_post = self._zero_j if targets.d_posture is None else targets.d_posture
            dd_post = self._zero_j if targets.dd_posture is None else targets.dd_posture
            e_post = self.q_ref[7:] + targets.posture - q[7:]
            a_post = dd_post + (kj * e_post + dj * (d_post - v[6:])) / diagM

        w = self._w_var
        H = self._H_const + (A.T * w) @ A
        c = self._c_const + A.T @ (w * b)
        c[3:6] += g.pelvis_orientation_weight * a_pelvis
        c[6:nv] += self.posture_weight * a_post

        # KKT system: equalities are the floating-base rows and the fixed feet.
        K, rhs = self._K, self._rhs
        K[:nx, :nx] = H
        K[nx: nx + 6, :nv] = M[0:6]
        K[nx: nx + 6, nv:nx] = -J_c[:, 0:6].T
        K[nx + 6:, :nv] = J_c
        K[:nx, nx:] = K[nx:, :nx].T
        rhs[:nx] = c
        rhs[nx: nx + 6] = -h[0:6] + self.wrench_ext_base
        rhs[nx + 6:] = -drift_c - g.foot_damping * (J_c @ v)
        return self._torques_of(self._solve(K, rhs), M, h, J_c)

    def _torques_of(self, x: FloatArray, M: FloatArray, h: FloatArray, J_c: FloatArray
                    ) -> tuple[FloatArray, FloatArray]:
        """The joint torques (n_joints,) [N·m], within the effort limits, and the foot
        wrenches (2, 6) of the KKT solution ``x`` = (v̇ planned, foot wrenches)."""
        vdot_plan = x[:self.nv]
        f = x[self.nv:]
        tau = (M[6:] @ vdot_plan + h[6:] - J_c[:, 6:].T @ f
               - self.gains.joint_disturbance_compensation * self.tau_ext_joint)
        tau = np.minimum(np.maximum(tau, -self.effort_limit), self.effort_limit)
        self._tau_last = tau
        return tau, f.reshape(-1, 6)

    def _observe(self, q: FloatArray, M: FloatArray, h: FloatArray, J_c: FloatArray,
                 vdot: FloatArray, foot_wrenches: FloatArray, dt: float) -> None:
        """External-wrench observer from the floating-base rows, and the lean it calls for.

        The equation of motion with the measured acceleration, the applied torques and the
        ground wrenches (F/T readings plus the weight of the foot below each sensor) leaves
        the external generalized force ``M v̇ + h − Sᵀτ − J_cᵀ f``, low-passed at
        ``observer_hz``. Its base rows (the external wrench on the base, base frame, about
        its origin) enter the base rows of the next solve, so that the contact forces carry
        a sustained push; the CoM reference then moves so that the centre of pressure the
        push calls for stays at the nominal one: ``lean``. A fraction
        ``joint_disturbance_compensation`` of its joint rows is cancelled in the torques.
        """
        g = self.gains
        data = self.data
        f_ground = np.empty(self.nf)
        for k, fid in enumerate(self.foot_frames):
            R_world_foot = data.oMf[fid].rotation
            weight_foot = R_world_foot.T @ np.array([0.0, 0.0, 9.81 * self.foot_mass[k]])
            f_ground[6 * k: 6 * k + 3] = foot_wrenches[k, 0:3] + weight_foot
            f_ground[6 * k + 3: 6 * k + 6] = (foot_wrenches[k, 3:6]
                                               + _cross(self.foot_com[k], weight_foot))
        residual = M @ vdot + h - J_c.T @ f_ground
        residual[6:] -= self._tau_last
        alpha = min(1.0, 2.0 * np.pi * g.observer_hz * dt)
        self.wrench_ext_base += alpha * (residual[0:6] - self.wrench_ext_base)
        self.tau_ext_joint += alpha * (residual[6:] - self.tau_ext_joint)
        R_world_base = data.oMi[1].rotation
        force = R_world_base @ self.wrench_ext_base[0:3]
        com = data.com[0]
        moment_com = (R_world_base @ self.wrench_ext_base[3:6]
                      + _cross(q[0:3] - com, force))
        self.wrench_ext_world = np.concatenate([force, moment_com])
        floor_z = 0.5 * (data.oMf[self.foot_frames[0]].translation[2]
                         + data.oMf[self.foot_frames[1]].translation[2])
        height = com[2] - floor_z - g.sole_box[4]
        support = self.mass * 9.81 - force[2]
        if support < 0.3 * self.mass * 9.81:
            return
        shift = np.array([moment_com[1] + height * force[0], -moment_com[0] + height * force[1]])
        lean = -shift / support
        self.lean = np.minimum(np.maximum(lean, -g.max_lean), g.max_lean)

    def _solve(self, K: FloatArray, rhs: FloatArray) -> FloatArray:
        """Solve the KKT system; while wrench limits are violated, add the worst violated
        limit of each foot as an equality and solve again (a primal active set)."""
        nv, nx = self.nv, self.nx
        G1 = self._constraint_rows
        offset = self._limit_offset
        x = np.linalg.solve(K, rhs)[:nx]
        active: list[tuple[int, int]] = []
        for _ in range(ACTIVE_SET_ITERATIONS):
            violation = x[nv:].reshape(-1, 6) @ G1.T + offset  # (feet, rows)
            added = False
            for foot in range(violation.shape[0]):
                row = int(np.argmax(violation[foot]))
                if violation[foot, row] > 1e-6 and (foot, row) not in active:
                    active.append((foot, row))
                    added = True
            if not added:
                break
            n = K.shape[0]
            Ka = np.zeros((n + len(active), n + len(active)))
            Ka[:n, :n] = K
            ra = np.concatenate([rhs, np.zeros(len(active))])
            for i, (foot, row) in enumerate(active):
                Ka[n + i, nv + 6 * foot: nv + 6 * foot + 6] = G1[row]
                Ka[nv + 6 * foot: nv + 6 * foot + 6, n + i] = G1[row]
                ra[n + i] = -offset[row]
            try:
                x = np.linalg.solve(Ka, ra)[:nx]
            except np.linalg.LinAlgError:
                x = np.asarray(np.linalg.lstsq(Ka, ra, rcond=None)[0][:nx], dtype=float)
        return np.asarray(x, dtype=float)


class BalanceController(ReferenceBalanceController):
    """The balancing controller the simulator runs: ``ReferenceBalanceController``'s control
    law and arithmetic with less Python and numpy overhead per step.

    Python makes the Pinocchio calls and reads their results; everything after them (the
    mass matrix mirrored, the orientation errors' ``log3``, the observer, the KKT assembly,
    its structured solve, the torques) is one compiled call, ``kernel.control_step``. The torques equal the
    reference's to 1e-9 N·m (tests/data/sim/test_sim_speed.py; the solve is not the
    reference's LU, docs/simulate.md states the rule).
    """

    def torques(self, q: FloatArray, v: FloatArray, targets: Targets | None = None,
                vdot: FloatArray | None = None, foot_wrenches: FloatArray | None = None,
                dt: float = 0.001) -> tuple[FloatArray, FloatArray]:
        """Joint torques ``(n_joints,)`` [N·m] and planned foot wrenches ``(2, 6)`` (foot
        frames): ``ReferenceBalanceController.torques``, the same arguments and law."""
        if not self.reference_set:
            raise RuntimeError(f"{type(self).__name__}.reset must be called before torques")
        model, data = self.model, self.data
        pin.computeAllTerms(model, data, q, v)
        # computeAllTerms left the joint accelerations of v̇ = 0 in data.a (the drift), the
        # same numbers forwardKinematics(q, v, 0) computes: the CoM drift from them
        pin.updateFramePlacements(model, data)
        pin.centerOfMass(model, data, pin.KinematicLevel.ACCELERATION, False)
        M, h = self._M, data.nle
        J_c = self._J_c
        # the observer runs inside control_step, on the mass matrix it mirrors
        J_torso, torso_acc_drift, R_world_torso, R_world_pelvis = self._frame_rows(
            q, M, h, None, None, dt)
        observing = vdot is not None and foot_wrenches is not None
        rows = self._foot_z_rows
        floor_z = 0.0
        if observing:
            heights = []
            for k, fid in enumerate(self.foot_frames):
                placement = data.oMf[fid]
                rows[k] = placement.rotation[2]
                heights.append(float(placement.translation[2]))
            floor_z = 0.5 * (heights[0] + heights[1])
            if self.wrench_ext_world.shape != (6,):
                self.wrench_ext_world = np.zeros(6)

        if targets is None:
            z_t = dz_t = ddz_t = 0.0
            R_pelvis_des = self.R_world_pelvis_ref
            R_torso_des = self.R_world_torso_ref
            rates = self._zero_rates
            posture, d_post, dd_post, has_posture = (self._zero_j, self._zero_j,
                                                     self._zero_j, False)
        else:
            z_t, dz_t, ddz_t = targets.pelvis_z, targets.d_pelvis_z, targets.dd_pelvis_z
            R_pelvis_des = _rpy_to_matrix(targets.pelvis_rpy) @ self.R_world_pelvis_ref
            R_torso_des = _rpy_to_matrix(targets.torso_rpy) @ self.R_world_torso_ref
            rates = np.array([targets.d_pelvis_rpy, targets.dd_pelvis_rpy,
                              targets.d_torso_rpy, targets.dd_torso_rpy], dtype=float)
            has_posture = targets.posture is not None
            posture = self._zero_j if targets.posture is None else targets.posture
            d_post = self._zero_j if targets.d_posture is None else targets.d_posture
            dd_post = self._zero_j if targets.dd_posture is None else targets.dd_posture
        K, rhs, g = self._K, self._rhs, self.gains
        alpha = min(1.0, 2.0 * np.pi * g.observer_hz * dt)
        try:
            tau = self._control_step(
                K, rhs, self._A_var, self._b_var, data.M, M, h, data.com[0], data.Jcom.copy(),
                data.acom[0], J_c, self._drift_c, J_torso, torso_acc_drift, R_world_pelvis,
                q, v, R_torso_des, R_world_torso, R_pelvis_des, float(z_t), float(dz_t),
                float(ddz_t), rates,
                has_posture, np.asarray(posture, dtype=float), np.asarray(d_post, dtype=float),
                np.asarray(dd_post, dtype=float), self._kernel_scalars, self._com_ref_xy,
                self.lean, self.joint_stiffness, self._q_ref_j, self.posture_weight,
                self._w_var, self._H_const, self._c_const, self.wrench_ext_base, observing,
                self._zero_v if vdot is None else vdot,
                self._zero_feet if foot_wrenches is None
                else np.ascontiguousarray(foot_wrenches, dtype=float),
                rows, self._foot_weight, self._foot_com_array, self._tau_last, float(alpha),
                self.tau_ext_joint, floor_z, float(g.sole_box[4]), float(self.mass),
                float(g.max_lean), self.wrench_ext_world, self._constraint_rows,
                self._limit_offset, ACTIVE_SET_ITERATIONS, self._x,
                float(g.joint_disturbance_compensation), self.effort_limit)
        except np.linalg.LinAlgError:
            # the normal matrix is not positive definite: the reference's solve
            return self._torques_of(ReferenceBalanceController._solve(self, K, rhs), M,
                                    h.copy(), J_c)
        self._tau_last = tau
        return tau, self._x[self.nv:].reshape(-1, 6).copy()

    def _constant_terms(self) -> None:
        """The reference's constant terms, and the buffers of ``torques``."""
        super()._constant_terms()
        self._zero_rates = np.zeros((4, 3))
        self._foot_z_rows = np.empty((len(self.foot_frames), 3))
        self._zero_feet = np.zeros((len(self.foot_frames), 6))
        self._M = np.empty((self.nv, self.nv))
        self._x = np.empty(self.nx)

    def reset(self, q: FloatArray, stance_q: FloatArray | None = None) -> None:
        """``ReferenceBalanceController.reset``, and the references as ``assemble_kkt``
        takes them."""
        super().reset(q, stance_q)
        self._control_step = control_step.compiled  # the dispatcher itself (numba loaded)
        g, kd = self.gains, self._kd
        self._kernel_scalars = np.array([
            g.com_stiffness, self._d_com, self.mass, g.pelvis_height_kp, kd["height"],
            self.pelvis_z_ref, g.torso_orientation_kp, kd["torso"], g.pelvis_orientation_kp,
            kd["pelvis"], 2.0 * g.damping_ratio, g.pelvis_orientation_weight,
            g.foot_damping], dtype=float)
        self._com_ref_xy = np.ascontiguousarray(self.com_ref[0:2])
        self._foot_weight = np.array([9.81 * m for m in self.foot_mass])
        self._foot_com_array = np.array(self.foot_com, dtype=float).reshape(-1, 3)
        self._q_ref_j = np.ascontiguousarray(self.q_ref[7:])

    def _solve(self, K: FloatArray, rhs: FloatArray) -> FloatArray:
        """The reference's ``_solve`` (the same systems, the same active set) by block
        elimination (``kernel.solve_active_set``); the reference's own solve where the
        normal matrix is not positive definite or a Schur complement is singular."""
        x = self._x
        try:
            solve_active_set(K, rhs, self.nx, self.nv, self._constraint_rows,
                             self._limit_offset, ACTIVE_SET_ITERATIONS, x)
        except np.linalg.LinAlgError:
            return super()._solve(K, rhs)
        return x.copy()


@dataclass(frozen=True)
class TrackerGains:
    """Gains of the joint-space tracking controller of a robot with a welded base.

    ``frequency_hz``: natural frequency of the computed-torque loop (critically damped,
    ``damping_ratio``); ``stiffness_*`` [N·m/rad] per joint group: an extra PD in torque
    terms, so that dry friction (unknown to the nominal model) leaves a small lag
    (``coulomb / stiffness``) even on the lightest joints.
    """

    frequency_hz: float = 4.0
    damping_ratio: float = 1.0
    stiffness_leg: float = 300.0
    stiffness_waist: float = 200.0
    stiffness_arm: float = 60.0
    stiffness_wrist: float = 20.0


class JointTracker:
    """Computed-torque joint tracking for a robot whose base is welded (no balance to keep).

    ``τ = RNEA(q, v, q̈_ref + kp e + kd ė)`` on the joint rows of the nominal model with the
    base at rest (exact fixed-base inverse dynamics), plus ``k_j e + d_j ė`` per joint
    (``TrackerGains``), clipped to the URDF effort limits. The same call signature as
    ``BalanceController``: ``reset(q)``, then ``torques(q, v, targets)`` (posture targets
    only; the other references and the foot arguments are ignored).
    """

    def __init__(self, robot: RobotModel, gains: TrackerGains | None = None) -> None:
        self.robot = robot
        self.gains = gains or TrackerGains()
        self.model = robot.model
        self.data = robot.model.createData()
        self.nj = robot.nv - 6
        g = self.gains
        stiffness = {"wrist": g.stiffness_wrist, "arm": g.stiffness_arm,
                     "waist": g.stiffness_waist, "leg": g.stiffness_leg}
        self.stiffness = np.array([stiffness[_joint_group(n)] for n in robot.joint_names])
        w = 2.0 * np.pi * g.frequency_hz
        self.kp = w * w
        self.kd = 2.0 * g.damping_ratio * w
        self.effort_limit = np.asarray(robot.model.effortLimit[6:], dtype=float).copy()
        self.effort_limit[self.effort_limit <= 0] = np.inf
        self.q_ref = robot.neutral_q()
        self.damping = np.zeros(self.nj)
        self.reference_set = False

    def reset(self, q: FloatArray, stance_q: FloatArray | None = None) -> None:
        """Capture the posture reference (default ``q``) and the per-joint damping."""
        q = np.asarray(q, dtype=float)
        self.q_ref = np.array(q if stance_q is None else stance_q, dtype=float)
        M = self.robot.mass_matrix(self.data, q)
        self.damping = 2.0 * self.gains.damping_ratio * np.sqrt(
            self.stiffness * M.diagonal()[6:])
        self.reference_set = True

    def torques(self, q: FloatArray, v: FloatArray, targets: Targets | None = None,
                vdot: FloatArray | None = None, foot_wrenches: FloatArray | None = None,
                dt: float = 0.001) -> tuple[FloatArray, FloatArray]:
        """Joint torques ``(n_joints,)`` [N·m] and (no feet) an empty ``(0, 6)`` wrench array."""
        if not self.reference_set:
            raise RuntimeError("JointTracker.reset must be called before torques")
        q_des = self.q_ref[7:].copy()
        dq_des = np.zeros(self.nj)
        ddq_des = np.zeros(self.nj)
        if targets is not None and targets.posture is not None:
            q_des += targets.posture
            if targets.d_posture is not None:
                dq_des = targets.d_posture
            if targets.dd_posture is not None:
                ddq_des = targets.dd_posture
        e = q_des - q[7:]
        de = dq_des - v[6:]
        a = np.zeros(self.robot.nv)
        a[6:] = ddq_des + self.kp * e + self.kd * de
        v_fixed = np.array(v, dtype=float)
        v_fixed[:6] = 0.0
        tau = np.asarray(pin.rnea(self.model, self.data, q, v_fixed, a))[6:]
        tau = tau + self.stiffness * e + self.damping * de
        tau = np.minimum(np.maximum(tau, -self.effort_limit), self.effort_limit)
        return tau, np.zeros((0, 6))
