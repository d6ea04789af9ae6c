"""Random robot states for tests that compare against an independent dynamics."""

from __future__ import annotations

import numpy as np
import pinocchio as pin


def random_state(robot, rng):
    """A random configuration (base anywhere, any orientation, joints within ±2 rad and their
    limits) and velocity (N(0, 2²) per DoF): ``(q, v)``."""
    q = pin.neutral(robot.model).copy()
    q[0:3] = rng.normal(size=3)
    quat = rng.normal(size=4)
    q[3:7] = quat / np.linalg.norm(quat)
    lower, upper = robot.joint_limits()
    q[7:] = rng.uniform(np.maximum(lower, -2.0), np.minimum(upper, 2.0))
    return q, rng.normal(size=robot.nv) * 2.0


def multisine_motion(robot, rng, t, *, amplitude=0.4, linear=0.3, angular=0.5, sway=0.0,
                     height_channel=0):
    """A smooth motion over times ``t`` (N,) [s]: on every DoF a sum of three sines (periods
    1.1–6.7 s, random phases, amplitudes ``amplitude`` × U(0.3, 1) / 3), drawn from ``rng``
    in that order. Joints follow their sine ``x``; the base bobs (height 0.75 m + 0.05 m × the
    sine of DoF ``height_channel``), sways by ``sway`` × the x/y DoFs' sines [m] and turns by
    ``angular`` × the roll/pitch/yaw DoFs' sines [rad]. ``v`` and ``a``: the exact derivatives
    for the joints and the angles' rates scaled alike, the base's linear ones ``linear`` × the
    x/y/z sines' derivatives (a plausible sample set: the regressor identity holds sample by
    sample, so the base's v and a need not integrate q). Returns ``q (N, nq), v, a (N, nv)``."""
    n_comp = 3
    freq = rng.uniform(0.15, 0.9, size=(robot.nv, n_comp))
    phase = rng.uniform(0, 2 * np.pi, size=(robot.nv, n_comp))
    amp = amplitude * rng.uniform(0.3, 1.0, size=(robot.nv, n_comp)) / n_comp
    w = 2 * np.pi * freq
    arg = w[None] * t[:, None, None] + phase[None]
    x = np.sum(amp * np.sin(arg), axis=2)
    dx = np.sum(amp * w * np.cos(arg), axis=2)
    ddx = -np.sum(amp * w**2 * np.sin(arg), axis=2)
    n = len(t)
    q = np.zeros((n, robot.nq))
    v = np.zeros((n, robot.nv))
    a = np.zeros((n, robot.nv))
    q[:, 0:2] = sway * x[:, 0:2]
    q[:, 2] = 0.75 + 0.05 * x[:, height_channel]
    rpy = angular * x[:, 3:6]
    q[:, 3:7] = np.array([pin.Quaternion(pin.rpy.rpyToMatrix(*r)).coeffs() for r in rpy])
    v[:, 0:3] = linear * dx[:, 0:3]
    v[:, 3:6] = angular * dx[:, 3:6]
    a[:, 0:3] = linear * ddx[:, 0:3]
    a[:, 3:6] = angular * ddx[:, 3:6]
    q[:, 7:] = x[:, 6:]
    v[:, 6:] = dx[:, 6:]
    a[:, 6:] = ddx[:, 6:]
    return q, v, a
