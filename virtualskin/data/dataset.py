"""The Dataset type: a converted log's signals table and metadata, checked on load.

``load_dataset(path)`` reads ``DATASET/signals.parquet`` and ``DATASET/meta.json`` (schema:
docs/dataset.md) into a frozen ``Dataset``; its helpers hand the estimator arrays in model
order (``joint_array("q")``), per sensor (``ft_array("left_foot")``), per group
(``imu_array()``, ``base_array()``) and the simulation truth by contact slot
(``truth_contacts()``).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from virtualskin.data import schema
from virtualskin.errors import DataError

if TYPE_CHECKING:
    import pandas as pd

    from virtualskin.models.conventions import FloatArray

CHECKSUMS = "checksums"
"""``meta.json`` key: ``{file name: sha256 hex}`` of each table the dataset's writer wrote
(``signals.parquet``), checked on load."""


@dataclass(frozen=True)
class TruthContacts:
    """The simulation truth by contact slot, N samples and K slots: ``force`` ``(N, K, 3)``
    [N] and ``point`` ``(N, K, 3)`` [m], world frame, ``link`` ``(N, K)`` (str); an empty
    slot has force 0, point NaN and link ``""``."""

    force: FloatArray
    point: FloatArray
    link: np.ndarray

    @property
    def slots(self) -> int:
        """K."""
        return int(self.link.shape[1])


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


@dataclass(frozen=True)
class Dataset:
    """A converted log.

    ``signals``: one row per sample on the reference clock (columns in docs/dataset.md);
    ``meta``: the parsed meta.json; ``path``: the dataset folder; ``signals_sha256``: the
    sha256 of ``signals.parquet`` as loaded (verified against ``meta.json["checksums"]``).
    """

    path: Path
    signals: pd.DataFrame
    meta: dict[str, Any]
    signals_sha256: str = ""

    # ------------------------------------------------------------------ names
    @property
    def joint_names(self) -> tuple[str, ...]:
        """Joint names in the order of the ``q.*`` columns (the model order at conversion)."""
        return tuple(self.meta["joints"])

    @property
    def ft_sensors(self) -> tuple[str, ...]:
        """Names of the force/torque sensors with ``ft.<name>.*`` columns."""
        return tuple(s["name"] for s in self.meta["ft_sensors"])

    @property
    def has_base(self) -> bool:
        """Whether the log had the robot's own odometry (``base.*`` columns)."""
        return schema.BASE_COLUMNS[0] in self.signals.columns

    @property
    def has_truth(self) -> bool:
        """Whether simulation truth (``truth.*`` columns) is present."""
        return any(c.startswith(schema.TRUTH_PREFIX) for c in self.signals.columns)

    @property
    def t(self) -> FloatArray:
        """Time since the first row ``(N,)`` [s]."""
        return self.signals[schema.TIME].to_numpy(dtype=np.float64)

    @property
    def stamp_ns(self) -> np.ndarray:
        """ROS time of each row ``(N,)`` [ns]."""
        return self.signals[schema.STAMP].to_numpy(dtype=np.int64)

    # ------------------------------------------------------------------ arrays
    def joint_columns(self, kind: str, joint_names: Sequence[str] | None = None) -> list[str]:
        """Column names ``kind.<joint>`` (kind: q, dq or tau) in model order, or in the order
        of ``joint_names`` (each must be in the dataset)."""
        names = self.joint_names if joint_names is None else tuple(joint_names)
        columns = list(schema.joint_columns(kind, names))
        missing = [n for n in names if n not in self.joint_names]
        if missing:
            raise DataError(f"dataset {self.path} has no joint(s) " + ", ".join(missing)
                            + "; joints: " + ", ".join(self.joint_names))
        return columns

    def joint_array(self, kind: str, joint_names: Sequence[str] | None = None) -> FloatArray:
        """Joint positions [rad], velocities [rad/s] or torques [N·m] ``(N, n_joints)``."""
        return self._array(self.joint_columns(kind, joint_names))

    def ft_array(self, sensor: str) -> FloatArray:
        """Wrench of a force/torque sensor ``(N, 6)``: force [N], torque [N·m], in the sensor
        frame, as the log reports it: multiply by the config's ``sign`` (also in
        ``meta["ft_sensors"]``) for the wrench exerted by what lies below on the robot."""
        if sensor not in self.ft_sensors:
            raise DataError(f"force/torque sensor '{sensor}' does not exist in {self.path}; "
                            "sensors: " + ", ".join(self.ft_sensors))
        return self._array(list(schema.ft_columns(sensor)))

    def imu_array(self) -> FloatArray:
        """IMU ``(N, 10)``: proper acceleration [m/s²] and angular velocity [rad/s] in the
        sensor frame, then orientation quaternion w x y z."""
        return self._array(list(schema.IMU_COLUMNS))

    def base_array(self, truth: bool = False) -> FloatArray:
        """Base state ``(N, 13)`` as nav_msgs/Odometry: position [m] and quaternion w x y z
        in the odometry frame, linear [m/s] and angular [rad/s] velocity in the base frame;
        ``truth=True`` for the simulator's truth."""
        return self._array(list(schema.TRUTH_BASE_COLUMNS if truth else schema.BASE_COLUMNS))

    def truth_contacts(self) -> TruthContacts:
        """The true contacts by slot (``truth.<k>.*`` columns); a dataset without them (a
        log without ``/truth/contacts``) gives its single truth (``truth.fx`` …,
        ``truth.link``) as one slot. Raises ``DataError`` when it has no truth of contacts."""
        groups = schema.truth_slot_columns(self.signals.columns)
        missing = [c for c in (groups[0].link, *groups[0].force, *groups[0].point)
                   if c not in self.signals.columns]
        if missing:
            raise DataError(f"dataset {self.path} has no truth of contacts (no column "
                            + ", ".join(missing[:3]) + "): it is not from a simulated log")
        n = len(self.signals)
        force, point = np.zeros((n, len(groups), 3)), np.zeros((n, len(groups), 3))
        link = np.empty((n, len(groups)), dtype=object)
        for k, columns in enumerate(groups):
            force[:, k] = self._array(list(columns.force))
            point[:, k] = self._array(list(columns.point))
            link[:, k] = self.signals[columns.link].fillna("").astype(str).to_numpy()
        return TruthContacts(force, point, link)

    def columns(self, prefix: str) -> list[str]:
        """Column names starting with ``prefix`` (``"ft.left_foot."``, ``"truth."``)."""
        return [c for c in self.signals.columns if c.startswith(prefix)]

    def _array(self, columns: list[str]) -> FloatArray:
        missing = [c for c in columns if c not in self.signals.columns]
        if missing:
            raise DataError(f"dataset {self.path} has no column(s) " + ", ".join(missing[:6])
                            + (" ..." if len(missing) > 6 else ""))
        return self.signals[columns].to_numpy(dtype=np.float64)


