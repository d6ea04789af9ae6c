"""Payload segments: world load against Newton's law, the level fit against brute force, detection on
synthetic residuals with known payloads and pushes, and (slow) on simulated logs."""

from __future__ import annotations

import itertools

import numpy as np
import pinocchio as pin
import pytest

from tests.pipeline.identify import synthetic_payload as sp
from virtualskin.errors import PipelineError
from virtualskin.models import conventions as cv
from virtualskin.models.inertia import Payload
from virtualskin.pipeline.identify import detect as det


@pytest.fixture(scope="module")
def series(g1):
    """A 24 s payload-free excitation at 100 Hz (noise, per-row offsets)."""
    return sp.excitation_series(g1, seed=3, duration=24.0)


def _spans(detection, t):
    return [(float(t[a]), float(t[b - 1])) for a, b in detection.transient]


# --------------------------------------------------------------------------- world load
def test_world_load_is_the_force_on_a_link(g1, series):
    """A world force on any link's origin reads back whole from δE's base rows."""
    quiet = series._replace(residual=np.zeros_like(series.residual))
    force = np.array([12.0, -7.0, 25.0])
    for link in ("torso_link", "left_wrist_yaw_link", "right_knee_link"):
        pushed = sp.inject_force(g1, quiet, link, force, 2.0, 6.0, ramp_s=0.1)
        load = det.world_load(g1, pushed)
        on = (series.t > 2.1) & (series.t < 5.9)
        np.testing.assert_allclose(load[on], np.broadcast_to(force, (on.sum(), 3)), atol=1e-9)
        np.testing.assert_allclose(load[series.t < 1.9], 0.0, atol=1e-12)


def test_world_load_of_a_payload_is_its_weight_less_its_inertial_force(g1, series):
    """Newton: the load of a body on the moving robot is ``m (g − a_c)``, ``a_c`` the classical
    acceleration of its centre of mass (from Pinocchio's link accelerations, apart from the
    regressor)."""
    quiet = series._replace(residual=np.zeros_like(series.residual))
    body = sp.BACKPACK
    load = det.world_load(g1, sp.inject_payload(g1, quiet, body, None, None))
    model, data = g1.model, g1.model.createData()
    frame = g1.link(body.link).frame_id
    com = np.asarray(body.com)
    for i in range(0, len(series.t), 97):
        pin.forwardKinematics(model, data, series.q[i], series.v[i], series.a[i])
        pin.updateFramePlacements(model, data)
        v = pin.getFrameVelocity(model, data, frame, pin.ReferenceFrame.LOCAL)
        a = pin.getFrameAcceleration(model, data, frame, pin.ReferenceFrame.LOCAL)
        w = v.angular
        a_com_link = (a.linear + np.cross(w, v.linear) + np.cross(a.angular, com)
                      + np.cross(w, np.cross(w, com)))
        a_com = data.oMf[frame].rotation @ a_com_link
        np.testing.assert_allclose(load[i], body.mass * (cv.GRAVITY_WORLD - a_com), atol=1e-8)


def test_world_load_refuses_a_series_of_another_robot(g1, series):
    with pytest.raises(PipelineError, match="residual"):
        det.world_load(g1, series._replace(residual=series.residual[:, :10]))


# --------------------------------------------------------------------------- level fit
def _brute_force(y, min_len, penalty):
    n = len(y)
    best, best_cost = None, np.inf
    for k in range(n):
        for cuts in itertools.combinations(range(1, n), k):
            bounds = [0, *cuts, n]
            if min(b - a for a, b in itertools.pairwise(bounds)) < min_len:
                continue
            cost = sum(np.sum((y[a:b] - y[a:b].mean()) ** 2) + penalty for a, b in itertools.pairwise(bounds))
            if cost < best_cost - 1e-12:
                best, best_cost = list(itertools.pairwise(bounds)), cost
    return best


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_piecewise_constant_is_the_optimal_partition(seed):
    rng = np.random.default_rng(seed)
    y = np.repeat(rng.normal(size=4) * 3, rng.integers(2, 4, size=4)) + rng.normal(size=1)[0]
    y = y + 0.5 * rng.normal(size=len(y))
    for min_len, penalty in ((1, 1.0), (2, 2.0), (3, 0.5)):
        assert det.piecewise_constant(y, min_len, penalty) == _brute_force(y, min_len, penalty)


