"""Payload events: a long, steady force along gravity is a carried load, a push is a contact."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from virtualskin.data import schema
from virtualskin.data.sim.scenarios import BUILTINS, builtin_scenario
from virtualskin.errors import PipelineError
from virtualskin.pipeline.estimate import estimates_table
from virtualskin.pipeline.stages.locate import LocateResult
from virtualskin.pipeline.stages.track import PAYLOAD_MIN_S, TrackParams, payload_runs, run_track

RATE = 100.0
LINKS = ("torso_link", "pelvis", "left_elbow_link")
G = 9.81


def _located(n: int) -> LocateResult:
    """Every sample located, the torso (link 0) the best by a clear margin."""
    cost = np.tile(np.array([0.001, 0.05, 0.08]), (n, 1))
    point = np.zeros((n, len(LINKS), 3))
    point[..., 0] = np.arange(len(LINKS))
    best = np.zeros(n, dtype=np.int64)
    return LocateResult(LINKS, cost, cost * 30.0, np.zeros_like(cost), np.ones_like(cost, bool),
                        point, point + 1.0, np.zeros_like(point), best, best + 1,
                        cost[:, 1] - cost[:, 0])


def _ramped(t: np.ndarray, start: float, ramp: float, hold: float) -> np.ndarray:
    """0 → 1 → 0 with cosine ramps of ``ramp`` [s] around ``hold`` [s] at full scale."""
    s = np.zeros_like(t)
    up = (t >= start) & (t < start + ramp)
    s[up] = 0.5 - 0.5 * np.cos(np.pi * (t[up] - start) / ramp)
    s[(t >= start + ramp) & (t <= start + ramp + hold)] = 1.0
    end = start + 2 * ramp + hold
    down = (t > start + ramp + hold) & (t < end)
    s[down] = 0.5 - 0.5 * np.cos(np.pi * (end - t[down]) / ramp)
    return s


def _log(duration: float = 24.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A 25 N push (the built-in's 0.8 s ramps, 2 s hold) at 1 s, then a 3 kg payload attached
    at 6 s (0.5 s ramp) and detached at 20 s, its weight varying by ±15 % as the robot moves
    (a torso's vertical acceleration of ±1.5 m/s²) and sideways by ±4 N; 1 N noise."""
    t = np.arange(0.0, duration, 1.0 / RATE)
    rng = np.random.default_rng(seed)
    force = rng.normal(0.0, 1.0, (len(t), 3))
    force += 25.0 * _ramped(t, 1.0, 0.8, 2.0)[:, None] * np.array([0.6, 0.0, 0.8])
    present = _ramped(t, 5.75, 0.5, 13.5)
    inertial = 1.0 + 0.15 * np.sin(2 * np.pi * 0.4 * t)
    force[:, 2] -= 3.0 * G * present * inertial
    force[:, 0] += 4.0 * present * np.sin(2 * np.pi * 0.3 * t)
    return t, force


def test_a_carried_load_is_a_payload_event_and_a_push_stays_a_contact():
    t, force = _log()
    located = _located(len(t))
    tracked = run_track(t, force, located, TrackParams())
    events = tracked.events
    assert list(events.columns) == list(schema.EVENTS_COLUMNS)
    assert list(events["kind"]) == ["contact", "payload"]
    push, payload = events.iloc[0], events.iloc[1]
    assert push["link"] == payload["link"] == "torso_link"
    assert 1.0 < push["start"] < 1.5 and 3.8 < push["end"] < 4.6
    assert 5.7 < payload["start"] < 6.1 and 19.9 < payload["end"] < 20.3
    assert payload["fz"] == pytest.approx(-3.0 * G, rel=0.03)
    # the estimates: the payload's samples are no contact, its force is kept
    table = estimates_table(t, force, located, tracked)
    inside = (t >= payload["start"]) & (t <= payload["end"])
    on_push = (t >= push["start"]) & (t <= push["end"])
    assert not table["contact"][inside].any() and (table["link"][inside] == "").all()
    assert (table["c0.link"][inside] == "").all() and (table["contacts"][inside] == 0).all()
    np.testing.assert_array_equal(table[["fx", "fy", "fz"]].to_numpy(), force)
    assert table["contact"][on_push].all() and (table["link"][on_push] == "torso_link").all()
    assert (table["c0.link"][on_push] == "torso_link").all()


def test_payload_events_are_not_warned_of_as_ambiguous_contacts():
    """An ambiguous event is warned of when it is a contact, not when it is a payload (it
    names no contact: the warnings of the box-in-hands log were eleven such)."""
    from virtualskin.pipeline.estimate import fit_warnings

    t, force = _log()
    tracked = run_track(t, force, _located(len(t)), TrackParams())
    table = estimates_table(t, force, _located(len(t)), tracked)
    doubtful = tracked.events.assign(ambiguous=True, link_set="torso_link;pelvis",
                                     link_probability=0.5)
    warned = fit_warnings(table, doubtful)
    assert len(warned) == 1 and warned[0].startswith("event 1.")  # the push (1.3-4.4 s) alone
    assert len(fit_warnings(table, doubtful.assign(kind="contact"))) == 2


def _payload_share(t: np.ndarray, force: np.ndarray, params: TrackParams) -> float:
    contact = np.linalg.norm(force, axis=1) > 8.0
    return float(payload_runs(t, force, contact, params)[contact].mean())


