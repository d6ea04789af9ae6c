"""Figure pieces: arrows start on the reported link's surface, truth maps through the base,
plots work without truth."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pandas as pd
import pytest
from matplotlib.figure import Figure

from tests.reports.synthetic import surface_point
from virtualskin.reports import figures as F
from virtualskin.reports.robot_plot import link_poses, standing_configuration


def _row(robot, q, drift):
    """A signals row at ``q`` whose base estimate is ``drift`` [m] off the true base."""
    row = {f"q.{j}": q[7 + k] for k, j in enumerate(robot.joint_names)}
    for prefix, dx in (("base", drift), ("truth.base", np.zeros(3))):
        for i, c in enumerate(("px", "py", "pz")):
            row[f"{prefix}.{c}"] = q[i] + dx[i]
        row.update({f"{prefix}.qw": 1.0, f"{prefix}.qx": 0.0, f"{prefix}.qy": 0.0,
                    f"{prefix}.qz": 0.0})
    return row


@pytest.mark.parametrize("link", ["torso_link", "left_knee_link", "right_elbow_link"])
def test_arrows_start_on_the_reported_link(g1, link):
    q = standing_configuration(g1)
    drift = np.array([0.05, -0.02, 0.01])
    p_link, normal_link = surface_point(g1, link, np.array([0.3, 0.8, 0.2]))
    T = link_poses(g1, q)[link]  # the true world: the base where the simulator has it
    true_point = T.rotation @ p_link + T.translation
    true_force = 20.0 * (T.rotation @ normal_link)
    view = F.ContactView("dynamic", link, p_link, true_force, 0.0, 1.0)
    fig = Figure()
    ax = fig.add_subplot(projection="3d")
    drawn = F.snapshot(ax, g1, _row(g1, q, drift), view, (link, true_point, true_force))
    true_arrow, estimate_arrow = drawn.arrows
    # the estimate's tail is on the reported link's ellipsoid where the robot is drawn
    # (at the estimated base), and the true tail maps onto the same point through the base
    T_drawn = link_poses(g1, np.concatenate([q[:3] + drift, q[3:]]))[link]
    tail_link = T_drawn.rotation.T @ (estimate_arrow.point_world - T_drawn.translation)
    assert abs(float(g1.geometry[link].ellipsoid.level(tail_link))) < 1e-9
    np.testing.assert_allclose(true_arrow.point_world, estimate_arrow.point_world, atol=1e-9)
    # a pull points out of the surface: along the outward normal at the tail
    normal_world = T_drawn.rotation @ normal_link
    assert float(estimate_arrow.force_world @ normal_world) > 0
    assert drawn.scale == pytest.approx(0.35 / 20.0)


def test_point_error_ignores_base_drift(dataset):
    signals = pd.read_parquet(dataset / "signals.parquet")
    estimate = pd.read_parquet(dataset / "estimates-dynamic.parquet")
    exact = estimate.copy()
    truth = F.truth_at(signals, exact["t"].to_numpy())
    shifted = F.vectors(truth, "truth.p") + np.array([0.01, 0.0, 0.0])  # the base drift
    exact[["px", "py", "pz"]] = shifted
    exact["link"] = truth["truth.link"].to_numpy()
    error = F.point_error(exact, signals)
    on = truth["truth.link"].to_numpy() != ""
    assert np.all(np.isnan(error[~on]))
    np.testing.assert_allclose(error[on], 0.0, atol=1e-12)


def test_plots_without_truth(dataset_no_truth, g1):
    signals = pd.read_parquet(dataset_no_truth / "signals.parquet")
    estimates = {"dynamic": pd.read_parquet(dataset_no_truth / "estimates-dynamic.parquet")}
    assert not F.has_truth(signals)
    fig = Figure()
    axes = fig.subplots(7, 1)
    F.plot_force(axes[:4], estimates, signals)
    order = F.used_links(g1, [estimates["dynamic"]["link"]])
    assert order == ["torso_link"]
    F.plot_link_timeline(axes[4], estimates["dynamic"], signals, order)
    F.plot_margin(axes[5], estimates)
    F.plot_point_error(axes[6], estimates, signals)
    assert [t.get_text() for t in axes[0].get_legend().get_texts()] == ["dynamic"]
    assert [t.get_text() for t in axes[4].get_yticklabels()] == [F.NO_LINK, "torso_link"]
    assert F.truth_window(signals, 0.0, 10.0) is None


def test_contact_spans_and_windows(dataset):
    t = np.arange(6.0)
    assert F.contact_spans(t, [0, 1, 1, 0, 1, 1]) == [(1.0, 2.0), (4.0, 5.0)]
    assert F.contact_spans(t, np.zeros(6)) == []
    estimate = pd.read_parquet(dataset / "estimates-dynamic.parquet")
    view = F.summarize_window("dynamic", estimate, 3.5, 5.0)
    assert view.link == "left_knee_link"  # the majority, despite the flips
    assert np.linalg.norm(view.force_world) == pytest.approx(25.0, abs=1.0)


def test_camera_faces_the_contact():
    # contact on the robot's left (+y), force along x: the camera sits on the +y side
    azim = F.view_azimuth(0.0, np.array([0.0, 0.3, 0.0]), np.array([1.0, 0.0, 0.0]))
    assert np.sin(np.radians(azim)) > 0.5


def test_reliability_diagram_draws_the_bins():
    bins = [{"low": k / 10, "high": (k + 1) / 10, "events": 0, "right": 0, "fraction": None,
             "mean_probability": None} for k in range(10)]
    bins[5] = {**bins[5], "events": 4, "right": 1, "fraction": 0.25, "mean_probability": 0.55}
    bins[9] = {**bins[9], "events": 40, "right": 38, "fraction": 0.95, "mean_probability": 0.97}
    assert [b["low"] for b in F.rated_bins(bins)] == [0.5, 0.9]
    fig = Figure()
    ax, counts = fig.subplots(2, 1)
    F.plot_reliability(ax, counts, {"dynamic": bins})
    diagonal, line = ax.get_lines()
    np.testing.assert_allclose(diagonal.get_xydata(), [[0, 0], [1, 1]])
    np.testing.assert_allclose(line.get_xydata(), [[0.55, 0.25], [0.97, 0.95]])
    assert [t.get_text() for t in ax.texts] == ["1/4", "38/40"]
    heights = [p.get_height() for p in counts.patches]
    assert heights == [0, 0, 0, 0, 0, 4, 0, 0, 0, 40]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["calibrated", "dynamic"]