def test_merge_close_joins_levels_closer_than_the_step():
    y = np.array([0.0] * 5 + [1.0] * 5 + [10.0] * 5 + [10.5] * 5)
    groups = det.merge_close([[(0, 5)], [(5, 10)], [(10, 15)], [(15, 20)]], y, 2.0)
    assert groups == [[(0, 5), (5, 10)], [(10, 15), (15, 20)]]


def test_detect_params_refuse_bad_thresholds():
    for bad in ({"min_step_kg": 0.0}, {"max_angle_deg": 120.0}, {"min_piece_s": 5.0},
                {"guard_s": -1.0}, {"transient_on_n": 2.0, "transient_off_n": 5.0}):
        with pytest.raises(PipelineError):
            det.DetectParams(**bad)


# --------------------------------------------------------------------------- detection
@pytest.mark.parametrize(("body", "attach", "detach"), [
    (sp.BACKPACK, 6.0, 14.0), (sp.TOOL, 5.3, 16.1), (sp.BACKPACK, None, 12.3), (sp.TOOL, 8.4, None)])
def test_a_payload_that_comes_and_goes_is_found(g1, series, body, attach, detach):
    loaded = sp.inject_payload(g1, series, body, attach, detach, ramp_s=0.5)
    found = det.detect_segments(g1, loaded)
    assert len(found.segments) == 1, found.segments
    seg = found.segments[0]
    assert seg.open_start == (attach is None) and seg.open_end == (detach is None)
    assert seg.start == pytest.approx(series.t[0] if attach is None else attach, abs=0.1)
    assert seg.end == pytest.approx(series.t[-1] if detach is None else detach, abs=0.1)
    assert seg.changes == ()
    assert seg.mass_kg == pytest.approx(body.mass, abs=0.1)
    t = series.t
    assert np.all((t[seg.i0:seg.i1] >= seg.start) & (t[seg.i0:seg.i1] <= seg.end))
    inside = (t > seg.start - 0.5) & (t < seg.end + 0.5)
    assert not np.any(found.free[inside])
    assert found.free[~inside].mean() > 0.95


def test_short_free_stretches_at_both_ends_are_the_free_level(g1):
    """11 s, the payload 2.5–8.5 s: 2.5 s free at each end (``min_end_s``) is enough."""
    short = sp.excitation_series(g1, seed=4, duration=11.0)
    found = det.detect_segments(g1, sp.inject_payload(g1, short, sp.BACKPACK, 2.5, 8.5))
    (seg,) = found.segments
    assert (seg.start, seg.end) == pytest.approx((2.5, 8.5), abs=0.1)
    assert not seg.open_start and not seg.open_end
    assert found.free_untared and found.free[short.t < 1.5].all() and found.free[short.t > 9.5].all()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_no_payload_no_segment(g1, seed):
    clean = sp.excitation_series(g1, seed=seed, duration=20.0, model_error=((sp.TOOL, 0.5),))
    found = det.detect_segments(g1, clean)
    assert found.segments == ()
    assert found.transient == ()
    assert found.free.all()


