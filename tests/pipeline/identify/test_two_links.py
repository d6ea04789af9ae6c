"""Per-sample nuisance unknowns in the payload fit; a body held by two links."""

from __future__ import annotations

import numpy as np
import pytest

from tests.pipeline.identify.synthetic_payload import BACKPACK, TOOL, excitation_series, payload_force
from virtualskin.pipeline import identify as ident
from virtualskin.pipeline.identify.fit import fit_payload
from virtualskin.pipeline.identify.selection import hand_pair


def _brute_force(Y, force, nuisance, offset_rows, per_sample, weight=None):
    """The stacked least squares with every unknown explicit: π (10), β (n_b), one offset per
    offset row and ``s`` unknowns per sample; returns π and β."""
    n, k, _ = Y.shape
    s = per_sample.shape[2]
    n_b = 0 if nuisance is None else nuisance.shape[2]
    off = np.flatnonzero(offset_rows) if offset_rows is not None else np.zeros(0, dtype=int)
    cols = 10 + n_b + len(off) + n * s
    A = np.zeros((n, k, cols))
    A[:, :, :10] = Y
    if n_b:
        A[:, :, 10:10 + n_b] = nuisance
    for j, r in enumerate(off):
        A[:, r, 10 + n_b + j] = 1.0
    for i in range(n):
        A[i, :, 10 + n_b + len(off) + i * s: 10 + n_b + len(off) + (i + 1) * s] = per_sample[i]
    b = np.array(force, dtype=float)
    if weight is not None:
        w = np.sqrt(weight)
        A, b = A * w[None, :, None], b * w[None, :]
    A = A.reshape(n * k, cols)
    used = np.any(A != 0, axis=0)  # a sample without per-sample columns has no unknowns
    Q, R = np.linalg.qr(A[:, used])  # then full column rank: the plain QR solve
    x = np.zeros(cols)
    x[used] = np.linalg.solve(R, Q.T @ b.reshape(-1))
    return x[:10], x[10:10 + n_b]


def _synthetic(rng, n=60, k=9, n_b=2, s=3):
    Y = rng.normal(size=(n, k, 10))
    nuisance = rng.normal(size=(n, k, n_b)) + 0.5
    per_sample = rng.normal(size=(n, k, s))
    per_sample[::7] = 0.0  # samples without per-sample unknowns (e.g. a foot in swing)
    force = rng.normal(size=(n, k)) + Y @ rng.normal(size=10)
    offset_rows = np.arange(k) >= 4
    return Y, force, nuisance, offset_rows, per_sample


@pytest.mark.parametrize("method", ["ols", "wls"])
def test_per_sample_unknowns_agree_with_the_brute_force_stacked_fit(method):
    rng = np.random.default_rng(7)
    Y, force, nuisance, offset_rows, per_sample = _synthetic(rng)
    fit = fit_payload(Y, force, np.arange(Y.shape[1]), method, nuisance=nuisance,
                      offset_rows=offset_rows, sample_nuisance=per_sample)
    params, beta = _brute_force(Y, force, nuisance, offset_rows, per_sample,
                                None if method == "ols" else fit.row_weight)
    assert np.max(np.abs(fit.params - params)) < 1e-8 * max(1.0, np.max(np.abs(params)))
    assert np.max(np.abs(fit.beta - beta)) < 1e-8 * max(1.0, np.max(np.abs(beta)))
    # The per-sample unknowns change the answer (the test is not vacuous).
    plain = fit_payload(Y, force, np.arange(Y.shape[1]), method, nuisance=nuisance, offset_rows=offset_rows)
    assert np.max(np.abs(plain.params - params)) > 1e-3


