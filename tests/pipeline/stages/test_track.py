"""Tracking: hysteresis, evidence accumulated over a contact beats single-sample votes."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from virtualskin.data import schema
from virtualskin.errors import PipelineError
from virtualskin.pipeline.stages.locate import LocateResult
from virtualskin.pipeline.stages.track import (
    EventNoise,
    TrackParams,
    contact_hysteresis,
    effective_evidence,
    event_posterior,
    evidence_parts,
    link_evidence,
    link_posterior,
    run_track,
    viterbi_links,
)

RATE = 500.0


def _located(cost: np.ndarray, links: tuple[str, ...]) -> LocateResult:
    n, n_links = cost.shape
    point = np.zeros((n, n_links, 3))
    point[..., 0] = np.arange(n_links)  # each link's point is recognizable
    finite = np.where(np.isfinite(cost), cost, np.inf)
    order = np.argsort(finite, axis=1)
    best = np.where(np.isfinite(cost).any(axis=1), order[:, 0], -1)
    with np.errstate(invalid="ignore"):
        margin = finite[np.arange(n), order[:, 1]] - finite[np.arange(n), order[:, 0]]
    return LocateResult(links, cost, cost * 30.0, np.zeros_like(cost), np.ones_like(cost, bool),
                        point, point + 1.0, np.zeros_like(point), best.astype(np.int64),
                        order[:, 1].astype(np.int64), margin)


def test_hysteresis_thresholds_and_durations():
    params = TrackParams(on_threshold_n=8.0, off_threshold_n=5.0, min_on_s=0.05, min_off_s=0.1)
    t = np.arange(2000) / RATE
    magnitude = np.zeros_like(t)
    magnitude[500:1500] = 20.0
    magnitude[800:820] = 3.0  # a 40 ms dip below off: shorter than min_off, stays on
    magnitude[1700:1710] = 30.0  # a 20 ms spike: shorter than min_on, stays off
    magnitude[1200:1300] = 6.0  # between the thresholds: stays on
    contact = contact_hysteresis(t, magnitude, params)
    assert not contact[:500].any() and contact[500:1500].all()
    assert not contact[1500:].any()
    # start dated to the first sample above on, end to the first below off
    magnitude[1500:1560] = 4.0
    magnitude[1560:] = 6.0
    contact = contact_hysteresis(t, magnitude, params)
    assert contact[1499] and not contact[1500]


def test_evidence_beats_single_sample_votes():
    """Gaussian torque noise (σ = 0.3 N·m on 30 rows, the same for every hypothesis, as it
    is one δE): the true link (0) has no bias, each other a 0.15 N·m bias along its own row.
    Single-sample winners are mostly wrong; the tracked link is right throughout."""
    rng = np.random.default_rng(4)
    n, rows, links = 1000, 30, 6
    bias = np.zeros((links, rows))
    for k in range(1, links):
        bias[k, k] = 0.15
    noise = rng.normal(scale=0.3, size=(n, 1, rows))
    residual = np.linalg.norm(noise + bias, axis=2)
    votes = np.argmin(residual, axis=1)
    assert np.mean(votes == 0) < 0.2  # single-sample decisions are unreliable
    assert np.bincount(votes).argmax() != 0  # and so is their plurality
    no_gap = np.zeros_like(residual)
    evidence = link_evidence(residual, no_gap, np.full(links, 0.01), rows - 2, TrackParams())
    assert np.all(viterbi_links(evidence, TrackParams().switch_penalty) == 0)


def test_viterbi_equals_the_textbook_recursion():
    rng = np.random.default_rng(5)
    for trial in range(40):
        n, links = int(rng.integers(1, 80)), int(rng.integers(1, 6))
        evidence = np.round(rng.exponential(3.0, size=(n, links)))  # ties included
        penalty = float(rng.choice([0.0, 2.0, 10.0]))
        value, back = evidence[0].copy(), np.zeros((n, links), dtype=int)
        for i in range(1, n):  # min over every predecessor, the first on ties
            step = value[:, None] + penalty * (1 - np.eye(links))
            stay_wins = step[np.arange(links), np.arange(links)] <= step.min(axis=0)
            back[i] = np.where(stay_wins, np.arange(links), step.argmin(axis=0))
            value = step.min(axis=0) + evidence[i]
        path = np.empty(n, dtype=int)
        path[-1] = value.argmin()
        for i in range(n - 1, 0, -1):
            path[i - 1] = back[i, path[i]]
        found = viterbi_links(evidence, penalty)
        assert found.tolist() == path.tolist(), trial


def test_viterbi_follows_a_real_switch_and_ignores_nan():
    n = 1000
    residual = np.full((n, 3), 1.0)
    residual[:500, 1] = 0.0
    residual[500:, 2] = 0.0
    residual[100:150] = np.nan  # no location for a while: no evidence
    gap = np.zeros_like(residual)
    sigma_g = np.full(3, 0.01)
    evidence = link_evidence(residual, gap, sigma_g, 30, TrackParams())
    assert np.all(evidence[100:150] == 0.0)
    path = viterbi_links(evidence, TrackParams().switch_penalty)
    assert np.all(path[:500] == 1) and np.all(path[500:] == 2)
    # a switch needs evidence: a short blip of another link does not switch
    residual[700:702, 0] = 0.0
    residual[700:702, 2] = 1.0
    path = viterbi_links(link_evidence(residual, gap, sigma_g, 30, TrackParams()), 20.0)
    assert np.all(path[500:] == 2)


def test_gap_is_weighed_by_the_geometric_tolerance():
    """A link whose line misses its (approximate) surface by 2 cm but explains the torques
    beats one whose line hits but leaves a torque residual far above the noise."""
    n = 500
    e1 = np.stack([np.full(n, 0.03), np.full(n, 0.45)], axis=1)  # [N·m]
    gap = np.stack([np.full(n, 0.0225), np.zeros(n)], axis=1)  # [m]
    rng = np.random.default_rng(0)
    e1 = np.abs(e1 + rng.normal(scale=0.005, size=e1.shape))
    evidence = link_evidence(e1, gap, np.array([0.008, 0.008]), 30, TrackParams())
    assert np.all(viterbi_links(evidence, 20.0) == 0)
    # with an exact geometry model (tiny tolerance) the gap would decide the other way
    evidence = link_evidence(e1, gap, np.array([0.0002, 0.0002]), 30, TrackParams())
    assert np.all(viterbi_links(evidence, 20.0) == 1)


def test_events_table_and_outputs():
    n = 2000
    t = np.arange(n) / RATE
    force = np.zeros((n, 3))
    force[400:900, 2] = 25.0
    force[1200:1700, 0] = -15.0
    cost = np.full((n, 3), 0.05)
    cost[:1000, 1] = 0.001
    cost[1000:, 2] = 0.001
    cost[np.linalg.norm(force, axis=1) < 1.0] = np.nan
    tracked = run_track(t, force, _located(cost, ("a", "b", "c")), TrackParams())
    assert tracked.contact.sum() == 1000
    assert set(tracked.link[~tracked.contact]) == {-1}
    events = tracked.events
    assert list(events["link"]) == ["b", "c"]
    assert events["start"].tolist() == pytest.approx([400 / RATE, 1200 / RATE])
    assert events["end"].tolist() == pytest.approx([899 / RATE, 1699 / RATE])
    assert events["fz"].iloc[0] == pytest.approx(25.0)
    assert events["force_mean_n"].iloc[1] == pytest.approx(15.0)
    assert events["lx"].tolist() == pytest.approx([1.0, 2.0])
    assert events["px"].tolist() == pytest.approx([2.0, 3.0])
    assert events["samples"].tolist() == [500, 500]


def test_bad_parameters():
    with pytest.raises(PipelineError, match="on_threshold_n ≥ off_threshold_n"):
        TrackParams(on_threshold_n=2.0, off_threshold_n=5.0)
    with pytest.raises(PipelineError, match="noise_floor_nm"):
        TrackParams(noise_floor_nm=0.0)


def _standing(robot, n: int) -> np.ndarray:
    from virtualskin.pipeline.stages.observability import observability_poses

    return np.repeat(observability_poses(robot, 1), n, axis=0)


@pytest.mark.parametrize("link, stance, flagged", [
    ("torso_link", "left_foot+right_foot", False),  # observable without foot F/T
    ("left_elbow_link", "left_foot+right_foot", False),
    ("pelvis", "left_foot+right_foot", True),  # explains every leg contact: never confident
    ("left_knee_link", "left_foot+right_foot", True),
    # its foot lifted, the left leg is observable again, but a left-leg wrench with the right
    # foot's can still explain a contact on the right ankle pitch link, which is not
    ("left_knee_link", "right_foot", True),
    ("left_elbow_link", "right_foot", False),
    ("", "left_foot+right_foot", False),  # no link: nothing to flag
])
def test_events_are_flagged_by_observability(link: str, stance: str, flagged: bool) -> None:
    import pandas as pd

    from virtualskin.models.robot import RobotModel
    from virtualskin.pipeline.stages.observability import confusable
    from virtualskin.pipeline.stages.track import flag_observability

    robot = RobotModel.load("g1-stock")
    t = np.arange(50) / RATE
    q = _standing(robot, len(t))
    events = pd.DataFrame({"start": [0.01], "end": [0.08], "link": [link], "stance": [stance],
                           "unobservable": [False], "candidates": [""]})
    out = flag_observability(events, robot, t, q)
    assert bool(out["unobservable"].iloc[0]) is flagged
    candidates = out["candidates"].iloc[0].split(";") if flagged else []
    if flagged:  # the event's link first, then links the data cannot tell from it
        expected = {h for h in confusable(robot, stance, q[:1])[link] if h}
        assert candidates[0] == link and set(candidates[1:]) <= expected - {link}
        rival = "right_ankle_pitch_link" if stance == "right_foot" else "right_hip_pitch_link"
        assert rival in candidates  # double support: the collinear hip-pitch axes
    # the same link on the robot with foot F/T: never flagged
    g1_events = flag_observability(events, RobotModel.load("g1"), t, q)
    assert not g1_events["unobservable"].any()


# =========================================================================== link posterior
def _two_links(y: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``e1 (n, 2)``: the distance of each sample ``y (n, d)`` to each link's prediction."""
    return np.stack([np.linalg.norm(y - a, axis=1), np.linalg.norm(y - b, axis=1)], axis=1)


