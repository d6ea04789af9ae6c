"""Stage ``state``: the base pose and twist of every sample, from odometry or leg kinematics.

Two sources (``StateParams.source``):

- ``odometry``: the log's own base-state estimate (``base.*`` columns, nav_msgs/Odometry:
  pose in the world, twist in the base), taken as it is.
- ``kinematics``: no odometry. The base orientation is the IMU's, ``R_WB = R_WS R_BSᵀ``;
  the base angular velocity is the gyro's, ``ω_B = R_BS ω_S`` (minus the IMU's motion
  relative to the base if it is not on the base). Stance feet (``stages.stance``: the F/T
  force of a foot with a sensor, the leg load and foot height along gravity of one without)
  are fixed to the ground: each stance foot f gives the base linear velocity
  ``v_B = −ω_B × p_Bf − ṗ_Bf`` (all in B, ``p_Bf`` and ``ṗ_Bf`` from the joint encoders)
  and the base position ``p_WB = p_Wf − R_WB p_Bf`` from the foot's anchor ``p_Wf``, set
  when it touches down; stance feet are averaged. Without a stance foot the base moves on
  at its last world velocity. The world origin is a choice: the base starts at ``x = y = 0``
  with its lowest stance foot frame at height ``contact_frame_height_m``.

``auto`` (default) takes odometry when the log has it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numba
import numpy as np
import pinocchio as pin

from virtualskin.errors import PipelineError
from virtualskin.models.conventions import (
    BoolArray,
    FloatArray,
    IntArray,
    matrix_to_quat_wxyz,
    quat_normalize,
    quat_wxyz_to_matrix,
    quat_wxyz_to_xyzw,
)
from virtualskin.pipeline import dynamics as dyn
from virtualskin.pipeline.stages.stance import (
    StanceInputs,
    StanceParams,
    contact_rules,
    stance_mask,
)

if TYPE_CHECKING:
    from numpy.typing import NDArray

    from virtualskin.models.robot import RobotModel
    from virtualskin.pipeline.dynamics import Signals


SOURCE_CHOICES = ("auto", "odometry", "kinematics")


@dataclass(frozen=True)
class StateParams:
    """Parameters of the ``state`` stage.

    ``source``: ``auto`` (odometry when present, else kinematics), ``odometry``, ``kinematics``.
    ``contact_force_threshold_n``: a foot with an F/T sensor is in stance when its
    world-vertical force exceeds this [N].
    ``contact_frame_height_m``: height of the lowest stance contact frame above the world
    origin at the first sample [m] (kinematics only; fixes the otherwise free world origin).
    ``stance``: the stance rule of feet without an F/T sensor (``stages.stance``).
    """

    source: str = "auto"
    contact_force_threshold_n: float = 20.0
    contact_frame_height_m: float = 0.0
    stance: StanceParams = field(default_factory=StanceParams)

    def __post_init__(self) -> None:
        if self.source not in SOURCE_CHOICES:
            raise PipelineError(f"state source '{self.source}' does not exist; choices: "
                                + ", ".join(SOURCE_CHOICES))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class State:
    """Output of ``state``: ``q`` (N, nq) and ``v`` (N, nv) in Pinocchio's convention.

    ``q = [p_WB [m], quat_WB x y z w, joints [rad]]``; ``v = [linear velocity of the base
    origin in B [m/s], angular velocity in B [rad/s], joint rates [rad/s]]``.
    ``source``: ``odometry`` or ``kinematics``. ``stance`` (N, n_contacts): the contacts in
    stance (``stages.stance.stance_mask``: the F/T rule for sensed feet, the kinematic rule
    otherwise), computed once here for every later stage (``accel``, ``wrench``).
    """

    q: FloatArray
    v: FloatArray
    source: str
    stance: BoolArray = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))


def state_from_odometry(robot: RobotModel, signals: Signals, params: StateParams) -> State:
    """The state from the log's odometry (``signals.base``), stance from ``stance_mask``."""
    base = signals.base
    if base is None:
        raise PipelineError("state source 'odometry': the dataset has no base.* columns; "
                            "use source 'kinematics' (or 'auto')")
    quat_wxyz = quat_normalize(base["quat_wxyz"])
    quat_xyzw = quat_wxyz_to_xyzw(quat_wxyz)
    q = np.concatenate([base["pos"], quat_xyzw, signals.q_joints], axis=1)
    v = np.concatenate([base["lin_vel_base"], base["ang_vel_base"], signals.dq_joints], axis=1)
    R_world_base = quat_wxyz_to_matrix(quat_wxyz)
    relative = batched_relative_kinematics(robot, signals.q_joints, None, robot.ft_frame_ids)
    R_world_ft = None if relative is None else R_world_base[:, None] @ relative[0]
    stance = stance_mask(StanceInputs(robot, signals, R_world_base,
                                      params.contact_force_threshold_n, R_world_ft),
                         params.stance)
    return State(q=q, v=v, source="odometry", stance=stance)


