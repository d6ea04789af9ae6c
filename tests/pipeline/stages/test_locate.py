"""The closed-form locate stage against the model's own Jacobians and brute force."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from virtualskin.errors import ModelError, PipelineError
from virtualskin.models.kinematics import link_support
from virtualskin.pipeline.stages import locate as loc

MAGNITUDE = 30.0


def _random_q(robot, rng):
    q = robot.neutral_q()
    q[0:3] = rng.normal(scale=0.3, size=3)
    quat = rng.normal(size=4)
    q[3:7] = quat / np.linalg.norm(quat)
    lower, upper = robot.joint_limits()
    q[7:] = rng.uniform(np.maximum(lower, -1.5), np.minimum(upper, 1.5))
    return q


def _joint_jacobian(robot, q, link):
    """The link joint's LOCAL_WORLD_ALIGNED Jacobian (6, nv) and placement ``oMi`` from
    Pinocchio's own calls (not ``data.J`` slicing, as ``locate`` does)."""
    model = robot.model
    data = model.createData()
    pin.computeJointJacobians(model, data, q)
    joint = robot.link(link).joint_id
    return pin.getJointJacobian(model, data, joint, pin.LOCAL_WORLD_ALIGNED), data.oMi[joint]


def _point_force(robot, q, link, point_link, direction_link):
    """δE = J_Pᵀ F from Pinocchio's LOCAL_WORLD_ALIGNED joint Jacobian (not data.J slicing)."""
    J, placement = _joint_jacobian(robot, q, link)
    R = placement.rotation
    offset = R @ point_link
    J_point = J[0:3] - pin.skew(offset) @ J[3:6]
    force_world = MAGNITUDE * (R @ direction_link)
    return J_point.T @ force_world, force_world, placement.translation + offset


def _synthetic(robot, n_per_link, seed):
    """Pushes at random ellipsoid points of every searched link, pointing inward."""
    rng = np.random.default_rng(seed)
    rows = []
    for link in robot.search_links:
        ellipsoid = robot.geometry[link].ellipsoid
        for _ in range(n_per_link):
            q = _random_q(robot, rng)
            unit = rng.normal(size=3)
            unit /= np.linalg.norm(unit)
            point_link = ellipsoid.to_link(unit * ellipsoid.semi_axes)
            normal = ellipsoid.rotation @ (unit / ellipsoid.semi_axes)
            normal /= np.linalg.norm(normal)
            direction = rng.normal(size=3)
            direction /= np.linalg.norm(direction)
            if direction @ normal > 0:
                direction = -direction
            delta_E, force, point_world = _point_force(robot, q, link, point_link, direction)
            rows.append((link, q, delta_E, force, point_world, point_link, direction))
    return rows


@pytest.fixture(scope="module")
def pushes(g1):
    rows = _synthetic(g1, 4, seed=7)
    q = np.array([r[1] for r in rows])
    delta_E = np.array([r[2] for r in rows])
    force = np.array([r[3] for r in rows])
    result = loc.run_locate(g1, q, delta_E, force, loc.LocateParams())
    return rows, q, delta_E, force, result



def test_jacobians_shared_with_accel_are_locates_own(g1):
    """``locate`` reuses the joint Jacobians of the run's frame terms: the same bits as its
    own loop, whether or not the frame terms were computed before."""
    from virtualskin.pipeline import dynamics as dyn

    rng = np.random.default_rng(8)
    q = np.array([_random_q(g1, rng) for _ in range(5)])
    v = rng.normal(size=(5, g1.nv))
    links = tuple(g1.search_links[:3])
    own = loc.kinematics(g1, q, links)
    fresh = dyn.StateTerms(dyn.estimator_model(g1), q, v)
    assert np.array_equal(loc.kinematics(g1, q, links, fresh).J_world, own.J_world)
    terms = dyn.StateTerms(dyn.estimator_model(g1), q, v)
    computed = terms.frames()
    shared = loc.kinematics(g1, q, links, terms)
    assert shared.J_world is computed.J_world
    assert np.array_equal(shared.J_world, own.J_world)
    with pytest.raises(PipelineError, match="another robot or state"):
        loc.kinematics(g1, q[:3], links, terms)


