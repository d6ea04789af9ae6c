"""Payload identification: regressor against Pinocchio and MuJoCo, solvers, selection, errors, CLI."""

from __future__ import annotations

import tomllib

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from tests.states import multisine_motion, random_state
from virtualskin.errors import ModelError, PipelineError
from virtualskin.models import conventions as cv
from virtualskin.models.mujoco_model import build_spec, compile_world
from virtualskin.pipeline import identify as ident

# A backpack on the torso: 3 kg, CoM 10 cm behind the torso origin, a 30×25×12 cm box
# (x depth 12 cm, y width 30 cm, z height 25 cm).
BACKPACK_MASS = 3.0
BACKPACK_COM = (-0.10, 0.0, 0.05)
_DX, _DY, _DZ = 0.12, 0.30, 0.25
BACKPACK_INERTIA = (BACKPACK_MASS / 12 * (_DY**2 + _DZ**2), BACKPACK_MASS / 12 * (_DX**2 + _DZ**2),
                    BACKPACK_MASS / 12 * (_DX**2 + _DY**2), 0.002, -0.001, 0.0015)
BACKPACK = ident.Payload("torso_link", BACKPACK_MASS, BACKPACK_COM, BACKPACK_INERTIA)


def _random_state(robot, rng):
    q, v = random_state(robot, rng)
    return q, v, rng.normal(size=robot.nv) * 3.0


def _trajectory(robot, rng, duration=24.0, rate=200.0, amplitude=0.4):
    """A smooth G1 motion: sums of sines on the joints and the base orientation, base bobbing.

    Returns t (N,), q (N, nq), v (N, nv), a (N, nv), consistent (v, a are exact derivatives).
    """
    t = np.arange(0.0, duration, 1.0 / rate)
    q, v, a = multisine_motion(robot, rng, t, amplitude=amplitude)
    return t, q, v, a


def _residual_of(robot, payload, q, v, a):
    reg = ident.link_regressors(robot, q, v, a, [payload.link])[payload.link]
    return -ident.payload_generalized_force(reg, payload.params(), robot.nv)


@pytest.fixture(scope="module")
def motion(g1):
    rng = np.random.default_rng(20261212)
    return _trajectory(g1, rng, duration=16.0, rate=100.0)


# --------------------------------------------------------------------------- regressor
def test_regressor_equals_pinocchio_with_the_body_appended(g1):
    """J_Lᵀ Y_L π equals RNEA of the model with the payload appended, minus RNEA without."""
    model = g1.model
    link = g1.link("torso_link")
    loaded = model.copy()
    inertia = pin.Inertia.FromDynamicParameters(BACKPACK.params())
    loaded.appendBodyToJoint(link.joint_id, inertia, model.frames[link.frame_id].placement)
    d0, d1 = model.createData(), loaded.createData()
    rng = np.random.default_rng(3)
    states = [_random_state(g1, rng) for _ in range(20)]
    q, v, a = (np.array(x) for x in zip(*states, strict=True))
    reg = ident.link_regressors(g1, q, v, a, ["torso_link"])["torso_link"]
    phi = ident.payload_generalized_force(reg, BACKPACK.params(), g1.nv)
    for i in range(len(q)):
        expect = pin.rnea(loaded, d1, q[i], v[i], a[i]) - pin.rnea(model, d0, q[i], v[i], a[i])
        np.testing.assert_allclose(phi[i], expect, rtol=1e-10, atol=1e-10)
    # The rows outside the link's support are zero (the legs do not carry the torso).
    outside = np.setdiff1d(np.arange(g1.nv), reg.rows)
    assert np.all(phi[:, outside] == 0.0)
    waist = ("waist_yaw_joint", "waist_roll_joint", "waist_pitch_joint")
    assert list(reg.rows) == [0, 1, 2, 3, 4, 5, *[6 + g1.joint_names.index(j) for j in waist]]


