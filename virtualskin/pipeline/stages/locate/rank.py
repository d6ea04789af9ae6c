"""Ranking the link hypotheses of each sample: best link, runner-up and their cost margin."""

from __future__ import annotations

import numpy as np

from virtualskin.models.conventions import FloatArray, IntArray
from virtualskin.pipeline.stages.locate.kernel import rank_rows


def link_cost(e1: FloatArray, force_magnitude: FloatArray, gap: FloatArray) -> FloatArray:
    """The cost [m] of each hypothesis: ``√((e1/|F|)² + gap²)``, the lever-arm error of the
    line (``e1`` (..., L) [N·m] over ``force_magnitude`` (...,) [N]) and the gap (..., L) [m]
    to the surface, added in quadrature."""
    return np.asarray(np.sqrt((e1 / force_magnitude[..., None]) ** 2 + gap**2))


def rank_links(cost: FloatArray, reference: bool = False
               ) -> tuple[IntArray, IntArray, FloatArray]:
    """Per sample of ``cost`` (N, L) [m]: the best and runner-up link indices (N,) (−1: no
    finite cost) and the margin (N,) [m], runner-up cost − best (NaN without a runner-up).
    Ties go to the first link (a stable sort). ``reference``: the numpy form; otherwise the
    compiled scan (``kernel.rank_rows``, the same indices and margins)."""
    if not reference:
        cost = np.ascontiguousarray(cost, dtype=float)
        best = np.empty(len(cost), dtype=np.int64)
        runner = np.empty(len(cost), dtype=np.int64)
        margin = np.empty(len(cost))
        rank_rows(cost, best, runner, margin)
        return best, runner, margin
    ranked = np.where(np.isfinite(cost), cost, np.inf)
    order = np.argsort(ranked, axis=1, kind="stable")
    rows = np.arange(len(cost))
    best = order[:, 0].astype(np.int64)
    if cost.shape[1] > 1:
        runner = order[:, 1].astype(np.int64)
        with np.errstate(invalid="ignore"):
            margin = ranked[rows, runner] - ranked[rows, best]
    else:
        runner = np.full(len(cost), -1, dtype=np.int64)
        margin = np.full(len(cost), np.inf)
    none = ~np.isfinite(ranked[rows, best])
    best[none] = -1
    runner[none] = -1
    margin = np.where(none | ~np.isfinite(margin), np.nan, margin)
    return best, runner, margin
