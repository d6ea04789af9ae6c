"""Batched rigid-body dynamics for the estimation stages: the input signals and Pinocchio over samples.

Three things live here, shared by ``state``, ``accel``, ``wrench``, ``momentum`` and ``locate``:

- ``Signals``: the plain arrays a stage reads, extracted from a dataset by
  ``signals_from_frame`` (columns of DESIGN.md, "The dataset").
- ``EstimatorModel``: the robot's Pinocchio model with the inertia of what hangs below each
  force/torque sensor removed. A foot F/T sensor measures the wrench between the leg and the
  foot, so the estimator treats the foot as massless and applies the measured wrench (below
  on above, sensor frame, about the sensor origin) at the sensor frame; this is exactly
  equivalent to adding the foot's inertial wrench to the reading to get the ground wrench
  (docs/estimator.md, "F/T sensors and the foot").
- Batched kernels: RNEA and the per-sample frame terms (``crba``, frame Jacobians and
  their drift, placements) over samples in the compiled kernels of ``kernels`` (C++ against
  Pinocchio's API, ``threads`` threads), with Pinocchio's own paths kept as the reference
  they are tested against (``rnea_reference``: ``pin.ModelPool`` + ``pin.rneaInParallel``;
  the Python loops ``frame_terms_reference``, ``joint_jacobians_reference``). ``StateTerms`` holds the
  result for one state: built once per estimator run and handed to every stage that needs
  it, never persisted.
"""
from __future__ import annotations

import threading
import xml.etree.ElementTree as ET
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from functools import cached_property
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
import pinocchio as pin

from virtualskin.data import schema
from virtualskin.errors import PipelineError
from virtualskin.models.conventions import (
    FloatArray,
    quat_normalize,
    quat_wxyz_to_matrix,
    quat_xyzw_to_wxyz,
    symmetrized_from_upper,
)
from virtualskin.pipeline import kernels
from virtualskin.pipeline.kernels import FrameTerms

__all__ = ["FrameTerms"]  # defined in kernels (which dynamics imports), part of this API

if TYPE_CHECKING:
    import pandas as pd

    from virtualskin.models.robot import RobotModel

VERSION = "1"

T = TypeVar("T")
R = TypeVar("R")

RNEA_THREADS = 2
"""Default threads of Pinocchio's parallel RNEA and of the compiled frame-terms kernels
(``estimator_model(threads=...)``)."""
BLAS_THREADS = 1
"""Default BLAS threads while the estimator runs (``blas_threads``)."""


def blas_threads(limit: int = BLAS_THREADS) -> Any:
    """A context limiting numpy's (and scipy's) BLAS to ``limit`` threads (threadpoolctl).

    The estimator's matrix products are small (at most nv columns, over chunks of samples):
    extra BLAS threads buy nothing and stall every product when another process holds a core
    (docs/estimator.md, "BLAS threads"). Entered by ``estimate`` and ``vskin bench``.
    """
    import scipy.linalg  # noqa: F401  (loads scipy's own OpenBLAS: limits reach loaded ones only)
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=limit, user_api="blas")



def pulled_on_threads(items: Sequence[T], task: Callable[[T], R], threads: int,
                      on_caller: Callable[[int], None] | None = None) -> list[R]:
    """``task(item)`` for every item (their results, in ``items``' order), on ``threads``
    threads: the calling one and ``threads`` − 1 pool threads each take the next item when
    done with the last, so a faster or less busy core takes more of them and one the machine
    does not schedule soon leaves its share to the others (the compiled chunks of ``accel``
    and ``locate``; the C++ kernels take their blocks the same way).

    ``on_caller(k)``: called on the calling thread just before it runs item ``k`` (progress
    lines come from there only). An error stops the taking; it is raised once the threads
    are done.
    """
    results: list[Any] = [None] * len(items)
    taken = iter(range(len(items)))
    lock = threading.Lock()
    stop = threading.Event()
    caller = threading.get_ident()

    def work() -> None:
        while not stop.is_set():
            with lock:
                k = next(taken, -1)
            if k < 0:
                return
            if on_caller is not None and threading.get_ident() == caller:
                on_caller(k)
            try:
                results[k] = task(items[k])
            except BaseException:
                stop.set()
                raise

    threads = max(1, min(threads, len(items)))
    if threads == 1:
        work()
        return results
    with ThreadPoolExecutor(threads - 1) as pool:
        others = [pool.submit(work) for _ in range(threads - 1)]
        try:
            work()
        finally:
            for future in others:
                future.result()
    return results