def test_recovers_every_link_and_point_exactly(g1, pushes):
    rows, _, _, _, result = pushes
    links = result.links
    wrong = []
    for i, (link, *_rest) in enumerate(rows):
        point_world = rows[i][4]
        best = result.best[i]
        error = np.linalg.norm(result.point_world[i, best] - point_world)
        if links[best] != link or error > 1e-7:
            wrong.append((link, links[best], result.margin[i], error))
    # every miss must be a degenerate case, flagged by a tiny margin
    for _, _, margin, _ in wrong:
        assert margin < 1e-4
    assert len(wrong) <= len(rows) // 20
    # on the true link the point is exact even when ambiguous, and the cost vanishes
    true_index = np.array([links.index(r[0]) for r in rows])
    rows_i = np.arange(len(rows))
    point_error = np.linalg.norm(result.point_world[rows_i, true_index]
                                 - np.array([r[4] for r in rows]), axis=1)
    assert point_error.max() < 1e-7
    assert np.allclose(result.point_link[rows_i, true_index], np.array([r[5] for r in rows]),
                       atol=1e-7)
    assert result.cost[rows_i, true_index].max() < 1e-6
    assert np.abs(result.moment_world[rows_i, true_index]).max() < 1e-6
    assert np.all(result.hit[rows_i, true_index])


def test_pull_takes_the_other_crossing(g1, pushes):
    rows, q, delta_E, force, push = pushes
    pull = loc.run_locate(g1, q, delta_E, force, loc.LocateParams(contact="pull"))
    links = push.links
    rows_i = np.arange(len(rows))
    true_index = np.array([links.index(r[0]) for r in rows])
    for i, k in zip(rows_i, true_index, strict=True):
        ellipsoid = g1.geometry[links[k]].ellipsoid
        s1, s2 = ellipsoid.intersect_line(rows[i][5], rows[i][6])
        assert abs(s1) < 1e-7  # the true point is the entry crossing
        expected = rows[i][5] + s2 * rows[i][6]
        assert np.allclose(pull.point_link[i, k], expected, atol=1e-7)
    # e1 does not depend on the point along the line: same costs
    assert np.allclose(pull.cost, push.cost, atol=1e-9, equal_nan=True)


def _surface_e1(robot, q, delta_E, force_world, link):
    """e1 [N·m] as a function of ellipsoid angles (θ, φ), from Pinocchio's Jacobians."""
    J, placement = _joint_jacobian(robot, q, link)
    R = placement.rotation
    ellipsoid = robot.geometry[link].ellipsoid

    def points(angles):
        theta, phi = np.atleast_1d(angles[0]), np.atleast_1d(angles[1])
        unit = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                         np.cos(theta)], axis=-1)
        return ellipsoid.to_link(unit * ellipsoid.semi_axes)

    def at(points_link):
        offsets = np.atleast_2d(points_link) @ R.T
        predicted = J[0:3].T @ force_world + np.cross(offsets, force_world) @ J[3:6]
        return np.linalg.norm((delta_E - predicted)[:, 3:], axis=1)

    def e1(angles):
        return at(points(angles))

    e1.at = at
    return e1, points