def relative_kinematics(robot: RobotModel, q_joints: FloatArray, dq_joints: FloatArray,
                        frame_ids: tuple[int, ...]) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Frames relative to the base, from the encoders alone (base fixed at the origin).

    Returns ``R_base_frame`` (N, nf, 3, 3), ``p_base_frame`` (N, nf, 3) [m] and
    ``twist_base_frame`` (N, nf, 6): velocity ``[linear of the frame origin, angular]`` of
    each frame relative to the base, in base coordinates [m/s, rad/s].
    """
    model = robot.model
    data = model.createData()
    n, nf = q_joints.shape[0], len(frame_ids)
    q = np.zeros((n, model.nq))
    q[:, 6] = 1.0
    q[:, 7:] = q_joints
    v = np.zeros((n, model.nv))
    v[:, 6:] = dq_joints
    R = np.empty((n, nf, 3, 3))
    p = np.empty((n, nf, 3))
    twist = np.empty((n, nf, 6))
    aligned = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    for k in range(n):
        pin.forwardKinematics(model, data, q[k], v[k])
        for i, fid in enumerate(frame_ids):
            placement = pin.updateFramePlacement(model, data, fid)
            R[k, i] = placement.rotation
            p[k, i] = placement.translation
            twist[k, i] = pin.getFrameVelocity(model, data, fid, aligned).vector
    return R, p, twist


REVOLUTE_AXES = {"JointModelRX": (1.0, 0.0, 0.0), "JointModelRY": (0.0, 1.0, 0.0),
                 "JointModelRZ": (0.0, 0.0, 1.0)}
"""Axes of Pinocchio's axis-aligned revolute joints (``RevoluteUnaligned`` carries its own)."""


def _joint_axis(joint: Any) -> FloatArray | None:
    """The unit axis (3,) of a one-coordinate revolute joint in its own frame, else None."""
    name = joint.shortname()
    if name in REVOLUTE_AXES:
        return np.array(REVOLUTE_AXES[name])
    if name == "JointModelRevoluteUnaligned":
        return np.array(joint.extract().axis, dtype=float)
    return None


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _chain_kernel(q_joints: FloatArray, dq_joints: FloatArray, parent: IntArray,
                  R_place: FloatArray, t_place: FloatArray, axis: FloatArray, q_index: IntArray,
                  v_index: IntArray, frame_joint: IntArray, R_frame: FloatArray, t_frame: FloatArray,
                  with_twist: bool, R_out: FloatArray, p_out: FloatArray,
                  twist: FloatArray) -> None:  # pragma: no cover (compiled)
    """Forward kinematics of the joints of ``batched_relative_kinematics`` per sample."""
    n, n_joints, nf = q_joints.shape[0], parent.shape[0], frame_joint.shape[0]
    R = np.empty((n_joints, 3, 3))
    p = np.empty((n_joints, 3))
    w = np.empty((n_joints, 3))  # R_parent · placement · axis: the joint's axis in the base
    B = np.empty((3, 3))
    for s in range(n):
        for j in range(n_joints):
            for r in range(3):  # B = R_parent R_place, p = p_parent + R_parent t_place
                acc = 0.0 if parent[j] < 0 else p[parent[j], r]
                for k in range(3):
                    par = (1.0 if r == k else 0.0) if parent[j] < 0 else R[parent[j], r, k]
                    acc += par * t_place[j, k]
                p[j, r] = acc
                for c in range(3):
                    acc = 0.0
                    for k in range(3):
                        par = (1.0 if r == k else 0.0) if parent[j] < 0 else R[parent[j], r, k]
                        acc += par * R_place[j, k, c]
                    B[r, c] = acc
            x, y, z = axis[j, 0], axis[j, 1], axis[j, 2]
            angle = q_joints[s, q_index[j]]
            sn, cs = math.sin(angle), math.cos(angle)
            v = 1.0 - cs  # Rodrigues: I + sin K + (1 − cos) K²
            rot = ((cs + v * x * x, v * x * y - sn * z, v * x * z + sn * y),
                   (v * x * y + sn * z, cs + v * y * y, v * y * z - sn * x),
                   (v * x * z - sn * y, v * y * z + sn * x, cs + v * z * z))
            for r in range(3):
                w[j, r] = B[r, 0] * x + B[r, 1] * y + B[r, 2] * z
                for c in range(3):
                    R[j, r, c] = B[r, 0] * rot[0][c] + B[r, 1] * rot[1][c] + B[r, 2] * rot[2][c]
        for f in range(nf):
            j = frame_joint[f]
            for r in range(3):
                acc = 0.0 if j < 0 else p[j, r]
                for k in range(3):
                    par = (1.0 if r == k else 0.0) if j < 0 else R[j, r, k]
                    acc += par * t_frame[f, k]
                p_out[s, f, r] = acc
                for c in range(3):
                    acc = 0.0
                    for k in range(3):
                        par = (1.0 if r == k else 0.0) if j < 0 else R[j, r, k]
                        acc += par * R_frame[f, k, c]
                    R_out[s, f, r, c] = acc
            if not with_twist:
                continue
            for r in range(6):
                twist[s, f, r] = 0.0
            while j >= 0:
                rate = dq_joints[s, v_index[j]]
                ox, oy, oz = w[j, 0] * rate, w[j, 1] * rate, w[j, 2] * rate
                dx = p_out[s, f, 0] - p[j, 0]
                dy = p_out[s, f, 1] - p[j, 1]
                dz = p_out[s, f, 2] - p[j, 2]
                twist[s, f, 0] += oy * dz - oz * dy
                twist[s, f, 1] += oz * dx - ox * dz
                twist[s, f, 2] += ox * dy - oy * dx
                twist[s, f, 3] += ox
                twist[s, f, 4] += oy
                twist[s, f, 5] += oz
                j = parent[j]


