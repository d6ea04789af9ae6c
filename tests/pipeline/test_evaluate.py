"""Metrics against truth on hand-made tables whose answers are known, and on an estimated push."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from tests.cli_helpers import run_cli
from virtualskin.errors import PipelineError
from virtualskin.pipeline import estimate
from virtualskin.pipeline.evaluate import (
    EvaluateParams,
    evaluate_dataset,
    evaluate_frames,
    event_confidence,
    plateau_mask,
    reliability_table,
)
from virtualskin.pipeline.experiments import synthetic_dataset as syn

RATE = 100.0


def _tables():
    n = 400
    t = np.arange(n) / RATE
    truth = np.zeros((n, 3))
    ramp = np.clip((t - 1.0) / 0.5, 0, 1) * np.clip((3.0 - t) / 0.5, 0, 1)
    truth[:, 0] = 20.0 * ramp
    link = np.where(ramp > 0, "torso_link", "")
    point = np.where((ramp > 0)[:, None], [0.1, 0.0, 1.0], np.nan)
    signals = pd.DataFrame({"t": t, "truth.fx": truth[:, 0], "truth.fy": 0.0, "truth.fz": 0.0,
                            "truth.px": point[:, 0], "truth.py": point[:, 1],
                            "truth.pz": point[:, 2], "truth.link": link})
    estimate = truth.copy()
    estimate[:, 1] = 2.0  # 2 N off everywhere, perpendicular
    est_link = link.copy()
    plateau = ramp >= 0.95
    wrong = np.flatnonzero(plateau)[:10]
    est_link[wrong] = "pelvis"
    est_point = point + np.array([0.0, 0.03, 0.0])
    estimates = pd.DataFrame({"t": t, "fx": estimate[:, 0], "fy": estimate[:, 1],
                              "fz": estimate[:, 2], "link": est_link, "link_raw": est_link,
                              "px": est_point[:, 0], "py": est_point[:, 1],
                              "pz": est_point[:, 2], "contact": ramp > 0})
    return signals, estimates, plateau


def test_metrics_have_the_known_values():
    signals, estimates, plateau = _tables()
    metrics = evaluate_frames(estimates, signals, EvaluateParams(tare_s=0.5, quiet_guard_s=0.2))
    n = int(plateau.sum())
    assert metrics["plateau_samples"] == n
    assert metrics["force_err_median_n"] == pytest.approx(2.0)
    assert metrics["force_rel_err_median"] == pytest.approx(0.1, rel=0.03)
    assert metrics["direction_err_median_deg"] == pytest.approx(np.degrees(np.arctan(0.1)),
                                                                rel=0.03)
    f = signals["truth.fx"].to_numpy()[plateau]
    assert metrics["force_mag_rms_err_n"] == pytest.approx(
        np.sqrt(np.mean((np.sqrt(f**2 + 4.0) - f) ** 2)))
    assert 0.099 < metrics["force_mag_rms_err_n"] < 0.1027
    assert metrics["link_accuracy"] == pytest.approx((n - 10) / n)
    assert metrics["point_err_median_m"] == pytest.approx(0.03)
    # quiet: t ≥ 0.5 s and ≥ 0.2 s away from any truth force: [0.5, 0.8] and [3.2, 4.0)
    assert metrics["false_force_rms_n"] == pytest.approx(2.0)
    assert metrics["quiet_samples"] == 31 + 80


def test_plateau_per_event_and_missing_truth():
    force = np.zeros((10, 3))
    force[1:4, 0] = [5.0, 10.0, 10.0]
    force[6:9, 0] = [1.0, 2.0, 1.96]
    link = np.array(["", "a", "a", "a", "", "", "b", "b", "b", ""])
    assert np.flatnonzero(plateau_mask(force, link, 0.95)).tolist() == [2, 3, 7, 8]
    signals, estimates, _ = _tables()
    with pytest.raises(PipelineError, match="no truth"):
        evaluate_frames(estimates, signals.drop(columns=["truth.link"]))
    with pytest.raises(PipelineError, match="same samples"):
        evaluate_frames(estimates.iloc[:-1], signals)


# ----------------------------------------------------------------- episodes and reliability
def _episode_tables():
    """Four pushes of 10 N held flat (the whole episode is its plateau), 100 Hz, 10 s:

    a [1.0, 2.0] one event, p 1.0; b [3.0, 4.0] two events (c on [3.0, 3.3], ambiguous
    "c or b", p 0.3; b on [3.31, 4.0], p 0.8); d [5.0, 6.0] no event; e [7.0, 7.99] a tie:
    f on the first 50 samples ("f or e", p 0.5), e on the last 50 ("e or f", p 0.55); and a
    false contact on [9.0, 9.5] (link a, p 0.95)."""
    n = 1000
    t = np.arange(n) / RATE
    truth_link = np.full(n, "", dtype=object)
    est_link = np.full(n, "", dtype=object)
    for name, low, high in (("a", 1.0, 2.0), ("b", 3.0, 4.0), ("d", 5.0, 6.0),
                            ("e", 7.0, 7.99)):
        truth_link[(t >= low - 1e-9) & (t <= high + 1e-9)] = name
    for name, low, high in (("a", 1.0, 2.0), ("c", 3.0, 3.3), ("b", 3.31, 4.0),
                            ("f", 7.0, 7.49), ("e", 7.5, 7.99), ("a", 9.0, 9.5)):
        est_link[(t >= low - 1e-9) & (t <= high + 1e-9)] = name
    force = np.where(truth_link != "", 10.0, 0.0)
    signals = pd.DataFrame({"t": t, "truth.fx": force, "truth.fy": 0.0, "truth.fz": 0.0,
                            "truth.px": 0.0, "truth.py": 0.0, "truth.pz": 0.0,
                            "truth.link": truth_link.astype(str)})
    estimates = pd.DataFrame({"t": t, "fx": force, "fy": 0.0, "fz": 0.0,
                              "link": est_link.astype(str), "link_raw": est_link.astype(str),
                              "px": 0.0, "py": 0.0, "pz": 0.0, "contact": est_link != ""})
    events = pd.DataFrame({
        "start": [1.0, 3.0, 3.31, 7.0, 7.5, 9.0], "end": [2.0, 3.3, 4.0, 7.49, 7.99, 9.5],
        "link": ["a", "c", "b", "f", "e", "a"],
        "link_probability": [1.0, 0.3, 0.8, 0.5, 0.55, 0.95],
        "runner_up": ["", "b", "c", "e", "f", "b"],
        "runner_up_probability": [np.nan, 0.25, 0.1, 0.45, 0.4, 0.03],
        "ambiguous": [False, True, False, True, True, False],
        "link_set": ["a", "c;b", "b", "f;e", "e;f", "a"]})
    return signals, estimates, events


def test_episodes_strict_set_ambiguous_on_known_tables():
    signals, estimates, events = _episode_tables()
    metrics = evaluate_frames(estimates, signals, EvaluateParams(tare_s=0.5), events)
    episodes = metrics["episodes"]
    rows = {row["truth_link"]: row for row in episodes["per_episode"]}
    assert list(rows) == ["a", "b", "d", "e"] and episodes["count"] == 4
    assert rows["a"] == {"truth_link": "a", "start": 1.0, "end": 2.0, "link": "a",
                         "link_set": "a", "probability": 1.0, "right_strict": True,
                         "right_set": True, "ambiguous": False}
    # two events over b: the one covering most of the plateau (70 of 101 samples) speaks
    assert rows["b"]["link"] == "b" and rows["b"]["probability"] == pytest.approx(0.8)
    assert rows["b"]["right_strict"] and not rows["b"]["ambiguous"]
    # no event: no contact on the plateau, wrong both ways, no probability
    assert rows["d"]["link"] == "" and rows["d"]["probability"] is None
    assert not rows["d"]["right_strict"] and not rows["d"]["right_set"]
    # a 50/50 tie goes to the link seen first (f) and to the earlier event ("f or e")
    assert rows["e"]["link"] == "f" and rows["e"]["link_set"] == "f;e"
    assert rows["e"]["ambiguous"] and not rows["e"]["right_strict"] and rows["e"]["right_set"]
    assert episodes["strict"] == pytest.approx(0.5)
    assert episodes["set"] == pytest.approx(0.75)
    assert episodes["ambiguous_share"] == pytest.approx(0.25)


def test_reliability_bins_on_known_tables():
    signals, estimates, events = _episode_tables()
    metrics = evaluate_frames(estimates, signals, EvaluateParams(tare_s=0.5), events)
    bins = metrics["reliability"]
    assert [b["low"] for b in bins] == pytest.approx(np.arange(10) / 10)
    assert [b["high"] for b in bins] == pytest.approx(np.arange(1, 11) / 10)
    assert [b["events"] for b in bins] == [0, 0, 0, 1, 0, 2, 0, 0, 1, 1]
    assert [b["right"] for b in bins] == [0, 0, 0, 0, 0, 1, 0, 0, 1, 1]
    # p = 0.3 falls in [0.3, 0.4), p = 0.5 in [0.5, 0.6), p = 1.0 in the closed last bin
    assert bins[3]["fraction"] == 0.0 and bins[3]["mean_probability"] == pytest.approx(0.3)
    assert bins[5]["fraction"] == 0.5 and bins[5]["mean_probability"] == pytest.approx(0.525)
    assert bins[9]["fraction"] == 1.0 and bins[9]["mean_probability"] == 1.0
    assert bins[0]["fraction"] is None and bins[0]["mean_probability"] is None
    assert metrics["false_events"] == 1 and "events" not in metrics  # batch's own column
    assert metrics["unrated_events"] == 0


def test_event_right_by_the_majority_truth_link_of_its_samples():
    t = np.arange(10) / RATE
    truth = np.array(["", "x", "x", "y", "y", "y", "", "y", "x", "x"])
    events = pd.DataFrame({"start": [0.0, 0.07], "end": [0.06, 0.09], "link": ["y", "y"],
                           "link_probability": [0.72, 0.15]})
    bins, false_events, unrated = reliability_table(t, truth, event_confidence(events))
    # first: x x y y y over it (the "" sample does not vote): y is right; second: y x x: wrong
    assert (bins[7]["events"], bins[7]["right"]) == (1, 1)
    assert (bins[1]["events"], bins[1]["right"]) == (1, 0)
    assert false_events == 0 and unrated == 0
    tie = pd.DataFrame({"start": [0.01], "end": [0.04], "link": ["y"],
                        "link_probability": [0.5]})
    bins, _, _ = reliability_table(t, truth, event_confidence(tie))
    assert (bins[5]["events"], bins[5]["right"]) == (1, 0)  # x x y y: the first seen, x


def test_old_events_tables_still_evaluate():
    signals, estimates, events = _episode_tables()
    old = events[["start", "end", "link"]]
    metrics = evaluate_frames(estimates, signals, EvaluateParams(tare_s=0.5), old)
    episodes = metrics["episodes"]
    rows = {row["truth_link"]: row for row in episodes["per_episode"]}
    assert rows["a"]["probability"] is None and rows["a"]["link_set"] == "a"
    assert not any(row["ambiguous"] for row in episodes["per_episode"])
    assert rows["e"]["link_set"] == "f" and not rows["e"]["right_set"]
    assert episodes["strict"] == 0.5 and episodes["set"] == 0.5
    assert episodes["ambiguous_share"] == 0.0
    assert sum(b["events"] for b in metrics["reliability"]) == 0
    assert metrics["unrated_events"] == 5 and metrics["false_events"] == 1
    # no events table at all: the same episodes' links, none covered
    bare = evaluate_frames(estimates, signals, EvaluateParams(tare_s=0.5))
    assert bare["episodes"]["strict"] == 0.5 and bare["unrated_events"] == 0
    with pytest.raises(PipelineError, match="lacks end"):
        evaluate_frames(estimates, signals, None, events.drop(columns=["end"]))


def test_episodes_of_an_estimated_push(g1, tmp_path):
    q = syn.standing_configuration(g1, seed=1)
    push = syn.inward_push(g1, "left_elbow_link", q, 30.0, start=0.8, end=1.6, seed=2)
    frame = syn.static_push_dataset(g1, [push], q, duration=2.0, rate_hz=500.0)
    dataset = syn.write_dataset(tmp_path / "ds", frame, g1)
    estimate(dataset)
    metrics = evaluate_dataset(dataset)
    written = json.loads((dataset / "metrics-dynamic.json").read_text())
    assert written["episodes"] == metrics["episodes"]
    assert written["reliability"] == metrics["reliability"]
    episodes = metrics["episodes"]
    assert episodes["count"] == 1 and episodes["strict"] == 1.0 and episodes["set"] == 1.0
    (row,) = episodes["per_episode"]
    assert row["truth_link"] == row["link"] == "left_elbow_link"
    assert abs(row["start"] - push.start) < 0.01 and abs(row["end"] - push.end) < 0.01
    assert metrics["false_events"] == 0
    rated = sum(b["events"] for b in metrics["reliability"])
    assert rated + metrics["unrated_events"] == 1
    if rated:  # events with a link posterior: an exact push is named with confidence
        assert metrics["reliability"][-1]["events"] == 1

    printed = run_cli("evaluate", dataset)
    assert printed.exit_code == 0, printed.stderr
    lines = printed.output.splitlines()
    assert any(line.split()[:4] == ["episodes", "right", "(strict)", "1"] for line in lines)
    assert any(line.split()[:4] == ["episodes", "right", "(set)", "1"] for line in lines)
    assert any(line.split()[:4] == ["episodes", '"A', 'or', 'B"'] for line in lines)
    # the events of a run that rates its link as "A or B" at 0.62, written as track does
    events = pd.read_parquet(dataset / "events-dynamic.parquet")
    events = events.assign(link_probability=0.62, runner_up="left_wrist_roll_link",
                           runner_up_probability=0.38, ambiguous=True,
                           link_set="left_elbow_link;left_wrist_roll_link")
    events.to_parquet(dataset / "events-dynamic.parquet")
    printed = run_cli("evaluate", dataset)
    assert printed.exit_code == 0, printed.stderr
    rows = {line.split("  ")[0].strip(): line.split()[-4:] for line in printed.output.splitlines()
            if line.startswith("[")}
    assert len(rows) == 10 and rows["[0.6, 0.7)"] == ["1", "1", "1", "0.62"]
    assert rows["[0.9, 1.0]"] == ["0", "0", "—", "—"]
    strict = next(line for line in printed.output.splitlines() if "(strict)" in line)
    assert strict.split()[3] == "0"  # "A or B" counts wrong strictly
    assert "1 event(s) with a link probability, 0 false, 0 without one" in printed.output
    # a damaged events table is one clear error, and it is left as it is
    damaged = dataset / "events-dynamic.parquet"
    damaged.write_bytes(b"PAR1 not a table")
    broken = run_cli("evaluate", dataset)
    assert broken.exit_code == 1 and "is unreadable" in broken.stderr
    assert "Traceback" not in broken.stderr and damaged.read_bytes() == b"PAR1 not a table"