def test_closed_form_equals_brute_force_search(g1):
    """Noisy δE: dense sampling of each ellipsoid, refined by a local search, finds the
    closed form's e1 at one of its two crossings; a line that misses gets the exact gap."""
    from scipy.optimize import minimize

    rng = np.random.default_rng(11)
    rows = _synthetic(g1, 1, seed=5)[::3]
    q = np.array([r[1] for r in rows])
    delta_E = np.array([r[2] for r in rows])
    delta_E[:, 6:] += rng.normal(scale=0.3, size=delta_E[:, 6:].shape)
    force = np.array([r[3] for r in rows])
    # the paper's line (Eq. (9), F known) is what the brute force searches
    result = loc.run_locate(g1, q, delta_E, force, loc.LocateParams(line="paper"))
    pull = loc.run_locate(g1, q, delta_E, force, loc.LocateParams(line="paper", contact="pull"))
    kin = loc.kinematics(g1, q, result.links)
    lines = loc.solve_lines(kin.J_world, kin.support, delta_E, force)
    grid = np.meshgrid(np.linspace(0.01, np.pi - 0.01, 60), np.linspace(0, 2 * np.pi, 120))
    angles = np.stack([grid[0].ravel(), grid[1].ravel()])
    hits = misses = 0
    for i in range(len(rows)):
        for k, link in enumerate(result.links):
            e1, points = _surface_e1(g1, q[i], delta_E[i], force[i], link)
            dense = e1(angles)
            assert result.e1[i, k] <= dense.min() + 1e-9  # nothing on the surface does better
            magnitude = np.linalg.norm(force[i])
            # the cost: e1 as a lever arm and the gap, in quadrature
            assert result.cost[i, k] == pytest.approx(
                np.hypot(result.e1[i, k] / magnitude, result.gap[i, k]), rel=1e-12)
            if result.hit[i, k]:  # on the line: e1 is the residual at the reported point
                assert result.e1[i, k] == pytest.approx(
                    float(e1.at(result.point_link[i, k])[0]), rel=1e-6, abs=1e-9)
            if result.hit[i, k]:
                hits += 1
                start = angles[:, np.argmin(dense)]
                found = minimize(lambda a, e1=e1: float(e1(a)[0]) ** 2, start, method="Nelder-Mead",
                                 options={"xatol": 1e-10, "fatol": 1e-14, "maxiter": 4000})
                assert np.sqrt(found.fun) == pytest.approx(result.e1[i, k], rel=1e-4, abs=1e-6)
                best_point = points(found.x)[0]
                crossings = (result.point_link[i, k], pull.point_link[i, k])
                assert min(np.linalg.norm(best_point - c) for c in crossings) < 1e-3
            else:
                misses += 1
                ellipsoid = g1.geometry[link].ellipsoid
                R, p = kin.R_world_link[i, k], kin.p_world_link[i, k]
                P0 = R.T @ (lines.x0[i, k] - p)
                direction = R.T @ force[i] / np.linalg.norm(force[i])
                s = np.linspace(-3.0, 3.0, 60001)
                level = ellipsoid.level(P0 + s[:, None] * direction)
                nearest = P0 + s[np.argmin(level)] * direction  # the discriminant-zero point
                assert level.min() > 0
                assert result.gap[i, k] == pytest.approx(
                    float(ellipsoid.distance_to_surface(nearest)), abs=1e-4)
                assert np.allclose(result.point_link[i, k], ellipsoid.closest_points(nearest),
                                   atol=1e-3)
    assert hits >= 10 and misses >= 100


def test_mesh_geometry_recovers_points_on_the_mesh(g1):
    """Points on the exact mesh, forces along its inward ray: mesh mode finds them."""
    rng = np.random.default_rng(21)
    links = ("left_elbow_link", "torso_link", "right_knee_link", "pelvis")
    rows = []
    for link in links:
        geometry = g1.geometry[link]
        for _ in range(3):
            q = _random_q(g1, rng)
            # a ray from outside through the ellipsoid centre hits the mesh; take its entry
            direction = rng.normal(size=3)
            direction /= np.linalg.norm(direction)
            start = geometry.ellipsoid.center - 0.5 * direction
            crossings = geometry.intersect_lines(start[None], direction[None])[0]
            crossings = crossings[np.isfinite(crossings)]
            assert len(crossings) >= 2
            point_link = start + crossings[0] * direction
            delta_E, force, point_world = _point_force(g1, q, link, point_link, direction)
            rows.append((link, q, delta_E, force, point_world))
    result = loc.run_locate(g1, np.array([r[1] for r in rows]), np.array([r[2] for r in rows]),
                            np.array([r[3] for r in rows]), loc.LocateParams(geometry="mesh"))
    for i, row in enumerate(rows):
        k = result.links.index(row[0])
        assert result.hit[i, k]
        assert np.linalg.norm(result.point_world[i, k] - row[4]) < 1e-7
        assert result.cost[i, k] < 1e-6
        assert result.best[i] == k or result.margin[i] < 1e-4



def test_low_force_and_bad_input(g1):
    q = g1.neutral_q()[None]
    result = loc.run_locate(g1, q, np.zeros((1, g1.nv)), np.zeros((1, 3)), loc.LocateParams())
    assert result.best[0] == -1 and np.isnan(result.cost).all()
    with pytest.raises(PipelineError, match="contact 'poke'"):
        loc.LocateParams(contact="poke")
    with pytest.raises(PipelineError, match="geometry"):
        loc.LocateParams(geometry="sphere")
    with pytest.raises(ModelError, match="links: pelvis"):
        loc.run_locate(g1, q, np.zeros((1, g1.nv)), np.ones((1, 3)),
                       loc.LocateParams(links=("elbow",)))
    with pytest.raises(PipelineError, match="disagree"):
        loc.run_locate(g1, q, np.zeros((2, g1.nv)), np.ones((2, 3)), loc.LocateParams())