def test_posterior_is_the_gaussian_likelihood_ratio_for_independent_samples() -> None:
    """Two links predicting ``a`` and ``b`` in 4 torque rows, white noise of known σ: the
    posterior of ``a`` is the exact likelihood ratio of the two Gaussian models (scipy)."""
    from scipy.stats import multivariate_normal

    rng = np.random.default_rng(11)
    sigma, n = 0.2, 300
    a, b = np.array([0.0, 0.0, 0.0, 0.0]), np.array([0.02, -0.01, 0.0, 0.015])
    params = TrackParams(bias_ratio=0.0, max_evidence=1e9)
    for truth in (a, b):
        y = truth + rng.normal(scale=sigma, size=(n, 4))
        torque, geometry = evidence_parts(_two_links(y, a, b), np.zeros((n, 2)),
                                          np.full(2, 0.01), 4, params, variance=sigma**2)
        posterior = link_posterior(torque, geometry, effective_evidence(float(n), 0.0))
        log_a = multivariate_normal(a, sigma**2 * np.eye(4)).logpdf(y).sum()
        log_b = multivariate_normal(b, sigma**2 * np.eye(4)).logpdf(y).sum()
        exact = 1.0 / (1.0 + np.exp(log_b - log_a))
        assert posterior[0] == pytest.approx(exact, rel=1e-9, abs=1e-12)
        assert posterior.sum() == pytest.approx(1.0)
        assert 0.02 < exact < 0.98 or truth is b  # a case that is not trivially decided


