"""The simulated world: the robot's MuJoCo model with what the URDF lacks (mismatch, payload, friction).

Also the small MuJoCo-side helpers of the simulation loop: an external point force applied
through ``data.xfrc_applied``, MuJoCo accelerations in Pinocchio's convention, and the
ankle wrench sensors the balancing controller reads (the robot's own F/T sensors, or, for a
robot without them, simulator-only sensors at its contact frames that are never logged).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from virtualskin.errors import ModelError, SimulationError
from virtualskin.models.conventions import FloatArray, JointIndexMap, quat_wxyz_to_matrix
from virtualskin.models.inertia import Payload, box_inertia

if TYPE_CHECKING:
    import mujoco

    from virtualskin.models.mujoco_model import MujocoWorld
    from virtualskin.models.robot import RobotModel

PAYLOAD_BODY = "payload"
CONTROLLER_FT_PREFIX = "controller_ft_"
"""Name prefix of the simulator-only foot wrench sensors (robots without F/T sensors)."""

BACKPACK_DEFAULT = Payload("torso_link", 3.0, (-0.10, 0.0, 0.0),
                           box_inertia(3.0, (0.12, 0.30, 0.25)))
"""The ``backpack`` scenario's payload: 3 kg, CoM 10 cm behind the torso link origin, a
30 (wide, y) × 25 (tall, z) × 12 (deep, x) cm box."""


@dataclass(frozen=True)
class Mismatch:
    """What the simulated robot's bodies differ by from the URDF (one row per MuJoCo body).

    ``bodies``: body names; ``mass_scale`` ``(n,)``: factor on mass and inertia;
    ``com_shift`` ``(n, 3)``: CoM shift in the body frame [m].
    """

    fraction: float
    seed: int
    bodies: tuple[str, ...]
    mass_scale: FloatArray
    com_shift: FloatArray


def _equivalent_box(mass: float, full_inertia: FloatArray) -> FloatArray:
    """Edges ``(3,)`` [m] of the solid box with the body's mass and principal moments."""
    tensor = np.array([[full_inertia[0], full_inertia[3], full_inertia[4]],
                       [full_inertia[3], full_inertia[1], full_inertia[5]],
                       [full_inertia[4], full_inertia[5], full_inertia[2]]])
    moments = np.linalg.eigvalsh(tensor)
    total = moments.sum()
    squares = 6.0 * (total - 2.0 * moments) / max(mass, 1e-9)
    return np.sqrt(np.clip(squares, 0.0, None))


def apply_mismatch(spec: mujoco.MjSpec, fraction: float, seed: int) -> Mismatch:
    """Scale each body's mass (and inertia) by ``1 + N(0, fraction)`` and shift its CoM.

    The shift is ``N(0, fraction × size)`` per axis, ``size`` the edges of the body's
    equivalent inertia box. Bodies lighter than 10 g (sensor frames) are left alone. The
    same ``seed`` gives the same robot. Factors are clipped to [0.5, 1.5].
    """
    if fraction < 0:
        raise SimulationError(f"--mismatch must be ≥ 0, got {fraction}")
    rng = np.random.default_rng(seed)
    names: list[str] = []
    scales: list[float] = []
    shifts: list[FloatArray] = []
    for body in spec.bodies:
        if body.name == "world" or body.mass < 0.01:
            continue
        full = np.asarray(body.fullinertia, dtype=float)
        if not np.any(full):
            diag = np.asarray(body.inertia, dtype=float)
            full = np.array([diag[0], diag[1], diag[2], 0.0, 0.0, 0.0])
            if np.any(np.asarray(body.iquat) != np.array([1.0, 0.0, 0.0, 0.0])):
                R = quat_wxyz_to_matrix(np.asarray(body.iquat, dtype=float))
                tensor = R @ np.diag(diag) @ R.T
                full = np.array([tensor[0, 0], tensor[1, 1], tensor[2, 2],
                                 tensor[0, 1], tensor[0, 2], tensor[1, 2]])
        scale = float(np.clip(1.0 + fraction * rng.standard_normal(), 0.5, 1.5))
        shift = fraction * _equivalent_box(body.mass, full) * rng.standard_normal(3)
        body.mass = body.mass * scale
        body.fullinertia = full * scale
        body.ipos = np.asarray(body.ipos, dtype=float) + shift
        names.append(body.name)
        scales.append(scale)
        shifts.append(shift)
    return Mismatch(fraction, seed, tuple(names), np.array(scales),
                    np.array(shifts).reshape(-1, 3))


