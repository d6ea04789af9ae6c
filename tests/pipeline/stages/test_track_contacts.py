"""Tracking several contacts: the count over time, the link sets, slots, overlapping events, ambiguity.

Hand-built ``LocateResult`` and ``Contacts`` arrays with known answers (no simulation): the
per-sample model selection is noisy on purpose, the tracked result must not be.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from virtualskin.data import schema
from virtualskin.errors import PipelineError
from virtualskin.pipeline.stages.contacts import Contacts, single_contacts
from virtualskin.pipeline.stages.locate import LocateResult
from virtualskin.pipeline.stages.track import (
    TrackParams,
    count_evidence,
    hold_minimum,
    run_track,
)

RATE = 500.0
LINKS = ("a", "b", "c", "d")
STRONG = np.array([0.0, 0.0, 20.0])  # [N] the contact on "a"
WEAK = np.array([12.0, 0.0, 0.0])  # [N] the contact on "b"
PENALTY = 60.0


def point_of(link: int) -> np.ndarray:
    """[m] a recognizable point of each link, world frame (its link-frame point is + 1)."""
    return np.array([0.1 * (link + 1), 0.0, 0.0])


def located_for(force: np.ndarray, single_link: np.ndarray, rng: np.random.Generator
                ) -> LocateResult:
    """A locate result over N samples: where ``single_link`` (N,) ≥ 0 that link fits (small
    cost), elsewhere every link fits badly; no location where |F| < 1 N."""
    n, n_links = len(force), len(LINKS)
    cost = np.abs(rng.normal(0.05, 0.003, size=(n, n_links)))
    rows = np.flatnonzero(single_link >= 0)
    cost[rows, single_link[rows]] = np.abs(rng.normal(0.002, 0.0005, size=rows.size))
    cost[np.linalg.norm(force, axis=1) < 1.0] = np.nan
    point = np.broadcast_to(np.stack([point_of(k) for k in range(n_links)]),
                            (n, n_links, 3)).copy()
    finite = np.where(np.isfinite(cost), cost, np.inf)
    order = np.argsort(finite, axis=1)
    best = np.where(np.isfinite(cost).any(axis=1), order[:, 0], -1)
    with np.errstate(invalid="ignore"):
        margin = finite[np.arange(n), order[:, 1]] - finite[np.arange(n), order[:, 0]]
    moment = np.zeros_like(point)
    moment[..., 2] = 0.1  # [N·m] a small residual moment everywhere
    return LocateResult(LINKS, cost, cost * 30.0, np.zeros_like(cost),
                        np.ones_like(cost, bool), point + 1.0, point, moment,
                        best.astype(np.int64), order[:, 1].astype(np.int64), margin, dof=20)


def contacts_for(force: np.ndarray, pairs: list[tuple[slice, list[tuple[tuple[int, int], float]]]],
                 located: LocateResult, flips: dict[str, np.ndarray] | None = None,
                 separable: bool = True, k: int = 2) -> Contacts:
    """``Contacts`` of N samples: untested single samples (χ²₁ 5) but where ``pairs`` give,
    over a slice, the kept hypotheses ``((link, link), χ²)`` (strongest link first; the first
    one's forces are ``STRONG`` on its first link and ``WEAK`` on its second, χ²₁ 400).
    ``flips``: ``"to_one"`` samples of a pair slice whose best pair fits no better than one
    contact (χ²₂ 380); ``"to_two"`` single samples tested with a pair that fits (χ²₁ 100,
    ``(a, d)`` at χ² 20)."""
    n = len(force)
    p = max([len(h) for _, h in pairs] + [1])
    chi2 = np.full((n, k + 1), np.nan)
    located_rows = located.best >= 0
    chi2[:, 0] = np.where(located_rows, 2000.0, 5.0)
    chi2[:, 1] = np.where(located_rows, 5.0, np.nan)
    tested = np.zeros(n, dtype=bool)
    links = np.full((n, p, k), -1, dtype=np.int64)
    hyp_chi2 = np.full((n, p), np.nan)
    hyp_force = np.full((n, p, k, 3), np.nan)
    hyp_world = np.full((n, p, k, 3), np.nan)
    hyp_link = np.full((n, p, k, 3), np.nan)
    for part, hypotheses in pairs:
        tested[part] = True
        chi2[part, 1] = 400.0
        for row, ((first, second), value) in enumerate(hypotheses):
            links[part, row, :2] = (first, second)
            hyp_chi2[part, row] = value
            hyp_force[part, row, 0] = STRONG
            hyp_force[part, row, 1] = WEAK
            for j, member in enumerate((first, second)):
                hyp_world[part, row, j] = point_of(member)
                hyp_link[part, row, j] = point_of(member) + 1.0
        chi2[part, 2] = np.nanmin(hyp_chi2[part], axis=1)
    flips = flips or {}
    for i in flips.get("to_one", np.zeros(0, dtype=int)).tolist():
        hyp_chi2[i, 0] = chi2[i, 2] = 380.0
    for i in flips.get("to_two", np.zeros(0, dtype=int)).tolist():
        tested[i] = True
        chi2[i, 1] = 100.0
        chi2[i, 2] = 20.0
        links[i, 0, :2] = (0, 3)
        hyp_chi2[i, 0] = 20.0
        hyp_force[i, 0, 0] = force[i]
        hyp_force[i, 0, 1] = 0.0
        hyp_world[i, 0, :] = point_of(0)
        hyp_link[i, 0, :] = point_of(0) + 1.0
    one = np.where(np.isfinite(chi2[:, 1]), chi2[:, 1], np.inf)
    two = np.where(np.isfinite(chi2[:, 2]), chi2[:, 2] + PENALTY, np.inf)
    count = np.where(~located_rows, 0, np.where(two < one, 2, 1)).astype(np.int64)
    return Contacts(LINKS, count, tested, chi2, links, hyp_chi2, hyp_force, hyp_world,
                    hyp_link, np.full((n, p), separable), PENALTY)


def two_contacts(hypotheses: list[tuple[tuple[int, int], float]] | None = None,
                 separable: bool = True, noisy: bool = True
                 ) -> tuple[np.ndarray, np.ndarray, LocateResult, Contacts]:
    """``a`` pushed with 20 N over 1–4 s, ``b`` with 12 N over 2–5 s, 6 s at 500 Hz; the
    per-sample count flips on 8 % of the overlap's samples and 2 % of the single ones.
    Returns ``t``, the total force, the locate result and the contacts."""
    rng = np.random.default_rng(17)
    n = int(6 * RATE)
    t = np.arange(n) / RATE
    force = np.zeros((n, 3))
    force[500:2000] += STRONG
    force[1000:2500] += WEAK
    single = np.full(n, -1, dtype=np.int64)
    single[500:1000], single[2000:2500] = 0, 1
    located = located_for(force, single, rng)
    overlap = np.arange(1000, 2000)
    alone = np.concatenate([np.arange(500, 1000), np.arange(2000, 2500)])
    flips = {"to_one": rng.choice(overlap, size=80, replace=False),
             "to_two": rng.choice(alone, size=20, replace=False)} if noisy else None
    pairs = hypotheses or [((0, 1), 10.0), ((0, 2), 60.0), ((1, 2), 200.0)]
    return t, force, located, contacts_for(force, [(slice(1000, 2000), pairs)], located,
                                           flips, separable)


def test_two_overlapping_contacts_are_tracked_through_a_noisy_count() -> None:
    """The per-sample count is wrong on 8 % of the overlap and 2 % of the single samples;
    the tracked count is exact but within a few samples of each boundary, each contact keeps
    one slot for its life, c0 the stronger, and the two events overlap."""
    t, force, located, contacts = two_contacts()
    assert (contacts.count[1000:2000] == 1).sum() == 80  # the noise is there
    tracked = run_track(t, force, located, TrackParams(), contacts=contacts)
    want = np.zeros(len(t), dtype=np.int64)
    want[500:2500] = 1
    want[1000:2000] = 2
    edges = np.zeros(len(t), dtype=bool)
    for edge in (500, 1000, 2000, 2500):
        edges[edge - 30:edge + 30] = True  # the hysteresis dates the contact's ends
    assert np.array_equal(tracked.count[~edges], want[~edges])
    assert tracked.slots == 2
    a, b = LINKS.index("a"), LINKS.index("b")
    assert set(tracked.slot_link[520:1980, 0].tolist()) == {a}  # a holds slot 0 throughout
    assert set(tracked.slot_link[1030:2480, 1].tolist()) == {b}  # b slot 1, also alone
    assert set(tracked.slot_link[2030:2480, 0].tolist()) == {-1}
    np.testing.assert_allclose(tracked.slot_force[1030:1970, 0], np.tile(STRONG, (940, 1)))
    np.testing.assert_allclose(tracked.slot_force[1030:1970, 1], np.tile(WEAK, (940, 1)))
    np.testing.assert_allclose(tracked.slot_force[2030:2480, 1], force[2030:2480])
    np.testing.assert_allclose(tracked.slot_point_world[1030:1970, 1], np.tile(point_of(b),
                                                                                (940, 1)))
    # the legacy link: the lowest occupied slot's
    assert set(tracked.link[2030:2480].tolist()) == {b}
    events = tracked.events
    assert list(events.columns) == list(schema.EVENTS_COLUMNS)
    assert events["link"].tolist() == ["a", "b"]
    assert events["slot"].tolist() == [0, 1]
    assert events["partners"].tolist() == ["b", "a"]
    first, second = events.iloc[0], events.iloc[1]
    assert first["start"] == pytest.approx(1.0, abs=0.02)
    assert first["end"] == pytest.approx(4.0, abs=0.12)
    assert second["start"] == pytest.approx(2.0, abs=0.06)
    assert second["end"] == pytest.approx(5.0, abs=0.12)
    assert second["start"] < first["end"]  # they overlap
    np.testing.assert_allclose(first[["fx", "fy", "fz"]].to_numpy(float), STRONG, atol=0.3)
    np.testing.assert_allclose(second[["fx", "fy", "fz"]].to_numpy(float), WEAK, atol=0.5)
    assert second["force_mean_n"] == pytest.approx(12.0, abs=0.5)
    np.testing.assert_allclose(second[["px", "py", "pz"]].to_numpy(float), point_of(b))
    assert not events["ambiguous"].any()
    assert events["link_set"].tolist() == ["a", "b"]
    assert events["slot"].dtype == np.int64
    assert events["partners"].dtype == events["link"].dtype  # a string column


def test_slot_zero_goes_to_the_stronger_contact_even_when_it_starts_later() -> None:
    """Slots go by mean |F|: the weaker contact, on first, yields slot 0 to the stronger."""
    rng = np.random.default_rng(5)
    n = int(5 * RATE)
    t = np.arange(n) / RATE
    force = np.zeros((n, 3))
    force[500:2000] += WEAK  # b first, weak
    force[1000:2300] += STRONG  # a later, strong
    single = np.full(n, -1, dtype=np.int64)
    single[500:1000], single[2000:2300] = 1, 0
    located = located_for(force, single, rng)
    contacts = contacts_for(force, [(slice(1000, 2000), [((0, 1), 10.0)])], located)
    tracked = run_track(t, force, located, TrackParams(), contacts=contacts)
    events = tracked.events
    assert events["link"].tolist() == ["b", "a"]
    assert events["slot"].tolist() == [1, 0]
    assert set(tracked.slot_link[520:980, 1].tolist()) == {LINKS.index("b")}
    assert set(tracked.slot_link[520:980, 0].tolist()) == {-1}


def test_a_single_push_is_not_split_and_equals_the_single_contact_track() -> None:
    """A single push whose per-sample count says 2 on 2 % of its samples stays one contact;
    its track and events equal those without the contacts stage (and with K = 1)."""
    rng = np.random.default_rng(3)
    n = int(4 * RATE)
    t = np.arange(n) / RATE
    force = np.zeros((n, 3))
    force[500:1500] = STRONG
    single = np.full(n, -1, dtype=np.int64)
    single[500:1500] = 2
    located = located_for(force, single, rng)
    flips = {"to_two": rng.choice(np.arange(500, 1500), size=20, replace=False)}
    contacts = contacts_for(force, [], located, flips)
    assert (contacts.count == 2).sum() == 20
    params = TrackParams()
    alone = run_track(t, force, located, params)
    for given in (contacts, single_contacts(located, 1), single_contacts(located, 2)):
        tracked = run_track(t, force, located, params, contacts=given)
        assert np.array_equal(tracked.count, alone.count)
        assert set(tracked.count.tolist()) == {0, 1}
        assert np.array_equal(tracked.link, alone.link)
        assert np.array_equal(tracked.slot_link, alone.slot_link)
        pd.testing.assert_frame_equal(tracked.events, alone.events)
    assert alone.events["link"].tolist() == ["c"]
    assert alone.events["slot"].tolist() == [0] and alone.events["partners"].tolist() == [""]
    np.testing.assert_array_equal(alone.slot_force[500:1500, 0], force[500:1500])
    np.testing.assert_array_equal(alone.slot_point_world[500:1500, 0],
                                  located.point_world[500:1500, 2])


def test_an_inseparable_pair_is_ambiguous_never_a_confident_pair() -> None:
    """A pair the Jacobians do not separate makes both its events ambiguous, each naming
    the pair; a near-tied rival pair makes the contact it replaces ambiguous, naming both
    alternatives, while the contact both pairs share stays confident."""
    t, force, located, contacts = two_contacts(separable=False, noisy=False)
    events = run_track(t, force, located, TrackParams(), contacts=contacts).events
    assert events["ambiguous"].tolist() == [True, True]
    assert [set(s.split(";")) for s in events["link_set"]] == [{"a", "b"}, {"a", "b"}]
    # (a, b) and (a, c) tie: b or c, but a for sure
    t, force, located, contacts = two_contacts([((0, 1), 10.0), ((0, 2), 10.0)], noisy=False)
    events = run_track(t, force, located, TrackParams(), contacts=contacts).events
    by_slot = events.set_index("slot")
    assert not by_slot.loc[0, "ambiguous"] and by_slot.loc[0, "link"] == "a"
    assert by_slot.loc[1, "ambiguous"]
    assert by_slot.loc[1, "link_probability"] < 0.8
    assert set(by_slot.loc[1, "link_set"].split(";")) >= {"b", "c"}
    assert by_slot.loc[1, "runner_up"] in {"b", "c"}
    # a rival clearly worse is no doubt
    t, force, located, contacts = two_contacts([((0, 1), 10.0), ((0, 2), 40.0)], noisy=False)
    events = run_track(t, force, located, TrackParams(), contacts=contacts).events
    assert not events["ambiguous"].any()


def test_count_evidence_and_minimum_duration() -> None:
    """The count's evidence is the penalized χ² in nats, capped; untested samples bound it
    by the penalty; a run shorter than the minimum joins its cheaper neighbour."""
    n = 4
    chi2 = np.array([[900.0, 400.0, 10.0], [900.0, 5.0, np.nan], [900.0, 100.0, 90.0],
                     [5.0, np.nan, np.nan]])
    contacts = Contacts(LINKS, np.array([2, 1, 1, 0]), np.array([True, False, True, False]),
                        chi2, np.full((n, 0, 2), -1), np.full((n, 0), np.nan),
                        np.full((n, 0, 2, 3), np.nan), np.full((n, 0, 2, 3), np.nan),
                        np.full((n, 0, 2, 3), np.nan), np.zeros((n, 0), bool), 60.0)
    params = TrackParams(max_evidence=20.0)
    evidence = count_evidence(contacts, slice(0, n), params)
    np.testing.assert_allclose(evidence, [[20.0, 0.0], [0.0, 20.0], [0.0, 20.0], [0.0, 0.0]])
    evidence = count_evidence(contacts, slice(0, n), TrackParams(max_evidence=200.0))
    np.testing.assert_allclose(evidence, [[165.0, 0.0], [0.0, 30.0], [0.0, 25.0], [0.0, 0.0]])
    t = np.arange(10) / RATE
    path = np.array([0, 0, 0, 0, 1, 2, 2, 2, 2, 2])
    costs = np.zeros((10, 3))
    costs[4, 0] = 5.0  # the blip's sample: state 0 costs more than state 2
    held = hold_minimum(path, t, costs, min_s=1.5 / RATE)
    assert held.tolist() == [0, 0, 0, 0, 2, 2, 2, 2, 2, 2]
    costs[4] = (0.0, 0.0, 5.0)
    assert hold_minimum(path, t, costs, 1.5 / RATE).tolist() == [0] * 5 + [2] * 5
    assert hold_minimum(path, t, costs, 0.0).tolist() == path.tolist()
    assert len(set(hold_minimum(path, t, costs, 1.0).tolist())) == 1  # one run left


def test_events_of_an_old_table_read_with_slot_and_partners_defaults(tmp_path) -> None:
    """An events table written before ``slot`` and ``partners`` reads with 0 and ``""``, in
    the schema's column order."""
    t, force, located, contacts = two_contacts(noisy=False)
    events = run_track(t, force, located, TrackParams(), contacts=contacts).events
    path = tmp_path / "events-dynamic.parquet"
    events.drop(columns=list(schema.EVENTS_CONTACT_COLUMNS)).to_parquet(path, index=False)
    read = schema.with_event_defaults(pd.read_parquet(path))
    assert list(read.columns) == list(schema.EVENTS_COLUMNS)
    assert read["slot"].tolist() == [0, 0] and read["partners"].tolist() == ["", ""]
    assert read["slot"].dtype == np.int64
    events.to_parquet(path, index=False)
    pd.testing.assert_frame_equal(pd.read_parquet(path), events)


def test_contacts_of_other_links_are_refused() -> None:
    t, force, located, contacts = two_contacts(noisy=False)
    with pytest.raises(PipelineError, match=r"contacts .* disagree"):
        run_track(t, force, located, TrackParams(),
                  contacts=replace(contacts, links=("x", *LINKS[1:])))


def test_bad_contact_tracking_parameters() -> None:
    with pytest.raises(PipelineError, match="separable_share"):
        TrackParams(separable_share=1.5)
    with pytest.raises(PipelineError, match="min_count_s"):
        TrackParams(min_count_s=-1.0)


def test_a_track_of_several_contacts_round_trips_through_the_cache_codec() -> None:
    """The slot arrays are cached and read back bit for bit."""
    import json

    from virtualskin.pipeline.cache import decode, encode
    from virtualskin.pipeline.stages.track import Track

    t, force, located, contacts = two_contacts(noisy=False)
    tracked = run_track(t, force, located, TrackParams(), contacts=contacts)
    frame, description = encode(tracked)
    back = decode(Track, frame, json.loads(json.dumps(description)))
    for name in ("count", "slot_link", "slot_force", "slot_point_world", "slot_point_link"):
        np.testing.assert_array_equal(getattr(back, name), getattr(tracked, name))
        assert getattr(back, name).dtype == getattr(tracked, name).dtype
    assert back.slots == 2
    assert back.events["partners"].tolist() == ["b", "a"]


def test_a_set_not_kept_at_a_sample_counts_as_the_worst_kept_there() -> None:
    """The evidence of the link sets of a run: χ² over the sample's best in nats; a set the
    stage did not keep at a sample fits it no better than the worst kept one."""
    from virtualskin.pipeline.stages.track import stretch_hypotheses

    n, p, k = 2, 2, 2
    links = np.array([[[0, 1], [2, 0]], [[1, 0], [0, 3]]])  # unordered sets, strongest first
    chi2 = np.array([[10.0, 30.0], [10.0, 16.0]])
    contacts = Contacts(LINKS, np.full(n, 2), np.ones(n, bool), np.full((n, k + 1), np.nan),
                        links, chi2, np.zeros((n, p, k, 3)), np.zeros((n, p, k, 3)),
                        np.zeros((n, p, k, 3)), np.array([[True, False], [True, True]]), 60.0)
    found = stretch_hypotheses(contacts, 0, n, 2, TrackParams())
    assert found is not None
    assert found.keys.tolist() == [[0, 1], [0, 2], [0, 3]]
    np.testing.assert_allclose(found.evidence, [[0.0, 10.0, 10.0], [0.0, 3.0, 3.0]])
    assert found.row.tolist() == [[0, 1, -1], [0, -1, 1]]
    assert found.path.tolist() == [0, 0]
    assert found.separable.tolist() == [1.0, 1.0]


def test_a_contact_alternating_between_two_near_equal_sets_is_ambiguous_throughout() -> None:
    """Over the overlap, (a, b) and (a, c) take turns fitting better by a χ² of 4 in blocks
    of 0.4 s: the path alternates, and every b or c event says "b or c" (none is a
    confident wrong link), while a stays confident."""
    rng = np.random.default_rng(23)
    n = int(6 * RATE)
    t = np.arange(n) / RATE
    force = np.zeros((n, 3))
    force[500:2000] += STRONG
    force[1000:2500] += WEAK
    single = np.full(n, -1, dtype=np.int64)
    single[500:1000], single[2000:2500] = 0, 1
    located = located_for(force, single, rng)
    blocks = [(slice(start, start + 200),
               [((0, 1), 10.0), ((0, 2), 14.0)] if (start // 200) % 2 else
               [((0, 2), 10.0), ((0, 1), 14.0)]) for start in range(1000, 2000, 200)]
    contacts = contacts_for(force, blocks, located)
    events = run_track(t, force, located, TrackParams(), contacts=contacts).events
    assert events["link"].iloc[0] == "a" and not events["ambiguous"].iloc[0]
    rest = events.iloc[1:]
    assert len(rest) >= 3 and set(rest["link"]) == {"b", "c"}  # the path alternates
    overlap = rest[rest["end"] < 3.9]  # the last one goes on alone, as b: confident
    assert len(overlap) >= 3
    assert overlap["ambiguous"].all()
    assert all({"b", "c"} <= set(s.split(";")) for s in overlap["link_set"])
