"""The estimates table of several contacts: ``contacts`` and ``c<k>.*`` columns, single pushes unchanged.

Hand-built locate and contacts arrays (``tests.pipeline.stages.test_track_contacts``), no
simulation.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from tests.pipeline.stages.test_track_contacts import (
    LINKS,
    RATE,
    STRONG,
    WEAK,
    contacts_for,
    located_for,
    point_of,
    two_contacts,
)
from virtualskin.data import schema
from virtualskin.pipeline.estimate import estimates_table, fit_warnings
from virtualskin.pipeline.stages.track import TrackParams, run_track


def test_two_contacts_fill_their_slots_and_the_old_columns_name_the_lowest() -> None:
    """The columns are ``estimates_columns(2)``; ``c0`` the stronger contact, ``c1`` the
    weaker, each with its own force and point; ``fx fy fz`` the total; ``link`` and ``px py
    pz`` the lowest occupied slot's; moment and ``cost_link`` NaN where several."""
    t, force, located, contacts = two_contacts()
    tracked = run_track(t, force, located, TrackParams(), contacts=contacts)
    table = estimates_table(t, force, located, tracked)
    assert list(table.columns) == list(schema.estimates_columns(2))
    assert schema.contact_slots(table.columns) == 2
    both, alone_a, alone_b = slice(1100, 1900), slice(600, 900), slice(2100, 2400)
    assert table[schema.CONTACT_COUNT].dtype == np.int64
    assert set(table[schema.CONTACT_COUNT][both]) == {2}
    assert set(table[schema.CONTACT_COUNT][alone_a]) == {1}
    assert set(table[schema.CONTACT_COUNT][:400]) == {0}
    c0, c1 = (list(schema.contact_columns(k)) for k in (0, 1))
    assert set(table[c0[0]][both]) == {"a"} and set(table[c1[0]][both]) == {"b"}
    np.testing.assert_allclose(table[c0[1:4]][both].to_numpy(), np.tile(STRONG, (800, 1)))
    np.testing.assert_allclose(table[c1[1:4]][both].to_numpy(), np.tile(WEAK, (800, 1)))
    np.testing.assert_allclose(table[c1[4:]][both].to_numpy(), np.tile(point_of(1), (800, 1)))
    np.testing.assert_allclose(table[["fx", "fy", "fz"]][both].to_numpy(),
                               np.tile(STRONG + WEAK, (800, 1)))
    assert set(table["link"][both]) == {"a"} and set(table["link"][alone_b]) == {"b"}
    np.testing.assert_allclose(table[["px", "py", "pz"]][both].to_numpy(),
                               np.tile(point_of(0), (800, 1)))
    assert table[["mx", "my", "mz", "cost_link"]][both].isna().all().all()
    # b alone keeps slot 1; c0 is empty there
    assert set(table[c0[0]][alone_b]) == {""} and set(table[c1[0]][alone_b]) == {"b"}
    assert table[c0[1:]][alone_b].isna().all().all()
    np.testing.assert_allclose(table[c1[1:4]][alone_b].to_numpy(), force[alone_b])
    np.testing.assert_allclose(table[["mx", "my", "mz"]][alone_b].to_numpy(),
                               located.moment_world[2100:2400, 1])


def test_a_single_push_keeps_its_single_contact_table() -> None:
    """A single push (the per-sample count says 2 on 2 % of its samples) has one slot, and
    its table equals the one without the contacts stage; the old columns are locate's values
    of the tracked link and ``c0`` repeats them with the total force."""
    rng = np.random.default_rng(11)
    n = int(3 * RATE)
    t = np.arange(n) / RATE
    force = np.zeros((n, 3))
    force[400:1200] = STRONG
    single = np.full(n, -1, dtype=np.int64)
    single[400:1200] = 3
    located = located_for(force, single, rng)
    flips = {"to_two": rng.choice(np.arange(400, 1200), size=16, replace=False)}
    contacts = contacts_for(force, [], located, flips)
    params = TrackParams()
    table = estimates_table(t, force, located,
                            run_track(t, force, located, params, contacts=contacts))
    alone = estimates_table(t, force, located, run_track(t, force, located, params))
    assert list(table.columns) == list(schema.estimates_columns(1))
    pd.testing.assert_frame_equal(table, alone)
    on = table["contact"].to_numpy()
    rows = np.flatnonzero(on)
    assert set(table["link"][on]) == {"d"} and set(table[schema.CONTACT_COUNT][on]) == {1}
    np.testing.assert_array_equal(table[["px", "py", "pz"]].to_numpy()[rows],
                                  located.point_world[rows, 3])
    np.testing.assert_array_equal(table[["lx", "ly", "lz"]].to_numpy()[rows],
                                  located.point_link[rows, 3])
    np.testing.assert_array_equal(table[["mx", "my", "mz"]].to_numpy()[rows],
                                  located.moment_world[rows, 3])
    np.testing.assert_array_equal(table["cost_link"].to_numpy()[rows], located.cost[rows, 3])
    c0 = list(schema.contact_columns(0))
    assert (table[c0[0]] == table["link"]).all()
    np.testing.assert_array_equal(table[c0[1:4]].to_numpy()[rows], force[rows])
    np.testing.assert_array_equal(table[c0[4:]].to_numpy(), table[["px", "py", "pz"]].to_numpy())
    assert table[schema.CONTACT_COUNT][~on].eq(0).all()
    assert LINKS[3] == "d"


def _table(count: np.ndarray, moment: np.ndarray) -> pd.DataFrame:
    n = len(count)
    return pd.DataFrame({"t": np.arange(n) * 0.01, "fx": 20.0, "fy": 0.0, "fz": 0.0,
                         "mx": moment, "my": 0.0, "mz": 0.0, "contact": True, "link": "a",
                         "margin": 0.05, "link_raw": "a", "runner_up": "b",
                         schema.CONTACT_COUNT: count})


def test_the_residual_moment_warning_counts_single_contact_samples_only() -> None:
    """Two contacts leave a large single-force moment: it does not warn; the same moment on
    samples of one contact does."""
    count = np.r_[np.full(30, 1), np.full(70, 2)]
    moment = np.r_[np.full(30, 0.1), np.full(70, 5.0)]  # [N·m]: 0.5 cm, then 25 cm at 20 N
    events = pd.DataFrame({"start": [0.0], "end": [0.99], "link": ["a"], "ambiguous": [False],
                           "link_set": ["a"], "partners": [""]})
    assert fit_warnings(_table(count, moment), events) == []
    (warning,) = fit_warnings(_table(np.full(100, 1), moment), events)
    assert "large residual moment" in warning


def test_an_ambiguous_pair_warns_with_its_partner() -> None:
    """An event ambiguous among several contacts names its partner and the alternatives;
    a confident event with partners does not warn (the single fit's margin is no measure)."""
    table = _table(np.full(100, 2), np.full(100, np.nan)).assign(margin=0.0001)
    events = pd.DataFrame({"start": [0.0, 0.0], "end": [0.99, 0.99], "link": ["a", "b"],
                           "link_probability": [0.99, 0.5], "ambiguous": [False, True],
                           "link_set": ["a", "b;c"], "partners": ["b", "a"]})
    (warning,) = fit_warnings(table, events)
    assert "'b', with 'a', is ambiguous" in warning and "'b' or 'c'" in warning