def batched_relative_kinematics(robot: RobotModel, q_joints: FloatArray,
                                dq_joints: FloatArray | None, frame_ids: tuple[int, ...]
                                ) -> tuple[FloatArray, FloatArray, FloatArray] | None:
    """``relative_kinematics``, compiled (numba) over the joints between the base and the frames.

    Each joint composes its placement and its rotation about its axis (Rodrigues); a
    frame's velocity relative to the base is ``Σ_i (w_i q̇_i) × (p_f − p_i)`` (linear) and
    ``Σ_i w_i q̇_i`` (angular) over the joints i above it, ``w_i`` the joint's axis in the
    base. The same rotations, positions and twists as Pinocchio's loop (to rounding,
    ~1e-15); None when a joint on the way is not a one-coordinate revolute joint
    (``relative_kinematics`` then). ``dq_joints`` None: zero twists.
    """
    model = robot.model
    needed: set[int] = set()
    for fid in frame_ids:
        joint = int(model.frames[fid].parentJoint)
        while joint > 1:  # joint 1 is the floating base, fixed at the origin here
            needed.add(joint)
            joint = int(model.parents[joint])
    joints = sorted(needed)  # parents before children (Pinocchio's order)
    index = {joint: k for k, joint in enumerate(joints)}
    axes = []
    for joint in joints:
        axis = _joint_axis(model.joints[joint])
        if axis is None or model.joints[joint].nq != 1:
            return None
        axes.append(axis)
    n, nf, n_joints = q_joints.shape[0], len(frame_ids), len(joints)
    parent = np.array([index.get(int(model.parents[j]), -1) for j in joints], dtype=np.int64)
    R_place = np.array([model.jointPlacements[j].rotation for j in joints]).reshape(n_joints, 3, 3)
    t_place = np.array([model.jointPlacements[j].translation for j in joints]).reshape(n_joints, 3)
    q_index = np.array([model.joints[j].idx_q - 7 for j in joints], dtype=np.int64)
    v_index = np.array([model.joints[j].idx_v - 6 for j in joints], dtype=np.int64)
    frames = [model.frames[fid] for fid in frame_ids]
    frame_joint = np.array([index.get(int(f.parentJoint), -1) for f in frames], dtype=np.int64)
    R_frame = np.array([f.placement.rotation for f in frames]).reshape(nf, 3, 3)
    t_frame = np.array([f.placement.translation for f in frames]).reshape(nf, 3)
    R_out = np.empty((n, nf, 3, 3))
    p_out = np.empty((n, nf, 3))
    twist = np.zeros((n, nf, 6))
    q = np.ascontiguousarray(q_joints, dtype=float)
    dq = q if dq_joints is None else np.ascontiguousarray(dq_joints, dtype=float)
    _chain_kernel(q, dq, parent, R_place, t_place,
                  np.array(axes).reshape(n_joints, 3), q_index, v_index, frame_joint, R_frame, t_frame,
                  dq_joints is not None, R_out, p_out, twist)
    return R_out, p_out, twist