def test_regressor_predicts_mujoco_inverse_dynamics_of_a_welded_payload(g1):
    """Independent truth: MuJoCo's mj_inverse with and without a body welded to torso_link."""
    worlds = []
    for with_payload in (False, True):
        spec, dropped = build_spec(g1, floor=False)
        if with_payload:
            body = spec.body("torso_link").add_body()
            body.name = "backpack"
            body.mass = BACKPACK.mass
            body.ipos = list(BACKPACK.com)
            body.fullinertia = list(BACKPACK.inertia)
            body.explicitinertial = True
        worlds.append(compile_world(g1, spec, dropped))
    plain, loaded = worlds
    assert loaded.model.nv == plain.model.nv
    data_plain, data_loaded = mujoco.MjData(plain.model), mujoco.MjData(loaded.model)
    rng = np.random.default_rng(11)
    worst = 0.0
    for _ in range(15):
        q, v, _ = _random_state(g1, rng)
        qpos = cv.pin_to_mujoco_q(q, plain.index, plain.model.nq)
        qvel = cv.pin_to_mujoco_v(q, v, plain.index, plain.model.nv)
        qacc = rng.normal(size=plain.model.nv) * 3.0
        diffs = []
        for world, data in ((plain, data_plain), (loaded, data_loaded)):
            data.qpos[:], data.qvel[:], data.qacc[:] = qpos, qvel, qacc
            mujoco.mj_inverse(world.model, data)
            diffs.append(np.array(data.qfrc_inverse))
        delta_mujoco = diffs[1] - diffs[0]
        T = cv.velocity_map(qpos, plain.index, plain.model.nv)
        vdot = T @ qacc
        vdot[0:3] -= np.cross(v[3:6], v[0:3])  # v̇_pin = T q̈ + Ṫ q̇
        reg = ident.link_regressors(g1, q[None], v[None], vdot[None], ["torso_link"])["torso_link"]
        phi = ident.payload_generalized_force(reg, BACKPACK.params(), g1.nv)[0]
        predicted = T.T @ phi
        worst = max(worst, np.linalg.norm(predicted - delta_mujoco) / np.linalg.norm(delta_mujoco))
    assert worst <= 1e-8


# --------------------------------------------------------------------------- solvers
def test_ols_recovers_a_synthetic_payload_to_1e_8(g1, motion):
    t, q, v, a = motion
    residual = _residual_of(g1, BACKPACK, q, v, a)
    result = ident.identify_payload(g1, t, q, v, a, residual,
                                    ident.IdentifyParams(method="ols", link="torso_link", bootstrap=0))
    truth = BACKPACK.params()
    assert np.max(np.abs(result.params - truth) / np.maximum(np.abs(truth), 1e-3)) <= 1e-8
    assert result.payload.mass == pytest.approx(BACKPACK.mass, rel=1e-8)
    np.testing.assert_allclose(result.payload.com, BACKPACK.com, atol=1e-8)
    np.testing.assert_allclose(result.payload.inertia, BACKPACK.inertia, atol=1e-8)
    assert result.condition_number < 200
    assert result.heldout_rms_after <= 1e-8 * result.heldout_rms_before


def test_wls_and_lmi_agree_with_ols_on_exact_data(g1, motion):
    t, q, v, a = motion
    residual = _residual_of(g1, BACKPACK, q, v, a)
    for method in ("wls", "lmi"):
        result = ident.identify_payload(g1, t, q, v, a, residual,
                                        ident.IdentifyParams(method=method, link="torso_link",
                                                             bootstrap=0))
        np.testing.assert_allclose(result.params, BACKPACK.params(), rtol=1e-4, atol=1e-5)


def test_lowpass_is_linear_and_keeps_slow_signals():
    rng = np.random.default_rng(5)
    dt = 0.002
    t = np.arange(0, 4, dt)
    slow = np.sin(2 * np.pi * 0.5 * t)
    noise = rng.normal(size=t.shape)
    f_slow = ident.lowpass(slow, dt, 5.0)
    f_noise = ident.lowpass(noise, dt, 5.0)
    np.testing.assert_allclose(ident.lowpass(slow + 2 * noise, dt, 5.0), f_slow + 2 * f_noise, atol=1e-12)
    # Gaussian response at 0.5 Hz for a 5 Hz cutoff: exp(-ln2/2 (0.5/5)²) = 0.99654.
    assert np.max(np.abs(f_slow - slow)[200:-200]) == pytest.approx(1 - 0.99654, abs=2e-4)
    assert np.std(f_noise) < 0.2 * np.std(noise)


