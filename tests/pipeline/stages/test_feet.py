"""Unknown stance-foot wrenches: the joint fit against exact synthetic data and the physical limits.

Exact data from the model's own Jacobians: a point force at a random point near a link plus
random wrenches at both G1 soles, ``δE = J_linkᵀ w + Σ J_cᵀ f_c``; no sensor at the feet
(``g1-stock``).
"""

from __future__ import annotations

import numpy as np
import pytest

from virtualskin.models.kinematics import link_poses, link_support
from virtualskin.models.robot import RobotModel
from virtualskin.pipeline import dynamics as dyn
from virtualskin.pipeline.stages import feet
from virtualskin.pipeline.stages.locate.lines import solve_wrenches

UPPER_BODY = ("pelvis", "waist_yaw_link", "waist_roll_link", "torso_link",
              *(f"{side}_{part}_link" for side in ("left", "right")
                for part in ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow",
                             "wrist_roll", "wrist_pitch", "wrist_yaw")))


@pytest.fixture(scope="module")
def stock() -> RobotModel:
    return RobotModel.load("g1-stock")


def _standing(robot: RobotModel, n: int, seed: int) -> tuple[np.ndarray, dyn.FrameTerms]:
    rng = np.random.default_rng(seed)
    q = np.tile(robot.neutral_q(), (n, 1))
    q[:, 2] = 0.75
    q[:, 7:] += rng.normal(0.0, 0.05, (n, robot.nv - 6))
    terms = dyn.StateTerms(dyn.estimator_model(robot), q, np.zeros((n, robot.nv))).frames()
    return q, terms


