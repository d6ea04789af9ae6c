"""``export_dataset``: one estimate of a dataset as one MCAP file for Foxglove and PlotJuggler, streamed.

Topics (docs/export.md): ``/vskin/tf`` (``foxglove.FrameTransforms``, every link on its
parent's frame, the base on ``vskin/world``, at most ``rate_hz``), ``/vskin/robot``
(``foxglove.SceneUpdate`` once, the meshes as ``model/stl``), ``/vskin/contacts`` and
``/vskin/truth`` (``foxglove.SceneUpdate``, arrows and highlighted links, at the rate of
``/vskin/tf``), ``/vskin/wrench`` (``geometry_msgs/msg/WrenchStamped``, ROS 2 CDR) and
``/vskin/contact`` (``virtualskin_msgs/msg/Contact``) at the dataset's rate, and the
original log's messages when given. Every message is stamped on the original log's clock.

The file is written by the ``mcap`` library's ``Writer``, one per export (nothing global:
a batch runs several in one process), into an owner-tagged temporary renamed onto the
output when complete; messages are generated block by block and merged in log-time order
with the log's, so memory does not grow with the log's length. The MCAP metadata record
``vskin`` (``EXPORT_MARKER``) marks the file as virtualskin's export.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from virtualskin import __version__
from virtualskin.data import schema
from virtualskin.errors import ModelError, ReportError
from virtualskin.files import Marker, atomic_write, atomic_write_text, check_output
from virtualskin.models import kinematics
from virtualskin.models.conventions import FloatArray
from virtualskin.reports.export import layout as layouts
from virtualskin.reports.export import scene
from virtualskin.reports.export.ros2 import CONTACT_TYPE, WRENCH_TYPE, Ros2Types
from virtualskin.reports.export.source import Block, ExportInputs, open_inputs

if TYPE_CHECKING:
    from virtualskin.data.dataset import TruthContacts
    from virtualskin.data.logs.raw import RawChannel, RawMessage
    from virtualskin.models.geometry import MeshCache
    from virtualskin.models.robot import RobotModel

EXPORT_FORMAT = "virtualskin-export"
"""``format`` of the ``vskin`` metadata record of an export."""
METADATA_NAME = "vskin"
"""The name of the MCAP metadata record an export carries (``EXPORT_MARKER``)."""

DEFAULT_RATE_HZ = 100.0
"""[Hz] the most transforms and scene updates per second by default."""
DEFAULT_SCALE_M_PER_N = 0.01
"""[m/N] arrow length per newton of force (30 N: 0.3 m)."""
MARGIN_FULL_M = 0.02
"""[m] the margin drawn as full confidence where an event states no link probability."""
BLOCK_ROWS = 2000
"""Samples generated per block (memory is bounded by a block, not by the log)."""

TF_TOPIC, ROBOT_TOPIC = "/vskin/tf", "/vskin/robot"
CONTACTS_TOPIC, TRUTH_TOPIC = "/vskin/contacts", "/vskin/truth"
WRENCH_TOPIC, CONTACT_TOPIC = "/vskin/wrench", "/vskin/contact"
TOPIC_PREFIX = "/vskin/"


def is_export(path: Path) -> bool:
    """Whether ``path`` is an MCAP file whose metadata record ``vskin`` says it is an export
    (read through the file's summary)."""
    from mcap.reader import make_reader

    with open(path, "rb") as stream:
        for record in make_reader(stream).iter_metadata():
            if record.name == METADATA_NAME and record.metadata.get("format") == EXPORT_FORMAT:
                return True
    return False


EXPORT_MARKER = Marker("Foxglove export", f"MCAP metadata record '{METADATA_NAME}'", is_export)
"""How ``files.check_output`` recognises an MCAP that ``export_dataset`` wrote."""


@dataclass(frozen=True)
class ExportSummary:
    """What ``export_dataset`` wrote: the MCAP ``output`` and its ``layout``, the estimate's
    ``label``, the dataset's ``samples`` and ``duration_s`` [s], messages per topic (the
    log's under their own topics), how many of the log's messages were copied, where the
    base pose came from (``cache`` or ``recomputed``), the arrow scale [m/N] and the rate
    [Hz] of transforms and scenes."""

    output: Path
    layout: Path
    dataset: Path
    label: str
    samples: int
    duration_s: float
    messages: dict[str, int]
    log_messages: int
    state_source: str
    scale_m_per_n: float
    rate_hz: float


# =========================================================================== sampling
def kept_rows(t: FloatArray, rate_hz: float) -> np.ndarray:
    """``(N,)`` bool: the first sample of each interval ``[k, k + 1) / rate_hz`` of ``t`` [s],
    so at most ``rate_hz`` samples per second are kept."""
    bins = np.floor(np.asarray(t, dtype=float) * rate_hz + 1e-9)
    keep = np.ones(len(bins), dtype=bool)
    keep[1:] = bins[1:] != bins[:-1]
    return keep


def link_parents(robot: RobotModel) -> list[int]:
    """Index in ``robot.links`` of each link's parent link (−1: the base, on the world)."""
    by_joint = {link.joint_id: k for k, link in enumerate(robot.links)}
    parents = []
    for link in robot.links:
        joint = int(robot.model.parents[link.joint_id])
        while joint > 0 and joint not in by_joint:
            joint = int(robot.model.parents[joint])
        parents.append(by_joint.get(joint, -1) if joint > 0 else -1)
    return parents


def relative_poses(R_world: FloatArray, p_world: FloatArray, parents: Sequence[int]
                   ) -> tuple[FloatArray, FloatArray]:
    """Each link on its parent's frame: ``R_parent_link (B, L, 3, 3)``, ``p_parent_link (B,
    L, 3)`` [m] from ``R_world_link`` and ``p_world_link``; a link of parent −1 keeps its
    world pose."""
    index = np.asarray(parents)
    has = index >= 0
    R_parent = np.broadcast_to(np.eye(3), R_world.shape).copy()
    p_parent = np.zeros_like(p_world)
    R_parent[:, has] = R_world[:, index[has]]
    p_parent[:, has] = p_world[:, index[has]]
    R_rel = np.einsum("blji,bljk->blik", R_parent, R_world)
    p_rel = np.einsum("blji,blj->bli", R_parent, p_world - p_parent)
    return R_rel, p_rel


# =========================================================================== contacts
@dataclass(frozen=True)
class Slots:
    """Contacts by slot over N samples and K slots: ``link (N, K)`` (``""`` when empty),
    ``force (N, K, 3)`` [N] and ``point (N, K, 3)`` [m] in the world frame, ``confidence
    (N, K)`` in [0, 1] (the colour)."""

    link: np.ndarray
    force: FloatArray
    point: FloatArray
    confidence: FloatArray

    @property
    def slots(self) -> int:
        return int(self.link.shape[1])

    def active(self) -> np.ndarray:
        """``(N, K)`` bool: the slot holds a contact with a finite point and force."""
        return ((self.link != "") & np.all(np.isfinite(self.point), axis=2)
                & np.all(np.isfinite(self.force), axis=2))


def event_probability(t: FloatArray, links: np.ndarray, events: pd.DataFrame,
                      slot: int | None) -> FloatArray:
    """``(N,)`` the ``link_probability`` of the event covering each sample whose link is
    ``links[i]`` (the event's ``slot`` when the table has one and ``slot`` is given); NaN
    where no event states one."""
    out = np.full(len(t), np.nan)
    if "link_probability" not in events.columns or not len(events):
        return out
    for event in events.itertuples(index=False):
        probability = float(getattr(event, "link_probability", math.nan))
        if not math.isfinite(probability):
            continue
        event_slot = getattr(event, "slot", None)
        if slot is not None and event_slot is not None and np.isfinite(event_slot) \
                and int(event_slot) != slot:
            continue
        inside = (t >= float(event.start)) & (t <= float(event.end)) & (links == event.link)
        out[inside] = probability
    return out


def estimate_slots(t: FloatArray, estimates: pd.DataFrame, events: pd.DataFrame) -> Slots:
    """The estimated contacts by slot (``schema.estimate_slot_columns``; a table without
    ``c<k>.*`` columns has its tracked contact as one slot), coloured by the event's link
    probability, else by the sample's margin (``MARGIN_FULL_M`` is full confidence)."""
    groups = schema.estimate_slot_columns(estimates.columns)
    n, k = len(estimates), len(groups)
    link = np.empty((n, k), dtype=object)
    force, point = np.zeros((n, k, 3)), np.zeros((n, k, 3))
    confidence = np.zeros((n, k))
    margin = (estimates["margin"].to_numpy(dtype=np.float64) if "margin" in estimates
              else np.full(n, np.nan))
    by_margin = np.clip(np.nan_to_num(margin, nan=0.0) / MARGIN_FULL_M, 0.0, 1.0)
    contact = (estimates["contact"].to_numpy(dtype=bool) if "contact" in estimates
               else np.ones(n, dtype=bool))
    several = schema.contact_slots(estimates.columns) > 0
    for slot, columns in enumerate(groups):
        names = estimates[columns.link].fillna("").astype(str).to_numpy(dtype=object)
        if not several:  # the tracked link of a single-contact table: only while in contact
            names = np.where(contact, names, "")
        link[:, slot] = names
        force[:, slot] = estimates[list(columns.force)].to_numpy(dtype=np.float64)
        point[:, slot] = estimates[list(columns.point)].to_numpy(dtype=np.float64)
        stated = event_probability(t, names, events, slot if several else None)
        confidence[:, slot] = np.where(np.isfinite(stated), stated, by_margin)
    return Slots(link, force, point, confidence)


def truth_slots(truth: TruthContacts | None) -> Slots | None:
    """The true contacts by slot, or None without truth."""
    if truth is None:
        return None
    return Slots(truth.link.astype(object), truth.force, truth.point,
                 np.ones(truth.link.shape))


class LinkIndex:
    """Index in ``robot.links`` of a link name: a moving body's own name, or a URDF link
    fused into one (a simulator's truth may name the fused link); None for a name the robot
    does not have. Looked up once per name."""

    def __init__(self, robot: RobotModel) -> None:
        self.robot = robot
        self.index: dict[str, int | None] = {link.name: k for k, link in enumerate(robot.links)}

    def __call__(self, name: str) -> int | None:
        if name not in self.index:
            try:
                body = self.robot.link_of_frame(name).name
            except ModelError:
                body = None
            self.index[name] = self.index.get(body) if body is not None else None
        return self.index[name]


def marks(slots: Slots, row: int, active: np.ndarray, link_index: LinkIndex,
          R_world: FloatArray, p_world: FloatArray, ellipsoids: dict[str, Any],
          rgb: Callable[[float], tuple[float, float, float]]) -> dict[int, scene.ContactMark]:
    """The ``ContactMark`` of each occupied slot at ``row``: point and force carried into
    the frame of the slot's link (its moving body) by that body's world pose ``R_world (L,
    3, 3)``, ``p_world (L, 3)``; a link the robot does not have is not drawn."""
    out: dict[int, scene.ContactMark] = {}
    for slot in np.flatnonzero(active[row]):
        k = link_index(str(slots.link[row, slot]))
        if k is None:
            continue
        body = link_index.robot.links[k].name
        R = R_world[k]
        p_link = R.T @ (slots.point[row, slot] - p_world[k])
        f_link = R.T @ slots.force[row, slot]
        out[int(slot)] = scene.ContactMark(body, p_link, f_link,
                                           rgb(float(slots.confidence[row, slot])),
                                           ellipsoids.get(body))
    return out


# =========================================================================== channels
class Channels:
    """The schemas and channels of one export's MCAP writer (registered once each)."""

    def __init__(self, writer: Any) -> None:
        self.writer = writer
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._raw: dict[RawChannel, int] = {}
        self.topics: dict[int, str] = {}

    def schema(self, name: str, encoding: str, data: bytes) -> int:
        key = (name, encoding, data)
        if key not in self._schemas:
            self._schemas[key] = (0 if not name and not encoding and not data
                                  else self.writer.register_schema(name, encoding, data))
        return self._schemas[key]

    def channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        channel_id = int(self.writer.register_channel(topic, message_encoding, schema_id))
        self.topics[channel_id] = topic
        return channel_id

    def protobuf(self, topic: str, message_class: Any) -> int:
        schema_id = self.schema(message_class.DESCRIPTOR.full_name, "protobuf",
                                scene.file_descriptor_set(message_class))
        return self.channel(topic, "protobuf", schema_id)

    def ros2(self, topic: str, msgtype: str, definition: str) -> int:
        return self.channel(topic, "cdr", self.schema(msgtype, "ros2msg", definition.encode()))

    def raw(self, channel: RawChannel) -> int:
        """The channel of a copied log topic: its topic, encodings and schema as stored."""
        if channel not in self._raw:
            if channel.topic.startswith(TOPIC_PREFIX):
                raise ReportError(f"the log has a topic {channel.topic} under {TOPIC_PREFIX}, "
                                  "where the export writes its own: it cannot be copied beside "
                                  "them (export without the log)")
            schema_id = self.schema(channel.schema_name, channel.schema_encoding,
                                    bytes(channel.schema_data))
            self._raw[channel] = self.channel(channel.topic, channel.message_encoding, schema_id)
        return self._raw[channel]


# =========================================================================== generation
Message = tuple[int, int, int, bytes]
"""One message to write: log time [ns], channel id, publish time [ns], bytes."""


@dataclass(frozen=True)
class _Plan:
    inputs: ExportInputs
    rate_hz: float
    scale_m_per_n: float


def _meshes(robot: RobotModel) -> list[scene.LinkMesh]:
    meshes = []
    cache: MeshCache = {}
    for link in robot.links:
        parts = robot.link_mesh(link.name, cache)
        if not parts:
            continue
        vertices = np.concatenate([v for v, _ in parts])
        offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
        faces = np.concatenate([f + o for (_, f), o in zip(parts, offsets, strict=True)])
        meshes.append(scene.LinkMesh(link.name, scene.stl_bytes(vertices, faces)))
    return meshes


def _or_minus_one(index: int | None) -> int:
    return -1 if index is None else index


def _truth_rgb(_confidence: float) -> tuple[float, float, float]:
    return scene.TRUTH_RGB


def _own_messages(plan: _Plan, channels: Channels, ros2: Ros2Types,
                  progress: Callable[[int, int], None] | None) -> Iterator[Message]:
    """The export's own messages in time order, generated ``BLOCK_ROWS`` samples at a time."""
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    inputs = plan.inputs
    robot = inputs.robot
    n = inputs.samples
    names = tuple(link.name for link in robot.links)
    parents = link_parents(robot)
    frames = [scene.frame_of(name) for name in names]
    parent_frames = [scene.WORLD_FRAME if p < 0 else frames[p] for p in parents]
    link_index = LinkIndex(robot)
    ellipsoids = {name: (g.ellipsoid.center, g.ellipsoid.rotation, g.ellipsoid.semi_axes)
                  for name, g in robot.geometry.items()}

    tf = channels.protobuf(TF_TOPIC, FrameTransforms)
    transforms = scene.FrameTransformsBuilder(parent_frames, frames)
    robot_channel = channels.protobuf(ROBOT_TOPIC, SceneUpdate)
    contacts = channels.protobuf(CONTACTS_TOPIC, SceneUpdate)
    truth_channel = channels.protobuf(TRUTH_TOPIC, SceneUpdate) if inputs.truth else -1
    wrench = channels.ros2(WRENCH_TOPIC, WRENCH_TYPE, ros2.wrench_definition)
    contact = channels.ros2(CONTACT_TOPIC, CONTACT_TYPE, ros2.contact_definition)
    keep = kept_rows(inputs.t, plan.rate_hz)

    if n:
        first = int(inputs.stamps_ns[0])
        yield (first, robot_channel, first, scene.robot_scene(first, _meshes(robot)))
    for block in inputs.blocks(BLOCK_ROWS):
        yield from _block_messages(plan, block, keep[block.start:block.start + len(block.t)],
                                   _BlockWriters(tf, contacts, truth_channel, wrench, contact,
                                                 transforms, ros2),
                                   _Links(names, parents, link_index, ellipsoids))
        if progress is not None:
            progress(block.start + len(block.t), n)


@dataclass(frozen=True)
class _BlockWriters:
    tf: int
    contacts: int
    truth: int
    wrench: int
    contact: int
    transforms: scene.FrameTransformsBuilder
    ros2: Ros2Types


@dataclass(frozen=True)
class _Links:
    names: tuple[str, ...]
    parents: list[int]
    index: LinkIndex
    ellipsoids: dict[str, Any]


def _block_messages(plan: _Plan, block: Block, keep: np.ndarray, out: _BlockWriters,
                    links: _Links) -> Iterator[Message]:
    """The export's own messages of one block of samples, in time order."""
    robot, stamps, t = plan.inputs.robot, block.stamps_ns, block.t
    estimates, events = block.estimates, plan.inputs.events
    n = len(t)
    estimated = estimate_slots(t, estimates, events)
    truth = truth_slots(block.truth)
    active = estimated.active()
    truth_active = truth.active() if truth is not None else None
    force = estimates[list(schema.ESTIMATE_FORCE_COLUMNS)].to_numpy(dtype=np.float64)
    moment = (estimates[list(schema.ESTIMATE_MOMENT_COLUMNS)].to_numpy(dtype=np.float64)
              if all(c in estimates for c in schema.ESTIMATE_MOMENT_COLUMNS)
              else np.full((n, 3), np.nan))
    main_link = np.where(estimates["contact"].to_numpy(dtype=bool) if "contact" in estimates
                         else True, estimates["link"].fillna("").astype(str).to_numpy(object), "")
    probability = event_probability(t, main_link, events, None)
    margin = (estimates["margin"].to_numpy(dtype=np.float64) if "margin" in estimates
              else np.full(n, np.nan))
    force_norm = np.linalg.norm(force, axis=1).tolist()
    wrench_values = np.concatenate([force, moment], axis=1).tolist()
    count = (estimates[schema.CONTACT_COUNT].to_numpy(dtype=np.int64)
             if schema.CONTACT_COUNT in estimates else (main_link != "").astype(np.int64))

    kept = np.flatnonzero(keep)
    R_world, p_world = kinematics.link_poses(robot, block.q[kept], links.names)
    R_rel, p_rel = relative_poses(R_world, p_world, links.parents)
    quat_rel = scene.quat_xyzw(R_rel)
    if truth is not None and block.q_truth is not None:
        R_truth, p_truth = kinematics.link_poses(robot, block.q_truth[kept], links.names)
    else:
        R_truth, p_truth = R_world, p_world
    position = {int(row): j for j, row in enumerate(kept)}
    for row in range(n):
        stamp = int(stamps[row])
        j = position.get(row)
        if j is not None:
            yield (stamp, out.tf, stamp, out.transforms.serialize(stamp, p_rel[j], quat_rel[j]))
            yield (stamp, out.contacts, stamp, scene.contact_scene(
                stamp, "contact", estimated.slots,
                marks(estimated, row, active, links.index, R_world[j], p_world[j],
                      links.ellipsoids, scene.confidence_rgb), plan.scale_m_per_n))
            if truth is not None and truth_active is not None:
                yield (stamp, out.truth, stamp, scene.contact_scene(
                    stamp, "truth", truth.slots,
                    marks(truth, row, truth_active, links.index, R_truth[j], p_truth[j],
                          links.ellipsoids, _truth_rgb), plan.scale_m_per_n))
        values = wrench_values[row]
        yield (stamp, out.wrench, stamp, out.ros2.wrench(stamp, scene.WORLD_FRAME, values[0:3],
                                                         values[3:6]))
        name = str(main_link[row])
        yield (stamp, out.contact, stamp, out.ros2.contact(
            stamp, scene.WORLD_FRAME, force_norm=force_norm[row],
            link_index=_or_minus_one(links.index(name)) if name else -1, link=name,
            margin=float(margin[row]), link_probability=float(probability[row]),
            contacts=int(count[row])))


def _log_stream(messages: Iterable[RawMessage], channels: Channels, counter: list[int]
                ) -> Iterator[Message]:
    for message in messages:
        counter[0] += 1
        yield (int(message.log_time_ns), channels.raw(message.channel),
               int(message.publish_time_ns), bytes(message.data))


def _metadata(plan: _Plan, dataset: Path, with_log: bool) -> dict[str, str]:
    inputs = plan.inputs
    return {"format": EXPORT_FORMAT, "format_version": "1", "virtualskin_version": __version__,
            "dataset": str(dataset.resolve()), "variant": inputs.label, "robot": inputs.robot.name,
            "scale_m_per_n": repr(plan.scale_m_per_n), "rate_hz": repr(plan.rate_hz),
            "t0_stamp_ns": str(int(inputs.stamps_ns[0]) if len(inputs.stamps_ns) else 0),
            "base_pose": f"state stage ({inputs.state_source})",
            "log_copied": "true" if with_log else "false"}


# =========================================================================== entry point
def _positive(value: float, what: str) -> float:
    if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value) \
            or value <= 0:
        raise ReportError(f"{what} must be a finite number > 0, not {value!r}")
    return float(value)


