"""What an export reads from a dataset, by column and in row blocks: an estimate, its base pose, the truth.

The robot is posed from the dataset's joint angles ``q.<joint>`` and the base pose of the
estimate's ``state`` stage: the cached ``state`` artifact named in ``estimates-<label>.json``
(``stages.state``) when it is in the dataset's cache and intact, else ``stages.state.run_state``
run again with the parameters that file records. A stock G1 log has no ``base.*`` columns:
its base comes from the IMU and the stance legs, exactly as the estimator saw it.

Memory does not grow with the log beyond a few numbers per sample: each Parquet file is
hashed in chunks and parsed from the same open file, only the columns the export draws are
read (``signals_columns``, ``estimates_columns``), and the signals and estimates are
streamed in blocks of rows (``ExportInputs.blocks``). Whole over the log are only ``t``,
the stamps and the state's base pose (72 bytes per sample). Recomputing the state (no
cached artifact) reads that stage's inputs whole, as the estimator does.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import pandas as pd

from virtualskin.data import schema
from virtualskin.data.dataset import (
    CHECKSUMS,
    Dataset,
    TruthContacts,
    checksum_mismatch,
    read_meta,
    robot_entry,
)
from virtualskin.errors import DataError, ReportError
from virtualskin.models.conventions import FloatArray, IntArray, quat_normalize, quat_wxyz_to_xyzw
from virtualskin.models.robot import RobotModel
from virtualskin.pipeline import dynamics as dyn
from virtualskin.pipeline.cache import StageCache
from virtualskin.pipeline.stages.stance import StanceParams
from virtualskin.pipeline.stages.state import StateParams, run_state

STATE_FROM_CACHE, STATE_RECOMPUTED = "cache", "recomputed"
"""Where an export's base pose came from (``ExportInputs.state_source``)."""
BASE_POSE_COLUMNS = 7
"""Columns of the state's base pose: ``p_WB`` [m] x y z, ``quat_WB`` x y z w."""
HASH_CHUNK = 1 << 20
"""[bytes] read at a time while hashing a table."""
EVENT_COLUMNS = ("start", "end", "link", "link_probability", "slot")
"""The events' columns an export reads (those the table has)."""


# =========================================================================== tables
class Table:
    """One Parquet table of the dataset, opened once, hashed in chunks and parsed from the
    same open file; read by column (``read``) or in blocks of rows (``blocks``)."""

    def __init__(self, path: Path, stream: BinaryIO) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        self.path = path
        try:
            self.file = pq.ParquetFile(stream)
        except (pa.ArrowException, OSError, ValueError) as err:
            raise ReportError(f"{path} cannot be read: {err}") from err
        self.names: tuple[str, ...] = tuple(self.file.schema_arrow.names)
        self.rows = int(self.file.metadata.num_rows)

    def field_type(self, name: str) -> Any:
        return self.file.schema_arrow.field(name).type

    def read(self, columns: Sequence[str]) -> pd.DataFrame:
        """The whole of ``columns`` (those the table has)."""
        import pyarrow as pa

        present = [c for c in columns if c in self.names]
        try:
            return self.file.read(columns=present).to_pandas()
        except (pa.ArrowException, OSError, ValueError) as err:
            raise ReportError(f"{self.path} cannot be read: {err}") from err

    def blocks(self, columns: Sequence[str], rows: int) -> Iterator[pd.DataFrame]:
        """``columns`` in consecutive blocks of exactly ``rows`` rows (the last one
        shorter), whatever the file's row groups."""
        import pyarrow as pa

        present = [c for c in columns if c in self.names]
        pending: list[Any] = []
        held = 0
        try:
            for batch in self.file.iter_batches(batch_size=rows, columns=present,
                                                use_threads=False):
                pending.append(batch)
                held += batch.num_rows
                while held >= rows:
                    table = pa.Table.from_batches(pending)
                    yield table.slice(0, rows).to_pandas()
                    rest = table.slice(rows)
                    pending, held = rest.to_batches(), rest.num_rows
            if held:
                yield pa.Table.from_batches(pending).to_pandas()
        except (pa.ArrowException, OSError) as err:
            raise ReportError(f"{self.path} cannot be read: {err}") from err


