"""vskin report: pages, searchable text, PNGs, atomic writes, errors."""

from __future__ import annotations

import json
import shutil

import pytest
from click.testing import CliRunner

from tests.reports.pdf import page_count, pdf_text
from virtualskin.errors import ReportError
from virtualskin.reports.report import (
    identification_page,
    load_report_inputs,
    report_pages,
    save_figure,
    write_report,
)


@pytest.fixture(scope="module")
def written(dataset, g1, tmp_path_factory):
    """The report of the one-variant dataset, with PNGs, written once for this module."""
    folder = tmp_path_factory.mktemp("report")
    return write_report(dataset, folder / "report.pdf", png_dir=folder / "png", robot=g1,
                        png_dpi=40)


def test_report_pages_text_and_pngs(written, dataset):
    result, out = written, written.pdf
    tmp_path = out.parent
    # one page per section (summary, force, links, errors) and one per contact event
    assert result.pages == ("summary", "force", "links", "errors", "event-01", "event-02")
    assert page_count(out) == 6
    text = pdf_text(out)
    for expected in ("Contact events: dynamic (2)", "start [s]", "mean |F| [N]", "torso_link",
                     "left_knee_link", "Metrics (vskin evaluate)", "link_accuracy",
                     "Stage cache keys", "locate-dynamic-0123456789abcdef"):
        assert expected in text, expected
    events = json.loads((dataset / "metrics-dynamic.json").read_text())
    assert str(events["link_accuracy"]) in text
    assert sorted(p.name for p in (tmp_path / "png").iterdir()) == [
        "01-summary.png", "02-force.png", "03-links.png", "04-errors.png", "05-event-01.png",
        "06-event-02.png"]
    assert all(p.stat().st_size > 5_000 for p in result.pngs)
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temp left


def test_report_without_truth(dataset_no_truth, g1, tmp_path):
    out = tmp_path / "report.pdf"
    result = write_report(dataset_no_truth, out, robot=g1)
    assert result.pages == ("summary", "force", "links", "event-01")
    assert page_count(out) == 4
    text = pdf_text(out)
    assert "truth: no" in text, text[:2000]
    assert "Metrics" not in text
    assert "true link" not in text


def test_report_variants_side_by_side(dataset_variants, g1, tmp_path):
    out = tmp_path / "report.pdf"
    result = write_report(dataset_variants, out, robot=g1)
    assert page_count(out) == len(result.pages) == 5
    text = pdf_text(out)
    for variant in ("dynamic", "static", "momentum"):
        assert f"Contact events: {variant} (1)" in text
        assert f"{variant}: torso_link" in text  # one event panel per variant
    only = load_report_inputs(dataset_variants, ["static", "momentum"])
    assert [v.name for v in only.variants] == ["static", "momentum"]


def test_identification_page(dataset, g1, tmp_path):
    folder = tmp_path / "ds"
    shutil.copytree(dataset, folder)
    (folder / "payload.toml").write_text(
        'link = "torso_link"\nmass = 2.9\ncom = [0.0, -0.1, 0.2]\n'
        'inertia = [0.02, 0.03, 0.01, 0.0, 0.0, 0.0]\nmethod = "lmi"\n'
        'heldout_rms_before = 2.5\nheldout_rms_after = 0.4\n'
        '[heldout_groups]\nbase_force_before = 3.0\nbase_force_after = 0.5\n'
        '[truth]\nlink = "torso_link"\nmass = 3.0\ncom = [0.0, -0.1, 0.21]\n'
        'inertia = [0.02, 0.03, 0.01, 0.0, 0.0, 0.0]\n')
    inputs = load_report_inputs(folder)
    names = [name for name, _ in report_pages(inputs, g1)]  # built, not saved
    assert names == ["summary", "force", "links", "errors", "identification", "event-01",
                     "event-02"]
    out = tmp_path / "id.pdf"
    save_figure(identification_page(inputs), out)
    text = pdf_text(out)
    assert "Payload identification" in text and "(payload.toml)" in text
    assert "2.9" in text and "-0.1" in text and "0.21" in text


