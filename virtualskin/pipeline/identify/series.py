"""What identification reads from a dataset: untared δE, kinematic accelerations, bias columns."""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from virtualskin.models.conventions import FloatArray
from virtualskin.models.joints import DEFAULT_SIGN_VELOCITY, sign_smooth
from virtualskin.pipeline import dynamics as dyn
from virtualskin.pipeline.identify.filters import convolve_time, derivative_kernel, kernel_consistent
from virtualskin.pipeline.stages import accel as accel_stage
from virtualskin.pipeline.stages import feet as feet_model
from virtualskin.pipeline.stages import state as state_stage
from virtualskin.pipeline.stages import wrench as wrench_stage

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel

IMU_BIAS_NAMES: tuple[str, ...] = ("imu.bx", "imu.by", "imu.bz")
"""Names of the accelerometer-bias nuisance columns (``bias_columns``), IMU frame."""


class ResidualSeries(NamedTuple):
    """What identification reads from a log: ``t`` (N,) [s], ``q`` (N, nq), ``v`` (N, nv),
    ``a`` (N, nv) kinematic accelerations, ``residual`` (N, nv) untared δE [N, N·m];
    ``nuisance`` (N, nv, n_b): the change of δE per unit of each constant sensor bias named
    in ``nuisance_names`` (``bias_columns``); ``kernel``: the filter ``K`` (odd length, at the
    period of ``t``) that ``a`` carries and that ``residual`` and ``nuisance`` were made
    consistent with (``residual_series``), to give ``identify_payload``; None: no filter;
    ``accel_response`` (N, nv, 3): the change of ``a`` per unit accelerometer bias on each IMU
    axis (``accelerometer_response``; with the bias columns only); ``sample_nuisance``
    (N, nv, k): columns whose unknowns are free at every sample, projected out sample by
    sample by ``identify_payload`` and ``world_load``: the ``J_cᵀ`` of each stance foot
    without an F/T sensor (``foot_columns``, k = 6 per such foot; None: every foot is
    sensed)."""

    t: FloatArray
    q: FloatArray
    v: FloatArray
    a: FloatArray
    residual: FloatArray
    nuisance: FloatArray | None = None
    nuisance_names: tuple[str, ...] = ()
    kernel: FloatArray | None = None
    accel_response: FloatArray | None = None
    sample_nuisance: FloatArray | None = None

    def select(self, mask: NDArray[np.bool_]) -> ResidualSeries:
        """The samples where ``mask`` (N,) is true."""
        return ResidualSeries(self.t[mask], self.q[mask], self.v[mask], self.a[mask], self.residual[mask],
                              None if self.nuisance is None else self.nuisance[mask], self.nuisance_names,
                              self.kernel,
                              None if self.accel_response is None else self.accel_response[mask],
                              None if self.sample_nuisance is None else self.sample_nuisance[mask])