def open_table(stack: ExitStack, directory: Path, name: str, record: dict[str, Any]) -> Table:
    """``DIRECTORY/name`` opened on ``stack``, its sha256 (hashed in chunks) checked against
    ``record["checksums"]`` when it records one. Raises ``ReportError`` naming the file."""
    path = directory / name
    try:
        stream = stack.enter_context(open(path, "rb"))
        digest = hashlib.sha256()
        while chunk := stream.read(HASH_CHUNK):
            digest.update(chunk)
        stream.seek(0)
    except OSError as err:
        raise ReportError(f"cannot read {path}: {err.strerror or err}") from err
    expected = (record.get(CHECKSUMS) or {}).get(name)
    if expected is not None and digest.hexdigest() != expected:
        raise ReportError(str(checksum_mismatch(path, expected, digest.hexdigest())))
    return Table(path, stream)


# =========================================================================== inputs
@dataclass(frozen=True)
class Block:
    """Rows ``start .. start + len(t)`` of the export's inputs: ``t`` [s], ``stamps_ns``
    [ns], ``q`` ``(B, nq)`` (the state's base, the dataset's joints), ``q_truth`` ``(B, nq)``
    (None without ``truth.base.*``), ``estimates`` (the estimate's rows, ``estimates_columns``),
    ``truth`` (the true contacts by slot, None without truth)."""

    start: int
    t: FloatArray
    stamps_ns: IntArray
    q: FloatArray
    q_truth: FloatArray | None
    estimates: pd.DataFrame
    truth: TruthContacts | None


@dataclass(frozen=True)
class ExportInputs:
    """Everything an export draws, N samples of the dataset's reference clock.

    ``label``: the estimate's label (the variant, or ``<name>-<variant>``); ``record``: its
    ``estimates-<label>.json`` (``{}`` when absent). ``signals``, ``estimates``: the opened
    tables, read in blocks (``blocks``); ``events``: its events (``EVENT_COLUMNS``, one row
    per event). ``t`` ``(N,)`` [s]; ``stamps_ns`` ``(N,)`` [ns]: each sample on the original
    log's clock (``t0_stamp_ns`` of ``meta.json["clock"]`` plus ``t``). ``base`` ``(N, 7)``:
    the ``state`` stage's base pose (``p_WB`` [m], ``quat_WB`` x y z w); ``state_source``:
    ``cache`` or ``recomputed``. ``truth``: whether the dataset has true contacts;
    ``truth_base``: whether it has the simulator's base (``truth.base.*``).
    """

    directory: Path
    meta: dict[str, Any]
    robot: RobotModel
    label: str
    record: dict[str, Any]
    signals: Table
    estimates: Table
    events: pd.DataFrame
    t: FloatArray
    stamps_ns: IntArray
    base: FloatArray
    state_source: str
    truth: bool
    truth_base: bool

    @property
    def samples(self) -> int:
        return len(self.t)

    def joint_columns(self) -> list[str]:
        return list(schema.joint_columns("q", self.robot.joint_names))

    def signals_columns(self) -> list[str]:
        """The signals' columns the blocks read: ``t``, ``q.<joint>``, the truth's."""
        columns = [schema.TIME, *self.joint_columns()]
        if self.truth:
            for group in schema.truth_slot_columns(self.signals.names):
                columns += [*group.force, *group.point, group.link]
        if self.truth_base:
            columns += list(schema.TRUTH_BASE_COLUMNS[:BASE_POSE_COLUMNS])
        return columns

    def estimates_columns(self) -> list[str]:
        """The estimates' columns the blocks read (those the table has)."""
        names = self.estimates.names
        columns = [schema.TIME, "link", "contact", "margin", schema.CONTACT_COUNT,
                   *schema.ESTIMATE_FORCE_COLUMNS, *schema.ESTIMATE_MOMENT_COLUMNS,
                   *schema.ESTIMATE_POINT_COLUMNS]
        for group in schema.estimate_slot_columns(names):
            columns += [group.link, *group.force, *group.point]
        return [c for c in dict.fromkeys(columns) if c in names]

    def blocks(self, rows: int) -> Iterator[Block]:
        """The inputs in consecutive blocks of ``rows`` samples. Raises ``ReportError`` at
        the first sample whose pose is not finite or whose estimate is not on ``t``."""
        joints = self.joint_columns()
        start = 0
        for signals, estimates in zip(self.signals.blocks(self.signals_columns(), rows),
                                      self.estimates.blocks(self.estimates_columns(), rows),
                                      strict=True):
            stop = start + len(signals)
            t = self.t[start:stop]
            t_est = estimates[schema.TIME].to_numpy(dtype=np.float64)
            if len(estimates) != len(signals) or not np.allclose(t_est, t, rtol=0.0, atol=1e-9):
                raise ReportError(f"the estimates '{self.label}' of {self.directory} do not "
                                  f"match its signals near sample {start}: run `vskin "
                                  "estimate` again")
            q_joints = signals[joints].to_numpy(dtype=np.float64)
            q = np.concatenate([self.base[start:stop], q_joints], axis=1)
            if not np.all(np.isfinite(q)):
                bad = int(np.argmax(~np.all(np.isfinite(q), axis=1)))
                raise ReportError(f"the pose of {self.directory} is not finite at t = "
                                  f"{t[bad]:.3f} s (sample {start + bad}): a base or joint "
                                  "value is NaN")
            yield Block(start=start, t=t, stamps_ns=self.stamps_ns[start:stop], q=q,
                        q_truth=_truth_q(signals, q_joints) if self.truth_base else None,
                        estimates=estimates,
                        truth=(Dataset(path=self.directory, signals=signals, meta=self.meta,
                                       signals_sha256="").truth_contacts()
                               if self.truth else None))
            start = stop