def _ar1(rng: np.random.Generator, shape: tuple[int, ...], rho: float) -> np.ndarray:
    """Unit-variance AR(1) noise along axis 1 of ``shape``."""
    out = rng.normal(size=shape)
    scale = np.sqrt(1.0 - rho**2)
    for i in range(1, shape[1]):
        out[:, i] = rho * out[:, i - 1] + scale * out[:, i]
    return out


def _reliability(stated: np.ndarray, right: np.ndarray, edges: tuple[float, ...]
                 ) -> list[tuple[int, float, float]]:
    out = []
    for low, high in itertools.pairwise(edges):
        inside = (stated >= low) & (stated < high)
        out.append((int(inside.sum()), float(right[inside].mean()),
                    float(stated[inside].mean())))
    return out


def test_effective_samples_calibrate_the_posterior_of_correlated_noise() -> None:
    """AR(1) noise (ρ = 0.9: correlation time (1 + ρ)/(1 − ρ) = 19 samples) on 3 rows,
    two links 0.02–0.6 σ apart, the truth drawn at random: with the noise's correlation time
    the stated probability of the chosen link matches its Monte-Carlo frequency of being
    right in every bin; counting the samples as independent it is overconfident."""
    rng = np.random.default_rng(12)
    trials, n, rho = 2000, 400, 0.9
    tau = (1.0 + rho) / (1.0 - rho)
    distance = rng.uniform(0.02, 0.6, size=trials)
    truth = rng.integers(0, 2, size=trials)
    noise = _ar1(rng, (trials, n, 3), rho)
    params = TrackParams(bias_ratio=0.0, max_evidence=1e9)
    stated = {1.0: np.empty(trials), tau: np.empty(trials)}
    right = {1.0: np.empty(trials, bool), tau: np.empty(trials, bool)}
    for i in range(trials):
        a, b = np.zeros(3), np.array([distance[i], 0.0, 0.0])
        y = (a if truth[i] == 0 else b) + noise[i]
        evidence = evidence_parts(_two_links(y, a, b), np.zeros((n, 2)), np.full(2, 0.01), 3,
                                  params, variance=1.0)
        for correlation in stated:
            noise_model = EventNoise(np.ones((n, 1), bool), ("foot",), np.ones(n),
                                     np.zeros(n), correlation)
            posterior = event_posterior(evidence, noise_model, slice(0, n), params)
            stated[correlation][i] = posterior.max()
            right[correlation][i] = int(np.argmax(posterior)) == truth[i]
    edges = (0.5, 0.7, 0.9, 1.01)
    for count, fraction, mean in _reliability(stated[tau], right[tau], edges):
        assert count >= 300
        assert abs(fraction - mean) < 0.05, (count, fraction, mean)
    naive = _reliability(stated[1.0], right[1.0], edges)
    assert max(mean - fraction for count, fraction, mean in naive if count >= 50) > 0.15