# --------------------------------------------------------------------------- signals
@dataclass(frozen=True)
class Signals:
    """The measured signals of one log, as arrays over its ``N`` samples.

    ``t``: (N,) time since the first sample [s].
    ``q_joints``, ``dq_joints``: (N, nj) joint positions [rad] and velocities [rad/s], model order.
    ``tau_joints``: (N, nj) measured joint torques [N·m].
    ``ft``: (N, n_ft, 6) wrench ``fx fy fz tx ty tz`` of each F/T sensor (``config.ft_sensors``
    order) exerted by what lies below the sensor on the robot above, in the sensor frame,
    about its origin [N, N·m]; the config's sign is already applied.
    ``imu_acc``: (N, 3) proper acceleration ``R_WSᵀ (p̈_S − g)`` in the IMU frame S [m/s²].
    ``imu_gyro``: (N, 3) angular velocity of S in S [rad/s].
    ``imu_quat_wxyz``: (N, 4) orientation of S in the world, w x y z.
    ``base``: the log's own base-state estimate (odometry) or None: ``pos`` (N, 3) p_WB [m],
    ``quat_wxyz`` (N, 4) orientation of B in W, ``lin_vel_base`` (N, 3) linear velocity of
    the base origin in B [m/s], ``ang_vel_base`` (N, 3) angular velocity of B in B [rad/s].
    """

    t: FloatArray
    q_joints: FloatArray
    dq_joints: FloatArray
    tau_joints: FloatArray
    ft: FloatArray
    imu_acc: FloatArray
    imu_gyro: FloatArray
    imu_quat_wxyz: FloatArray
    base: dict[str, FloatArray] | None = None

    @property
    def n_samples(self) -> int:
        return int(self.t.shape[0])

    def __post_init__(self) -> None:
        n = self.t.shape[0]
        shapes = {"q_joints": 2, "dq_joints": 2, "tau_joints": 2, "ft": 3, "imu_acc": 2,
                  "imu_gyro": 2, "imu_quat_wxyz": 2}
        for name, ndim in shapes.items():
            value = getattr(self, name)
            if value.ndim != ndim or value.shape[0] != n:
                raise PipelineError(f"signals: '{name}' has shape {value.shape}, expected "
                                    f"{ndim} dimensions with {n} samples first")
        if self.base is not None:
            for key, width in (("pos", 3), ("quat_wxyz", 4), ("lin_vel_base", 3),
                               ("ang_vel_base", 3)):
                if key not in self.base or self.base[key].shape != (n, width):
                    raise PipelineError(f"signals: base['{key}'] must have shape ({n}, {width})")


def _columns(df: pd.DataFrame, names: list[str], what: str) -> FloatArray:
    missing = [c for c in names if c not in df.columns]
    if missing:
        prefix = names[0].split(".")[0] + "."
        present = sorted(c for c in df.columns if str(c).startswith(prefix))
        head = ", ".join(missing[:5]) + (", ..." if len(missing) > 5 else "")
        if len(missing) == len(names) and not present:
            listing = ", ".join(sorted({str(c).split(".")[0] + ".*" if "." in str(c) else str(c)
                                        for c in df.columns}))
            raise PipelineError(f"dataset has no {what} columns ({prefix}*); it has: {listing}")
        raise PipelineError(f"dataset lacks {len(missing)} {what} column(s): {head}; "
                            f"{prefix}* present: {', '.join(present[:8])}"
                            + (", ..." if len(present) > 8 else ""))
    values = df[names].to_numpy(dtype=float)
    if not np.all(np.isfinite(values)):
        bad = [c for c in names if not np.all(np.isfinite(df[c].to_numpy(dtype=float)))]
        raise PipelineError(f"dataset has non-finite values in {what} columns: "
                            + ", ".join(bad[:5]))
    return values


