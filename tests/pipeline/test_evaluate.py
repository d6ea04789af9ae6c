"""Metrics against truth on hand-made tables whose answers are known."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from virtualskin.errors import PipelineError
from virtualskin.pipeline.evaluate import EvaluateParams, evaluate_frames, plateau_mask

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
