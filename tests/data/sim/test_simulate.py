"""vskin simulate: logs, physics consistency, balance, sensor noise, bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from virtualskin.cli import main
from virtualskin.data.sim import SimulationOptions, simulate
from virtualskin.data.sim.scenarios import (
    CONE_HALF_ANGLE,
    Episode,
    Scenario,
    load_scenario,
    resolve_episode,
    scenario_from_dict,
)
from virtualskin.data.sim.sensors import REALISTIC, SensorModel
from virtualskin.errors import SimulationError
from virtualskin.models.robot import RobotModel

TOPICS = {"/joint_states", "/ft/left_foot", "/ft/right_foot", "/imu", "/odom", "/truth/odom",
          "/truth/external_wrench", "/truth/contact_point", "/truth/contact_link",
          "/truth/contacts"}


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.load("g1")


def read_log(path: Path) -> dict[str, list[tuple[int, object]]]:
    """topic → [(log time ns, decoded message)], reading with CRC validation."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: dict[str, list[tuple[int, object]]] = {}
    with path.open("rb") as stream:
        reader = make_reader(stream, validate_crcs=True, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append((message.log_time, decoded))
    return out


def stamp_ns(msg: object) -> int:
    header = msg.header  # type: ignore[attr-defined]
    return int(header.stamp.sec) * 10**9 + int(header.stamp.nanosec)


def rotation_from_xyzw(x: float, y: float, z: float, w: float) -> np.ndarray:
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


# --------------------------------------------------------------------------- logs
@pytest.fixture(scope="module")
def push_log(robot: RobotModel, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    """An ideal-noise push on the torso with a quasi-static hold, logged at 500 Hz."""
    path = tmp_path_factory.mktemp("sim") / "push.mcap"
    scenario = Scenario("push", episodes=(Episode("torso_link", magnitude=25.0, start=0.5,
                                                  ramp=0.8, hold=2.0),), duration=7.0)
    result = simulate(robot, scenario, path, SimulationOptions(noise="ideal", rate=500.0))
    return path, result


def test_log_opens_with_crc_validation_and_has_topics_at_rate(push_log: tuple) -> None:
    path, result = push_log
    log = read_log(path)
    assert TOPICS <= set(log)
    assert "/truth/payload" not in log
    n = len(log["/joint_states"])
    assert n == result.samples == round(7.0 * 500)
    for topic in TOPICS - {"/truth/contact_link", "/truth/contacts"}:
        stamps = np.array([stamp_ns(m) for _, m in log[topic]])
        assert len(stamps) == n
        assert np.all(np.diff(stamps) == 2_000_000), topic  # 500 Hz exactly
        assert np.array_equal(stamps, [t for t, _ in log[topic]])
    js = log["/joint_states"][0][1]
    assert len(js.name) == len(js.position) == len(js.velocity) == len(js.effort) == 29
    assert log["/ft/left_foot"][0][1].header.frame_id == "left_ankle_roll_link"
    assert log["/imu"][0][1].header.frame_id == "imu_in_pelvis"
    odom = log["/odom"][0][1]
    assert odom.child_frame_id == "pelvis"
    links = [m.data for _, m in log["/truth/contact_link"]]
    assert links[0] == "" and "torso_link" in links and links[-1] == ""


def test_truth_wrench_is_zero_without_force_and_moment_about_origin(push_log: tuple) -> None:
    path, _ = push_log
    log = read_log(path)
    wrenches = log["/truth/external_wrench"]
    points = log["/truth/contact_point"]
    links = log["/truth/contact_link"]
    for (_, w), (_, p), (_, lk) in zip(wrenches, points, links, strict=True):
        f = np.array([w.wrench.force.x, w.wrench.force.y, w.wrench.force.z])
        tq = np.array([w.wrench.torque.x, w.wrench.torque.y, w.wrench.torque.z])
        pt = np.array([p.point.x, p.point.y, p.point.z])
        if lk.data == "":
            assert not np.any(f) and not np.any(tq)
        else:
            np.testing.assert_allclose(tq, np.cross(pt, f), atol=1e-9)
    peak = max(np.linalg.norm([w.wrench.force.x, w.wrench.force.y, w.wrench.force.z])
               for _, w in wrenches)
    assert peak == pytest.approx(25.0, rel=1e-6)


def test_log_starts_with_the_robot_standing_still(push_log: tuple) -> None:
    """The unlogged warm-up settles the feet in MuJoCo's soft contacts before the first sample:
    the base barely moves in the first 0.2 s (without it the pelvis reached 13 mm/s as it
    sank into the contacts, and the estimated force rang for ~90 ms)."""
    path, _ = push_log
    odom = read_log(path)["/truth/odom"]
    first = [m for _, m in odom[:100]]  # 0.2 s at 500 Hz, before the push starts at 0.5 s
    speed = max(np.linalg.norm([m.twist.twist.linear.x, m.twist.twist.linear.y,
                                m.twist.twist.linear.z]) for m in first)
    assert speed < 2e-3


def test_foot_forces_balance_the_external_force_when_quasi_static(
        push_log: tuple, robot: RobotModel) -> None:
    """Σ R_world_foot f_foot + F_ext ≈ 0 horizontally during the hold (1 % of the weight)."""
    import pinocchio as pin

    path, _ = push_log
    log = read_log(path)
    weight = robot.mass * 9.81
    data = robot.model.createData()
    js = log["/joint_states"]
    odom = log["/truth/odom"]
    residuals = []
    # The hold is t in [1.3, 3.3] s; keep its last second (the lean has settled).
    for k in range(int(2.3 * 500), int(3.3 * 500)):
        o = odom[k][1].pose.pose
        q = np.concatenate([[o.position.x, o.position.y, o.position.z],
                            [o.orientation.x, o.orientation.y, o.orientation.z,
                             o.orientation.w], js[k][1].position])
        pin.framesForwardKinematics(robot.model, data, q)
        total = np.zeros(3)
        for topic, fid in zip(("/ft/left_foot", "/ft/right_foot"), robot.ft_frame_ids,
                              strict=True):
            f = log[topic][k][1].wrench.force
            total += data.oMf[fid].rotation @ np.array([f.x, f.y, f.z])
        w = log["/truth/external_wrench"][k][1].wrench.force
        total += np.array([w.x, w.y, w.z])
        residuals.append(total[:2])
    residuals = np.array(residuals)
    print("max horizontal residual [N]", np.abs(residuals).max(), "weight", weight)
    assert np.abs(residuals).max() < 0.01 * weight, np.abs(residuals).max()


def test_robot_leans_against_a_sustained_push_and_recovers(
        push_log: tuple, robot: RobotModel) -> None:
    """CoM (from the true state) moves against the horizontal force while held, then back."""
    import pinocchio as pin

    path, result = push_log
    log = read_log(path)
    data = robot.model.createData()

    def com(k: int) -> np.ndarray:
        o = log["/truth/odom"][k][1].pose.pose
        q = np.concatenate([[o.position.x, o.position.y, o.position.z],
                            [o.orientation.x, o.orientation.y, o.orientation.z,
                             o.orientation.w], log["/joint_states"][k][1].position])
        return np.array(pin.centerOfMass(robot.model, data, q))

    before, held, after = com(200), com(int(3.2 * 500)), com(len(log["/joint_states"]) - 1)
    force = result.episodes[0].force_world
    lean = (held - before)[:2]
    print("lean [m]", lean, "force [N]", force)
    assert lean @ force[:2] < 0  # against the push
    assert np.linalg.norm(lean) > 0.01
    assert np.linalg.norm((after - before)[:2]) < 0.005
    assert result.max_height_deviation < 0.02


def test_ft_sign_convention_standing(robot: RobotModel, tmp_path: Path) -> None:
    """The foot pushes the leg up: fz > 0 in both sensor frames, summing to the weight above."""
    path = tmp_path / "stand.mcap"
    simulate(robot, load_scenario("stand"), path,
             SimulationOptions(noise="ideal", duration=1.0, rate=100.0))
    log = read_log(path)
    feet = sum(robot.model.inertias[robot.model.frames[f].parentJoint].mass
               for f in robot.ft_frame_ids)
    expected = (robot.mass - feet) * 9.81
    for k in (50, 99):
        fz = [log[t][k][1].wrench.force.z for t in ("/ft/left_foot", "/ft/right_foot")]
        assert min(fz) > 0.3 * expected / 2
        assert sum(fz) == pytest.approx(expected, rel=0.01)


def test_imu_reads_proper_acceleration_and_world_to_sensor_orientation(
        robot: RobotModel, tmp_path: Path) -> None:
    path = tmp_path / "stand.mcap"
    simulate(robot, load_scenario("stand"), path,
             SimulationOptions(noise="ideal", duration=0.5, rate=100.0))
    imu = read_log(path)["/imu"][-1][1]
    o = imu.orientation
    R_world_imu = rotation_from_xyzw(o.x, o.y, o.z, o.w)
    acc = np.array([imu.linear_acceleration.x, imu.linear_acceleration.y,
                    imu.linear_acceleration.z])
    np.testing.assert_allclose(R_world_imu @ acc, [0, 0, 9.81], atol=0.05)


# --------------------------------------------------------------------------- balance
@pytest.mark.parametrize("link, magnitude", [("torso_link", 25.0)])
def test_no_fall_short(robot: RobotModel, tmp_path: Path, link: str, magnitude: float) -> None:
    scenario = Scenario("t", episodes=(Episode(link, magnitude=magnitude, start=0.3, ramp=0.8,
                                               hold=1.0),), duration=3.5)
    result = simulate(robot, scenario, tmp_path / "p.mcap",
                      SimulationOptions(noise="realistic", mismatch=0.05, rate=200.0))
    assert not result.fell and result.max_height_deviation < 0.10


@pytest.mark.slow
@pytest.mark.parametrize("link, magnitude", [
    ("torso_link", 25.0), ("left_elbow_link", 15.0), ("right_elbow_link", 15.0),
    ("left_hip_yaw_link", 25.0), ("right_hip_yaw_link", 25.0), ("left_knee_link", 25.0),
    ("right_knee_link", 25.0)])
@pytest.mark.parametrize("direction", ["push", "pull", "random"])
def test_no_fall(robot: RobotModel, tmp_path: Path, link: str, magnitude: float,
                 direction: str) -> None:
    scenario = Scenario("t", episodes=(Episode(link, magnitude=magnitude, direction=direction,
                                               hold=3.0),))
    result = simulate(robot, scenario, tmp_path / "p.mcap",
                      SimulationOptions(noise="realistic", mismatch=0.05, rate=200.0, seed=3))
    assert not result.fell and result.max_height_deviation < 0.10


@pytest.mark.slow
@pytest.mark.parametrize("name", ["stand", "push", "sweep-links", "thigh-directions",
                                  "dynamic", "backpack"])
def test_builtin_scenarios_run(robot: RobotModel, tmp_path: Path, name: str) -> None:
    result = simulate(robot, load_scenario(name), tmp_path / f"{name}.mcap",
                      SimulationOptions(noise="realistic", mismatch=0.05, rate=200.0))
    assert not result.fell
    assert result.min_limit_margin > 0.01  # joints kept off their limits (dynamic: ankle 0.02)
    log = read_log(result.path)
    assert TOPICS <= set(log)
    if name == "backpack":
        payload = json.loads(log["/truth/payload"][0][1].data)
        assert payload["link"] == "torso_link" and payload["mass"] == 3.0
        assert payload["com"] == [-0.1, 0.0, 0.0] and len(payload["inertia"]) == 6


@pytest.mark.slow
def test_ten_seconds_at_1khz_faster_than_real_time(robot: RobotModel, tmp_path: Path) -> None:
    result = simulate(robot, load_scenario("push"), tmp_path / "p.mcap",
                      SimulationOptions(duration=10.0))
    print(f"wall {result.wall_time:.2f} s, CPU {result.cpu_time:.2f} s for 10 s simulated")
    # CPU time: the wall time of a machine shared with other jobs says nothing about the code.
    assert result.cpu_time < 10.0, result.cpu_time


# --------------------------------------------------------------------------- scenarios
def test_push_and_pull_directions_within_45_degrees(robot: RobotModel) -> None:
    q0 = __import__("virtualskin.data.sim.controller", fromlist=["x"]).stance_configuration(robot)
    import pinocchio as pin

    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, q0)
    rng = np.random.default_rng(1)
    for direction, sign in (("push", -1.0), ("pull", 1.0)):
        for link in ("torso_link", "left_hip_yaw_link", "right_elbow_link"):
            ep = resolve_episode(robot, Episode(link, magnitude=10.0, direction=direction), q0,
                                 rng)
            n_world = data.oMf[robot.link(link).frame_id].rotation @ ep.normal_link
            cos = sign * n_world @ ep.force_world / 10.0
            assert cos >= math.cos(CONE_HALF_ANGLE) - 1e-9
            assert np.linalg.norm(ep.force_world) == pytest.approx(10.0)
            vertices = np.asarray(robot.geometry[link].vertices)
            assert np.min(np.linalg.norm(vertices - ep.point_link, axis=1)) < 1e-12


def _mujoco_ray(robot: RobotModel, link: str) -> object:
    """MuJoCo's own ray caster on the link's union mesh alone (an independent caster)."""
    mujoco = pytest.importorskip("mujoco")
    geometry = robot.geometry[link]
    spec = mujoco.MjSpec()
    mesh = spec.add_mesh(name="m")
    mesh.uservert = np.asarray(geometry.vertices, dtype=float).ravel().tolist()
    mesh.userface = np.asarray(geometry.faces, dtype=np.int32).ravel().tolist()
    mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
    spec.worldbody.add_body(name="b").add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname="m")
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)

    def first_hit(origin: np.ndarray, direction: np.ndarray) -> float:
        geom = np.zeros(1, dtype=np.int32)
        return float(mujoco.mj_ray(model, data, origin, direction, None, 1, -1, geom))
    return first_hit


