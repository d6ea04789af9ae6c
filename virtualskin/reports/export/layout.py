"""The Foxglove layout written beside an export: a 3-D panel on the robot and plots of the force.

The layout (``view.layout.json``, Foxglove's "Import layout" format) holds a 3-D panel
following the robot's base frame with the export's scene topics shown and the mesh up axis
set to Z-up (Foxglove turns STL meshes by 90° about x under its default, Y-up; URDF meshes
are Z-up), a plot of ``/vskin/wrench`` force x, y, z and a plot of
``/vskin/contact.force_norm``. Its ``vskin`` entry marks it as virtualskin's
(``LAYOUT_FORMAT``); Foxglove ignores the entry.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from virtualskin.files import Marker, read_json_file

LAYOUT_FORMAT = "virtualskin-export-layout"
"""The ``vskin.format`` of a layout virtualskin wrote."""


def layout_suffix_path(output: Path) -> Path:
    """The layout's path beside export ``output``: ``view.mcap`` → ``view.layout.json``."""
    return Path(output).with_suffix(".layout.json")


def _is_layout(path: Path) -> bool:
    data = read_json_file(path)
    return isinstance(data, dict) and (data.get("vskin") or {}).get("format") == LAYOUT_FORMAT


LAYOUT_MARKER = Marker("Foxglove layout", f"'vskin.format' entry '{LAYOUT_FORMAT}'", _is_layout)
"""How ``check_output`` recognises a layout an export wrote."""


def _plot(title: str, paths: list[str]) -> dict[str, Any]:
    return {"title": title, "paths": [{"value": p, "enabled": True,
                                       "timestampMethod": "receiveTime"} for p in paths],
            "showLegend": True, "legendDisplay": "floating", "showXAxisLabels": True,
            "showYAxisLabels": True, "isSynced": True, "xAxisVal": "timestamp"}


def foxglove_layout(*, base_frame: str, wrench_topic: str, contact_topic: str,
                    scene_topics: list[str], dataset: str, label: str) -> dict[str, Any]:
    """The layout (module docstring) as a JSON-ready dict."""
    three_d = {
        "followTf": base_frame, "followMode": "follow-position",
        "scene": {"meshUpAxis": "z_up", "enableStats": False},
        "topics": {topic: {"visible": True} for topic in scene_topics},
        "layers": {"grid": {"layerId": "foxglove.Grid", "visible": True, "frameId": "vskin/world",
                            "size": 10, "divisions": 10}},
        "cameraState": {"distance": 3.0, "perspective": True, "phi": 60.0, "thetaOffset": 45.0,
                        "targetOffset": [0, 0, 0], "target": [0, 0, 0],
                        "targetOrientation": [0, 0, 0, 1], "fovy": 45, "near": 0.01,
                        "far": 5000},
        "transforms": {}, "publish": {"type": "point"}, "imageMode": {},
    }
    axes = ("x", "y", "z")
    return {
        "configById": {
            "3D!vskin": three_d,
            "Plot!vskin-force": _plot("estimated force [N], world",
                                      [f"{wrench_topic}.wrench.force.{a}" for a in axes]),
            "Plot!vskin-norm": _plot("|F| [N]", [f"{contact_topic}.force_norm"]),
        },
        "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1.0},
        "layout": {"direction": "row", "first": "3D!vskin",
                   "second": {"direction": "column", "first": "Plot!vskin-force",
                              "second": "Plot!vskin-norm", "splitPercentage": 60},
                   "splitPercentage": 62},
        "vskin": {"format": LAYOUT_FORMAT, "format_version": 1, "dataset": dataset,
                  "estimate": label},
    }


def layout_text(layout: dict[str, Any]) -> str:
    """The layout as the JSON text written to disk."""
    return json.dumps(layout, indent=1) + "\n"