def test_the_bias_share_caps_what_an_event_counts() -> None:
    """``n_eff / (1 + n_eff · bias)``: a mean's variance σ²/n_eff + bias·σ² (a bias does
    not average), so an event counts at most 1/bias samples, however long."""
    assert effective_evidence(100.0, 0.0) == pytest.approx(100.0)
    assert effective_evidence(100.0, 0.25) == pytest.approx(100.0 / 26.0)
    assert effective_evidence(1e9, 0.25) == pytest.approx(4.0, rel=1e-6)
    assert effective_evidence(0.0, 0.25) == 0.0
    band = EventNoise(np.ones((4, 1), bool), ("foot",), np.full(4, 1.0), np.full(4, 1.0), 2.0)
    assert band.bias_share(slice(0, 4)) == pytest.approx(0.5)
    assert band.effective_samples(4) == pytest.approx(2.0)
    assert band.effective_samples(1) == pytest.approx(1.0)


def test_events_carry_posterior_runner_up_and_link_set() -> None:
    """A clear event names its link alone; one whose two best links explain the data
    equally says "A or B"; a contact without a location has no posterior."""
    n = 3000
    t = np.arange(n) / RATE
    force = np.zeros((n, 3))
    force[200:900, 2] = 20.0
    force[1200:1900, 2] = 20.0
    force[2200:2900, 2] = 20.0
    rng = np.random.default_rng(3)
    cost = np.abs(rng.normal(0.05, 0.002, size=(n, 3)))
    cost[200:900, 0] = np.abs(rng.normal(0.001, 0.0003, size=700))  # clearly a
    cost[1200:1900, 1:] = np.abs(rng.normal(0.01, 0.002, size=(700, 2)))  # b or c
    cost[2200:2900] = np.nan  # in contact, never located
    cost[np.linalg.norm(force, axis=1) < 1.0] = np.nan
    params = TrackParams(confidence=0.8)
    events = run_track(t, force, _located(cost, ("a", "b", "c")), params).events
    clear, tied, none = (events.iloc[i] for i in range(3))
    assert clear["link"] == "a" and clear["link_probability"] > 0.99
    assert not clear["ambiguous"] and clear["link_set"] == "a"
    assert clear["runner_up"] in ("b", "c") and clear["runner_up_probability"] < 0.01
    assert tied["link"] in ("b", "c") and tied["ambiguous"]
    assert 0.3 < tied["link_probability"] < 0.8
    assert tied["runner_up"] == ({"b", "c"} - {tied["link"]}).pop()
    assert tied["link_set"] == f"{tied['link']};{tied['runner_up']}"
    assert (tied["link_probability"] + tied["runner_up_probability"]
            == pytest.approx(1.0, abs=1e-3))
    assert none["link"] == "" and np.isnan(none["link_probability"])
    assert none["runner_up"] == "" and none["link_set"] == "" and not none["ambiguous"]
    assert list(events.columns) == list(schema.EVENTS_COLUMNS)
    assert events["ambiguous"].dtype == bool
    assert events["link_probability"].dtype == float


