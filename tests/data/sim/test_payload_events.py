"""Payloads that come and go: MuJoCo's floor force before, while and after carrying, the truth times."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from virtualskin.data.convert import convert_log
from virtualskin.data.dataset import truth_payload_times
from virtualskin.data.sim import SimulationOptions, simulate
from virtualskin.data.sim.controller import stance_configuration
from virtualskin.data.sim.run import payload_truth, plan_run
from virtualskin.data.sim.scenarios import (
    HELD_LINKS,
    Channel,
    Motion,
    Scenario,
    between_links,
    builtin_scenario,
    scenario_from_dict,
    validate,
)
from virtualskin.data.sim.world import BACKPACK_DEFAULT, PayloadPresence, build_sim_world
from virtualskin.errors import DataError, SimulationError
from virtualskin.models.inertia import Payload
from virtualskin.models.robot import RobotModel

ATTACH, DETACH, RAMP, DURATION = 0.75, 2.0, 0.5, 3.0


def floor_and_weld(model, data, body: int, link: int) -> tuple[float, int, float]:
    """World-vertical floor force [N], active weld constraint rows, payload–link distance [m]."""
    import mujoco

    fz = 0.0
    f = np.zeros(6)
    for i in range(data.ncon):
        mujoco.mj_contactForce(model, data, i, f)
        fz += f[0] * data.contact[i].frame[2]  # normal force along the (flat) floor's normal
    rows = int(np.sum(data.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY))
    return fz, rows, float(np.linalg.norm(data.xpos[body] - data.xpos[link]))


@pytest.fixture(scope="module")
def carried(g1: RobotModel, tmp_path_factory: pytest.TempPathFactory):
    """3 s (ideal sensors, 500 Hz log) of standing while the backpack is put on at 0.75 s
    and taken off at 2.0 s; MuJoCo's floor force and weld rows at every sample."""
    import mujoco

    folder = tmp_path_factory.mktemp("carried")
    scenario = Scenario("carried", payload=BACKPACK_DEFAULT,
                        presence=PayloadPresence(ATTACH, DETACH, RAMP), duration=DURATION)
    rows: list[tuple[float, int, float]] = []

    def probe(sample, model, data, qpos, qvel) -> None:
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "payload")
        link = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "torso_link")
        rows.append(floor_and_weld(model, data, body, link))

    result = simulate(g1, scenario, folder / "carried.mcap",
                      SimulationOptions(noise="ideal", rate=500.0), probe=probe)
    meta = convert_log(folder / "carried.mcap", g1, folder / "dataset").meta
    world, _ = build_sim_world(g1, timestep=0.001)  # the robot alone
    weight = float(world.model.body_mass.sum() * -world.model.opt.gravity[2])
    t = np.arange(len(rows)) / 500.0
    return result, np.array(rows), t, weight, meta


def test_robot_feels_no_payload_before_the_attach_and_after_the_detach(carried) -> None:
    _, rows, t, weight, _ = carried
    for lo, hi in ((0.0, ATTACH - RAMP / 2), (DETACH + RAMP / 2 + 0.2, DURATION)):
        span = (t >= lo) & (t < hi)
        assert np.all(rows[span, 1] == 0)  # no weld constraint row: the welds are off
        assert abs(rows[span, 0].mean() - weight) < 1.0, (lo, rows[span, 0].mean() - weight)


def test_robot_carries_the_payload_weight_after_the_attach_ramp(carried) -> None:
    _, rows, t, weight, _ = carried
    m_g = BACKPACK_DEFAULT.mass * 9.81
    span = (t >= ATTACH + RAMP / 2 + 0.1) & (t < DETACH - RAMP / 2)
    assert np.all(rows[span, 1] == 6)  # one weld: 6 constraint rows
    assert abs(rows[span, 0].mean() - weight - m_g) < 2.0
    # halfway through the ramp the robot carries half the weight (quasi-static stand)
    mid = np.abs(t - ATTACH) < 0.02
    assert abs(rows[mid, 0].mean() - weight - 0.5 * m_g) < 4.0
    # a stiff weld: the payload's frame stays on the link's
    assert rows[span, 2].max() < 1e-4