@pytest.mark.parametrize(("link", "direction"), [("torso_link", "push"),
                                                 ("left_wrist_yaw_link", "push"),
                                                 ("pelvis", "pull")])
def test_drawn_points_are_reachable_on_the_links_own_surface(robot: RobotModel, link: str,
                                                             direction: str) -> None:
    """The hand's side of the force line never crosses the link's own mesh before the point
    (G1's torso fuses head and logo meshes around inner faces; the hand is concave):
    checked with MuJoCo's ray caster, from 0.3 m away along the line."""
    from virtualskin.data.sim.controller import stance_configuration

    q0 = stance_configuration(robot)
    first_hit = _mujoco_ray(robot, link)
    import pinocchio as pin

    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, q0)
    R = data.oMf[robot.link(link).frame_id].rotation
    rng = np.random.default_rng(3)
    blocked = 0
    for _ in range(25):
        ep = resolve_episode(robot, Episode(link, magnitude=10.0, direction=direction), q0, rng)
        unit = R.T @ ep.force_world / 10.0  # link frame
        hand = -unit if direction == "push" else unit  # where the hand comes from
        distance = first_hit(ep.point_link + 0.3 * hand, -hand)
        blocked += int(0.0 <= distance < 0.3 - 1e-3)
    assert blocked == 0