def _all_columns(df: pd.DataFrame, groups: dict[str, list[str]], position: dict[Any, int]
                 ) -> dict[str, FloatArray] | None:
    """Every group's columns (N, k) in one extraction from the table, taken by their
    ``position`` among its columns (no name lookup in the table's index), or None when one
    is missing, a name is not unique, or a value is not finite (then ``_columns`` says
    which, group by group)."""
    names = [name for group in groups.values() for name in group]
    if len(position) != df.shape[1] or not all(name in position for name in names):
        return None
    values = df.take([position[name] for name in names], axis=1).to_numpy(dtype=float)
    if not np.all(np.isfinite(values)):
        return None
    out, start = {}, 0
    for key, group in groups.items():
        # column-major, as pandas returns one group's columns: downstream reductions and
        # products then see the same memory layout, hence give the same bits
        out[key] = np.asfortranarray(values[:, start:start + len(group)])
        start += len(group)
    return out


def signals_from_frame(robot: RobotModel, df: pd.DataFrame) -> Signals:
    """Extract the stage inputs from a dataset table (columns of DESIGN.md, "The dataset").

    Joint columns are read in the model's joint order, F/T sensors in ``config.ft_sensors``
    order with the config's ``sign`` applied; the ``base.*`` odometry is optional (``base``
    is None when none of its columns exist). Raises ``PipelineError`` naming what is missing.
    """
    position = {name: i for i, name in enumerate(df.columns.tolist())}
    if "t" not in position:
        raise PipelineError("dataset has no 't' column")
    if len(df) < 2:
        raise PipelineError(f"dataset has {len(df)} sample(s); the estimator needs at least 2")
    joints = list(robot.joint_names)
    sensors = robot.config.ft_sensors
    groups = {kind: list(schema.joint_columns(kind, joints)) for kind in schema.JOINT_KINDS}
    groups.update({f"ft{i}": list(schema.ft_columns(sensor.name))
                   for i, sensor in enumerate(sensors)})
    groups["imu"] = list(schema.IMU_COLUMNS)
    base_names = list(schema.BASE_COLUMNS)
    if any(c in position for c in base_names):
        groups["base"] = base_names
    # 't' in the same extraction; its own checks come before any other column's
    values = _all_columns(df, {"t": ["t"], **groups}, position)
    t = values["t"][:, 0] if values is not None else df["t"].to_numpy(dtype=float)
    if np.any(np.diff(t) <= 0):
        raise PipelineError("dataset column 't' is not strictly increasing")
    if values is None:  # something is missing or not finite: say what, group by group
        what = {"q": "joint position", "dq": "joint velocity", "tau": "joint torque",
                "imu": "IMU", "base": "base odometry"}
        values = {key: _columns(df, names, what.get(key, "force/torque"))
                  for key, names in groups.items()}
    q_joints, dq_joints, tau_joints = values["q"], values["dq"], values["tau"]
    ft = np.stack([sensor.sign * values[f"ft{i}"] for i, sensor in enumerate(sensors)],
                  axis=1) if sensors else np.zeros((len(df), 0, 6))
    imu = values["imu"]
    base: dict[str, FloatArray] | None = None
    if "base" in values:
        odometry = values["base"]
        base = {"pos": odometry[:, 0:3], "quat_wxyz": quat_normalize(odometry[:, 3:7]),
                "lin_vel_base": odometry[:, 7:10], "ang_vel_base": odometry[:, 10:13]}
    return Signals(t=t, q_joints=q_joints, dq_joints=dq_joints, tau_joints=tau_joints, ft=ft,
                   imu_acc=imu[:, 0:3], imu_gyro=imu[:, 3:6],
                   imu_quat_wxyz=quat_normalize(imu[:, 6:10]), base=base)


def check_signals(robot: RobotModel, signals: Signals, *,
                  state_shapes: tuple[tuple[int, ...], ...] = ()) -> None:
    """Raise ``PipelineError`` unless ``signals`` (and a state's arrays) fit ``robot``."""
    nj = robot.nv - 6
    n_ft = len(robot.config.ft_sensors)
    if signals.q_joints.shape[1] != nj or signals.dq_joints.shape[1] != nj \
            or signals.tau_joints.shape[1] != nj:
        raise PipelineError(f"signals have {signals.q_joints.shape[1]} joints; {robot.name} "
                            f"has {nj}")
    if signals.ft.shape[1:] != (n_ft, 6):
        raise PipelineError(f"signals have {signals.ft.shape[1]} F/T sensors; {robot.name} has "
                            f"{n_ft} ({', '.join(s.name for s in robot.config.ft_sensors)})")
    for shape in state_shapes:
        if shape[0] != signals.n_samples:
            raise PipelineError(f"state has {shape[0]} samples, signals {signals.n_samples}: "
                                "they come from different runs")


