"""signals_from_frame's one extraction against the columns read one by one: values and layout."""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd
import pytest

from virtualskin.data import schema
from virtualskin.errors import PipelineError
from virtualskin.models.conventions import quat_normalize
from virtualskin.models.robot import RobotModel
from virtualskin.pipeline import dynamics as dyn


def _columns(robot: RobotModel, n: int = 30) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(2)
    columns: dict[str, np.ndarray] = {"t": np.arange(n) * 0.002,
                                      "stamp_ns": np.arange(n) * 2_000_000}
    for kind in schema.JOINT_KINDS:
        for joint in robot.joint_names:
            columns[f"{kind}.{joint}"] = rng.normal(size=n)
    for sensor in robot.config.ft_sensors:
        for name in schema.ft_columns(sensor.name):
            columns[name] = rng.normal(size=n)
    for name in schema.IMU_COLUMNS:
        columns[name] = rng.normal(size=n)
    for name in schema.BASE_COLUMNS:
        columns[name] = rng.normal(size=n)
    return columns


def _tables(robot: RobotModel) -> dict[str, pd.DataFrame]:
    """The same columns as one block per dtype, as one C-ordered float block, and one
    block per column with a text and an integer column among them (the bench's kind)."""
    columns = _columns(robot)
    consolidated = pd.DataFrame(columns)
    floats = pd.DataFrame(np.ascontiguousarray(np.column_stack(list(columns.values()))),
                          columns=list(columns))
    fragmented = pd.DataFrame({"t": columns["t"]})
    with warnings.catch_warnings():  # fragmented on purpose
        warnings.simplefilter("ignore", pd.errors.PerformanceWarning)
        for k, (name, values) in enumerate(columns.items()):
            if name != "t":
                fragmented[name] = values
            if k == 40:
                fragmented["label"] = pd.array(["x"] * len(values), dtype="str")
        fragmented[f"q.{robot.joint_names[0]}"] = np.arange(len(columns["t"]))  # int64
    return {"consolidated": consolidated, "floats": floats, "fragmented": fragmented}


@pytest.mark.parametrize("kind", ["consolidated", "floats", "fragmented"])
def test_one_extraction_equals_the_columns_one_by_one(g1: RobotModel, kind: str) -> None:
    """Each group's array holds the table's columns in the model's order, column-major (the
    layout ``df[names].to_numpy`` then Fortran order gave), whatever the table's blocks."""
    df = _tables(g1)[kind]
    signals = dyn.signals_from_frame(g1, df)

    def read(names: list[str]) -> np.ndarray:
        return np.column_stack([df[name].to_numpy(dtype=float) for name in names])

    joints = list(g1.joint_names)
    for array, kind_name in ((signals.q_joints, "q"), (signals.dq_joints, "dq"),
                             (signals.tau_joints, "tau")):
        np.testing.assert_array_equal(array, read(list(schema.joint_columns(kind_name, joints))))
        assert array.flags.f_contiguous
    for i, sensor in enumerate(g1.config.ft_sensors):
        np.testing.assert_array_equal(signals.ft[:, i],
                                      sensor.sign * read(list(schema.ft_columns(sensor.name))))
    imu = read(list(schema.IMU_COLUMNS))
    np.testing.assert_array_equal(signals.imu_acc, imu[:, 0:3])
    assert signals.imu_acc.flags.f_contiguous
    np.testing.assert_array_equal(signals.imu_quat_wxyz, quat_normalize(imu[:, 6:10]))
    assert signals.base is not None
    np.testing.assert_array_equal(signals.base["pos"], read(list(schema.BASE_COLUMNS))[:, 0:3])


def test_time_comes_with_the_extraction_and_is_checked_first(g1: RobotModel) -> None:
    """``t`` read in the same extraction; a non-increasing ``t`` is named before a missing
    column; a NaN in ``t`` (which the increasing test lets through, as before) takes the
    group-by-group path with the same arrays."""
    df = _tables(g1)["consolidated"]
    signals = dyn.signals_from_frame(g1, df)
    np.testing.assert_array_equal(signals.t, df["t"].to_numpy(dtype=float))
    backwards = df.assign(t=df["t"].to_numpy()[::-1].copy())
    with pytest.raises(PipelineError, match="not strictly increasing"):
        dyn.signals_from_frame(g1, backwards.drop(columns=["imu.ax"]))
    holed = df.copy()
    holed.loc[5, "t"] = np.nan
    other = dyn.signals_from_frame(g1, holed)
    np.testing.assert_array_equal(other.t, holed["t"].to_numpy(dtype=float))
    np.testing.assert_array_equal(other.q_joints, signals.q_joints)
    assert other.q_joints.flags.f_contiguous