def test_truth_times_are_the_ramp_midpoints_in_dataset_time(carried) -> None:
    result, _, _, _, meta = carried
    assert not result.fell
    truth = meta["truth"]["payload"]
    assert truth_payload_times(meta) == (pytest.approx(ATTACH, abs=1e-9),
                                         pytest.approx(DETACH, abs=1e-9))
    assert "links" not in truth
    assert Payload.from_dict(truth) == BACKPACK_DEFAULT


def test_support_ramps_have_their_midpoints_at_attach_and_detach() -> None:
    p = PayloadPresence(2.0, 5.0, 0.5)
    assert p.support(1.0) == 1.0 and p.support(3.5) == 0.0 and p.support(6.0) == 1.0
    assert p.support(2.0) == pytest.approx(0.5) and p.support(5.0) == pytest.approx(0.5)
    assert p.support(1.8) == pytest.approx(0.5 + 0.5 * math.cos(0.1 * math.pi))
    assert p.support(4.8) == pytest.approx(0.5 - 0.5 * math.cos(0.1 * math.pi))
    assert not p.welded(1.74) and p.welded(1.75) and p.welded(5.24) and not p.welded(5.25)
    always = PayloadPresence()
    assert always.welded(-1.0) and always.support(0.0) == 0.0
    assert p.as_json_dict() == {"attach": 2.0, "detach": 5.0}


def test_truth_times_absent_for_the_old_backpack_and_no_payload() -> None:
    assert truth_payload_times({}) == (None, None)
    assert truth_payload_times({"truth": {"payload": BACKPACK_DEFAULT.as_json_dict()}}) == (
        None, None)
    assert truth_payload_times({"truth": {"payload": {"attach": None, "detach": 3.0}}}) == (
        None, 3.0)
    with pytest.raises(DataError, match=re.escape("truth.payload.attach")):
        truth_payload_times({"truth": {"payload": {"attach": "soon"}}})
    # Payload.from_dict ignores the extra keys
    extra = {**BACKPACK_DEFAULT.as_json_dict(), "attach": 1.0, "detach": None,
             "links": ["torso_link", "pelvis"]}
    assert Payload.from_dict(extra) == BACKPACK_DEFAULT


def test_truth_json_keys_and_their_move_to_dataset_time() -> None:
    from virtualskin.data.convert import _payload_in_dataset_time

    assert payload_truth(BACKPACK_DEFAULT, None) == BACKPACK_DEFAULT.as_json_dict()
    held = payload_truth(BACKPACK_DEFAULT, PayloadPresence(1.0, None, links=HELD_LINKS))
    assert held["attach"] == 1.0 and held["detach"] is None
    assert held["links"] == list(HELD_LINKS)
    moved = _payload_in_dataset_time(held, 0.25)
    assert moved["attach"] == 1.25 and moved["detach"] is None and moved["mass"] == 3.0
    assert _payload_in_dataset_time(BACKPACK_DEFAULT.as_json_dict(), 0.25) == (
        BACKPACK_DEFAULT.as_json_dict())
    with pytest.raises(DataError, match="'detach' must be a number of seconds or null"):
        _payload_in_dataset_time({"detach": "later"}, 0.0)


