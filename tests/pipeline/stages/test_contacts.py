"""The contacts stage on exact synthetic data: two point forces on every pair of searched links."""

from __future__ import annotations

from itertools import combinations

import numpy as np
import pinocchio as pin
import pytest

from virtualskin.data.sim.controller import stance_configuration
from virtualskin.models.kinematics import link_support
from virtualskin.pipeline.stages import locate as loc
from virtualskin.pipeline.stages.contacts import ContactsParams, run_contacts
from virtualskin.pipeline.stages.locate import multi

MAGNITUDES = (20.0, 12.0)
EXACT = ContactsParams(test_chi2=1e-6, penalty=1e-6)  # every pair (candidates ≥ L)


def _surface_push(robot, rng, link):
    """A random point of the link's ellipsoid and an inward unit direction (link frame)."""
    ellipsoid = robot.geometry[link].ellipsoid
    unit = rng.normal(size=3)
    unit /= np.linalg.norm(unit)
    point = ellipsoid.to_link(unit * ellipsoid.semi_axes)
    normal = ellipsoid.rotation @ (unit / ellipsoid.semi_axes)
    normal /= np.linalg.norm(normal)
    direction = rng.normal(size=3)
    direction -= 1.2 * max(direction @ normal, 0.0) * normal / (normal @ normal)
    direction -= 0.5 * normal  # clearly inward
    return point, direction / np.linalg.norm(direction)


def _point_force(robot, data, link, point_link, direction_link, magnitude):
    """δE = J_Pᵀ F from Pinocchio's LOCAL_WORLD_ALIGNED joint Jacobian (not data.J slicing)."""
    joint = robot.link(link).joint_id
    J = pin.getJointJacobian(robot.model, data, joint, pin.LOCAL_WORLD_ALIGNED)
    placement = data.oMi[joint]
    R = placement.rotation
    offset = R @ point_link
    J_point = J[0:3] - pin.skew(offset) @ J[3:6]
    force = magnitude * (R @ direction_link)
    return J_point.T @ force, force, placement.translation + offset


@pytest.fixture(scope="module")
def stance(g1):
    q = stance_configuration(g1)
    data = g1.model.createData()
    pin.computeJointJacobians(g1.model, data, q)
    return q, data


@pytest.fixture(scope="module")
def pairs(g1, stance):
    """One sample per pair of distinct searched links: forces on both, exact δE."""
    q, data = stance
    rng = np.random.default_rng(17)
    links = tuple(g1.search_links)
    rows = []
    for i, j in combinations(range(len(links)), 2):
        delta_E = np.zeros(g1.nv)
        truth = []
        for link, magnitude in zip((links[i], links[j]), MAGNITUDES, strict=True):
            point, direction = _surface_push(g1, rng, link)
            dE, force, world = _point_force(g1, data, link, point, direction, magnitude)
            delta_E += dE
            truth.append((link, force, world))
        rows.append((delta_E, truth))
    delta_E = np.array([r[0] for r in rows])
    total = np.array([sum(t[1] for t in r[1]) for r in rows])
    qs = np.repeat(q[None], len(rows), axis=0)
    located = loc.run_locate(g1, qs, delta_E, total, loc.LocateParams())
    found = run_contacts(g1, qs, delta_E, total, located, EXACT, loc.LocateParams())
    return links, rows, found


def _exclusive_rank(robot, data, a, b):
    """Rank of the motion axes of the joints moving exactly one of two links: a pair's
    wrenches are separable iff these span the 6 wrench directions (on the joints both links
    share, including the floating base, their columns coincide)."""
    support = link_support(robot, (a, b))
    exclusive = support[0] ^ support[1]
    return int(np.linalg.matrix_rank(data.J[:, exclusive], tol=1e-8))


def _near(robot, link, truth):
    """Whether ``link`` is one of ``truth``'s links or a parent or child of one."""
    joint = robot.link(link).joint_id
    for name in truth:
        other = robot.link(name).joint_id
        if joint == other or robot.model.parents[joint] == other or (
                robot.model.parents[other] == joint):
            return True
    return False