def sample_period(t: FloatArray, *, jitter: float = 0.05) -> float:
    """The median sample period of ``t`` (N,) [s]; raises when sampling is far from uniform.

    ``jitter``: the largest tolerated relative deviation of a period from the median (a log
    with gaps must be cut into segments before filtered differentiation).
    """
    dt = np.diff(np.asarray(t, dtype=float))
    period = float(np.median(dt))
    worst = float(np.max(np.abs(dt - period)) / period)
    if worst > jitter:
        raise PipelineError(f"samples are not uniform in time: a period deviates {worst:.0%} "
                            f"from the median {period * 1e3:.3f} ms (tolerated {jitter:.0%}); "
                            "split the log at its gaps")
    return period


# --------------------------------------------------------------------------- estimator model
@dataclass(frozen=True)
class EstimatorModel:
    """The Pinocchio model the estimator uses and what it derives once per robot.

    ``model``: the robot's model with the inertia below every F/T sensor removed (see the
    module docstring); ``removed_mass``: (n_ft,) mass taken out below each sensor [kg].
    ``imu_on_base``: whether the IMU frame is rigidly fixed to the base body; then
    ``R_base_imu`` (3, 3) and ``p_base_imu`` (3,) [m] give its constant pose in B.
    ``threads``: the threads of the compiled kernels (``rnea``, ``frame_terms``) and of
    ``rnea_reference`` (its ``pool`` holds one model data per thread); results do not depend
    on it. ``kernel``: the C++ copy of ``model`` the compiled kernels run on, made on first
    use (like ``pool``, a copy: build a new ``EstimatorModel`` after editing ``model``).
    """

    robot: RobotModel
    model: pin.Model
    removed_mass: FloatArray
    imu_on_base: bool
    R_base_imu: FloatArray
    p_base_imu: FloatArray
    pool: Any
    threads: int = RNEA_THREADS

    @property
    def nv(self) -> int:
        return int(self.model.nv)

    @cached_property
    def kernel(self) -> kernels.KernelModel:
        """``model`` serialized once into the compiled kernels (``kernels.KernelModel``)."""
        return kernels.KernelModel.of(self.model)

    @property
    def nq(self) -> int:
        return int(self.model.nq)


def _urdf_inertia(robot: RobotModel, link_name: str) -> pin.Inertia:
    """The ``<inertial>`` of a URDF link as a Pinocchio inertia about the link frame."""
    root = ET.fromstring(robot.urdf_text)
    for link in root.findall("link"):
        if link.get("name") != link_name:
            continue
        inertial = link.find("inertial")
        if inertial is None:
            return pin.Inertia.Zero()
        origin = inertial.find("origin")
        xyz = np.array([float(x) for x in (origin.get("xyz", "0 0 0") if origin is not None
                                            else "0 0 0").split()])
        rpy = np.array([float(x) for x in (origin.get("rpy", "0 0 0") if origin is not None
                                            else "0 0 0").split()])
        mass_el = inertial.find("mass")
        mass = float(mass_el.get("value", "0")) if mass_el is not None else 0.0
        el = inertial.find("inertia")
        c = {k: float(el.get(k, "0")) if el is not None else 0.0
             for k in ("ixx", "iyy", "izz", "ixy", "ixz", "iyz")}
        inertia_com = np.array([[c["ixx"], c["ixy"], c["ixz"]],
                                [c["ixy"], c["iyy"], c["iyz"]],
                                [c["ixz"], c["iyz"], c["izz"]]])
        R_link_com = pin.rpy.rpyToMatrix(rpy)
        return pin.Inertia(mass, xyz, R_link_com @ inertia_com @ R_link_com.T)
    raise PipelineError(f"link '{link_name}' is not in the URDF of {robot.name}")


