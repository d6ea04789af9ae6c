"""The export's Foxglove messages: link transforms, the robot's meshes, contact arrows and highlighted links.

Built from the ``foxglove-schemas-protobuf`` classes (protobuf encoding); each schema is
registered in the MCAP as the ``FileDescriptorSet`` of its file and every file it imports
(``file_descriptor_set``), as mcap-protobuf-support's writer does. Frames are
``vskin/<link>`` and ``vskin/world``; poses are link-frame poses [m] and quaternions x y z w.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from virtualskin.models.conventions import FloatArray, IntArray, matrix_to_quat_wxyz

FRAME_PREFIX = "vskin/"
WORLD_FRAME = "vskin/world"

STL_MEDIA_TYPE = "model/stl"
"""The media type of the embedded meshes (binary STL, link frame, metres)."""

ARROW_SHAFT_DIAMETER_M = 0.012
ARROW_HEAD_DIAMETER_M = 0.03
ARROW_HEAD_SHARE = 0.2
"""Share of an arrow's length [m] taken by its head (the rest is the shaft)."""

LOW_CONFIDENCE_RGB = (0.9, 0.15, 0.1)
HIGH_CONFIDENCE_RGB = (0.1, 0.8, 0.2)
TRUTH_RGB = (0.15, 0.4, 1.0)
HIGHLIGHT_ALPHA = 0.35
ROBOT_RGBA = (0.75, 0.75, 0.78, 1.0)


def frame_of(link: str) -> str:
    """The export's frame of ``link``: ``vskin/<link>``."""
    return f"{FRAME_PREFIX}{link}"


def file_descriptor_set(message_class: Any) -> bytes:
    """The serialized ``FileDescriptorSet`` of a protobuf message class: its file and
    every file it imports, dependencies first (what an MCAP ``protobuf`` schema holds)."""
    from google.protobuf.descriptor_pb2 import FileDescriptorSet

    out = FileDescriptorSet()
    seen: set[str] = set()

    def add(descriptor: Any) -> None:
        for dependency in descriptor.dependencies:
            if dependency.name not in seen:
                seen.add(dependency.name)
                add(dependency)
        descriptor.CopyToProto(out.file.add())

    add(message_class.DESCRIPTOR.file)
    return bytes(out.SerializeToString())


def stl_bytes(vertices: FloatArray, faces: IntArray) -> bytes:
    """A binary STL of a triangle mesh ``vertices (V, 3)`` [m], ``faces (F, 3)``, in memory."""
    record = np.dtype([("normal", "<f4", (3,)), ("vertices", "<f4", (3, 3)), ("attr", "<u2")])
    corners = np.asarray(vertices, dtype=float)[np.asarray(faces, dtype=np.int64)]
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    records = np.zeros(len(corners), dtype=record)
    records["normal"] = np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)
    records["vertices"] = corners
    header = b"virtualskin export".ljust(80, b" ")
    return header + len(corners).to_bytes(4, "little") + records.tobytes()


def quat_xyzw(R: FloatArray) -> FloatArray:
    """Quaternions x y z w ``(..., 4)`` of rotation matrices ``(..., 3, 3)``."""
    wxyz = matrix_to_quat_wxyz(np.asarray(R, dtype=float))
    return np.concatenate([wxyz[..., 1:4], wxyz[..., 0:1]], axis=-1)


def x_to(direction: FloatArray) -> tuple[float, float, float, float]:
    """The quaternion x y z w turning the x axis onto unit ``direction`` (3,) (an arrow
    primitive points along its pose's x)."""
    d = np.asarray(direction, dtype=float)
    w, x, y, z = 1.0 + d[0], 0.0, -d[2], d[1]
    norm = np.sqrt(w * w + y * y + z * z)
    if norm < 1e-12:  # opposite to x: half a turn about z
        return (0.0, 0.0, 1.0, 0.0)
    return (x / norm, y / norm, z / norm, w / norm)


def confidence_rgb(confidence: float) -> tuple[float, float, float]:
    """The arrow colour of a confidence in [0, 1]: red (0) to green (1), linearly."""
    c = float(np.clip(confidence, 0.0, 1.0)) if np.isfinite(confidence) else 0.0
    return tuple(float((1 - c) * lo + c * hi)  # type: ignore[return-value]
                 for lo, hi in zip(LOW_CONFIDENCE_RGB, HIGH_CONFIDENCE_RGB, strict=True))


def _timestamp(message: Any, stamp_ns: int) -> None:
    message.FromNanoseconds(int(stamp_ns))