def residual_series(robot: RobotModel, frame: Any, *, biases: bool = True,
                    consistent: bool = True) -> ResidualSeries:
    """Untared δE with kinematic accelerations from a dataset table (``signals.parquet``).

    Runs the ``state`` stage, the ``accel`` stage without its equation-of-motion rows
    (``sigma_eom=None``: the accelerations come from IMU, differentiated gyro, differentiated
    joint velocities and stance contacts alone, so the payload's force is not pulled into
    them) and the ``wrench`` residual without tare. With ``biases``, also the nuisance
    columns of constant F/T and accelerometer biases (``bias_columns``) and the accelerations'
    response to an accelerometer bias (``accelerometer_response``, for ``identify_payload``).

    ``consistent`` (default): every term of the equation carries the filter ``K``
    (``derivative_kernel``) that the ``accel`` stage's Savitzky–Golay derivative puts on the
    gyro and joint rates ("filter both sides"): the accelerometer is filtered by ``K``
    before the ``accel`` solve, so ``â ≈ K * a``, and
    ``δE = [RNEA(q, v, â) − RNEA(q, v, 0)] + K * [RNEA(q, v, 0) − τ − Σ J_sᵀ f_s]``
    (``kernel_consistent``), which is ``K * δE_true`` up to the variation of ``M(q)`` across
    the 0.1 s filter. Otherwise the measured torques and wrenches enter unfiltered against
    low-passed accelerations and the robot's own ``M(q) (â − a)`` is read as payload
    (docs/identify.md). ``kernel`` is returned for ``identify_payload``.
    ``consistent=False``: the plain ``RNEA(q, v, â) − τ − Σ J_sᵀ f_s``.

    A stance foot without an F/T sensor leaves its ground wrench ``J_cᵀ f_c`` in δE; its
    columns (``foot_columns``) come as ``sample_nuisance``, the unknown wrench free at every
    sample (docs/identify.md, "Stock robots (no foot F/T)").
    """
    signals = dyn.signals_from_frame(robot, frame)
    state = state_stage.run_state(robot, signals, state_stage.StateParams())
    accel_params = accel_stage.AccelParams(sigma_eom=None)
    kernel = acceleration_kernel(signals.t, accel_params) if consistent else None
    if kernel is not None:
        signals = replace(signals, imu_acc=convolve_time(signals.imu_acc, kernel))
    accel = accel_stage.run_accel(robot, signals, state, accel_params)
    delta = np.asarray(wrench_stage.residual(robot, signals, state, accel.a))
    if kernel is not None:
        still = np.asarray(wrench_stage.residual(robot, signals, state, np.zeros_like(accel.a)))
        delta = kernel_consistent(delta, still, kernel)
    series = ResidualSeries(signals.t, state.q, state.v, accel.a, delta, kernel=kernel,
                            sample_nuisance=foot_columns(robot, state, kernel))
    if not biases:
        return series
    response = accelerometer_response(robot, signals, state, accel.a, accel_params)
    nuisance, names = bias_columns(robot, signals, state, accel.a, accel_params, kernel, response)
    return series._replace(nuisance=nuisance, nuisance_names=names, accel_response=response)


def foot_columns(robot: RobotModel, state: Any, kernel: FloatArray | None = None) -> FloatArray | None:
    """The columns ``J_cᵀ`` (N, nv, 6 k) of the k contacts without an F/T sensor
    (``feet.unsensed_contacts``; LOCAL contact-frame Jacobians, wrench in the contact frame),
    zero where the state's ``stance`` mask has the foot off the ground, through the filter
    ``kernel`` when given (the foot wrench is a measured-side term of δE, filtered by ``K``
    in ``residual_series``: ``K * (J_cᵀ f_c) ≈ (K * J_cᵀ) f_c`` for a wrench that changes
    slowly across the 0.1 s filter). None when every contact is sensed."""
    contacts = feet_model.unsensed_contacts(robot)
    if not contacts:
        return None
    n = len(state.q)
    n_c = len(robot.config.contacts)
    stance = state.stance if state.stance.shape == (n, n_c) else np.zeros((n, n_c), dtype=bool)
    est = dyn.estimator_model(robot)
    terms = dyn.frame_terms(est, state.q, state.v, dyn.stage_frames(robot, est))
    columns = feet_model.foot_columns(
        feet_model.contact_jacobians(robot, terms.jacobian, terms.frame_ids, contacts),
        stance[:, list(contacts)])
    return convolve_time(columns, kernel) if kernel is not None else columns


def accelerometer_response(robot: RobotModel, signals: Any, state: Any, a: FloatArray, accel_params: Any
                           ) -> FloatArray:
    """``Δa_k`` (N, nv, 3): the change of the kinematic accelerations ``a`` (N, nv) per unit
    accelerometer bias [m/s²] on IMU axis ``k``; the ``accel`` stage is linear in its
    measurements, so it is solved again with the bias added (``accel_params``: the
    ``accel.AccelParams`` that gave ``a``)."""
    out = np.empty((*np.shape(a), 3))
    for k in range(3):
        shifted = signals.imu_acc.copy()
        shifted[:, k] += 1.0
        shifted_a = accel_stage.run_accel(robot, replace(signals, imu_acc=shifted), state, accel_params).a
        out[:, :, k] = shifted_a - a
    return out


def acceleration_kernel(t: FloatArray, accel_params: Any) -> FloatArray:
    """The filter ``K`` (``derivative_kernel``) of the ``accel`` stage's derivative on a log of
    times ``t`` (N,) [s], for ``accel_params`` (an ``accel.AccelParams``)."""
    dt = dyn.sample_period(np.asarray(t, dtype=float))
    window = accel_stage.derivative_window(dt, accel_params.derivative_window_s,
                                           accel_params.derivative_polyorder, len(t))
    return derivative_kernel(dt, window, accel_params.derivative_polyorder)