def _remove_inertia_below_sensors(robot: RobotModel, model: pin.Model) -> FloatArray:
    """Edit ``model`` in place: zero or subtract the inertia below each F/T sensor.

    A sensor with no ``below`` list carries the whole subtree of the body its frame belongs
    to (G1: the ankle-roll link, the foot). A ``below`` link that is a moving body of its
    own (its joint differs from the sensor's) is removed with its subtree; a link fused into
    the sensor's body (iCub: the foot plate below the ankle sensor) is subtracted using its
    URDF inertial.
    """
    removed = np.zeros(len(robot.config.ft_sensors))
    zeroed: set[int] = set()
    for i, sensor in enumerate(robot.config.ft_sensors):
        sensor_joint = model.frames[robot.frame_id(sensor.frame)].parentJoint
        whole: list[int] = []
        parts: list[tuple[int, pin.Inertia]] = []
        if not sensor.below:
            whole.append(sensor_joint)
        for name in sensor.below:
            fid = robot.frame_id(name)
            joint = model.frames[fid].parentJoint
            own_link = next((lk for lk in robot.links if lk.joint_id == joint), None)
            if joint != sensor_joint and own_link is not None and own_link.name == name:
                whole.append(joint)
            else:
                parts.append((joint, model.frames[fid].placement.act(_urdf_inertia(robot, name))))
        for joint in whole:
            for sub in model.subtrees[joint]:
                if sub in zeroed:
                    continue
                removed[i] += model.inertias[sub].mass
                model.inertias[sub] = pin.Inertia.Zero()
                zeroed.add(sub)
        for joint, inertia in parts:
            if joint in zeroed:
                continue
            params = model.inertias[joint].toDynamicParameters() - inertia.toDynamicParameters()
            if params[0] < -1e-9:
                raise PipelineError(f"F/T sensor '{sensor.name}': the links below it weigh more "
                                    f"than their body {model.names[joint]}")
            removed[i] += inertia.mass
            model.inertias[joint] = pin.Inertia.FromDynamicParameters(params)
    return removed


def estimator_model(robot: RobotModel, threads: int = RNEA_THREADS) -> EstimatorModel:
    """The estimator's model of ``robot`` (see ``EstimatorModel``); cheap to build (a model
    copy), so each estimator run builds its own with its own thread count."""
    if threads < 1:
        raise PipelineError(f"threads must be ≥ 1, got {threads}")
    model = pin.Model(robot.model)
    removed = _remove_inertia_below_sensors(robot, model)
    imu_frame = robot.model.frames[robot.imu_frame_id]
    imu_on_base = int(imu_frame.parentJoint) == 1
    placement = imu_frame.placement
    est = EstimatorModel(
        robot=robot, model=model, removed_mass=removed, imu_on_base=imu_on_base,
        R_base_imu=np.array(placement.rotation, copy=True),
        p_base_imu=np.array(placement.translation, copy=True),
        pool=pin.ModelPool(model, threads), threads=threads,
    )
    return est


# --------------------------------------------------------------------------- batched kernels
def R_world_base_of(q: FloatArray) -> FloatArray:
    """Base orientations ``R_world_base`` (N, 3, 3) from Pinocchio configurations (N, nq)."""
    return quat_wxyz_to_matrix(quat_xyzw_to_wxyz(q[:, 3:7]))


def rnea(est: EstimatorModel, q: FloatArray, v: FloatArray, a: FloatArray) -> FloatArray:
    """Inverse dynamics ``M(q) a + h(q, v)`` (N, nv) of the estimator model over samples, in C++:
    the compiled kernel (``kernels.rnea``, ``est.threads`` threads, on ``est.kernel``) when
    installed, else ``rnea_reference``; the two give the same bits."""
    if kernels.AVAILABLE:
        return kernels.rnea(est, q, v, a, threads=est.threads)
    return rnea_reference(est, q, v, a)


def rnea_reference(est: EstimatorModel, q: FloatArray, v: FloatArray, a: FloatArray
                   ) -> FloatArray:
    """``rnea`` by Pinocchio's ``rneaInParallel`` over ``est.pool`` (sample columns)."""
    # (nq, N) in C order: measured faster than the Fortran-ordered equivalent (pin 4.1).
    q_cols = np.ascontiguousarray(q.T)
    v_cols = np.ascontiguousarray(v.T)
    a_cols = np.ascontiguousarray(a.T)
    tau = pin.rneaInParallel(est.threads, est.pool, q_cols, v_cols, a_cols)
    return np.ascontiguousarray(np.asarray(tau).T)


def joint_torques_full(tau_joints: FloatArray) -> FloatArray:
    """Generalized actuation ``[0 (6), τ]`` (N, nv) from joint torques (N, nj) [N·m]."""
    return np.concatenate([np.zeros((tau_joints.shape[0], 6)), tau_joints], axis=1)


