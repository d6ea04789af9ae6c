"""The payload regressor ``J_Lᵀ Y_L``: a payload's generalized force per unit dynamic parameter.

A rigid payload fixed on link L adds to the inverse dynamics ``φ = J_Lᵀ Y_L(v_L, a_L) π``
(``(nv,)``): ``J_L`` is L's frame Jacobian in L's local frame, ``Y_L`` the ``6 × 10`` body
regressor of Pinocchio (``[force; moment]`` in L's frame) and ``π`` the ten parameters about
L's origin (``virtualskin.models.inertia.PARAM_NAMES``). ``J_Lᵀ`` is non-zero only on the rows
of the DoFs that support L (the base and the joints between the base and L).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numpy.typing import NDArray

from virtualskin.errors import PipelineError
from virtualskin.models.conventions import FloatArray
from virtualskin.pipeline.identify.filters import decimated_kernel, kernel_consistent, lowpass

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel

IntArray = NDArray[np.int64]


class LinkRegressor(NamedTuple):
    """The payload regressor of one link over time.

    ``rows``: (k,) DoF indices where ``J_Lᵀ`` can be non-zero (base and the joints above L).
    ``regressor``: (N, k, 10): generalized force [N, N·m] per unit parameter, so that the
    payload's generalized force on those rows is ``regressor @ π``.
    ``omega_link``: (N, 3) angular velocity of L in its own frame [rad/s] (excitation check).
    """

    link: str
    rows: IntArray
    regressor: FloatArray
    omega_link: FloatArray


def link_rows(robot: RobotModel, link: str) -> IntArray:
    """DoF indices ``(k,)`` that support ``link``: the free-flyer's 6 and each joint above it."""
    model = robot.model
    joint_id = robot.link(link).joint_id
    rows: list[int] = []
    for j in model.supports[joint_id]:
        if j == 0:
            continue
        start, width = int(model.idx_vs[j]), int(model.nvs[j])
        rows.extend(range(start, start + width))
    return np.array(sorted(rows), dtype=np.int64)


def link_regressors(robot: RobotModel, q: FloatArray, v: FloatArray, a: FloatArray,
                    links: Sequence[str]) -> dict[str, LinkRegressor]:
    """Payload regressors ``J_Lᵀ Y_L`` of several links over N samples, one RNEA per sample.

    ``q``: (N, nq), ``v``: (N, nv), ``a``: (N, nv) generalized positions, velocities and
    accelerations (Pinocchio conventions, ``a = v̇``). Gravity is the model's.
    """
    import pinocchio as pin

    q = np.atleast_2d(np.asarray(q, dtype=float))
    v = np.atleast_2d(np.asarray(v, dtype=float))
    a = np.atleast_2d(np.asarray(a, dtype=float))
    n = q.shape[0]
    if q.shape != (n, robot.nq) or v.shape != (n, robot.nv) or a.shape != (n, robot.nv):
        raise PipelineError(f"q, v, a must be (N, {robot.nq}), (N, {robot.nv}), (N, {robot.nv}); "
                            f"got {q.shape}, {v.shape}, {a.shape}")
    model = robot.model
    data = model.createData()
    frames = {name: robot.link(name).frame_id for name in links}
    rows = {name: link_rows(robot, name) for name in links}
    out_y = {name: np.empty((n, len(rows[name]), 10)) for name in links}
    out_w = {name: np.empty((n, 3)) for name in links}
    for i in range(n):
        pin.computeJointJacobians(model, data, q[i])
        pin.rnea(model, data, q[i], v[i], a[i])
        for name in links:
            fid = frames[name]
            Y = pin.frameBodyRegressor(model, data, fid)
            J = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL)[:, rows[name]]
            out_y[name][i] = J.T @ Y
            out_w[name][i] = J[3:6] @ v[i, rows[name]]
    return {name: LinkRegressor(name, rows[name], out_y[name], out_w[name]) for name in links}


