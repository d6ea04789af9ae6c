"""The motor model of a current-sensing drive: the torque it reports, the friction behind it.

A Unitree drive reports ``tau_est``, the torque it computes from its phase current:
``i Kt N`` (current [A] × torque constant [N·m/A] × gear ratio). That is the motor's torque
reflected at the joint, which in the simulated world is MuJoCo's actuator force. The joint
receives it minus the gearbox friction, simulated by MuJoCo as dry friction (``frictionloss``,
a soft constraint) and viscous damping (``damping``) with the config's per-joint priors
(``models.mujoco_model.set_joint_friction``). The drive's torque constant differs from the
true one by a relative error ``ε_j`` drawn once per run and joint, so
``tau_est = (1 + ε_j) τ_motor`` plus current-sensing noise. Load-dependent (efficiency) and
Stribeck friction are not modelled. docs/simulate.md states what is assumed.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from virtualskin.models.conventions import FloatArray

if TYPE_CHECKING:
    import mujoco

    from virtualskin.models.robot import RobotModel

ERROR_CLIP_SIGMAS = 3.0
"""Torque-constant errors are drawn from a normal distribution clipped at this many σ."""
TORQUE_CONSTANT_STREAM = 0x4B74
"""Second seed word of the torque-constant draw (``MotorModel(error_seed=)``): a stream of
its own beside the mass mismatch's draws from the same ``--mismatch-seed``."""
CREEP_AVERAGE_S = 0.2
"""[s] The creep velocity is the mean joint velocity over the last this many seconds."""


def motor_torque(model: mujoco.MjModel, data: mujoco.MjData, actuators: np.ndarray
                 ) -> FloatArray:
    """The motors' torque at the joints ``(n,)`` [N·m]: actuator force × transmission gear.

    ``actuators`` ``(n,)``: actuator ids in model joint order (``MujocoWorld.actuator``).
    Valid after ``mj_step2`` / ``mj_forward`` (the actuation stage).
    """
    return np.asarray(data.actuator_force[actuators] * model.actuator_gear[actuators, 0])


def friction_torque(model: mujoco.MjModel, data: mujoco.MjData, dofs: np.ndarray) -> FloatArray:
    """Dry-friction torque ``(n,)`` [N·m] acting on each joint of ``dofs`` (model order).

    Read from the rows of ``efc_force`` whose ``efc_type`` is ``mjCNSTR_FRICTION_DOF``
    (``efc_id`` is the dof; the row's Jacobian is +1 at that dof); 0 for a joint without
    dry friction. Valid after the constraint stage (``mj_step2`` / ``mj_forward``).
    """
    import mujoco

    per_dof = np.zeros(model.nv)
    rows = np.flatnonzero(np.asarray(data.efc_type) == mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF)
    per_dof[np.asarray(data.efc_id)[rows]] = np.asarray(data.efc_force)[rows]
    return per_dof[dofs]


def damping_torque(data: mujoco.MjData, dofs: np.ndarray) -> FloatArray:
    """Viscous torque ``(n,)`` [N·m] on each joint: ``−damping × q̇`` (MuJoCo ``qfrc_damper``)."""
    return np.asarray(data.qfrc_damper[dofs])


class MotorModel:
    """The drives' ``tau_est`` of one run: torque-constant errors drawn at construction.

    ``n_joints``: number of drives; ``torque_constant_error``: relative 1σ of each drive's
    torque constant (the config's ``[joint_torque] torque_constant_error``; 0: exact);
    ``noise``: white current-sensing noise per sample, expressed at the joint [N·m] (0:
    none); ``seed``: seeds the noise generator (``numpy.random.default_rng``);
    ``error_seed``: seeds the torque-constant errors, a property of the simulated robot's
    drives, not of a run (``simulate`` passes ``--mismatch-seed``, so that a calibration log
    and a push log of one robot share them); None: drawn from ``seed`` too.
    """

    def __init__(self, n_joints: int, torque_constant_error: float, noise: float, seed: int,
                 error_seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)
        errors = self.rng if error_seed is None else np.random.default_rng(
            [error_seed, TORQUE_CONSTANT_STREAM])
        draw = np.clip(errors.standard_normal(n_joints), -ERROR_CLIP_SIGMAS,
                       ERROR_CLIP_SIGMAS)
        self.constant_error: FloatArray = torque_constant_error * draw
        """Relative error ``ε`` ``(n_joints,)`` of each drive's torque constant."""
        self.noise = noise

    def tau_est(self, torque_motor: FloatArray) -> FloatArray:
        """Reported torques ``(n_joints,)`` [N·m] from the motors' torques at the joints.

        ``tau_est = (1 + ε) τ_motor`` (+ noise): the current the motor draws for
        ``τ_motor``, times the torque constant the drive assumes and the gear ratio.
        """
        reported = (1.0 + self.constant_error) * torque_motor
        if self.noise:
            reported = reported + self.noise * self.rng.standard_normal(len(reported))
        return np.asarray(reported)


def creep_velocity(robot: RobotModel, load_fraction: float = 0.5, *, timestep: float = 0.001,
                   duration: float = 1.0, solref: tuple[float, float] | None = None,
                   solimp: tuple[float, ...] | None = None) -> FloatArray:
    """Creep ``(n_joints,)`` [rad/s] of each joint loaded at ``load_fraction`` of its Coulomb level.

    The robot's world with its friction priors, base fixed (no free joint), no floor, no
    gravity; every joint with dry friction is loaded by a constant torque
    ``load_fraction × coulomb`` (``qfrc_applied``) from rest, and the result is its mean
    velocity over the last ``CREEP_AVERAGE_S`` of ``duration`` [s]. A hard dry friction would
    give 0 below the Coulomb level; MuJoCo's soft constraint creeps. ``solref``/``solimp``
    replace the simulator's ``solreffriction``/``solimpfriction`` (to compare settings).
    """
    import mujoco

    from virtualskin.models.mujoco_model import build_spec, compile_world

    spec, dropped = build_spec(robot, floor=False, timestep=timestep, joint_friction=True)
    spec.option.gravity = [0.0, 0.0, 0.0]
    spec.delete(spec.joint("root"))
    for name in robot.joint_names:
        joint = spec.joint(name)
        if solref is not None:
            joint.solref_friction = list(solref)
        if solimp is not None:
            joint.solimp_friction = list(solimp)
    world = compile_world(robot, spec, dropped)
    model, data = world.model, mujoco.MjData(world.model)
    dofs = world.index.mj_dof
    coulomb = np.array([robot.config.joint_torque.coulomb_of(n) for n in robot.joint_names])
    data.qfrc_applied[dofs] = load_fraction * coulomb
    steps = round(duration / timestep)
    window = max(1, round(CREEP_AVERAGE_S / timestep))
    total = np.zeros(len(dofs))
    for step in range(steps):
        mujoco.mj_step(model, data)
        if step >= steps - window:
            total += data.qvel[dofs]
    return total / window