def state_from_kinematics(robot: RobotModel, signals: Signals, params: StateParams) -> State:
    """The state from IMU orientation, gyro and stance-leg kinematics (module docstring)."""
    n_ft = len(robot.ft_frame_ids)
    frames = (robot.imu_frame_id, *robot.ft_frame_ids, *robot.contact_frame_ids)
    R_rel, p_rel, twist_rel = (
        batched_relative_kinematics(robot, signals.q_joints, signals.dq_joints, frames)
        or relative_kinematics(robot, signals.q_joints, signals.dq_joints, frames))
    R_base_imu = R_rel[:, 0]
    R_world_imu = quat_wxyz_to_matrix(signals.imu_quat_wxyz)
    R_world_base = R_world_imu @ np.swapaxes(R_base_imu, 1, 2)
    omega_base = (np.einsum("nij,nj->ni", R_base_imu, signals.imu_gyro)
                  - twist_rel[:, 0, 3:6])
    R_world_ft = R_world_base[:, None] @ R_rel[:, 1:1 + n_ft]
    stance = stance_mask(StanceInputs(robot, signals, R_world_base,
                                      params.contact_force_threshold_n, R_world_ft),
                         params.stance)
    if not stance.any():
        rules = ", ".join(f"{c.name}: {rule}" for c, rule in
                          zip(robot.config.contacts, contact_rules(robot), strict=True))
        raise PipelineError("state from kinematics: no foot is ever in stance, so the base "
                            f"cannot be placed ({rules}; docs/estimator.md, stage state); "
                            "check the F/T or torque signs, or give the log's odometry")
    p_base_contact = p_rel[:, 1 + n_ft:]
    pdot_base_contact = twist_rel[:, 1 + n_ft:, 0:3]
    # v_B from each stance foot (N, nc, 3): 0 = v_B + ω_B × p_Bf + ṗ_Bf.
    v_from_foot = -np.cross(omega_base[:, None, :], p_base_contact) - pdot_base_contact
    p_world_base, v_base = _integrate_stance(signals.t, R_world_base, p_base_contact,
                                             v_from_foot, stance, params.contact_frame_height_m)
    quat_xyzw = quat_wxyz_to_xyzw(matrix_to_quat_wxyz(R_world_base))
    q = np.concatenate([p_world_base, quat_xyzw, signals.q_joints], axis=1)
    v = np.concatenate([v_base, omega_base, signals.dq_joints], axis=1)
    return State(q=q, v=v, source="kinematics", stance=stance)


def _integrate_stance(t: FloatArray, R_world_base: FloatArray, p_base_contact: FloatArray,
                      v_from_foot: FloatArray, stance: NDArray[np.bool_], height: float
                      ) -> tuple[FloatArray, FloatArray]:
    """Base positions (N, 3) in W and linear velocities (N, 3) in B from anchored stance feet:
    ``_integrate_stance_reference``'s recursion, compiled (``_anchor_kernel``)."""
    p_world_base, v_base, anchors = _stance_start(R_world_base, p_base_contact, v_from_foot,
                                                  stance, height)
    _anchor_kernel(np.ascontiguousarray(t, dtype=float), np.ascontiguousarray(R_world_base),
                   np.ascontiguousarray(p_base_contact), np.ascontiguousarray(stance),
                   p_world_base, v_base, anchors)
    return p_world_base, v_base


