"""The export reads only the columns it draws and streams the signals and estimates in blocks.

The reads are observed at pyarrow's boundary (``ParquetFile.iter_batches`` / ``read``,
``pq.read_table``, ``pd.read_parquet``), which the export does not own; the messages of a
small-block export are compared with those of a one-block export.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tests.reports.test_export import _copy, _q, _read
from virtualskin.reports.export import export_dataset
from virtualskin.reports.export import write as export_write

SMALL_BLOCK = 64
"""Rows per block of the streamed export (the test dataset has 300 samples)."""


class Reads:
    """Every Parquet read of one export: (file kind, columns or None, rows per batch)."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        import pyarrow.parquet as pq

        self.calls: list[tuple[str, tuple[str, ...] | None, int | None]] = []
        self.batch_rows: dict[str, int] = {}
        iter_batches, read = pq.ParquetFile.iter_batches, pq.ParquetFile.read
        read_table, read_parquet = pq.read_table, pd.read_parquet
        reads = self

        def spy_iter(file, batch_size=65536, row_groups=None, columns=None, **kw):
            kind = _kind(file.schema_arrow.names)
            reads.calls.append((kind, None if columns is None else tuple(columns), batch_size))
            for batch in iter_batches(file, batch_size=batch_size, row_groups=row_groups,
                                      columns=columns, **kw):
                reads.batch_rows[kind] = max(reads.batch_rows.get(kind, 0), batch.num_rows)
                yield batch

        def spy_read(file, columns=None, *args, **kw):
            kind = _kind(file.schema_arrow.names)
            reads.calls.append((kind, None if columns is None else tuple(columns), None))
            return read(file, columns, *args, **kw)

        def spy_read_table(source, *args, columns=None, **kw):
            reads.calls.append((f"read_table:{Path(str(source)).name}",
                                None if columns is None else tuple(columns), None))
            return read_table(source, *args, columns=columns, **kw)

        def spy_read_parquet(path, *args, **kw):
            reads.calls.append((f"read_parquet:{Path(str(path)).name}", None, None))
            return read_parquet(path, *args, **kw)

        monkeypatch.setattr(pq.ParquetFile, "iter_batches", spy_iter)
        monkeypatch.setattr(pq.ParquetFile, "read", spy_read)
        monkeypatch.setattr(pq, "read_table", spy_read_table)
        monkeypatch.setattr(pd, "read_parquet", spy_read_parquet)

    def of(self, kind: str) -> list[tuple[tuple[str, ...] | None, int | None]]:
        return [(columns, rows) for k, columns, rows in self.calls if k == kind]


def _kind(names: list[str]) -> str:
    if "stamp_ns" in names:
        return "signals"
    if "fx" in names and "cost" in names:
        return "estimates"
    return "other"


@pytest.fixture()
def cached(dataset, g1, tmp_path):
    """The test dataset with its estimate's state artifact in the cache."""
    from virtualskin.pipeline.cache import StageCache
    from virtualskin.pipeline.stages.state import State

    data = _copy(dataset, tmp_path / "ds")
    q = _q(g1, pd.read_parquet(data / "signals.parquet"))
    StageCache(data).store("state", "0123456789abcdef", "", {}, "test", [],
                           State(q=q, v=np.zeros((len(q), g1.nv)), source="odometry",
                                 stance=np.ones((len(q), 2), dtype=bool)))
    record = json.loads((data / "estimates-dynamic.json").read_text())
    record["stages"]["state"] = "0123456789abcdef"
    (data / "estimates-dynamic.json").write_text(json.dumps(record))
    return data


def _allowed_signals(g1) -> set[str]:
    return {"t", "stamp_ns", *(f"q.{j}" for j in g1.joint_names)}


def test_reads_only_the_columns_drawn_in_blocks(cached, g1, tmp_path, monkeypatch):
    """With the state cached: the signals are read as t, stamp_ns, q.<joint> and truth.*
    only, the estimates without link_raw, cost, lx..., the state artifact by its base
    columns; nothing is read whole but ``t`` (and the first stamp); every batch of the
    signals and estimates is at most a block; the messages equal a one-block export's."""
    whole = _read(export_dataset(cached, tmp_path / "whole.mcap", robot=g1).output)
    monkeypatch.setattr(export_write, "BLOCK_ROWS", SMALL_BLOCK)
    reads = Reads(monkeypatch)
    summary = export_dataset(cached, tmp_path / "blocks.mcap", robot=g1)
    assert summary.state_source == "cache"
    signals, estimates = reads.of("signals"), reads.of("estimates")
    assert signals and estimates
    allowed = _allowed_signals(g1)
    for columns, rows in signals:
        assert columns is not None, "the whole signals table was read"
        assert all(c in allowed or c.startswith("truth.") for c in columns), columns
        if columns not in (("t",), ("stamp_ns",)):
            assert rows is not None and rows <= SMALL_BLOCK, (columns, rows)
    for columns, rows in estimates:
        assert columns is not None, "the whole estimates table was read"
        assert not {"link_raw", "cost", "lx", "ly", "lz"} & set(columns), columns
        assert rows is not None and rows <= SMALL_BLOCK
    assert reads.batch_rows["estimates"] <= SMALL_BLOCK
    state_reads = [c for k, c, _ in reads.calls if k.startswith("read_table:state-")]
    assert state_reads == [tuple(f"q[{i}]" for i in range(7))]
    assert not [k for k, _, _ in reads.calls if k.startswith("read_parquet:")]
    blocks = _read(summary.output)
    assert blocks["messages"].keys() == whole["messages"].keys()
    for topic, messages in whole["messages"].items():
        assert [(m[0], m[3]) for m in blocks["messages"][topic]] == \
            [(m[0], m[3]) for m in messages], topic


def test_recomputed_state_reads_its_inputs_only(dataset, g1, tmp_path, monkeypatch):
    """Without a cached state, the one whole read of the signals is the state stage's
    inputs (t, q, dq, tau, F/T, IMU, base), never the truth; the blocks as above."""
    reads = Reads(monkeypatch)
    summary = export_dataset(_copy(dataset, tmp_path / "ds"), tmp_path / "v.mcap", robot=g1)
    assert summary.state_source == "recomputed"
    whole = [columns for columns, rows in reads.of("signals") if rows is None]
    assert len(whole) == 2 and whole[0] == ("t",), whole
    assert whole[1] is not None and "dq." + g1.joint_names[0] in whole[1]
    assert not [c for c in whole[1] if c.startswith("truth.")]
