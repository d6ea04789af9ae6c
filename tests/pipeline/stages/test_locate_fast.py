"""The compiled paths of locate and track against their numpy, plain-Python and brute-force references."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pytest

from virtualskin.models.geometry.ellipsoid import EllipsoidStack, cross_ellipsoids
from virtualskin.models.kinematics import link_poses
from virtualskin.pipeline import dynamics, kernels
from virtualskin.pipeline.stages import locate as loc
from virtualskin.pipeline.stages import track
from virtualskin.pipeline.stages.locate import kernel

TOLERANCE = 1e-9
"""Relative agreement of the fast and the reference path, ``|a − b| ≤ tol (1 + |b|)``."""

FIELDS = ("cost", "e1", "gap", "point_link", "point_world", "moment_world", "spread")


def _random_q(robot, rng):
    q = robot.neutral_q()
    q[0:3] = rng.normal(scale=0.3, size=3)
    quat = rng.normal(size=4)
    q[3:7] = quat / np.linalg.norm(quat)
    lower, upper = robot.joint_limits()
    q[7:] = rng.uniform(np.maximum(lower, -1.5), np.minimum(upper, 1.5))
    return q


@pytest.fixture(scope="module")
def noisy(g1):
    """60 quiet samples (correlated noise) and 2 pushes of 20 N on every searched link
    through ``J_Pᵀ F`` at a random point near its ellipsoid, plus that noise."""
    rng = np.random.default_rng(11)
    links = tuple(g1.search_links)
    quiet, per_link = 60, 2
    qs = [_random_q(g1, rng) for _ in range(4)]
    q = np.array([qs[0]] * quiet + [qs[k % 4] for k in range(per_link * len(links))])
    kin = loc.kinematics(g1, q, links)
    A = rng.normal(size=(g1.nv, g1.nv)) * 0.05 + np.eye(g1.nv) * 0.2
    delta = rng.normal(size=(len(q), g1.nv)) @ A.T
    force = np.zeros((len(q), 3))
    force[:quiet] = rng.normal(scale=0.3, size=(quiet, 3))
    for j, link in enumerate(links):
        ellipsoid = g1.geometry[link].ellipsoid
        for r in range(per_link):
            i = quiet + per_link * j + r
            unit = rng.normal(size=3)
            unit /= np.linalg.norm(unit)
            point_link = ellipsoid.to_link(unit * ellipsoid.semi_axes * rng.uniform(0.9, 1.1))
            R, p = kin.R_world_link[i, j], kin.p_world_link[i, j]
            lever = R @ point_link + p
            J = kin.J_world[i]
            J_point = J[0:3] - _skew(lever) @ J[3:6]  # the point's linear rows
            J_point = J_point * kin.support[j]
            F = 20.0 * rng.normal(size=3) / np.sqrt(3)
            delta[i] += J_point.T @ F
            force[i] = F + rng.normal(scale=0.3, size=3)
    return g1, links, kin, delta, force


def _skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _agree(fast, reference):
    """The fast and the reference ``LocateResult`` agree (module tolerance), with the two
    rules of docs/performance.md: a near-tangent line may be a hit in one and a miss in the
    other (then its gap is ~0 in both), and near-tied costs may rank the other way round."""
    for name in FIELDS:
        a, b = getattr(fast, name), getattr(reference, name)
        assert np.array_equal(np.isfinite(a), np.isfinite(b)), name
        finite = np.isfinite(b)
        np.testing.assert_array_less(np.abs(a[finite] - b[finite]),
                                     TOLERANCE * (1.0 + np.abs(b[finite])), err_msg=name)
    flipped = fast.hit != reference.hit
    assert np.all(reference.gap[flipped] <= TOLERANCE), "a flipped hit that is not tangent"
    swapped = fast.best != reference.best
    rows = np.flatnonzero(swapped)
    assert np.all(np.abs(reference.cost[rows, fast.best[rows]]
                         - reference.cost[rows, reference.best[rows]])
                  <= TOLERANCE * (1.0 + reference.cost[rows, reference.best[rows]]))
    same = ~swapped
    assert np.array_equal(fast.runner_up[same] >= 0, reference.runner_up[same] >= 0)
    for name in ("row_scale", "geometry_sigma"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(reference, name))
    assert fast.dof == reference.dof
    assert fast.noise_unit == reference.noise_unit or (np.isnan(fast.noise_unit)
                                                       and np.isnan(reference.noise_unit))
    return int(flipped.sum()), int(swapped.sum())


@pytest.mark.parametrize("params", [
    loc.LocateParams(),  # the default: the full covariance
    loc.LocateParams(weights="noise"),
    loc.LocateParams(weights="uniform", contact="pull"),
    loc.LocateParams(chunk=7),
], ids=["covariance", "noise", "uniform-pull", "chunks"])
def test_fast_locate_agrees_with_the_numpy_reference(noisy, params):
    """Every output of the compiled kernel agrees with the numpy path to 1e-9, on noisy
    pushes of every searched link (hits and misses both occur)."""
    g1, links, kin, delta, force = noisy
    geometries = [g1.geometry[name] for name in links]
    fast = loc.locate_samples(kin, delta, force, geometries, params, links)
    reference = loc.locate_samples(kin, delta, force, geometries, params, links,
                                   reference=True)
    located = np.isfinite(reference.cost).any(axis=1)
    assert located.sum() >= 2 * len(links)  # the pushes, and some quiet samples ≥ 1 N
    assert reference.hit[located].any() and (~reference.hit[located]).any()
    flipped, swapped = _agree(fast, reference)
    assert flipped == 0 and swapped == 0  # generic data: no tangent line, no tie


def test_fast_locate_on_links_that_skip_their_parents(noisy):
    """A search over links whose supports do not nest one joint at a time (a leg's foot and
    an arm's hand, no link in between): the tree builds them from the nearest subset."""
    g1, links, kin, delta, force = noisy
    chosen = (links[-1], links[5], links[0], links[-8])
    index = [links.index(name) for name in chosen]
    sub = loc.Kinematics(kin.J_world, kin.support[index], kin.R_world_link[:, index],
                         kin.p_world_link[:, index])
    geometries = [g1.geometry[name] for name in chosen]
    params = loc.LocateParams(links=chosen)
    fast = loc.locate_samples(sub, delta, force, geometries, params, chosen)
    reference = loc.locate_samples(sub, delta, force, geometries, params, chosen,
                                   reference=True)
    _agree(fast, reference)


def test_support_tree_nests_the_supports(g1):
    """Each link's support is its parent's plus its new columns, the parent comes first,
    and on the G1 every searched link but the pelvis adds one to three joints."""
    support = loc.kinematics(g1, g1.neutral_q()[None], tuple(g1.search_links)).support
    tree = kernel.support_tree(support)
    position = {int(link): k for k, link in enumerate(tree.order)}
    roots = 0
    for link in range(len(support)):
        cols = set(tree.support_cols[tree.support_ptr[link]:tree.support_ptr[link + 1]])
        new = set(tree.new_cols[tree.new_ptr[link]:tree.new_ptr[link + 1]])
        assert cols == set(np.flatnonzero(support[link]))
        parent = tree.parent[link]
        if parent < 0:
            roots += 1
            assert new == cols
            continue
        assert position[int(parent)] < position[link]
        assert cols == new | set(np.flatnonzero(support[parent])) and not new & set(
            np.flatnonzero(support[parent]))
        assert 1 <= len(new) <= 3
    assert roots == 1


def test_support_tree_parents_as_the_plain_rule():
    """On random (partly nested, repeated, empty) supports each parent is the plain loop's:
    the largest earlier subset in the processing order, ties to the first index."""
    rng = np.random.default_rng(5)
    for _ in range(100):
        n_links, nv = int(rng.integers(1, 10)), int(rng.integers(1, 9))
        support = rng.random((n_links, nv)) < rng.random()
        for link in range(1, n_links):
            if rng.random() < 0.5:
                support[link] |= support[rng.integers(0, link)]
        tree = kernel.support_tree(support)
        sizes = support.sum(axis=1)
        for position, link in enumerate(tree.order):
            earlier = [int(o) for o in tree.order[:position]
                       if not np.any(support[o] & ~support[link])]
            expected = max(earlier, key=lambda o: (sizes[o], -o)) if earlier else -1
            assert tree.parent[link] == expected


def test_tied_costs_pick_the_first_link_in_both_paths(noisy):
    """A link searched twice has bit-identical costs in both paths (the kernel copies the
    parent's normal equations when a support adds nothing): the tie goes to the first."""
    g1, links, kin, delta, force = noisy
    chosen = (links[3], links[3], links[7])
    index = [links.index(name) for name in chosen]
    sub = loc.Kinematics(kin.J_world, kin.support[index], kin.R_world_link[:, index],
                         kin.p_world_link[:, index])
    geometries = [g1.geometry[name] for name in chosen]
    params = loc.LocateParams(links=chosen)
    fast = loc.locate_samples(sub, delta, force, geometries, params, chosen)
    reference = loc.locate_samples(sub, delta, force, geometries, params, chosen,
                                   reference=True)
    finite = np.isfinite(fast.cost[:, 0])
    assert finite.sum() > 10
    np.testing.assert_array_equal(fast.cost[:, 0], fast.cost[:, 1])
    for result in (fast, reference):
        twins = finite & (result.best != 2)
        assert np.all(result.best[twins] == 0) and np.all(result.runner_up[twins] == 1)
        assert np.all(result.margin[twins] == 0.0)


def test_near_tangent_crossings_differ_only_by_the_flag(g1):
    """Lines tangent to each ellipsoid, moved across it by ±1e-13 m. On the same lines the
    compiled crossing is the numpy one bit for bit; on lines one rounding apart (what the
    two wrench fits' sums leave) the hit flag of a tangent line may flip, and then both
    gaps are ≤ 1e-9 m and the points agree to √rounding (1e-6 m)."""
    rng = np.random.default_rng(3)
    names = tuple(g1.search_links)
    stack = EllipsoidStack.of([g1.geometry[name].ellipsoid for name in names])
    m, n_links = 400, len(names)
    unit = rng.normal(size=(m, n_links, 3))
    unit /= np.linalg.norm(unit, axis=-1, keepdims=True)
    normal = unit / stack.semi_axes
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    along = np.cross(normal, rng.normal(size=(m, n_links, 3)))
    along /= np.linalg.norm(along, axis=-1, keepdims=True)
    offset = rng.choice([-1e-13, 0.0, 1e-13], size=(m, n_links, 1)) * normal
    on_surface = stack.to_link(unit * stack.semi_axes)
    d = np.einsum("lij,nlj->nli", stack.rotation, along)
    P0 = (on_surface + np.einsum("lij,nlj->nli", stack.rotation, offset)
          - rng.uniform(-0.2, 0.2, size=(m, n_links, 1)) * d)
    reference_point, reference_gap, reference_hit = cross_ellipsoids(stack, P0, d, "push")

    def compiled(lines):
        point = np.empty_like(lines)
        gap = np.empty((m, n_links))
        hit = np.empty((m, n_links), dtype=bool)
        kernel.cross_lines(lines, d, stack.center, stack.rotation, stack.semi_axes, True,
                           point, gap, hit)
        return point, gap, hit

    point, gap, hit = compiled(P0)
    np.testing.assert_array_equal(point, reference_point)
    np.testing.assert_array_equal(gap, reference_gap)
    np.testing.assert_array_equal(hit, reference_hit)
    point, gap, hit = compiled(np.nextafter(P0, rng.choice([-1.0, 1.0], size=P0.shape)))
    flipped = hit != reference_hit
    assert flipped.sum() > 10  # the rule is exercised
    assert np.all(gap[flipped] <= 1e-9) and np.all(reference_gap[flipped] <= 1e-9)
    assert np.abs(point - reference_point).max() <= 1e-6
    assert np.abs(gap - reference_gap).max() <= 1e-9


def test_compiled_ranking_is_the_stable_sort():
    """``rank_links``' compiled scan gives the numpy form's best, runner-up and margin on
    costs with ties, NaN and ±inf, rows without a finite cost, and one or two links."""
    rng = np.random.default_rng(4)
    for n_links in (1, 2, 3, 28):
        cost = rng.integers(0, 4, size=(3000, n_links)).astype(float)  # many ties
        cost[rng.random(cost.shape) < 0.2] = np.nan
        cost[rng.random(cost.shape) < 0.1] = np.inf
        cost[rng.random(cost.shape) < 0.05] = -np.inf
        cost[:40] = np.nan
        cost[40:80] += rng.random((40, n_links))
        fast = loc.rank_links(cost)
        reference = loc.rank_links(cost, reference=True)
        for a, b in zip(fast, reference, strict=True):
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)
        assert np.all(fast[0][:40] == -1) and np.isnan(fast[2][:40]).all()