def _truth_q(signals: pd.DataFrame, q_joints: FloatArray) -> FloatArray:
    base = signals[list(schema.TRUTH_BASE_COLUMNS[:BASE_POSE_COLUMNS])].to_numpy(
        dtype=np.float64)
    quat_xyzw = quat_wxyz_to_xyzw(quat_normalize(base[:, 3:7]))
    return np.concatenate([base[:, 0:3], quat_xyzw, q_joints], axis=1)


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


def cached_base(directory: Path, record: dict[str, Any], rows: int) -> FloatArray | None:
    """``(rows, 7)`` the base pose (``q[0..6]``) of the ``state`` artifact the estimate's
    record names, when it is in the cache, intact and of the dataset's length; None
    otherwise. Reads only those columns."""
    import pyarrow.parquet as pq

    key = (record.get("stages") or {}).get("state")
    if not isinstance(key, str):
        return None
    cache = StageCache(directory)
    status, manifest = cache.check("state", key)
    if status != "ok" or manifest is None:
        return None
    data_path, _ = cache.paths("state", key)
    columns = [f"q[{i}]" for i in range(BASE_POSE_COLUMNS)]
    try:
        layout = manifest["description"]["layout"]["q"]
        if len(layout["shape"]) != 1 or int(manifest["description"]["n"]) != rows:
            return None
        base = pq.read_table(data_path, columns=columns).to_pandas().to_numpy(dtype=np.float64)
    except Exception:  # an artifact this code cannot decode: recompute, never fail
        return None
    return base if base.shape == (rows, BASE_POSE_COLUMNS) else None


def state_inputs_columns(robot: RobotModel, names: Sequence[str]) -> list[str]:
    """The signals' columns ``dynamics.signals_from_frame`` reads (those the table has)."""
    columns = [schema.TIME]
    for kind in schema.JOINT_KINDS:
        columns += schema.joint_columns(kind, robot.joint_names)
    for sensor in robot.config.ft_sensors:
        columns += schema.ft_columns(sensor.name)
    columns += [*schema.IMU_COLUMNS, *schema.BASE_COLUMNS]
    present = set(names)
    return [c for c in columns if c in present]


def recomputed_base(robot: RobotModel, signals: Table, record: dict[str, Any]) -> FloatArray:
    """``(N, 7)`` the base pose of the ``state`` stage run again on the dataset."""
    frame = signals.read(state_inputs_columns(robot, signals.names))
    state = run_state(robot, dyn.signals_from_frame(robot, frame), state_params(record))
    return np.ascontiguousarray(state.q[:, 0:BASE_POSE_COLUMNS])


def log_stamps(meta: dict[str, Any], t: FloatArray, first_stamp_ns: int | None) -> IntArray:
    """[ns] each sample on the original log's clock: ``meta.json["clock"]["t0_stamp_ns"]``
    (else the first ``stamp_ns``) plus ``t``."""
    t0 = (meta.get("clock") or {}).get("t0_stamp_ns")
    if not isinstance(t0, int):
        t0 = (first_stamp_ns - round(float(t[0]) * 1e9) if first_stamp_ns is not None
              and len(t) else 0)
    return np.asarray(t0 + np.round(t * 1e9).astype(np.int64), dtype=np.int64)


