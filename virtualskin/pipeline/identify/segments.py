"""Each payload segment of a log identified with the log's payload-free stretches as its baseline.

``identify_segments`` runs: detection (``detect.detect_segments``) on the untared residual;
the posture correction (``posture.fit_posture_bias``: the base inertial parameters of the
robot's own links) fitted on the detection's ``free`` samples and its prediction subtracted
from δE everywhere; detection again on the corrected residual; then, per segment, the joint
fit of ``identify_payload`` over the segment and its neighbouring free stretches, with the
payload's ``presence`` 1 on the segment and 0 on the free samples, transitions and
transients masked out: the constant sensor biases are pinned by the free stretches, the
payload by the difference. The holder link's own inertial-parameter error enters that fit as ten
constant unknowns of its own (``own_link_columns``): the posture correction, fitted on the
unfiltered free samples, leaves an error along the link's own parameters that the low-passed
payload fit would otherwise read as payload (docs/identify.md, "Payloads that come and go").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from virtualskin.models.conventions import BoolArray, FloatArray
from virtualskin.pipeline.identify.detect import Detection, DetectParams, Segment, detect_segments
from virtualskin.pipeline.identify.filters import kernel_consistent
from virtualskin.pipeline.identify.identification import (
    Identification,
    IdentifyParams,
    RefusedError,
    identify_payload,
)
from virtualskin.pipeline.identify.regressor import embed_rows, holder_links, prepared_regressor
from virtualskin.pipeline.identify.series import ResidualSeries
from virtualskin.pipeline.stages.posture import (
    PARAMETER_NAMES,
    BaseParameters,
    PostureBias,
    fit_posture_bias,
)

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel

MIN_FREE_S = 2.0
"""[s] Fewer payload-free seconds than this and the posture correction is not fitted (a note
says so): the baseline is then the constant sensor biases alone."""


@dataclass(frozen=True)
class SegmentIdentification:
    """One detected segment and what came of it.

    ``identification``: the payload fitted on the segment (None when refused); ``refusal``:
    why it was not identified (None when identified), naming the segment's times and, where
    computed, the condition number and the motion that would help; ``explained_share``:
    ``1 − energy after / before`` of the filtered residual on the segment's samples (nan when
    refused); ``condition_number``: of the fit's scaled regressor (nan when not computed).
    """

    segment: Segment
    identification: Identification | None
    refusal: str | None
    explained_share: float = math.nan
    condition_number: float = math.nan

    @property
    def identified(self) -> bool:
        return self.identification is not None


@dataclass(frozen=True)
class SegmentRun:
    """What ``identify_segments`` did: ``segments`` (one per segment of ``detection``, the
    detection on the corrected residual), ``first`` (the detection on the untared residual,
    whose ``free`` samples fitted ``posture``), ``posture`` (None when not fitted), ``series``
    (the corrected residual), ``notes``."""

    segments: tuple[SegmentIdentification, ...]
    detection: Detection
    first: Detection
    posture: PostureBias | None
    series: ResidualSeries
    notes: tuple[str, ...] = ()

    def strongest(self) -> SegmentIdentification | None:
        """The identified segment with the largest load (None when none is identified)."""
        done = [s for s in self.segments if s.identified]
        return max(done, key=lambda s: abs(s.segment.load_n)) if done else None


def posture_corrected(robot: RobotModel, series: ResidualSeries, free: BoolArray,
                      base: BaseParameters | None = None) -> tuple[ResidualSeries, PostureBias]:
    """``series`` minus the robot's own model error that the posture model fits on the ``free``
    samples (N,): ``δE − Y_b θ − c``, the prediction filtered like ``residual_series`` filters
    δE (``kernel_consistent``: the part linear in the accelerations as it is, the rest through
    ``K``), and ``c`` the fit's per-row constant (the free level: the weight of the robot's
    own mass error, which a nearly upright base cannot tell from a constant, and the sensor
    offsets), so that the free stretches read zero load. ``base``: the robot's
    ``BaseParameters`` if already computed."""
    bias = fit_posture_bias(robot, series.q, series.v, series.a, series.residual, free, base=base)
    predicted = bias.predict(series.q, series.v, series.a)
    if series.kernel is not None:
        still = bias.predict(series.q, series.v, np.zeros_like(series.a))
        predicted = kernel_consistent(predicted, still, series.kernel)
    return series._replace(residual=series.residual - predicted - bias.offset[None, :]), bias


OWN_PREFIX = "own"
"""Nuisance names of the holder link's own parameter error: ``own.<link>.<parameter>``."""