def bias_columns(robot: RobotModel, signals: Any, state: Any, a: FloatArray, accel_params: Any,
                 kernel: FloatArray | None = None, response: FloatArray | None = None
                 ) -> tuple[FloatArray, tuple[str, ...]]:
    """How δE (N, nv) changes per unit of each constant sensor bias: (N, nv, n_b) and names.

    - ``ft.<sensor>.<axis>`` [per N or N·m]: a constant bias ``e_k`` on an F/T reading (sensor
      frame) adds ``−J_sᵀ e_k`` to δE (``K * (−J_sᵀ e_k)`` with the filter ``kernel``, like
      every measured term of ``residual_series``).
    - ``imu.b<axis>`` [per m/s²]: a constant accelerometer bias changes the kinematic
      accelerations by ``Δa_k`` (the ``accel`` stage is linear in its measurements: solved
      again with the bias added) and δE by ``M(q) Δa_k = RNEA(q, v, a + Δa_k) − RNEA(q, v, a)``
      (a constant passes ``K`` unchanged, so ``signals`` may hold the filtered accelerometer);
      ``response``: ``Δa`` (N, nv, 3) if already computed (``accelerometer_response``).
    - ``friction.<joint>.coulomb`` [per N·m], ``friction.<joint>.viscous`` [per N·m·s/rad]:
      with torques from motor current (``joint_torque.source = "motor_current"``) the
      reported torque carries the drive's friction, ``coulomb sign_smooth(dq) + viscous dq``
      (``models.joints``), so per unit of each a column ``−sign_smooth(dq_j)`` or ``−dq_j`` on
      the joint's row (through ``kernel``), for every joint with a friction prior in the
      config (``friction_columns``).

    Joint-torque offsets are constant per joint row and handled by ``fit_payload`` itself.
    """
    est = dyn.estimator_model(robot)
    terms = dyn.frame_terms(est, state.q, state.v, dyn.stage_frames(robot, est))
    n_ft = len(robot.ft_frame_ids)
    jac = terms.jacobian[:, terms.index(robot.ft_frame_ids)] if n_ft else np.zeros((len(a), 0, 6, robot.nv))
    columns = [-jac[:, s, k, :] for s in range(n_ft) for k in range(6)]
    if kernel is not None:
        columns = [convolve_time(column, kernel) for column in columns]
    names = [f"ft.{sensor.name}.{axis}" for sensor in robot.config.ft_sensors
             for axis in ("fx", "fy", "fz", "tx", "ty", "tz")]
    if response is None:
        response = accelerometer_response(robot, signals, state, a, accel_params)
    base = dyn.rnea(est, state.q, state.v, a)
    for k, name in enumerate(IMU_BIAS_NAMES):
        columns.append(dyn.rnea(est, state.q, state.v, a + response[:, :, k]) - base)
        names.append(name)
    friction, friction_names = friction_columns(robot, state.v, kernel)
    columns.extend(np.moveaxis(friction, 2, 0))
    names.extend(friction_names)
    return np.stack(columns, axis=2), tuple(names)


def friction_columns(robot: RobotModel, v: FloatArray, kernel: FloatArray | None = None
                     ) -> tuple[FloatArray, tuple[str, ...]]:
    """The change of δE (N, nv, n_f) per unit drive friction of each joint with a Coulomb or
    viscous prior, when the torques come from motor current (``bias_columns``), and the
    names; (N, nv, 0) otherwise. ``v`` (N, nv) the state's velocities."""
    torque = robot.config.joint_torque
    v = np.asarray(v, dtype=float)
    n = v.shape[0]
    columns: list[FloatArray] = []
    names: list[str] = []
    if torque.source == "motor_current":
        for j, joint in enumerate(robot.joint_names):
            dq = v[:, 6 + j]
            for kind, prior, feature in (("coulomb", torque.coulomb_of(joint),
                                          sign_smooth(dq, DEFAULT_SIGN_VELOCITY)),
                                         ("viscous", torque.viscous_of(joint), dq)):
                if prior > 0:
                    column = np.zeros((n, robot.nv))
                    column[:, 6 + j] = -feature
                    columns.append(convolve_time(column, kernel) if kernel is not None else column)
                    names.append(f"friction.{joint}.{kind}")
    if not columns:
        return np.zeros((n, robot.nv, 0)), ()
    return np.stack(columns, axis=2), tuple(names)