def test_motion_windows_replay_the_same_excitation_and_rest_between() -> None:
    joints = {"j": 0}
    motion = Motion(channels=(Channel("torso_yaw", 0.3, 2.3, phase=0.4),
                              Channel("j", 0.2, 1.7)), ramp=1.0,
                    windows=((1.0, 6.0), (9.0, 14.0)))
    assert motion.targets(0.5, joints) is None and motion.targets(7.5, joints) is None
    assert motion.targets(14.5, joints) is None
    for t in (1.3, 2.0, 4.4, 5.7):
        a, b = motion.targets(t, joints), motion.targets(t + 8.0, joints)
        assert a is not None and b is not None
        assert np.allclose(a.torso_rpy, b.torso_rpy) and np.allclose(a.posture, b.posture)
    # values, first and second derivatives agree with finite differences, fade-out included
    h = 1e-5
    for t in (1.5, 3.0, 5.2, 5.9):
        f = [motion.targets(t + k * h, joints).torso_rpy[2] for k in (-1, 0, 1)]
        g = motion.targets(t, joints)
        assert g.d_torso_rpy[2] == pytest.approx((f[2] - f[0]) / (2 * h), abs=1e-6)
        assert g.dd_torso_rpy[2] == pytest.approx((f[2] - 2 * f[1] + f[0]) / h ** 2, abs=1e-3)
    # the fade-out ends at rest
    end = motion.targets(6.0 - 1e-6, joints)
    assert abs(end.torso_rpy[2]) < 1e-9 and abs(end.d_torso_rpy[2]) < 1e-5


def test_toml_payload_attach_detach_links_and_windows() -> None:
    data = {"motion": {"windows": [[1.0, 4.0], [6.0, 9.0]],
                       "channels": [{"target": "torso_yaw", "amplitude": 0.2, "period": 3.0}]},
            "payload": {"mass": 2.0, "size": [0.2, 0.4, 0.2], "attach": 5.0, "detach": 10.0,
                        "links": list(HELD_LINKS)}}
    sc = scenario_from_dict(data, "held")
    assert sc.presence == PayloadPresence(5.0, 10.0, 0.5, HELD_LINKS)
    assert sc.payload is not None and sc.payload.link == HELD_LINKS[0]
    assert sc.payload_frame == "between" and sc.payload.com == (0.0, 0.0, 0.0)
    assert sc.motion.windows == ((1.0, 4.0), (6.0, 9.0))
    assert sc.end_time() == pytest.approx(10.25 + 1.5)
    single = scenario_from_dict({"payload": {"attach": 2.0}}, "one")
    assert single.presence == PayloadPresence(2.0, None) and single.payload_frame == "link"
    assert scenario_from_dict({"payload": {"mass": 1.0}}, "old").presence is None


@pytest.mark.parametrize(("data", "match"), [
    ({"payload": {"links": ["torso_link"]}}, "payload.links must be a list of two"),
    ({"payload": {"links": ["a", "a"]}}, "payload.links must be a list of two"),
    ({"payload": {"link": "pelvis", "links": ["a", "b"]}}, "must be the first of"),
    ({"payload": {"attach": -1.0}}, "payload.attach must be ≥ 0"),
    ({"payload": {"ramp": 0.0}}, "payload.ramp must be > 0"),
    ({"motion": {"windows": [[3.0, 5.0], [4.0, 6.0]]}}, r"motion.windows\[1\]"),
    ({"motion": {"windows": [[3.0, 2.0]]}}, r"motion.windows\[0\]"),
    ({"motion": {"windows": "all"}}, "motion.windows must be"),
])
def test_bad_toml_payload_presence_names_the_field(data: dict, match: str) -> None:
    with pytest.raises(SimulationError, match=match):
        scenario_from_dict(data, "bad")


def test_validate_refuses_ramps_outside_the_log_and_unknown_links(g1: RobotModel) -> None:
    early = Scenario("early", payload=BACKPACK_DEFAULT, presence=PayloadPresence(0.1, 5.0))
    with pytest.raises(SimulationError, match=re.escape("payload.attach must be ≥ half the ramp")):
        validate(early, g1)
    close = Scenario("close", payload=BACKPACK_DEFAULT, presence=PayloadPresence(2.0, 2.2))
    with pytest.raises(SimulationError, match=re.escape("payload.detach must be at least one ramp")):
        validate(close, g1)
    unknown = Scenario("unknown", payload=BACKPACK_DEFAULT,
                       presence=PayloadPresence(2.0, 5.0, links=("torso_link", "hand")))
    with pytest.raises(SimulationError, match=re.escape("payload.links: link 'hand' does not exist")):
        validate(unknown, g1)
    with pytest.raises(SimulationError, match=re.escape("detach ramp ends at 5.25 s, after the run's 4 s")):
        plan_run(g1, Scenario("late", payload=BACKPACK_DEFAULT,
                                              presence=PayloadPresence(2.0, 5.0),
                                              duration=4.0))


