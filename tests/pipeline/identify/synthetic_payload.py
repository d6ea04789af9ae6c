"""Synthetic residual series with payloads that come and go: a known answer for detection and fits.

A smooth G1 motion (sums of sines on the joints, the base orientation and height; ``q``, ``v``,
``a`` exact derivatives sample by sample) gives a payload-free residual of white noise and a
constant per-row offset. ``inject_payload`` subtracts a payload's generalized force
``s(t) J_Lᵀ Y_L π`` (``regressor.link_regressors``) with linear ramps ``s`` centred on the
attach and detach times; ``inject_force`` adds a push ``s(t) J_vᵀ F`` on a link. The robot's
own model errors can be imitated by ``model_error``: rigid bodies (any sign of mass) fixed on
links for the whole log.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from tests.states import multisine_motion
from virtualskin.models.conventions import FloatArray
from virtualskin.models.inertia import Payload
from virtualskin.pipeline.identify.regressor import link_regressors, payload_generalized_force
from virtualskin.pipeline.identify.series import ResidualSeries

# A 3 kg backpack on the torso (the simulator's BACKPACK_DEFAULT shape) and a 1.5 kg tool on
# the left wrist.
BACKPACK = Payload("torso_link", 3.0, (-0.10, 0.0, 0.05),
                   (0.0381, 0.0192, 0.0261, 0.002, -0.001, 0.0015))
TOOL = Payload("left_wrist_yaw_link", 1.5, (0.08, 0.0, -0.02), (0.002, 0.003, 0.003, 0.0, 0.0, 0.0))
NOISE_STD = (1.0, 0.3, 0.2)
"""White noise σ of the payload-free residual: base force [N], base moment [N·m], joints [N·m]."""


def excitation_series(robot, *, seed: int = 0, duration: float = 20.0, rate_hz: float = 100.0,
                      amplitude: float = 0.4, noise_std: Sequence[float] = NOISE_STD,
                      offset_std: float = 1.0,
                      model_error: Sequence[tuple[Payload, float]] = ()) -> ResidualSeries:
    """A payload-free ``ResidualSeries`` of ``duration`` [s] at ``rate_hz`` [Hz] (seeded).

    ``amplitude`` [rad]: joint excursion scale; ``noise_std``: ``NOISE_STD``'s layout;
    ``offset_std``: σ of a constant per-row offset [N, N·m] (sensor offsets); ``model_error``:
    ``(body, scale)`` pairs, each body's generalized force times ``scale`` (e.g. −1: the model
    is heavier than the robot by that body) in the residual at every sample.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration, 1.0 / rate_hz)
    n_dof = robot.nv
    q, v, a = multisine_motion(robot, rng, t, amplitude=amplitude, linear=0.05,
                               angular=0.3, sway=0.05, height_channel=2)
    n = len(t)
    sigma = np.concatenate([np.full(3, noise_std[0]), np.full(3, noise_std[1]),
                            np.full(n_dof - 6, noise_std[2])])
    residual = rng.normal(size=(n, n_dof)) * sigma + rng.normal(size=n_dof) * offset_std
    series = ResidualSeries(t, q, v, a, residual)
    for body, scale in model_error:
        series = inject_payload(robot, series, body, None, None, scale=-scale)
    return series


def presence(t: FloatArray, attach: float | None, detach: float | None, ramp_s: float = 0.5) -> FloatArray:
    """``s(t)`` (N,) in [0, 1]: 0 → 1 linearly over ``ramp_s`` [s] centred on ``attach`` [s], back
    to 0 centred on ``detach``; None: present from the start / until the end."""
    t = np.asarray(t, dtype=float)
    half = max(ramp_s, 1e-9) / 2
    up = np.ones_like(t) if attach is None else np.clip((t - attach + half) / (2 * half), 0.0, 1.0)
    down = np.ones_like(t) if detach is None else np.clip((detach + half - t) / (2 * half), 0.0, 1.0)
    return np.asarray(np.minimum(up, down))


def payload_force(robot, series: ResidualSeries, payload: Payload) -> FloatArray:
    """The payload's generalized force ``J_Lᵀ Y_L π`` (N, nv) along the series' motion."""
    reg = link_regressors(robot, series.q, series.v, series.a, [payload.link])[payload.link]
    return payload_generalized_force(reg, payload.params(), robot.nv)


def inject_payload(robot, series: ResidualSeries, payload: Payload, attach: float | None,
                   detach: float | None, ramp_s: float = 0.5, scale: float = 1.0) -> ResidualSeries:
    """``series`` with the payload present per ``presence(t, attach, detach, ramp_s)``:
    ``δE − scale · s(t) J_Lᵀ Y_L π`` (the payload's generalized force is −δE)."""
    s = presence(series.t, attach, detach, ramp_s) * scale
    return series._replace(residual=series.residual - s[:, None] * payload_force(robot, series, payload))


def inject_force(robot, series: ResidualSeries, link: str, force_world: Sequence[float],
                 start: float, stop: float, ramp_s: float = 0.1) -> ResidualSeries:
    """``series`` with an external force ``force_world`` (3,) [N] (world frame) at ``link``'s
    origin between ``start`` and ``stop`` [s] (ramps of ``ramp_s``): ``δE + s(t) J_vᵀ F``
    (``J_v``: the link origin's linear Jacobian, world-aligned)."""
    model = robot.model
    data = model.createData()
    frame = robot.link(link).frame_id
    force = np.asarray(force_world, dtype=float)
    s = presence(series.t, start, stop, ramp_s)
    added = np.zeros_like(series.residual)
    for i in np.flatnonzero(s > 0):
        pin.computeJointJacobians(model, data, series.q[i])
        pin.updateFramePlacements(model, data)
        jac = pin.getFrameJacobian(model, data, frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        added[i] = s[i] * (jac[0:3].T @ force)
    return series._replace(residual=series.residual + added)