def test_errors_name_the_choices(dataset, tmp_path):
    with pytest.raises(ReportError, match="variants: dynamic"):
        load_report_inputs(dataset, ["static"])
    with pytest.raises(ReportError, match="does not exist"):
        load_report_inputs(tmp_path / "nope")
    empty = tmp_path / "empty"
    shutil.copytree(dataset, empty, ignore=shutil.ignore_patterns("estimates-*"))
    assert load_report_inputs(empty).variants == ()  # a signals report (test_signals_report)
    with pytest.raises(ReportError, match="vskin estimate"):
        load_report_inputs(empty, ["dynamic"])


def test_cli_report(dataset_no_truth, tmp_path):
    from virtualskin.cli import main

    runner = CliRunner()
    out = tmp_path / "cli.pdf"
    ok = runner.invoke(main, ["report", str(dataset_no_truth), "-o", str(out), "--variant",
                              "dynamic"])
    assert ok.exit_code == 0, ok.output
    assert out.exists() and "4 pages" in ok.output
    bad = runner.invoke(main, ["report", str(dataset_no_truth), "-o", str(out), "--variant",
                               "nope"])
    assert bad.exit_code == 1
    assert "error: variant 'nope' was not estimated" in bad.output


@pytest.fixture(scope="module")
def rated(dataset, tmp_path_factory):
    """The one-variant dataset whose events carry link probabilities (the knee pull "A or
    B"), evaluated by ``pipeline.evaluate`` as ``vskin evaluate`` would."""
    import pandas as pd

    from virtualskin.pipeline.evaluate import EvaluateParams, evaluate_frames

    folder = tmp_path_factory.mktemp("rated") / "ds"
    shutil.copytree(dataset, folder)
    events = pd.read_parquet(folder / "events-dynamic.parquet").assign(
        link_probability=[0.97, 0.55], runner_up=["pelvis", "left_hip_yaw_link"],
        runner_up_probability=[0.02, 0.4], ambiguous=[False, True],
        link_set=["torso_link", "left_knee_link;left_hip_yaw_link"])
    events.to_parquet(folder / "events-dynamic.parquet")
    metrics = evaluate_frames(pd.read_parquet(folder / "estimates-dynamic.parquet"),
                              pd.read_parquet(folder / "signals.parquet"),
                              EvaluateParams(tare_s=0.0), events)
    (folder / "metrics-dynamic.json").write_text(json.dumps(metrics))
    return folder, metrics


def test_report_shows_episodes_reliability_and_a_or_b(rated, g1, tmp_path):
    folder, metrics = rated
    assert metrics["episodes"]["strict"] == 0.5 and metrics["episodes"]["set"] == 1.0
    inputs = load_report_inputs(folder)
    pages = dict(report_pages(inputs, g1))
    summary = [name for name in pages if name.startswith("summary")]
    assert [n for n in pages if n not in summary] == ["force", "links", "errors", "reliability",
                                                      "event-01", "event-02"]
    for name in summary:
        save_figure(pages[name], tmp_path / f"{name}.pdf")
    text = "\n".join(pdf_text(tmp_path / f"{name}.pdf") for name in summary)
    for expected in ("p(link)", "0.97", "0.55", "left_knee_link or left_hip_yaw_link",
                     "Episodes: majority link on the plateau", "right (strict)",
                     "right (set)", "50 %", "100 %", "Episodes: dynamic",
                     "Reliability: dynamic", "[0.5, 0.6)", "[0.9, 1.0]", "fraction right"):
        assert expected in text, expected
    assert "per_episode" not in text  # the nested lists are tables, not metrics rows
    save_figure(pages["reliability"], tmp_path / "reliability.pdf")
    diagram = pdf_text(tmp_path / "reliability.pdf")
    assert "Reliability of the link probability" in diagram
    assert "stated link probability" in diagram and "1/1" in diagram
    save_figure(pages["event-02"], tmp_path / "event.pdf")
    assert ("Contact event 2: left_knee_link or left_hip_yaw_link (p = 0.55)"
            in pdf_text(tmp_path / "event.pdf"))
    # events without probabilities (the other tests' tables) get no diagram: their pages
    # are summary, force, links, errors and the events (test_report_pages_text_and_pngs)
