"""The Foxglove export read back with the mcap reader and independent decoders (mcap-protobuf,
mcap_ros2, rosbags), against Pinocchio's forward kinematics and the dataset's own tables."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pinocchio as pin
import pytest

from virtualskin.errors import ReportError
from virtualskin.files import OutputError
from virtualskin.reports.export import (
    CONTACT_TOPIC,
    CONTACTS_TOPIC,
    EXPORT_MARKER,
    LAYOUT_MARKER,
    ROBOT_TOPIC,
    TF_TOPIC,
    TRUTH_TOPIC,
    WRENCH_TOPIC,
    export_dataset,
)

T0_NS = 1_700_000_000_123_456_789
"""The log's start the copied dataset records (``meta.json["clock"]["t0_stamp_ns"]``)."""


def _copy(dataset: Path, target: Path) -> Path:
    shutil.copytree(dataset, target)
    meta = json.loads((target / "meta.json").read_text())
    meta["clock"]["t0_stamp_ns"] = T0_NS
    (target / "meta.json").write_text(json.dumps(meta))
    return target


def _write_log(path: Path) -> None:
    """A small MCAP of foreign topics: a ros2msg channel, a JSON one and a schemaless one."""
    from mcap.writer import Writer

    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="ros2", library="test")
        text = writer.register_schema("std_msgs/msg/String", "ros2msg", b"string data\n")
        js = writer.register_schema("Thing", "jsonschema", b'{"type": "object"}')
        channels = [writer.register_channel("/chatter", "cdr", text),
                    writer.register_channel("/thing", "json", js),
                    writer.register_channel("/blob", "application/octet-stream", 0)]
        rng = np.random.default_rng(3)
        for k in range(40):
            payload = bytes(rng.integers(0, 256, 5 + k % 7, dtype=np.uint8))
            log_time = T0_NS + k * 150_000_000 + 7
            writer.add_message(channels[k % 3], log_time=log_time, data=payload,
                               publish_time=log_time - 1000 - k)
        writer.finish()


def _raw_messages(path: Path) -> list:
    from mcap.reader import make_reader

    from virtualskin.data.logs.raw import RawChannel, RawMessage

    out = []
    with open(path, "rb") as stream:
        for schema, channel, message in make_reader(stream).iter_messages(log_time_order=True):
            raw = RawChannel(channel.topic, channel.message_encoding,
                             schema.name if schema else "", schema.encoding if schema else "",
                             bytes(schema.data) if schema else b"")
            out.append(RawMessage(raw, message.log_time, message.publish_time,
                                  bytes(message.data)))
    return out