def _viterbi_brute(evidence, penalty):
    """Min-sum Viterbi with the full L × L transition matrix (independent of the kernel)."""
    n, n_links = evidence.shape
    cost = evidence[0].copy()
    back = np.zeros((n, n_links), dtype=int)
    transition = penalty * (1.0 - np.eye(n_links))
    for i in range(1, n):
        total = cost[:, None] + transition  # from, to
        back[i] = np.argmin(total, axis=0)
        cost = total[back[i], np.arange(n_links)] + evidence[i]
    path = np.empty(n, dtype=int)
    path[-1] = int(np.argmin(cost))
    for i in range(n - 1, 0, -1):
        path[i - 1] = back[i, path[i]]
    return path, cost.min()


def test_viterbi_kernel_is_the_min_sum_path():
    """The compiled Viterbi path has the brute-force optimum's cost (continuous evidence:
    the same path), on random evidence with and without switches."""
    rng = np.random.default_rng(5)
    for penalty in (0.5, 3.0, 50.0):
        evidence = rng.exponential(size=(300, 12))
        evidence[100:200, 4] *= 0.05  # a stretch where link 4 wins
        path = track.viterbi_links(evidence, penalty)
        brute, best = _viterbi_brute(evidence, penalty)
        cost = evidence[np.arange(300), path].sum() + penalty * np.count_nonzero(np.diff(path))
        assert cost == pytest.approx(best, rel=1e-12)
        assert np.array_equal(path, brute)
    assert len(track.viterbi_links(np.zeros((0, 3)), 1.0)) == 0