def own_link_columns(robot: RobotModel, series: ResidualSeries, holder: str
                     ) -> tuple[FloatArray, tuple[str, ...]]:
    """The holder's own inertial-parameter error as constant unknowns: ``(N, nv, 10 k)`` columns
    ``J_Lᵀ Y_L`` of each of its ``k`` links (one, or two for ``"A+B"``), built like the payload
    regressor (``kernel_consistent`` with ``series.kernel``, no presence: the link's model error
    is there with or without the payload, unfiltered: ``identify_once`` low-passes nuisance
    columns itself), and their names ``own.<link>.<parameter>`` (``PARAMETER_NAMES``)."""
    n = len(series.t)
    dt = float(np.median(np.diff(series.t))) if n > 1 else 1.0
    blocks, names = [], []
    for link in holder_links(holder):
        reg = prepared_regressor(robot, series.q, series.v, series.a, link, dt, None,
                                 np.arange(n, dtype=np.int64), 1, series.kernel, None)
        blocks.append(embed_rows(reg, np.arange(robot.nv, dtype=np.int64)))
        names += [f"{OWN_PREFIX}.{link}.{x}" for x in PARAMETER_NAMES]
    return np.concatenate(blocks, axis=2), tuple(names)


def _span(segment: Segment) -> str:
    return f"{segment.start:.2f}–{segment.end:.2f} s"


def segment_window(detection: Detection, index: int, t: FloatArray
                   ) -> tuple[slice, FloatArray, BoolArray]:
    """The fit of segment ``index``: the window (a slice of the samples: from the previous
    segment's end to the next segment's start, or the log's ends), the payload's presence
    (1 between the segment's ``start`` and ``end`` [s], the transition midpoints, else 0) and
    the samples that enter the fit (the segment's steady part and the free samples)."""
    t = np.asarray(t, dtype=float)
    segments = detection.segments
    seg = segments[index]
    lo = 0 if index == 0 else int(np.searchsorted(t, segments[index - 1].end, side="right"))
    hi = len(t) if index + 1 == len(segments) else int(np.searchsorted(t, segments[index + 1].start,
                                                                        side="left"))
    window = slice(lo, hi)
    tw = t[window]
    presence = ((tw >= seg.start) & (tw <= seg.end)).astype(float)
    steady = np.zeros(len(t), dtype=bool)
    steady[seg.i0:seg.i1] = True
    mask = (np.asarray(detection.free, dtype=bool) | steady)[window]
    return window, presence, mask