def test_given_point_is_projected_to_the_surface(robot: RobotModel) -> None:
    ep = resolve_episode(robot, Episode("torso_link", point=(0.5, 0.0, 0.1), force=(-5, 0, 0)),
                         robot.neutral_q(), np.random.default_rng(0))
    np.testing.assert_allclose(ep.force_world, [-5, 0, 0])
    assert ep.point_link[0] > 0.05  # the front of the chest, not its inside


def test_ramps_and_hold() -> None:
    ep = resolve_episode.__globals__["ResolvedEpisode"]("l", np.zeros(3), np.ones(3),
                                                        np.zeros(3), 1.0, 2.0, 0.5)
    assert ep.scale(1.0) == 0.0 and ep.scale(1.25) == pytest.approx(0.5)
    assert ep.scale(2.0) == 1.0 and ep.scale(3.75) == pytest.approx(0.5)
    assert ep.scale(4.0) == 0.0 and ep.end == 4.0


# --------------------------------------------------------------------------- noise
def test_realistic_noise_matches_the_documented_numbers() -> None:
    rate = 1000.0
    model = SensorModel(REALISTIC, 29, 2, rate, seed=0)
    n = 20000
    ft = np.array([model.ft(np.zeros((2, 6))) for _ in range(n)])
    np.testing.assert_allclose(ft.std(axis=0), np.tile(model.ft_sigma, (2, 1)), rtol=0.05)
    assert np.all(np.abs(ft.mean(axis=0)[:, :3]) <= REALISTIC.ft_force_bias + 0.01)
    acc, gyr = [], []
    for _ in range(n):
        a, g, _ = model.imu(np.zeros(3), np.zeros(3), np.eye(3))
        acc.append(a)
        gyr.append(g)
    sigma_acc = 175e-6 * 9.80665 * math.sqrt(rate / 2)  # BMI088 noise density
    sigma_gyr = 0.014 * math.pi / 180 * math.sqrt(rate / 2)
    np.testing.assert_allclose(np.std(acc, axis=0), sigma_acc, rtol=0.05)
    np.testing.assert_allclose(np.std(gyr, axis=0), sigma_gyr, rtol=0.05)
    pos, vel, eff = zip(*(model.joints(np.full(29, 0.3), np.zeros(29), np.zeros(29))
                          for _ in range(2000)), strict=True)
    step = 2 * math.pi / 2**14
    np.testing.assert_allclose(np.round(np.array(pos) / step), np.array(pos) / step, atol=1e-6)
    np.testing.assert_allclose(np.std(vel, axis=0), 0.02, rtol=0.1)
    np.testing.assert_allclose(np.std(eff, axis=0), 0.2, rtol=0.1)
    assert np.all(np.abs(np.mean(eff, axis=0)) < 0.3 + 0.02)


