"""evaluate and payload events: the truth has no payload, so a payload is no false force."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from virtualskin.data import schema
from virtualskin.pipeline.evaluate import EvaluateParams, covered_duration, evaluate_frames

RATE = 100.0
PAYLOAD = (6.0, 16.0)
"""[s] the payload event's start and end."""


def _tables() -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """20 s: a true 20 N push on the torso over 1–3 s (estimated 2 N off, sideways), a 3 kg
    payload over ``PAYLOAD`` that the truth does not hold (estimated −29.4 N vertical, no
    contact), 2 N sideways everywhere else; the events: the push, the payload."""
    t = np.arange(0.0, 20.0, 1.0 / RATE)
    n = len(t)
    push = (t >= 1.0) & (t < 3.0)
    truth = np.zeros((n, 3))
    truth[push, 0] = 20.0
    link = np.where(push, "torso_link", "")
    point = np.where(push[:, None], [0.1, 0.0, 1.0], np.nan)
    signals = pd.DataFrame({"t": t, "truth.fx": truth[:, 0], "truth.fy": 0.0, "truth.fz": 0.0,
                            "truth.px": point[:, 0], "truth.py": point[:, 1],
                            "truth.pz": point[:, 2], "truth.link": link})
    force = truth.copy()
    force[:, 1] = 2.0
    carried = (t >= PAYLOAD[0]) & (t <= PAYLOAD[1])
    force[carried, 2] = -29.43
    estimates = pd.DataFrame({"t": t, "fx": force[:, 0], "fy": force[:, 1], "fz": force[:, 2],
                              "link": link, "link_raw": link, "px": point[:, 0],
                              "py": point[:, 1], "pz": point[:, 2], "contact": push})
    events = pd.DataFrame({"start": [1.0, PAYLOAD[0]], "end": [2.99, PAYLOAD[1]],
                           "link": ["torso_link", "torso_link"],
                           "link_probability": [0.97, 0.9], "ambiguous": [False, False],
                           "link_set": ["torso_link", "torso_link"],
                           "kind": ["contact", "payload"]})
    return signals, estimates, events


def test_payload_events_are_no_false_force_nor_false_events():
    signals, estimates, events = _tables()
    params = EvaluateParams(tare_s=0.5, quiet_guard_s=0.2)
    metrics = evaluate_frames(estimates, signals, params, events)
    t = signals["t"].to_numpy()
    # quiet: t ≥ 0.5 s, ≥ 0.2 s from the push (t < 0.8, t > 3.19) and from the payload
    quiet = (t >= 0.5) & ~((t >= 0.8 - 1e-9) & (t <= 3.19 + 1e-9)) & ~(
        (t >= PAYLOAD[0] - 0.2 - 1e-9) & (t <= PAYLOAD[1] + 0.2 + 1e-9))
    assert metrics["quiet_samples"] == int(quiet.sum())
    assert metrics["false_force_rms_n"] == pytest.approx(2.0)
    assert metrics["false_events"] == 0
    assert metrics["payload_events"] == 1
    assert metrics["payload_duration_s"] == pytest.approx(PAYLOAD[1] - PAYLOAD[0])
    assert metrics["payload_samples"] == int(((t >= PAYLOAD[0]) & (t <= PAYLOAD[1])).sum())
    # the payload event is in no reliability bin; the push is, right
    assert sum(b["events"] for b in metrics["reliability"]) == 1
    assert metrics["episodes"]["strict"] == 1.0

    # the same event as a contact (a table before kind): false force and a false event
    old = evaluate_frames(estimates, signals, params, events.drop(columns=["kind"]))
    assert old["payload_events"] == 0 and old["payload_duration_s"] == 0.0
    assert old["false_events"] == 1
    assert old["false_force_rms_n"] > 10.0
    assert old["quiet_samples"] > metrics["quiet_samples"] + (PAYLOAD[1] - PAYLOAD[0]) * RATE


def test_covered_duration_counts_overlaps_once():
    events = pd.DataFrame({"start": [0.0, 1.0, 5.0], "end": [2.0, 3.0, 6.0]})
    assert covered_duration(events) == pytest.approx(4.0)
    assert covered_duration(events.iloc[:0]) == 0.0
    assert schema.EVENTS_DEFAULTS["kind"] == "contact"
