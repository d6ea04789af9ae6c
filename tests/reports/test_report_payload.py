"""vskin report and payloads: payload events shaded on the timeline, identified segments overlaid."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
import tomli_w

from tests.cli_helpers import one_error_line, run_cli
from tests.reports.pdf import pdf_text
from tests.reports.synthetic import write_synthetic_dataset
from virtualskin.errors import ReportError
from virtualskin.reports.report import (
    force_page,
    load_report_inputs,
    normalize_events,
    read_payload_segments,
    save_figure,
    summary_pages,
)

PAYLOAD = (3.0, 7.8)
"""[s] the payload event of the dataset."""
SEGMENT = {"start": 3.05, "end": 7.75, "link": "torso_link", "mass": 2.98,
           "com": [0.0, -0.12, 0.1], "inertia": [0.03, 0.02, 0.02, 0.0, 0.0, 0.0],
           "condition_number": 41.0, "explained_share": 0.93}


@pytest.fixture(scope="module")
def payload_dataset(g1, tmp_path_factory):
    """The synthetic dataset (one pull on the torso over 1.0–2.5 s, 8 s) whose estimate also
    carries a 3 kg payload over ``PAYLOAD``: a downward force, no contact, and an event of
    kind ``payload``."""
    path = write_synthetic_dataset(tmp_path_factory.mktemp("ds") / "carried", g1, pulls=1,
                                   duration=8.0)
    estimates = pd.read_parquet(path / "estimates-dynamic.parquet")
    t = estimates["t"].to_numpy()
    carried = (t >= PAYLOAD[0]) & (t <= PAYLOAD[1])
    estimates.loc[carried, "fz"] -= 3.0 * 9.81
    estimates.to_parquet(path / "estimates-dynamic.parquet")
    events = pd.read_parquet(path / "events-dynamic.parquet").assign(kind="contact")
    payload = events.iloc[[0]].assign(start=PAYLOAD[0], end=PAYLOAD[1],
                                      duration=PAYLOAD[1] - PAYLOAD[0], fx=0.0, fy=0.0,
                                      fz=float(estimates.loc[carried, "fz"].mean()),
                                      force_mean_n=29.4, kind="payload")
    pd.concat([events, payload], ignore_index=True).to_parquet(path / "events-dynamic.parquet")
    return path


def _identify_toml(path, segments=(SEGMENT,)) -> None:
    document = {"link": "torso_link", "mass": 2.98, "com": SEGMENT["com"],
                "inertia": SEGMENT["inertia"], "condition_number": 41.0,
                "segments": list(segments)}
    path.write_text(tomli_w.dumps(document))


def test_payload_events_and_segments_in_the_pdf(payload_dataset, g1, tmp_path):
    """The summary and force pages of the report with ``--payload`` (the event pages, 3-D
    drawings, are left out to keep the test short), written as PDFs and read back."""
    document = tmp_path / "identified.toml"
    _identify_toml(document)
    inputs = load_report_inputs(payload_dataset, payload=document)
    summary = _page_text(summary_pages(inputs, g1)[0], tmp_path / "summary.pdf")
    force = _page_text(force_page(inputs), tmp_path / "force.pdf")
    # the summary: the payload event as such, its line, the segments table
    assert "payload: torso_link" in summary
    assert "1 payload event(s), 4.8 s" in summary
    assert "Payload segments" in summary and "identified.toml" in summary
    assert "2.980" in summary and "93 %" in summary and "41" in summary
    # the force timeline: the payload band's label and the segment's link and mass
    assert "payload" in force.replace("payload events", "") and "torso_link 2.98 kg" in force
    assert "Olive bands: payload events" in force and "Dashed frames" in force
    # without --payload no segments (the dataset has no payload.toml); the same events as
    # contacts: no band, no label
    plain = load_report_inputs(payload_dataset)
    assert plain.segments == ()
    variant = plain.variants[0]
    contacts = replace(plain, variants=(replace(variant, events=variant.events.assign(
        kind="contact")),))
    assert "payload" not in _page_text(force_page(contacts), tmp_path / "contacts.pdf")
    assert "payload:" not in _page_text(summary_pages(contacts, g1)[0], tmp_path / "s.pdf")


def _page_text(figure, path) -> str:
    save_figure(figure, path)
    return pdf_text(path)


def test_segments_of_the_datasets_payload_toml(payload_dataset, tmp_path):
    segments = read_payload_segments(_write(tmp_path / "p.toml", [SEGMENT, {
        **SEGMENT, "start": 10.0, "end": 12.5, "link": "left_wrist_yaw_link", "mass": 1.5}]))
    assert [(s.link, s.start, s.end, s.mass) for s in segments] == [
        ("torso_link", 3.05, 7.75, 2.98), ("left_wrist_yaw_link", 10.0, 12.5, 1.5)]
    assert segments[0].explained_share == pytest.approx(0.93)
    own = payload_dataset / "payload.toml"
    try:
        _identify_toml(own)
        inputs = load_report_inputs(payload_dataset)
        assert [s.link for s in inputs.segments] == ["torso_link"]
        assert inputs.segments_source == str(own)
        assert inputs.payload is not None and inputs.payload["mass"] == 2.98
    finally:
        own.unlink()


def _write(path, segments):
    _identify_toml(path, segments)
    return path


@pytest.mark.parametrize(("content", "message"), [
    (None, "does not exist"),
    ("link = 'torso_link'\nmass = [", "cannot read payload file"),
    ("name = 'pickup'\n[[episodes]]\nlink = 'torso_link'\n", "is not an identify document"),
    ("link = 'torso_link'\nmass = 3.0\n", "without --detect"),
    ("segments = 3\n", "must be an array of tables"),
    (tomli_w.dumps({"segments": [{**SEGMENT, "start": 9.0}]}), "segment 1 needs start ≤ end"),
    (tomli_w.dumps({"segments": [{k: v for k, v in SEGMENT.items() if k != "mass"}]}),
     "segment 1 needs"),
])
def test_a_bad_payload_file_is_one_error_line(payload_dataset, tmp_path, content, message):
    path = tmp_path / "payload.toml"
    if content is not None:
        path.write_text(content)
    out = tmp_path / "report.pdf"
    line = one_error_line(run_cli("report", payload_dataset, "-o", out, "--payload", path))
    assert message in line and str(path) in line
    assert not out.exists()
    with pytest.raises(ReportError, match=message):
        read_payload_segments(path)


def test_payload_events_of_an_old_table_read_as_contacts(payload_dataset):
    inputs = load_report_inputs(payload_dataset)
    events = inputs.variants[0].events
    assert events["kind"].tolist() == ["contact", "payload"]
    old = pd.read_parquet(payload_dataset / "events-dynamic.parquet").drop(columns=["kind"])
    assert normalize_events(old, "old")["kind"].tolist() == ["contact", "contact"]
    assert np.isfinite(events["start"]).all()


def test_the_events_of_one_load_are_one_band():
    """A carried load the tracker split where its link changed (wrist, elbow for 70 ms,
    wrist: the tool log) is one band; a second load later is another."""
    from virtualskin.reports.figures import payload_event_spans

    events = pd.DataFrame({"start": [15.526, 17.078, 17.149, 40.0, 1.0],
                           "end": [17.077, 17.148, 30.567, 48.0, 3.0],
                           "kind": ["payload"] * 4 + ["contact"]})
    spans = payload_event_spans(events, "dynamic")
    assert [(s.start, s.end, s.label) for s in spans] == [
        (15.526, 30.567, "payload (dynamic)"), (40.0, 48.0, "payload (dynamic)")]
    assert payload_event_spans(events.drop(columns=["kind"])) == []