def _check_signals(directory: Path, meta: dict[str, Any], signals: Table) -> None:
    """The checks of ``data.dataset.load_dataset`` on the table's schema: every required
    column, the truth contacts' types."""
    import pyarrow as pa

    expected = schema.required_columns(meta["joints"], [s["name"] for s in meta["ft_sensors"]])
    missing = [c for c in expected if c not in signals.names]
    if missing:
        raise ReportError(f"{signals.path} lacks required column(s) " + ", ".join(missing[:6])
                          + (" ..." if len(missing) > 6 else ""))
    for k in range(schema.truth_contact_slots(signals.names)):
        for column, axis in zip(schema.truth_contact_columns(k), schema.TRUTH_CONTACT_AXES,
                                strict=True):
            kind = signals.field_type(column)
            ok = (pa.types.is_string(kind) or pa.types.is_large_string(kind) if axis == "link"
                  else pa.types.is_float64(kind))
            if not ok:
                raise ReportError(f"{signals.path}: column {column} is {kind}, not "
                                  + ("strings (link names)" if axis == "link" else "float64"))
    if signals.rows < 2:
        raise ReportError(f"dataset {directory} has {signals.rows} sample(s); an export needs "
                          "at least 2")


@contextmanager
def open_inputs(dataset_path: str | Path, variant: str | None,
                robot: RobotModel | None = None) -> Iterator[ExportInputs]:
    """The ``ExportInputs`` of one estimate of a dataset (module docstring), its tables open
    while the context lasts; ``robot``: a loaded ``RobotModel`` to use instead of loading
    the one the dataset names. Raises ``ReportError`` or ``DataError`` naming what is
    missing or wrong."""
    directory = Path(dataset_path)
    if not directory.is_dir():
        raise DataError(f"dataset {directory} does not exist (or is not a folder)")
    for name in (schema.META_FILE, schema.SIGNALS_FILE):
        if not (directory / name).is_file():
            raise DataError(f"dataset {directory} has no {name}; is it a dataset written by "
                            "vskin convert?")
    meta = read_meta(directory)
    label = choose_label(directory, variant)
    record = _record(directory, label)
    with ExitStack() as stack:
        signals = open_table(stack, directory, schema.SIGNALS_FILE, meta)
        _check_signals(directory, meta, signals)
        estimates = open_table(stack, directory,
                               schema.estimates_path(directory, label).name, record)
        events_name = schema.events_path(directory, label).name
        events = (open_table(stack, directory, events_name, record).read(EVENT_COLUMNS)
                  if (directory / events_name).is_file()
                  else pd.DataFrame(columns=["start", "end", "link"]))
        needed = (schema.TIME, "link", *schema.ESTIMATE_FORCE_COLUMNS,
                  *schema.ESTIMATE_POINT_COLUMNS)
        missing = [c for c in needed if c not in estimates.names]
        if missing:
            raise ReportError(f"the estimates '{label}' of {directory} lack column(s) "
                              f"{', '.join(missing)}: run `vskin estimate` again")
        n = signals.rows
        if estimates.rows != n:
            raise ReportError(f"the estimates '{label}' of {directory} do not match its "
                              f"signals ({estimates.rows} rows for {n} samples): run `vskin "
                              "estimate` again")
        clock = signals.read([schema.TIME])
        t = clock[schema.TIME].to_numpy(dtype=np.float64)
        del clock
        if np.any(np.diff(t) <= 0):
            raise ReportError(f"{signals.path}: column 't' is not strictly increasing")
        first_stamp = None
        if schema.STAMP in signals.names:
            first = next(signals.blocks([schema.STAMP], 1))
            first_stamp = int(first[schema.STAMP].iloc[0])
        robot = robot if robot is not None else RobotModel.load(robot_entry(meta))
        base = cached_base(directory, record, n)
        source = STATE_FROM_CACHE
        if base is None:
            base = recomputed_base(robot, signals, record)
            source = STATE_RECOMPUTED
        truth_group = schema.truth_slot_columns(signals.names)[0]
        truth = all(c in signals.names
                    for c in (truth_group.link, *truth_group.force, *truth_group.point))
        truth_base = all(c in signals.names
                         for c in schema.TRUTH_BASE_COLUMNS[:BASE_POSE_COLUMNS])
        yield ExportInputs(directory=directory, meta=meta, robot=robot, label=label,
                           record=record, signals=signals, estimates=estimates, events=events,
                           t=t, stamps_ns=log_stamps(meta, t, first_stamp), base=base,
                           state_source=source, truth=truth, truth_base=truth_base and truth)