def jacobian_transpose_wrench(jacobian: FloatArray, wrench: FloatArray) -> FloatArray:
    """Generalized forces ``Σ_k J_kᵀ w_k`` (N, nv) of frame wrenches.

    ``jacobian``: (N, nf, 6, nv) frame Jacobians (LOCAL); ``wrench``: (N, nf, 6) wrenches in
    those frames about their origins [N, N·m].
    """
    return np.einsum("nfrv,nfr->nv", jacobian, wrench)


def stage_frames(robot: RobotModel, est: EstimatorModel) -> tuple[int, ...]:
    """The frames every stage asks ``frame_terms`` for, each once: F/T sensors, contacts, and
    the IMU if it is not on the base (the same tuple everywhere, so the memo is shared)."""
    frames = [*robot.ft_frame_ids, *robot.contact_frame_ids]
    if not est.imu_on_base:
        frames.append(robot.imu_frame_id)
    return tuple(dict.fromkeys(frames))


def frame_terms(est: EstimatorModel, q: FloatArray, v: FloatArray, frame_ids: tuple[int, ...],
                *, joint_ids: tuple[int, ...] = (), with_mass: bool = False,
                threads: int | None = None) -> FrameTerms:
    """Frame Jacobians, drifts and placements (and M, and the placements of the joints
    ``joint_ids``) over samples (see ``FrameTerms``).

    The compiled kernel (``kernels.frame_terms``, ``threads`` threads, default
    ``est.threads``) when installed, else the Python loop ``frame_terms_reference``; the two
    give the same bits (tests/pipeline/test_kernels.py).
    """
    if kernels.AVAILABLE:
        return kernels.frame_terms(est, q, v, frame_ids, joint_ids=joint_ids,
                                   with_mass=with_mass,
                                   threads=est.threads if threads is None else threads)
    return frame_terms_reference(est, q, v, frame_ids, joint_ids=joint_ids, with_mass=with_mass)


def frame_terms_reference(est: EstimatorModel, q: FloatArray, v: FloatArray,
                          frame_ids: tuple[int, ...], *, joint_ids: tuple[int, ...] = (),
                          with_mass: bool = False) -> FrameTerms:
    """Frame Jacobians, drifts and placements (and M) over samples: one Python loop, the
    reference of the compiled ``kernels.frame_terms``.

    Per sample: ``forwardKinematics(q, v, 0)`` (placements and the drift; ``data.oMi`` of
    ``joint_ids`` kept), ``computeJointJacobians`` on those placements (all joint Jacobians
    at once, kept as ``J_world``), one ``getFrameJacobian``, ``getFrameAcceleration`` and
    ``updateFramePlacement`` per frame and, with ``with_mass``, ``crba`` (≈ half the loop's
    time) symmetrized from its upper triangle. ``StateTerms`` keeps the result for a run.
    """
    q = np.asarray(q, dtype=float)
    v = np.asarray(v, dtype=float)
    model = est.model
    data = model.createData()
    n, nf, nv, nl = q.shape[0], len(frame_ids), model.nv, len(joint_ids)
    jacobian, drift, T_world_frame, J_world, mass = FrameTerms.buffers(n, nf, nv, with_mass)
    R_joint, p_joint = np.empty((n, nl, 3, 3)), np.empty((n, nl, 3))
    zero = np.zeros(nv)
    local = pin.ReferenceFrame.LOCAL
    for k in range(n):
        pin.forwardKinematics(model, data, q[k], v[k], zero)
        for i, joint in enumerate(joint_ids):
            R_joint[k, i] = data.oMi[joint].rotation
            p_joint[k, i] = data.oMi[joint].translation
        pin.computeJointJacobians(model, data)  # on the placements just computed
        J_world[k] = data.J
        for i, fid in enumerate(frame_ids):
            jacobian[k, i] = pin.getFrameJacobian(model, data, fid, local)
            drift[k, i] = pin.getFrameAcceleration(model, data, fid, local).vector
            T_world_frame[k, i] = pin.updateFramePlacement(model, data, fid).homogeneous
        if mass is not None:
            mass[k] = pin.crba(model, data, q[k])
    if mass is not None:  # DESIGN: every mass matrix through the one symmetrization
        symmetrized_from_upper(mass, out=mass)
    return FrameTerms.of(frame_ids, jacobian, drift, T_world_frame, J_world, mass, joint_ids,
                         (R_joint, p_joint) if nl else None)


