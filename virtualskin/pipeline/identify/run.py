"""``identify_dataset``: the payload on a link of a dataset's robot, what ``vskin identify`` runs."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from virtualskin.data.dataset import Dataset, load_dataset, robot_entry, truth_payload_times
from virtualskin.errors import PipelineError
from virtualskin.models.conventions import FloatArray
from virtualskin.models.inertia import Payload
from virtualskin.models.robot import RobotModel
from virtualskin.pipeline.identify.baseline import subtract_baseline_debiased
from virtualskin.pipeline.identify.detect import DetectParams
from virtualskin.pipeline.identify.document import identification_document, segments_document
from virtualskin.pipeline.identify.fit import BoundingBox, method_spec
from virtualskin.pipeline.identify.identification import Identification, IdentifyParams, identify_payload
from virtualskin.pipeline.identify.regressor import check_holder
from virtualskin.pipeline.identify.segments import SegmentIdentification, identify_segments, refusal_summary
from virtualskin.pipeline.identify.series import residual_series

Window = tuple[float | None, float | None]
"""A time span ``(t0, t1)`` [s] of a log; None on either side: the log's first or last sample."""

DEFAULTS = IdentifyParams()
"""The defaults of ``identify_dataset`` (and of ``vskin identify``'s options)."""


@dataclass(frozen=True)
class IdentifyResult:
    """What ``identify_dataset`` found: the identification, the simulator's truth when the
    dataset holds one (``meta.json``'s ``truth.payload``), and the ``payload.toml`` document.
    With ``detect``: ``segments``, one per payload segment found (``identification`` is the
    strongest identified one), ``truth_times`` the truth's ``(attach, detach)`` [s, dataset
    time; None: from the log's start / until its end], and ``notes``."""

    identification: Identification
    truth: Payload | None
    document: dict[str, Any]
    segments: tuple[SegmentIdentification, ...] = ()
    truth_times: tuple[float | None, float | None] = (None, None)
    notes: tuple[str, ...] = ()


def truth_links(meta: Mapping[str, Any]) -> tuple[str, ...]:
    """The links holding a simulated log's payload when more than one (``truth.payload.links``), else ()."""
    payload = (meta.get("truth") or {}).get("payload") or {}
    links = tuple(str(link) for link in payload.get("links") or ())
    return links if len(links) > 1 else ()


def _add_truth_links(document: dict[str, Any], result: Identification, meta: Mapping[str, Any]) -> None:
    """``truth.links`` and whether the fit's holder is the truth's (a body held by two links)."""
    links = truth_links(meta)
    if "truth" in document and (links or result.links):
        document["truth"]["links"] = list(links)
        document["truth"]["link_correct"] = tuple(result.links) == links


def truth_payload(meta: Mapping[str, Any]) -> Payload | None:
    """The payload of a simulated log (``meta["truth"]["payload"]``), None when there is none."""
    payload = (meta.get("truth") or {}).get("payload")
    return Payload.from_dict(payload) if payload else None


def resolve_window(window: Window | None, t: FloatArray) -> tuple[float, float]:
    """``window`` with its open sides closed by the log's span, checked against ``t`` (N,) [s]."""
    t = np.asarray(t, dtype=float)
    lo, hi = float(t[0]), float(t[-1])
    if window is None:
        return lo, hi
    t0 = lo if window[0] is None else float(window[0])
    t1 = hi if window[1] is None else float(window[1])
    if t1 <= t0:
        text = ":".join("" if x is None else f"{x:g}" for x in window)
        raise PipelineError(f"window '{text}': T1 must exceed T0")
    eps = 1e-9 + 1e-9 * abs(hi)
    if t0 < lo - eps or t1 > hi + eps:
        raise PipelineError(f"window {t0:g}:{t1:g} s lies outside the log, which spans "
                            f"{lo:g}:{hi:.6g} s")
    return t0, t1


def _dataset(dataset: Dataset | str | Path) -> tuple[Dataset, str]:
    """The dataset and the name the output document records for it (the path as given)."""
    if isinstance(dataset, Dataset):
        return dataset, str(dataset.path)
    return load_dataset(dataset), str(dataset)


