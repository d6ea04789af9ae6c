"""``vskin robots`` / ``vskin robot show``: JSON content, plots, one-line errors for bad input."""

from __future__ import annotations

import json

from click.testing import CliRunner

from virtualskin.cli import main


def test_robots_lists_builtins():
    result = CliRunner().invoke(main, ["robots"])
    assert result.exit_code == 0
    assert {line.split()[0] for line in result.output.splitlines()} >= {"g1", "talos", "icub"}


def test_robot_show_g1_json(g1):
    result = CliRunner().invoke(main, ["robot", "show", "g1", "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    assert summary["name"] == "g1"
    assert summary["nq"] == 36 and summary["nv"] == 35
    assert abs(summary["mass"] - g1.mass) < 1e-9
    assert [ft["frame"] for ft in summary["ft"]] == ["left_ankle_roll_link", "right_ankle_roll_link"]
    assert summary["imu"]["frame"] == "imu_in_pelvis"
    assert len(summary["contacts"]) == 2
    assert len(summary["joints"]) == 29
    assert len(summary["links"]) >= 20
    for link in summary["links"]:
        axes = link["ellipsoid"]["semi_axes"]
        assert len(axes) == 3 and all(0.004 < a < 0.5 for a in axes)


def test_robot_show_icub_says_inertia_geometry():
    result = CliRunner().invoke(main, ["robot", "show", "icub"])
    assert result.exit_code == 0, result.output
    assert "from the URDF inertias" in result.output


def test_robot_show_plot(tmp_path):
    path = tmp_path / "g1.png"
    result = CliRunner().invoke(main, ["robot", "show", "g1", "--plot", str(path)])
    assert result.exit_code == 0, result.output
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.glob("*.tmp*"))


def _one_line_error(result, *needles):
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    assert "Traceback" not in result.output
    for needle in needles:
        assert needle in lines[0]


def test_unknown_robot_one_line_error():
    _one_line_error(CliRunner().invoke(main, ["robot", "show", "nosuch"]), "nosuch", "g1")


def test_missing_urdf_one_line_error(tmp_path):
    path = tmp_path / "r.toml"
    path.write_text('name = "r"\nurdf = "missing.urdf"\nbase_link = "a"\nimu_frame = "b"\n'
                    "ft_sensors = []\ncontacts = []\n")
    _one_line_error(CliRunner().invoke(main, ["robot", "show", str(path)]), "missing.urdf")


def test_frame_missing_one_line_error(tmp_path):
    from pathlib import Path

    import virtualskin.models.config as config

    text = (Path(config.__file__).parent / "configs" / "g1.toml").read_text()
    path = tmp_path / "r.toml"
    path.write_text(text.replace('frame = "left_ankle_roll_link"\ncontact',
                                 'frame = "left_ankle_link"\ncontact'))
    _one_line_error(CliRunner().invoke(main, ["robot", "show", str(path)]),
                    "left_ankle_link", "left_ankle_roll_link")