def _stance_start(R_world_base: FloatArray, p_base_contact: FloatArray,
                  v_from_foot: FloatArray, stance: NDArray[np.bool_], height: float
                  ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The recursion's start: stance-averaged ``v_base`` (N, 3), the first base height, no
    anchors (n_contacts, 3) of NaN."""
    n, n_c = stance.shape
    count = stance.sum(axis=1)
    v_base = np.zeros((n, 3))
    has = count > 0
    v_base[has] = (np.einsum("nc,nci->ni", stance, v_from_foot)[has] / count[has, None])
    p_world_base = np.zeros((n, 3))
    p_foot_world0 = np.einsum("cij,cj->ci", np.broadcast_to(R_world_base[0], (n_c, 3, 3)),
                              p_base_contact[0])
    if stance[0].any():
        p_world_base[0, 2] = height - float(np.min(p_foot_world0[stance[0], 2]))
    else:
        p_world_base[0, 2] = height - float(np.min(p_foot_world0[:, 2]))
    return p_world_base, v_base, np.full((n_c, 3), np.nan)


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _anchor_kernel(t: FloatArray, R_world_base: FloatArray, p_base_contact: FloatArray,
                   stance: NDArray[np.bool_], p_world_base: FloatArray, v_base: FloatArray,
                   anchors: FloatArray) -> None:  # pragma: no cover (compiled)
    """``_integrate_stance_reference``'s loop over samples, the same operations in order."""
    n, n_c = stance.shape
    v_world_last = np.zeros(3)
    foot_world = np.empty((n_c, 3))
    for k in range(n):
        if k > 0:
            for i in range(3):
                p_world_base[k, i] = p_world_base[k - 1, i] + v_world_last[i] * (t[k] - t[k - 1])
        any_foot, n_old = False, 0
        mean = np.zeros(3)
        for c in range(n_c):
            if not stance[k, c]:
                continue
            any_foot = True
            for i in range(3):  # R p_Bf
                foot_world[c, i] = (p_base_contact[k, c, 0] * R_world_base[k, i, 0]
                                    + p_base_contact[k, c, 1] * R_world_base[k, i, 1]
                                    + p_base_contact[k, c, 2] * R_world_base[k, i, 2])
            if not np.isnan(anchors[c, 0]):
                n_old += 1
                for i in range(3):
                    mean[i] += anchors[c, i] - foot_world[c, i]
        if any_foot:
            if k > 0 and n_old > 0:
                for i in range(3):
                    p_world_base[k, i] = mean[i] / n_old
            for c in range(n_c):
                if stance[k, c] and np.isnan(anchors[c, 0]):
                    for i in range(3):
                        anchors[c, i] = p_world_base[k, i] + foot_world[c, i]
            for i in range(3):
                v_world_last[i] = (R_world_base[k, i, 0] * v_base[k, 0]
                                   + R_world_base[k, i, 1] * v_base[k, 1]
                                   + R_world_base[k, i, 2] * v_base[k, 2])
        else:
            for i in range(3):
                v_base[k, i] = (R_world_base[k, 0, i] * v_world_last[0]
                                + R_world_base[k, 1, i] * v_world_last[1]
                                + R_world_base[k, 2, i] * v_world_last[2])
        for c in range(n_c):
            if not stance[k, c]:
                for i in range(3):
                    anchors[c, i] = np.nan


def _integrate_stance_reference(t: FloatArray, R_world_base: FloatArray,
                                p_base_contact: FloatArray, v_from_foot: FloatArray,
                                stance: NDArray[np.bool_], height: float
                                ) -> tuple[FloatArray, FloatArray]:
    """``_integrate_stance`` in Python, one sample at a time (the reference)."""
    n = stance.shape[0]
    # Flight: hold the last stance velocity in the world frame.
    p_world_base, v_base, anchors = _stance_start(R_world_base, p_base_contact, v_from_foot,
                                                  stance, height)
    v_world_last = np.zeros(3)
    for k in range(n):
        R = R_world_base[k]
        if k > 0:
            p_world_base[k] = p_world_base[k - 1] + v_world_last * (t[k] - t[k - 1])
        feet = np.flatnonzero(stance[k])
        if feet.size:
            foot_world = p_base_contact[k, feet] @ R.T
            new = np.isnan(anchors[feet, 0])
            if k > 0 and not new.all():
                old = feet[~new]
                p_world_base[k] = np.mean(anchors[old] - foot_world[~new], axis=0)
            anchors[feet[new]] = p_world_base[k] + foot_world[new]
            v_world_last = R @ v_base[k]
        else:
            v_base[k] = R.T @ v_world_last
        anchors[~stance[k]] = np.nan
    return p_world_base, v_base


def run_state(robot: RobotModel, signals: Signals, params: StateParams) -> State:
    """The ``state`` stage (see the module docstring)."""
    dyn.check_signals(robot, signals)
    source = params.source
    if source == "auto":
        source = "odometry" if signals.base is not None else "kinematics"
    if source == "odometry":
        return state_from_odometry(robot, signals, params)
    return state_from_kinematics(robot, signals, params)