def test_hysteresis_kernel_matches_a_plain_loop():
    """``contact_hysteresis`` (compiled) against the rule written out in Python."""
    rng = np.random.default_rng(8)
    params = track.TrackParams()
    t = np.arange(3000) * 0.002
    magnitude = np.abs(np.cumsum(rng.normal(scale=0.8, size=3000)))
    magnitude[::97] = np.nan
    want = np.zeros(len(t), dtype=bool)
    on, run = False, -1
    for i, value in enumerate(np.nan_to_num(magnitude)):
        beyond = value < params.off_threshold_n if on else value >= params.on_threshold_n
        if not beyond:
            run = -1
            want[i] = on
            continue
        run = i if run < 0 else run
        if t[i] - t[run] >= (params.min_off_s if on else params.min_on_s):
            on = not on
            want[run:i + 1] = on
            run = -1
            continue
        want[i] = on
    got = track.contact_hysteresis(t, magnitude, params)
    assert want.any() and not want.all()
    np.testing.assert_array_equal(got, want)


@pytest.mark.skipif(not kernels.AVAILABLE, reason="the compiled dynamics extension is not built")
def test_link_poses_from_the_compiled_placements(g1):
    """With the run's frame terms, ``kinematics`` takes the link poses from the C++
    forward kinematics: the numpy ``link_poses`` to rounding."""
    rng = np.random.default_rng(2)
    q = np.array([_random_q(g1, rng) for _ in range(20)])
    links = tuple(g1.search_links)
    terms = dynamics.StateTerms(dynamics.estimator_model(g1), q, np.zeros((len(q), g1.nv)))
    kin = loc.kinematics(g1, q, links, terms)
    R, p = link_poses(g1, q, links)
    np.testing.assert_allclose(kin.R_world_link, R, rtol=0, atol=1e-12)
    np.testing.assert_allclose(kin.p_world_link, p, rtol=0, atol=1e-12)


