"""``vskin robot show --observability``: the JSON object, the table, the plot, one-line errors."""

from __future__ import annotations

import json

from tests.cli_helpers import one_error_line, run_cli

LEG_LINKS = {f"{side}_{part}_link" for side in ("left", "right")
             for part in ("hip_pitch", "hip_roll", "hip_yaw", "knee", "ankle_pitch")}


def test_json_shape_and_split():
    result = run_cli("robot", "show", "g1-stock", "--observability", "--json")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    assert summary["robot"] == "g1-stock" and summary["stance"] == "left_foot+right_foot"
    links = summary["links"]
    assert len(links) == 28
    for entry in links.values():
        assert {"observable", "condition", "confused_with", "reason"} <= set(entry)
        assert isinstance(entry["observable"], bool)
        assert entry["condition"] is None or isinstance(entry["condition"], float)
        assert isinstance(entry["confused_with"], list) and isinstance(entry["reason"], str)
    assert {name for name, entry in links.items() if not entry["observable"]} == LEG_LINKS
    assert "pelvis" in links["left_knee_link"]["confused_with"]
    assert links["left_knee_link"]["condition"] is None
    assert set(links["pelvis"]["confused_with"]) == LEG_LINKS
    assert "explained exactly by pelvis" in links["left_knee_link"]["reason"]


def test_stance_left_and_g1_with_ft():
    left = json.loads(run_cli("robot", "show", "g1-stock", "--observability", "--stance",
                              "left", "--json").output)
    assert left["stance"] == "left_foot"
    hidden = {name for name, entry in left["links"].items() if not entry["observable"]}
    assert hidden == {link for link in LEG_LINKS if link.startswith("left")}
    g1 = json.loads(run_cli("robot", "show", "g1", "--observability", "--json").output)
    assert all(entry["observable"] for entry in g1["links"].values())


def test_table_and_plot(tmp_path):
    plot = tmp_path / "obs.png"
    result = run_cli("robot", "show", "g1-stock", "--observability", "--plot", plot)
    assert result.exit_code == 0, result.output
    assert "18 of 28 searched links observable" in result.output
    assert "left_knee_link" in result.output and "NO" in result.output
    data = plot.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and b"tEXtSoftware\x00virtualskin" in data[:4096]
    # its own figure is replaced; a PDF works too
    assert run_cli("robot", "show", "g1-stock", "--observability", "--stance", "right",
                   "--plot", plot).exit_code == 0
    pdf = tmp_path / "obs.pdf"
    assert run_cli("robot", "show", "g1", "--observability", "--plot", pdf).exit_code == 0
    assert pdf.read_bytes()[:5] == b"%PDF-"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_bad_inputs_one_error_line(tmp_path):
    line = one_error_line(run_cli("robot", "show", "g1-stock", "--observability", "--stance",
                                  "middle"))
    assert "middle" in line and "both" in line and "left" in line and "right" in line
    foreign = tmp_path / "photo.png"
    foreign.write_bytes(b"\x89PNG\r\n\x1a\n not ours")
    line = one_error_line(run_cli("robot", "show", "g1-stock", "--observability", "--plot",
                                  foreign))
    assert "photo.png" in line and "refusing" in line
    assert foreign.read_bytes() == b"\x89PNG\r\n\x1a\n not ours"
    line = one_error_line(run_cli("robot", "show", "g1", "--plot", tmp_path / "g1.svg"))
    assert ".svg" in line and ".png" in line and ".pdf" in line
    assert not (tmp_path / "g1.svg").exists()


def test_stance_without_observability_is_a_usage_error() -> None:
    from click.testing import CliRunner

    from virtualskin.cli import main

    result = CliRunner().invoke(main, ["robot", "show", "g1", "--stance", "left"])
    assert result.exit_code == 1 and result.output.count("error:") == 1
    assert "--stance applies to --observability only" in result.output
