"""track's compiled evidence and posterior means against their numpy references, bit for bit."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from tests.pipeline.stages.test_track_contacts import two_contacts
from virtualskin.pipeline.stages.locate import LocateResult
from virtualskin.pipeline.stages.track import (
    EventNoise,
    Track,
    TrackParams,
    count_evidence,
    event_posterior,
    evidence_parts,
    link_evidence,
    nan_column_means,
    run_track,
    span_values,
    stretch_evidence,
)

RATE = 500.0


def _residuals(rng: np.random.Generator, n: int, n_links: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``e1``, ``gap``, ``spread`` (n, L) with the holes locate leaves: unlocated rows and
    links (NaN), a few infinities, exact zeros."""
    e1 = np.abs(rng.normal(1.0, 0.5, size=(n, n_links))) * rng.uniform(0.1, 3.0, size=(n, 1))
    gap = np.where(rng.random((n, n_links)) < 0.6, 0.0,
                   np.abs(rng.normal(0.0, 0.02, size=(n, n_links))))
    spread = np.abs(rng.normal(0.01, 0.005, size=(n, n_links)))
    e1[rng.random((n, n_links)) < 0.05] = np.nan  # a link not located
    e1[rng.random(n) < 0.1] = np.nan  # a sample not located
    e1[rng.random((n, n_links)) < 0.01] = np.inf
    gap[rng.random((n, n_links)) < 0.03] = np.nan
    gap[rng.random((n, n_links)) < 0.01] = np.inf
    spread[rng.random((n, n_links)) < 0.03] = np.nan
    e1[0, 0] = 0.0
    return e1, gap, spread


@pytest.mark.parametrize("with_spread", [True, False])
def test_stretch_evidence_is_link_evidence_and_evidence_parts(with_spread: bool) -> None:
    """The same bits as the two numpy functions, from the same σ², NaN and inf included (a
    zero geometric tolerance makes 0/0 and x/0 rows too)."""
    rng = np.random.default_rng(5)
    params = TrackParams()
    e1, gap, spread = _residuals(rng, 400, 7)
    sigma = np.array([0.01, 0.02, 0.0, 0.01, 0.005, 0.01, 0.03])
    spread_in = spread if with_spread else None
    parts = (np.full(e1.shape, -1.0), np.full(e1.shape, -1.0))
    evidence = stretch_evidence(e1, gap, sigma, 20, params, spread_in, parts)
    assert evidence is not None
    with np.errstate(all="ignore"):  # the reference's own 0/0, x/0 and overflow
        reference = link_evidence(e1, gap, sigma, 20, params, spread_in)
        torque, geometry = evidence_parts(e1, gap, sigma, 20, params, spread_in)
    np.testing.assert_array_equal(evidence, reference)
    np.testing.assert_array_equal(parts[0], torque)
    np.testing.assert_array_equal(parts[1], geometry)
    nothing = np.full((5, 7), np.nan)
    assert stretch_evidence(nothing, nothing, sigma, 20, params) is None


def test_event_posterior_compiled_means_equal_numpy() -> None:
    """The compiled sums over the located rows give numpy's means bit for bit, with and
    without a noise model; no located row: NaN."""
    rng = np.random.default_rng(6)
    params = TrackParams()
    e1, gap, spread = _residuals(rng, 600, 5)
    sigma = np.full(5, 0.01)
    parts = (np.full(e1.shape, np.nan), np.full(e1.shape, np.nan))
    stretch_evidence(e1, gap, sigma, 20, params, spread, parts)
    n = len(e1)
    noise = EventNoise(np.ones((n, 1), bool), ("foot",), rng.uniform(0.5, 1.0, n),
                       rng.uniform(0.0, 0.5, n), 3.0)
    for model in (None, noise):
        for part in (slice(0, n), slice(17, 230), slice(3, 4)):
            fast = event_posterior(parts, model, part, params)
            np.testing.assert_array_equal(fast, event_posterior(parts, model, part, params,
                                                                reference=True))
    empty = (np.full((4, 5), np.nan), np.full((4, 5), np.nan))
    assert np.isnan(event_posterior(empty, None, slice(0, 4), params)).all()
    memo: dict[tuple[int, int], np.ndarray] = {}  # found once per span, then looked up
    first = event_posterior(parts, noise, slice(17, 230), params, memo=memo)
    assert set(memo) == {(17, 230)}
    np.testing.assert_array_equal(first, event_posterior(parts, noise, slice(17, 230), params))
    np.testing.assert_array_equal(event_posterior(parts, noise, slice(17, 230), params,
                                                  memo=memo), first)