def test_ideal_noise_is_exact() -> None:
    from virtualskin.data.sim.sensors import IDEAL

    model = SensorModel(IDEAL, 3, 2, 1000.0, seed=0)
    w = np.arange(12.0).reshape(2, 6)
    assert model.ft(w) is w
    x = np.array([0.1, 0.2, 0.3])
    assert all(a is b for a, b in zip(model.joints(x, x, x), (x, x, x), strict=True))


def test_odometry_drifts_in_position_and_yaw_only() -> None:
    model = SensorModel(REALISTIC, 1, 1, 1000.0, seed=2)
    tilts = []
    for _ in range(5000):
        _, R, _, _ = model.odometry(np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3))
        tilts.append(math.acos(min(1.0, R[2, 2])))
    assert np.max(tilts) < 10 * REALISTIC.odom_tilt
    assert model.odom_yaw_drift != 0.0 and np.any(model.odom_position_drift)


# --------------------------------------------------------------------------- conversions
def test_fast_states_match_conventions(robot: RobotModel) -> None:
    from virtualskin.data.sim.world import FastStates, build_sim_world, pin_acceleration
    from virtualskin.models.conventions import mujoco_to_pin_q, mujoco_to_pin_v

    world, _ = build_sim_world(robot, timestep=0.001)
    rng = np.random.default_rng(0)
    qpos = rng.standard_normal(world.model.nq)
    qpos[3:7] /= np.linalg.norm(qpos[3:7])
    qvel = rng.standard_normal(world.model.nv)
    q, v = FastStates(world.index).q_v(qpos, qvel)
    np.testing.assert_allclose(q, mujoco_to_pin_q(qpos, world.index), atol=1e-12)
    np.testing.assert_allclose(v, mujoco_to_pin_v(qpos, qvel, world.index), atol=1e-12)
    qacc = rng.standard_normal(world.model.nv)
    np.testing.assert_allclose(FastStates(world.index).vdot(qpos, qvel, qacc),
                               pin_acceleration(qpos, qvel, qacc, world.index), atol=1e-12)