def test_noise_weights_whiten_the_rows(g1):
    """Row scales come from the quiet samples' δE spread; a noisy row is down-weighted and
    uniform weights are the fallback when nothing is quiet or δE is exact."""
    rng = np.random.default_rng(8)
    n = 400
    delta_E = np.zeros((n, g1.nv))
    delta_E[:, 6:] = rng.normal(scale=0.2, size=(n, g1.nv - 6))
    delta_E[:, 10] *= 5.0  # one noisy joint row
    force = np.zeros((n, 3))
    force[200:, 0] = 30.0  # only the first half is quiet
    scales = loc.row_scales(delta_E, force, loc.LocateParams())
    assert scales.shape == (g1.nv - 3,)
    assert np.sqrt(np.mean(scales**2)) == pytest.approx(1.0)
    assert scales[10 - 3] / np.median(scales[3:]) == pytest.approx(5.0, rel=0.2)
    assert np.allclose(scales[:3] / np.median(scales), 0.1)  # exact rows: floored
    assert np.all(loc.row_scales(delta_E, force, loc.LocateParams(weights="uniform")) == 1.0)
    assert np.all(loc.row_scales(delta_E, np.full((n, 3), 30.0), loc.LocateParams()) == 1.0)
    assert np.all(loc.row_scales(np.zeros((n, g1.nv)), force, loc.LocateParams()) == 1.0)


def test_weighting_keeps_exact_answers(g1, pushes):
    """With arbitrary positive row weights the exact synthetic push is still recovered."""
    rows, q, delta_E, force, _ = pushes
    links = g1.search_links
    kin = loc.kinematics(g1, q, links)
    geometries = [g1.geometry[name] for name in links]
    rng = np.random.default_rng(1)
    quiet = 30
    noisy = np.concatenate([np.zeros((quiet, g1.nv)), delta_E])
    noisy[:quiet, 3:] = rng.normal(size=(quiet, g1.nv - 3)) * rng.uniform(0.1, 3.0, g1.nv - 3)
    forces = np.concatenate([np.zeros((quiet, 3)), force])
    kin_all = loc.Kinematics(np.concatenate([kin.J_world[:quiet], kin.J_world]), kin.support,
                             np.concatenate([kin.R_world_link[:quiet], kin.R_world_link]),
                             np.concatenate([kin.p_world_link[:quiet], kin.p_world_link]))
    result = loc.locate_samples(kin_all, noisy, forces, geometries, loc.LocateParams(), links)
    assert np.ptp(result.row_scale) > 0.5  # really weighted
    true_index = np.array([links.index(r[0]) for r in rows])
    i = np.arange(len(rows)) + quiet
    error = np.linalg.norm(result.point_world[i, true_index] - np.array([r[4] for r in rows]),
                           axis=1)
    assert error.max() < 1e-7 and result.cost[i, true_index].max() < 1e-6


def test_two_forces_leave_a_residual_moment(g1):
    """Two pushes (both hands) are no single force: the residual moment says so."""
    rng = np.random.default_rng(5)
    q = _random_q(g1, rng)
    total_dE = np.zeros(g1.nv)
    total_F = np.zeros(3)
    for link in ("left_wrist_yaw_link", "right_wrist_yaw_link"):
        ellipsoid = g1.geometry[link].ellipsoid
        point = ellipsoid.to_link(np.array([0.0, 0.0, -1.0]) * ellipsoid.semi_axes)
        delta_E, force, _ = _point_force(g1, q, link, point, np.array([0.0, 0.0, 1.0]))
        total_dE += delta_E
        total_F += force
    result = loc.run_locate(g1, q[None], total_dE[None], total_F[None], loc.LocateParams())
    best = result.best[0]
    assert np.linalg.norm(result.moment_world[0, best]) / np.linalg.norm(total_F) > 0.03


