"""The body figure of the observable region: link colours, legend, the report's page."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from matplotlib.colors import rgb_to_hsv, to_rgb

from tests.reports.pdf import pdf_text
from tests.reports.synthetic import write_synthetic_dataset
from virtualskin.pipeline.stages.observability import analyse
from virtualskin.reports import robot_plot
from virtualskin.reports.report import write_report

LEGS = {f"{side}_{part}_link" for side in ("left", "right")
        for part in ("hip_pitch", "hip_roll", "hip_yaw", "knee", "ankle_pitch")}


@pytest.fixture(scope="module")
def stock():
    from virtualskin.models.robot import RobotModel

    return RobotModel.load("g1-stock")


def _surface_classes(fig) -> list[str]:
    """The observability class whose colour's hue is nearest the mean (shaded) face colour
    of each ellipsoid surface drawn on the figure's 3-D axes."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    hues = {kind: rgb_to_hsv(to_rgb(colour))[0]
            for kind, colour in robot_plot.OBSERVABILITY_COLOURS.items()}
    out = []
    for ax in fig.axes:
        for surface in ax.collections:
            if isinstance(surface, Poly3DCollection):
                hue = rgb_to_hsv(np.mean(surface.get_facecolor()[:, :3], axis=0))[0]
                out.append(min(hues, key=lambda kind: abs(hues[kind] - hue)))
    return out


def test_classes_and_colours_in_double_support(stock):
    result = analyse(stock, "both", point=False)
    classes = robot_plot.observability_classes(result)
    assert {link for link, kind in classes.items() if kind == "unobservable"} == LEGS
    assert [link for link, kind in classes.items() if kind == "explains unobservable"] \
        == ["pelvis"]
    fig = robot_plot.observability_figure(stock, result)
    drawn = _surface_classes(fig)
    # every searched link once per view (front, side), in its class's colour
    assert drawn.count("unobservable") == 2 * 10
    assert drawn.count("explains unobservable") == 2 * 1
    assert drawn.count("observable") == 2 * 17
    labels = [text.get_text() for legend in fig.legends for text in legend.get_texts()]
    assert labels == ["observable (17)", "explains unobservable (1)", "unobservable (10)"]


def test_page_for_a_lifted_foot_and_none_with_ft(stock, g1):
    fig = robot_plot.observability_page(stock, "left")
    labels = [text.get_text() for legend in fig.legends for text in legend.get_texts()]
    assert "unobservable (5)" in labels
    assert "left_foot" in fig._suptitle.get_text()
    assert robot_plot.observability_page(g1) is None


def test_events_stance():
    events = pd.DataFrame({"stance": ["left_foot", "left_foot+right_foot", "left_foot"]})
    assert robot_plot.events_stance([events]) == "left_foot"
    assert robot_plot.events_stance([pd.DataFrame({"link": ["pelvis"]})]) == "both"
    assert robot_plot.events_stance([]) == "both"


def test_report_of_a_robot_without_ft_shows_the_observable_region(stock, tmp_path):
    dataset = write_synthetic_dataset(tmp_path / "ds", stock)
    out = tmp_path / "r.pdf"
    result = write_report(dataset, out, robot=stock)
    assert "observability" in result.pages
    assert result.pages.index("observability") < result.pages.index("event-01")
    text = pdf_text(out)
    assert "observable links in stance left_foot+right_foot" in text
    assert "unobservable (10)" in text