def test_pin_acceleration_is_the_derivative_of_pin_velocity(robot: RobotModel) -> None:
    """v̇ from MuJoCo's qacc equals a finite difference of Pinocchio's v along MuJoCo's motion."""
    import mujoco

    from virtualskin.data.sim.world import build_sim_world, pin_acceleration
    from virtualskin.models.conventions import mujoco_to_pin_v

    world, _ = build_sim_world(robot, timestep=1e-6)
    model = world.model
    data = mujoco.MjData(model)
    rng = np.random.default_rng(1)
    data.qpos[2] = 2.0
    data.qvel[:] = rng.standard_normal(model.nv)
    mujoco.mj_forward(model, data)
    v0 = mujoco_to_pin_v(data.qpos, data.qvel, world.index)
    vdot = pin_acceleration(data.qpos.copy(), data.qvel.copy(), data.qacc.copy(), world.index)
    mujoco.mj_step(model, data)
    v1 = mujoco_to_pin_v(data.qpos, data.qvel, world.index)
    np.testing.assert_allclose((v1 - v0) / 1e-6, vdot, rtol=1e-3, atol=1e-3)


def test_mismatch_is_reproducible_and_payload_is_added(robot: RobotModel) -> None:
    from virtualskin.data.sim.world import BACKPACK_DEFAULT, build_sim_world

    a, ma = build_sim_world(robot, timestep=0.001, mismatch=0.05, mismatch_seed=7)
    b, mb = build_sim_world(robot, timestep=0.001, mismatch=0.05, mismatch_seed=7)
    c, _ = build_sim_world(robot, timestep=0.001, mismatch=0.05, mismatch_seed=8)
    assert ma is not None and mb is not None
    np.testing.assert_array_equal(a.model.body_mass, b.model.body_mass)
    assert not np.array_equal(a.model.body_mass, c.model.body_mass)
    assert 0.02 < np.std(ma.mass_scale) < 0.08
    p, _ = build_sim_world(robot, timestep=0.001, payload=BACKPACK_DEFAULT)
    assert p.model.body_mass.sum() == pytest.approx(robot.mass + 3.0, rel=1e-6)


