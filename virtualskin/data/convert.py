"""Convert a robot log into a dataset: ``signals.parquet`` on one clock plus ``meta.json``.

``convert_log`` streams the log once (``LogReader.message_groups``): every message of a
mapped topic is turned into a row of its stream (``topicmap``; a topic of the standard types
in batches, ``logs.fastdecode``), stamped with its header stamp (log time when it has no
header or a zero stamp), sorted within a bounded window and resampled onto the reference
clock chunk by chunk (``align``); each chunk is written as a Parquet row group. Memory is
bounded by the chunk size, not the log length. The dataset is written into a temporary
folder next to the target (``files.temp_dir``: it records its owner's pid and host) and
swapped into place at the end (``files.move_into_place``), so a failure or an interrupt
leaves no dataset, and a crash leaves the old or the new one. ``--overwrite`` replaces only
a dataset that virtualskin wrote (``DATASET_MARKER``) and never an input. The schema is in
docs/dataset.md.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from virtualskin.data import schema
from virtualskin.data.align import Aligner, StreamBuffer, stamp_notes
from virtualskin.data.dataset import CHECKSUMS, table_checksums
from virtualskin.data.logs import LogReader, RawMessage, open_log
from virtualskin.data.logs.fastdecode import JointBatch, VectorBatch, batch_decoder
from virtualskin.data.messages import FAST_FIELDS, STRING, Encoding, fast_decoder
from virtualskin.data.topicmap import (
    ROLES,
    Extractor,
    StreamSpec,
    TopicMap,
    build_extractor,
    canonical_path,
    load_topic_map,
    stream_specs,
)
from virtualskin.errors import DataError
from virtualskin.files import (
    Marker,
    check_output,
    filesystem_error,
    move_into_place,
    read_json_file,
    temp_dir,
)

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel


DECODE_MODES: tuple[str, ...] = ("batch", "message")
"""How ``convert_log`` decodes the standard types: ``batch`` (a topic's messages in batches
of ``BATCH_MESSAGES``, vectorized over their bytes when their layout is constant,
``data.logs.fastdecode``) or ``message`` (one message at a time); both give the same
dataset."""
BATCH_MESSAGES = 4096
"""Messages of one topic decoded together (memory: a few MB whatever the log's length)."""
ROW_GROUP_ROWS = 8192
"""Rows of signals.parquet per row group (at least; the resampled chunks are buffered)."""
CONTACTS_KEY = "truth.contacts"
"""The stream of ``/truth/contacts``: JSON per sample, turned into ``truth.<k>.*`` columns."""
CONTACTS_FORMAT = ('{"contacts": [{"slot": k, "link": "...", "force": [fx, fy, fz], '
                   '"point": [px, py, pz]}, ...]}')
"""What every ``/truth/contacts`` message holds (docs/dataset.md, "Truth of several contacts")."""

TruthContactEntry = tuple[int, str, tuple[float, float, float], tuple[float, float, float]]
"""One parsed true contact: slot, link, force [N] and point [m], world frame."""


@dataclass(frozen=True)
class ConvertResult:
    """What a conversion produced: the dataset folder, its row count and span [s], the
    number of log messages read, the warnings it printed and its metadata."""

    path: Path
    rows: int
    duration_s: float
    messages: int
    warnings: tuple[str, ...]
    meta: dict[str, Any]
    batched: int = 0
    """Messages decoded in vectorized batches (the rest: one at a time)."""


def convert_log(
    log: str | Path,
    robot: RobotModel | str | Path,
    output: str | Path,
    *,
    reference: str | None = None,
    rate_hz: float | None = None,
    topic_map: TopicMap | str | Path | None = None,
    salvage: bool = False,
    allow_nan: bool = False,
    overwrite: bool = False,
    sort_window_s: float = 0.5,
    chunk_messages: int = 20_000,
    progress: Callable[[float], None] | None = None,
    decode: str = "batch",
) -> ConvertResult:
    """Convert ``log`` (MCAP, ROS 1 bag, ROS 2 bag) for ``robot`` into dataset ``output``.

    ``reference``: topic whose stamps are the clock (default: the joint states);
    ``rate_hz``: a uniform clock instead [Hz]. ``topic_map``: a ``TopicMap`` or a TOML
    path. ``salvage``: convert the readable part of a truncated log. ``allow_nan``: keep
    NaN (and non-finite) values as NaN instead of failing. ``overwrite``: replace an
    existing dataset. ``sort_window_s``: how far out of order (by stamp) messages may
    arrive and still be sorted in [s]. ``progress``: called with the fraction read.
    ``decode``: one of ``DECODE_MODES``.
    """
    from virtualskin.models.robot import RobotModel

    log, output = Path(log), Path(output)
    if rate_hz is not None and reference is not None:
        raise DataError("give a reference topic or a rate, not both")
    if rate_hz is not None and not (math.isfinite(rate_hz) and rate_hz > 0):
        raise DataError(f"rate must be a positive number of Hz, got {rate_hz}")
    if not log.exists():
        raise DataError(f"log {log} does not exist")
    if decode not in DECODE_MODES:
        raise DataError(f"decode mode '{decode}' is not one of " + ", ".join(DECODE_MODES))
    model = robot if isinstance(robot, RobotModel) else RobotModel.load(robot)
    tmap = (load_topic_map(topic_map) if isinstance(topic_map, (str, Path)) else topic_map)
    read = [log, *robot_files(model), *([tmap.source] if tmap and tmap.source else [])]
    target = check_output(output, DATASET_MARKER, overwrite=overwrite, inputs=read)
    with open_log(log, salvage=salvage) as reader:
        job = _Conversion(reader, model, tmap, reference, rate_hz, allow_nan,
                          int(sort_window_s * 1e9), chunk_messages, progress,
                          batched=decode == "batch")
        try:
            tmpdir = temp_dir(target)
        except OSError as err:
            raise filesystem_error(err, f"write dataset {output}") from err
        try:
            meta = job.run(tmpdir / schema.SIGNALS_FILE)
            meta["source"]["sha256"] = sha256_of(log)
            meta[CHECKSUMS] = table_checksums(tmpdir)  # checked by load_dataset
            (tmpdir / schema.META_FILE).write_text(json.dumps(meta, indent=2, allow_nan=False) + "\n")
            move_into_place(tmpdir, target)  # the old or the new dataset, at every instant
        except OSError as err:
            shutil.rmtree(tmpdir, ignore_errors=True)
            raise filesystem_error(err, f"write dataset {output}") from err
        except BaseException:
            shutil.rmtree(tmpdir, ignore_errors=True)
            raise
    return ConvertResult(output, meta["clock"]["rows"], meta["clock"]["duration_s"],
                         job.messages, tuple(job.warnings), meta, job.batched)


def robot_files(model: RobotModel) -> list[Path]:
    """The files a robot model is read from (its TOML config and its URDF): inputs that an
    output may not replace or lie in."""
    return [p for p in (model.config.source, model.config.urdf) if p is not None]


def is_virtualskin_dataset(path: Path) -> bool:
    """Whether ``path`` is a dataset folder that virtualskin wrote: its ``meta.json`` (a
    regular file, not a link) says ``"format": "virtualskin-dataset"``. Reads that file only."""
    if path.is_symlink() or not path.is_dir():
        return False
    meta = read_json_file(path / schema.META_FILE)
    return isinstance(meta, dict) and meta.get("format") == schema.DATASET_FORMAT


DATASET_MARKER = Marker("dataset", f'meta.json with "format": "{schema.DATASET_FORMAT}"',
                        is_virtualskin_dataset)
"""What ``convert --overwrite`` (and every command that writes a dataset) may replace."""


def sha256_of(path: Path) -> str:
    """SHA-256 of a log file, or of a bag folder's files (names and contents, sorted)."""
    digest = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for file in files:
        if path.is_dir():
            digest.update(str(file.relative_to(path)).encode() + b"\0")
        with file.open("rb") as stream:
            for block in iter(lambda: stream.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


class _Conversion:
    """One conversion's state: streams, extractors, the aligner and the Parquet writer."""

    def __init__(self, reader: LogReader, model: RobotModel, tmap: TopicMap | None,
                 reference: str | None, rate_hz: float | None, allow_nan: bool,
                 window_ns: int, chunk_messages: int,
                 progress: Callable[[float], None] | None, batched: bool = True) -> None:
        self.reader = reader
        self.model = model
        self.config = model.config
        self.tmap = tmap
        self.rate_hz = rate_hz
        self.allow_nan = allow_nan
        self.chunk_messages = max(1000, chunk_messages)
        self.progress = progress
        self.warnings: list[str] = []
        self.messages = 0
        self.rows = 0
        self.payload: tuple[int, str] | None = None
        self.joints_truth: str | None = None
        topics = reader.topics
        specs = stream_specs(self.config, model.joint_names, tmap, topics)
        missing = [s for s in specs if s.required and s.topic not in topics]
        if missing:
            what = "; ".join(f"{s.topic} ({s.key})" for s in missing)
            listed = ", ".join(f"{t} [{i.msgtype}]" for t, i in sorted(topics.items()))
            raise DataError(f"{reader.path} lacks topics the robot {self.config.name} needs: "
                            f"{what}; topics in the log: {listed or '(none)'}; map others "
                            "with --topic-map" + (f"; the log is damaged: "
                                                  f"{reader.truncation.describe()}"
                                                  if reader.truncation is not None else ""))
        self.specs = [s for s in specs if s.topic in topics]
        self.contact_slots = 0
        contacts = next((s for s in self.specs if s.key == CONTACTS_KEY), None)
        if contacts is not None:
            self.contact_slots = self._count_contact_slots(contacts)
            columns = tuple(c for k in range(self.contact_slots)
                            for c in schema.truth_contact_columns(k))
            self.specs = [replace(s, columns=columns) if s is contacts else s
                          for s in self.specs]
        self.contact_links = {column for k in range(self.contact_slots)
                              for column, axis in zip(schema.truth_contact_columns(k),
                                                      schema.TRUTH_CONTACT_AXES, strict=True)
                              if axis == "link"}
        self.payload_spec = next((s for s in self.specs if s.key == "truth.payload"), None)
        self.payload_extractor = (
            build_extractor(self.payload_spec, topics[self.payload_spec.topic], reader)
            if self.payload_spec is not None else None)
        self.joints_spec = next((s for s in self.specs if s.key == "truth.joints"), None)
        self.joints_extractor = (
            build_extractor(self.joints_spec, topics[self.joints_spec.topic], reader)
            if self.joints_spec is not None else None)
        self.column_specs = [s for s in self.specs
                             if s.key not in ("truth.payload", "truth.joints")]
        self.extractors: dict[str, Extractor] = {
            s.key: build_extractor(s, topics[s.topic], reader, model.joint_names)
            for s in self.column_specs}
        self.buffers = {
            s.key: StreamBuffer(s.key, self.extractors[s.key].width, window_ns, s.quat_columns)
            for s in self.column_specs}
        self.reference_key = self._reference_key(reference)
        required = [s.key for s in self.column_specs if s.required]
        self.aligner = Aligner(self.buffers, required, self.reference_key, rate_hz,
                               idle_ns=2 * window_ns + 2_000_000_000)
        self.handlers: dict[str, list[tuple[Extractor, StreamBuffer]]] = {}
        for s in self.column_specs:
            self.handlers.setdefault(s.topic, []).append(
                (self.extractors[s.key], self.buffers[s.key]))
        self.batched = 0
        self.batch_plans: dict[str, tuple[Callable[[Sequence[Any]], Any], list[_RowPlan]]] = {}
        if batched:
            for topic in self.handlers:
                plan = self._batch_plan(topic, [s for s in self.column_specs
                                                if s.topic == topic])
                if plan is not None:
                    self.batch_plans[topic] = plan
        self.pending: dict[str, tuple[list[int], list[Any]]] = {
            t: ([], []) for t in self.batch_plans}
        """Per batched topic, the log times [ns] and data of its messages not decoded yet."""

    def _batch_plan(self, topic: str, specs: list[StreamSpec]
                    ) -> tuple[Callable[[Sequence[Any]], Any], list[_RowPlan]] | None:
        """How a topic's messages are decoded in batches, or None (one at a time): every
        stream of the topic takes the fast path of a standard type, with no field check or
        counter clock."""
        info = self.reader.topics[topic]
        encoding: Encoding = "cdr" if info.encoding == "cdr" else "ros1"
        if info.msgtype == STRING and all(
                s.kind == "text" and self.extractors[s.key].decoder == "fast" for s in specs):
            return _text_decoder(encoding), [_TextRows() for _ in specs]
        decoder = batch_decoder(info.msgtype, encoding)
        if decoder is None:
            return None
        plans: list[_RowPlan] = []
        for spec in specs:
            extractor = self.extractors[spec.key]
            if (extractor.decoder != "fast" or spec.kind == "text"
                    or spec.stamp_counter is not None
                    or any(msgtype == info.msgtype for msgtype, _, _ in spec.expect)):
                return None
            if spec.kind == "joints":
                plans.append(_JointRows(self.model.joint_names))
                continue
            index: list[int] = []
            for role, size in ROLES[spec.kind]:
                prefix = canonical_path(extractor.fields[role][0]) + "."
                picks = [i for i, name in enumerate(FAST_FIELDS[info.msgtype])
                         if name.startswith(prefix)]
                if len(picks) != size:
                    return None
                if role == "quaternion":
                    picks = picks[3:4] + picks[0:3]  # x y z w -> w x y z
                index.extend(picks)
            plans.append(_VectorRows(np.array(index, dtype=np.intp)))
        return decoder, plans

    def _count_contact_slots(self, spec: StreamSpec) -> int:
        """The contact slots ``/truth/contacts`` uses (the largest slot + 1, at least 1), from
        a pass over its messages that checks each one (``parse_truth_contacts``)."""
        extractor = build_extractor(spec, self.reader.topics[spec.topic], self.reader)
        most_slots = len(self.model.links)  # one contact per link
        slots, first_ns = 1, None
        for raw in self.reader.messages([spec.topic]):
            first_ns = raw.log_time_ns if first_ns is None else first_ns
            try:
                entries = parse_truth_contacts(str(extractor(raw)[1]), most_slots)
            except (ValueError, struct.error, IndexError, UnicodeDecodeError) as err:
                raise DataError(
                    f"{spec.topic} at log time {raw.log_time_ns} ns (t = "
                    f"{(raw.log_time_ns - first_ns) / 1e9:.3f} s after its first message) "
                    f"is not the truth of the contacts: {err}; each message holds JSON "
                    f"{CONTACTS_FORMAT}") from err
            slots = max([slots, *(slot + 1 for slot, _, _, _ in entries)])
        return slots

    def _reference_key(self, reference: str | None) -> str | None:
        if self.rate_hz is not None:
            return None
        if reference is None:
            return "joints"
        for spec in self.column_specs:
            if spec.topic == reference and spec.kind != "text":
                return spec.key
        choices = ", ".join(dict.fromkeys(s.topic for s in self.column_specs if s.kind != "text"))
        raise DataError(f"reference topic '{reference}' is not one of the converted streams' "
                        f"topics; choices: {choices}")

    # ---------------------------------------------------------------- the pass
    def run(self, parquet_path: Path) -> dict[str, Any]:
        import pyarrow as pa
        import pyarrow.parquet as pq

        fields = [pa.field(schema.TIME, pa.float64()), pa.field(schema.STAMP, pa.int64())]
        for spec in self.column_specs:
            fields.extend(pa.field(c, self._column_type(spec, c)) for c in spec.columns)
        self.schema = pa.schema(fields)
        self.writer = pq.ParquetWriter(parquet_path, self.schema, compression="zstd")
        self._group: list[Any] = []  # tables of the row group being filled
        try:
            self._read()
            self._emit(final=True)
        finally:
            self.writer.close()
        self._check()
        return self._meta()

    def _column_type(self, spec: StreamSpec, column: str) -> Any:
        """The Arrow type of one column: strings for text streams and the contacts' links."""
        import pyarrow as pa

        text = spec.kind == "text" and (spec.key != CONTACTS_KEY or column in self.contact_links)
        return pa.string() if text else pa.float64()

    def _read(self) -> None:
        handlers = self.handlers
        topics = set(handlers)
        if self.payload_spec is not None:
            topics.add(self.payload_spec.topic)
        payload_topic = self.payload_spec.topic if self.payload_spec else None
        joints_topic = self.joints_spec.topic if self.joints_spec else None
        if joints_topic is not None:
            topics.add(joints_topic)
        chunk = self.chunk_messages
        pending = self.pending
        count = 0
        make = tuple.__new__  # RawMessage(...) without its Python-level __new__
        for _, groups in self.reader.message_groups(topics):
            read = 0
            for topic, (msgtype, encoding, times, datas) in groups.items():
                read += len(times)
                batch = pending.get(topic)
                if batch is not None:
                    batch[0].extend(times)
                    batch[1].extend(datas)
                    if len(batch[0]) >= BATCH_MESSAGES:
                        self._flush_topic(topic)
                    continue
                entries = handlers.get(topic)
                for log_time, data in zip(times, datas, strict=True):
                    raw = make(RawMessage, (topic, msgtype, log_time, data, encoding))
                    if entries is not None:
                        for extractor, buffer in entries:
                            _add_one(extractor, buffer, raw)
                    if topic == payload_topic and self.payload_extractor is not None:
                        self.payload = (raw.log_time_ns, str(self.payload_extractor(raw)[1]))
                    if topic == joints_topic and self.joints_extractor is not None:
                        self.joints_truth = str(self.joints_extractor(raw)[1])
            count += read
            if count // chunk > (count - read) // chunk:  # every chunk_messages messages
                self._emit(final=False)
                if self.progress is not None:
                    self.progress(self.reader.progress)
        self.messages = count
        self._flush_batches()
        if self.progress is not None:
            self.progress(1.0)

    def _flush_batches(self) -> None:
        for topic in self.pending:
            self._flush_topic(topic)

    def _flush_topic(self, topic: str) -> None:
        """Decode the pending messages of one topic into its streams' buffers: vectorized
        when the batch's layout is constant and its first row equals the per-message
        decoder's, else message by message."""
        times, datas = self.pending[topic]
        if not times:
            return
        self.pending[topic] = ([], [])
        info = self.reader.topics[topic]
        raws = [RawMessage(topic, info.msgtype, t, d, info.encoding)
                for t, d in zip(times[:1], datas[:1], strict=True)]  # the first, checked
        decoder, plans = self.batch_plans[topic]
        decoded = decoder(datas)
        log_times = np.array(times, dtype=np.int64)
        for (extractor, buffer), plan in zip(self.handlers[topic], plans, strict=True):
            rows = None if decoded is None else plan.rows(decoded)
            if rows is not None:
                stamp, first = _decode_one(extractor, raws[0])
                if isinstance(decoded, _Texts):
                    same = stamp is None and first == rows[0]
                else:
                    same = stamp == decoded.stamps_ns[0] and np.array_equal(
                        np.asarray(first, np.float64), rows[0], equal_nan=True)
                if not same:
                    rows = None  # cannot happen for a constant layout; stay exact regardless
            if rows is None or decoded is None:
                for t, d in zip(times, datas, strict=True):
                    _add_one(extractor, buffer, RawMessage(topic, info.msgtype, t, d,
                                                           info.encoding))
                continue
            if isinstance(decoded, _Texts):  # no header: log time
                buffer.add_many(log_times, rows)
                self.batched += len(times) if plan is plans[0] else 0
                continue
            stamps = decoded.stamps_ns
            zero = stamps == 0
            if zero.any():
                stamps = np.where(zero, log_times, stamps)
                buffer.stats.zero_stamps += int(zero.sum())
            buffer.add_many(stamps, rows)
            self.batched += len(times) if plan is plans[0] else 0

    def _nan_pending(self) -> bool:
        return not self.allow_nan and any(b.stats.nan_count for b in self.buffers.values())

    def _emit(self, final: bool) -> None:
        """Resample and write the rows now computable, one bounded chunk at a time (a
        pending NaN error still consumes them, so that the buffers stay trimmed)."""
        self._flush_batches()
        for times, blocks in self.aligner.step(final):
            if not self._nan_pending():
                self._write_rows(times, blocks)
        if final:
            self._flush_group()

    def _flush_group(self) -> None:
        """Write the buffered chunks as one Parquet row group (its metadata stays in memory
        until the file closes: few large groups keep it small)."""
        import pyarrow as pa

        if self._group:
            table = pa.concat_tables(self._group)
            self.writer.write_table(table, row_group_size=len(table))
            self._group = []

    def _write_rows(self, times: np.ndarray, blocks: dict[str, Any]) -> None:
        import pyarrow as pa

        first = self.aligner.first_row_ns
        assert first is not None
        arrays: dict[str, Any] = {schema.TIME: (times - first) / 1e9, schema.STAMP: times}
        for spec in self.column_specs:
            block = blocks[spec.key]
            if spec.key == CONTACTS_KEY:
                arrays.update(contact_columns_of(block, self.contact_slots))
                continue
            if spec.kind == "text":
                arrays[spec.columns[0]] = block
                continue
            for i, column in enumerate(spec.columns):
                arrays[column] = block[:, i]
        if schema.TRUTH_POINT_COLUMNS[0] in arrays:
            no_force = np.zeros(len(times), bool)
            if schema.TRUTH_FORCE_COLUMNS[0] in arrays:
                force = np.stack([arrays[c] for c in schema.TRUTH_FORCE_COLUMNS], 1)
                no_force |= np.all(force == 0.0, axis=1)
            if schema.TRUTH_LINK in arrays:
                no_force |= arrays[schema.TRUTH_LINK] == ""
            for c in schema.TRUTH_POINT_COLUMNS:
                arrays[c] = np.where(no_force, np.nan, arrays[c])
        table = pa.Table.from_arrays(
            [pa.array(arrays[f.name], type=f.type) for f in self.schema], schema=self.schema)
        self._group.append(table)
        self.rows += len(times)
        if sum(len(t) for t in self._group) >= ROW_GROUP_ROWS:
            self._flush_group()

    # ---------------------------------------------------------------- checks and meta
    def _log_start(self) -> int:
        firsts = [b.stats.first_ns for b in self.buffers.values() if b.stats.first_ns is not None]
        return min(firsts) if firsts else 0

    def _check(self) -> None:
        empty = [s for s in self.column_specs if s.required and not self.buffers[s.key].stats.kept]
        if empty:
            raise DataError(f"{self.reader.path}: no usable messages on "
                            + ", ".join(f"{s.topic} ({s.key})" for s in empty))
        start = self._log_start()
        if self._nan_pending():
            total = sum(b.stats.nan_count for b in self.buffers.values())
            first = min(b.stats.nan_first_ns for b in self.buffers.values()
                        if b.stats.nan_first_ns is not None)
            per_column = []
            for spec in self.column_specs:
                for col, n in sorted(self.buffers[spec.key].stats.nan_columns.items()):
                    per_column.append(f"{spec.columns[col]} ({n})")
            shown = ", ".join(per_column[:6]) + (", ..." if len(per_column) > 6 else "")
            raise DataError(f"{total} NaN or non-numeric values in {self.reader.path}: {shown}; "
                            f"the first at {(first - start) / 1e9:.3f} s into the log (stamp "
                            f"{first} ns); pass --allow-nan to keep them as NaN")
        if self.rows == 0:
            spans = ", ".join(
                f"{k} [{((self.buffers[k].stats.first_ns or 0) - start) / 1e9:.3f}, "
                f"{((self.buffers[k].stats.last_ns or 0) - start) / 1e9:.3f}] s"
                for k in self.aligner.required)
            raise DataError(f"{self.reader.path}: the required streams never overlap in time "
                            f"({spans})")
        notes: list[tuple[str, str, str, str]] = []
        for spec in self.column_specs:
            buffer = self.buffers[spec.key]
            if not buffer.stats.kept:
                notes.append((spec.topic, spec.key, "empty", "no messages; the columns are NaN"))
            if self.extractors[spec.key].stamp_source == "log_time" and spec.kind != "text":
                notes.append((spec.topic, spec.key, "log_time",
                              "no header stamp; log time is used as the clock"))
            notes.extend((spec.topic, spec.key, rule, text) for rule, text in
                         stamp_notes(buffer.stats, buffer.window_ns).items())
            notes.extend((spec.topic, spec.key, rule, text) for rule, text in
                         self.extractors[spec.key].notes.items())
        self.warnings.extend(per_topic_warnings(notes))
        self.warnings.extend(self.reader.warnings)
        if self.reader.truncation is not None:
            self.warnings.append("salvaged: " + self.reader.truncation.describe())

    def _meta(self) -> dict[str, Any]:
        from virtualskin import __version__

        first = self.aligner.first_row_ns or 0
        last = self.aligner.last_row_ns or first

        def rel(ns: int | None) -> float | None:
            return None if ns is None else (ns - first) / 1e9

        streams: dict[str, Any] = {}
        gaps: list[dict[str, Any]] = []
        columns: dict[str, list[str]] = {}
        for spec in self.column_specs:
            stats = self.buffers[spec.key].stats
            extractor = self.extractors[spec.key]
            info = self.reader.topics[spec.topic]
            columns.setdefault(spec.topic, []).extend(spec.columns)
            streams[spec.key] = {
                "topic": spec.topic, "msgtype": info.msgtype, "encoding": info.encoding,
                "required": spec.required, "decoder": extractor.decoder,
                "stamp_source": extractor.stamp_source,
                "fields": {k: list(v) for k, v in extractor.fields.items()},
                "columns": list(spec.columns),
                "received": stats.received, "kept": stats.kept, "rate_hz": stats.rate_hz,
                "period_s": None if stats.period_ns is None else stats.period_ns / 1e9,
                "first_t": rel(stats.first_ns), "last_t": rel(stats.last_ns),
                "duplicates": stats.duplicates, "late_dropped": stats.late,
                "reordered": stats.reordered, "zero_stamps": stats.zero_stamps,
                "gap_count": stats.gap_count, "missing_estimate": stats.missing,
                "nan_values": stats.nan_count,
                "nan_first_t": rel(stats.nan_first_ns),
            }
            for start, end, missing in stats.gaps:
                gaps.append({"stream": spec.key, "topic": spec.topic, "start_t": rel(start),
                             "end_t": rel(end), "duration_s": (end - start) / 1e9,
                             "missing": missing})
        meta: dict[str, Any] = {
            "format": schema.DATASET_FORMAT,
            "format_version": schema.DATASET_FORMAT_VERSION,
            "virtualskin_version": __version__,
            "source": {
                "path": str(self.reader.path.resolve()), "format": self.reader.format,
                "sha256": "", "messages_read": self.messages,
                "truncation": (self.reader.truncation.as_dict()
                               if self.reader.truncation is not None else None),
            },
            "robot": {"name": self.config.name,
                      "config": str(self.config.source) if self.config.source else None,
                      "sha256": self.config.sha256},
            "topic_map": (str(self.tmap.source) if self.tmap and self.tmap.source else None),
            "joints": list(self.model.joint_names),
            "ft_sensors": [{"name": s.name, "frame": s.frame, "topic": s.topic, "sign": s.sign}
                           for s in self.config.ft_sensors],
            "clock": {
                "reference": self.reference_key,
                "reference_topic": next((s.topic for s in self.column_specs
                                         if s.key == self.reference_key), None),
                "rate_hz": self.rate_hz, "t0_stamp_ns": first, "rows": self.rows,
                "duration_s": (last - first) / 1e9,
                "filled_rows": self.aligner.filled_rows,
            },
            "columns": columns,
            "streams": streams,
            "gaps": gaps,
            "warnings": list(self.warnings),
        }
        if self.payload is not None:
            meta["truth"] = {"payload": _payload_in_dataset_time(
                _parse_payload(self.payload[1]), (self.payload[0] - first) / 1e9)}
        if self.joints_truth is not None:
            meta["truth_joints"] = _parse_payload(self.joints_truth, "/truth/joints")
        return _json_safe(meta)


def _decode_one(extractor: Extractor, raw: RawMessage) -> tuple[int | None, Any]:
    """One message through its stream's extractor; its decoding errors as DataError."""
    try:
        return extractor(raw)
    except (ValueError, struct.error, IndexError, UnicodeDecodeError) as err:
        raise DataError(f"a {raw.msgtype} message on {raw.topic} at log time "
                        f"{raw.log_time_ns} ns cannot be decoded: {err}") from err


def _add_one(extractor: Extractor, buffer: StreamBuffer, raw: RawMessage) -> None:
    """Decode one message into its stream's buffer (log time when it has no stamp)."""
    stamp, row = _decode_one(extractor, raw)
    if stamp is None:
        stamp = raw.log_time_ns
    elif stamp == 0:
        stamp = raw.log_time_ns
        buffer.stats.zero_stamps += 1
    buffer.add(stamp, row)


@dataclass(frozen=True)
class _Texts:
    """The strings of a batch of String messages."""

    texts: list[str]


def _text_decoder(encoding: Encoding) -> Callable[[Sequence[Any]], _Texts | None]:
    """Strings of a batch of String messages (their lengths vary: one at a time, but
    without the per-message bookkeeping)."""
    decode = fast_decoder(STRING, encoding)
    assert decode is not None

    def texts(datas: Sequence[Any]) -> _Texts | None:
        try:
            return _Texts([decode(data)[1] for data in datas])
        except (ValueError, struct.error, IndexError, UnicodeDecodeError):
            return None  # the per-message path names the message
    return texts


class _RowPlan:
    """A decoded batch -> the (n, width) rows of one stream, or None (decode one at a time)."""

    def rows(self, batch: VectorBatch | JointBatch | _Texts) -> np.ndarray | None:
        raise NotImplementedError


class _TextRows(_RowPlan):
    """A text stream's rows: its strings, as an object array."""

    def rows(self, batch: VectorBatch | JointBatch | _Texts) -> np.ndarray | None:
        if not isinstance(batch, _Texts):
            return None
        out = np.empty(len(batch.texts), dtype=object)
        out[:] = batch.texts
        return out


class _VectorRows(_RowPlan):
    """Rows picked from a fixed-size type's numbers (``index`` into ``FAST_FIELDS``)."""

    def __init__(self, index: np.ndarray) -> None:
        self.index = index

    def rows(self, batch: VectorBatch | JointBatch | _Texts) -> np.ndarray | None:
        if not isinstance(batch, VectorBatch):
            return None
        return batch.values[:, self.index]


class _JointRows(_RowPlan):
    """Joint states reordered by name into model order: q, dq, tau."""

    def __init__(self, joint_names: Sequence[str]) -> None:
        self.joint_names = tuple(joint_names)
        self._index: dict[tuple[str, ...], np.ndarray | None] = {}

    def rows(self, batch: VectorBatch | JointBatch | _Texts) -> np.ndarray | None:
        if not isinstance(batch, JointBatch):
            return None
        names = batch.names
        if batch.position.shape[1] != len(names) or batch.velocity.shape[1] != len(
                names) or batch.effort.shape[1] != len(names):
            return None  # the per-message path says what is missing
        if names not in self._index:
            where = {name: i for i, name in enumerate(names)}
            self._index[names] = (np.array([where[j] for j in self.joint_names], np.intp)
                                  if all(j in where for j in self.joint_names) else None)
        index = self._index[names]
        if index is None:
            return None
        return np.concatenate((batch.position[:, index], batch.velocity[:, index],
                               batch.effort[:, index]), axis=1)


def per_topic_warnings(notes: Sequence[tuple[str, str, str, str]]) -> list[str]:
    """One warning per rule and topic from ``(topic, stream key, rule, sentence)`` notes,
    naming the streams that use the topic (a topic feeding several streams reports once)."""
    grouped: dict[tuple[str, str], dict[str, list[str]]] = {}
    for topic, key, rule, text in notes:
        grouped.setdefault((topic, rule), {}).setdefault(text, []).append(key)
    out = []
    for (topic, _), texts in grouped.items():
        if len(texts) == 1:
            ((text, keys),) = texts.items()
            out.append(f"{topic} ({', '.join(keys)}): {text}")
        else:
            out.append(f"{topic}: " + "; ".join(f"{text} ({', '.join(keys)})"
                                                for text, keys in texts.items()))
    return out


def _triple(value: Any, what: str) -> tuple[float, float, float]:
    if (not isinstance(value, list) or len(value) != 3
            or not all(isinstance(x, int | float) and not isinstance(x, bool)
                       and math.isfinite(x) for x in value)):
        raise ValueError(f"{what} is {value!r}, not a list of 3 finite numbers")
    return float(value[0]), float(value[1]), float(value[2])


def parse_truth_contacts(text: str, most_slots: int) -> list[TruthContactEntry]:
    """The contacts of one ``/truth/contacts`` message (``CONTACTS_FORMAT``): slots distinct
    integers in ``0 … most_slots − 1``, links non-empty strings, forces and points 3 finite
    numbers. Raises ``ValueError`` saying what is wrong."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"not JSON ({err}): {text[:80]!r}") from err
    if not isinstance(data, dict) or not isinstance(data.get("contacts"), list):
        raise ValueError(f"not a table with a list 'contacts': {text[:80]!r}")
    out: list[TruthContactEntry] = []
    for i, entry in enumerate(data["contacts"]):
        where = f"contacts[{i}]"
        if not isinstance(entry, dict):
            raise ValueError(f"{where} is {entry!r}, not a table")
        slot = entry.get("slot")
        if isinstance(slot, bool) or not isinstance(slot, int) or not 0 <= slot < most_slots:
            raise ValueError(f"{where}.slot is {slot!r}, not an integer in 0..{most_slots - 1}")
        if any(slot == other for other, _, _, _ in out):
            raise ValueError(f"{where}.slot {slot} is used twice")
        link = entry.get("link")
        if not isinstance(link, str) or not link:
            raise ValueError(f"{where}.link is {link!r}, not a link name")
        out.append((slot, link, _triple(entry.get("force"), f"{where}.force"),
                    _triple(entry.get("point"), f"{where}.point")))
    return out


def contact_columns_of(texts: Sequence[str], slots: int) -> dict[str, np.ndarray]:
    """The ``truth.<k>.*`` columns (k < ``slots``) of ``/truth/contacts`` messages ``texts``
    (one per row; ``""``: none yet): an empty slot has force 0, point NaN and link ``""``."""
    n = len(texts)
    force = np.zeros((n, slots, 3))
    point = np.full((n, slots, 3), np.nan)
    link = np.full((n, slots), "", dtype=object)
    parsed: dict[str, list[TruthContactEntry]] = {}
    for i, text in enumerate(texts):
        if not text:
            continue
        entries = parsed.get(text)
        if entries is None:
            entries = parsed[text] = parse_truth_contacts(text, slots)
        for slot, name, f, p in entries:
            force[i, slot], point[i, slot], link[i, slot] = f, p, name
    out: dict[str, np.ndarray] = {}
    for k in range(slots):
        values = {"fx": force[:, k, 0], "fy": force[:, k, 1], "fz": force[:, k, 2],
                  "px": point[:, k, 0], "py": point[:, k, 1], "pz": point[:, k, 2],
                  "link": link[:, k]}
        out.update(zip(schema.truth_contact_columns(k),
                       (values[axis] for axis in schema.TRUTH_CONTACT_AXES), strict=True))
    return out


def _parse_payload(text: str, topic: str = "/truth/payload") -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise DataError(f"{topic} does not hold JSON: {err}: {text[:80]!r}") from err


PAYLOAD_TIMES = ("attach", "detach")
"""The ``/truth/payload`` keys that are times: seconds after the message's own stamp in the
log, dataset time in meta.json."""


def _payload_in_dataset_time(payload: Any, offset: float) -> Any:
    """The ``/truth/payload`` content with its ``attach``/``detach`` [s] moved from the
    message's clock (seconds after its log time) to dataset time (``offset`` [s]: the
    message's log time minus the dataset's t0); null and absent keys stay so."""
    if not isinstance(payload, dict):
        return payload
    out = dict(payload)
    for key in PAYLOAD_TIMES:
        value = out.get(key)
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise DataError(f"/truth/payload: '{key}' must be a number of seconds or null, "
                            f"got {value!r}")
        out[key] = float(value) + offset
    return out


def _json_safe(value: Any) -> Any:
    """NaN/inf floats become None so that meta.json is strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def required_topics(model: RobotModel, topic_map: TopicMap | None = None
                    ) -> Sequence[StreamSpec]:
    """The streams a conversion of ``model`` expects, required and optional (for inspect)."""
    return stream_specs(model.config, model.joint_names, topic_map)