class FrameTransformsBuilder:
    """Serialized ``foxglove.FrameTransforms`` of a fixed list of L parent → child edges: one
    message is built once and its poses and stamps overwritten for each time."""

    def __init__(self, parents: Sequence[str], children: Sequence[str]) -> None:
        from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms

        self.message = FrameTransforms()
        for parent, child in zip(parents, children, strict=True):
            self.message.transforms.add(parent_frame_id=parent, child_frame_id=child)

    def serialize(self, stamp_ns: int, p_parent_child: FloatArray, quat_xyzw: FloatArray) -> bytes:
        """The message at ``stamp_ns`` [ns]: ``p_parent_child (L, 3)`` [m] and
        ``quat_xyzw (L, 4)`` of each edge."""
        seconds, nanos = divmod(int(stamp_ns), 1_000_000_000)
        for transform, p, quat in zip(self.message.transforms, p_parent_child.tolist(),
                                      quat_xyzw.tolist(), strict=True):
            transform.timestamp.seconds, transform.timestamp.nanos = seconds, nanos
            translation, rotation = transform.translation, transform.rotation
            translation.x, translation.y, translation.z = p
            rotation.x, rotation.y, rotation.z, rotation.w = quat
        return bytes(self.message.SerializeToString())


@dataclass(frozen=True)
class LinkMesh:
    """One link's mesh for the robot scene: its name and binary STL (link frame)."""

    link: str
    stl: bytes


def robot_scene(stamp_ns: int, meshes: Sequence[LinkMesh]) -> bytes:
    """A serialized ``foxglove.SceneUpdate``: one frame-locked entity per link on its frame
    (``robot/<link>``), its mesh embedded as a ``model/stl`` model primitive."""
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    update = SceneUpdate()
    for mesh in meshes:
        entity = update.entities.add(frame_id=frame_of(mesh.link), id=f"robot/{mesh.link}",
                                     frame_locked=True)
        _timestamp(entity.timestamp, stamp_ns)
        model = entity.models.add(media_type=STL_MEDIA_TYPE, data=mesh.stl,
                                  override_color=True)
        model.pose.orientation.w = 1.0
        model.scale.x = model.scale.y = model.scale.z = 1.0
        model.color.r, model.color.g, model.color.b, model.color.a = ROBOT_RGBA
    return bytes(update.SerializeToString())


@dataclass(frozen=True)
class ContactMark:
    """One contact to draw: the link, the point ``p_link (3,)`` [m] and force ``f_link (3,)``
    [N] in that link's frame, its colour, and the link's ellipsoid (centre (3,) [m],
    rotation (3, 3), semi-axes (3,) [m]; None when the link has none)."""

    link: str
    p_link: FloatArray
    f_link: FloatArray
    rgb: tuple[float, float, float]
    ellipsoid: tuple[FloatArray, FloatArray, FloatArray] | None


def contact_scene(stamp_ns: int, prefix: str, slots: int, marks: dict[int, ContactMark],
                  scale_m_per_n: float) -> bytes:
    """A serialized ``foxglove.SceneUpdate`` of the contacts at one time: for each occupied
    slot k an entity ``<prefix>/<k>`` on its link's frame holding the force arrow (from the
    point, along F, ``scale_m_per_n`` |F| long) and the link's ellipsoid, translucent; every
    empty slot's entity is deleted, so nothing is drawn outside contacts."""
    from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    update = SceneUpdate()
    for slot in range(slots):
        mark = marks.get(slot)
        entity_id = f"{prefix}/{slot}"
        if mark is None:
            deletion = update.deletions.add(type=SceneEntityDeletion.Type.MATCHING_ID,
                                            id=entity_id)
            _timestamp(deletion.timestamp, stamp_ns)
            continue
        entity = update.entities.add(frame_id=frame_of(mark.link), id=entity_id,
                                     frame_locked=True)
        _timestamp(entity.timestamp, stamp_ns)
        entity.metadata.add(key="link", value=mark.link)
        magnitude = float(np.linalg.norm(mark.f_link))
        if magnitude > 0.0:
            length = scale_m_per_n * magnitude
            arrow = entity.arrows.add(shaft_length=(1 - ARROW_HEAD_SHARE) * length,
                                      head_length=ARROW_HEAD_SHARE * length,
                                      shaft_diameter=ARROW_SHAFT_DIAMETER_M,
                                      head_diameter=ARROW_HEAD_DIAMETER_M)
            arrow.pose.position.x, arrow.pose.position.y, arrow.pose.position.z = (
                float(v) for v in mark.p_link)
            (arrow.pose.orientation.x, arrow.pose.orientation.y, arrow.pose.orientation.z,
             arrow.pose.orientation.w) = x_to(mark.f_link / magnitude)
            arrow.color.r, arrow.color.g, arrow.color.b = mark.rgb
            arrow.color.a = 1.0
        if mark.ellipsoid is not None:
            center, rotation, semi_axes = mark.ellipsoid
            sphere = entity.spheres.add()
            sphere.pose.position.x, sphere.pose.position.y, sphere.pose.position.z = (
                float(v) for v in center)
            (sphere.pose.orientation.x, sphere.pose.orientation.y, sphere.pose.orientation.z,
             sphere.pose.orientation.w) = (float(v) for v in quat_xyzw(rotation))
            sphere.size.x, sphere.size.y, sphere.size.z = (2.0 * float(v) for v in semi_axes)
            sphere.color.r, sphere.color.g, sphere.color.b = mark.rgb
            sphere.color.a = HIGHLIGHT_ALPHA
    return bytes(update.SerializeToString())
