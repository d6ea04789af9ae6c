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
