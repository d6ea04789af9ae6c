"""What an export reads from a dataset: one estimate's tables, the base pose of its state stage, the truth.

The robot is posed from the dataset's joint angles ``q.<joint>`` and the base pose of the
estimate's ``state`` stage: the cached ``state`` artifact named in ``estimates-<label>.json``
(``stages.state``) when it is in the dataset's cache and intact, else ``stages.state.run_state``
run again with the parameters that file records. A stock G1 log has no ``base.*`` columns:
its base comes from the IMU and the stance legs, exactly as the estimator saw it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from virtualskin.data import schema
from virtualskin.data.dataset import Dataset, TruthContacts, load_dataset, read_verified, robot_entry
from virtualskin.errors import DataError, ReportError
from virtualskin.models.conventions import FloatArray, IntArray, quat_normalize, quat_wxyz_to_xyzw
from virtualskin.models.robot import RobotModel
from virtualskin.pipeline import dynamics as dyn
from virtualskin.pipeline.cache import StageCache, decode
from virtualskin.pipeline.stages.stance import StanceParams
from virtualskin.pipeline.stages.state import State, StateParams, run_state

STATE_FROM_CACHE, STATE_RECOMPUTED = "cache", "recomputed"
"""Where an export's base pose came from (``ExportInputs.state_source``)."""


@dataclass(frozen=True)
class ExportInputs:
    """Everything an export draws, N samples of the dataset's reference clock.

    ``label``: the estimate's label (the variant, or ``<name>-<variant>``); ``record``: its
    ``estimates-<label>.json`` (``{}`` when absent). ``estimates``, ``events``: its tables
    (``data.schema``). ``q`` ``(N, nq)``: Pinocchio
    configurations, base pose of the ``state`` stage and the dataset's joint angles;
    ``state_source``: ``cache`` or ``recomputed``. ``stamps_ns`` ``(N,)`` [ns]: each
    sample on the original log's clock (``t0_stamp_ns`` of ``meta.json["clock"]`` plus
    ``t``). ``truth``: the true contacts by slot (None without truth); ``q_truth``
    ``(N, nq)``: the simulator's base (``truth.base.*``) with the same joints, None
    without it.
    """

    dataset: Dataset
    robot: RobotModel
    label: str
    record: dict[str, Any]
    estimates: pd.DataFrame
    events: pd.DataFrame
    q: FloatArray
    state_source: str
    stamps_ns: IntArray
    truth: TruthContacts | None
    q_truth: FloatArray | None

    @property
    def t(self) -> FloatArray:
        """[s] the dataset's time of each sample."""
        return np.asarray(self.dataset.signals[schema.TIME].to_numpy(dtype=np.float64))


def choose_label(directory: Path, variant: str | None) -> str:
    """The estimate label to export: ``variant`` when the dataset has it; without one, the
    only estimate, else ``dynamic``. Raises ``ReportError`` (no estimates: run ``vskin
    estimate`` first; an unknown or ambiguous choice lists the labels there are)."""
    labels = schema.estimate_labels(directory)
    if not labels:
        raise ReportError(f"dataset {directory} has no estimates: run `vskin estimate "
                          f"{directory}` first")
    if variant is None:
        if len(labels) == 1:
            return labels[0]
        if "dynamic" in labels:
            return "dynamic"
        raise ReportError(f"dataset {directory} has several estimates; choose one with "
                          "--variant: " + ", ".join(labels))
    if variant not in labels:
        raise ReportError(f"dataset {directory} has no estimate '{variant}'; estimates: "
                          + ", ".join(labels))
    return variant


def _read_table(directory: Path, name: str, record: dict[str, Any]) -> pd.DataFrame:
    """A Parquet table of the dataset, its sha256 checked against the estimate's record."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        data, _ = read_verified(directory, name, record)
        return pq.read_table(pa.BufferReader(data)).to_pandas()
    except DataError as err:
        raise ReportError(str(err)) from err
    except (pa.ArrowException, OSError, ValueError) as err:
        raise ReportError(f"{directory / name} cannot be read: {err}") from err


def _record(directory: Path, label: str) -> dict[str, Any]:
    path = schema.params_path(directory, label)
    if not path.is_file():
        return {}
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise ReportError(f"{path} cannot be read: {err}") from err
    return record if isinstance(record, dict) else {}


def state_params(record: dict[str, Any]) -> StateParams:
    """The ``state`` stage's parameters an estimate's record holds (the defaults for those
    it does not). Raises ``ReportError`` naming a parameter that does not fit."""
    given = (record.get("params") or {}).get("state") or {}
    try:
        stance = StanceParams(**(given.get("stance") or {}))
        rest = {k: v for k, v in given.items() if k != "stance"}
        return StateParams(**rest, stance=stance)
    except TypeError as err:
        raise ReportError(f"the estimate's state parameters do not fit this virtualskin: "
                          f"{err}; estimate again") from err


def cached_state(directory: Path, record: dict[str, Any], rows: int, nq: int) -> State | None:
    """The ``state`` artifact the estimate's record names, when it is in the cache, intact
    and of the dataset's length; None otherwise."""
    key = (record.get("stages") or {}).get("state")
    if not isinstance(key, str):
        return None
    cache = StageCache(directory)
    status, manifest = cache.check("state", key)
    if status != "ok" or manifest is None:
        return None
    data_path, _ = cache.paths("state", key)
    try:
        state = decode(State, pd.read_parquet(data_path), manifest["description"])
    except Exception:  # an artifact this code cannot decode: recompute, never fail
        return None
    if state.q.shape != (rows, nq):
        return None
    return state