def add_payload(spec: mujoco.MjSpec, payload: Payload) -> None:
    """Weld ``payload`` to its link: a child body without joint, mass and inertia only."""
    parent = spec.body(payload.link)
    if parent is None:
        raise SimulationError(f"payload link '{payload.link}' is not a body of the world")
    if payload.mass <= 0:
        raise SimulationError(f"payload mass must be > 0 kg, got {payload.mass}")
    body = parent.add_body()
    body.name = PAYLOAD_BODY
    body.pos = [0.0, 0.0, 0.0]
    body.explicitinertial = True
    body.mass = payload.mass
    body.ipos = list(payload.com)
    body.fullinertia = list(payload.inertia)


SUPPORT_RAMP = 0.5
"""[s] Default duration of the supporting force's ramp when a payload is attached (m·g → 0)
and detached (0 → m·g)."""
WELD_SOLREF = (0.004, 1.0)
"""MuJoCo ``solref`` (time constant [s], damping ratio) of a carried payload's welds: as
stiff as the 1 kHz physics allows (MuJoCo's floor is two time steps), also for a payload
held by two links (docs/simulate.md, "Payloads that come and go")."""


@dataclass(frozen=True)
class PayloadPresence:
    """When a scenario's payload is carried, and by which links.

    ``attach`` / ``detach`` [s, sim time]: the midpoints of the supporting force's ramps
    (``None``: carried from the log's start / until its end); ``ramp`` [s]: each ramp's
    duration; ``links``: the links the payload is welded to when it is held by more than one
    (the first is ``Payload.link``, whose frame the payload's parameters are about; ``()``:
    that link alone). A scenario without a ``PayloadPresence`` fixes its payload as a child
    body of the link (``add_payload``) for the whole run.
    """

    attach: float | None = None
    detach: float | None = None
    ramp: float = SUPPORT_RAMP
    links: tuple[str, ...] = ()

    def weld_links(self, payload: Payload) -> tuple[str, ...]:
        """The links the payload is welded to: ``links``, or ``payload.link`` alone."""
        return self.links or (payload.link,)

    def support(self, t: float) -> float:
        """Fraction of the payload's weight the supporting force carries at ``t`` [s]:
        1 before the attach ramp, 0 while carried, 1 after the detach ramp (cosine ramps
        centred on ``attach`` and ``detach``)."""
        half = 0.5 * self.ramp
        if self.attach is not None and t < self.attach + half:
            if t <= self.attach - half:
                return 1.0
            return 0.5 + 0.5 * math.cos(math.pi * (t - self.attach + half) / self.ramp)
        if self.detach is not None and t > self.detach - half:
            if t >= self.detach + half:
                return 1.0
            return 0.5 - 0.5 * math.cos(math.pi * (t - self.detach + half) / self.ramp)
        return 0.0

    def welded(self, t: float) -> bool:
        """Whether the welds are active at ``t`` [s]: from the start of the attach ramp to
        the end of the detach ramp."""
        half = 0.5 * self.ramp
        return ((self.attach is None or t >= self.attach - half)
                and (self.detach is None or t < self.detach + half))

    def as_json_dict(self) -> dict[str, object]:
        """The keys this adds to the ``/truth/payload`` JSON (docs/simulate.md)."""
        out: dict[str, object] = {"attach": self.attach, "detach": self.detach}
        if len(self.links) > 1:
            out["links"] = list(self.links)
        return out