def _exact(robot: RobotModel, q: np.ndarray, terms: dyn.FrameTerms, link: int,
           links: tuple[str, ...], rng: np.random.Generator
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """δE (n, nv), the foot columns (n, nv, 12), the true force (n, 3) and foot wrenches."""
    n = len(q)
    support = link_support(robot, links)
    _, p_link = link_poses(robot, q, links)
    force = rng.normal(0.0, 20.0, (n, 3))
    point = p_link[:, link] + rng.normal(0.0, 0.05, (n, 3))
    wrench = np.concatenate([force, np.cross(point, force)], axis=1)
    contacts = feet.unsensed_contacts(robot)
    columns = feet.foot_columns(
        feet.contact_jacobians(robot, terms.jacobian, terms.frame_ids, contacts),
        np.ones((n, len(contacts)), dtype=bool))
    foot = rng.normal(0.0, 50.0, (n, columns.shape[2]))
    delta = (np.einsum("nrv,nr->nv", terms.J_world * support[link][None, None, :], wrench)
             + np.einsum("nvm,nm->nv", columns, foot))
    return delta, columns, force, foot


def test_the_true_link_is_recovered_for_every_upper_body_link(stock):
    """g1-stock in double support: each of the 18 upper-body links wins on its own contacts,
    with the foot wrenches unknown, and its force is recovered (exact data)."""
    links = tuple(stock.search_links)
    assert set(UPPER_BODY) <= set(links)
    support = link_support(stock, links)
    q, terms = _standing(stock, 20, seed=1)
    rng = np.random.default_rng(2)
    worst = 0.0
    for name in UPPER_BODY:
        k = links.index(name)
        delta, columns, force, _ = _exact(stock, q, terms, k, links, rng)
        fit = solve_wrenches(terms.J_world, support, delta, nuisance=feet.foot_basis(columns))
        e1 = np.where(np.isfinite(fit.e1), fit.e1, np.inf)
        assert np.all(np.argmin(e1, axis=1) == k), name
        worst = max(worst, float(np.abs(fit.force[:, k] - force).max()))
        # the runner-up explains it clearly worse than the true link (whose e1 is rounding)
        runner = np.sort(e1, axis=1)[:, 1]
        assert np.all(runner > 20.0 * np.maximum(e1[:, k], 1e-5)), name
    assert worst < 1e-3


def test_without_the_foot_unknowns_the_fit_is_the_plain_one(stock):
    """Zero nuisance columns (no unsensed foot in stance) change nothing."""
    links = tuple(stock.search_links)
    support = link_support(stock, links)
    _, terms = _standing(stock, 5, seed=3)
    delta = np.random.default_rng(4).normal(size=(5, stock.nv))
    plain = solve_wrenches(terms.J_world, support, delta)
    empty = solve_wrenches(terms.J_world, support, delta,
                           nuisance=np.zeros((5, stock.nv, 12)))
    np.testing.assert_allclose(empty.force, plain.force, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(empty.e1, plain.e1, rtol=1e-10, atol=1e-12)


def test_numpy_equals_cvxpy_without_constraints(stock):
    """The batched Frisch–Waugh fit, the explicit joint fit and cvxpy + Clarabel without
    limits agree to 1e-6 (noisy data, so the residual is not zero)."""
    links = tuple(stock.search_links)
    support = link_support(stock, links)
    q, terms = _standing(stock, 6, seed=5)
    rng = np.random.default_rng(6)
    free = feet.ConstrainedFit(feet.foot_limits(stock), stock.nv, constrained=False)
    for name in ("torso_link", "left_elbow_link", "pelvis"):
        k = links.index(name)
        delta, columns, _, _ = _exact(stock, q, terms, k, links, rng)
        delta = delta + rng.normal(0.0, 0.5, delta.shape)
        batched = solve_wrenches(terms.J_world, support, delta,
                                 nuisance=feet.foot_basis(columns))
        J_link = feet.link_jacobian(terms.J_world, support[k])
        explicit = feet.fit_hypothesis(J_link, columns, delta)
        for i in range(len(q)):
            w, f, cost = free.solve(J_link[i], columns[i], delta[i], np.ones(2, dtype=bool))
            np.testing.assert_allclose(w[0:3], batched.force[i, k], atol=1e-6)
            np.testing.assert_allclose(w, explicit.wrench[i], atol=1e-6)
            np.testing.assert_allclose(f, explicit.feet[i], atol=1e-6)
            assert cost == pytest.approx(explicit.cost[i], rel=1e-6, abs=1e-9)


def test_the_sole_comes_from_the_urdf_collision_spheres(stock):
    limits = feet.foot_limits(stock)
    assert limits.mu == 0.5
    for sole in limits.soles:
        assert sole is not None
        assert sole.z == pytest.approx(-0.03)
        x, y = sole.vertices[:, 0], sole.vertices[:, 1]
        assert x.min() == pytest.approx(-0.05) and x.max() == pytest.approx(0.12)
        assert sorted(np.round(np.abs(y), 4)) == [0.025, 0.025, 0.03, 0.03]
    a, b = limits.soles[0].halfplanes()
    assert np.all(a @ np.array([0.03, 0.0]) < b)  # the sole's middle is inside
    assert np.any(a @ np.array([0.2, 0.0]) > b)  # a point ahead of the toes is not


def test_the_limits_move_the_fit_towards_the_truth(stock):
    """A nearly unloaded left foot (fz 2 N) under noise: where the unconstrained fit makes
    that foot pull on the ground or its centre of pressure leave the sole, the constrained
    fit obeys every limit, explains the data no better (cost ≥), and lands closer to the
    truth in the fit's metric (projection on a convex set that holds the truth), and the
    pelvis force error shrinks on average."""
    links = tuple(stock.search_links)
    k = links.index("pelvis")
    support = link_support(stock, links)
    _, terms = _standing(stock, 1, seed=7)
    contacts = feet.unsensed_contacts(stock)
    columns = feet.foot_columns(
        feet.contact_jacobians(stock, terms.jacobian, terms.frame_ids, contacts),
        np.ones((1, 2), dtype=bool))[0]
    J_link = feet.link_jacobian(terms.J_world, support[k])[0]
    X = np.concatenate([J_link.T, columns], axis=1)
    limits = feet.foot_limits(stock)
    truth = np.zeros(18)
    truth[0:3] = [15.0, -5.0, 10.0]
    truth[3:6] = np.cross([0.0, 0.0, 0.8], truth[0:3])  # a force at the pelvis
    truth[6:12] = [0.1, 0.0, 2.0, 0.0, 0.0, 0.0]  # left foot: 2 N, CoP at the origin
    truth[12:18] = [-10.0, 3.0, 300.0, 1.0, -2.0, 0.0]
    assert not feet.violations(truth[None, 6:], np.ones((1, 2), dtype=bool), limits)[0]
    fit = feet.ConstrainedFit(limits, stock.nv)
    rng = np.random.default_rng(8)
    gains, tested = [], 0
    for _ in range(60):
        delta = X @ truth + rng.normal(0.0, 1.0, stock.nv)
        free = feet.fit_hypothesis(J_link[None], columns[None], delta[None])
        if not feet.violations(free.feet, np.ones((1, 2), dtype=bool), limits)[0]:
            continue
        tested += 1
        w, f, cost = fit.solve(J_link, columns, delta, np.ones(2, dtype=bool))
        assert not feet.violations((f * (1 - 1e-6))[None], np.ones((1, 2), dtype=bool),
                                   limits)[0]
        assert cost >= free.cost[0] - 1e-9
        theta_c = np.concatenate([w, f])
        theta_u = np.concatenate([free.wrench[0], free.feet[0]])
        assert (np.linalg.norm(X @ (theta_c - truth))
                <= np.linalg.norm(X @ (theta_u - truth)) + 1e-9)
        gains.append(np.linalg.norm(free.wrench[0, 0:3] - truth[0:3])
                     - np.linalg.norm(w[0:3] - truth[0:3]))
    assert tested >= 10
    assert float(np.mean(gains)) > 0.0