def _single_contact(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, LocateResult]:
    """A 3 s push whose best link changes half-way (a slide from link 1 to link 2), noisy."""
    n, n_links = int(3 * RATE), 5
    t = np.arange(n) / RATE
    force = np.zeros((n, 3))
    force[200:1300] = [0.0, 0.0, 25.0]
    e1 = np.abs(rng.normal(1.0, 0.3, size=(n, n_links)))
    e1[200:750, 1] *= 0.3
    e1[750:1300, 2] *= 0.3
    e1[np.linalg.norm(force, axis=1) < 1.0] = np.nan
    gap = np.where(rng.random((n, n_links)) < 0.7, 0.0, np.abs(rng.normal(0, 0.01, (n, n_links))))
    cost = e1 / 25.0 + gap
    point = rng.normal(size=(n, n_links, 3))
    finite = np.where(np.isfinite(cost), cost, np.inf)
    order = np.argsort(finite, axis=1)
    best = np.where(np.isfinite(cost).any(axis=1), order[:, 0], -1).astype(np.int64)
    with np.errstate(invalid="ignore"):  # inf − inf where not located
        margin = np.take_along_axis(finite, order[:, 1:2], 1)[:, 0] - finite.min(axis=1)
    links = tuple("abcde")
    located = LocateResult(links, cost, e1, gap, gap == 0.0, point, point + 1.0,
                           np.zeros_like(point), best, order[:, 1].astype(np.int64), margin,
                           dof=20, spread=np.abs(rng.normal(0.01, 0.004, (n, n_links))),
                           geometry_sigma=np.full(n_links, 0.01))
    return t, force, located


def _same_track(fast: Track, reference: Track) -> None:
    for name in ("contact", "link", "count", "slot_link", "slot_force", "slot_point_world",
                 "slot_point_link"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(reference, name))
    pd.testing.assert_frame_equal(fast.events, reference.events, check_exact=True)


def test_run_track_compiled_equals_reference() -> None:
    """The whole stage, default against ``reference=True``: the same flags, links, slots
    and events, bit for bit: a sliding single contact (with a noise model) and two
    overlapping contacts."""
    t, force, located = _single_contact(np.random.default_rng(8))
    n = len(t)
    noise = EventNoise(np.ones((n, 1), bool), ("foot",), np.full(n, 0.3), np.full(n, 0.1), 4.0)
    for model in (None, noise):
        fast = run_track(t, force, located, TrackParams(), model)
        assert len(fast.events) >= 1
        _same_track(fast, run_track(t, force, located, TrackParams(), model, reference=True))
    t, force, located, contacts = two_contacts()
    _same_track(run_track(t, force, located, TrackParams(), contacts=contacts),
                run_track(t, force, located, TrackParams(), contacts=contacts, reference=True))


def test_span_values_and_nan_column_means_equal_numpy() -> None:
    """A span's values as the fancy gather gives them (one column: a view; several:
    gathered); the compiled column means as ``np.nanmean`` bit for bit (NaN skipped, inf
    kept, NaN where nothing is finite)."""
    rng = np.random.default_rng(9)
    values = rng.normal(size=(50, 3, 3))
    for column in (np.full(20, 2), rng.integers(0, 3, 20)):
        np.testing.assert_array_equal(span_values(values, 10, 30, column),
                                      values[np.arange(10, 30), column])
    points = rng.normal(size=(300, 4, 3)) * 10.0
    points[rng.random((300, 4, 3)) < 0.2] = np.nan
    points[5, 1, 0] = np.inf
    for k in range(4):
        with np.errstate(all="ignore"):
            np.testing.assert_array_equal(nan_column_means(points[:, k]),
                                          np.nanmean(points[:, k], axis=0))
    assert np.isnan(nan_column_means(np.full((6, 3), np.nan))).all()


def test_count_evidence_compiled_equals_reference() -> None:
    """Tested, untested and unlocated samples, χ² missing (NaN, inf) for some counts."""
    _, _, _, contacts = two_contacts()
    chi2 = contacts.chi2.copy()
    rng = np.random.default_rng(10)
    chi2[rng.random(chi2.shape) < 0.05] = np.nan
    chi2[rng.random(chi2.shape) < 0.02] = np.inf
    holed = replace(contacts, chi2=chi2)
    for found in (contacts, holed):
        for part in (slice(0, len(found)), slice(900, 1300)):
            np.testing.assert_array_equal(count_evidence(found, part, TrackParams()),
                                          count_evidence(found, part, TrackParams(),
                                                         reference=True))