def test_threads_do_not_change_the_result(noisy):
    """The compiled chunks on three threads (small chunks: many in flight) give the bits of
    one thread."""
    g1, links, kin, delta, force = noisy
    geometries = [g1.geometry[name] for name in links]
    params = loc.LocateParams(chunk=5)
    one = loc.locate_samples(kin, delta, force, geometries, params, links)
    three = loc.locate_samples(kin, delta, force, geometries, params, links, threads=3)
    for name in (*FIELDS, "hit", "best", "runner_up", "margin"):
        np.testing.assert_array_equal(getattr(three, name), getattr(one, name), err_msg=name)


def test_estimates_agree_through_contacts_and_track(g1):
    """The bench's noisy synthetic push (400 samples at 500 Hz, datasheet sensor noise)
    through the real stages: ``contacts`` and ``track`` on the fast and on the reference
    ``locate`` give the same counts, links and events (numbers to 1e-9)."""
    from virtualskin.pipeline.estimate import EstimateParams
    from virtualskin.pipeline.experiments import bench_pipeline
    from virtualskin.pipeline.experiments import synthetic_dataset as syn
    from virtualskin.pipeline.stages import accel, state, wrench
    from virtualskin.pipeline.stages import contacts as ct

    q0 = syn.standing_configuration(g1, seed=1)
    rate, n = 500.0, 400
    push = syn.inward_push(g1, "left_elbow_link", q0, 30.0, start=0.1, end=0.7, seed=2,
                           ramp=0.05)
    frame = bench_pipeline._noisy_pushes(g1, [push], q0, n / rate, rate)
    est = dynamics.estimator_model(g1)
    signals = dynamics.signals_from_frame(g1, frame)
    st = state.run_state(g1, signals, state.StateParams())
    terms = dynamics.StateTerms(est, st.q, st.v)
    ac = accel.run_accel(g1, signals, st, accel.AccelParams(), terms)
    wr = wrench.run_wrench(g1, signals, st, ac, wrench.WrenchParams(tare_s=0.05), terms)
    params = EstimateParams()
    links = loc.searched_links(g1, params.locate)
    kin = loc.kinematics(g1, st.q, links, terms)
    geometries = [g1.geometry[name] for name in links]
    tracks = []
    for reference in (False, True):
        located = loc.locate_samples(kin, wr.delta_E, wr.force_world, geometries,
                                     params.locate, links, noise=wr.noise(),
                                     reference=reference)
        found = ct.run_contacts(g1, st.q, wr.delta_E, wr.force_world, located,
                                params.contacts, params.locate, wr.noise(), t=signals.t,
                                state_terms=terms)
        tracks.append((found, track.run_track(signals.t, wr.force_world, located,
                                              track.TrackParams(), contacts=found)))
    (found_fast, fast), (found_reference, reference) = tracks
    np.testing.assert_array_equal(found_fast.count, found_reference.count)
    np.testing.assert_array_equal(fast.link, reference.link)
    np.testing.assert_array_equal(fast.contact, reference.contact)
    assert list(fast.events["link"]) == ["left_elbow_link"]
    for column in fast.events.columns:
        a, b = fast.events[column].to_numpy(), reference.events[column].to_numpy()
        if a.dtype.kind == "f":
            np.testing.assert_allclose(a, b, rtol=TOLERANCE, atol=TOLERANCE, err_msg=column)
        else:
            assert list(a) == list(b), column
    np.testing.assert_allclose(fast.slot_point_world, reference.slot_point_world,
                               rtol=TOLERANCE, atol=TOLERANCE)


