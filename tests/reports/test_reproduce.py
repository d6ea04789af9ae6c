"""reproduce: experiments are pulls, results and claims on canned tables, figure and summary
writers; the whole chain is a slow test."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from virtualskin.errors import ReportError
from virtualskin.reports import reproduce as R


@pytest.fixture(scope="module")
def canned(dataset_variants, dataset):
    """Canned runs: the two-pull dataset for fig4/fig5, three variants for fig7."""
    def run(folder, labels):
        signals = pd.read_parquet(folder / "signals.parquet")
        return R.RunData("canned", folder, signals,
                         {v: pd.read_parquet(folder / f"estimates-{v}.parquet") for v in labels})
    return run(dataset, ["dynamic"]), run(dataset_variants, ["dynamic", "static", "momentum"])


def test_experiments_pull_and_use_paper_weights(g1):
    fig4 = R.experiment("fig4", g1, quick=True)
    assert [e.link for e in fig4.scenario.episodes] == [
        n for n in R.QUICK_LINKS if n in g1.search_links]
    fig5 = R.experiment("fig5", g1, quick=True)
    assert {e.link for e in fig5.scenario.episodes} == {R.THIGH}
    fig7 = R.experiment("fig7", g1)
    assert len(fig7.scenario.episodes) == 4 and fig7.scenario.motion.channels
    for exp in (fig4, fig5, fig7):
        assert all(e.direction == "pull" for e in exp.scenario.episodes)
    assert ("paper-weights", "dynamic", "paper") in fig7.runs
    assert {label for label, _, _ in fig7.runs} >= {"dynamic", "static", "momentum"}
    with pytest.raises(ReportError, match="figures: fig4, fig5, fig7"):
        R.experiment("fig6", g1)


def test_fig4_results_and_claims(canned, g1):
    one, _ = canned
    windows = R.force_windows(one.signals)
    assert [(w.link, w.t0) for w in windows] == [("torso_link", 1.0), ("left_knee_link", 3.5)]
    results = R.fig4_results(g1, one.signals, one.estimates["dynamic"])
    assert list(results["link"]) == list(results["reported"]) == ["torso_link", "left_knee_link"]
    assert results["correct"].all()
    assert (results["point_err_mm"] < 20).all() and (results["force_err_n"] < 2).all()
    assert results.loc[0, "height_m"] > results.loc[1, "height_m"]
    claims = R.fig4_claims(results)
    assert len(claims) == 4 and all(c.held is not None for c in claims)
    # the knee's share on the true link is below the torso's (the synthetic flips)
    upper = claims[0]
    assert upper.held is True and "upper half" in upper.evidence


def test_fig5_claim_allows_only_degenerate_misses():
    rows = pd.DataFrame({"direction": ["(0, 1, 0)", "(0, 0, 1)"], "reported": [R.THIGH, "x"],
                         "correct": [True, False], "axis_angle_deg": [85.0, 10.0],
                         "margin_mm": [40.0, 20.0], "lever_mm": [np.nan, 12.0], "degenerate": [False, True]})
    assert R.fig5_claims(rows)[0].held is True
    rows.loc[1, "degenerate"] = False
    claim = R.fig5_claims(rows)[0]
    assert claim.held is False and "1/2 attributed" in claim.evidence


def test_fig7_results_and_claim(canned):
    _, three = canned
    results = R.fig7_results(three.signals, three.estimates)
    by = results.set_index("label")
    assert by.loc["dynamic", "rms_all_n"] < by.loc["static", "rms_all_n"]  # less noise
    assert (by["false_contact"] == 0).all() and (by["link_accuracy"] > 0.8).all()
    assert R.fig7_claims(results)[0].held is True
    swapped = results.replace({"label": {"dynamic": "static", "static": "dynamic"}})
    assert R.fig7_claims(swapped)[0].held is False


def test_figures_and_summary_on_canned_runs(canned, g1, tmp_path):
    from virtualskin.reports.report import save_figure

    one, three = canned
    sections = []
    for figure, run in (("fig4", one), ("fig5", one), ("fig7", three)):
        section, fig = R.figure_section(figure, g1, run)
        save_figure(fig, tmp_path / f"{figure}.png", dpi=60)
        sections.append(section)
        assert (tmp_path / f"{figure}.png").stat().st_size > 10_000
    R.write_summary(tmp_path / "summary.md", sections, quick=True, seconds=12.0)
    text = (tmp_path / "summary.md").read_text()
    assert text.count("## fig") == 3
    assert "the dynamic estimator beats the static one during motion: HELD." in text
    assert "| torso_link | torso_link | yes |" in text
    assert np.isfinite(sections[2].results["rms_all_n"]).all()


@pytest.mark.slow
def test_reproduce_fig7_quick_chain(tmp_path):
    """The whole chain on fig7 --quick, twice: the second run reuses every stage."""
    first = R.reproduce(["fig7"], tmp_path, quick=True, log=lambda line: None)
    assert {p.name for p in first.files} == {"fig7.png", "fig7.pdf", "summary.md"}
    lines: list[str] = []
    second = R.reproduce(["fig7"], tmp_path, quick=True, log=lines.append)
    assert any("reused" in line for line in lines)
    assert second.seconds < first.seconds


def test_reproduce_all_quick_cli(tmp_path):
    """CI tier: `vskin reproduce all --quick` writes every figure and a summary with verdicts."""
    from click.testing import CliRunner

    from virtualskin.cli import main

    result = CliRunner().invoke(main, ["reproduce", "all", "--quick", "-o", str(tmp_path)])
    assert result.exit_code == 0, result.output
    for figure in ("fig4", "fig5", "fig7"):
        assert (tmp_path / f"{figure}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert (tmp_path / f"{figure}.pdf").read_bytes()[:5] == b"%PDF-"
    summary = (tmp_path / "summary.md").read_text()
    assert summary.count("## fig") == 3
    assert summary.count("HELD") + summary.count("DID NOT HOLD") >= 3


def test_summary_gives_each_runs_episode_accuracy(canned, g1, tmp_path):
    """The summary's claim list and section carry the episodes of ``vskin evaluate``."""
    from virtualskin.pipeline.evaluate import EvaluateParams, evaluate_frames

    one, _ = canned
    events = pd.read_parquet(one.dataset / "events-dynamic.parquet").assign(
        link_probability=[0.97, 0.55], ambiguous=[False, True],
        link_set=["torso_link", "left_knee_link;left_hip_yaw_link"])
    metrics = evaluate_frames(one.estimates["dynamic"], one.signals,
                              EvaluateParams(tare_s=0.0), events)
    run = R.RunData("fig4", one.dataset, one.signals, one.estimates, metrics={
        "dynamic": metrics, "old": {"link_accuracy": 0.9}})
    line = 'dynamic: episodes right strict 1/2 (50 %), set 2/2 (100 %); "A or B" 1/2 (50 %)'
    assert R.episode_lines(run.metrics) == (line,)
    section, _ = R.figure_section("fig4", g1, run)
    R.write_summary(tmp_path / "summary.md", [section], quick=True, seconds=1.0)
    text = (tmp_path / "summary.md").read_text()
    claims = text[text.index("## Claims"):text.index("## fig4")]
    assert f"- **fig4: {R.EPISODES_CLAIM}:** {line}." in claims
    assert f"- {line}" in text[text.index("## fig4"):]
    # canned runs without metrics have no episode lines
    assert R.figure_section("fig4", g1, one)[0].episodes == ()