def _poor_noisy_problem(g1, seed):
    """A light payload (a 0.4 kg tablet) seen through a short, small motion with noisy δE.

    Small rotations leave the inertia weakly excited, so OLS fits noise and returns an
    inertia with no mass distribution behind it.
    """
    rng = np.random.default_rng(seed)
    t, q, v, a = _trajectory(g1, rng, duration=8.0, rate=100.0, amplitude=0.08)
    tablet = ident.Payload("torso_link", 0.4, (0.08, 0.0, 0.1), (0.002, 0.001, 0.0028, 0.0, 0.0, 0.0))
    residual = _residual_of(g1, tablet, q, v, a)
    residual = residual + rng.normal(size=residual.shape) * 0.6
    return t, q, v, a, residual, tablet


def test_lmi_is_physically_consistent_where_ols_is_not(g1):
    t, q, v, a, residual, tablet = _poor_noisy_problem(g1, seed=8)
    common = dict(link="torso_link", bootstrap=0, lowpass_hz=None, max_condition=1e6, min_duration_s=2.0)
    ols = ident.identify_payload(g1, t, q, v, a, residual, ident.IdentifyParams(method="ols", **common))
    lmi = ident.identify_payload(g1, t, q, v, a, residual, ident.IdentifyParams(method="lmi", **common))
    assert ols.min_eig_pseudo_inertia < -1e-4          # the case: OLS has no mass distribution
    assert any("not physically consistent" in note for note in ols.notes)
    assert lmi.min_eig_pseudo_inertia >= -1e-7         # LMI: J(π) ⪰ 0
    assert lmi.payload.mass > 0
    assert not any("not physically consistent" in note for note in lmi.notes)
    assert any("poorly determined" in note for note in lmi.notes)  # and it says so
    # And the constraint helps: the LMI inertia about the origin is closer to the truth.
    truth_o = ident.inertia_about_origin(tablet.params())
    err = {r.method: np.linalg.norm(ident.inertia_about_origin(r.params) - truth_o) for r in (ols, lmi)}
    assert err["lmi"] < err["ols"]


def test_bounding_box_keeps_the_mass_inside(g1):
    t, q, v, a, residual, tablet = _poor_noisy_problem(g1, seed=8)
    box = ident.BoundingBox.from_bounds([0.0, 0.16, -0.08, 0.08, 0.0, 0.2])
    assert box.contains(np.array(tablet.com))
    result = ident.identify_payload(
        g1, t, q, v, a, residual,
        ident.IdentifyParams(method="lmi", link="torso_link", box=box, bootstrap=0,
                             lowpass_hz=None, max_condition=1e6, min_duration_s=2.0))
    assert box.contains(np.array(result.payload.com), tol=1e-6)
    J = ident.pseudo_inertia(result.params)
    for Q in box.slab_matrices():
        assert np.trace(J @ Q) >= -1e-7
    assert result.min_eig_pseudo_inertia >= -1e-7
    with pytest.raises(PipelineError, match="x0,x1"):
        ident.BoundingBox.from_bounds([0, 1, 2])
    with pytest.raises(PipelineError, match="upper bound must exceed"):
        ident.BoundingBox.from_bounds([0, 1, 0, 1, 1, 0])
    with pytest.raises(PipelineError, match="needs --method lmi"):
        ident.identify_payload(g1, t, q, v, a, residual,
                               ident.IdentifyParams(method="ols", link="torso_link", box=box))


def test_uncertainty_covers_the_error_on_noisy_data(g1, motion):
    t, q, v, a = motion
    rng = np.random.default_rng(21)
    residual = _residual_of(g1, BACKPACK, q, v, a) + rng.normal(size=(len(t), g1.nv)) * 2.0
    result = ident.identify_payload(g1, t, q, v, a, residual,
                                    ident.IdentifyParams(method="lmi", link="torso_link", bootstrap=60))
    err_mass = abs(result.payload.mass - BACKPACK.mass)
    err_com = np.abs(np.array(result.payload.com) - np.array(BACKPACK.com))
    assert 0 < result.std["mass"][0] < 0.05
    assert err_mass < 4 * result.std["mass"][0] + 1e-3
    assert np.all(err_com < 4 * result.std["com"] + 1e-4)
    assert abs(result.payload.mass - BACKPACK.mass) / BACKPACK.mass < 0.02
    assert result.heldout_reduction > 0.5


