"""The payload regressor ``J_Lᵀ Y_L``: a payload's generalized force per unit dynamic parameter.

A rigid payload fixed on link L adds to the inverse dynamics ``φ = J_Lᵀ Y_L(v_L, a_L) π``
(``(nv,)``): ``J_L`` is L's frame Jacobian in L's local frame, ``Y_L`` the ``6 × 10`` body
regressor of Pinocchio (``[force; moment]`` in L's frame) and ``π`` the ten parameters about
L's origin (``virtualskin.models.inertia.PARAM_NAMES``). ``J_Lᵀ`` is non-zero only on the rows
of the DoFs that support L (the base and the joints between the base and L).

A body held by two links A and B (``holder_name``: ``"A+B"``) is one rigid body with ``π``
about A's frame: the robot supplies its wrench ``Y_A π`` through A and B together, split by
an unknown internal wrench ``w`` per sample (B's share, in B's frame). Its generalized force
is ``J_Aᵀ Y_A π + (J_B − X_BA J_A)ᵀ w``, ``X_BA`` the motion transform from A's frame to B's:
the internal wrench only works on the motion of B relative to A (``LinkRegressor.internal``).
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
    """The payload regressor of one link (or pair of links) over time.

    ``rows``: (k,) DoF indices where ``J_Lᵀ`` can be non-zero (base and the joints above L;
    of a pair, above either link). ``regressor``: (N, k, 10): generalized force [N, N·m] per
    unit parameter, so that the payload's generalized force on those rows is ``regressor @ π``.
    ``omega_link``: (N, 3) angular velocity of L (of a pair, of A) in its own frame [rad/s]
    (excitation check). ``internal``: of a pair, (N, k, 6) the generalized force per unit
    internal wrench ``(J_B − X_BA J_A)ᵀ`` [N, N·m per N, N·m of B's frame], the per-sample
    nuisance of the fit; None for one link.
    """

    link: str
    rows: IntArray
    regressor: FloatArray
    omega_link: FloatArray
    internal: FloatArray | None = None


HOLDER_SEPARATOR = "+"
"""Joins the two links of a body held by two links: ``"A+B"`` (``holder_name``)."""


def holder_links(name: str) -> tuple[str, ...]:
    """The links of a payload holder name: ``("A",)`` or ``("A", "B")`` for ``"A+B"``."""
    parts = tuple(part.strip() for part in name.split(HOLDER_SEPARATOR))
    if len(parts) > 2 or not all(parts) or len(set(parts)) != len(parts):
        raise PipelineError(f"'{name}' is not a link nor a pair of two different links "
                            f"'A{HOLDER_SEPARATOR}B'")
    return parts


def holder_name(links: Sequence[str]) -> str:
    """The holder name of one link or a pair (``"A+B"``)."""
    return HOLDER_SEPARATOR.join(links)


def check_holder(robot: RobotModel, name: str) -> tuple[str, ...]:
    """The links of ``name`` (``holder_links``), each checked on ``robot`` (a ModelError lists
    the valid links)."""
    links = holder_links(name)
    for link in links:
        robot.link(link)
    return links


def link_rows(robot: RobotModel, link: str) -> IntArray:
    """DoF indices ``(k,)`` that support ``link`` (of a pair ``"A+B"``, either link): the
    free-flyer's 6 and each joint above it."""
    model = robot.model
    rows: set[int] = set()
    for name in holder_links(link):
        for j in model.supports[robot.link(name).joint_id]:
            if j == 0:
                continue
            start, width = int(model.idx_vs[j]), int(model.nvs[j])
            rows.update(range(start, start + width))
    return np.array(sorted(rows), dtype=np.int64)


def link_regressors(robot: RobotModel, q: FloatArray, v: FloatArray, a: FloatArray,
                    links: Sequence[str]) -> dict[str, LinkRegressor]:
    """Payload regressors ``J_Lᵀ Y_L`` of several links over N samples, one RNEA per sample.

    ``q``: (N, nq), ``v``: (N, nv), ``a``: (N, nv) generalized positions, velocities and
    accelerations (Pinocchio conventions, ``a = v̇``). Gravity is the model's. A name
    ``"A+B"`` is a body held by two links (``π`` about A's frame, ``internal`` columns).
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
    frames = {name: [robot.link(part).frame_id for part in holder_links(name)] for name in links}
    rows = {name: link_rows(robot, name) for name in links}
    out_y = {name: np.empty((n, len(rows[name]), 10)) for name in links}
    out_w = {name: np.empty((n, 3)) for name in links}
    out_i = {name: np.empty((n, len(rows[name]), 6)) for name in links if len(frames[name]) == 2}
    for i in range(n):
        pin.computeJointJacobians(model, data, q[i])
        pin.rnea(model, data, q[i], v[i], a[i])
        if out_i:
            pin.updateFramePlacements(model, data)
        for name in links:
            fid = frames[name][0]
            Y = pin.frameBodyRegressor(model, data, fid)
            J = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL)[:, rows[name]]
            out_y[name][i] = J.T @ Y
            out_w[name][i] = J[3:6] @ v[i, rows[name]]
            if name in out_i:
                other = frames[name][1]
                J_b = pin.getFrameJacobian(model, data, other, pin.ReferenceFrame.LOCAL)[:, rows[name]]
                X_ba = data.oMf[other].actInv(data.oMf[fid]).action  # A's twist -> B's frame
                out_i[name][i] = (J_b - X_ba @ J).T
    return {name: LinkRegressor(name, rows[name], out_y[name], out_w[name], out_i.get(name))
            for name in links}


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
    (sample indices, multiples of ``pre``); of a pair, its ``internal`` columns alike.

    ``presence``: (N,) in [0, 1], the share of the payload present at each sample; the
    regressor is multiplied by it before filtering (None: 1 everywhere), the internal columns
    by whether it is there at all (no internal wrench without the body).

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
    internal = full.internal
    if internal is not None:
        if presence is not None:
            internal = internal * (np.asarray(presence, dtype=float)[grid] > 0)[:, None, None]
        internal = lowpass(internal, dt * pre, lowpass_hz)[at]
    return full._replace(regressor=lowpass(regressor, dt * pre, lowpass_hz)[at],
                         omega_link=full.omega_link[at], internal=internal)


def embed_internal(reg: LinkRegressor, rows: IntArray) -> FloatArray | None:
    """A pair's internal columns ``(N, len(rows), 6)`` on ``rows`` (zeros where it has none);
    None for one link."""
    if reg.internal is None:
        return None
    out = np.zeros((reg.internal.shape[0], len(rows), reg.internal.shape[2]))
    position = {int(r): i for i, r in enumerate(rows)}
    out[:, [position[int(r)] for r in reg.rows]] = reg.internal
    return out


def embed_rows(reg: LinkRegressor, rows: IntArray) -> FloatArray:
    """The link's regressor ``(N, len(rows), 10)`` on ``rows`` (zeros where it has none)."""
    out = np.zeros((reg.regressor.shape[0], len(rows), 10))
    position = {int(r): i for i, r in enumerate(rows)}
    out[:, [position[int(r)] for r in reg.rows]] = reg.regressor
    return out