def joint_jacobians(model: pin.Model | EstimatorModel, q: FloatArray, *,
                    threads: int = 1) -> FloatArray:
    """Pinocchio's spatial joint Jacobian ``data.J`` (N, 6, nv) of configurations ``q``
    (N, nq): one ``computeJointJacobians`` per sample (see ``FrameTerms.J_world``), in the
    compiled kernel when installed (an ``EstimatorModel`` reuses its ``kernel``; a
    ``pin.Model`` is serialized for the call), else ``joint_jacobians_reference``."""
    if kernels.AVAILABLE:
        return kernels.joint_jacobians(model, q, threads=threads)
    return joint_jacobians_reference(model if isinstance(model, pin.Model) else model.model, q)


def joint_jacobians_reference(model: pin.Model, q: FloatArray) -> FloatArray:
    """``joint_jacobians`` as one Python loop over samples (the compiled kernel's reference)."""
    data = model.createData()
    J_world = np.empty((len(q), 6, model.nv))
    for k in range(len(q)):
        pin.computeJointJacobians(model, data, q[k])
        J_world[k] = data.J
    return J_world


class StateTerms:
    """The frame terms of one state's samples, computed at most once and handed to every
    stage of an estimator run that needs them (``accel``, ``wrench``, ``momentum``,
    ``locate``); never persisted, so a run whose upstream stages come from the cache
    recomputes only what its remaining stages ask for.

    ``est``: the estimator model; ``q`` (N, nq), ``v`` (N, nv): the state's configurations
    and velocities; the frames are ``stage_frames``, and the same pass keeps the placements
    of ``joint_ids``, the joints of the robot's searched links (``robot.search_links``:
    what ``locate`` searches by default). ``frames(with_mass=True)`` adds the mass matrix,
    which is handed out but not kept (it is large and only ``accel`` needs it).
    """

    def __init__(self, est: EstimatorModel, q: FloatArray, v: FloatArray) -> None:
        self.est = est
        self.q = np.asarray(q, dtype=float)
        self.v = np.asarray(v, dtype=float)
        self.frame_ids = stage_frames(est.robot, est)
        self.joint_ids = tuple(est.robot.link(name).joint_id for name in est.robot.search_links)
        self._terms: FrameTerms | None = None
        self._J_world: FloatArray | None = None

    def frames(self, *, with_mass: bool = False) -> FrameTerms:
        """The ``FrameTerms`` of ``stage_frames`` (with the mass matrix on request)."""
        if self._terms is not None and not with_mass:
            return self._terms
        terms = frame_terms(self.est, self.q, self.v, self.frame_ids, joint_ids=self.joint_ids,
                            with_mass=with_mass)
        self._terms = replace(terms, mass_matrix=None)
        return terms

    def joint_poses(self, joint_ids: tuple[int, ...]) -> tuple[FloatArray, FloatArray]:
        """World rotations (N, L, 3, 3) and positions (N, L, 3) [m] of the joints
        ``joint_ids`` (``data.oMi``): from ``frames`` when computed with these joints (the
        default searched links), else ``kernels.joint_poses`` (the same bits: one more
        forward kinematics)."""
        terms = self._terms
        if (terms is not None and terms.joint_ids == tuple(joint_ids)
                and terms.R_world_joint is not None and terms.p_world_joint is not None):
            return terms.R_world_joint, terms.p_world_joint
        return kernels.joint_poses(self.est, self.q, joint_ids, threads=self.est.threads)

    def check(self, robot: RobotModel, q: FloatArray) -> StateTerms:
        """``self``, after checking that it holds the terms of ``robot`` at ``q`` (N, nq)."""
        if self.est.robot is not robot or self.q.shape != np.shape(q):
            raise PipelineError("internal: frame terms of another robot or state were handed in")
        return self

    def world_jacobian(self) -> FloatArray:
        """``data.J`` (N, 6, nv): from ``frames`` when computed, else its own cheaper kernel.

        The estimator model differs from ``robot.model`` in inertias only, so both give the
        same joint Jacobians (the same operations on the same placements).
        """
        if self._terms is not None and self._terms.J_world is not None:
            return self._terms.J_world
        if self._J_world is None:
            self._J_world = joint_jacobians(self.est, self.q, threads=self.est.threads)
        return self._J_world


def state_terms(robot: RobotModel, q: FloatArray, v: FloatArray,
                terms: StateTerms | None = None) -> StateTerms:
    """``terms`` when given (checked to be of this robot and these samples), else new ones."""
    return StateTerms(estimator_model(robot), q, v) if terms is None else terms.check(robot, q)