def test_a_payload_for_the_whole_log_shows_only_by_its_untared_level(g1, series):
    """No step: a 3 kg body throughout is one open segment (the untared level exceeds
    ``untared_min_kg``), a 1 kg model error throughout is none."""
    carried = det.detect_segments(g1, sp.inject_payload(g1, series, sp.BACKPACK, None, None))
    assert len(carried.segments) == 1 and not carried.free_untared and not carried.free.any()
    seg = carried.segments[0]
    assert seg.open_start and seg.open_end
    assert seg.mass_kg == pytest.approx(sp.BACKPACK.mass, abs=0.3)  # plus the series' offset
    error = Payload("pelvis", 1.0, (0.0, 0.0, 0.0), (0.01, 0.01, 0.01, 0.0, 0.0, 0.0))
    assert det.detect_segments(g1, sp.inject_payload(g1, series, error, None, None)).segments == ()


@pytest.mark.parametrize("force", [(20.0, 0.0, 0.0), (0.0, 14.0, -14.0), (0.0, 0.0, -20.0)])
def test_a_push_is_a_transient_not_a_segment(g1, series, force):
    """2 s pushes of 20 N, horizontal, oblique, straight down: transients, never free."""
    pushed = sp.inject_force(g1, series, "torso_link", force, 8.0, 10.0, ramp_s=0.2)
    found = det.detect_segments(g1, pushed)
    assert found.segments == ()
    (span,) = _spans(found, series.t)
    assert span[0] == pytest.approx(8.0, abs=0.2) and span[1] == pytest.approx(10.0, abs=0.2)
    assert not found.free[(series.t > 7.9) & (series.t < 10.1)].any()
    assert found.free[(series.t < 7.0) | (series.t > 11.0)].all()


def test_a_long_horizontal_push_is_no_payload(g1, series):
    """10 s of 25 N mostly horizontal (its vertical part 5 N, above the step): too far from
    vertical for a payload, a transient."""
    found = det.detect_segments(g1, sp.inject_force(g1, series, "torso_link", (25.0, 0.0, -5.0), 6.0, 16.0))
    assert found.segments == ()
    (span,) = _spans(found, series.t)
    assert span == pytest.approx((6.0, 16.0), abs=0.2)


def test_a_push_during_a_payload_is_a_transient_inside_its_segment(g1, series):
    loaded = sp.inject_payload(g1, series, sp.BACKPACK, 4.0, 18.0)
    found = det.detect_segments(g1, sp.inject_force(g1, loaded, "torso_link", (0.0, 15.0, -15.0), 9.0, 11.0))
    (seg,) = found.segments
    assert (seg.start, seg.end) == pytest.approx((4.0, 18.0), abs=0.1)
    assert seg.changes == ()
    assert seg.mass_kg == pytest.approx(sp.BACKPACK.mass, abs=0.1)  # the push's samples left out
    (span,) = _spans(found, series.t)
    assert span == pytest.approx((9.0, 11.0), abs=0.2)


def test_two_overlapping_payloads_give_changes(g1, series):
    """Backpack 4–14 s, tool 9–19 s: one segment 4–19 s with changes at 9 and 14 s."""
    both = sp.inject_payload(g1, sp.inject_payload(g1, series, sp.BACKPACK, 4.0, 14.0), sp.TOOL, 9.0, 19.0)
    (seg,) = det.detect_segments(g1, both).segments
    assert (seg.start, seg.end) == pytest.approx((4.0, 19.0), abs=0.1)
    assert seg.changes == pytest.approx((9.0, 14.0), abs=0.1)


def test_two_payloads_one_after_the_other_are_two_segments(g1, series):
    both = sp.inject_payload(g1, sp.inject_payload(g1, series, sp.BACKPACK, 2.5, 8.5), sp.TOOL, 13.0, 20.0)
    first, second = det.detect_segments(g1, both).segments
    times = (first.start, first.end, second.start, second.end)
    assert times == pytest.approx((2.5, 8.5, 13.0, 20.0), abs=0.1)
    assert first.mass_kg == pytest.approx(sp.BACKPACK.mass, abs=0.1)
    assert second.mass_kg == pytest.approx(sp.TOOL.mass, abs=0.1)


