"""Time alignment: streams sorted within a window, resampled chunk by chunk onto one clock.

Pure functions ``interpolate`` (linear, slerp for quaternion blocks) and ``hold`` (last
value, for strings) resample samples onto target times. ``StreamBuffer`` collects one
stream's samples as they arrive, sorts them within a bounded window (a sample stamped more
than the window before the newest of its stream is dropped on arrival and counted), drops
duplicated stamps, records gaps and NaN values, and keeps only a small carry-over once rows
are emitted. ``Aligner`` decides which rows of the reference clock every required stream
already brackets and emits them in chunks of at most ``chunk_rows`` rows; so a log of any
length, at any clock rate it accepts, converts in bounded memory.

Times are int64 nanoseconds (ROS stamps) throughout.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from virtualskin.errors import DataError
from virtualskin.models.conventions import quat_slerp

IntArray = NDArray[np.int64]
FloatArray = NDArray[np.float64]
MAX_GAPS_KEPT = 100
"""Gaps a stream lists individually (``StreamStats.gaps``); later ones are only counted."""
GAP_FACTOR = 1.5
"""A step longer than this many median periods is a gap."""
FILL_MAX_PERIODS = 20
"""The reference clock is filled across gaps of at most this many periods (``fill_gaps``);
longer ones stay gaps of the clock (the estimator asks for the log to be split there)."""
FILL_TOLERANCE = 0.25
"""A step is filled only within this share of a period of a whole number of periods."""
CHUNK_ROWS = 2048
"""Rows of the clock resampled and written at a time (one Parquet row group at most)."""
MAX_RATE_FACTOR = 10.0
"""A uniform clock (``rate_hz``) may be at most this many times the fastest stream's rate."""


# --------------------------------------------------------------------------- resampling
def _brackets(sample_ns: IntArray, target_ns: IntArray
              ) -> tuple[NDArray[np.intp], FloatArray, NDArray[np.bool_]]:
    """Per target time: left sample index, fraction in [0, 1] towards the next, whether the
    samples' span covers it (times [ns])."""
    n = len(sample_ns)
    covered = (target_ns >= sample_ns[0]) & (target_ns <= sample_ns[-1]) if n else np.zeros(
        len(target_ns), bool)
    if n < 2:
        return np.zeros(len(target_ns), np.intp), np.zeros(len(target_ns)), covered
    left = np.clip(np.searchsorted(sample_ns, target_ns, side="right") - 1, 0, n - 2)
    span = (sample_ns[left + 1] - sample_ns[left]).astype(np.float64)
    frac = (target_ns - sample_ns[left]).astype(np.float64) / span
    return left, np.clip(frac, 0.0, 1.0), covered


def interpolate(sample_ns: IntArray, values: FloatArray, target_ns: IntArray,
                quat_columns: Sequence[int] = ()) -> FloatArray:
    """Values ``(m, k)`` at ``target_ns (m,)`` [ns] from ``values (n, k)`` at sorted ``sample_ns
    (n,)`` [ns], in the values' own units.

    Linear between bracketing samples; the 4 columns from each index in ``quat_columns``
    (a unit quaternion, either order) by slerp. Exact at sample times; NaN outside the
    samples' span. A NaN sample makes the rows it brackets NaN (except at its neighbours'
    own times).
    """
    sample_ns = np.asarray(sample_ns, dtype=np.int64)
    target_ns = np.asarray(target_ns, dtype=np.int64)
    values = np.asarray(values, dtype=np.float64)
    m, k = len(target_ns), values.shape[1]
    out = np.full((m, k), np.nan)
    if len(sample_ns) == 0 or m == 0:
        return out
    left, frac, covered = _brackets(sample_ns, target_ns)
    if len(sample_ns) == 1:
        out[covered] = values[0]
        return out
    a, b = values[left], values[left + 1]
    f = frac[:, None]
    with np.errstate(invalid="ignore"):
        result = a + f * (b - a)
    for start in quat_columns:
        cols = slice(start, start + 4)
        qa, qb = a[:, cols], b[:, cols]
        ok = np.isfinite(qa).all(1) & np.isfinite(qb).all(1)
        ok &= (np.linalg.norm(qa, axis=1) > 1e-12) & (np.linalg.norm(qb, axis=1) > 1e-12)
        quat = np.full((m, 4), np.nan)
        if ok.any():
            quat[ok] = quat_slerp(qa[ok], qb[ok], frac[ok])
        result[:, cols] = quat
    result = np.where(f == 0.0, a, np.where(f == 1.0, b, result))
    out[covered] = result[covered]
    return out