def _read(path: Path) -> dict:
    """Every message of an export by topic: (log time, publish time, decoded or raw, schema)."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
    from mcap_ros2.decoder import DecoderFactory as Ros2Decoders

    out: dict = {"messages": {}, "schemas": {}, "channels": {}, "metadata": {}}
    factories = [ProtobufDecoders(), Ros2Decoders()]
    decoders: dict = {}
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        for record in reader.iter_metadata():
            out["metadata"][record.name] = dict(record.metadata)
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if channel.id not in decoders and channel.topic.startswith("/vskin/"):
                decoders[channel.id] = next(
                    (d for d in (f.decoder_for(channel.message_encoding, schema)
                                 for f in factories) if d is not None), None)
            decoder = decoders.get(channel.id)
            decoded = decoder(message.data) if decoder is not None else None
            out["messages"].setdefault(channel.topic, []).append(
                (message.log_time, message.publish_time, decoded, bytes(message.data)))
            out["schemas"][channel.topic] = ((schema.name, schema.encoding, bytes(schema.data))
                                             if schema else ("", "", b""))
            out["channels"][channel.topic] = channel.message_encoding
    return out


@pytest.fixture(scope="module")
def exported(dataset, g1, tmp_path_factory):
    folder = tmp_path_factory.mktemp("export")
    data = _copy(dataset, folder / "ds")
    log = folder / "log.mcap"
    _write_log(log)
    seen = []
    summary = export_dataset(data, folder / "out" / "view.mcap", log_messages=_raw_messages(log),
                             progress=lambda done, total: seen.append((done, total)),
                             inputs=[log], robot=g1)
    return {"summary": summary, "read": _read(summary.output), "dataset": data, "log": log,
            "progress": seen}


def _tables(data: Path):
    signals = pd.read_parquet(data / "signals.parquet")
    estimates = pd.read_parquet(data / "estimates-dynamic.parquet")
    return signals, estimates


def _q(robot, signals: pd.DataFrame, prefix: str = "base") -> np.ndarray:
    base = signals[[f"{prefix}.{a}" for a in ("px", "py", "pz", "qx", "qy", "qz", "qw")]]
    base = base.to_numpy(dtype=float, copy=True)
    base[:, 3:7] /= np.linalg.norm(base[:, 3:7], axis=1, keepdims=True)
    joints = signals[[f"q.{j}" for j in robot.joint_names]].to_numpy(dtype=float)
    return np.concatenate([base, joints], axis=1)


def _oMi(robot, q: np.ndarray) -> list:
    data = robot.model.createData()
    pin.forwardKinematics(robot.model, data, q)
    return [data.oMi[i].copy() for i in range(robot.model.njoints)]


def _rotation(quat) -> np.ndarray:
    return pin.Quaternion(quat.w, quat.x, quat.y, quat.z).normalized().toRotationMatrix()


def _stamps(signals: pd.DataFrame) -> np.ndarray:
    return T0_NS + np.round(signals["t"].to_numpy() * 1e9).astype(np.int64)


def test_topics_schemas_counts_and_stamps(exported):
    read, summary = exported["read"], exported["summary"]
    signals, _ = _tables(exported["dataset"])
    n = len(signals)
    counts = {topic: len(m) for topic, m in read["messages"].items()}
    assert counts == {TF_TOPIC: n, ROBOT_TOPIC: 1, CONTACTS_TOPIC: n, TRUTH_TOPIC: n,
                      WRENCH_TOPIC: n, CONTACT_TOPIC: n, "/chatter": 14, "/thing": 13,
                      "/blob": 13}
    assert summary.messages == counts and summary.log_messages == 40
    names = {topic: read["schemas"][topic][:2] for topic in counts}
    assert names[TF_TOPIC] == ("foxglove.FrameTransforms", "protobuf")
    for topic in (ROBOT_TOPIC, CONTACTS_TOPIC, TRUTH_TOPIC):
        assert names[topic] == ("foxglove.SceneUpdate", "protobuf")
    assert names[WRENCH_TOPIC] == ("geometry_msgs/msg/WrenchStamped", "ros2msg")
    assert names[CONTACT_TOPIC] == ("virtualskin_msgs/msg/Contact", "ros2msg")
    stamps = _stamps(signals)
    for topic in (TF_TOPIC, CONTACTS_TOPIC, WRENCH_TOPIC, CONTACT_TOPIC):
        times = np.array([m[0] for m in read["messages"][topic]])
        assert np.array_equal(times, stamps), topic
    tf = read["messages"][TF_TOPIC]
    for _, _, decoded, _ in tf[::50]:
        assert decoded.transforms[0].timestamp.ToNanoseconds() in set(stamps.tolist())
    wrench_header = read["messages"][WRENCH_TOPIC][7][2].header
    assert wrench_header.stamp.sec * 10**9 + wrench_header.stamp.nanosec == stamps[7]
    meta = read["metadata"]["vskin"]
    assert meta["format"] == "virtualskin-export" and meta["variant"] == "dynamic"
    assert float(meta["scale_m_per_n"]) == summary.scale_m_per_n
    assert exported["progress"][-1] == (n, n)


def test_transform_chain_equals_pinocchio(exported, g1):
    signals, _ = _tables(exported["dataset"])
    q = _q(g1, signals)
    tf = exported["read"]["messages"][TF_TOPIC]
    for row in (0, 77, len(tf) - 1):
        edges = {t.child_frame_id: t for t in tf[row][2].transforms}
        assert set(edges) == {f"vskin/{link.name}" for link in g1.links}
        oMi = _oMi(g1, q[row])
        for link in g1.links:
            R, p, frame = np.eye(3), np.zeros(3), f"vskin/{link.name}"
            while frame != "vskin/world":  # compose child → ... → world
                edge = edges[frame]
                R_edge = _rotation(edge.rotation)
                p_edge = np.array([edge.translation.x, edge.translation.y, edge.translation.z])
                R, p = R_edge @ R, R_edge @ p + p_edge
                frame = edge.parent_frame_id
            truth = oMi[link.joint_id]
            assert np.allclose(p, truth.translation, atol=1e-6), link.name
            assert np.allclose(R, truth.rotation, atol=1e-6), link.name


def test_robot_meshes_are_embedded_stl_on_link_frames(exported, g1):
    (_, _, update, _), = exported["read"]["messages"][ROBOT_TOPIC]
    cache: dict = {}
    faces_of = {link.name: sum(len(f) for _, f in g1.link_mesh(link.name, cache))
                for link in g1.links}
    frames = {e.frame_id for e in update.entities}
    assert frames == {f"vskin/{name}" for name, faces in faces_of.items() if faces}
    for entity in update.entities:
        assert entity.frame_locked and len(entity.models) == 1
        model = entity.models[0]
        assert model.media_type == "model/stl" and not model.url
        faces = int.from_bytes(model.data[80:84], "little")
        assert len(model.data) == 84 + 50 * faces > 84
        link = entity.frame_id.removeprefix("vskin/")
        assert faces == faces_of[link]


def _arrow_world(arrow, pose) -> tuple[np.ndarray, np.ndarray, float]:
    R_link = pose.rotation
    origin_link = np.array([arrow.pose.position.x, arrow.pose.position.y, arrow.pose.position.z])
    direction_link = _rotation(arrow.pose.orientation)[:, 0]
    return (R_link @ origin_link + pose.translation, R_link @ direction_link,
            arrow.shaft_length + arrow.head_length)


def test_arrows_at_the_estimated_point_along_the_force_nothing_outside(exported, g1):
    signals, estimates = _tables(exported["dataset"])
    q = _q(g1, signals)
    scale = exported["summary"].scale_m_per_n
    updates = exported["read"]["messages"][CONTACTS_TOPIC]
    in_contact = 0
    for row, (_, _, update, _) in enumerate(updates):
        link = estimates["link"].iloc[row]
        if not link:
            assert len(update.entities) == 0, row
            assert [d.id for d in update.deletions] == ["contact/0"]
            continue
        in_contact += 1
        (entity,) = update.entities
        assert entity.id == "contact/0" and entity.frame_id == f"vskin/{link}"
        (arrow,) = entity.arrows
        assert len(entity.spheres) == 1  # the link's ellipsoid, highlighted
        origin, direction, length = _arrow_world(arrow, _oMi(g1, q[row])[g1.link(link).joint_id])
        point = estimates.loc[row, ["px", "py", "pz"]].to_numpy(dtype=float)
        force = estimates.loc[row, ["fx", "fy", "fz"]].to_numpy(dtype=float)
        assert np.allclose(origin, point, atol=1e-6)
        assert np.dot(direction, force) / np.linalg.norm(force) > 1 - 1e-9
        assert length == pytest.approx(scale * np.linalg.norm(force), rel=1e-9)
    assert in_contact == int((estimates["link"] != "").sum()) > 50


def test_truth_arrows_sit_on_the_true_link_point(exported, g1):
    signals, _ = _tables(exported["dataset"])
    q_truth = _q(g1, signals, "truth.base")
    updates = exported["read"]["messages"][TRUTH_TOPIC]
    drawn = 0
    for row, (_, _, update, _) in enumerate(updates):
        link = signals["truth.link"].iloc[row]
        if not link:
            assert len(update.entities) == 0
            continue
        drawn += 1
        (entity,) = update.entities
        assert entity.frame_id == f"vskin/{link}"
        # the arrow sits where the true point is on the link (truth base), whatever the
        # estimated base (the synthetic estimate's base is 1 cm off in x)
        origin, direction, _ = _arrow_world(entity.arrows[0],
                                            _oMi(g1, q_truth[row])[g1.link(link).joint_id])
        point = signals.loc[row, ["truth.px", "truth.py", "truth.pz"]].to_numpy(dtype=float)
        force = signals.loc[row, ["truth.fx", "truth.fy", "truth.fz"]].to_numpy(dtype=float)
        assert np.allclose(origin, point, atol=1e-6)
        assert np.dot(direction, force) / np.linalg.norm(force) > 1 - 1e-9
    assert drawn > 50


def test_ros2_series_decode_with_mcap_ros2_and_rosbags(exported, g1):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    _, estimates = _tables(exported["dataset"])
    read = exported["read"]
    store = get_typestore(Stores.EMPTY)
    for topic in (WRENCH_TOPIC, CONTACT_TOPIC):
        name, _, text = read["schemas"][topic]
        store.register(get_types_from_msg(text.decode(), name))
    force = estimates[["fx", "fy", "fz"]].to_numpy(dtype=float)
    links = [link.name for link in g1.links]
    for row in range(0, len(estimates), 13):
        _, _, by_mcap, data = read["messages"][WRENCH_TOPIC][row]
        by_rosbags = store.deserialize_cdr(data, "geometry_msgs/msg/WrenchStamped")
        for decoded in (by_mcap, by_rosbags):
            f = decoded.wrench.force
            assert (f.x, f.y, f.z) == tuple(force[row])
            assert decoded.header.frame_id == "vskin/world"
        _, _, by_mcap, data = read["messages"][CONTACT_TOPIC][row]
        by_rosbags = store.deserialize_cdr(data, "virtualskin_msgs/msg/Contact")
        link = estimates["link"].iloc[row]
        for decoded in (by_mcap, by_rosbags):
            assert decoded.force_norm == pytest.approx(np.linalg.norm(force[row]), rel=1e-12)
            assert decoded.link == link
            assert decoded.link_index == (links.index(link) if link else -1)
            assert decoded.contacts == (1 if link else 0)


def test_log_copied_byte_for_byte(exported):
    read = exported["read"]
    originals = _raw_messages(exported["log"])
    for topic in ("/chatter", "/thing", "/blob"):
        mine = [m for m in originals if m.channel.topic == topic]
        assert [(m[0], m[1], m[3]) for m in read["messages"][topic]] == [
            (m.log_time_ns, m.publish_time_ns, m.data) for m in mine]
        channel = mine[0].channel
        assert read["schemas"][topic] == (channel.schema_name, channel.schema_encoding,
                                          channel.schema_data)
        assert read["channels"][topic] == channel.message_encoding


def test_layout_and_marker(exported):
    summary = exported["summary"]
    layout = json.loads(summary.layout.read_text())
    assert summary.layout.name == "view.layout.json"
    assert layout["configById"]["3D!vskin"]["followTf"] == "vskin/pelvis"
    assert layout["configById"]["3D!vskin"]["scene"]["meshUpAxis"] == "z_up"
    paths = [p["value"] for c in layout["configById"].values() for p in c.get("paths", [])]
    assert {"/vskin/wrench.wrench.force.x", "/vskin/wrench.wrench.force.z",
            "/vskin/contact.force_norm"} <= set(paths)
    assert EXPORT_MARKER.found(summary.output) and LAYOUT_MARKER.found(summary.layout)
    assert not EXPORT_MARKER.found(exported["log"])  # an MCAP, but not an export


def test_rate_and_cached_state(dataset, g1, tmp_path):
    """At 20 Hz one transform per 50 ms bin; the base pose is the cached state artifact's."""
    from virtualskin.pipeline.cache import StageCache
    from virtualskin.pipeline.stages.state import State

    data = _copy(dataset, tmp_path / "ds")
    signals, _ = _tables(data)
    q = _q(g1, signals)
    q[:, 2] += 1.0  # a state that is not the odometry's: the export must take this one
    StageCache(data).store("state", "0123456789abcdef", "", {}, "test", [],
                           State(q=q, v=np.zeros((len(q), g1.nv)), source="odometry",
                                 stance=np.ones((len(q), 2), dtype=bool)))
    record = json.loads((data / "estimates-dynamic.json").read_text())
    record["stages"]["state"] = "0123456789abcdef"
    (data / "estimates-dynamic.json").write_text(json.dumps(record))
    summary = export_dataset(data, tmp_path / "slow.mcap", rate_hz=20.0, robot=g1)
    assert summary.state_source == "cache"
    read = _read(summary.output)
    t = signals["t"].to_numpy()
    bins = np.floor(t * 20.0 + 1e-9)
    expected = _stamps(signals)[np.r_[True, bins[1:] != bins[:-1]]]
    for topic in (TF_TOPIC, CONTACTS_TOPIC, TRUTH_TOPIC):
        assert np.array_equal([m[0] for m in read["messages"][topic]], expected)
    assert len(read["messages"][WRENCH_TOPIC]) == len(t)
    base = next(x for x in read["messages"][TF_TOPIC][3][2].transforms
                if x.parent_frame_id == "vskin/world")
    row = int(np.flatnonzero(_stamps(signals) == expected[3])[0])
    assert base.translation.z == pytest.approx(q[row, 2], abs=1e-9)


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_bad_inputs(exported, g1, tmp_path):
    from tests.reports.synthetic import write_synthetic_dataset

    bare = write_synthetic_dataset(tmp_path / "bare", g1, variants=())
    with pytest.raises(ReportError, match="run `vskin estimate"):
        export_dataset(bare, tmp_path / "a.mcap")
    broken = _copy(exported["dataset"], tmp_path / "broken")
    estimates = pd.read_parquet(broken / "estimates-dynamic.parquet").drop(columns=["px"])
    estimates.to_parquet(broken / "estimates-dynamic.parquet")
    with pytest.raises(ReportError, match=r"lack column\(s\) px: run `vskin estimate` again"):
        export_dataset(broken, tmp_path / "a.mcap")
    data = exported["dataset"]
    with pytest.raises(ReportError, match="no estimate 'nope'; estimates: dynamic"):
        export_dataset(data, tmp_path / "a.mcap", variant="nope")
    with pytest.raises(ReportError, match="finite number > 0"):
        export_dataset(data, tmp_path / "a.mcap", rate_hz=0.0)
    with pytest.raises(ReportError, match=r"ending in \.mcap"):
        export_dataset(data, tmp_path / "a.bag")
    foreign = tmp_path / "mine.mcap"
    foreign.write_bytes(b"my own notes")
    before = _sha(foreign)
    with pytest.raises(OutputError, match="not a Foxglove export"):
        export_dataset(data, foreign, overwrite=True)
    assert _sha(foreign) == before
    output = exported["summary"].output
    before = _sha(output)
    with pytest.raises(OutputError, match="exists already"):
        export_dataset(data, output)
    assert _sha(output) == before
    with pytest.raises(OutputError, match="onto, inside or over the input"):
        export_dataset(data, data / "view.mcap")
    assert not list(tmp_path.glob("a*")) and not (data / "view.mcap").exists()