def export_dataset(dataset: Path, output: Path, *, variant: str | None = None,
                   rate_hz: float = DEFAULT_RATE_HZ,
                   log_messages: Iterable[RawMessage] | None = None,
                   overwrite: bool = False, progress: Callable[[int, int], None] | None = None,
                   scale_m_per_n: float = DEFAULT_SCALE_M_PER_N,
                   inputs: Sequence[str | Path] = (), robot: RobotModel | None = None
                   ) -> ExportSummary:
    """Write the estimate ``variant`` of ``dataset`` as the MCAP ``output`` and its Foxglove
    layout ``output.with_suffix(".layout.json")`` (module docstring; docs/export.md).

    ``variant``: an estimate label of the dataset (None: the only one, else ``dynamic``).
    ``rate_hz`` [Hz]: the most transforms and scene updates per second. ``log_messages``:
    the original log's messages (``data.logs.raw.iter_raw_messages``), copied channel for
    channel, bytes and times unchanged. ``overwrite``: replace an earlier export (never a
    file virtualskin did not write: ``files.check_output``). ``progress(done, total)``:
    samples generated. ``scale_m_per_n`` [m/N]: arrow length per newton. ``inputs``: further
    paths the outputs must stay clear of (the log being copied). ``robot``: the dataset's
    robot already loaded (a batch loads it once), else loaded from its ``meta.json``. Raises ``ReportError``,
    ``DataError`` or ``OutputError`` naming what is wrong; on any failure (an interrupt too)
    the outputs are left as they were.
    """
    from mcap.writer import CompressionType, Writer

    dataset, output = Path(dataset), Path(output)
    rate_hz = _positive(rate_hz, "the export rate [Hz]")
    scale_m_per_n = _positive(scale_m_per_n, "the arrow scale [m/N]")
    if output.suffix.lower() != ".mcap":
        raise ReportError(f"the export {output} is an MCAP file: give it a name ending in .mcap")
    with open_inputs(dataset, variant, robot) as opened:
        plan = _Plan(opened, rate_hz, scale_m_per_n)
        sources = [dataset, *inputs]
        target = check_output(output, EXPORT_MARKER, overwrite=overwrite, inputs=sources)
        layout_target = check_output(layouts.layout_suffix_path(output), layouts.LAYOUT_MARKER,
                                     overwrite=overwrite, inputs=sources)
        counts: dict[int, int] = {}
        copied = [0]
        topics: dict[int, str] = {}

        def write(path: Path) -> None:
            with open(path, "wb") as stream:
                writer = Writer(stream, compression=CompressionType.ZSTD)
                writer.start(profile="", library=f"virtualskin {__version__} export")
                writer.add_metadata(METADATA_NAME, _metadata(plan, dataset, log_messages is not None))
                channels = Channels(writer)
                streams = [_own_messages(plan, channels, Ros2Types.create(), progress)]
                if log_messages is not None:
                    streams.append(_log_stream(log_messages, channels, copied))
                for log_time, channel_id, publish_time, data in heapq.merge(
                        *streams, key=lambda message: message[0]):
                    writer.add_message(channel_id=channel_id, log_time=log_time, data=data,
                                       publish_time=publish_time)
                    counts[channel_id] = counts.get(channel_id, 0) + 1
                writer.finish()
                topics.update(channels.topics)

        atomic_write(target, write)
    t = plan.inputs.t
    label = plan.inputs.label
    atomic_write_text(layout_target, layouts.layout_text(layouts.foxglove_layout(
        base_frame=scene.frame_of(plan.inputs.robot.links[0].name), wrench_topic=WRENCH_TOPIC,
        contact_topic=CONTACT_TOPIC,
        scene_topics=[ROBOT_TOPIC, CONTACTS_TOPIC, *([TRUTH_TOPIC] if plan.inputs.truth
                                                     else [])],
        dataset=str(dataset), label=label)))
    messages: dict[str, int] = {}
    for channel_id, number in counts.items():
        messages[topics[channel_id]] = messages.get(topics[channel_id], 0) + number
    return ExportSummary(output=target, layout=layout_target, dataset=dataset, label=label,
                         samples=len(t), duration_s=float(t[-1] - t[0]) if len(t) else 0.0,
                         messages=messages, log_messages=copied[0],
                         state_source=plan.inputs.state_source, scale_m_per_n=scale_m_per_n,
                         rate_hz=rate_hz)