def test_events_posterior_columns_round_trip(tmp_path) -> None:
    """Written and read back, the posterior columns keep their values and types; a table
    written before them reads with the defaults (``schema.with_event_defaults``)."""
    import pandas as pd

    n = 1000
    t = np.arange(n) / RATE
    force = np.zeros((n, 3))
    force[100:900, 0] = 12.0
    cost = np.full((n, 2), 0.05)
    cost[:, 1] = 0.001
    cost[np.linalg.norm(force, axis=1) < 1.0] = np.nan
    events = run_track(t, force, _located(cost, ("a", "b")), TrackParams()).events
    path = tmp_path / "events-dynamic.parquet"
    events.to_parquet(path, index=False)
    back = pd.read_parquet(path)
    pd.testing.assert_frame_equal(back, events)
    old = back.drop(columns=list(schema.EVENTS_POSTERIOR_COLUMNS))
    old.to_parquet(path, index=False)
    read = schema.with_event_defaults(pd.read_parquet(path))
    assert list(read.columns) == list(schema.EVENTS_COLUMNS)
    assert np.isnan(read["link_probability"].iloc[0]) and not read["ambiguous"].iloc[0]
    assert read["link_set"].iloc[0] == "b" and read["runner_up"].iloc[0] == ""
    assert schema.with_event_defaults(events) is events


def test_bad_posterior_parameters() -> None:
    with pytest.raises(PipelineError, match="confidence must be in"):
        TrackParams(confidence=0.0)
    with pytest.raises(PipelineError, match="bias_ratio"):
        TrackParams(bias_ratio=-0.1)


def test_estimate_warns_of_an_ambiguous_event() -> None:
    """``estimate``'s warnings name an "A or B" event with its probability and its set."""
    import pandas as pd

    from virtualskin.pipeline.estimate import fit_warnings

    n = 100
    table = pd.DataFrame({"t": np.arange(n) * 0.01, "fx": 20.0, "fy": 0.0, "fz": 0.0,
                          "mx": 0.0, "my": 0.0, "mz": 0.0, "contact": True, "link": "a",
                          "margin": 0.05, "link_raw": "a", "runner_up": "b"})
    events = pd.DataFrame({"start": [0.0], "end": [0.99], "link": ["a"],
                           "link_probability": [0.55], "ambiguous": [True],
                           "link_set": ["a;b"]})
    (warning,) = fit_warnings(table, events)
    assert "ambiguous" in warning and "0.55" in warning and "'a' or 'b'" in warning
    assert fit_warnings(table, events.assign(ambiguous=False, link_set="a")) == []


def test_the_geometric_misfit_counts_once() -> None:
    """The surface model's misfit is the same over an event (a bias): it enters the
    posterior once, however many samples, while the torque evidence grows with them up to
    the bias cap; ``link_evidence`` is the parts' sum, relative to the sample's best."""
    rng = np.random.default_rng(8)
    n = 2000
    e1 = np.abs(rng.normal(0.3, 0.02, size=(n, 2)))
    gap = np.stack([np.full(n, 0.004), np.zeros(n)], axis=1)  # [m] link 0 misses by 4 mm
    sigma_g = np.full(2, 0.004)
    params = TrackParams(bias_ratio=0.0, max_evidence=1e9)
    torque, geometry = evidence_parts(e1, gap, sigma_g, 30, params)
    assert geometry[:, 0] == pytest.approx(0.5) and np.all(geometry[:, 1] == 0.0)
    for weight in (1.0, 10.0, 1000.0):  # the torque evidence tied on average
        posterior = link_posterior(np.zeros_like(torque), geometry, weight)
        assert posterior[1] == pytest.approx(1.0 / (1.0 + np.exp(-0.5)))
    total = torque + geometry
    assert np.allclose(link_evidence(e1, gap, sigma_g, 30, params),
                       total - total.min(axis=1, keepdims=True))