# --------------------------------------------------------------------------- simulated logs (slow)
def _simulated(g1, directory, name, seed, *, payload=True, duration=None):
    """simulate NAME (realistic sensors, 5 % mass mismatch of seed ``seed``) → convert →
    ``residual_series``: the dataset and the series."""
    import dataclasses

    from virtualskin.data.convert import convert_log
    from virtualskin.data.dataset import load_dataset
    from virtualskin.data.sim.run import SimulationOptions, simulate
    from virtualskin.data.sim.scenarios import builtin_scenario
    from virtualskin.pipeline.identify.series import residual_series

    scenario = builtin_scenario(name)
    if not payload:
        scenario = dataclasses.replace(scenario, payload=None, presence=None)
    log = directory / f"{name}-{seed}.mcap"
    simulate(g1, scenario, log, SimulationOptions(noise="realistic", seed=seed, mismatch=0.05,
                                                  mismatch_seed=seed, duration=duration))
    convert_log(log, g1, directory / f"{name}-{seed}")
    dataset = load_dataset(directory / f"{name}-{seed}", log=None)
    return dataset, residual_series(g1, dataset.signals, biases=False)


def _largest_level_change(g1, series, params):
    """The largest change [N] of the downward load's median over windows of
    ``min_duration_s`` (low-passed as the level fit sees it): what a false segment would need
    to exceed ``min_step_n``."""
    from virtualskin.pipeline.identify.filters import lowpass

    t = series.t
    down = -lowpass(det.world_load(g1, series), float(np.median(np.diff(t))), params.lowpass_hz)[:, 2]
    width = int(params.min_duration_s / float(np.median(np.diff(t))))
    medians = [np.median(down[i:i + width]) for i in range(0, len(t) - width, width // 8)]
    return float(np.max(medians) - np.min(medians))


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(10))
def test_no_false_segment_on_simulated_excitation(g1, tmp_path, seed):
    """pickup's motion without the payload, 20 s (stand, excitation, stand, excitation),
    realistic sensors, 5 % mismatch: no segment, and the load's level moves by less than half
    the smallest payload step."""
    _, series = _simulated(g1, tmp_path, "pickup", seed, payload=False, duration=20.0)
    params = det.DetectParams()
    found = det.detect_segments(g1, series, params)
    assert found.segments == ()
    assert _largest_level_change(g1, series, params) < 0.5 * params.min_step_n
    assert found.free.mean() > 0.95


@pytest.mark.slow
@pytest.mark.parametrize("name", ["dynamic", "two-hands"])
def test_pushes_are_not_payloads_on_simulated_logs(g1, tmp_path, name):
    """dynamic (four 2 s forces during squats) and two-hands (overlapping 3 s pushes): no
    segment; every force episode of the truth lies in a transient."""
    dataset, series = _simulated(g1, tmp_path, name, 0)
    found = det.detect_segments(g1, series)
    assert found.segments == ()
    truth = np.linalg.norm(dataset.signals[["truth.fx", "truth.fy", "truth.fz"]].to_numpy(), axis=1)
    strong = truth > 12.0
    assert strong.any()
    assert not found.free[strong].any()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["pickup", "tool"])
def test_simulated_payload_times(g1, tmp_path, name):
    """pickup (3 kg backpack) and tool (1.5 kg in the left hand), realistic sensors, 5 %
    mismatch: one segment whose midpoints are the truth's within 0.1 s (the issue asks 0.2 s)
    and whose load is the payload's weight within 5 %."""
    from virtualskin.data.dataset import truth_payload_times

    dataset, series = _simulated(g1, tmp_path, name, 1)
    attach, detach = truth_payload_times(dataset.meta)
    mass = dataset.meta["truth"]["payload"]["mass"]
    (seg,) = det.detect_segments(g1, series).segments
    assert (seg.start, seg.end) == pytest.approx((attach, detach), abs=0.1)
    assert seg.changes == ()
    assert seg.mass_kg == pytest.approx(mass, rel=0.05)