def payload_generalized_force(regressor: LinkRegressor, params: FloatArray, nv: int) -> FloatArray:
    """The payload's generalized force ``(N, nv)`` on the robot's inverse dynamics (``= −δE``)."""
    out = np.zeros((regressor.regressor.shape[0], nv))
    out[:, regressor.rows] = regressor.regressor @ np.asarray(params, dtype=float)
    return out


def row_groups(rows: IntArray) -> IntArray:
    """Report group of each DoF row: 0 base force, 1 base moment, 2 joints."""
    rows = np.asarray(rows, dtype=np.int64)
    return np.where(rows < 3, 0, np.where(rows < 6, 1, 2)).astype(np.int64)


def weight_groups(rows: IntArray) -> IntArray:
    """WLS group of each DoF row: every row its own group (base axes differ in model error)."""
    return np.arange(len(np.asarray(rows)), dtype=np.int64)


REGRESSOR_RATE_HZ = 200.0
"""The regressor is evaluated at about this rate (at least) before filtering: it is built
from smooth signals (differentiated velocities), so decimating it costs nothing, while δE,
which carries white sensor noise, is filtered at the full rate."""


def sampling_strides(n: int, dt: float, max_samples: int) -> tuple[int, int]:
    """(pre, stride): the regressor's decimation and the final subsampling (a multiple of it)
    of ``n`` samples of period ``dt`` [s], keeping at most about ``max_samples``."""
    pre = max(1, int(1.0 / (dt * REGRESSOR_RATE_HZ)))
    stride = pre * max(1, math.ceil(n / pre / max(max_samples, 1)))
    return pre, stride


def prepared_regressor(robot: RobotModel, q: FloatArray, v: FloatArray, a: FloatArray, link: str,
                       dt: float, lowpass_hz: float | None, keep: IntArray, pre: int = 1,
                       kernel: FloatArray | None = None, presence: FloatArray | None = None
                       ) -> LinkRegressor:
    """One link's regressor on every ``pre``-th sample, low-passed, then taken at ``keep``
    (sample indices, multiples of ``pre``).

    ``presence``: (N,) in [0, 1], the share of the payload present at each sample; the
    regressor is multiplied by it before filtering (None: 1 everywhere).

    ``kernel``: the filter ``K`` (at period ``dt``) that the accelerations ``a`` carry
    (``derivative_kernel``); the regressor is then ``Y(q, v, a) − Y(q, v, 0) + K * Y(q, v, 0)``
    (``kernel_consistent``), like the residual of ``residual_series``. None: ``Y(q, v, a)``.
    """
    grid = np.arange(0, len(q), pre)
    full = link_regressors(robot, q[grid], v[grid], a[grid], [link])[link]
    regressor = full.regressor
    if kernel is not None:
        still = link_regressors(robot, q[grid], v[grid], np.zeros((len(grid), robot.nv)), [link])[link]
        still_regressor = still.regressor
        if presence is not None:
            regressor = regressor * np.asarray(presence, dtype=float)[grid, None, None]
            still_regressor = still_regressor * np.asarray(presence, dtype=float)[grid, None, None]
        regressor = kernel_consistent(regressor, still_regressor, decimated_kernel(kernel, pre))
    elif presence is not None:
        regressor = regressor * np.asarray(presence, dtype=float)[grid, None, None]
    at = keep // pre
    return full._replace(regressor=lowpass(regressor, dt * pre, lowpass_hz)[at],
                         omega_link=full.omega_link[at])


def embed_rows(reg: LinkRegressor, rows: IntArray) -> FloatArray:
    """The link's regressor ``(N, len(rows), 10)`` on ``rows`` (zeros where it has none)."""
    out = np.zeros((reg.regressor.shape[0], len(rows), 10))
    position = {int(r): i for i, r in enumerate(rows)}
    out[:, [position[int(r)] for r in reg.rows]] = reg.regressor
    return out
