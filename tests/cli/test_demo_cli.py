"""``vskin demo`` runs the main job end to end and writes a report (short simulation)."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from virtualskin.cli import main


@pytest.mark.slow
def test_demo_writes_a_report(tmp_path):
    result = CliRunner().invoke(main, ["demo", "-o", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "report.pdf").read_bytes()[:5] == b"%PDF-"
    assert "report:" in result.output