def test_identify_once_with_per_sample_unknowns_is_the_stacked_fit(g1):
    """identify_once (OLS, no filter) with random per-sample columns on every DoF row: π and the
    torque offsets of the brute-force stacked fit, and a residual the per-sample unknowns
    explain leaves the payload untouched."""
    rng = np.random.default_rng(3)
    series = excitation_series(g1, seed=3, duration=5.0, rate_hz=40.0, noise_std=(0.5, 0.2, 0.1))
    n = len(series.t)
    per_sample = rng.normal(size=(n, g1.nv, 2))
    w = rng.normal(size=(n, 2)) * 5.0
    residual = series.residual - payload_force(g1, series, BACKPACK) - np.einsum("nks,ns->nk", per_sample, w)
    params = ident.IdentifyParams(method="ols", link="torso_link", lowpass_hz=None, bootstrap=0,
                                  max_samples=100000)
    got = ident.identify_once(g1, series.t, series.q, series.v, series.a, residual, params,
                              sample_nuisance=per_sample)
    reg = ident.link_regressors(g1, series.q, series.v, series.a, ["torso_link"])["torso_link"]
    Y = np.zeros((n, g1.nv, 10))
    Y[:, reg.rows] = reg.regressor
    expected, _ = _brute_force(Y, -residual, None, np.arange(g1.nv) >= 6, per_sample)
    assert np.max(np.abs(got.params - expected)) < 1e-8 * np.max(np.abs(expected))
    mass_error = abs(got.payload.mass - BACKPACK.mass)
    assert mass_error < 0.01
    without = ident.identify_once(g1, series.t, series.q, series.v, series.a, residual, params)
    assert abs(without.payload.mass - BACKPACK.mass) > 5 * mass_error


# --------------------------------------------------------------------------- two links
HANDS = ("left_wrist_yaw_link", "right_wrist_yaw_link")


def test_internal_wrench_columns_span_mujocos_equal_and_opposite_wrench_pair(g1):
    """An internal wrench of a body held by both hands is an equal and opposite wrench pair on
    the two wrists: MuJoCo's generalized force of such a pair (mj_applyFT) lies in the span of
    ``(J_B − X_BA J_A)ᵀ`` at each state, a wrench on one wrist alone does not."""
    import mujoco

    from tests.states import random_state
    from virtualskin.models import conventions as cv
    from virtualskin.models.mujoco_model import build_spec, compile_world

    spec, dropped = build_spec(g1, floor=False)
    world = compile_world(g1, spec, dropped)
    data = mujoco.MjData(world.model)
    bodies = [mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_BODY, name) for name in HANDS]
    rng = np.random.default_rng(5)
    assert hand_pair(g1) == "+".join(HANDS)
    worst_pair, best_single = 0.0, np.inf
    for _ in range(8):
        q, v = random_state(g1, rng)
        reg = ident.link_regressors(g1, q[None], v[None], np.zeros((1, g1.nv)), ["+".join(HANDS)])
        pair = reg["+".join(HANDS)]
        S = np.zeros((g1.nv, 6))
        S[pair.rows] = pair.internal[0]
        data.qpos[:] = cv.pin_to_mujoco_q(q, world.index, world.model.nq)
        data.qvel[:] = cv.pin_to_mujoco_v(q, v, world.index, world.model.nv)
        mujoco.mj_forward(world.model, data)
        T = cv.velocity_map(data.qpos, world.index, world.model.nv)
        columns = T.T @ S  # MuJoCo's generalized force per unit internal wrench
        force, torque = rng.normal(size=3) * 20, rng.normal(size=3) * 3
        point = data.xpos[bodies[0]] + rng.normal(size=3) * 0.1
        on_pair, on_one = np.zeros(world.model.nv), np.zeros(world.model.nv)
        mujoco.mj_applyFT(world.model, data, force, torque, point, bodies[1], on_pair)
        mujoco.mj_applyFT(world.model, data, -force, -torque, point, bodies[0], on_pair)
        mujoco.mj_applyFT(world.model, data, force, torque, point, bodies[1], on_one)
        for target, name in ((on_pair, "pair"), (on_one, "one")):
            w, *_ = np.linalg.lstsq(columns, target, rcond=None)
            left = np.linalg.norm(columns @ w - target) / np.linalg.norm(target)
            if name == "pair":
                worst_pair = max(worst_pair, left)
            else:
                best_single = min(best_single, left)
    assert worst_pair < 1e-9
    assert best_single > 0.05