def hold(sample_ns: IntArray, values: NDArray[np.object_], target_ns: IntArray,
         default: object = "") -> NDArray[np.object_]:
    """The last of ``values (n,)`` at sorted ``sample_ns (n,)`` [ns] at or before each of
    ``target_ns (m,)`` [ns] (``default`` before the first)."""
    sample_ns = np.asarray(sample_ns, dtype=np.int64)
    target_ns = np.asarray(target_ns, dtype=np.int64)
    out = np.full(len(target_ns), default, dtype=object)
    if len(sample_ns) == 0:
        return out
    index = np.searchsorted(sample_ns, target_ns, side="right") - 1
    seen = index >= 0
    out[seen] = values[index[seen]]
    return out


# --------------------------------------------------------------------------- streams
@dataclass
class StreamStats:
    """What a stream buffer saw: counts of received, kept, duplicated (a stamp already
    seen: dropped, the first is kept), late (stamped more than the sort window before the
    newest of the stream on arrival: dropped), reordered (arrived behind the newest, kept
    and sorted back) and zero-stamp (log time used) samples, gaps (start, end [ns],
    estimated missing samples) and NaN values."""

    received: int = 0
    kept: int = 0
    duplicates: int = 0
    late: int = 0
    reordered: int = 0
    zero_stamps: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    period_ns: float | None = None
    gap_count: int = 0
    missing: int = 0
    gaps: list[tuple[int, int, int]] = field(default_factory=list)
    nan_count: int = 0
    nan_first_ns: int | None = None
    nan_columns: dict[int, int] = field(default_factory=dict)

    @property
    def rate_hz(self) -> float:
        """Mean rate of kept samples over their span [Hz]."""
        if self.first_ns is None or self.last_ns is None or self.last_ns <= self.first_ns:
            return 0.0
        return (self.kept - 1) / ((self.last_ns - self.first_ns) / 1e9)


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _were(n: int) -> str:
    return "was" if n == 1 else "were"


StampRule = Callable[[StreamStats, float], "str | None"]
"""What one rule did to a stream, as a sentence, given its stats and the sort window [s]
(None when the rule did nothing)."""

STAMP_RULES: dict[str, StampRule] = {
    "zero_stamps": lambda s, w: (
        f"{_count(s.zero_stamps, 'message')} with a zero header stamp took the log time "
        "instead") if s.zero_stamps else None,
    "late": lambda s, w: (
        f"{_count(s.late, 'message')} stamped more than {w:g} s before the newest of the "
        f"stream {_were(s.late)} dropped (the sort window)") if s.late else None,
    "reordered": lambda s, w: (
        f"{_count(s.reordered, 'message')} arrived out of stamp order and "
        f"{_were(s.reordered)} sorted back into place") if s.reordered else None,
    "duplicates": lambda s, w: (
        f"{_count(s.duplicates, 'duplicated stamp')} dropped (the first of equal stamps is "
        "kept)") if s.duplicates else None,
    "gaps": lambda s, w: (
        f"{_count(s.gap_count, 'gap')}, about {_count(s.missing, 'sample')} missing (see "
        "meta.json gaps)") if s.gap_count else None,
}
"""The time-stamp rules of a stream (docs/dataset.md, "Time, alignment and trimming"), by
name, each saying what it dropped, reordered or found."""


def stamp_notes(stats: StreamStats, window_ns: int) -> dict[str, str]:
    """Per rule of ``STAMP_RULES`` that acted on a stream, its sentence."""
    notes = {name: rule(stats, window_ns / 1e9) for name, rule in STAMP_RULES.items()}
    return {name: text for name, text in notes.items() if text is not None}


