"""Several contacts in the report and the two-hands reproduction: the event table's slots and
partners, every contact's arrow on the event pages, the two-hands figure and claims; the
whole `vskin reproduce two-hands --quick` is a slow test."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tests.reports.pdf import pdf_text
from tests.reports.synthetic_contacts import CONTACTS, METRICS, write_two_contact_dataset
from virtualskin.data.sim import load_scenario
from virtualskin.reports import figures as F
from virtualskin.reports import reproduce as R
from virtualskin.reports.report import (
    event_contacts,
    event_page,
    event_rows,
    load_report_inputs,
    write_report,
)

LEFT, RIGHT = CONTACTS[0][0], CONTACTS[1][0]


@pytest.fixture(scope="module")
def two(g1, tmp_path_factory):
    """The two-contact dataset (events with slot and partners)."""
    return write_two_contact_dataset(tmp_path_factory.mktemp("two") / "ds", g1)


@pytest.fixture(scope="module")
def inputs(two):
    return load_report_inputs(two)


def test_event_table_lists_both_contacts_with_slots(inputs, g1, tmp_path):
    rows = event_rows(inputs, inputs.variants[0])
    # #, start, end, slot, link, p(link), |F|, point, with, true link
    assert [(r[3], r[4], r[8], r[9]) for r in rows] == [
        ("c0", LEFT, RIGHT, LEFT), ("c1", RIGHT, LEFT, RIGHT)]
    out = tmp_path / "report.pdf"
    result = write_report(inputs.dataset, out, robot=g1)
    assert result.pages == ("summary", "force", "links", "errors", "event-01", "event-02")
    text = pdf_text(out)
    for expected in ("slot", "with", "c0", "c1", LEFT, RIGHT,
                     f"Contact event 1: {LEFT} (p = 0.97), slot c0 with {RIGHT}",
                     f"Contact event 2: {RIGHT} (p = 0.97), slot c1 with {LEFT}",
                     "Several contacts", "95 %", "4.2 %", "1.2 cm",
                     f"{LEFT} + {RIGHT}"):
        assert expected in text, expected
    assert "per_episode" not in text  # the contacts block is a table, not metrics rows


def test_old_events_table_reads_as_single_contacts(g1, tmp_path):
    folder = write_two_contact_dataset(tmp_path / "old", g1, events=False)
    old = load_report_inputs(folder)
    events = old.variants[0].events
    assert list(events["slot"]) == [0, 0] and list(events["partners"]) == ["", ""]
    rows = event_rows(old, old.variants[0])
    assert len(rows[0]) == 8 and rows[0][3] == LEFT  # no slot / with columns


def _arrows(ax):
    return {c.get_label(): c for c in ax.collections if str(c.get_label()).startswith(
        ("estimate", "true"))}


def test_event_page_draws_every_contact(inputs, g1):
    event = next(inputs.variants[0].events.itertuples(index=False))
    fig = event_page(inputs, g1, 0, event)
    panels = [ax for ax in fig.axes if ax.name == "3d"]
    assert len(panels) == 2  # whole and close-up
    for ax in panels:
        assert set(_arrows(ax)) == {f"estimate c0 ({LEFT})", f"estimate c1 ({RIGHT})",
                                    f"true 0 ({LEFT})", f"true 1 ({RIGHT})"}
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert legend[:2] == ["estimated force c0", "estimated force c1"]
    assert f"true force 1 ({RIGHT})" in legend
    # the estimate of c1 is a world point of the drifted, turned base estimate: drawn through
    # the link's pose, its tail lands on the true point (mapped through the base) exactly
    views = event_contacts(inputs, event, g1)[0]
    assert [(v.slot, v.link) for v in views] == [(0, LEFT), (1, RIGHT)]
    truths = F.truth_contacts(inputs.signals, float(event.start), float(event.end))
    from matplotlib.figure import Figure

    ax = Figure().add_subplot(projection="3d")
    row = F.row_at(inputs.signals, 0.5 * (float(event.start) + float(event.end)))
    drawn = F.snapshot_contacts(ax, g1, row, views, truths, mesh_points=0)
    tails = {a.label: a.point_world for a in drawn.arrows}
    forces = {a.label: a.force_world for a in drawn.arrows}
    for k, link in enumerate((LEFT, RIGHT)):
        assert np.linalg.norm(tails[f"estimate c{k} ({link})"] - tails[f"true {k} ({link})"]) \
            < 1e-6
        # the estimate's force is in the estimator's (turned) world, the drawing's frame
        assert np.linalg.norm(forces[f"estimate c{k} ({link})"]
                              - forces[f"true {k} ({link})"]) < 1e-6
    colours = {a.label: a.colour for a in drawn.arrows}
    assert colours[f"estimate c0 ({LEFT})"] == F.ESTIMATE_ARROW
    assert colours[f"true 0 ({LEFT})"] == F.TRUTH_ARROW
    assert len(set(colours.values())) == 4


def _run(folder, metrics):
    signals = pd.read_parquet(folder / "signals.parquet")
    return R.RunData("two-hands", folder, signals,
                     {"fused": pd.read_parquet(folder / "estimates-dynamic.parquet")}, (),
                     metrics)


def test_two_hands_figure_draws_every_slot_against_the_truth(two, g1):
    run = _run(two, {"fused": {"contacts": METRICS}})
    results = R.two_hands_results(["fused"], run.metrics)
    fig = R.two_hands_figure(run, results, g1)
    force_ax, link_ax = fig.axes[:2]
    lines = {}
    for line in force_ax.lines:
        lines.setdefault(line.get_gid(), []).append(line)
    assert sorted(lines) == ["estimate c0", "estimate c1", "truth 0", "truth 1"]
    assert all(len(group) == 1 for group in lines.values())  # each contact on one link
    for k, (_, _, _, _, magnitude) in enumerate(CONTACTS):
        estimate, truth = lines[f"estimate c{k}"][0], lines[f"truth {k}"][0]
        assert np.nanmax(estimate.get_ydata()) == pytest.approx(magnitude, rel=1e-9)
        assert np.nanmax(truth.get_ydata()) == pytest.approx(magnitude, rel=1e-9)
        assert estimate.get_color() == truth.get_color()  # coloured by link
    assert lines["estimate c0"][0].get_linestyle() == "-"
    assert lines["estimate c1"][0].get_linestyle() == "--"
    dots = {c.get_gid(): c for c in link_ax.collections}
    assert set(dots) == {"estimate c0", "estimate c1"}
    ticks = [t.get_text() for t in link_ax.get_yticklabels()]
    for k, link in enumerate((LEFT, RIGHT)):
        assert set(dots[f"estimate c{k}"].get_offsets()[:, 1]) == {ticks.index(link)}
    assert sorted(line.get_gid() for line in link_ax.lines) == ["truth 0", "truth 1"]
    text = "\n".join(t.get_text() for t in fig.texts)
    assert "fused: count right 95 %, both links right 1/1 (100 %)" in text
    assert "force error 4.2 % (median), point error 1.2 cm" in text


def test_two_hands_claims_and_missing_metrics():
    results = R.two_hands_results(["fused", "dynamic"], {
        "fused": {"contacts": METRICS},
        "dynamic": {"contacts": {**METRICS, "count_right": 0.5}}})
    claims = R.two_hands_claims(results)
    assert [c.held for c in claims] == [True, True, True]
    assert "count_right 0.950 against 0.9" in claims[2].evidence
    assert "dynamic: count right 50 %" in claims[2].evidence
    bad = R.two_hands_results(["fused"], {"fused": {"contacts": {
        **METRICS, "force_rel_err_median": 0.25}}})
    assert [c.held for c in R.two_hands_claims(bad)] == [True, False, True]
    absent = R.two_hands_results(["fused"], {"fused": {"link_accuracy": 0.9}})
    claims = R.two_hands_claims(absent)
    assert [c.held for c in claims] == [None, None, None]
    assert "n/a" in claims[0].evidence
    assert R.contacts_line("fused", R.contacts_values(None)) == (
        "fused: count right n/a, both links right n/a of the episodes of several contacts, "
        "force error n/a (median), point error n/a (median), phantom n/a")


def test_two_hands_experiment(g1):
    full = R.experiment("two-hands", g1, seed=3)
    assert full.scenario.name == "two-hands" and full.contact is None
    assert full.mismatch == 0.05 and full.mismatch_seed == 3
    assert [label for label, _, _ in full.runs] == ["fused", "dynamic"]
    quick = R.experiment("two-hands", g1, quick=True)
    assert quick.rate < full.rate
    base = load_scenario("two-hands").episodes
    short = quick.scenario.episodes
    assert [e.hold for e in short] == [0.5 * e.hold for e in base]
    assert quick.scenario.end_time() < full.scenario.end_time() - 2.0

    def overlaps(episodes):
        return [(a, b) for a in range(len(episodes)) for b in range(a + 1, len(episodes))
                if episodes[a].start < episodes[b].end and episodes[b].start < episodes[a].end]

    assert overlaps(short) == overlaps(base) == [(0, 1), (2, 3)]
    # the gap between the phases keeps its length
    assert short[2].start - max(e.end for e in short[:2]) == pytest.approx(
        base[2].start - max(e.end for e in base[:2]))
    assert "two-hands" in R.FIGURES


@pytest.mark.slow
def test_reproduce_two_hands_quick(g1, tmp_path):
    result = R.reproduce(["two-hands"], tmp_path / "out", quick=True, robot=g1,
                         log=lambda line: None)
    assert {p.name for p in result.files} == {"two-hands.png", "two-hands.pdf", "summary.md"}
    section = result.sections[0]
    assert list(section.results["label"]) == ["fused", "dynamic"]
    assert len(result.claims) == 3 and all(c.held is not None for c in result.claims)
    summary = (tmp_path / "out" / "summary.md").read_text()
    assert "## two-hands: several contacts at once" in summary
    assert "both links right in >= 80 %" in summary


def test_single_contact_event_page_is_drawn_as_before(dataset, g1):
    single = load_report_inputs(dataset)
    event = next(single.variants[0].events.itertuples(index=False))
    assert (event.slot, event.partners) == (0, "")
    assert [len(v) for v in event_contacts(single, event, g1)] == [1]
    fig = event_page(single, g1, 0, event)
    for ax in (ax for ax in fig.axes if ax.name == "3d"):
        arrows = _arrows(ax)
        assert set(arrows) == {"estimate (torso_link)", "true (torso_link)"}
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert legend == ["estimated force", "reported link", "true force (true link, if other)"]
    assert "slot" not in fig.texts[0].get_text()
