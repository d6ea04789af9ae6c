"""Rigid-body inertia maths: a payload's inertial, its ten dynamic parameters, the pseudo-inertia.

Inertia components in files and messages are ``[ixx, iyy, izz, ixy, ixz, iyz]`` (the URDF and
MuJoCo ``fullinertia`` order); the ten dynamic parameters are in Pinocchio's order
(``PARAM_NAMES``), about the ORIGIN of the link frame, in the link's axes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from virtualskin.errors import ModelError
from virtualskin.models.conventions import FloatArray

PARAM_NAMES: tuple[str, ...] = ("m", "mc_x", "mc_y", "mc_z", "I_xx", "I_xy", "I_yy", "I_xz", "I_yz", "I_zz")
"""Pinocchio's dynamic-parameter order; ``I_**`` about the link frame's origin [kg·m²]."""


def inertia_matrix(inertia6: FloatArray) -> FloatArray:
    """Symmetric ``(3, 3)`` matrix [kg·m²] from ``[ixx, iyy, izz, ixy, ixz, iyz]`` (6,)."""
    ixx, iyy, izz, ixy, ixz, iyz = np.asarray(inertia6, dtype=float).reshape(6)
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


def inertia_vector(inertia33: FloatArray) -> FloatArray:
    """``[ixx, iyy, izz, ixy, ixz, iyz]`` ``(6,)`` [kg·m²] from a ``(3, 3)`` matrix (upper triangle)."""
    m = np.asarray(inertia33, dtype=float)
    return np.array([m[0, 0], m[1, 1], m[2, 2], m[0, 1], m[0, 2], m[1, 2]])


def parallel_axis(mass: float, offset: FloatArray) -> FloatArray:
    """``m (cᵀc 1 − c cᵀ)`` ``(3, 3)`` [kg·m²]: what moving the reference point by ``offset`` (3,) [m]
    away from the CoM adds to an inertia matrix (Steiner's theorem)."""
    c = np.asarray(offset, dtype=float).reshape(3)
    return mass * (float(c @ c) * np.eye(3) - np.outer(c, c))


def box_inertia(mass: float, size: tuple[float, float, float]
                ) -> tuple[float, float, float, float, float, float]:
    """``[ixx, iyy, izz, 0, 0, 0]`` [kg·m²] of a solid box of ``mass`` [kg], edges ``size`` (3,) [m]."""
    a, b, c = size
    return (mass * (b * b + c * c) / 12.0, mass * (a * a + c * c) / 12.0,
            mass * (a * a + b * b) / 12.0, 0.0, 0.0, 0.0)


def params_from_inertial(mass: float, com_link: Sequence[float] | FloatArray,
                         inertia_com: Sequence[float] | FloatArray) -> FloatArray:
    """The ten dynamic parameters ``(10,)`` about the link origin of a body given by its inertial.

    ``mass`` [kg]; ``com_link``: (3,) CoM in the link frame [m]; ``inertia_com``: (6,)
    ``[ixx, iyy, izz, ixy, ixz, iyz]`` about the CoM in the link's axes [kg·m²].
    """
    c = np.asarray(com_link, dtype=float).reshape(3)
    inertia_o = inertia_matrix(np.asarray(inertia_com, dtype=float)) + parallel_axis(mass, c)
    return np.array([mass, *(mass * c), inertia_o[0, 0], inertia_o[0, 1], inertia_o[1, 1],
                     inertia_o[0, 2], inertia_o[1, 2], inertia_o[2, 2]])


def inertial_from_params(params: FloatArray) -> tuple[float, FloatArray, FloatArray]:
    """Mass [kg], CoM ``(3,)`` in the link frame [m] and inertia about the CoM ``(6,)``
    ``[ixx, iyy, izz, ixy, ixz, iyz]`` [kg·m²] from the ten parameters ``(10,)`` about the link origin.

    A non-positive mass has no CoM: CoM and inertia are then NaN.
    """
    p = np.asarray(params, dtype=float).reshape(10)
    mass = float(p[0])
    if mass <= 0.0:
        return mass, np.full(3, np.nan), np.full(6, np.nan)
    c = p[1:4] / mass
    inertia_c = origin_inertia_matrix(p) - parallel_axis(mass, c)
    return mass, c, inertia_vector(inertia_c)


def origin_inertia_matrix(params: FloatArray) -> FloatArray:
    """Inertia about the link origin ``(3, 3)`` [kg·m²] from the ten parameters ``(10,)``."""
    p = np.asarray(params, dtype=float)
    return np.array([[p[4], p[5], p[7]], [p[5], p[6], p[8]], [p[7], p[8], p[9]]])


def inertia_about_origin(params: FloatArray) -> FloatArray:
    """Inertia about the link origin ``(6,)`` ``[ixx, iyy, izz, ixy, ixz, iyz]`` [kg·m²] from the
    ten parameters ``(10,)``."""
    return inertia_vector(origin_inertia_matrix(np.asarray(params, dtype=float)))


def pseudo_inertia(params: FloatArray) -> FloatArray:
    """The 4×4 pseudo-inertia ``J = [[Σ, h], [hᵀ, m]]`` (``Σ = ½ tr(I) 1 − I``, ``h = m c``).

    ``J = ∫ [x; 1][x; 1]ᵀ dm`` over the body in the link frame: a mass distribution exists
    iff ``J ⪰ 0`` (Wensing, Kim & Slotine 2018). ``params``: (10,) in Pinocchio's order.
    """
    p = np.asarray(params, dtype=float).reshape(10)
    inertia_o = origin_inertia_matrix(p)
    out = np.zeros((4, 4))
    out[:3, :3] = 0.5 * np.trace(inertia_o) * np.eye(3) - inertia_o
    out[:3, 3] = out[3, :3] = p[1:4]
    out[3, 3] = p[0]
    return out


def pseudo_inertia_basis() -> FloatArray:
    """``E`` ``(10, 4, 4)`` with ``J(π) = Σ_k π_k E_k`` (``pseudo_inertia`` is linear in ``π``)."""
    return np.stack([pseudo_inertia(np.eye(10)[k]) for k in range(10)])


def is_physically_consistent(params: FloatArray, tol: float = 0.0) -> bool:
    """Whether the smallest eigenvalue of the pseudo-inertia of ``params`` (10,) is ≥ ``-tol``."""
    return bool(np.linalg.eigvalsh(pseudo_inertia(params)).min() >= -tol)


@dataclass(frozen=True)
class Payload:
    """A rigid body fixed on ``link`` (absent from the URDF).

    ``link``: the link it is fixed to; ``mass`` [kg]; ``com`` ``(3,)``: centre of mass in the
    link frame [m]; ``inertia`` ``(6,)``: ``[ixx, iyy, izz, ixy, ixz, iyz]`` about the CoM, link
    axes [kg·m²].
    """

    link: str
    mass: float
    com: tuple[float, float, float]
    inertia: tuple[float, float, float, float, float, float]

    @classmethod
    def from_params(cls, link: str, params: FloatArray) -> Payload:
        """The payload on ``link`` with the ten parameters ``params`` (10,) about the link origin."""
        mass, com, inertia = inertial_from_params(params)
        return cls(link, mass, (float(com[0]), float(com[1]), float(com[2])),
                   tuple(float(x) for x in inertia))  # type: ignore[arg-type]

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> Payload:
        """From ``{"link", "mass", "com", "inertia"}`` (the ``/truth/payload`` JSON); other
        keys (``attach``, ``detach``, ``links`` of a payload that comes and goes) are ignored."""
        try:
            com = [float(x) for x in values["com"]]
            inertia = [float(x) for x in values["inertia"]]
            if len(com) != 3 or len(inertia) != 6:
                raise ValueError("com needs 3 values and inertia 6")
            return cls(str(values["link"]), float(values["mass"]),
                       (com[0], com[1], com[2]), tuple(inertia))  # type: ignore[arg-type]
        except (KeyError, TypeError, ValueError) as err:
            raise ModelError(f"payload description {dict(values)!r} is not valid: {err}") from err

    def as_json_dict(self) -> dict[str, Any]:
        """The ``/truth/payload`` message content (DESIGN.md)."""
        return {"link": self.link, "mass": self.mass, "com": list(self.com),
                "inertia": list(self.inertia)}

    def params(self) -> FloatArray:
        """The ten parameters ``(10,)`` about the link origin, Pinocchio's order."""
        return params_from_inertial(self.mass, self.com, self.inertia)