def test_box_between_the_hands_is_placed_at_their_midpoint(g1: RobotModel) -> None:
    import pinocchio as pin

    sc = builtin_scenario("box-in-hands").expand(g1)
    assert sc.payload_frame == "link" and sc.presence is not None
    assert sc.presence.links == HELD_LINKS and sc.payload.link == HELD_LINKS[0]
    data = g1.model.createData()
    pin.framesForwardKinematics(g1.model, data, stance_configuration(g1))
    left, right = (data.oMf[g1.link(n).frame_id] for n in HELD_LINKS)
    com_world = left.rotation @ np.asarray(sc.payload.com) + left.translation
    assert np.allclose(com_world, 0.5 * (left.translation + right.translation), atol=1e-9)
    # the inertia rotates into the link frame: same principal moments, same trace
    box = builtin_scenario("box-in-hands").payload
    assert sum(sc.payload.inertia[:3]) == pytest.approx(sum(box.inertia[:3]))
    assert between_links(g1, box, sc.presence).mass == box.mass


def test_builtin_timelines_fit_their_durations(g1: RobotModel) -> None:
    for name in ("pickup", "tool", "box-in-hands"):
        sc = builtin_scenario(name)
        assert sc.presence is not None and sc.duration is not None and sc.duration <= 90.0
        windows = sc.motion.windows
        assert len(windows) == 3
        # attach and detach (with their ramps) in the stands between the excitations
        for x, (_, stop), (start, _) in zip((sc.presence.attach, sc.presence.detach),
                                            windows[:-1], windows[1:], strict=True):
            assert stop + 0.5 < x - sc.presence.ramp / 2 and x + sc.presence.ramp / 2 < start
        validate(sc.expand(g1), g1)
        assert math.isclose(sc.presence.support(sc.presence.attach), 0.5)


@pytest.mark.slow
def test_pickup_simulates_and_converts_with_truth_times(g1: RobotModel, tmp_path: Path) -> None:
    """The full pickup (84 s) with realistic sensors and 5 % mismatch: the robot stands, and
    meta.json holds the ramp midpoints in dataset time."""
    sc = builtin_scenario("pickup")
    result = simulate(g1, sc, tmp_path / "pickup.mcap",
                      SimulationOptions(noise="realistic", mismatch=0.05, seed=3,
                                        mismatch_seed=2))
    assert not result.fell and result.max_height_deviation < 0.05
    meta = convert_log(tmp_path / "pickup.mcap", g1, tmp_path / "dataset").meta
    attach, detach = truth_payload_times(meta)
    assert attach == pytest.approx(28.5, abs=1e-6) and detach == pytest.approx(56.5, abs=1e-6)
    assert Payload.from_dict(meta["truth"]["payload"]) == BACKPACK_DEFAULT


@pytest.mark.slow
@pytest.mark.parametrize("name", ["tool", "box-in-hands"])
def test_tool_and_box_simulate_with_their_truth(g1: RobotModel, tmp_path: Path,
                                                name: str) -> None:
    """tool and box-in-hands (45 s each, realistic sensors, 5 % mismatch, 200 Hz): the robot
    stands, and the truth names the attach, the detach and (box) both hands."""
    result = simulate(g1, builtin_scenario(name), tmp_path / "log.mcap",
                      SimulationOptions(noise="realistic", mismatch=0.05, rate=200.0))
    assert not result.fell and result.min_limit_margin > 0.01
    meta = convert_log(tmp_path / "log.mcap", g1, tmp_path / "dataset").meta
    truth = meta["truth"]["payload"]
    assert truth_payload_times(meta) == (pytest.approx(15.5), pytest.approx(30.5))
    if name == "box-in-hands":
        assert truth["links"] == list(HELD_LINKS) and truth["link"] == HELD_LINKS[0]
    else:
        assert "links" not in truth and truth["link"] == "left_wrist_yaw_link"
    assert Payload.from_dict(truth) == result.payload
