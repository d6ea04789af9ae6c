"""Resampling (linear, slerp, hold), sort windows, gaps, and chunk-by-chunk alignment."""

from __future__ import annotations

import numpy as np
import pytest

from virtualskin.data.align import Aligner, StreamBuffer, hold, interpolate
from virtualskin.errors import DataError
from virtualskin.models.conventions import quat_wxyz_to_matrix

MS = 1_000_000


def test_linear_signal_is_interpolated_exactly_and_nan_outside() -> None:
    rng = np.random.default_rng(0)
    samples = np.cumsum(rng.integers(1 * MS, 3 * MS, size=50)).astype(np.int64)
    values = np.stack([2.0 * samples / 1e9 + 1.0, -0.5 * samples / 1e9], axis=1)
    targets = np.sort(rng.integers(samples[0] - 5 * MS, samples[-1] + 5 * MS, size=200))
    out = interpolate(samples, values, targets)
    inside = (targets >= samples[0]) & (targets <= samples[-1])
    np.testing.assert_allclose(out[inside, 0], 2.0 * targets[inside] / 1e9 + 1.0, rtol=1e-12)
    np.testing.assert_allclose(out[inside, 1], -0.5 * targets[inside] / 1e9, rtol=1e-12)
    assert np.isnan(out[~inside]).all()
    np.testing.assert_array_equal(interpolate(samples, values, samples), values)


def test_sinusoid_error_is_within_the_linear_interpolation_bound() -> None:
    period_s, freq = 0.002, 3.0
    samples = (np.arange(500) * period_s * 1e9).astype(np.int64)
    signal = np.sin(2 * np.pi * freq * samples / 1e9)[:, None]
    targets = samples[:-1] + int(0.37 * period_s * 1e9)
    out = interpolate(samples, signal, targets)[:, 0]
    exact = np.sin(2 * np.pi * freq * targets / 1e9)
    bound = (2 * np.pi * freq) ** 2 * period_s**2 / 8  # max |f''| h² / 8
    assert np.abs(out - exact).max() <= bound
    assert np.abs(out - exact).max() > bound / 10  # the test can see an error