def add_carried_payload(spec: mujoco.MjSpec, payload: Payload,
                        presence: PayloadPresence) -> None:
    """Add ``payload`` as a free body after the robot (its DoF come last in ``qpos`` and
    ``qvel``; the robot's indexing is unchanged), joined to each of its links by a weld
    equality, inactive until ``PayloadCarrier`` turns it on. The body's frame is the
    first link's frame when welded, so its CoM and inertia are the payload's as given; it
    has no collision geometry (a box of the payload's size for display, contype and
    conaffinity 0). The first weld has the relative pose identity, the others theirs at
    the attach (``PayloadCarrier.attach``)."""
    import mujoco

    if payload.mass <= 0:
        raise SimulationError(f"payload mass must be > 0 kg, got {payload.mass}")
    links = presence.weld_links(payload)
    for link in links:
        if spec.body(link) is None:
            raise SimulationError(f"payload link '{link}' is not a body of the world")
    body = spec.worldbody.add_body()
    body.name = PAYLOAD_BODY
    body.add_freejoint().name = PAYLOAD_BODY
    body.explicitinertial = True
    body.mass = payload.mass
    body.ipos = list(payload.com)
    body.fullinertia = list(payload.inertia)
    geom = body.add_geom()
    geom.type = mujoco.mjtGeom.mjGEOM_BOX
    geom.size = list(0.5 * _equivalent_box(payload.mass, np.asarray(payload.inertia)) + 1e-3)
    geom.pos = list(payload.com)
    geom.contype = 0
    geom.conaffinity = 0
    geom.group = 3
    for k, link in enumerate(links):
        weld = spec.add_equality()
        weld.name = f"{PAYLOAD_BODY}_weld_{k}"
        weld.type = mujoco.mjtEq.mjEQ_WELD
        weld.objtype = mujoco.mjtObj.mjOBJ_BODY
        weld.name1 = link
        weld.name2 = PAYLOAD_BODY
        # anchor 0; relative pose of the payload in the link frame (identity; the others'
        # are set at the attach); torque scale 1
        weld.data = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
        weld.solref = list(WELD_SOLREF)
        weld.active = False