def load_dataset(path: str | Path, *, log: Callable[[str], None] | None = _stderr) -> Dataset:
    """Load and check a dataset folder written by ``vskin convert``.

    Checks ``meta.json`` (format, version, the type of every field the code reads:
    ``META_FIELDS``) and the sha256 of ``signals.parquet`` against ``meta.json["checksums"]``:
    the file is read once, hashed and parsed from the same bytes, and the digest is kept
    (``Dataset.signals_sha256``, the estimator's key of the dataset). A dataset without
    checksums (written before they were recorded) loads with one warning through ``log``
    (default: stderr; None: silent). Raises ``DataError`` naming the file and what is wrong.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.is_dir():
        raise DataError(f"dataset {path} does not exist (or is not a folder)")
    meta_path, signals_path = path / schema.META_FILE, path / schema.SIGNALS_FILE
    for file in (meta_path, signals_path):
        if not file.is_file():
            raise DataError(f"dataset {path} has no {file.name}; is it a dataset written by "
                            "vskin convert?")
    meta = read_meta(path)
    data, digest = read_verified(path, schema.SIGNALS_FILE, meta)
    if digest is None:
        digest = hashlib.sha256(data).hexdigest()
        if log is not None:
            log(f"warning: {meta_path} records no checksum of {schema.SIGNALS_FILE} (a "
                "dataset written before virtualskin recorded them): its bytes cannot be "
                "verified; convert the log again to protect it")
    try:
        table = pq.read_table(pa.BufferReader(data))
    except (pa.ArrowException, OSError, ValueError) as err:
        raise DataError(f"{signals_path} cannot be read: {err}") from err
    signals: pd.DataFrame = table.to_pandas()
    expected = schema.required_columns(meta["joints"], [s["name"] for s in meta["ft_sensors"]])
    missing = [c for c in expected if c not in signals.columns]
    if missing:
        raise DataError(f"{signals_path} lacks required column(s) " + ", ".join(missing[:6])
                        + (" ..." if len(missing) > 6 else ""))
    _check_truth_contacts(signals, signals_path)
    return Dataset(path=path, signals=signals, meta=meta, signals_sha256=digest)


def _check_truth_contacts(signals: pd.DataFrame, signals_path: Path) -> None:
    """The ``truth.<k>.*`` columns hold numbers, and strings for their links."""
    import pandas as pd

    for k in range(schema.truth_contact_slots(signals.columns)):
        for column, axis in zip(schema.truth_contact_columns(k), schema.TRUTH_CONTACT_AXES,
                                strict=True):
            values = signals[column]
            text = axis == "link"
            ok = (pd.api.types.is_string_dtype(values) if text
                  else pd.api.types.is_float_dtype(values))
            if not ok:
                raise DataError(f"{signals_path}: column {column} is {values.dtype}, not "
                                + ("strings (link names)" if text else "float64"))


# =========================================================================== meta.json
def read_meta(path: str | Path) -> dict[str, Any]:
    """The checked ``meta.json`` of dataset folder ``path``: valid JSON, a virtualskin
    dataset of this format version, every field of ``META_FIELDS`` of the right type (finite
    numbers). Raises ``DataError`` naming the file and the field."""
    meta_path = Path(path) / schema.META_FILE
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except OSError as err:
        raise DataError(f"cannot read {meta_path}: {err.strerror or err}") from err
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DataError(f"{meta_path} is not valid JSON: {err}") from err
    if not isinstance(meta, dict) or meta.get("format") != schema.DATASET_FORMAT:
        raise DataError(f"{meta_path} is not virtualskin dataset metadata")
    if meta.get("format_version") != schema.DATASET_FORMAT_VERSION:
        raise DataError(f"{Path(path)} is a dataset of format version "
                        f"{meta.get('format_version')!r}; this virtualskin reads version "
                        f"{schema.DATASET_FORMAT_VERSION}: convert the log again")
    for key, (required, check) in META_FIELDS.items():
        if key not in meta:
            if required:
                raise DataError(f"{meta_path} lacks '{key}'")
            continue
        problem = check(meta[key])
        if problem is not None:
            raise DataError(f"{meta_path}: '{key}' {problem}")
    return meta


def _kind(value: Any) -> str:
    text = json.dumps(value, default=str)
    return f"{text[:40] + '...' if len(text) > 40 else text} ({type(value).__name__})"


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _names(value: Any) -> str | None:
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        return f"is {_kind(value)}, not a list of names"
    return None


def _texts(value: Any) -> str | None:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        return f"is {_kind(value)}, not a list of strings"
    return None


def _mapping(value: Any) -> str | None:
    return None if isinstance(value, dict) else f"is {_kind(value)}, not a table"


def _records(value: Any) -> str | None:
    if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
        return f"is {_kind(value)}, not a list of tables"
    return None


def _ft_sensors(value: Any) -> str | None:
    problem = _records(value)
    if problem is not None:
        return problem
    for i, sensor in enumerate(value):
        if not (isinstance(sensor.get("name"), str) and sensor["name"]):
            return f"[{i}]['name'] is {_kind(sensor.get('name'))}, not a sensor name"
        if "sign" in sensor and not (_is_number(sensor["sign"]) and abs(sensor["sign"]) == 1):
            return f"[{i}]['sign'] is {_kind(sensor['sign'])}, not 1 or -1"
    return None


_CLOCK_FIELDS: dict[str, tuple[str, Callable[[Any], bool]]] = {
    "rows": ("a whole number >= 0", lambda v: isinstance(v, int) and not isinstance(v, bool)
             and v >= 0),
    "duration_s": ("a finite number >= 0 [s]", lambda v: _is_number(v) and v >= 0),
    "rate_hz": ("null or a finite number > 0 [Hz]", lambda v: v is None or (_is_number(v)
                                                                           and v > 0)),
    "t0_stamp_ns": ("a whole number [ns]", lambda v: isinstance(v, int)
                    and not isinstance(v, bool)),
    "reference": ("null or a stream name", lambda v: v is None or isinstance(v, str)),
}


def _clock(value: Any) -> str | None:
    problem = _mapping(value)
    if problem is not None:
        return problem
    for key, (what, valid) in _CLOCK_FIELDS.items():
        if key in value and not valid(value[key]):
            return f"['{key}'] is {_kind(value[key])}, not {what}"
    return None


def _source(value: Any) -> str | None:
    return None if isinstance(value, str | dict) else f"is {_kind(value)}, not a table"


def _truth(value: Any) -> str | None:
    problem = _mapping(value)
    if problem is None and value.get("payload") is not None and not isinstance(
            value["payload"], dict):
        return f"['payload'] is {_kind(value['payload'])}, not a table"
    return problem


def truth_payload_times(meta: Mapping[str, Any]) -> tuple[float | None, float | None]:
    """The true payload's ``(attach, detach)`` [s, dataset time] from ``meta``'s
    ``truth.payload`` (the midpoints of the simulator's support ramps); ``None`` for one
    present from the log's start / until its end, and ``(None, None)`` without a payload."""
    truth = meta.get("truth")
    payload = truth.get("payload") if isinstance(truth, Mapping) else None
    if not isinstance(payload, Mapping):
        return None, None

    def time(key: str) -> float | None:
        value = payload.get(key)
        if value is None:
            return None
        if isinstance(value, bool) or not _is_number(value):
            raise DataError(f"meta.json truth.payload.{key} is {_kind(value)}, not a time [s] "
                            "or null")
        return float(value)

    return time("attach"), time("detach")


def _checksums(value: Any) -> str | None:
    if not isinstance(value, dict) or not all(
            isinstance(k, str) and isinstance(v, str) and _SHA256.fullmatch(v)
            for k, v in value.items()):
        return f"is {_kind(value)}, not a table of file names to sha256 hex digests"
    return None


_SHA256 = re.compile("[0-9a-f]{64}")
META_FIELDS: dict[str, tuple[bool, Callable[[Any], str | None]]] = {
    "joints": (True, _names),
    "ft_sensors": (True, _ft_sensors),
    "clock": (True, _clock),
    "streams": (True, _mapping),
    "source": (False, _source),
    "gaps": (False, _records),
    "warnings": (False, _texts),
    "truth": (False, _truth),
    "virtualskin_version": (False, lambda v: None if isinstance(v, str)
                            else f"is {_kind(v)}, not a version string"),
    CHECKSUMS: (False, _checksums),
}
"""The fields of ``meta.json`` that virtualskin reads: required or not, and the check of
their type (a message, or None when valid)."""


# =========================================================================== checksums
def table_checksums(directory: str | Path, names: Sequence[str] = (schema.SIGNALS_FILE,)
                    ) -> dict[str, str]:
    """``{name: sha256 hex}`` of the files ``names`` in ``directory``: what a dataset's
    writer records in ``meta.json["checksums"]`` (``CHECKSUMS``)."""
    return {name: file_sha256(Path(directory) / name) for name in names}


def file_sha256(path: str | Path) -> str:
    """sha256 of a file's bytes (hex), read in blocks."""
    digest = hashlib.sha256()
    try:
        with open(path, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
    except OSError as err:
        raise DataError(f"cannot read {path}: {err.strerror or err}") from err
    return digest.hexdigest()


def checksum_mismatch(path: Path, expected: str, actual: str) -> DataError:
    """The error of a file whose bytes differ from what its writer recorded."""
    return DataError(f"{path} is corrupt: its sha256 is {actual}, but its dataset recorded "
                     f"{expected} when it was written; convert the log again (or restore "
                     "the file)")


def read_verified(directory: str | Path, name: str, meta: Mapping[str, Any]
                  ) -> tuple[bytes, str | None]:
    """The bytes of ``DIRECTORY/name`` and their sha256 when ``meta["checksums"]`` records
    one (None when it records none). Raises ``DataError`` naming the file and both digests
    when they differ."""
    path = Path(directory) / name
    expected = (meta.get(CHECKSUMS) or {}).get(name)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise DataError(f"cannot read {path}: {err.strerror or err}") from err
    if expected is None:
        return data, None
    actual = hashlib.sha256(data).hexdigest()
    if actual != expected:
        raise checksum_mismatch(path, expected, actual)
    return data, actual


def verify_tables(directory: str | Path) -> str | None:
    """Why the dataset at ``directory`` cannot be trusted (its ``meta.json`` invalid, a
    table missing, or a table whose sha256 differs from ``meta.json["checksums"]``, or no
    checksums recorded), or None when every table is intact. Reads each table once."""
    try:
        meta = read_meta(directory)
        checksums = meta.get(CHECKSUMS) or {}
        if schema.SIGNALS_FILE not in checksums:
            return f"{Path(directory) / schema.META_FILE} records no checksum of the signals"
        for name, expected in checksums.items():
            actual = file_sha256(Path(directory) / name)
            if actual != expected:
                return str(checksum_mismatch(Path(directory) / name, expected, actual))
    except DataError as err:
        return str(err)
    return None


def robot_entry(meta: Mapping[str, Any]) -> str:
    """The robot a dataset's ``meta.json`` names, for ``RobotModel.load``.

    ``meta["robot"]`` is a name or config path (a string), or a table as ``vskin convert``
    writes it (``name``, ``config``): its ``config`` when that file exists, else its
    ``name``. Raises DataError when the entry is missing or of the wrong type.
    """
    hint = "; pass the robot explicitly (--robot NAME)"
    if "robot" not in meta:
        raise DataError("the dataset's meta.json names no robot (it has no 'robot')" + hint)
    entry = meta["robot"]
    where = "'robot'"
    if isinstance(entry, Mapping):
        config, name = entry.get("config"), entry.get("name")
        if isinstance(config, str) and config and Path(config).is_file():
            return config
        entry, where = name, "'robot'/'name'"
    if entry is None:
        raise DataError(f"the dataset's meta.json names no robot ({where} is missing or null)"
                        + hint)
    if not isinstance(entry, str):
        raise DataError(f"the dataset's meta.json {where} is of type {type(entry).__name__}, not a "
                        "robot name" + hint)
    if not entry:
        raise DataError(f"the dataset's meta.json {where} is empty" + hint)
    return entry