def test_every_separable_pair_is_recovered_and_the_rest_are_listed(g1, stance, pairs):
    _, data = stance
    links, rows, found = pairs
    inseparable = []
    wrong = []
    swapped = []
    for s, (_, truth) in enumerate(rows):
        names = [t[0] for t in truth]
        structure = _exclusive_rank(g1, data, *names)
        # the stage's separability of the true pair: the best hypothesis is it, or look it up
        hyp = found.hyp_links[s]
        labels = [tuple(sorted(links[k] for k in row if k >= 0)) for row in hyp]
        key = tuple(sorted(names))
        if structure < 6:
            inseparable.append((key, structure))
            if key in labels:  # never confident: the true pair, if kept, is flagged
                assert not found.hyp_separable[s, labels.index(key)], key
            # no confident wrong pair: the best hypothesis is flagged, or it is not a fit of the
            # exact data (its χ², in N·m² here, far from the ~1e-7 of a true fit)
            if found.hyp_separable[s, 0] and found.hyp_chi2[s, 0] < 1e-3:
                # the exception (docs/several-contacts.md "Separability"): a pair one joint
                # away explains the data as well, and the search names that one
                swapped.append((key, labels[0]))
                assert all(_near(g1, a, key) for a in labels[0]), (key, labels[0])
            continue
        if not (found.count[s] == 2 and labels[0] == key and found.hyp_separable[s, 0]):
            wrong.append((key, labels[0], found.count[s]))
            continue
        for slot in range(2):
            name = links[hyp[0, slot]]
            _, force, world = truth[names.index(name)]
            estimate = found.hyp_force[s, 0, slot]
            assert np.linalg.norm(estimate - force) <= 0.01 * np.linalg.norm(force), key
            assert np.linalg.norm(found.hyp_point_world[s, 0, slot] - world) <= 0.01, key
    assert not wrong, wrong
    # the inseparable pairs: a parent and its child with fewer than six joints between them
    print("inseparable pairs (joints exclusive to one link span fewer than 6 directions):")
    for key, rank in inseparable:
        print(f"  {key[0]} + {key[1]}: rank {rank}")
    print(f"{len(swapped)} of them answered by a separable pair of neighbouring links:")
    for key, answer in swapped:
        print(f"  {key} -> {answer}")
    assert all(rank < 6 for _, rank in inseparable)
    assert len(inseparable) < len(rows) // 2


def test_batched_pair_chi2_is_the_direct_least_squares(g1, stance, pairs):
    """The block solve's χ² and wrenches against a direct lstsq of the stacked design."""
    q, _ = stance
    links, rows, _ = pairs
    kin = loc.kinematics(g1, q[None], links)
    rng = np.random.default_rng(3)
    W = np.diag(rng.uniform(0.5, 2.0, g1.nv))
    delta_E = rows[5][0][None] + rng.normal(scale=0.3, size=(1, g1.nv))
    system = multi.design(kin.J_world, kin.support, delta_E, kin.p_world_link, W)
    chosen = np.array([[[0, 9], [3, 20], [14, 27], [15, 22]]])
    fits = multi.fit_hypotheses(system, chosen)
    for h, (i, j) in enumerate(chosen[0]):
        columns = []
        for link in (i, j):
            J = kin.J_world[0] * kin.support[link]
            p = kin.p_world_link[0, link]
            lin = J[0:3] - pin.skew(p) @ J[3:6]  # force rows at the link's origin
            columns.append(np.vstack([lin, J[3:6]]).T)
        A = W @ np.hstack(columns)
        x, *_ = np.linalg.lstsq(A, W @ delta_E[0], rcond=None)
        chi2 = np.sum((W @ delta_E[0] - A @ x) ** 2)
        assert fits.chi2_wrench[0, h] == pytest.approx(chi2, rel=1e-6, abs=1e-9)
        assert np.allclose(fits.force[0, h].ravel(), np.r_[x[0:3], x[6:9]], atol=1e-6)


def test_a_single_force_stays_single_and_k1_does_no_search(g1, stance):
    q, data = stance
    rng = np.random.default_rng(5)
    rows = []
    for link in g1.search_links:
        point, direction = _surface_push(g1, rng, link)
        rows.append(_point_force(g1, data, link, point, direction, 15.0))
    delta_E = np.array([r[0] for r in rows])
    force = np.array([r[1] for r in rows])
    qs = np.repeat(q[None], len(rows), axis=0)
    located = loc.run_locate(g1, qs, delta_E, force, loc.LocateParams())
    found = run_contacts(g1, qs, delta_E, force, located, ContactsParams(), loc.LocateParams())
    assert np.all(found.count == 1) and not found.tested.any()
    assert np.isnan(found.hyp_chi2).all()
    one = run_contacts(g1, qs, delta_E * 50.0, force, located, ContactsParams(max_contacts=1),
                       loc.LocateParams())
    assert one.hyp_links.shape == (len(rows), 0, 1) and not one.tested.any()
    assert np.array_equal(one.count, (located.best >= 0).astype(np.int64))
