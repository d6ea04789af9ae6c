"""schema: the names it gives are the names a conversion writes and a dataset reads."""

from __future__ import annotations

from pathlib import Path

import pytest

from virtualskin.data import load_dataset, schema
from virtualskin.data.convert import convert_log
from virtualskin.data.topicmap import stream_specs
from virtualskin.errors import DataError
from virtualskin.models.robot import RobotModel


def test_a_converted_dataset_has_the_schema_columns_in_order(
        logs: dict[str, Path], g1: RobotModel, tmp_path: Path) -> None:
    dataset = load_dataset(convert_log(logs["mcap"], g1, tmp_path / "ds").path)
    sensors = [s.name for s in g1.config.ft_sensors]
    expected = [*schema.required_columns(g1.joint_names, sensors), *schema.BASE_COLUMNS,
                *schema.TRUTH_BASE_COLUMNS, *schema.TRUTH_FORCE_COLUMNS,
                *schema.TRUTH_POINT_COLUMNS, schema.TRUTH_LINK]
    assert list(dataset.signals.columns) == expected
    assert sorted(p.name for p in dataset.path.iterdir()) == [schema.META_FILE,
                                                              schema.SIGNALS_FILE]
    assert dataset.meta["format"] == schema.DATASET_FORMAT
    assert dataset.meta["format_version"] == schema.DATASET_FORMAT_VERSION
    specs = {s.key: s.columns for s in stream_specs(g1.config, g1.joint_names)}
    assert specs["imu"] == schema.IMU_COLUMNS
    assert specs["ft.left_foot"] == schema.ft_columns("left_foot")
    assert specs["joints"][:len(g1.joint_names)] == schema.joint_columns("q", g1.joint_names)


def test_column_helpers() -> None:
    assert schema.joint_columns("tau", ["a", "b"]) == ("tau.a", "tau.b")
    assert schema.ft_columns("left_foot")[3] == "ft.left_foot.tx"
    assert schema.required_columns([], [])[:2] == [schema.TIME, schema.STAMP]
    with pytest.raises(DataError, match="kinds: q, dq, tau"):
        schema.joint_columns("ddq", ["a"])
    assert len(schema.ESTIMATES_COLUMNS) == len(set(schema.ESTIMATES_COLUMNS)) == 20
    assert len(schema.EVENTS_COLUMNS) == len(set(schema.EVENTS_COLUMNS)) == 28  # ..., kind


def test_file_names_of_a_label(tmp_path: Path) -> None:
    assert schema.estimates_path(tmp_path, "run-dynamic") == tmp_path / "estimates-run-dynamic.parquet"
    assert schema.events_path(tmp_path, "static").name == "events-static.parquet"
    assert schema.params_path(tmp_path, "static").name == "estimates-static.json"
    assert schema.metrics_path(str(tmp_path), "static") == tmp_path / "metrics-static.json"
    for label in ("static", "dynamic", "run-momentum"):
        schema.estimates_path(tmp_path, label).write_bytes(b"")
    schema.params_path(tmp_path, "other").write_text("{}")
    assert schema.estimate_labels(tmp_path) == ["dynamic", "run-momentum", "static"]