class StreamBuffer:
    """One stream's samples: sorted within ``window_ns``, final up to a horizon.

    ``width``: values per sample (0 for a text stream). ``quat_columns``: start columns of
    quaternion blocks (a zero or non-finite quaternion counts as NaN values).
    """

    def __init__(self, key: str, width: int, window_ns: int,
                 quat_columns: Sequence[int] = ()) -> None:
        self.key = key
        self.width = width
        self.text = width == 0
        self.window_ns = window_ns
        self.quat_columns = tuple(quat_columns)
        self.stats = StreamStats()
        self.t: IntArray = np.empty(0, np.int64)
        self.v: NDArray = (np.empty(0, dtype=object) if self.text
                           else np.empty((0, width), np.float64))
        self.max_seen: int | None = None
        self.last_final: int | None = None
        self._pending_t: list[int] = []
        self._pending_v: list[object] = []
        self._pending_behind: list[bool] = []
        self._blocks: list[tuple[IntArray, NDArray, NDArray[np.bool_]]] = []
        """Samples taken before the ones pending in the lists, in arrival order: (stamps
        [ns], rows, behind)."""

    def add_many(self, stamps_ns: IntArray, rows: FloatArray) -> None:
        """Take ``len(stamps_ns)`` samples in arrival order at once, as that many ``add``
        calls would: ``rows`` (n, width) of a numeric stream, (n,) strings of a text one."""
        n = len(stamps_ns)
        if not n:
            return
        self._seal()
        self.stats.received += n
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        running = np.maximum.accumulate(stamps)
        before = np.empty(n, np.int64)  # the newest stamp seen before each sample
        before[1:] = running[:-1]
        seen = np.ones(n, bool)
        if self.max_seen is None:
            seen[0] = False
            before[0] = stamps[0]
        else:
            before[0] = self.max_seen
            np.maximum(before, self.max_seen, out=before)
        late = seen & (stamps < before - self.window_ns)
        behind = seen & (stamps < before)
        self.stats.late += int(late.sum())
        keep = ~late
        values = np.asarray(rows, dtype=object if self.text else np.float64)
        self._blocks.append((stamps[keep], values[keep], behind[keep]))
        newest = int(running[-1])
        if self.max_seen is None or newest > self.max_seen:
            self.max_seen = newest

    def _seal(self) -> None:
        """Move the samples pending in the lists into a block (arrival order kept)."""
        if not self._pending_t:
            return
        rows: NDArray
        if self.text:
            rows = np.empty(len(self._pending_v), dtype=object)
            rows[:] = self._pending_v
        else:
            rows = np.asarray(self._pending_v, dtype=np.float64).reshape(
                len(self._pending_v), self.width)
        self._blocks.append((np.asarray(self._pending_t, dtype=np.int64), rows,
                             np.asarray(self._pending_behind, dtype=bool)))
        self._pending_t, self._pending_v, self._pending_behind = [], [], []

    def add(self, stamp_ns: int, row: object) -> None:
        """Take one sample in arrival order: dropped as late when stamped more than the
        window before the newest sample of the stream, else kept for sorting."""
        self.stats.received += 1
        if self.max_seen is not None and stamp_ns < self.max_seen - self.window_ns:
            self.stats.late += 1
            return
        self._pending_t.append(stamp_ns)
        self._pending_v.append(row)
        self._pending_behind.append(self.max_seen is not None and stamp_ns < self.max_seen)
        if self.max_seen is None or stamp_ns > self.max_seen:
            self.max_seen = stamp_ns

    def finalize(self, final: bool) -> None:
        """Move pending samples older than the window (all when ``final``) into order."""
        self._seal()
        if not self._blocks:
            return
        if len(self._blocks) == 1:
            stamps, rows, behind_all = self._blocks[0]
        else:
            stamps = np.concatenate([b[0] for b in self._blocks])
            rows = np.concatenate([b[1] for b in self._blocks])
            behind_all = np.concatenate([b[2] for b in self._blocks])
        if final:
            ready = np.ones(len(stamps), bool)
        else:
            assert self.max_seen is not None
            ready = stamps <= self.max_seen - self.window_ns
        if not ready.any():
            self._blocks = [(stamps, rows, behind_all)]
            return
        waiting = ~ready
        self._blocks = ([(stamps[waiting], rows[waiting], behind_all[waiting])]
                        if waiting.any() else [])
        t_new, v_new, behind = stamps[ready], rows[ready], behind_all[ready]
        order = np.argsort(t_new, kind="stable")
        t_new, behind, v_new = t_new[order], behind[order], v_new[order]
        stats = self.stats
        fresh = np.ones(len(t_new), bool)
        fresh[1:] = t_new[1:] != t_new[:-1]
        stats.duplicates += int((~fresh).sum())
        if self.last_final is not None:
            stats.duplicates += int((t_new == self.last_final).sum())
            stats.late += int((t_new < self.last_final).sum())
            fresh &= t_new > self.last_final
        t_new, v_new = t_new[fresh], v_new[fresh]
        stats.reordered += int(behind[fresh].sum())
        if not len(t_new):
            return
        if not self.text:
            self._check_values(t_new, v_new)
        self._gaps(t_new)
        self.t = np.concatenate([self.t, t_new])
        self.v = np.concatenate([self.v, v_new])
        stats.kept += len(t_new)
        if stats.first_ns is None:
            stats.first_ns = int(t_new[0])
        stats.last_ns = int(t_new[-1])
        self.last_final = int(t_new[-1])

    def _check_values(self, t_new: IntArray, v_new: FloatArray) -> None:
        bad = ~np.isfinite(v_new)
        for start in self.quat_columns:
            cols = slice(start, start + 4)
            with np.errstate(invalid="ignore"):
                zero = ~(np.linalg.norm(v_new[:, cols], axis=1) > 1e-12)
            bad[:, cols] |= zero[:, None]
        if not bad.any():
            return
        v_new[bad] = np.nan
        stats = self.stats
        stats.nan_count += int(bad.sum())
        first = int(t_new[np.flatnonzero(bad.any(1))[0]])
        if stats.nan_first_ns is None or first < stats.nan_first_ns:
            stats.nan_first_ns = first
        for col in np.flatnonzero(bad.any(0)):
            stats.nan_columns[int(col)] = stats.nan_columns.get(int(col), 0) + int(
                bad[:, col].sum())

    def _gaps(self, t_new: IntArray) -> None:
        stats = self.stats
        times = t_new if self.last_final is None else np.concatenate([[self.last_final], t_new])
        if len(times) < 2:
            return
        dts = np.diff(times)
        if stats.period_ns is None:
            if len(dts) < 10 and self.last_final is None:
                return
            stats.period_ns = float(np.median(dts[:1000]))
        period = stats.period_ns
        if not period or period <= 0:
            return
        big = np.flatnonzero(dts > GAP_FACTOR * period)
        for i in big:
            missing = max(1, round(float(dts[i]) / period) - 1)
            stats.gap_count += 1
            stats.missing += missing
            if len(stats.gaps) < MAX_GAPS_KEPT:
                stats.gaps.append((int(times[i]), int(times[i + 1]), missing))

    def trim(self, before_ns: int) -> None:
        """Forget samples no longer needed for rows after ``before_ns`` (keep the bracket)."""
        if not len(self.t):
            return
        start = max(0, int(np.searchsorted(self.t, before_ns, side="right")) - 1)
        if start:
            self.t = self.t[start:]
            self.v = self.v[start:]

    def resample(self, target_ns: IntArray) -> NDArray:
        """This stream at ``target_ns``: interpolated, or held for text."""
        if self.text:
            return hold(self.t, self.v, target_ns)
        return interpolate(self.t, self.v, target_ns, self.quat_columns)