def test_a_body_held_in_both_hands_is_found_and_fitted_through_any_internal_wrench(g1):
    """Known answer: a 2 kg box on the two wrists, its wrench split between them by a random
    internal wrench at every sample. The pair fits it (mass, CoM) and the selection prefers
    the pair over either wrist alone; a fit on the left wrist alone misses the CoM."""
    pair = "+".join(HANDS)
    box = ident.Payload(HANDS[0], 2.0, (-0.07, -0.24, 0.03), (0.042, 0.019, 0.041, -0.007, 0.0, 0.003))
    series = excitation_series(g1, seed=4, duration=8.0, rate_hz=50.0, offset_std=0.0)  # no base bias
    reg = ident.link_regressors(g1, series.q, series.v, series.a, [pair])[pair]
    rng = np.random.default_rng(4)
    internal = np.zeros((len(series.t), g1.nv))
    internal[:, reg.rows] = np.einsum("nks,ns->nk", reg.internal, rng.normal(size=(len(series.t), 6)) * 5.0)
    residual = series.residual - payload_force(g1, series, box) - internal
    params = ident.IdentifyParams(method="ols", bootstrap=0, lowpass_hz=None,
                                  candidate_links=(*HANDS, pair, "torso_link"))
    got = ident.identify_once(g1, series.t, series.q, series.v, series.a, residual, params)
    assert got.selection is not None and got.selection.best == pair
    assert got.links == HANDS and got.holder == pair and got.payload.link == HANDS[0]
    com_error = np.linalg.norm(np.subtract(got.payload.com, box.com))
    assert abs(got.payload.mass - box.mass) < 0.02 * box.mass
    assert com_error < 0.005
    single = ident.identify_once(g1, series.t, series.q, series.v, series.a, residual,
                                 ident.IdentifyParams(method="ols", bootstrap=0, lowpass_hz=None,
                                                      link=HANDS[0]))
    assert np.linalg.norm(np.subtract(single.payload.com, box.com)) > 3 * com_error
    # A tool in the left hand alone: the left wrist, not the pair (which contains it, w = 0).
    residual = series.residual - payload_force(g1, series, TOOL)
    one_hand = ident.identify_once(g1, series.t, series.q, series.v, series.a, residual, params)
    assert one_hand.selection is not None and one_hand.selection.best == HANDS[0] and not one_hand.links


@pytest.mark.slow
def test_simulated_box_in_hands(g1, tmp_path):
    """vskin simulate box-in-hands --noise realistic --mismatch 0.05 → convert → identify
    --detect (link selected): the pair of wrists, times within 0.2 s, mass 2 %, CoM 1 cm, LMI
    consistent (the log of /tmp/p20/box)."""
    import tomllib

    from click.testing import CliRunner

    from virtualskin.cli import main
    from virtualskin.data.convert import convert_log
    from virtualskin.data.sim.run import SimulationOptions, simulate
    from virtualskin.data.sim.scenarios import builtin_scenario

    simulate(g1, builtin_scenario("box-in-hands"), tmp_path / "box.mcap",
             SimulationOptions(noise="realistic", mismatch=0.05))
    convert_log(tmp_path / "box.mcap", g1, tmp_path / "box")
    out = tmp_path / "payload.toml"
    result = CliRunner().invoke(main, ["identify", str(tmp_path / "box"), "--detect", "-o", str(out)])
    assert result.exit_code == 0, (result.output, result.exception)
    doc = tomllib.loads(out.read_text())
    truth = doc["truth"]
    assert doc["links"] == list(HANDS) and truth["links"] == list(HANDS) and truth["link_correct"]
    (seg,) = doc["segments"]
    assert abs(seg["start"] - truth["attach"]) <= 0.2 and abs(seg["end"] - truth["detach"]) <= 0.2
    assert abs(doc["mass"] / truth["mass"] - 1.0) <= 0.02
    assert np.linalg.norm(np.array(doc["com"]) - np.array(truth["com"])) <= 0.01
    assert doc["min_eig_pseudo_inertia"] >= -1e-7


def test_a_malformed_or_unknown_pair_is_refused_naming_the_choices(g1):
    from virtualskin.errors import ModelError, PipelineError
    from virtualskin.pipeline.identify.regressor import check_holder

    assert check_holder(g1, "+".join(HANDS)) == HANDS
    for bad in ("a+b+c", "torso_link+torso_link", "torso_link+"):
        with pytest.raises(PipelineError, match="pair of two different links"):
            check_holder(g1, bad)
    with pytest.raises(ModelError, match="right_wrist_yaw_link"):  # the valid links listed
        check_holder(g1, "left_wrist_yaw_link+nope")