def identify_dataset(dataset: Dataset | str | Path, *, robot: RobotModel | str | None = None,
                     link: str | None = None, window: Window | None = None,
                     baseline: Dataset | str | Path | None = None, method: str = DEFAULTS.method,
                     box: BoundingBox | None = None, lowpass_hz: float | None = DEFAULTS.lowpass_hz,
                     max_condition: float = DEFAULTS.max_condition, bootstrap: int = DEFAULTS.bootstrap,
                     biases: bool | None = None, detect: bool = False,
                     detect_params: DetectParams | None = None) -> IdentifyResult:
    """Identify a payload rigidly fixed on a link from a dataset (``vskin identify``).

    ``dataset``, ``baseline``: a dataset folder or a loaded ``Dataset``; ``baseline`` is a log
    of the same motion without the payload, whose δE is subtracted. ``robot``: a loaded
    model, a robot name or config path, None for the robot the dataset's ``meta.json`` names.
    ``link``: the payload's link, None to select it. ``window``: the time span to fit [s].
    ``method``: a key of ``METHODS``; ``box``: the payload's bounding box (lmi only).
    ``lowpass_hz``: zero-phase low-pass of regressor and residual [Hz], None or ≤ 0: off.
    ``max_condition``: refuse above this condition number of the scaled regressor.
    ``bootstrap``: block-bootstrap resamples (≤ 0: OLS covariance). ``biases``: fit constant
    sensor biases alongside; None: on without a baseline, off with one.

    ``detect``: find the payload segments (attach and detach times) in the log and identify
    each with the log's payload-free stretches as the baseline (``identify_segments``;
    ``detect_params`` for the detection); ``window`` then restricts the log the detection
    sees, ``link`` fixes every segment's link, and ``baseline`` is refused (the free stretches
    are the baseline). Raises PipelineError naming each segment's refusal when none can be
    identified.
    """
    if box is not None and not method_spec(method).constrained:
        raise PipelineError(f"a bounding box needs --method lmi (got '{method}')")
    if detect and baseline is not None:
        raise PipelineError("detect uses the log's own payload-free stretches as its baseline; "
                            "a separate baseline log cannot be combined with it (drop one of them)")
    fit_biases = baseline is None if biases is None else biases
    data, name = _dataset(dataset)
    if isinstance(robot, RobotModel):
        model = robot
    else:
        model = RobotModel.load(robot or robot_entry(data.meta))
    if link is not None:
        check_holder(model, link)  # raises ModelError listing the valid links
    if "t" not in data.signals.columns or len(data.signals) < 2:
        raise PipelineError(f"dataset {name} has no time column or fewer than 2 samples")
    t0, t1 = resolve_window(window, data.signals["t"].to_numpy(dtype=float))
    series = residual_series(model, data.signals, biases=fit_biases or baseline is not None)
    params = IdentifyParams(method=method, link=link, box=box,
                            lowpass_hz=lowpass_hz if lowpass_hz is not None and lowpass_hz > 0 else None,
                            max_condition=max_condition, bootstrap=max(bootstrap, 0), biases=fit_biases)
    baseline_name = None
    if baseline is not None:
        base_data, baseline_name = _dataset(baseline)
        base_series = residual_series(model, base_data.signals, biases=True)
        series = subtract_baseline_debiased(model, series, base_series, params)
    mask = (series.t >= t0 - 1e-12) & (series.t <= t1 + 1e-12)
    if not np.any(mask):
        raise PipelineError(f"window {t0:g}:{t1:g} s holds no sample")
    series = series.select(mask)
    truth = truth_payload(data.meta)
    if detect:
        run = identify_segments(model, series, params, detect_params)
        best = run.strongest()
        if best is None or best.identification is None:
            raise PipelineError(f"{name}: {refusal_summary(run)}")
        times = truth_payload_times(data.meta) if truth is not None else (None, None)
        document = identification_document(best.identification, dataset=name, truth=truth)
        _add_truth_links(document, best.identification, data.meta)
        document |= segments_document(run.segments)
        document["detect"] = {"posture_correction": "base-parameters" if run.posture is not None else "off"}
        if truth is not None:
            document["truth"] |= {key: value for key, value in zip(("attach", "detach"), times, strict=True)
                                  if value is not None}
        if run.notes:
            document["notes"] = [*document.get("notes", []), *run.notes]
        return IdentifyResult(best.identification, truth, document, run.segments, times, run.notes)
    result = identify_payload(model, series.t, series.q, series.v, series.a, series.residual, params,
                              nuisance=series.nuisance, nuisance_names=series.nuisance_names,
                              kernel=series.kernel, accel_response=series.accel_response,
                              sample_nuisance=series.sample_nuisance)
    document = identification_document(result, dataset=name, baseline=baseline_name, truth=truth)
    _add_truth_links(document, result, data.meta)
    return IdentifyResult(result, truth, document)