# --------------------------------------------------------------------------- the aligner
def fill_gaps(times: IntArray, previous_ns: int | None, period_ns: float | None) -> IntArray:
    """The reference clock ``times`` [ns] with rows added inside its gaps.

    A step of k = 2 … ``FILL_MAX_PERIODS`` median periods ``period_ns`` (within
    ``FILL_TOLERANCE`` of a period: dropped messages, not jitter) gets k − 1 evenly spaced
    rows, so that the clock stays uniform where the reference dropped messages: the
    estimator's filters need uniform samples, and every stream is interpolated onto the
    added rows as onto any other (the gaps stay listed in ``meta.json``, and
    ``meta.json["clock"]["filled_rows"]`` counts the rows added). ``previous_ns``: the last
    row already emitted.
    """
    if period_ns is None or not period_ns > 0 or len(times) == 0:
        return times
    joined = times if previous_ns is None else np.concatenate([[previous_ns], times])
    steps = np.diff(joined)
    multiple = np.round(steps / period_ns)
    big = np.flatnonzero((multiple >= 2) & (multiple <= FILL_MAX_PERIODS)
                         & (np.abs(steps - multiple * period_ns) <= FILL_TOLERANCE * period_ns))
    if big.size == 0:
        return times
    pieces = []
    last = 0
    for i in big.tolist():
        pieces.append(joined[last: i + 1])
        count = int(multiple[i]) - 1
        fraction = np.arange(1, count + 1, dtype=np.float64) / (count + 1)
        pieces.append(joined[i] + np.round(fraction * float(steps[i])).astype(np.int64))
        last = i + 1
    pieces.append(joined[last:])
    filled = np.concatenate(pieces).astype(np.int64)
    return filled if previous_ns is None else filled[1:]