def _bias_columns(robot, q):
    """Nuisance like ``bias_columns``: F/T biases at the ankles (−J_sᵀ e_k) and a base
    linear-acceleration bias (M(q)[:, 0:3]), per sample: (N, nv, 15)."""
    model, data = robot.model, robot.model.createData()
    frames = [robot.frame_id("left_ankle_roll_link"), robot.frame_id("right_ankle_roll_link")]
    out = np.zeros((len(q), robot.nv, 15))
    for i in range(len(q)):
        pin.computeJointJacobians(model, data, q[i])
        for s, fid in enumerate(frames):
            J = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL)
            out[i, :, 6 * s:6 * s + 6] = -J.T
        out[i, :, 12:15] = robot.mass_matrix(data, q[i])[:, 0:3]
    names = [f"ft.{side}.{ax}" for side in ("left", "right") for ax in ("fx", "fy", "fz", "tx", "ty", "tz")]
    return out, [*names, "imu.bx", "imu.by", "imu.bz"]


def test_constant_biases_are_fitted_alongside_the_payload(g1, motion):
    """F/T biases, an accelerometer-like bias and joint-torque offsets: exact recovery with the
    bias model, a biased payload without it."""
    t, q, v, a = motion
    rng = np.random.default_rng(12)
    nuisance, names = _bias_columns(g1, q)
    beta = np.concatenate([rng.uniform(-1.5, 1.5, 12) * np.tile([1, 1, 1, 0.03, 0.03, 0.03], 2),
                           rng.uniform(-0.2, 0.2, 3)])
    offsets = rng.uniform(-0.3, 0.3, g1.nv - 6)
    residual = _residual_of(g1, BACKPACK, q, v, a) + nuisance @ beta
    residual[:, 6:] -= offsets  # τ_meas = τ + offset enters δE as −offset
    common = dict(method="ols", link="torso_link", bootstrap=0)
    fitted = ident.identify_payload(g1, t, q, v, a, residual, ident.IdentifyParams(**common),
                                    nuisance=nuisance, nuisance_names=names)
    np.testing.assert_allclose(fitted.params, BACKPACK.params(), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose([fitted.biases[n] for n in names], beta, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose([fitted.biases[f"tau_offset.{j}"] for j in g1.joint_names], offsets,
                               atol=1e-6)
    assert fitted.heldout_rms_after < 1e-6 * fitted.heldout_rms_before
    naive = ident.identify_payload(g1, t, q, v, a, residual,
                                   ident.IdentifyParams(**common, biases=False))
    assert abs(naive.payload.mass - BACKPACK.mass) > 0.02 * BACKPACK.mass


# --------------------------------------------------------------------------- link selection
def test_link_selection_finds_the_torso(g1, motion):
    t, q, v, a = motion
    rng = np.random.default_rng(4)
    residual = _residual_of(g1, BACKPACK, q, v, a) + rng.normal(size=(len(t), g1.nv)) * 1.0
    candidates = ("pelvis", "waist_yaw_link", "waist_roll_link", "torso_link",
                  "left_shoulder_pitch_link", "right_shoulder_roll_link", "left_hip_pitch_link")
    result = ident.identify_payload(
        g1, t, q, v, a, residual,
        ident.IdentifyParams(method="lmi", candidate_links=candidates, bootstrap=50, max_samples=2000))
    sel = result.selection
    assert sel is not None
    assert sel.best == "torso_link" and result.payload.link == "torso_link"
    assert sel.runner_up != "torso_link"
    assert sel.confidence >= 0.95
    assert sel.margin > 0.05
    assert sel.explained["torso_link"] > sel.explained[sel.runner_up]
    assert "torso_link" in sel.verdict()


# --------------------------------------------------------------------------- errors
def test_unknown_link_lists_the_valid_ones(g1, motion):
    t, q, v, a = motion
    with pytest.raises(ModelError, match="torso_link"):
        ident.identify_payload(g1, t, q, v, a, np.zeros((len(t), g1.nv)),
                               ident.IdentifyParams(link="torso"))


def test_short_window_is_refused(g1, motion):
    t, q, v, a = motion
    n = 150  # 0.75 s at 200 Hz
    with pytest.raises(PipelineError, match="too short"):
        ident.identify_payload(g1, t[:n], q[:n], v[:n], a[:n], np.ones((n, g1.nv)),
                               ident.IdentifyParams(link="torso_link"))


def test_no_motion_is_refused_with_a_hint(g1):
    n = 2000
    t = np.arange(n) * 0.005
    q = np.tile(g1.neutral_q(), (n, 1))
    q[:, 2] = 0.75
    v = np.zeros((n, g1.nv))
    a = np.zeros((n, g1.nv))
    residual = _residual_of(g1, BACKPACK, q, v, a)
    with pytest.raises(PipelineError, match=r"no motion.*rotate"):
        ident.identify_payload(g1, t, q, v, a, residual, ident.IdentifyParams(link="torso_link"))


def test_ill_conditioned_motion_names_the_motion_that_would_help(g1):
    """Yaw of the waist only: the torso turns about z alone, tilt and x/y inertia are invisible."""
    n = 2400
    t = np.arange(n) * 0.005
    yaw = g1.joint_names.index("waist_yaw_joint")
    q = np.tile(g1.neutral_q(), (n, 1))
    q[:, 2] = 0.75
    v = np.zeros((n, g1.nv))
    a = np.zeros((n, g1.nv))
    w = 2 * np.pi * 0.5
    q[:, 7 + yaw] = 0.5 * np.sin(w * t)
    v[:, 6 + yaw] = 0.5 * w * np.cos(w * t)
    a[:, 6 + yaw] = -0.5 * w**2 * np.sin(w * t)
    residual = _residual_of(g1, BACKPACK, q, v, a)
    with pytest.raises(PipelineError, match=r"condition number .* Motion that would help: .*(rotate|tilt)"):
        ident.identify_payload(g1, t, q, v, a, residual, ident.IdentifyParams(link="torso_link"))


# --------------------------------------------------------------------------- output
def test_toml_document_and_urdf_snippet(g1, motion):
    t, q, v, a = motion
    residual = _residual_of(g1, BACKPACK, q, v, a)
    result = ident.identify_payload(g1, t, q, v, a, residual,
                                    ident.IdentifyParams(method="lmi", link="torso_link", bootstrap=20))
    doc = ident.identification_document(result, dataset="ds", truth=BACKPACK)
    parsed = tomllib.loads(ident.to_toml(doc))
    assert parsed["link"] == "torso_link"
    assert parsed["mass"] == pytest.approx(BACKPACK.mass, rel=1e-4)
    assert len(parsed["com"]) == 3 and len(parsed["inertia"]) == 6
    for key in ("condition_number", "heldout_rms_before", "heldout_rms_after", "method", "window"):
        assert key in parsed
    assert len(parsed["uncertainty"]["com"]) == 3
    assert abs(parsed["truth"]["mass_error_percent"]) < 0.01
    assert abs(parsed["biases"]["tau_offset.waist_pitch_joint"]) < 1e-6  # exact data: no offsets
    # The URDF snippet, added to the robot's URDF, gives the torso body exactly the payload.
    urdf = g1.urdf_text.replace("</robot>", parsed["urdf"] + "</robot>")
    loaded = pin.buildModelFromXML(urdf, pin.JointModelFreeFlyer())
    jid = g1.link("torso_link").joint_id
    added = (loaded.inertias[jid].toDynamicParameters() - g1.model.inertias[jid].toDynamicParameters())
    np.testing.assert_allclose(added, result.params, rtol=1e-4, atol=1e-6)


# --------------------------------------------------------------------------- command line
def _invoke(*args):
    from click.testing import CliRunner

    from virtualskin.cli import main

    return CliRunner().invoke(main, ["identify", *[str(a) for a in args]])


def _assert_fails(result, *fragments):
    assert result.exit_code == 1, (result.output, result.exception)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


@pytest.fixture(scope="module")
def still_dataset(g1, tmp_path_factory):
    """A robot standing still for 6 s (exact synthetic sensors): nothing can be identified."""
    from virtualskin.pipeline.experiments.synthetic_dataset import (
        standing_configuration,
        static_push_dataset,
        write_dataset,
    )

    frame = static_push_dataset(g1, [], standing_configuration(g1, seed=2), duration=6.0, rate_hz=200.0)
    return write_dataset(tmp_path_factory.mktemp("still") / "ds", frame, g1), frame


def test_cli_refuses_a_link_that_does_not_exist(still_dataset, tmp_path):
    path, _ = still_dataset
    out = tmp_path / "payload.toml"
    _assert_fails(_invoke(path, "--link", "torso", "-o", out), "link 'torso' does not exist", "torso_link")
    assert not out.exists()


def test_cli_refuses_a_window_outside_the_log(still_dataset, tmp_path):
    path, _ = still_dataset
    out = tmp_path / "payload.toml"
    _assert_fails(_invoke(path, "--link", "torso_link", "--window", "2:30", "-o", out),
                  "outside the log")
    _assert_fails(_invoke(path, "--window", "3:1", "-o", out), "T1 must exceed T0")
    assert not out.exists()


def test_cli_refuses_data_without_motion_and_says_what_would_help(still_dataset, tmp_path):
    path, _ = still_dataset
    out = tmp_path / "payload.toml"
    _assert_fails(_invoke(path, "--link", "torso_link", "-o", out), "no motion", "rotate the torso_link")
    _assert_fails(_invoke(path, "--link", "torso_link", "--window", "0:2", "-o", out), "too short")
    assert not out.exists()


def test_cli_refuses_a_malformed_window_or_box(still_dataset, tmp_path):
    path, _ = still_dataset
    out = tmp_path / "payload.toml"
    _assert_fails(_invoke(path, "--window", "1:2:3", "-o", out), "must be T0:T1")
    _assert_fails(_invoke(path, "--window", "a:2", "-o", out), "must be T0:T1")
    _assert_fails(_invoke(path, "--box", "0,1,2", "-o", out), "x0,x1,y0,y1,z0,z1", "got 3")
    _assert_fails(_invoke(path, "--box", "0,1,0,1,1,0", "-o", out), "upper bound must exceed")
    assert not out.exists()


def test_window_resolution_closes_open_sides_and_checks_the_span():
    t = np.linspace(0.0, 6.0, 601)
    assert ident.resolve_window(None, t) == (0.0, 6.0)
    assert ident.resolve_window((2.0, None), t) == (2.0, 6.0)
    assert ident.resolve_window((None, 3.5), t) == (0.0, 3.5)
    with pytest.raises(PipelineError, match="T1 must exceed T0"):
        ident.resolve_window((3.0, 1.0), t)
    with pytest.raises(PipelineError, match="outside the log"):
        ident.resolve_window((2.0, 30.0), t)


def test_cli_refuses_a_baseline_it_cannot_align(still_dataset, g1, tmp_path):
    from virtualskin.pipeline.experiments.synthetic_dataset import (
        standing_configuration,
        static_push_dataset,
        write_dataset,
    )

    path, _ = still_dataset
    shorter = write_dataset(tmp_path / "short", static_push_dataset(
        g1, [], standing_configuration(g1, seed=2), duration=4.0, rate_hz=200.0), g1)
    out = tmp_path / "payload.toml"
    _assert_fails(_invoke(path, "--link", "torso_link", "--baseline", shorter, "-o", out),
                  "baseline cannot be aligned")
    _assert_fails(_invoke(path, "--method", "ols", "--box", "0,1,0,1,0,1", "-o", out), "--box needs")
    assert not out.exists()


def test_baseline_subtraction_interpolates_onto_the_log_clock():
    t = np.linspace(0.0, 10.0, 1001)
    series = ident.ResidualSeries(t, np.zeros((1001, 1)), np.zeros((1001, 1)), np.zeros((1001, 1)),
                                  np.sin(t)[:, None] * np.ones((1, 3)))
    t_base = np.linspace(0.0, 10.0, 401)  # another rate
    out = ident.subtract_baseline(series, t_base, np.sin(t_base)[:, None] * np.ones((1, 3)))
    assert np.max(np.abs(out.residual)) < 2e-3  # linear interpolation error of sin at 40 Hz
    with pytest.raises(PipelineError, match="cannot be aligned"):
        ident.subtract_baseline(series, t_base[:300], np.zeros((300, 3)))
    with pytest.raises(PipelineError, match="same robot"):
        ident.subtract_baseline(series, t_base, np.zeros((401, 4)))


def _simulated_backpack(g1, directory, *, payload=True, **options):
    """simulate backpack (realistic noise) → convert: the dataset folder."""
    import dataclasses

    from virtualskin.data.convert import convert_log
    from virtualskin.data.sim.run import SimulationOptions, simulate
    from virtualskin.data.sim.scenarios import builtin_scenario

    scenario = builtin_scenario("backpack")
    if not payload:
        scenario = dataclasses.replace(scenario, payload=None)
    name = f"bp{'' if payload else '-none'}"
    simulate(g1, scenario, directory / f"{name}.mcap",
             SimulationOptions(noise="realistic", **options))
    convert_log(directory / f"{name}.mcap", g1, directory / name)
    return directory / name, scenario


def _assert_issue_bounds(doc, payload):
    """The documented bounds: mass ≤ 2 %, CoM ≤ 1 cm, diagonal inertia ≤ 30 % about the CoM and
    ≤ 10 % about the link origin, held-out residual reduced ≥ 70 %."""
    truth = np.asarray(ident.params_from_inertial(payload.mass, payload.com, payload.inertia))
    assert abs(doc["mass"] - payload.mass) / payload.mass <= 0.02
    assert np.linalg.norm(np.array(doc["com"]) - np.array(payload.com)) <= 0.01
    about_com = np.abs(np.array(doc["inertia"][:3]) / np.array(payload.inertia[:3]) - 1.0)
    assert np.all(about_com <= 0.30), about_com
    origin_truth = ident.inertia_about_origin(truth)[:3]
    about_origin = np.abs(np.array(doc["inertia_origin"][:3]) / origin_truth - 1.0)
    assert np.all(about_origin <= 0.10), about_origin
    assert doc["heldout_reduction"] >= 0.7


@pytest.mark.slow
def test_simulated_backpack_end_to_end(g1, tmp_path):
    """simulate backpack --noise realistic → convert → vskin identify (link selected): the
    issue's bounds."""
    dataset, scenario = _simulated_backpack(g1, tmp_path)
    out = dataset / "payload.toml"
    result = _invoke(dataset, "-o", out)
    assert result.exit_code == 0, (result.output, result.exception)
    doc = tomllib.loads(out.read_text())
    assert doc["link"] == "torso_link"
    _assert_issue_bounds(doc, scenario.payload)


@pytest.mark.slow
def test_simulated_backpack_with_mismatch_and_baseline(g1, tmp_path):
    """--mismatch 0.05 and --baseline of the same mismatched robot and motion without the
    payload: the same bounds."""
    mismatch = {"mismatch": 0.05, "mismatch_seed": 2, "seed": 3}
    dataset, scenario = _simulated_backpack(g1, tmp_path, **mismatch)
    baseline, _ = _simulated_backpack(g1, tmp_path, payload=False, **mismatch)
    out = dataset / "payload.toml"
    result = _invoke(dataset, "--link", "torso_link", "--baseline", baseline, "-o", out)
    assert result.exit_code == 0, (result.output, result.exception)
    _assert_issue_bounds(tomllib.loads(out.read_text()), scenario.payload)


# --------------------------------------------------------------------------- filter both sides
def test_derivative_kernel_reproduces_the_savgol_derivative():
    """``savgol_derivative(x) = K * ẋ``: the accel stage's derivative is a filtered true rate."""
    from virtualskin.pipeline.stages import accel

    dt = 1e-3
    t = np.arange(0.0, 6.0, dt)
    omega = 2 * np.pi * np.array([0.4, 1.5, 3.0])
    x = np.sin(omega * t[:, None] + np.array([0.3, 1.0, 2.0]))
    rate = omega * np.cos(omega * t[:, None] + np.array([0.3, 1.0, 2.0]))
    inside = slice(200, -200)
    for polyorder in (2, 3, 4):
        window = accel.derivative_window(dt, 0.1, polyorder, len(t))
        kernel = ident.derivative_kernel(dt, window, polyorder)
        assert kernel.shape == (window,)
        assert kernel.sum() == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(kernel, kernel[::-1], atol=1e-15)
        derivative = accel.savgol_derivative(x, dt, window, polyorder)
        scale = np.max(np.abs(rate), axis=0)
        plain = np.max(np.abs(derivative - rate)[inside], axis=0) / scale
        filtered = np.max(np.abs(derivative - ident.convolve_time(rate, kernel))[inside], axis=0) / scale
        assert np.all(filtered <= 1e-4), (polyorder, filtered)
        if polyorder == 2:
            assert plain[2] >= 1e-2  # the filter is no detail: 3 Hz loses ~9 %


def test_decimated_kernel_filters_a_subsampled_signal_alike():
    dt, pre = 1e-3, 5
    t = np.arange(0.0, 6.0, dt)
    x = np.sin(2 * np.pi * 1.5 * t)
    kernel = ident.derivative_kernel(dt, 101, 2)
    fine = ident.convolve_time(x, kernel)[::pre]
    coarse = ident.convolve_time(x[::pre], ident.decimated_kernel(kernel, pre))
    assert np.max(np.abs(fine - coarse)[40:-40]) <= 1e-4


def _rnea_series(robot, q, v, a):
    data = robot.model.createData()
    return np.array([pin.rnea(robot.model, data, q[i], v[i], a[i]) for i in range(len(q))])


def test_filtering_both_sides_keeps_the_robots_inertia_out_of_the_payload(g1):
    """Accelerations that carry the derivative filter ``K`` (``â = K * a``) against unfiltered
    torques leave ``M(q) (â − a)`` of the robot in δE; filtering the measured side with ``K``
    (``kernel_consistent``) and building the regressor alike recovers the payload."""
    rng = np.random.default_rng(7)
    t, q, v, a = _trajectory(g1, rng, duration=16.0, rate=200.0)
    dt = float(t[1] - t[0])
    kernel = ident.derivative_kernel(dt, 21, 2)  # the accel stage's 0.1 s window at 200 Hz
    a_hat = ident.convolve_time(a, kernel)
    # What the sensors measure: the robot's inverse dynamics plus the payload's force.
    measured = _rnea_series(g1, q, v, a) - _residual_of(g1, BACKPACK, q, v, a)
    still = _rnea_series(g1, q, v, np.zeros_like(a)) - measured
    plain = _rnea_series(g1, q, v, a_hat) - measured
    consistent = ident.kernel_consistent(plain, still, kernel)
    params = ident.IdentifyParams(method="ols", link="torso_link", bootstrap=0, biases=False)
    truth = ident.inertia_about_origin(BACKPACK.params())[:3]

    def inertia_error(residual, kernel_used):
        result = ident.identify_payload(g1, t, q, v, a_hat, residual, params, kernel=kernel_used)
        return np.max(np.abs(ident.inertia_about_origin(result.params)[:3] - truth) / truth)

    assert inertia_error(consistent, kernel) <= 0.01
    assert inertia_error(plain, None) >= 0.03  # 4.5 % here: the robot's M (â − a) read as payload


def test_accelerometer_bias_is_removed_from_the_regressor_too(g1, motion):
    """A constant accelerometer bias shifts the kinematic accelerations by ``Δa b``: the bias
    columns take ``M Δa b`` out of δE, but the regressor built from the biased ``a`` still
    sees a payload accelerating by ``Δa b``; the passes with ``accel_response`` remove it."""
    t, q, v, a = motion
    bias = np.array([0.4, -0.3, 0.25])  # [m/s²], exaggerated so that the effect is plain
    response = np.zeros((len(t), g1.nv, 3))
    response[:, 0:3, :] = np.eye(3)  # an IMU at the base origin: the base's linear acceleration
    a_biased = a + response @ bias
    rnea = _rnea_series(g1, q, v, a)
    columns = np.stack([_rnea_series(g1, q, v, a + response[:, :, k]) - rnea for k in range(3)], axis=2)
    measured = rnea - _residual_of(g1, BACKPACK, q, v, a)
    residual = _rnea_series(g1, q, v, a_biased) - measured
    params = ident.IdentifyParams(method="ols", link="torso_link", bootstrap=0)
    truth = ident.inertia_about_origin(BACKPACK.params())[:3]

    def fit(accel_response):
        return ident.identify_payload(g1, t, q, v, a_biased, residual, params, nuisance=columns,
                                      nuisance_names=ident.IMU_BIAS_NAMES, accel_response=accel_response)

    def inertia_error(result):
        return np.max(np.abs(ident.inertia_about_origin(result.params)[:3] - truth) / truth)

    once, twice = fit(None), fit(response)
    np.testing.assert_allclose(ident.accelerometer_bias(once), bias, atol=0.05)
    np.testing.assert_allclose(ident.accelerometer_bias(twice), bias, atol=1e-3)
    assert inertia_error(once) >= 0.1  # 25 % here
    assert inertia_error(twice) <= 1e-3
    series = ident.ResidualSeries(t, q, v, a_biased, residual, columns, ident.IMU_BIAS_NAMES,
                                  accel_response=response)
    corrected = ident.correct_accelerometer_bias(series, bias)
    np.testing.assert_allclose(corrected.a, a, atol=1e-12)
    np.testing.assert_allclose(corrected.residual, _residual_of(g1, BACKPACK, q, v, a), atol=1e-9)
