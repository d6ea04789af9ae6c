"""``vskin simulate calibrate | calibrate-hanging`` and the friction level options, from the command line."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from rosbags.highlevel import AnyReader

from tests.cli_helpers import one_error_line, run_cli
from virtualskin.data.messages import reference_typestore


@pytest.mark.parametrize("flag, value", [("--friction-scale", "-1"), ("--friction-scale", "nan"),
                                         ("--leg-friction-scale", "inf"),
                                         ("--leg-friction-scale", "lots")])
def test_a_bad_friction_level_is_one_error_line_and_writes_nothing(flag: str, value: str,
                                                                    tmp_path: Path) -> None:
    out = tmp_path / "cal.mcap"
    line = one_error_line(run_cli("simulate", "calibrate", "--robot", "g1-stock", flag, value,
                                  "-o", out))
    assert flag in line and value in line
    assert not out.exists()


def test_calibrate_hanging_with_friction_levels_publishes_them_in_the_truth(
        tmp_path: Path) -> None:
    out = tmp_path / "hang.mcap"
    result = run_cli("simulate", "calibrate-hanging", "--robot", "g1-stock", "--duration", "0.2",
                     "--friction-scale", "0.5", "--leg-friction-scale", "0", "-o", out)
    assert result.exit_code == 0, result.output
    with AnyReader([out], default_typestore=reference_typestore("cdr")) as reader:
        connections = [c for c in reader.connections if c.topic == "/truth/joints"]
        messages: list[Any] = [reader.deserialize(raw, c.msgtype)
                               for c, _, raw in reader.messages(connections=connections)]
    (truth,) = [json.loads(m.data) for m in messages]
    joints = truth["joints"]
    assert truth["base"] == "welded"
    assert (truth["friction_scale"], truth["leg_friction_scale"]) == (0.5, 0.0)
    assert joints["left_knee_joint"]["coulomb_nm"] == 0.0  # a leg joint: 2.4 × 0.5 × 0
    assert joints["left_elbow_joint"]["coulomb_nm"] == pytest.approx(0.3)  # 0.6 × 0.5
    assert joints["waist_yaw_joint"]["viscous_nms"] == pytest.approx(0.08)  # 0.16 × 0.5