def test_slerp_follows_a_constant_rate_rotation_exactly() -> None:
    rate = 1.3  # rad/s about a fixed axis
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])

    def quat_wxyz(t: np.ndarray) -> np.ndarray:
        half = 0.5 * rate * t
        return np.concatenate([np.cos(half)[:, None], np.sin(half)[:, None] * axis], axis=1)

    samples = (np.arange(40) * 0.05e9).astype(np.int64)  # 20 Hz: 3.7° per step
    values = np.concatenate([np.ones((40, 1)), quat_wxyz(samples / 1e9)], axis=1)
    values[::3, 1:] *= -1  # the same rotations with the opposite sign
    targets = samples[:-1] + int(0.021e9)
    out = interpolate(samples, values, targets, quat_columns=(1,))
    np.testing.assert_allclose(out[:, 0], 1.0)
    np.testing.assert_allclose(quat_wxyz_to_matrix(out[:, 1:]),
                               quat_wxyz_to_matrix(quat_wxyz(targets / 1e9)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(out[:, 1:], axis=1), 1.0)
    linear = interpolate(samples, values, targets)  # what plain lerp would do: wrong
    assert np.abs(np.linalg.norm(linear[0::3, 1:], axis=1) - 1).max() > 0.5


def test_hold_gives_the_last_value() -> None:
    samples = np.array([10, 20, 30], dtype=np.int64)
    values = np.array(["", "hand", ""], dtype=object)
    out = hold(samples, values, np.array([5, 10, 19, 20, 29, 35], dtype=np.int64))
    assert out.tolist() == ["", "", "", "hand", "hand", ""]


def test_buffer_sorts_within_window_and_counts_late_duplicates_gaps() -> None:
    buffer = StreamBuffer("s", 1, window_ns=5 * MS)
    stamps = list(range(0, 100 * MS, MS))
    stamps[10], stamps[12] = stamps[12], stamps[10]  # reordered within the window
    del stamps[50:53]  # a gap of 3 samples
    order = [*stamps[:60], 60 * MS, *stamps[60:]]  # a duplicate, 2 ms behind the newest
    for i, stamp in enumerate(order):
        buffer.add(stamp, (stamp / 1e9,))
        if i == 70:
            buffer.finalize(final=False)
            buffer.add(20 * MS + 1, (0.0,))  # older than the window: dropped
    buffer.finalize(final=True)
    assert np.all(np.diff(buffer.t) > 0)
    np.testing.assert_array_equal(buffer.v[:, 0], buffer.t / 1e9)
    stats = buffer.stats
    assert (stats.reordered, stats.duplicates, stats.late) == (2, 1, 1)  # 2 behind 12, kept
    assert stats.gap_count == 1 and stats.missing == 3
    assert stats.gaps[0] == (49 * MS, 53 * MS, 3)
    assert stats.kept == 97


def test_nan_and_zero_quaternions_are_counted() -> None:
    buffer = StreamBuffer("imu", 5, window_ns=0, quat_columns=(1,))
    buffer.add(1, (1.0, 1.0, 0.0, 0.0, 0.0))
    buffer.add(2, (np.nan, 1.0, 0.0, 0.0, 0.0))
    buffer.add(3, (1.0, 0.0, 0.0, 0.0, 0.0))  # zero quaternion
    buffer.finalize(final=True)
    assert buffer.stats.nan_count == 5 and buffer.stats.nan_first_ns == 2
    assert buffer.stats.nan_columns == {0: 1, 1: 1, 2: 1, 3: 1, 4: 1}
    assert np.isnan(buffer.v[2, 1:]).all()


def _streams(window_ns: int) -> dict[str, StreamBuffer]:
    return {"ref": StreamBuffer("ref", 1, window_ns), "a": StreamBuffer("a", 1, window_ns),
            "opt": StreamBuffer("opt", 1, window_ns)}


def _feed(streams: dict[str, StreamBuffer], aligner: Aligner, every: int | None
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rows, a_values, opt_values = [], [], []
    events = []
    for k in range(2000):
        events.append(("ref", 3 * MS + k * MS))
        events.append(("a", 500_000 + k * MS))  # starts before, offset by half a period
        if 100 <= k < 1500:
            events.append(("opt", 200_000 + k * MS))
    def collect(final: bool) -> None:
        for times, blocks in aligner.step(final=final):
            assert 0 < len(times) <= aligner.chunk_rows
            rows.append(times)
            a_values.append(blocks["a"])
            opt_values.append(blocks["opt"])

    for i, (key, stamp) in enumerate(events):
        streams[key].add(stamp, (2.0 * stamp / 1e9,))
        if every and i % every == 0:
            collect(final=False)
    collect(final=True)
    return np.concatenate(rows), np.concatenate(a_values), np.concatenate(opt_values)


def test_chunked_alignment_equals_one_shot_and_trims_to_common_span() -> None:
    one = _streams(2 * MS)
    t_one, a_one, opt_one = _feed(one, Aligner(one, ["a"], "ref", None, 50 * MS), None)
    many = _streams(2 * MS)
    t_many, a_many, opt_many = _feed(many, Aligner(many, ["a"], "ref", None, 50 * MS), 97)
    np.testing.assert_array_equal(t_one, t_many)
    np.testing.assert_array_equal(a_one, a_many)
    np.testing.assert_array_equal(opt_one, opt_many)
    assert t_one[0] == 3 * MS and t_one[-1] == 500_000 + 1999 * MS - 500_000  # common span
    np.testing.assert_allclose(a_one[:, 0], 2.0 * t_one / 1e9, rtol=1e-12)
    covered = (t_one >= 100_200_000) & (t_one <= 1_499_200_000)
    assert np.isnan(opt_one[~covered]).all() and not np.isnan(opt_one[covered]).any()
    assert len(many["ref"].t) < 200  # only a carry-over is kept


def test_uniform_clock() -> None:
    streams = _streams(MS)
    aligner = Aligner(streams, ["a", "ref"], None, 300.0, 50 * MS)
    t, a, _ = _feed(streams, aligner, 50)
    assert t[0] == 3 * MS
    np.testing.assert_allclose(np.diff(t), 1e9 / 300, atol=1)
    np.testing.assert_allclose(a[:, 0], 2.0 * t / 1e9, rtol=1e-12)


@pytest.mark.parametrize("reference", ["ref", None])
def test_rows_come_in_bounded_chunks_equal_to_one_block(reference: str | None) -> None:
    """One final step over the whole log (the case of a short log) yields chunks of at most
    ``chunk_rows`` rows whose concatenation is the one-block result, bit for bit."""
    def run(chunk_rows: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        streams = _streams(MS)
        rate = None if reference else 3000.0
        return _feed(streams, Aligner(streams, ["a", "ref"], reference, rate, 50 * MS,
                                      chunk_rows=chunk_rows), None)

    whole, chunked = run(10**9), run(97)
    for one, many in zip(whole, chunked, strict=True):
        np.testing.assert_array_equal(one, many)
    assert len(whole[0]) > 20 * 97


def test_a_uniform_clock_is_bounded_by_the_fastest_stream() -> None:
    streams = _streams(MS)
    too_fast = Aligner(streams, ["a", "ref"], None, 10_001.0, 50 * MS)  # streams: 1 kHz
    with pytest.raises(DataError, match=r"rate 10001 Hz is more than 10 × the fastest "
                                        r"stream's rate \((ref|a): 1000.0 Hz\); give at most "
                                        r"10000 Hz"):
        _feed(streams, too_fast, None)
    streams = _streams(MS)
    t, _, _ = _feed(streams, Aligner(streams, ["a", "ref"], None, 10_000.0, 50 * MS), None)
    assert len(t) == 19_966


def test_late_samples_are_dropped_on_arrival_whatever_the_finalization() -> None:
    """Stamped more than the window before the newest: dropped even while the samples it
    would sit among are still pending (the rule does not depend on when rows are emitted)."""
    buffer = StreamBuffer("s", 1, window_ns=5 * MS)
    for k in range(20):
        buffer.add(100 * MS + k * MS, (float(k),))
    buffer.add(50 * MS, (-1.0,))  # before the first sample: 69 ms behind the newest
    buffer.add(114 * MS + 1, (-1.0,))  # 5 ms minus 1 ns behind: sorted back
    buffer.finalize(final=True)
    assert (buffer.stats.late, buffer.stats.reordered, buffer.stats.kept) == (1, 1, 21)
    assert buffer.stats.first_ns == 100 * MS and buffer.stats.gap_count == 0


def test_aligner_needs_one_clock() -> None:
    with pytest.raises(ValueError, match="exactly one"):
        Aligner({}, [], "ref", 100.0, 0)


def test_fill_gaps_adds_evenly_spaced_rows_inside_gaps_only() -> None:
    from virtualskin.data.align import FILL_MAX_PERIODS, fill_gaps

    period = 2_000_000  # 2 ms
    times = np.array([0, 1, 2, 5, 6, 6 + FILL_MAX_PERIODS + 10], dtype=np.int64) * period
    filled = fill_gaps(times, None, float(period))
    # the 3-period step gets two rows; the step beyond FILL_MAX_PERIODS stays a gap
    assert filled.tolist() == [0, period, 2 * period, 3 * period, 4 * period, 5 * period,
                               6 * period, times[-1]]
    # across a chunk boundary: the gap between the last emitted row and the chunk
    later = fill_gaps(np.array([10 * period], dtype=np.int64), 7 * period, float(period))
    assert later.tolist() == [8 * period, 9 * period, 10 * period]
    # jitter is not a drop: a 1.6- or 2.5-period step is left alone
    jitter = np.array([0, 1.6 * period, 4.1 * period], dtype=np.int64)
    assert fill_gaps(jitter, None, float(period)).tolist() == jitter.tolist()
    # no period yet, or no gap: unchanged
    assert fill_gaps(times, None, None) is times
    assert fill_gaps(times[:3], None, float(period)).tolist() == times[:3].tolist()