def test_line_spread_predicts_the_scatter_of_noisy_lines(g1):
    """``Lines.spread`` is the standard deviation of the line's position per unit of torque
    noise: check it against the scatter of lines fitted to noisy copies of one sample."""
    rows = _synthetic(g1, 1, seed=3)
    rng = np.random.default_rng(0)
    for link, q, delta_E, force, *_ in (rows[2], rows[20]):
        n, sigma = 2000, 0.1
        noisy = np.tile(delta_E, (n, 1))
        noisy[:, 3:] += rng.normal(scale=sigma, size=(n, g1.nv - 3))
        kin = loc.kinematics(g1, np.tile(q, (n, 1)), (link,))
        lines = loc.solve_lines(kin.J_world, kin.support, noisy, np.tile(force, (n, 1)))
        unit = force / np.linalg.norm(force)
        x = lines.x0[:, 0]
        across = x - np.outer(x @ unit, unit)
        empirical = np.sqrt(np.sum(np.var(across, axis=0)) / 2.0)
        assert sigma * lines.spread[0, 0] == pytest.approx(empirical, rel=0.05)


def test_wrench_fit_spread_and_unbiased_force(g1):
    """``line="wrench"``: with noise on every row (force rows too) the per-link fit's line
    scatters as ``Wrenches.spread`` predicts, and an error in the force rows does not move the
    true link's line (the force is fitted, not taken as known)."""
    rows = _synthetic(g1, 1, seed=3)
    rng = np.random.default_rng(0)
    for link, q, delta_E, force, *_ in (rows[2], rows[20]):
        n, sigma = 2000, 0.1
        noisy = np.tile(delta_E, (n, 1)) + rng.normal(scale=sigma, size=(n, g1.nv))
        kin = loc.kinematics(g1, np.tile(q, (n, 1)), (link,))
        fit = loc.solve_wrenches(kin.J_world, kin.support, noisy, reference=kin.p_world_link)
        unit = force / np.linalg.norm(force)
        x = fit.x0[:, 0]
        across = x - np.outer(x @ unit, unit)
        empirical = np.sqrt(np.sum(np.var(across, axis=0)) / 2.0)
        assert sigma * np.median(fit.spread[:, 0]) == pytest.approx(empirical, rel=0.1)
        about_origin = loc.solve_wrenches(kin.J_world, kin.support, noisy)
        assert np.allclose(about_origin.e1, fit.e1)  # the residual does not depend on it
        exact = loc.solve_wrenches(kin.J_world[:1], kin.support, delta_E[None])
        assert np.allclose(exact.force[0, 0], force, atol=1e-8)
        assert exact.e1[0, 0] < 1e-6 and abs(exact.couple[0, 0]) < 1e-8


def test_solve_wrenches_takes_zero_samples(g1):
    links = tuple(g1.search_links)
    support = link_support(g1, links)
    fit = loc.solve_wrenches(np.zeros((0, 6, g1.nv)), support, np.zeros((0, g1.nv)))
    assert fit.force.shape == (0, len(links), 3) and fit.e1.shape == (0, len(links))


def test_exact_pushes_at_reachable_mesh_points_find_their_link(g1):
    """Exact δE of pushes at mesh vertices the simulator could draw (``_reachable``, the
    hand's side clear of the link's own mesh, within 45° of the inward normal, random
    configurations): the ellipsoids pick the true link in most, the mesh in all. A guard
    against rules that look right on ellipsoid points only (a neighbour-occlusion term took
    the ellipsoid count from 114 to 107 of these 120)."""
    from virtualskin.data.sim import scenarios as sc

    rng = np.random.default_rng(5)
    links = g1.search_links
    rows = []
    while len(rows) < 120:
        link = links[rng.integers(len(links))]
        q = _random_q(g1, rng)
        vertices, normals = sc._surface(g1, link)
        candidates = np.flatnonzero(sc._reachable(g1, link, q, vertices, normals))
        if not len(candidates):
            continue
        k = rng.choice(candidates)
        direction = sc._cone_sample(-normals[k], np.pi / 4, rng)
        if sc._clear_of_own_surface(g1, link, vertices[k][None], direction[None], -1.0)[0]:
            rows.append((link, q, *_point_force(g1, q, link, vertices[k], direction)))
    q = np.array([r[1] for r in rows])
    delta_E = np.array([r[2] for r in rows])
    force = np.array([r[3] for r in rows])
    truth = np.array([links.index(r[0]) for r in rows])
    right = {}
    for geometry in ("ellipsoid", "mesh"):
        result = loc.run_locate(g1, q, delta_E, force, loc.LocateParams(geometry=geometry))
        right[geometry] = int(np.sum(result.best == truth))
    assert right["mesh"] == len(rows)
    assert right["ellipsoid"] >= 110, right


