"""The Python face of the compiled dynamics kernels ``virtualskin._kernels`` (C++, Pinocchio's API).

Public interface (issue 19; others code against it):

- ``AVAILABLE``: True when the compiled extension imported and is of this module's
  interface revision ``ABI``. It is built at install (scikit-build-core + nanobind,
  cpp/kernels.cpp), so False means a broken or stale install (``pip install -e .`` again);
  ``dynamics`` then runs its reference paths and the test suite fails.
- ``KernelModel.of(model)``: a C++ copy of a ``pin.Model`` (passed serialized); build it
  once per model and keep it (``EstimatorModel.kernel`` does).
- ``frame_terms(est, q, v, frame_ids, *, joint_ids=(), with_mass=False, threads=1) ->
  FrameTerms``: the per-sample loop of ``dynamics.frame_terms_reference`` in C++ (same
  Pinocchio calls), with the placements of the joints ``joint_ids`` from its forward
  kinematics (``joint_poses``' bits, without a second forward kinematics).
- ``joint_jacobians(est_or_model, q, *, threads=1) -> (N, 6, nv)``: ``data.J`` per sample.
- ``rnea(est_or_model, q, v, a, *, threads=1) -> (N, nv)``: inverse dynamics per sample
  (what ``pin.rneaInParallel`` gives, bit for bit, without its sample-column transposes).
- ``placements(est_or_model, q, *, threads=1) -> (N, njoints, 4, 4)``: every joint's world
  placement ``data.oMi`` (forward kinematics of the configuration only).
- ``joint_poses(est_or_model, q, joint_ids, *, threads=1) -> (R (N, L, 3, 3), p (N, L, 3))``:
  the rotations and translations of ``placements`` for the L joints ``joint_ids`` only.
- ``output_block(*shapes)``: uninitialized arrays as views of one huge-page-aligned block
  (what ``frame_terms`` writes into).

``est_or_model`` is an ``EstimatorModel`` (anything with a ``kernel``), a ``KernelModel`` or a
``pin.Model`` (serialized for that one call). Samples are split over ``threads`` std::threads,
each with its own ``pinocchio.Data``, with the GIL released; the result does not depend on
``threads`` (every sample runs the same operations whatever thread runs it).
``FrameTerms`` lives here so that ``dynamics`` (which re-exports it) can import this module.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import pinocchio as pin  # first: loads libpinocchio and boost, which the extension links to

from virtualskin.errors import PipelineError
from virtualskin.models.conventions import FloatArray

ABI = 4
"""The interface revision of the extension this module calls (``_kernels.ABI``)."""

try:
    from virtualskin import _kernels  # type: ignore[attr-defined]
except ImportError:  # a broken install; tests/pipeline/test_kernels.py fails on it
    _kernels = None
if _kernels is not None and getattr(_kernels, "ABI", None) != ABI:
    # a stale build (an editable install whose cpp/ changed since): its kernels would be
    # called with another interface; the reference paths run and the tests fail
    _kernels = None

AVAILABLE: bool = _kernels is not None

HUGE_PAGE = 2 * 1024 * 1024
"""[bytes] The transparent huge page the output blocks are aligned to (x86-64 Linux)."""


def output_block(*shapes: tuple[int, ...]) -> list[FloatArray]:
    """Uninitialized float64 arrays of ``shapes`` (C order), views into one allocation.

    numpy advises the kernel to back an allocation of 4 MiB or more with transparent huge
    pages; a kernel's outputs of a few MB each, allocated apart, are mostly below that and
    are faulted in 4 KiB page by page on first write. One block, aligned to ``HUGE_PAGE``,
    gets huge pages for all of them (the arrays start on 64-byte boundaries inside it).
    """
    sizes = [-(-math.prod(shape) // 8) * 8 for shape in shapes]
    raw = np.empty(sum(sizes) + HUGE_PAGE // 8)
    offset = (-raw.ctypes.data % HUGE_PAGE) // 8
    arrays = []
    for shape, size in zip(shapes, sizes, strict=True):
        arrays.append(raw[offset:offset + math.prod(shape)].reshape(shape))
        offset += size
    return arrays


@dataclass(frozen=True)
class FrameTerms:
    """Per-sample kinematics of a few frames, and optionally the mass matrix.

    ``frame_ids``: the Pinocchio frames, in the order of axis 1.
    ``jacobian``: (N, nf, 6, nv) frame Jacobians in the frame (pin.LOCAL): spatial velocity
    ``[linear, angular]`` of the frame in its own coordinates = ``J v``.
    ``drift``: (N, nf, 6) spatial acceleration of the frame at zero ``v̇`` (``J̇ v``, LOCAL).
    ``R_world_frame``: (N, nf, 3, 3); ``p_world_frame``: (N, nf, 3) [m].
    ``mass_matrix``: (N, nv, nv) symmetric, or None when not requested.
    ``J_world``: (N, 6, nv) Pinocchio's spatial joint Jacobian ``data.J`` (rows: linear
    velocity of the point at the world origin, then angular velocity, world frame; every
    column filled), a by-product of the loop that ``locate`` reuses (``world_jacobian``);
    None when not computed.
    ``joint_ids``: the joints whose world placements ``data.oMi`` the loop kept, in the order
    of axis 1 of ``R_world_joint`` (N, L, 3, 3) and ``p_world_joint`` (N, L, 3) [m] (the
    searched links' joints, which ``locate`` reuses: ``StateTerms.joint_poses``); empty and
    None when none were asked for.
    """

    frame_ids: tuple[int, ...]
    jacobian: FloatArray
    drift: FloatArray
    R_world_frame: FloatArray
    p_world_frame: FloatArray
    mass_matrix: FloatArray | None
    J_world: FloatArray | None = None
    joint_ids: tuple[int, ...] = ()
    R_world_joint: FloatArray | None = None
    p_world_joint: FloatArray | None = None

    def index(self, frame_ids: tuple[int, ...]) -> list[int]:
        """Positions along axis 1 of the given frames."""
        return [self.frame_ids.index(f) for f in frame_ids]

    @staticmethod
    def buffers(n: int, nf: int, nv: int, with_mass: bool
                ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray | None]:
        """Uninitialized outputs of ``n`` samples, ``nf`` frames, ``nv`` DoF: ``jacobian``
        (n, nf, 6, nv), ``drift`` (n, nf, 6), ``T_world_frame`` (n, nf, 4, 4), ``J_world``
        (n, 6, nv), ``mass`` (n, nv, nv) or None; what a frame-terms loop fills."""
        return (np.empty((n, nf, 6, nv)), np.empty((n, nf, 6)), np.empty((n, nf, 4, 4)),
                np.empty((n, 6, nv)), np.empty((n, nv, nv)) if with_mass else None)

    @classmethod
    def of(cls, frame_ids: tuple[int, ...], jacobian: FloatArray, drift: FloatArray,
           T_world_frame: FloatArray, J_world: FloatArray, mass: FloatArray | None,
           joint_ids: tuple[int, ...] = (),
           joint_poses: tuple[FloatArray, FloatArray] | None = None) -> FrameTerms:
        """The terms of filled ``buffers``, the placements split into R and p; the joints'
        placements ``joint_poses`` (R, p) of ``joint_ids`` as they are."""
        R_joint, p_joint = joint_poses if joint_poses is not None else (None, None)
        return cls(tuple(frame_ids), jacobian, drift,
                   np.ascontiguousarray(T_world_frame[:, :, 0:3, 0:3]),
                   np.ascontiguousarray(T_world_frame[:, :, 0:3, 3]), mass, J_world,
                   tuple(joint_ids), R_joint, p_joint)


class KernelModel:
    """A C++ copy of one Pinocchio model, the handle every kernel runs on.

    nanobind cannot take boost.python's ``pin.Model``: the model crosses as its binary
    serialization (``saveToBinary`` into a ``StreamBuffer``), once. Its inertias, joints and
    frames are those of ``model`` at that moment: build a new one after editing the model.
    """

    def __init__(self, model: pin.Model) -> None:
        if _kernels is None:
            raise PipelineError("the compiled kernels (virtualskin._kernels) are not installed or "
                                "stale: reinstall virtualskin (pip install -e .)")
        buffer = pin.serialization.StreamBuffer()
        model.saveToBinary(buffer)
        self.compiled = _kernels.KernelModel(buffer.tobytes())
        self.nq = int(self.compiled.nq)
        self.nv = int(self.compiled.nv)
        self.njoints = int(self.compiled.njoints)
        if (self.nq, self.nv, self.njoints) != (model.nq, model.nv, model.njoints):
            raise PipelineError("internal: the compiled copy of the model differs from it")

    @classmethod
    def of(cls, model: pin.Model) -> KernelModel:
        """The C++ copy of ``model``."""
        return cls(model)


class _HasKernel(Protocol):
    @property
    def kernel(self) -> KernelModel: ...


def _kernel_of(est_or_model: Any) -> KernelModel:
    if isinstance(est_or_model, KernelModel):
        return est_or_model
    if isinstance(est_or_model, pin.Model):
        return KernelModel(est_or_model)
    kernel = getattr(est_or_model, "kernel", None)
    if not isinstance(kernel, KernelModel):
        raise PipelineError(f"internal: no compiled model in {type(est_or_model).__name__}")
    return kernel


def _threads(threads: int) -> int:
    if int(threads) < 1:
        raise PipelineError(f"threads must be ≥ 1, got {threads}")
    return int(threads)


def _configurations(q: FloatArray, width: int, what: str) -> FloatArray:
    values = np.ascontiguousarray(q, dtype=float)
    if values.ndim != 2 or values.shape[1] != width:
        raise PipelineError(f"{what} has shape {values.shape}, expected (N, {width})")
    return values


def frame_terms(est: _HasKernel | KernelModel, q: FloatArray, v: FloatArray,
                frame_ids: tuple[int, ...], *, joint_ids: tuple[int, ...] = (),
                with_mass: bool = False, threads: int = 1) -> FrameTerms:
    """``dynamics.frame_terms_reference`` in C++: per sample ``forwardKinematics(q, v, 0)``,
    ``computeJointJacobians``, per frame ``updateFramePlacement``, ``getFrameJacobian`` (its
    own operations, written straight into the output) and ``getFrameAcceleration`` (LOCAL),
    the placements ``data.oMi`` of ``joint_ids`` and, with ``with_mass``, ``crba`` with its
    strict lower triangle mirrored from the upper one in C++ (what ``symmetrized_from_upper``
    makes of it, bit for bit: tests/pipeline/test_kernels.py); ``threads`` std::threads."""
    kernel = _kernel_of(est)
    q = _configurations(q, kernel.nq, "q")
    v = _configurations(v, kernel.nv, "v")
    if v.shape[0] != q.shape[0]:
        raise PipelineError(f"q has {q.shape[0]} samples, v {v.shape[0]}")
    n, nf, nv, nl = q.shape[0], len(frame_ids), kernel.nv, len(joint_ids)
    jacobian, drift, J_world, R_frame, p_frame, R_joint, p_joint = output_block(
        (n, nf, 6, nv), (n, nf, 6), (n, 6, nv), (n, nf, 3, 3), (n, nf, 3), (n, nl, 3, 3),
        (n, nl, 3))
    # apart: handed out but not kept (StateTerms), which a view would keep the block from
    mass = np.empty((n, nv, nv)) if with_mass else None
    ids = np.asarray(frame_ids, dtype=np.int64).reshape(-1)
    joints = np.asarray(joint_ids, dtype=np.int64).reshape(-1)
    try:
        kernel.compiled.frame_terms(q, v, ids, joints, jacobian, drift, R_frame, p_frame,
                                    J_world, R_joint, p_joint, mass, _threads(threads))
    except ValueError as err:  # nanobind's std::invalid_argument: a frame, joint or shape
        raise PipelineError(f"frame_terms: {err}") from err
    return FrameTerms(tuple(frame_ids), jacobian, drift, R_frame, p_frame, mass, J_world,
                      tuple(joint_ids), R_joint if nl else None, p_joint if nl else None)


def joint_jacobians(est_or_model: Any, q: FloatArray, *, threads: int = 1) -> FloatArray:
    """Pinocchio's spatial joint Jacobian ``data.J`` (N, 6, nv) of configurations ``q``
    (N, nq): ``computeJointJacobians(q)`` per sample, in C++."""
    kernel = _kernel_of(est_or_model)
    q = _configurations(q, kernel.nq, "q")
    J_world = np.empty((q.shape[0], 6, kernel.nv))
    kernel.compiled.joint_jacobians(q, J_world, _threads(threads))
    return J_world


def rnea(est_or_model: Any, q: FloatArray, v: FloatArray, a: FloatArray, *,
         threads: int = 1) -> FloatArray:
    """Inverse dynamics ``M(q) a + h(q, v)`` (N, nv) of configurations ``q`` (N, nq),
    velocities ``v`` and accelerations ``a`` (N, nv): Pinocchio's ``rnea`` per sample, in C++
    (the same instantiation ``pin.rneaInParallel`` runs: equal bits)."""
    kernel = _kernel_of(est_or_model)
    q = _configurations(q, kernel.nq, "q")
    v = _configurations(v, kernel.nv, "v")
    a = _configurations(a, kernel.nv, "a")
    if not q.shape[0] == v.shape[0] == a.shape[0]:
        raise PipelineError(f"q, v and a have {q.shape[0]}, {v.shape[0]} and {a.shape[0]} "
                            "samples")
    tau = np.empty((q.shape[0], kernel.nv))
    kernel.compiled.rnea(q, v, a, tau, _threads(threads))
    return tau


def placements(est_or_model: Any, q: FloatArray, *, threads: int = 1) -> FloatArray:
    """World placements ``T_world_joint`` (N, njoints, 4, 4) of every joint (``data.oMi``;
    joint 0 is the universe) at configurations ``q`` (N, nq): ``forwardKinematics(q)`` per
    sample, in C++."""
    kernel = _kernel_of(est_or_model)
    q = _configurations(q, kernel.nq, "q")
    T_world_joint = np.empty((q.shape[0], kernel.njoints, 4, 4))
    kernel.compiled.placements(q, T_world_joint, _threads(threads))
    return T_world_joint


def joint_poses(est_or_model: Any, q: FloatArray, joint_ids: tuple[int, ...] | list[int], *,
                threads: int = 1) -> tuple[FloatArray, FloatArray]:
    """World rotations ``R_world_joint`` (N, L, 3, 3) and positions ``p_world_joint`` (N, L, 3)
    [m] of the joints ``joint_ids`` (L,) at configurations ``q`` (N, nq): ``data.oMi`` after
    ``forwardKinematics(q)`` per sample, in C++ (the entries of ``placements``, bit for bit)."""
    kernel = _kernel_of(est_or_model)
    q = _configurations(q, kernel.nq, "q")
    ids = np.asarray(joint_ids, dtype=np.int64).reshape(-1)
    R_world_joint = np.empty((q.shape[0], len(ids), 3, 3))
    p_world_joint = np.empty((q.shape[0], len(ids), 3))
    try:
        kernel.compiled.joint_poses(q, ids, R_world_joint, p_world_joint, _threads(threads))
    except ValueError as err:  # nanobind's std::invalid_argument: a joint id
        raise PipelineError(f"joint_poses: {err}") from err
    return R_world_joint, p_world_joint