@pytest.mark.parametrize("change", ["tilted", "unsteady", "short", "upward"])
def test_each_payload_criterion_can_refuse(change):
    """The payload of ``_log`` passes; changed so that one criterion fails, it is a contact."""
    t, force = _log()
    params = TrackParams()
    assert _payload_share(t, force, params) > 0.7  # the payload's run (the push's is not)
    loaded = t >= 5.0
    weight = -force[loaded, 2]
    if change == "tilted":  # 40° off gravity
        force[loaded, 0] += weight * np.tan(np.radians(40.0))
    elif change == "unsteady":  # ±80 %: a person leaning in and out
        force[loaded, 2] *= 1.0 + 0.8 * np.sin(2 * np.pi * 0.4 * t[loaded]) / 1.15
    elif change == "short":
        params = TrackParams(payload_min_s=15.0)
    else:
        force[loaded, 2] *= -1.0
    assert _payload_share(t, force, params) == 0.0


def test_the_longest_built_in_push_pressing_down_is_a_contact():
    """A push straight down with the longest ramps and hold of the built-in scenarios (3 s
    holds): too short for a payload, so the golden and campaign estimates keep it."""
    t = np.arange(0.0, 8.0, 1.0 / RATE)
    force = np.zeros((len(t), 3))
    force[:, 2] = -25.0 * _ramped(t, 1.0, 0.8, 3.0)
    tracked = run_track(t, force, _located(len(t)), TrackParams())
    assert list(tracked.events["kind"]) == ["contact"]
    assert tracked.contact.sum() > 3.5 * RATE


def test_no_built_in_force_lasts_a_payload(g1):
    """Every force episode of every built-in scenario (sweeps expanded) ends before it could
    be a payload (``PAYLOAD_MIN_S``)."""
    longest = 0.0
    for name in BUILTINS:
        scenario = builtin_scenario(name).expand(g1)
        for episode in scenario.episodes:
            longest = max(longest, episode.end - episode.start)
    assert 4.0 < longest < PAYLOAD_MIN_S


def test_old_tables_read_as_contacts_and_bad_params():
    old = pd.DataFrame({"start": [0.0], "end": [1.0], "link": ["pelvis"]})
    read = schema.with_event_defaults(old)
    assert list(read["kind"]) == ["contact"]
    for bad in ({"payload_min_s": 0.0}, {"payload_max_angle_deg": -1.0},
                {"payload_max_spread": -0.1}):
        with pytest.raises(PipelineError, match=next(iter(bad))):
            TrackParams(**bad)


def _estimated(g1, directory, name: str, seed: int):
    """simulate NAME (realistic sensors, 5 % mass mismatch of seed ``seed``) → convert →
    estimate (dynamic) → evaluate: the dataset folder, its events and its metrics."""
    from virtualskin.data.convert import convert_log
    from virtualskin.data.sim.run import SimulationOptions, simulate
    from virtualskin.pipeline.estimate import estimate
    from virtualskin.pipeline.evaluate import evaluate_dataset

    log = directory / f"{name}-{seed}.mcap"
    simulate(g1, builtin_scenario(name), log, SimulationOptions(
        noise="realistic", seed=seed, mismatch=0.05, mismatch_seed=seed))
    dataset = directory / f"{name}-{seed}"
    convert_log(log, g1, dataset)
    estimate(dataset, ("dynamic",), robot=g1, log=None)
    metrics = evaluate_dataset(dataset, "dynamic")
    return dataset, pd.read_parquet(schema.events_path(dataset, "dynamic")), metrics


@pytest.mark.slow
@pytest.mark.parametrize("name", ["pickup", "tool", "box-in-hands"])
def test_simulated_payloads_are_payload_events(g1, tmp_path, name):
    """pickup (3 kg backpack), tool (1.5 kg in the left hand), box-in-hands (2 kg in both):
    every event is a payload, together from the attach to the detach of the truth (within
    0.2 s), no sample reports a contact, and evaluate counts no false event and a false
    force of the sensors' noise (measured 1.4–1.5 N; 9–17 N without the payload rule)."""
    from virtualskin.data.dataset import load_dataset, truth_payload_times

    dataset, events, metrics = _estimated(g1, tmp_path, name, 3)
    attach, detach = truth_payload_times(load_dataset(dataset, log=None).meta)
    assert len(events) and set(events["kind"]) == {"payload"}
    assert (events["start"].min(), events["end"].max()) == pytest.approx((attach, detach),
                                                                         abs=0.2)
    estimates = pd.read_parquet(schema.estimates_path(dataset, "dynamic"))
    assert not estimates["contact"].any()
    assert metrics["false_events"] == 0 and metrics["payload_events"] == len(events)
    assert metrics["false_force_rms_n"] < 2.5
    assert metrics["payload_duration_s"] == pytest.approx(detach - attach, abs=0.4)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["dynamic", "two-hands"])
def test_simulated_pushes_stay_contacts(g1, tmp_path, name):
    """dynamic (four 2 s forces during squats) and two-hands (overlapping 3 s pushes),
    realistic sensors, 5 % mismatch: every event is a contact."""
    _, events, metrics = _estimated(g1, tmp_path, name, 0)
    assert len(events) >= 4 and set(events["kind"]) == {"contact"}
    assert metrics["payload_events"] == 0
