"""The Foxglove export: one estimate of a dataset as an MCAP file (and a layout) to scrub beside its log.

Modules: ``source`` (what an export reads: the estimate's tables, the state stage's base
pose, the truth), ``scene`` (the Foxglove protobuf messages), ``ros2`` (the WrenchStamped
and Contact series in CDR), ``layout`` (the Foxglove layout), ``write`` (``export_dataset``,
streaming, atomic). docs/export.md describes the topics, schemas and frames.
"""

from __future__ import annotations

from virtualskin.reports.export.layout import LAYOUT_MARKER, layout_suffix_path
from virtualskin.reports.export.ros2 import CONTACT_MSG, CONTACT_TYPE, WRENCH_TYPE
from virtualskin.reports.export.scene import FRAME_PREFIX, WORLD_FRAME, frame_of
from virtualskin.reports.export.write import (
    CONTACT_TOPIC,
    CONTACTS_TOPIC,
    DEFAULT_RATE_HZ,
    DEFAULT_SCALE_M_PER_N,
    EXPORT_FORMAT,
    EXPORT_MARKER,
    METADATA_NAME,
    ROBOT_TOPIC,
    TF_TOPIC,
    TRUTH_TOPIC,
    WRENCH_TOPIC,
    ExportSummary,
    export_dataset,
    is_export,
)

__all__ = [
    "CONTACTS_TOPIC",
    "CONTACT_MSG",
    "CONTACT_TOPIC",
    "CONTACT_TYPE",
    "DEFAULT_RATE_HZ",
    "DEFAULT_SCALE_M_PER_N",
    "EXPORT_FORMAT",
    "EXPORT_MARKER",
    "FRAME_PREFIX",
    "LAYOUT_MARKER",
    "METADATA_NAME",
    "ROBOT_TOPIC",
    "TF_TOPIC",
    "TRUTH_TOPIC",
    "WORLD_FRAME",
    "WRENCH_TOPIC",
    "WRENCH_TYPE",
    "ExportSummary",
    "export_dataset",
    "frame_of",
    "is_export",
    "layout_suffix_path",
]
