"""The simulator loop's fast glue against the plain code: state conversions, contacts' JSON, message bytes."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest

from virtualskin.data.messages import Encoder
from virtualskin.data.sim.controller import stance_configuration
from virtualskin.data.sim.run import (
    CdrEmitter,
    Emitter,
    FastEmitter,
    ReferenceEmitter,
    TruthContact,
    TruthSlots,
    contacts_json,
)
from virtualskin.data.sim.sensors import REALISTIC, SensorModel
from virtualskin.data.sim.world import FastStates, WeldedStates, build_sim_world, sole_box
from virtualskin.models.robot import RobotModel


def _random_state(rng: np.random.Generator, nq: int, nv: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    qpos = rng.standard_normal(nq)
    qpos[3:7] /= np.linalg.norm(qpos[3:7])
    return qpos, rng.standard_normal(nv), rng.standard_normal(nv)


def test_step_state_is_q_v_rotation_bit_for_bit(g1: RobotModel) -> None:
    """``step_state``/``step_vdot`` give exactly ``q_v_rotation``/``vdot_from``'s numbers
    (free base, negative quaternion w included), and a welded base's rotation."""
    world, _ = build_sim_world(g1, timestep=0.001)
    states = FastStates(world.index)
    rng = np.random.default_rng(3)
    for k in range(20):
        qpos, qvel, qacc = _random_state(rng, world.model.nq, world.model.nv)
        if k % 2:
            qpos[3:7] = -np.abs(qpos[3:7])
        q, v, R = states.step_state(qpos, qvel)
        q_ref, v_ref, R_ref = states.q_v_rotation(qpos, qvel)
        np.testing.assert_array_equal(q, q_ref)
        np.testing.assert_array_equal(v, v_ref)
        np.testing.assert_array_equal(R, R_ref)
        np.testing.assert_array_equal(states.step_vdot(R, qvel, qacc),
                                      states.vdot_from(R_ref, qvel, qacc))
        np.testing.assert_array_equal(states.step_vdot(R, qvel, qacc),
                                      states.vdot(qpos, qvel, qacc))
    q0 = stance_configuration(g1, sole_box=sole_box(world, g1))
    q0[3:7] = [0.1, -0.2, 0.3, 0.9]
    q0[3:7] /= np.linalg.norm(q0[3:7])
    welded_world, _ = build_sim_world(g1, timestep=0.001, welded_base=q0[0:7])
    welded = WeldedStates(welded_world.index, q0[0:7])
    qpos, qvel, qacc = _random_state(rng, welded_world.model.nq, welded_world.model.nv)
    for got, want in zip(welded.step_state(qpos, qvel), welded.q_v_rotation(qpos, qvel),
                         strict=True):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(welded.step_vdot(np.eye(3), qvel, qacc),
                                  welded.vdot(qpos, qvel, qacc))


def test_quat_xyzw_is_quat_wxyz_reordered(g1: RobotModel) -> None:
    """The message quaternion of ``quat_xyzw`` is ``quat_wxyz``'s (w ≥ 0), bit for bit,
    for rotations near identity and near a half turn (where the sign flip happens)."""
    states = FastStates(build_sim_world(g1, timestep=0.001)[0].index)
    rng = np.random.default_rng(4)
    for k in range(200):
        quat = rng.standard_normal(4)
        if k % 3 == 0:
            quat[0] = 1e-9 * rng.standard_normal()
        quat /= np.linalg.norm(quat)
        R = states.rotation(quat)
        w, x, y, z = states.quat_wxyz(R)
        assert states.quat_xyzw(R) == (x, y, z, w)
        assert w >= 0
        np.testing.assert_allclose(abs(np.dot([w, x, y, z], quat)), 1.0, atol=1e-12)


@pytest.mark.parametrize("count", [0, 1, 3])
def test_contacts_json_is_json_dumps(count: int) -> None:
    """``contacts_json`` writes exactly ``json.dumps``' string: random magnitudes from 1e-300
    to 1e300, signed zeros, a non-ASCII link; a non-finite value takes the ``json`` path."""
    rng = np.random.default_rng(count)
    links: dict[str, str] = {}
    for trial in range(50):
        contacts = []
        for slot in range(count):
            force = rng.standard_normal(3) * 10.0 ** rng.integers(-300, 300, size=3)
            point = rng.standard_normal(3)
            if trial % 7 == 0:
                point[1] = -0.0
            if trial % 11 == 0 and slot == 0:
                force[2] = [math.nan, math.inf, -math.inf][trial % 3]
            contacts.append(TruthContact(slot, ["torso_link", "hand_ü"][slot % 2], slot,
                                         force, point))
        want = json.dumps({"contacts": [c.as_json_dict() for c in contacts]})
        assert contacts_json(contacts, links) == want
        assert contacts_json(contacts) == want


