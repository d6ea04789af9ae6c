"""The simulator's CDR record types against ``messages.Encoder``: the same bytes for every alignment."""

from __future__ import annotations

import numpy as np
import pytest

from virtualskin.data.messages import (
    IMU,
    JOINT_STATE,
    ODOMETRY,
    POINT_STAMPED,
    STRING,
    WRENCH_STAMPED,
    Encoder,
)
from virtualskin.data.sim.records import (
    JointStateRecord,
    imu_record,
    odometry_record,
    point_record,
    string_record,
    wrench_record,
)

FRAMES = ["", "a", "ab", "abc", "abcd", "odom", "world", "imu_link", "pelvis_link", "é-frame"]
"""Frame ids of every length modulo 8 (and a non-ASCII one): every padding case."""


def _values(rng: np.random.Generator, n: int) -> list[float]:
    out = [float(x) for x in rng.standard_normal(n) * 10.0 ** rng.integers(-300, 300, n)]
    out[0] = -0.0
    return out


@pytest.mark.parametrize("frame", FRAMES)
def test_stamped_records_are_the_encoder_bytes(frame: str) -> None:
    """WrenchStamped, PointStamped, Imu and Odometry (every child frame length too)."""
    encoder = Encoder("cdr")
    rng = np.random.default_rng(len(frame))
    sec, nanosec = 1_767_225_600, 999_999_999
    header = {"stamp": {"sec": sec, "nanosec": nanosec}, "frame_id": frame}
    v = _values(rng, 16)
    assert wrench_record(frame).pack(sec, nanosec, *v[0:6]) == encoder.encode(
        WRENCH_STAMPED, {"header": header, "wrench": {"force": tuple(v[0:3]),
                                                      "torque": tuple(v[3:6])}})
    assert point_record(frame).pack(sec, nanosec, *v[0:3]) == encoder.encode(
        POINT_STAMPED, {"header": header, "point": tuple(v[0:3])})
    assert imu_record(frame).pack(sec, nanosec, *v[0:10]) == encoder.encode(
        IMU, {"header": header, "orientation": tuple(v[0:4]),
              "angular_velocity": tuple(v[4:7]), "linear_acceleration": tuple(v[7:10])})
    for child in FRAMES:
        assert odometry_record(frame, child).pack(sec, nanosec, *v[0:13]) == encoder.encode(
            ODOMETRY, {"header": header, "child_frame_id": child,
                       "pose": {"pose": {"position": tuple(v[0:3]),
                                         "orientation": tuple(v[3:7])}},
                       "twist": {"twist": {"linear": tuple(v[7:10]),
                                           "angular": tuple(v[10:13])}}})


@pytest.mark.parametrize("count", [0, 1, 2, 3, 29])
def test_joint_state_record_is_the_encoder_bytes(count: int) -> None:
    """Names of every length modulo 4, on frames of every padding case; the arrays as
    float64 arrays (the readings) and as an integer array."""
    rng = np.random.default_rng(count)
    names = [f"joint_{'x' * (k % 5)}{k}" for k in range(count)]
    for frame in FRAMES:
        encoder = Encoder("cdr")  # a fresh one: its names block cache keyed per frame
        arrays = [np.array(_values(rng, count) if count else [], dtype=float)
                  for _ in range(2)] + [np.arange(count)]
        header = {"stamp": {"sec": 7, "nanosec": 12}, "frame_id": frame}
        want = encoder.encode(JOINT_STATE, {"header": header, "name": names,
                                            "position": arrays[0], "velocity": arrays[1],
                                            "effort": arrays[2]})
        assert JointStateRecord(frame, names).pack(7, 12, *arrays) == want


@pytest.mark.parametrize("text", ["", "a", "torso_link", '{"contacts": []}', "é"])
def test_string_record_is_the_encoder_bytes(text: str) -> None:
    assert string_record(text) == Encoder("cdr").encode(STRING, {"data": text})