# --------------------------------------------------------------------------- bad input
def _run(args: list[str]) -> tuple[int, str]:
    result = CliRunner().invoke(main, ["simulate", *args])
    return result.exit_code, result.output


def test_cli_push_writes_a_log(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    code, text = _run(["push", "--link", "torso_link", "--magnitude", "25", "--duration",
                       "0.5", "--rate", "100", "-o", str(out)])
    assert code == 0, text
    assert out.exists()


@pytest.mark.parametrize("args, needle", [
    (["nope"], "unknown scenario 'nope'"),
    (["push", "--link", "torso"], "link 'torso' does not exist"),
    (["stand", "--link", "torso_link"], "only apply to the push"),
])
def test_cli_bad_input(tmp_path: Path, args: list[str], needle: str) -> None:
    out = tmp_path / "x.mcap"
    code, text = _run([*args, "-o", str(out)])
    assert code == 1 and "error:" in text and needle in text and "Traceback" not in text
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("toml, needle", [
    ('[[episodes]]\nmagnitude = 10\n', "missing field 'link'"),
    ('[[episodes]]\nlink = "torso_link"\nmagnitude = "ten"\n', "episodes[0].magnitude"),
    ('[[episodes]]\nlink = "torso_link"\nforce = [1, 2]\n', "episodes[0].force"),
    ('[[episodes]]\nlink = "torso_link"\nstrength = 3\n', "unknown field 'strength'"),
    ('[[episodes]]\nlink = "nolink"\n', "episodes[0].link"),
    ('[[motion.channels]]\ntarget = "pelvis_z"\namplitude = 0.1\n', "missing field 'period'"),
    ('duration = "long"\n', "duration"),
    ('[[episodes]\n', "not valid TOML"),
])
def test_cli_bad_toml(tmp_path: Path, toml: str, needle: str) -> None:
    scenario = tmp_path / "bad.toml"
    scenario.write_text(toml)
    out = tmp_path / "x.mcap"
    code, text = _run([str(scenario), "-o", str(out)])
    assert code == 1 and needle in text, text
    assert not out.exists()


def test_user_toml_scenario() -> None:
    sc = scenario_from_dict({
        "duration": 3.0,
        "episodes": [{"link": "torso_link", "point": "random", "force": [0, 0, -10],
                      "start": 0.5, "hold": 1.0}],
        "motion": {"channels": [{"target": "pelvis_z", "amplitude": 0.02, "period": 2.0}]},
        "payload": {"mass": 1.0, "size": [0.1, 0.1, 0.1]},
    }, "mine")
    assert sc.duration == 3.0 and sc.episodes[0].point is None
    assert sc.payload is not None and sc.payload.mass == 1.0
    assert sc.payload.inertia[0] == pytest.approx(1.0 * 0.02 / 12)


def test_interrupt_leaves_no_file(robot: RobotModel, tmp_path: Path) -> None:
    out = tmp_path / "x.mcap"

    def interrupt(_: int) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        simulate(robot, load_scenario("stand"), out,
                 SimulationOptions(duration=1.0, rate=100.0), progress=interrupt)
    assert list(tmp_path.iterdir()) == []


def test_options_validated_before_writing(robot: RobotModel, tmp_path: Path) -> None:
    with pytest.raises(SimulationError, match="--rate"):
        simulate(robot, load_scenario("stand"), tmp_path / "x.mcap",
                 SimulationOptions(rate=-1.0))
    with pytest.raises(SimulationError, match="noise"):
        simulate(robot, load_scenario("stand"), tmp_path / "x.mcap",
                 SimulationOptions(noise="loud"))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("fmt, name", [("bag", "run.bag"), ("rosbag2", "run_bag")])
def test_bag_formats_are_readable(robot: RobotModel, tmp_path: Path, fmt: str,
                                  name: str) -> None:
    """ROS 1 and ROS 2 bags open with rosbags (the official ROS 1 ``rosbag`` is not installed)."""
    path = tmp_path / name
    simulate(robot, load_scenario("stand"), path,
             SimulationOptions(duration=0.2, rate=100.0, format=fmt))
    if fmt == "bag":
        from rosbags.rosbag1 import Reader as Reader1

        with Reader1(path) as reader:
            topics = {c.topic for c in reader.connections}
            count = reader.message_count
    else:
        from rosbags.rosbag2 import Reader as Reader2

        with Reader2(path) as reader:
            topics = {c.topic for c in reader.connections}
            count = reader.message_count
    assert TOPICS <= topics
    assert count == 20 * len(TOPICS) + 1  # and /truth/joints, once


@pytest.mark.parametrize("args, needle", [
    (["stand", "--rate", "1e9", "--duration", "0.1"], "at most 10000 Hz"),
    (["stand", "--rate", "10000", "--duration", "1e6"], "at most 10000000 samples"),
    (["stand", "--rate", "1e-3", "--duration", "1"], "no sample"),
    (["push", "--link", "torso"], "link 'torso' does not exist"),
])
def test_cli_rate_and_samples_bounded_fail_fast_with_one_line(tmp_path: Path, args: list[str],
                                                              needle: str) -> None:
    """A log rate above the bound, too many samples or a bad scenario fail before the physics
    and the progress bar start: a real ``vskin`` process, one ``error:`` line, within
    seconds."""
    import subprocess
    import sys
    import time

    out = tmp_path / "x.mcap"
    started = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "virtualskin", "simulate", *args,
                           "-o", str(out)], capture_output=True, text=True, timeout=30)
    elapsed = time.monotonic() - started
    assert done.returncode == 1, done.stderr
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and needle in lines[0], lines
    assert elapsed < 5.0, elapsed
    assert list(tmp_path.iterdir()) == []
