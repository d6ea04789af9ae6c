"""The export's numeric series as ROS 2 messages: WrenchStamped and virtualskin_msgs/msg/Contact in CDR.

Both are serialized by rosbags (``Typestore.serialize_cdr``) from a typestore made for one
export (ROS 2 Jazzy's standard types plus ``CONTACT_MSG``), and their channels carry the
full definition text (``Typestore.generate_msgdef``, schema encoding ``ros2msg``), so any
reader decodes them without the type installed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

WRENCH_TYPE = "geometry_msgs/msg/WrenchStamped"
CONTACT_TYPE = "virtualskin_msgs/msg/Contact"

CONTACT_MSG = """\
# The estimate of one sample, for plotting beside the force (virtualskin export).
std_msgs/Header header
# [N] |F| of the estimated force (fx fy fz of the estimates, ungated)
float64 force_norm
# index of the tracked link in the robot's links (-1 outside contacts)
int32 link_index
# the tracked link ("" outside contacts)
string link
# [m] runner-up link's cost minus the best (NaN when undefined)
float64 margin
# posterior probability of the link, from the contact event (NaN when unknown)
float64 link_probability
# the tracked number of contacts
uint8 contacts
"""
"""Definition of ``virtualskin_msgs/msg/Contact`` (ROS 2 ``.msg``)."""


@dataclass(frozen=True)
class Ros2Types:
    """A typestore holding the export's two types, and their definitions as channels carry
    them (``(schema name, ros2msg text)``)."""

    store: Any
    wrench_definition: str
    contact_definition: str

    @classmethod
    def create(cls) -> Ros2Types:
        """A fresh typestore (ROS 2 Jazzy plus ``CONTACT_MSG``): one per export, nothing shared."""
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        store = get_typestore(Stores.ROS2_JAZZY)
        store.register(get_types_from_msg(CONTACT_MSG, CONTACT_TYPE))
        wrench, _ = store.generate_msgdef(WRENCH_TYPE, ros_version=2)
        contact, _ = store.generate_msgdef(CONTACT_TYPE, ros_version=2)
        return cls(store, wrench, contact)

    def _header(self, stamp_ns: int, frame_id: str) -> Any:
        types = self.store.types
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        return types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
            frame_id=frame_id)

    def wrench(self, stamp_ns: int, frame_id: str, force: Sequence[float],
               torque: Sequence[float]) -> bytes:
        """A WrenchStamped in CDR: ``force`` [N] and ``torque`` [N·m] in ``frame_id``."""
        types = self.store.types
        vector = types["geometry_msgs/msg/Vector3"]
        message = types[WRENCH_TYPE](
            header=self._header(stamp_ns, frame_id),
            wrench=types["geometry_msgs/msg/Wrench"](force=vector(*force),
                                                     torque=vector(*torque)))
        return bytes(self.store.serialize_cdr(message, WRENCH_TYPE))

    def contact(self, stamp_ns: int, frame_id: str, *, force_norm: float, link_index: int,
                link: str, margin: float, link_probability: float, contacts: int) -> bytes:
        """A ``virtualskin_msgs/msg/Contact`` in CDR (fields: ``CONTACT_MSG``)."""
        message = self.store.types[CONTACT_TYPE](
            header=self._header(stamp_ns, frame_id), force_norm=float(force_norm),
            link_index=int(link_index), link=str(link),
            margin=float(margin) if math.isfinite(margin) else math.nan,
            link_probability=float(link_probability), contacts=int(min(max(contacts, 0), 255)))
        return bytes(self.store.serialize_cdr(message, CONTACT_TYPE))