def log_stamps(dataset: Dataset) -> IntArray:
    """[ns] each sample on the original log's clock: ``meta.json["clock"]["t0_stamp_ns"]``
    (else the first ``stamp_ns``) plus ``t``."""
    t = dataset.signals[schema.TIME].to_numpy(dtype=np.float64)
    t0 = (dataset.meta.get("clock") or {}).get("t0_stamp_ns")
    if not isinstance(t0, int):
        stamps = dataset.signals[schema.STAMP].to_numpy(dtype=np.int64)
        t0 = int(stamps[0]) - round(float(t[0]) * 1e9) if len(stamps) else 0
    return np.asarray(t0 + np.round(t * 1e9).astype(np.int64), dtype=np.int64)


def _truth(dataset: Dataset, q_joints: FloatArray) -> tuple[TruthContacts | None, FloatArray | None]:
    try:
        truth = dataset.truth_contacts()
    except DataError:
        return None, None
    columns = dataset.signals.columns
    if not all(c in columns for c in schema.TRUTH_BASE_COLUMNS[:7]):
        return truth, None
    base = dataset.signals[list(schema.TRUTH_BASE_COLUMNS[:7])].to_numpy(dtype=np.float64)
    quat_xyzw = quat_wxyz_to_xyzw(quat_normalize(base[:, 3:7]))
    return truth, np.concatenate([base[:, 0:3], quat_xyzw, q_joints], axis=1)


def read_inputs(dataset_path: str | Path, variant: str | None,
                robot: RobotModel | None = None) -> ExportInputs:
    """The ``ExportInputs`` of one estimate of a dataset (module docstring); ``robot``: a
    loaded ``RobotModel`` to use instead of loading the one the dataset names. Raises
    ``ReportError`` or ``DataError`` naming what is missing or wrong."""
    directory = Path(dataset_path)
    dataset = load_dataset(directory, log=None)
    label = choose_label(directory, variant)
    record = _record(directory, label)
    estimates = _read_table(directory, schema.estimates_path(directory, label).name, record)
    events_name = schema.events_path(directory, label).name
    events = (_read_table(directory, events_name, record) if (directory / events_name).is_file()
              else pd.DataFrame(columns=list(schema.EVENTS_COLUMNS)))
    needed = (schema.TIME, "link", *schema.ESTIMATE_FORCE_COLUMNS, *schema.ESTIMATE_POINT_COLUMNS)
    missing = [c for c in needed if c not in estimates.columns]
    if missing:
        raise ReportError(f"the estimates '{label}' of {directory} lack column(s) "
                          f"{', '.join(missing)}: run `vskin estimate` again")
    n = len(dataset.signals)
    t = dataset.signals[schema.TIME].to_numpy(dtype=np.float64)
    t_est = estimates[schema.TIME].to_numpy(dtype=np.float64)
    if len(t_est) != n or not np.allclose(t_est, t, rtol=0.0, atol=1e-9):
        raise ReportError(f"the estimates '{label}' of {directory} do not match its signals "
                          f"({len(estimates)} rows for {n} samples): run `vskin estimate` again")
    robot = robot if robot is not None else RobotModel.load(robot_entry(dataset.meta))
    signals = dyn.signals_from_frame(robot, dataset.signals)
    state = cached_state(directory, record, n, robot.nq)
    source = STATE_FROM_CACHE
    if state is None:
        state = run_state(robot, signals, state_params(record))
        source = STATE_RECOMPUTED
    q = np.concatenate([state.q[:, 0:7], signals.q_joints], axis=1)
    if not np.all(np.isfinite(q)):
        bad = int(np.argmax(~np.all(np.isfinite(q), axis=1)))
        raise ReportError(f"the pose of {directory} is not finite at t = {t[bad]:.3f} s "
                          f"(sample {bad}): a base or joint value is NaN")
    truth, q_truth = _truth(dataset, signals.q_joints)
    return ExportInputs(dataset=dataset, robot=robot, label=label, record=record,
                        estimates=estimates, events=events, q=q, state_source=source,
                        stamps_ns=log_stamps(dataset), truth=truth, q_truth=q_truth)