class Aligner:
    """Emits rows on the reference clock as soon as every required stream brackets them.

    ``reference``: key of the stream whose stamps are the clock, or None with ``rate_hz``
    for a uniform clock starting where all required streams have begun; ``rate_hz`` may be
    at most ``MAX_RATE_FACTOR`` times the fastest stream's mean rate (checked on the first
    rows, a ``DataError`` otherwise). Optional streams that are still active (their newest
    sample within ``idle_ns`` of the newest overall) hold emission back too; idle ones give
    NaN past their last sample. Rows come in chunks of at most ``chunk_rows``.
    """

    def __init__(self, streams: Mapping[str, StreamBuffer], required: Sequence[str],
                 reference: str | None, rate_hz: float | None, idle_ns: int,
                 chunk_rows: int = CHUNK_ROWS) -> None:
        if (reference is None) == (rate_hz is None):
            raise ValueError("give exactly one of reference and rate_hz")
        self.streams = dict(streams)
        self.required = list(dict.fromkeys([*required, *([reference] if reference else [])]))
        self.reference = reference
        self.rate_hz = rate_hz
        self.idle_ns = idle_ns
        self.chunk_rows = max(1, int(chunk_rows))
        self.last_row_ns: int | None = None
        self.first_row_ns: int | None = None
        self._grid_start: int | None = None
        self.filled_rows = 0
        """Rows the reference clock gained inside its gaps (``fill_gaps``)."""
        self._grid_next = 0

    def start_ns(self) -> int | None:
        """The first time every required stream covers (None until all have samples)."""
        firsts = [self.streams[k].stats.first_ns for k in self.required]
        if any(f is None for f in firsts):
            return None
        return max(f for f in firsts if f is not None)

    def step(self, final: bool) -> Iterator[tuple[IntArray, dict[str, NDArray]]]:
        """Finalize what the sort windows allow; the rows now computable, chunk by chunk
        (times [ns] and each stream's block), each chunk resampled when it is asked for."""
        seen = [s.max_seen for s in self.streams.values() if s.max_seen is not None]
        newest = max(seen) if seen else 0
        for stream in self.streams.values():  # an idle stream cannot fill its window: flush
            idle = stream.max_seen is not None and stream.max_seen < newest - self.idle_ns
            stream.finalize(final or idle)
        start = self.start_ns()
        if start is None:
            return iter(())
        limit = min(self.streams[k].last_final or 0 for k in self.required)
        if not final:
            for key, stream in self.streams.items():
                if key in self.required or stream.max_seen is None:
                    continue
                if stream.max_seen >= newest - self.idle_ns:
                    limit = min(limit, stream.last_final if stream.last_final is not None
                                else start - 1)
        return self._chunks(start, limit)

    def _chunks(self, start: int, limit: int) -> Iterator[tuple[IntArray, dict[str, NDArray]]]:
        while len(times := self._targets(start, limit)):
            blocks = {key: stream.resample(times) for key, stream in self.streams.items()}
            self.last_row_ns = int(times[-1])
            if self.first_row_ns is None:
                self.first_row_ns = int(times[0])
            for stream in self.streams.values():
                stream.trim(self.last_row_ns)
            yield times, blocks

    def fastest_stream(self) -> tuple[str, float] | None:
        """The stream with the highest mean rate of kept samples so far, and that rate [Hz]."""
        rates = [(key, s.stats.rate_hz) for key, s in self.streams.items() if s.stats.rate_hz > 0]
        return max(rates, key=lambda item: item[1]) if rates else None

    def _check_rate(self) -> None:
        assert self.rate_hz is not None
        fastest = self.fastest_stream()
        if fastest is None:
            return
        key, rate = fastest
        bound = MAX_RATE_FACTOR * rate
        if self.rate_hz > bound:
            raise DataError(f"rate {self.rate_hz:g} Hz is more than {MAX_RATE_FACTOR:g} × the "
                            f"fastest stream's rate ({key}: {rate:.1f} Hz); give at most "
                            f"{bound:.0f} Hz")

    def _targets(self, start: int, limit: int) -> IntArray:
        if limit < start:
            return np.empty(0, np.int64)
        if self.reference is not None:
            reference = self.streams[self.reference]
            t = reference.t
            keep = (t >= start) & (t <= limit)
            if self.last_row_ns is not None:
                keep &= t > self.last_row_ns
            chosen = t[keep][: self.chunk_rows]
            times = fill_gaps(chosen, self.last_row_ns,
                              reference.stats.period_ns)[: self.chunk_rows]
            self.filled_rows += int(np.count_nonzero(~np.isin(times, chosen)))
            return times
        assert self.rate_hz is not None
        if self._grid_start is None:
            self._check_rate()
            self._grid_start = start
        last = int(np.floor((limit - self._grid_start) * self.rate_hz / 1e9 + 1e-9))
        last = min(last, self._grid_next + self.chunk_rows - 1)
        if last < self._grid_next:
            return np.empty(0, np.int64)
        k = np.arange(self._grid_next, last + 1, dtype=np.float64)
        times = self._grid_start + np.round(k * (1e9 / self.rate_hz)).astype(np.int64)
        times = times[times <= limit]
        self._grid_next += len(times)
        return times