class PayloadCarrier:
    """The run-time side of a carried payload (``add_carried_payload``): before each physics
    step, ``step`` turns the welds on or off and sets the supporting force.

    Until the attach the payload floats, its weight carried by an upward force m·g at its
    CoM (``xfrc_applied``). When the welds turn on (the attach ramp's start) the payload is
    placed at its first link's pose with that link's velocity, so nothing snaps; the other
    welds take their links' relative poses of that instant. The force then ramps to 0
    (``PayloadPresence.support``), and back to m·g over the detach ramp, at whose end the
    welds turn off and the payload stops where it is.
    """

    def __init__(self, model: mujoco.MjModel, payload: Payload,
                 presence: PayloadPresence) -> None:
        import mujoco

        self.presence = presence
        self.body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, PAYLOAD_BODY)
        joint = model.body_jntadr[self.body]
        self.qpos = int(model.jnt_qposadr[joint])
        self.dof = int(model.jnt_dofadr[joint])
        self.links = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, link)
                      for link in presence.weld_links(payload)]
        self.welds = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY,
                                        f"{PAYLOAD_BODY}_weld_{k}")
                      for k in range(len(self.links))]
        self.weight = float(-model.opt.gravity[2]) * payload.mass
        self.attached = False

    def place(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Put the payload at its first link's pose, at rest (the start of a run)."""
        import mujoco

        mujoco.mj_kinematics(model, data)
        data.qpos[self.qpos: self.qpos + 3] = data.xpos[self.links[0]]
        data.qpos[self.qpos + 3: self.qpos + 7] = data.xquat[self.links[0]]
        data.qvel[self.dof: self.dof + 6] = 0.0

    def attach(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Turn the welds on: the payload takes its first link's pose and velocity, the
        other welds their links' relative poses now (call before ``mj_step1``)."""
        import mujoco

        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_comVel(model, data)
        first = self.links[0]
        velocity = np.zeros(6)
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_XBODY, first, velocity, 0)
        R_world_link = data.xmat[first].reshape(3, 3)
        data.qpos[self.qpos: self.qpos + 3] = data.xpos[first]
        data.qpos[self.qpos + 3: self.qpos + 7] = data.xquat[first]
        data.qvel[self.dof: self.dof + 3] = velocity[3:6]
        data.qvel[self.dof + 3: self.dof + 6] = R_world_link.T @ velocity[0:3]
        for link, weld in zip(self.links[1:], self.welds[1:], strict=True):
            R_world_other = data.xmat[link].reshape(3, 3)
            relative = np.zeros(4)
            mujoco.mju_mat2Quat(relative, (R_world_other.T @ R_world_link).reshape(9))
            model.eq_data[weld, 3:6] = R_world_other.T @ (data.xpos[first] - data.xpos[link])
            model.eq_data[weld, 6:10] = relative
        data.eq_active[self.welds] = True
        self.attached = True

    def detach(self, data: mujoco.MjData) -> None:
        """Turn the welds off and stop the payload where it is."""
        data.eq_active[self.welds] = False
        data.qvel[self.dof: self.dof + 6] = 0.0
        self.attached = False

    def step(self, model: mujoco.MjModel, data: mujoco.MjData, t: float) -> None:
        """Before the physics step at ``t`` [s]: the welds as ``presence.welded(t)`` says
        (attaching or detaching on a change)."""
        welded = self.presence.welded(t)
        if welded and not self.attached:
            self.attach(model, data)
        elif self.attached and not welded:
            self.detach(data)

    def support_force(self, data: mujoco.MjData, t: float) -> None:
        """Set the payload's ``xfrc_applied``: the upward supporting force at its CoM."""
        data.xfrc_applied[self.body, 0:5] = 0.0
        data.xfrc_applied[self.body, 2] = self.presence.support(t) * self.weight
        data.xfrc_applied[self.body, 5] = 0.0


def foot_wrench_sensors(robot: RobotModel) -> tuple[str, ...]:
    """Site names of the wrench sensors the controller reads, one per foot, contact order.

    The robot's F/T sensors (``ft_<name>``) when it has them, else simulator-only sensors
    at the contact frames (``CONTROLLER_FT_PREFIX + contact``).
    """
    if robot.config.ft_sensors:
        return tuple(f"ft_{ft.name}" for ft in robot.config.ft_sensors)
    return tuple(CONTROLLER_FT_PREFIX + c.name for c in robot.config.contacts)


def _add_controller_sensors(spec: mujoco.MjSpec, robot: RobotModel) -> None:
    """Force and torque sensors at each contact frame's body origin (as ``build_spec`` adds
    them for configured F/T sensors), for a robot that has none."""
    import mujoco

    for contact, site_name in zip(robot.config.contacts, foot_wrench_sensors(robot),
                                  strict=True):
        body = spec.body(contact.frame)
        if body is None:
            raise SimulationError(f"contact '{contact.name}': frame '{contact.frame}' must be a "
                                  "URDF link for the simulated controller's foot sensor")
        site = body.add_site()
        site.name = site_name
        for kind, suffix in ((mujoco.mjtSensor.mjSENS_FORCE, "force"),
                             (mujoco.mjtSensor.mjSENS_TORQUE, "torque")):
            sensor = spec.add_sensor()
            sensor.name = f"{site_name}_{suffix}"
            sensor.type = kind
            sensor.objtype = mujoco.mjtObj.mjOBJ_SITE
            sensor.objname = site_name


def leg_joints(robot: RobotModel) -> tuple[str, ...]:
    """The joints on the chains from the base to the contact frames (G1: the 12 leg joints),
    model order."""
    model = robot.model
    chain: set[str] = set()
    for contact in robot.config.contacts:
        joint = model.frames[robot.frame_id(contact.frame)].parentJoint
        chain.update(model.names[j] for j in model.supports[joint])
    return tuple(n for n in robot.joint_names if n in chain)


def friction_scales(robot: RobotModel, friction_scale: float = 1.0,
                    leg_friction_scale: float = 1.0) -> FloatArray:
    """Factor ``(n_joints,)`` on each joint's friction priors: ``friction_scale``, times
    ``leg_friction_scale`` on the ``leg_joints``. Both must be finite and ≥ 0."""
    for flag, value in (("--friction-scale", friction_scale),
                        ("--leg-friction-scale", leg_friction_scale)):
        if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
            raise SimulationError(f"{flag} must be a finite number ≥ 0, got {value!r}")
    legs = set(leg_joints(robot))
    return np.array([friction_scale * (leg_friction_scale if n in legs else 1.0)
                     for n in robot.joint_names], dtype=float)


def weld_base(spec: mujoco.MjSpec, robot: RobotModel, base_q: FloatArray) -> None:
    """Remove the base's free joint and place the base at ``base_q`` ``(7,)`` (Pinocchio:
    position [m], quaternion x y z w): the base is welded to the world there."""
    base = spec.body(robot.config.base_link)
    root = spec.joint("root")
    if base is None or root is None:
        raise SimulationError(f"{robot.name}: no free base joint to weld")
    spec.delete(root)
    base.pos = [float(base_q[0]), float(base_q[1]), float(base_q[2])]
    base.quat = [float(base_q[6]), float(base_q[3]), float(base_q[4]), float(base_q[5])]


def build_sim_world(robot: RobotModel, *, timestep: float, mismatch: float = 0.0,
                    mismatch_seed: int = 0, payload: Payload | None = None,
                    joint_friction: bool = False, friction_scale: FloatArray | None = None,
                    welded_base: FloatArray | None = None,
                    presence: PayloadPresence | None = None
                    ) -> tuple[MujocoWorld, Mismatch | None]:
    """The compiled world: robot, floor, sensors, then mismatch and payload as asked.

    ``presence``: the payload comes and goes (``add_carried_payload``); ``None``: it is a
    child body of its link for the whole run (``add_payload``).

    ``joint_friction``: the joints get the config's dry and viscous friction priors
    (``mujoco_model.set_joint_friction``), each multiplied by ``friction_scale``
    ``(n_joints,)`` (model order; ``friction_scales``). ``welded_base`` ``(7,)``: the base
    is welded there (``weld_base``), the world has no free joint. A robot without F/T
    sensors gets the controller's foot wrench sensors (``foot_wrench_sensors``).
    """
    from virtualskin.models.mujoco_model import build_spec, compile_world

    spec, dropped = build_spec(robot, timestep=timestep, joint_friction=joint_friction)
    if joint_friction and friction_scale is not None:
        for name, factor in zip(robot.joint_names, friction_scale, strict=True):
            joint = spec.joint(name)
            joint.frictionloss = joint.frictionloss * float(factor)
            joint.damping = np.asarray(joint.damping, dtype=float) * float(factor)
    if welded_base is not None:
        weld_base(spec, robot, welded_base)
    if not robot.config.ft_sensors:
        _add_controller_sensors(spec, robot)
    applied = apply_mismatch(spec, mismatch, mismatch_seed) if mismatch > 0 else None
    if payload is not None:
        links = presence.weld_links(payload) if presence is not None else (payload.link,)
        names = {link.name for link in robot.links}
        for link in links:
            if link not in names and spec.body(link) is None:
                raise SimulationError(f"payload link '{link}' does not exist in "
                                      f"{robot.name}; links: "
                                      + ", ".join(link.name for link in robot.links))
        if presence is None:
            add_payload(spec, payload)
        else:
            add_carried_payload(spec, payload, presence)
    try:
        world = compile_world(robot, spec, dropped)
    except ModelError as err:
        raise SimulationError(str(err)) from err
    return world, applied


def apply_point_force(model: mujoco.MjModel, data: mujoco.MjData, body: int,
                      point_world: FloatArray, force_world: FloatArray) -> None:
    """Set ``xfrc_applied`` of ``body`` to the force ``force_world`` [N] acting at ``point_world``.

    ``xfrc_applied`` is a force and a torque at the body's centre of mass (``xipos``), world
    frame, so the torque is ``(point − xipos) × force``. Other bodies are left untouched.
    """
    lever = point_world - data.xipos[body]
    data.xfrc_applied[body, 0:3] = force_world
    data.xfrc_applied[body, 3:6] = np.array([
        lever[1] * force_world[2] - lever[2] * force_world[1],
        lever[2] * force_world[0] - lever[0] * force_world[2],
        lever[0] * force_world[1] - lever[1] * force_world[0]])


def pin_acceleration(qpos: FloatArray, qvel: FloatArray, qacc: FloatArray,
                     index: JointIndexMap) -> FloatArray:
    """Pinocchio ``v̇`` ``(nv,)`` from MuJoCo's ``qacc`` (free joint: world linear, body angular).

    ``v_B = R_world_baseᵀ v_W`` so ``v̇_B = R_world_baseᵀ a_W − ω_B × v_B``.
    """
    R_world_base = quat_wxyz_to_matrix(qpos[3:7])
    v_base = R_world_base.T @ qvel[0:3]
    w_base = qvel[3:6]
    lin = R_world_base.T @ qacc[0:3] - np.array([
        w_base[1] * v_base[2] - w_base[2] * v_base[1],
        w_base[2] * v_base[0] - w_base[0] * v_base[2],
        w_base[0] * v_base[1] - w_base[1] * v_base[0]])
    return np.concatenate([lin, qacc[3:6], qacc[index.mj_dof]])


class FastStates:
    """Per-step MuJoCo → Pinocchio state conversion for the simulation loop.

    Same results as ``conventions.mujoco_to_pin_q`` / ``mujoco_to_pin_v`` (tested), without
    their batch-shape handling, which costs more than the physics step at 1 kHz.
    """

    def __init__(self, index: JointIndexMap) -> None:
        import mujoco

        self._mju_quat2Mat = mujoco.mju_quat2Mat
        self._mju_mat2Quat = mujoco.mju_mat2Quat
        self.qpos_idx = np.asarray(index.mj_qpos)
        self.dof_idx = np.asarray(index.mj_dof)
        self._mat = np.zeros(9)
        self._quat = np.zeros(4)
        # q (position, quaternion x y z w, joints) and v/v̇ (base six, joints) taken from
        # MuJoCo's arrays in one indexing each (``step_state``, ``step_vdot``)
        self._q_take = np.concatenate([[0, 1, 2, 4, 5, 6, 3], self.qpos_idx]).astype(np.intp)
        self._v_take = np.concatenate([np.arange(6), self.dof_idx]).astype(np.intp)

    def rotation(self, quat_wxyz: FloatArray) -> FloatArray:
        """``R`` (3, 3) of a unit quaternion w x y z."""
        self._mju_quat2Mat(self._mat, np.ascontiguousarray(quat_wxyz, dtype=float))
        return self._mat.reshape(3, 3).copy()

    def quat_wxyz(self, R: FloatArray) -> FloatArray:
        """Unit quaternion w x y z (w ≥ 0) of a rotation matrix."""
        self._mju_mat2Quat(self._quat, np.ascontiguousarray(R, dtype=float).reshape(9))
        return self._quat.copy() if self._quat[0] >= 0 else -self._quat

    def quat_xyzw(self, R: FloatArray) -> tuple[float, float, float, float]:
        """``quat_wxyz(R)`` as the floats x y z w (w ≥ 0) of a message's orientation."""
        self._mju_mat2Quat(self._quat, R.reshape(9))
        w, x, y, z = self._quat.tolist()
        return (x, y, z, w) if w >= 0 else (-x, -y, -z, -w)

    def vdot(self, qpos: FloatArray, qvel: FloatArray, qacc: FloatArray) -> FloatArray:
        """Pinocchio ``v̇`` (nv,) from MuJoCo ``qacc``, as ``pin_acceleration``."""
        return self.vdot_from(self.rotation(qpos[3:7]), qvel, qacc)

    def q_v(self, qpos: FloatArray, qvel: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Pinocchio ``q`` (nq,) and ``v`` (nv,) from MuJoCo ``qpos``, ``qvel``."""
        q, v, _ = self.q_v_rotation(qpos, qvel)
        return q, v

    def q_v_rotation(self, qpos: FloatArray, qvel: FloatArray
                     ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``q_v`` and the base's ``R_world_base`` (3, 3) it computes, which ``vdot_from``
        and the odometry reuse (one quaternion conversion per step instead of three)."""
        q = np.concatenate([qpos[0:3], qpos[4:7], qpos[3:4], qpos[self.qpos_idx]])
        R_world_base = self.rotation(qpos[3:7])
        v = np.concatenate([R_world_base.T @ qvel[0:3], qvel[3:6], qvel[self.dof_idx]])
        return q, v, R_world_base

    def vdot_from(self, R_world_base: FloatArray, qvel: FloatArray, qacc: FloatArray
                  ) -> FloatArray:
        """``vdot`` with the base rotation of this step (``q_v_rotation``) given."""
        v_base = R_world_base.T @ qvel[0:3]
        w = qvel[3:6]
        lin = R_world_base.T @ qacc[0:3] - np.array([
            w[1] * v_base[2] - w[2] * v_base[1], w[2] * v_base[0] - w[0] * v_base[2],
            w[0] * v_base[1] - w[1] * v_base[0]])
        return np.concatenate([lin, qacc[3:6], qacc[self.dof_idx]])

    def step_state(self, qpos: FloatArray, qvel: FloatArray
                   ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``q_v_rotation``'s numbers (bit for bit) in fewer numpy calls: the loop's
        per-step conversion. ``qpos`` (nq_mj,) must be float64 and contiguous."""
        q = qpos[self._q_take]
        self._mju_quat2Mat(self._mat, qpos[3:7])
        R_world_base = self._mat.reshape(3, 3).copy()
        v = qvel[self._v_take]
        v[0:3] = R_world_base.T @ qvel[0:3]
        return q, v, R_world_base

    def step_vdot(self, R_world_base: FloatArray, qvel: FloatArray, qacc: FloatArray
                  ) -> FloatArray:
        """``vdot_from``'s numbers (bit for bit) in fewer numpy calls."""
        bx, by, bz = (R_world_base.T @ qvel[0:3]).tolist()
        ax, ay, az = (R_world_base.T @ qacc[0:3]).tolist()
        wx, wy, wz = qvel[3:6].tolist()
        out = qacc[self._v_take]
        out[0] = ax - (wy * bz - wz * by)
        out[1] = ay - (wz * bx - wx * bz)
        out[2] = az - (wx * by - wy * bx)
        return out


def sole_box(world: MujocoWorld, robot: RobotModel) -> tuple[float, float, float, float, float]:
    """``(x_min, x_max, y_min, y_max, z)`` [m] of the first foot's collision geoms, foot frame.

    The corners of each collision geom's bounding box (``geom_aabb``) of the contact body,
    in the body frame (spheres: the point below the centre); ``z`` is the lowest. The
    controller's centre-of-pressure limits come from it (both feet are assumed alike).
    """
    import mujoco

    model = world.model
    foot = robot.config.contacts[0].frame
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, foot)
    corners: list[FloatArray] = []
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    for g in world.foot_geoms:
        if model.geom_bodyid[g] != body:
            continue
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE:
            # A sphere touches the floor below its centre, not at its bounding box's rim.
            radius = model.geom_size[g, 0]
            corners.append((model.geom_pos[g] - np.array([0.0, 0.0, radius]))[None, :])
            continue
        centre, half = model.geom_aabb[g, 0:3], model.geom_aabb[g, 3:6]
        R_body_geom = quat_wxyz_to_matrix(model.geom_quat[g])
        local = centre + signs * half
        corners.append(local @ R_body_geom.T + model.geom_pos[g])
    if not corners:
        raise SimulationError(f"contact '{robot.config.contacts[0].name}' has no collision "
                              f"geometry on body '{foot}' to take its sole from")
    points = np.vstack(corners)
    lo, hi = points.min(axis=0), points.max(axis=0)
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]), float(lo[2])