def identify_segment(robot: RobotModel, series: ResidualSeries, detection: Detection, index: int,
                     params: IdentifyParams | None = None, *, own_link: bool = True
                     ) -> SegmentIdentification:
    """Identify segment ``index`` of ``detection`` on ``series`` (``segment_window``), or refuse
    it: two payloads overlapping in it (``changes``), a steady part shorter than
    ``params.min_duration_s``, too little motion or a condition number above
    ``params.max_condition`` (``RefusedError``). ``own_link``: fit the holder link's own
    parameter error alongside (``own_link_columns``; the link selected first when
    ``params.link`` is None) when the window holds at least ``MIN_FREE_S`` of free samples
    (without them it is the payload itself)."""
    p = params or IdentifyParams()
    seg = detection.segments[index]
    if seg.changes:
        times = ", ".join(f"{x:.2f}" for x in seg.changes)
        return SegmentIdentification(seg, None, (
            f"segment {_span(seg)}: the load changes inside it (at {times} s): two payloads overlap, "
            "possibly on two links, and one rigid body cannot explain it; record each payload "
            "attached alone"))
    t = np.asarray(series.t, dtype=float)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else math.nan
    steady_s = max(seg.i1 - seg.i0, 0) * dt
    if not steady_s >= p.min_duration_s:
        return SegmentIdentification(seg, None, (
            f"segment {_span(seg)}: its steady part lasts {steady_s:.2f} s, shorter than the "
            f"{p.min_duration_s:g} s needed; keep the payload on for longer while the link moves"))
    window, presence, mask = segment_window(detection, index, t)
    inside = np.zeros(len(t), dtype=bool)
    inside[window] = True
    part = series.select(inside)
    free_s = float(np.sum(mask & (presence == 0.0))) * dt

    def fit(params_: IdentifyParams, nuisance: FloatArray | None, names: tuple[str, ...]) -> Identification:
        return identify_payload(robot, part.t, part.q, part.v, part.a, part.residual, params_,
                                nuisance=nuisance, nuisance_names=names, kernel=part.kernel,
                                accel_response=part.accel_response, presence=presence,
                                sample_mask=mask, sample_nuisance=part.sample_nuisance)

    given = tuple(part.nuisance_names)
    try:
        if not (own_link and p.biases and free_s >= MIN_FREE_S):
            result = fit(p, part.nuisance, given)
        else:
            first: Identification | None = None
            link = p.link
            if link is None:  # the selection first (its own resamples), then the joint fit
                first = fit(replace(p, bootstrap=0), part.nuisance, given)
                link = first.holder
            columns, names = own_link_columns(robot, part, link)
            nuisance = columns if part.nuisance is None else np.concatenate([part.nuisance, columns], axis=2)
            result = fit(replace(p, link=link), nuisance, given + names)
            if first is not None:
                result = replace(result, selection=first.selection)
    except RefusedError as err:
        return SegmentIdentification(seg, None, f"segment {_span(seg)}: {err}",
                                     condition_number=err.condition_number)
    return SegmentIdentification(seg, result, None, result.explained_share, result.condition_number)


def identify_segments(robot: RobotModel, series: ResidualSeries, params: IdentifyParams | None = None,
                      detect_params: DetectParams | None = None, *, posture: bool = True,
                      base: BaseParameters | None = None, own_link: bool = True) -> SegmentRun:
    """Find the payload segments of ``series`` (untared, ``residual_series``) and identify each
    with the log's free stretches as its baseline (module docstring). ``posture``: fit and
    subtract the posture correction (off: the constant sensor biases alone are the
    baseline; also off, with a note, when ``series.sample_nuisance`` holds per-sample unknowns;
    ``base``: the robot's ``BaseParameters`` if already computed). ``params.link``:
    the link of every segment (None: selected per segment). ``own_link``: as
    ``identify_segment``."""
    p = params or IdentifyParams()
    first = detect_segments(robot, series, detect_params)
    notes: list[str] = []
    bias: PostureBias | None = None
    corrected = series
    free_s = float(np.sum(first.free)) * (float(np.median(np.diff(series.t))) if len(series.t) > 1 else 0.0)
    if posture and series.sample_nuisance is not None:
        notes.append("the robot's own model error is not corrected: per-sample unknowns (feet "
                     "without F/T) are in the residual, which the posture model cannot fit")
    elif posture and free_s >= MIN_FREE_S:
        corrected, bias = posture_corrected(robot, series, first.free, base)
    elif posture:
        notes.append(f"only {free_s:.1f} s of the log are payload-free (< {MIN_FREE_S:g} s): the "
                     "robot's own model error is not corrected, only constant sensor biases")
    detection = detect_segments(robot, corrected, detect_params) if bias is not None else first
    if not detection.segments:
        return SegmentRun((), detection, first, bias, corrected, tuple(notes))
    results = tuple(identify_segment(robot, corrected, detection, k, p, own_link=own_link)
                    for k in range(len(detection.segments)))
    return SegmentRun(results, detection, first, bias, corrected, tuple(notes))


def refusal_summary(run: SegmentRun) -> str:
    """One line naming every segment and why none could be identified (for the error)."""
    if not run.segments:
        return "no payload segment found in the log"
    return "no payload segment could be identified: " + "; ".join(
        s.refusal or "" for s in run.segments)


__all__ = ["MIN_FREE_S", "OWN_PREFIX", "SegmentIdentification", "SegmentRun", "identify_segment",
           "identify_segments", "own_link_columns", "posture_corrected", "refusal_summary", "segment_window"]