class _RecordingWriter:
    """The log writer's ``write`` with the real CDR encoder, ``write_raw``, ``topic`` and
    ``write_records``: each message's wire bytes, and the order topics were registered."""

    def __init__(self) -> None:
        self.encoder = Encoder("cdr")
        self.messages: list[tuple[str, str, int, bytes]] = []
        self.topics: list[tuple[str, str]] = []

    def write(self, topic: str, msgtype: str, stamp_ns: int, msg: Any) -> None:
        self.write_raw(topic, msgtype, stamp_ns, self.encoder.encode(msgtype, msg, topic))

    def write_raw(self, topic: str, msgtype: str, stamp_ns: int, data: bytes) -> None:
        self.messages.append((topic, msgtype, stamp_ns, data))
        self.topic(topic, msgtype)

    def topic(self, topic: str, msgtype: str) -> int:
        if (topic, msgtype) not in self.topics:
            self.topics.append((topic, msgtype))
        return self.topics.index((topic, msgtype))

    def write_records(self, stamp_ns: int, records: list[tuple[int, bytes]]) -> None:
        for handle, data in records:
            self.messages.append((*self.topics[handle], stamp_ns, data))


def test_fast_emitter_writes_the_reference_bytes(g1: RobotModel) -> None:
    """Over samples with zero, one and two true contacts (the first with the payload and
    joints JSON), ``FastEmitter``, ``CdrEmitter`` and ``ReferenceEmitter`` write the same
    messages byte for byte from sensor models of the same seed, their topics registered in
    the same order; the truth-only path likewise."""
    world, _ = build_sim_world(g1, timestep=0.001)
    n_joints, n_ft = len(g1.joint_names), len(g1.config.ft_sensors)
    states = FastStates(world.index)
    rng = np.random.default_rng(5)
    emitters: dict[str, Emitter] = {"fast": FastEmitter(), "cdr": CdrEmitter(),
                                    "reference": ReferenceEmitter()}
    writers = {name: _RecordingWriter() for name in emitters}
    models = {name: SensorModel(REALISTIC, n_joints, n_ft, 1000.0, 11) for name in writers}
    slots = TruthSlots()
    for sample in range(6):
        qpos, qvel, _ = _random_state(rng, world.model.nq, world.model.nv)
        q, v, R_world_base = states.step_state(qpos, qvel)
        tau = rng.standard_normal(n_joints)
        ft = rng.standard_normal((n_ft, 6))
        accel, gyro = rng.standard_normal(3), rng.standard_normal(3)
        quat = rng.standard_normal(4)
        R_imu = states.rotation(quat / np.linalg.norm(quat))
        active = {link: (k, rng.standard_normal(3) * 30, rng.standard_normal(3))
                  for k, link in enumerate(["torso_link", "left_elbow_link"][:sample % 3])}
        contacts = slots.contacts(active)
        stamp_ns = 10**18 + sample * 1_000_000
        first = sample == 0
        for name, emitter in emitters.items():
            emitter.sample(writers[name], stamp_ns, models[name], list(g1.joint_names), q, v,
                           tau, ft, accel, gyro, R_imu, contacts, g1.config.ft_sensors,
                           g1.config.topics, g1.config.base_link, g1.config.imu_frame,
                           '{"mass": 3.0}' if first else None, states,
                           '{"joints": {}}' if first else None, R_world_base)
            emitter.truth(writers[name], stamp_ns + 1, q, v, contacts, g1.config.base_link,
                          None, None)
    fast, ref = writers["fast"].messages, writers["reference"].messages
    assert len(fast) > 6 * 14
    assert {m[0] for m in fast} >= {"/truth/contacts", "/truth/payload", "/truth/joints"}
    assert fast == ref
    assert writers["cdr"].messages == ref
    assert writers["cdr"].topics == writers["reference"].topics


def test_truth_slots_empty_and_back() -> None:
    """A contact that ends frees its slot; the next one takes slot 0 again."""
    slots = TruthSlots()
    one = {"a": (1, np.ones(3), np.zeros(3))}
    assert [c.slot for c in slots.contacts({**one, "b": (2, np.ones(3), np.zeros(3))})] == [0, 1]
    assert slots.contacts({}) == []
    assert [(c.link, c.slot) for c in slots.contacts({"b": (2, np.ones(3), np.zeros(3))})] == [
        ("b", 0)]
