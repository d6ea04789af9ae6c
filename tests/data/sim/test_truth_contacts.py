"""The simulator's truth of several contacts against what MuJoCo applied, and its dataset columns."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from virtualskin.data import schema
from virtualskin.data.convert import convert_log
from virtualskin.data.dataset import load_dataset
from virtualskin.data.logs import open_log
from virtualskin.data.sim import SimulationOptions, simulate
from virtualskin.data.sim.run import TRUTH_TOPICS
from virtualskin.data.sim.scenarios import Episode, Scenario
from virtualskin.models.robot import RobotModel

RATE = 250.0
"""[Hz] Log rate of the test run (the physics runs at 1 kHz)."""
EPISODES = (
    Episode("left_elbow_link", magnitude=15.0, direction="push", start=0.2, ramp=0.3, hold=0.6),
    Episode("right_elbow_link", magnitude=15.0, direction="push", start=0.5, ramp=0.3, hold=0.6),
    Episode("left_elbow_link", magnitude=10.0, direction="pull", start=0.9, ramp=0.2, hold=0.3),
    Episode("torso_link", magnitude=20.0, direction="push", start=1.65, ramp=0.2, hold=0.2),
)
"""Two forearms at once (0.5-1.6 s), a second episode on the left one (0.9-1.4 s: merged),
then the torso (from 1.65 s) while the right forearm is still pushed: the torso takes the
slot the left forearm freed at 1.6 s."""
LINKS = ("left_elbow_link", "right_elbow_link", "torso_link")


class Recorder:
    """Per logged sample, what MuJoCo applied: ``xfrc_applied`` ``(nbody, 6)`` (force,
    torque about the body's centre of mass, world frame) and each body's centre of mass
    ``xipos``, origin ``xpos`` and rotation ``xmat``; and the body id of each of ``LINKS``."""

    def __init__(self) -> None:
        self.rows: dict[str, list[np.ndarray]] = {k: [] for k in ("xfrc", "xipos", "xpos",
                                                                  "xmat")}
        self.body: dict[str, int] = {}

    def __call__(self, sample: int, model: Any, data: Any, qpos: np.ndarray,
                 qvel: np.ndarray) -> None:
        import mujoco

        assert sample == len(self.rows["xfrc"])
        if not self.body:
            self.body = {link: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, link)
                         for link in LINKS}
        self.rows["xfrc"].append(np.array(data.xfrc_applied))
        self.rows["xipos"].append(np.array(data.xipos))
        self.rows["xpos"].append(np.array(data.xpos))
        self.rows["xmat"].append(np.array(data.xmat).reshape(-1, 3, 3))


def _truth(path: Path) -> dict[str, list[Any]]:
    """The truth topics of a log, per sample: contacts (parsed JSON), force, torque, point,
    link."""
    out: dict[str, list[Any]] = {k: [] for k in ("contacts", "force", "torque", "point",
                                                 "link")}
    topics = [TRUTH_TOPICS[k] for k in ("contacts", "wrench", "point", "link")]
    with open_log(path) as reader:
        for m in reader.decoded(topics):
            msg = m.message
            if m.topic == TRUTH_TOPICS["contacts"]:
                out["contacts"].append(json.loads(msg.data)["contacts"])
            elif m.topic == TRUTH_TOPICS["wrench"]:
                w = msg.wrench
                out["force"].append(np.array([w.force.x, w.force.y, w.force.z]))
                out["torque"].append(np.array([w.torque.x, w.torque.y, w.torque.z]))
            elif m.topic == TRUTH_TOPICS["point"]:
                out["point"].append(np.array([msg.point.x, msg.point.y, msg.point.z]))
            else:
                out["link"].append(msg.data)
    return out


@pytest.fixture(scope="module")
def run(g1: RobotModel, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """2.4 s simulated (ideal sensors): the log, its truth, the run, what MuJoCo applied."""
    path = tmp_path_factory.mktemp("contacts") / "contacts.mcap"
    recorder = Recorder()
    result = simulate(g1, Scenario("contacts", episodes=EPISODES, duration=2.4), path,
                      SimulationOptions(noise="ideal", rate=RATE, seed=5), probe=recorder)
    assert not result.fell
    mj = {k: np.stack(v) for k, v in recorder.rows.items()}
    return {"path": path, "truth": _truth(path), "result": result, "mj": mj,
            "body": recorder.body}


def test_truth_contacts_are_the_forces_mujoco_applied(run: dict[str, Any]) -> None:
    """At every logged sample the bodies MuJoCo pushes are the truth's links, each with the
    truth's force and moment p × F about the world origin; the single-contact topics hold
    the total force, Σ p_k × F_k and the strongest contact's point and link."""
    truth, mj, body = run["truth"], run["mj"], run["body"]
    n = len(truth["contacts"])
    assert n == run["result"].samples == len(truth["force"]) == len(mj["xfrc"])
    counts = np.array([len(c) for c in truth["contacts"]])
    assert counts.max() == 2 and (counts == 2).sum() > 50 and (counts == 0).sum() > 20
    for i, contacts in enumerate(truth["contacts"]):
        xfrc, xipos = mj["xfrc"][i], mj["xipos"][i]
        pushed = set(np.flatnonzero(np.any(xfrc != 0.0, axis=1)))
        assert pushed == {body[c["link"]] for c in contacts}, i
        total_force, total_torque = np.zeros(3), np.zeros(3)
        for c in contacts:
            b = body[c["link"]]
            force, point = np.array(c["force"]), np.array(c["point"])
            np.testing.assert_allclose(force, xfrc[b, 0:3], rtol=0, atol=1e-9)
            moment = xfrc[b, 3:6] + np.cross(xipos[b], xfrc[b, 0:3])  # MuJoCo's, about 0
            np.testing.assert_allclose(np.cross(point, force), moment, rtol=0, atol=1e-9)
            total_force += xfrc[b, 0:3]
            total_torque += moment
        np.testing.assert_allclose(truth["force"][i], total_force, rtol=0, atol=1e-9)
        np.testing.assert_allclose(truth["torque"][i], total_torque, rtol=0, atol=1e-9)
        if contacts:
            norms = [np.linalg.norm(c["force"]) for c in contacts]  # by slot
            strongest = contacts[int(np.argmax(np.array(norms) >= (1 - 1e-9) * max(norms)))]
            assert truth["link"][i] == strongest["link"]
            np.testing.assert_allclose(truth["point"][i], strongest["point"], atol=1e-12)
        else:
            assert truth["link"][i] == "" and not np.any(truth["force"][i])


def test_two_episodes_on_one_link_are_one_contact_at_their_weighted_point(
        run: dict[str, Any]) -> None:
    """Where both left-forearm episodes act, the truth has one left-forearm contact: the
    sum of the episodes' forces at the mean of their surface points weighted by |F|
    (each point placed by MuJoCo's pose of the body)."""
    truth, mj, body = run["truth"], run["mj"], run["body"]
    episodes = [e for e in run["result"].episodes if e.link == "left_elbow_link"]
    b = body["left_elbow_link"]
    merged = 0
    for i, contacts in enumerate(truth["contacts"]):
        t = i / RATE
        scales = [e.scale(t) for e in episodes]
        if min(scales) < 1e-3:
            continue
        (left,) = [c for c in contacts if c["link"] == "left_elbow_link"]
        forces = [s * e.force_world for s, e in zip(scales, episodes, strict=True)]
        points = [mj["xpos"][i, b] + mj["xmat"][i, b] @ e.point_link for e in episodes]
        weights = [np.linalg.norm(f) for f in forces]
        np.testing.assert_allclose(left["force"], np.sum(forces, axis=0), atol=1e-6)
        np.testing.assert_allclose(left["point"], np.average(points, axis=0, weights=weights),
                                   atol=1e-6)
        assert np.linalg.norm(points[0] - points[1]) > 1e-3  # a merge, not one point twice
        merged += 1
    assert merged > 80  # 0.9-1.4 s at 250 Hz, the ramp ends excluded


def test_slots_are_the_lowest_free_at_start_and_kept(run: dict[str, Any]) -> None:
    """Left forearm slot 0, right forearm (starting while the left lasts) slot 1 for its
    whole life, the torso slot 0 again once the left forearm has ended."""
    slots: dict[str, set[int]] = {}
    for contacts in run["truth"]["contacts"]:
        for c in contacts:
            slots.setdefault(c["link"], set()).add(c["slot"])
    assert slots == {"left_elbow_link": {0}, "right_elbow_link": {1}, "torso_link": {0}}


def test_converted_truth_contact_columns_round_trip(run: dict[str, Any],
                                                    tmp_path: Path) -> None:
    """``truth.<k>.*`` hold the messages' contacts by slot (K = 2, the most slots used); an
    empty slot has force 0, point NaN, link ""; ``truth.fx fy fz`` is their sum."""
    ds = load_dataset(convert_log(run["path"], "g1", tmp_path / "ds").path, log=None)
    s = ds.signals
    assert schema.truth_contact_slots(s.columns) == 2
    assert len(s) == len(run["truth"]["contacts"])
    total = np.zeros((len(s), 3))
    for k in range(2):
        fx, fy, fz, px, py, pz, link = schema.truth_contact_columns(k)
        assert s[link].map(type).eq(str).all()
        force = s[[fx, fy, fz]].to_numpy(float)
        point = s[[px, py, pz]].to_numpy(float)
        for i, contacts in enumerate(run["truth"]["contacts"]):
            mine = [c for c in contacts if c["slot"] == k]
            if mine:
                assert s[link].iloc[i] == mine[0]["link"]
                np.testing.assert_array_equal(force[i], mine[0]["force"])
                np.testing.assert_array_equal(point[i], mine[0]["point"])
            else:
                assert s[link].iloc[i] == "" and not np.any(force[i])
                assert np.isnan(point[i]).all()
        total += force
    np.testing.assert_allclose(s[list(schema.TRUTH_FORCE_COLUMNS)].to_numpy(float), total,
                               atol=1e-9)


def test_two_hands_scripts_overlapping_pairs(g1: RobotModel) -> None:
    """``two-hands``: both forearms, then the torso and a forearm pulled, overlapping but not
    at the same times (docs/simulate.md)."""
    from virtualskin.data.sim.scenarios import RAMP, load_scenario, validate

    scenario = load_scenario("two-hands")
    validate(scenario, g1)
    got = [(e.link, e.direction, e.magnitude, e.start, e.hold, e.ramp)
           for e in scenario.episodes]
    assert got == [("left_elbow_link", "push", 20.0, 1.0, 3.0, RAMP),
                   ("right_elbow_link", "push", 20.0, 1.8, 3.0, RAMP),
                   ("torso_link", "push", 25.0, 7.5, 3.0, RAMP),
                   ("right_elbow_link", "pull", 15.0, 8.3, 2.0, RAMP)]
    assert scenario.end_time() == 14.0
    a, b, c, d = scenario.episodes
    for first, second in ((a, b), (c, d)):
        assert first.start < second.start < first.end != second.end  # overlapping, shifted
    assert b.end < c.start  # the two pairs apart