def test_interrupted_export_leaves_nothing(exported, g1, tmp_path):
    """An interrupt mid-export (here from the progress callback) leaves no output, no
    layout and no temporary beside them."""

    def interrupt(done: int, total: int) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        export_dataset(exported["dataset"], tmp_path / "view.mcap", progress=interrupt,
                       robot=g1)
    assert list(tmp_path.iterdir()) == []


def test_several_contacts_by_slot_coloured_by_their_events():
    """Two slots (``c0.*``, ``c1.*``): each slot's contacts are its own, coloured by the
    probability of the event of that slot and link, else by the sample's margin; an empty
    slot's entity is deleted while the other is drawn."""
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    from virtualskin.data import schema
    from virtualskin.reports.export import scene
    from virtualskin.reports.export.write import MARGIN_FULL_M, estimate_slots

    t = np.arange(6) * 0.1
    table = pd.DataFrame({c: np.zeros(6) for c in schema.ESTIMATES_COLUMNS if c not in
                          ("link", "link_raw", "runner_up", "contact")})
    table["t"] = t
    table["contact"] = True
    table["link"] = "torso_link"
    table["margin"] = [0.01, 0.01, 0.01, 0.04, 0.01, np.nan]
    table[schema.CONTACT_COUNT] = [1, 2, 2, 1, 0, 0]
    for k, links in enumerate((["torso_link"] * 4 + ["", ""], ["", "left_knee_link",
                                                                "left_knee_link", "", "", ""])):
        names = schema.contact_columns(k)
        table[names[0]] = links
        for axis, column in enumerate(names[1:4]):
            table[column] = np.where(np.array(links) != "", 10.0 * (axis + 1 + k), np.nan)
        for axis, column in enumerate(names[4:7]):
            table[column] = np.where(np.array(links) != "", 0.1 * axis, np.nan)
    events = pd.DataFrame({"start": [0.0, 0.1], "end": [0.25, 0.2],
                           "link": ["torso_link", "left_knee_link"], "slot": [0, 1],
                           "link_probability": [0.9, 0.6]})
    slots = estimate_slots(t, table, events)
    active = slots.active()
    assert active.tolist() == [[True, False], [True, True], [True, True], [True, False],
                               [False, False], [False, False]]
    assert slots.confidence[0:3, 0].tolist() == [0.9, 0.9, 0.9]  # the torso event, slot 0
    assert slots.confidence[3, 0] == 1.0  # after its event: margin 0.04 m, clipped
    assert slots.confidence[1:3, 1].tolist() == [0.6, 0.6]
    assert slots.confidence[4, 0] == pytest.approx(0.01 / MARGIN_FULL_M)
    mark = scene.ContactMark("left_knee_link", np.zeros(3), np.array([0.0, 0.0, 5.0]),
                             scene.confidence_rgb(0.6), None)
    update = SceneUpdate.FromString(scene.contact_scene(123, "contact", 2, {1: mark}, 0.01))
    assert [e.id for e in update.entities] == ["contact/1"]
    assert [d.id for d in update.deletions] == ["contact/0"]
    arrow = update.entities[0].arrows[0]
    assert arrow.shaft_length + arrow.head_length == pytest.approx(0.05)
    assert _rotation(arrow.pose.orientation)[:, 0] == pytest.approx([0.0, 0.0, 1.0])


def test_a_fused_link_is_drawn_on_its_body(g1):
    from virtualskin.reports.export.write import LinkIndex

    index = LinkIndex(g1)
    body = next(link for link in g1.links if len(link.fused) > 1)
    assert index(body.fused[1]) == index(body.name) == g1.links.index(body)
    assert index("no_such_link") is None
