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
EXACT = ContactsParams(test_chi2=1e-6, penalty=1e-6, occlusion=False)  # every pair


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
    WRENCHES are separable iff these span the 6 wrench directions (on the joints both links
    share, including the floating base, their columns coincide)."""
    support = link_support(robot, (a, b))
    exclusive = support[0] ^ support[1]
    return int(np.linalg.matrix_rank(data.J[:, exclusive], tol=1e-8))


def _delta_E(robot, data, link, world, force):
    """δE = J_Pᵀ F of a force at a world point (Pinocchio's joint Jacobian)."""
    joint = robot.link(link).joint_id
    J = pin.getJointJacobian(robot.model, data, joint, pin.LOCAL_WORLD_ALIGNED)
    J_point = J[0:3] - pin.skew(world - data.oMi[joint].translation) @ J[3:6]
    return J_point.T @ force


def _point_force_conditioning(robot, data, truth, step=1e-4):
    """Rank and column-scaled condition number of δE's Jacobian with respect to the point
    forces' 5 parameters each (the force, and the point moved across it), by central
    differences of ``_delta_E``: the pair of POINT forces is identifiable iff rank 10."""
    columns = []
    for link, force, world in truth:
        for axis in np.eye(3):
            columns.append(_delta_E(robot, data, link, world, axis))
        across = np.linalg.svd(force[None])[2][1:]  # two unit directions ⊥ F
        for e in across:
            columns.append((_delta_E(robot, data, link, world + step * e, force)
                            - _delta_E(robot, data, link, world - step * e, force)) / (2 * step))
    J = np.array(columns).T
    J = J / np.linalg.norm(J, axis=0)
    sv = np.linalg.svd(J, compute_uv=False)
    return int(np.sum(sv > 1e-8 * sv[0])), float(sv[0] / max(sv[-1], 1e-300))


def _near(robot, link, truth, joints=2):
    """Whether ``link`` is one of ``truth``'s links or an ancestor or descendant of one at
    most ``joints`` joints away."""
    parents = robot.model.parents

    def up(joint, steps):
        chain = [joint]
        for _ in range(steps):
            joint = parents[joint]
            chain.append(joint)
        return chain

    joint = robot.link(link).joint_id
    for name in truth:
        other = robot.link(name).joint_id
        if joint in up(other, joints) or other in up(joint, joints):
            return True
    return False


def test_every_separable_pair_is_recovered_and_the_rest_are_listed(g1, stance, pairs):
    """Separable here: the two POINT forces are identifiable (rank 10 of the finite-difference
    Jacobian); a parent and its descendant can be, though their wrenches are not."""
    _, data = stance
    links, rows, found = pairs
    inseparable = []
    wrong = []
    swapped = []
    wrench_inseparable = 0
    point_only = 0  # separable as point forces only (a parent and its descendant, mostly)
    point_only_missed: list[tuple] = []
    for s, (_, truth) in enumerate(rows):
        names = [t[0] for t in truth]
        by_wrench = _exclusive_rank(g1, data, *names) >= 6
        wrench_inseparable += not by_wrench
        misses = wrong if by_wrench else point_only_missed
        point_only += not by_wrench
        rank, condition = _point_force_conditioning(g1, data, truth)
        hyp = found.hyp_links[s]
        labels = [tuple(sorted(links[k] for k in row if k >= 0)) for row in hyp]
        key = tuple(sorted(names))
        if rank < 10:
            point_only -= not by_wrench
            inseparable.append((key, rank))
            if key in labels:  # never confident: the true pair, if kept, is flagged
                assert not found.hyp_separable[s, labels.index(key)], key
            # no confident wrong pair: the best hypothesis is flagged, or it is not a fit of the
            # exact data (its χ² far from the ~0 of a true fit)
            if found.hyp_separable[s, 0] and found.hyp_chi2[s, 0] < 1e-3:
                # the exception (docs/several-contacts.md "Separability"): a pair one joint
                # away explains the data as well, and the search names that one
                swapped.append((key, labels[0]))
                if not all(_near(g1, a, key) for a in labels[0]):
                    wrong.append((key, labels[0]))
            continue
        if condition > 1e3:  # nearly degenerate: neither claimed separable nor inseparable
            point_only -= not by_wrench
            continue
        if not (found.count[s] == 2 and labels[0] == key and found.hyp_separable[s, 0]):
            misses.append((key, labels[0], found.count[s], found.hyp_chi2[s, :2]))
            continue
        for slot in range(2):
            name = links[hyp[0, slot]]
            _, force, world = truth[names.index(name)]
            if not (np.linalg.norm(found.hyp_force[s, 0, slot] - force)
                    <= 0.01 * np.linalg.norm(force)
                    and np.linalg.norm(found.hyp_point_world[s, 0, slot] - world) <= 0.01):
                misses.append((key, name, found.hyp_force[s, 0, slot], force,
                               found.hyp_chi2[s, 0]))
                break
    print(f"{len(rows) - len(inseparable)} of {len(rows)} pairs separable as point forces "
          f"({len(rows) - wrench_inseparable} as wrenches); inseparable:")
    for key, rank in inseparable:
        print(f"  {key[0]} + {key[1]}: rank {rank}")
    print(f"{len(swapped)} of them answered by a separable pair of neighbouring links:")
    for key, answer in swapped:
        print(f"  {key} -> {answer}")
    print(f"separable as point forces only: {point_only - len(point_only_missed)} of "
          f"{point_only} recovered")
    # of the 217 wrench-separable pairs at most 3 are missed (numerical ties of exact fits at
    # χ² < 1e-3, reported in docs/several-contacts.md "Separability")
    print("wrench-separable pairs missed:", [item[:2] for item in wrong])
    # a swapped answer in ``wrong`` names links (a tuple): a wrong pair that is not a tie
    assert len(wrong) <= 3 and all(not isinstance(item[-1], tuple) and np.min(item[-1]) < 1e-3
                                   for item in wrong), wrong
    # where only the point-force constraints separate the pair, the geometric prior of the
    # search decides within the data's tolerance: most, not all, are recovered to 1 % / 1 cm
    assert len(point_only_missed) <= 0.25 * point_only, point_only_missed
    assert len(inseparable) < wrench_inseparable < len(rows) // 2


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


def test_k3_keeps_a_pair_a_pair_and_the_ratio_test_rejects_a_uniform_misfit(g1, stance, pairs):
    """K = 3 on exact two-force data: the count is 2 and the kept rows hold the true pair (a
    third contact fits nothing more). And a residual that no contact explains (noise ∝ |δE|
    on every row) is one contact: the ratio test rejects a second that lowers χ² by far more
    than the penalty while leaving most of it."""
    q, _ = stance
    links, rows, _ = pairs
    chosen = [k for k, (_, truth) in enumerate(rows)
              if {t[0] for t in truth} == {"left_elbow_link", "right_elbow_link"}
              or {t[0] for t in truth} == {"torso_link", "left_knee_link"}]
    delta_E = np.array([rows[k][0] for k in chosen])
    total = np.array([sum(t[1] for t in rows[k][1]) for k in chosen])
    qs = np.repeat(q[None], len(chosen), axis=0)
    located = loc.run_locate(g1, qs, delta_E, total, loc.LocateParams())
    params = ContactsParams(max_contacts=3, test_chi2=1e-6, penalty=1e-6, occlusion=False)
    found = run_contacts(g1, qs, delta_E, total, located, params, loc.LocateParams())
    assert found.hyp_links.shape[2] == 3
    for s, k in enumerate(chosen):
        truth = {t[0] for t in rows[k][1]}
        assert found.count[s] == 2, (truth, found.chi2[s])
        assert {links[i] for i in found.hyp_links[s, 0] if i >= 0} == truth
        kept = np.isfinite(found.hyp_chi2[s])
        assert np.all(found.hyp_links[s, ~kept] == -1)
    rng = np.random.default_rng(11)
    noisy = delta_E[:1] + rng.normal(size=(1, g1.nv)) * np.abs(delta_E[:1]).max()
    located = loc.run_locate(g1, qs[:1], noisy, total[:1], loc.LocateParams(weights="uniform"))
    strict = run_contacts(g1, qs[:1], noisy, total[:1], located,
                          ContactsParams(test_chi2=0.0, penalty=0.0, ratio=4.0),
                          loc.LocateParams(weights="uniform"))
    loose = run_contacts(g1, qs[:1], noisy, total[:1], located,
                         ContactsParams(test_chi2=0.0, penalty=0.0, ratio=0.0),
                         loc.LocateParams(weights="uniform"))
    assert loose.count[0] == 2 and strict.count[0] == 1
    assert np.isnan(strict.chi2[0, 2]) and np.all(strict.hyp_links[0] == -1)


def test_only_lasting_failures_are_searched(g1, stance, pairs):
    """With sample times, a failing run shorter than ``min_tested_s`` is not searched: exact
    two-force samples, each between force-free ones (not located, so not failing), are
    runs of one sample; close together in time with no gap they are one lasting run."""
    q, _ = stance
    _, rows, _ = pairs
    pushes = np.array([r[0] for r in rows[:6]])
    forces = np.array([sum(t[1] for t in r[1]) for r in rows[:6]])
    delta_E = np.zeros((12, g1.nv))
    total = np.zeros((12, 3))
    delta_E[0::2], total[0::2] = pushes, forces  # a push, then a force-free sample
    qs = np.repeat(q[None], len(delta_E), axis=0)
    located = loc.run_locate(g1, qs, delta_E, total, loc.LocateParams())
    t = np.arange(len(delta_E)) * 1e-3
    lone = run_contacts(g1, qs, delta_E, total, located, EXACT, loc.LocateParams(), t=t)
    assert not lone.tested.any() and np.all(lone.count[0::2] == 1)
    every = run_contacts(g1, qs, delta_E, total, located,
                         ContactsParams(test_chi2=1e-6, penalty=1e-6, occlusion=False,
                                        min_tested_s=0.0), loc.LocateParams(), t=t)
    assert every.tested[0::2].all() and np.any(every.count == 2)
    joined = pushes[np.repeat(np.arange(6), 20)]  # each push held 20 samples, no gap
    kept = np.repeat(forces, 20, axis=0)
    qs = np.repeat(q[None], len(joined), axis=0)
    located = loc.run_locate(g1, qs, joined, kept, loc.LocateParams())
    run = run_contacts(g1, qs, joined, kept, located, EXACT, loc.LocateParams(),
                       t=np.arange(len(joined)) * 1e-3)  # one failing run of 0.12 s
    assert run.tested.all()