def test_full_covariance_fit_is_the_whitened_least_squares(g1):
    """``solve_wrenches`` with a precision equals an explicit fit of ``W δE ≈ W J_linkᵀ w``
    (numpy's lstsq on the whitened rows), and the residual is its whitened norm."""
    rng = np.random.default_rng(12)
    q = _random_q(g1, rng)
    links = g1.search_links
    kin = loc.kinematics(g1, q[None], links)
    A = rng.normal(size=(g1.nv, g1.nv))
    covariance = A @ A.T / g1.nv + 0.1 * np.eye(g1.nv)
    W = np.linalg.inv(np.linalg.cholesky(covariance))
    delta = rng.normal(size=(1, g1.nv))
    fit = loc.solve_wrenches(kin.J_world, kin.support, delta, precision=W.T @ W)
    for k in (0, 7, len(links) - 1):
        J_link = kin.J_world[0] * kin.support[k][None, :]  # (6, nv)
        w, *_ = np.linalg.lstsq(W @ J_link.T, W @ delta[0], rcond=None)
        np.testing.assert_allclose(fit.force[0, k], w[0:3], rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(fit.moment[0, k], w[3:6], rtol=1e-7, atol=1e-9)
        rho = W @ (delta[0] - J_link.T @ w)
        assert fit.e1[0, k] >= np.linalg.norm(rho) - 1e-9  # plus the couple's cost
        assert fit.e1[0, k] ** 2 == pytest.approx(np.sum(rho**2) + fit.couple[0, k] ** 2
                                                  / _couple_variance(W, J_link, w), rel=1e-6)


def _couple_variance(W, J_link, w):
    """``∇cᵀ G⁻¹ ∇c`` of the couple along F, ``c = F·m/|F|``, for the whitened Gram."""
    F, m = w[0:3], w[3:6]
    unit = F / np.linalg.norm(F)
    couple = m @ unit
    grad = np.concatenate([(m - couple * unit) / np.linalg.norm(F), unit])
    G = (W @ J_link.T).T @ (W @ J_link.T)
    return grad @ np.linalg.solve(G, grad)


def test_covariance_weights_keep_exact_answers(g1, pushes):
    """With an arbitrary correlated noise on the quiet samples the exact pushes are still
    recovered, and ``e1 / noise_unit`` is the residual in σ."""
    rows, q, delta_E, force, _ = pushes
    links = g1.search_links
    kin = loc.kinematics(g1, q, links)
    geometries = [g1.geometry[name] for name in links]
    rng = np.random.default_rng(1)
    quiet = 200
    A = rng.normal(size=(g1.nv, g1.nv))
    noisy = np.concatenate([rng.normal(size=(quiet, g1.nv)) @ A.T * 0.1, delta_E])
    forces = np.concatenate([np.zeros((quiet, 3)), force])
    first = np.zeros(quiet, dtype=int)  # the quiet samples: the first posture's kinematics
    kin_all = loc.Kinematics(np.concatenate([kin.J_world[first], kin.J_world]), kin.support,
                             np.concatenate([kin.R_world_link[first], kin.R_world_link]),
                             np.concatenate([kin.p_world_link[first], kin.p_world_link]))
    result = loc.locate_samples(kin_all, noisy, forces, geometries,
                                loc.LocateParams(weights="covariance"), links)
    true_index = np.array([links.index(r[0]) for r in rows])
    i = np.arange(len(rows)) + quiet
    error = np.linalg.norm(result.point_world[i, true_index] - np.array([r[4] for r in rows]),
                           axis=1)
    assert error.max() < 1e-7 and result.cost[i, true_index].max() < 1e-6
    assert np.all(result.best[i] == true_index)
    assert result.row_scale.shape == (g1.nv,)
    assert np.sqrt(np.mean(result.row_scale[3:] ** 2)) == pytest.approx(1.0)
    # noise_unit: the torque rows' RMS 1σ of the quiet samples
    sigma = noisy[:quiet].std(axis=0, ddof=1)
    assert result.noise_unit == pytest.approx(np.sqrt(np.mean(sigma[3:] ** 2)), rel=1e-9)
    diagonal = loc.locate_samples(kin_all, noisy, forces, geometries, loc.LocateParams(),
                                  links)
    assert diagonal.noise_unit == pytest.approx(result.noise_unit, rel=0.02)


def test_full_covariance_finds_the_link_more_often_under_correlated_noise(g1):
    """Noise like the residual's in motion: ``M(q) S_a M(q)`` (an acceleration error through
    the mass matrix, correlated across rows) plus independent torque and F/T noise. A 10 N
    push on every searched link, 12 noisy samples each, both weightings estimated from the
    same 1000 quiet samples (|F| below 3 N): the generalized least squares names the true
    link on more samples than the diagonal weights (measured: 0.41 against 0.35)."""
    rng = np.random.default_rng(5)
    q = g1.neutral_q()
    q[2] = 0.75
    nv = g1.nv
    data = g1.model.createData()
    M = pin.crba(g1.model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    S_a = np.diag(np.r_[np.full(6, 0.02), np.full(nv - 6, 1.0)]) ** 2  # [m/s², rad/s²]²
    D = np.diag(np.r_[np.full(3, 0.5), np.full(3, 0.1), np.full(nv - 6, 0.2)] ** 2)
    L = np.linalg.cholesky(M @ S_a @ M + D)
    links = g1.search_links
    geometries = [g1.geometry[name] for name in links]
    quiet, draws = 1000, 12
    kin = loc.kinematics(g1, np.tile(q, (quiet + draws, 1)), links)
    right = {"noise": 0, "covariance": 0}
    for k, link in enumerate(links):
        ellipsoid = g1.geometry[link].ellipsoid
        unit = rng.normal(size=3)
        unit /= np.linalg.norm(unit)
        normal = ellipsoid.rotation @ (unit / ellipsoid.semi_axes)
        exact, _, _ = _point_force(g1, q, link, ellipsoid.to_link(unit * ellipsoid.semi_axes),
                                   -normal / np.linalg.norm(normal))
        delta = rng.normal(size=(quiet + draws, nv)) @ L.T
        delta[quiet:] += exact / 3.0  # 10 N
        force = delta[:, 0:3].copy()  # the base rows (the base frame is the world's here)
        for weights in right:
            result = loc.locate_samples(kin, delta, force, geometries,
                                        loc.LocateParams(weights=weights), links)
            right[weights] += int(np.sum(result.best[quiet:] == k))
    total = draws * len(links)
    gls, diagonal = right["covariance"] / total, right["noise"] / total
    assert gls > diagonal + 0.03, (gls, diagonal)


@pytest.mark.slow
def test_full_covariance_on_a_simulated_realistic_push(g1, tmp_path):
    """MuJoCo truth: three 10 N pushes on links of the parent/child pairs that the hard
    campaign misses, standing, realistic sensors, 5 % mass mismatch. The share of plateau
    samples whose best link is the truth with the full covariance against the diagonal
    weights (measured 0.544 and 0.544: standing, the residual's rows are nearly uncorrelated,
    docs/estimator.md): the generalized least squares is not worse by more than 0.03."""
    import dataclasses

    from virtualskin.data import convert_log
    from virtualskin.data.sim import SimulationOptions, simulate
    from virtualskin.data.sim.scenarios import Episode, Scenario
    from virtualskin.pipeline.estimate import estimate, make_params
    from virtualskin.pipeline.evaluate import evaluate_dataset

    episodes = (Episode("left_hip_roll_link", magnitude=10.0, start=0.8, ramp=0.3, hold=1.5),
                Episode("right_shoulder_yaw_link", magnitude=10.0, start=3.4, ramp=0.3,
                        hold=1.5),
                Episode("waist_roll_link", magnitude=10.0, start=6.0, ramp=0.3, hold=1.5))
    simulate(g1, Scenario("push", episodes=episodes, duration=8.6), tmp_path / "push.mcap",
             SimulationOptions(noise="realistic", mismatch=0.05, seed=11, mismatch_seed=2))
    dataset = tmp_path / "ds"
    convert_log(tmp_path / "push.mcap", g1, dataset)
    share = {}
    for weights in ("noise", "covariance"):
        params = make_params()
        params = dataclasses.replace(params, locate=dataclasses.replace(params.locate,
                                                                        weights=weights))
        estimate(dataset, ("dynamic",), params=params, name=weights, robot=g1, log=None)
        share[weights] = evaluate_dataset(dataset, weights)["link_raw_accuracy"]
    assert share["noise"] > 0.3 and share["covariance"] > share["noise"] - 0.03, share