def test_sample_chunks_cover_every_sample_once_long_runs_as_slices():
    """Long contiguous runs become slices of at most ``size``; short runs' samples are
    gathered in order; every sample exactly once (checked against the samples themselves)."""
    rng = np.random.default_rng(3)
    mask = np.zeros(3000, dtype=bool)
    mask[100:1500] = True  # a push
    mask[rng.choice(3000, 60, replace=False)] = True  # scattered quiet samples
    mask[2000:2040] = True  # a short contact, just above min_run
    active = np.flatnonzero(mask)
    chunks = loc.sample_chunks(active, 256, min_run=32)
    covered = np.concatenate([np.arange(c.start, c.stop) if isinstance(c, slice) else c
                              for c in chunks])
    assert sorted(covered.tolist()) == active.tolist() and len(covered) == len(active)
    lengths = [(c.stop - c.start) if isinstance(c, slice) else len(c) for c in chunks]
    assert max(lengths) <= 256
    in_slices = sum(n for c, n in zip(chunks, lengths, strict=True) if isinstance(c, slice))
    assert in_slices >= 1400 + 40  # the push and the short contact, no gather
    assert loc.sample_chunks(active[:0], 256) == []
    for parts in (2, 16, 1000):  # about ``parts`` chunks, not shorter than MIN_CHUNK
        limit = min(256, max(loc.MIN_CHUNK, -(-len(active) // parts)))
        chunks = loc.sample_chunks(active, 256, min_run=32, parts=parts)
        covered = np.concatenate([np.arange(c.start, c.stop) if isinstance(c, slice) else c
                                  for c in chunks])
        assert sorted(covered.tolist()) == active.tolist() and len(covered) == len(active)
        push = [c.stop - c.start for c in chunks if isinstance(c, slice) and c.stop <= 1500]
        assert max(push) - min(push) <= 1 and max(push) <= limit
        assert len(push) == -(-sum(push) // limit)  # the fewest within the limit


def test_force_magnitude_is_numpys_norm():
    """``_force_magnitude`` gives np.linalg.norm's bits (over 600 decades, zeros, NaN, inf)."""
    rng = np.random.default_rng(6)
    force = rng.standard_normal((5000, 3)) * 10.0 ** rng.uniform(-300, 300, (5000, 1))
    force[:4] = [[0.0, -0.0, 0.0], [-3.0, 4.0, 0.0], [np.inf, 1.0, -np.inf], [1e-320, 1e308, -1e308]]
    force[10:20, 1] = np.nan
    with np.errstate(over="ignore"):
        np.testing.assert_array_equal(loc._force_magnitude(force), np.linalg.norm(force, axis=1))


def test_pull_chunks_every_chunk_once_and_errors_raised():
    """The threads take every chunk exactly once, progress is reported from the calling
    thread only; a job's error stops the taking and is raised in the caller."""
    chunks: list[Any] = [slice(k, k + 1) for k in range(50)]
    seen: list[int] = []

    reports: list[int] = []

    def record(idx: Any) -> None:
        time.sleep(0.001)  # the calling thread takes some chunks too
        seen.append(idx.start)

    for threads in (1, 3):
        seen.clear()
        reports.clear()
        loc._pull_chunks(chunks, record, threads,
                         lambda _: reports.append(threading.get_ident()), 50, 1)
        assert sorted(seen) == list(range(50))
        assert reports and set(reports) == {threading.get_ident()}  # progress: the caller's

    def failing(idx: Any) -> None:
        if idx.start == 7:
            raise ValueError("chunk 7")

    with pytest.raises(ValueError, match="chunk 7"):
        loc._pull_chunks(chunks, failing, 2, None, 50, 1)