class WeldedStates(FastStates):
    """``FastStates`` of a world whose base is welded at ``base_q`` ``(7,)`` (Pinocchio
    position and quaternion x y z w): ``qpos``/``qvel`` hold the joints only, the base is at
    rest there."""

    def __init__(self, index: JointIndexMap, base_q: FloatArray) -> None:
        super().__init__(index)
        self.base_q = np.asarray(base_q, dtype=float).copy()
        self._zero6 = np.zeros(6)
        self._R_base = self.rotation(np.array([base_q[6], base_q[3], base_q[4], base_q[5]]))

    def vdot(self, qpos: FloatArray, qvel: FloatArray, qacc: FloatArray) -> FloatArray:
        return np.concatenate([self._zero6, qacc[self.dof_idx]])

    def q_v(self, qpos: FloatArray, qvel: FloatArray) -> tuple[FloatArray, FloatArray]:
        return (np.concatenate([self.base_q, qpos[self.qpos_idx]]),
                np.concatenate([self._zero6, qvel[self.dof_idx]]))

    def q_v_rotation(self, qpos: FloatArray, qvel: FloatArray
                     ) -> tuple[FloatArray, FloatArray, FloatArray]:
        q, v = self.q_v(qpos, qvel)
        return q, v, self.rotation(np.array([q[6], q[3], q[4], q[5]]))

    def vdot_from(self, R_world_base: FloatArray, qvel: FloatArray, qacc: FloatArray
                  ) -> FloatArray:
        return np.concatenate([self._zero6, qacc[self.dof_idx]])

    def step_state(self, qpos: FloatArray, qvel: FloatArray
                   ) -> tuple[FloatArray, FloatArray, FloatArray]:
        q, v = self.q_v(qpos, qvel)
        return q, v, self._R_base.copy()

    def step_vdot(self, R_world_base: FloatArray, qvel: FloatArray, qacc: FloatArray
                  ) -> FloatArray:
        return self.vdot_from(R_world_base, qvel, qacc)
