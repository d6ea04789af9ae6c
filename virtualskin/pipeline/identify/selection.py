"""Which link carries the payload: each candidate's fit residual and a bootstrap win rate."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from virtualskin.errors import PipelineError
from virtualskin.models.conventions import FloatArray
from virtualskin.pipeline.identify.regressor import holder_name

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel


def end_links(robot: RobotModel) -> tuple[str, ...]:
    """The leaves of the kinematic tree that carry no foot contact (G1: the two wrists)."""
    model = robot.model
    parents = {int(model.parents[j]) for j in range(1, model.njoints)}
    feet = {robot.link_of_frame(contact.frame).name for contact in robot.config.contacts}
    return tuple(link.name for link in robot.links
                 if link.joint_id not in parents and link.name not in feet)


def hand_pair(robot: RobotModel) -> str | None:
    """The holder name ``"A+B"`` of the two end links (``end_links``) when there are exactly
    two (a body held in both hands), else None."""
    ends = end_links(robot)
    return holder_name(ends) if len(ends) == 2 else None


@dataclass(frozen=True)
class LinkSelection:
    """Which link best explains the persistent residual.

    ``cost``: link → residual sum of squares over all DoF rows after that link's OLS fit;
    ``explained``: link → fraction of the residual energy it explains; ``margin``: relative
    cost increase of the runner-up over the best; ``confidence``: fraction of block-bootstrap
    resamples in which the best link also wins.
    """

    best: str
    runner_up: str
    cost: dict[str, float]
    explained: dict[str, float]
    margin: float
    confidence: float

    def verdict(self) -> str:
        if self.confidence >= 0.95 and self.margin >= 0.05:
            sure = "clear"
        elif self.confidence >= 0.7:
            sure = "likely"
        else:
            sure = "uncertain"
        return (f"{self.best} ({sure}: explains {100 * self.explained[self.best]:.1f} % of the residual, "
                f"runner-up {self.runner_up} {100 * self.explained[self.runner_up]:.1f} %, "
                f"margin {100 * self.margin:.1f} %, bootstrap win rate {100 * self.confidence:.0f} %)")


def select_link(stats: Mapping[str, tuple[FloatArray, FloatArray]], block_energy: FloatArray,
                n_resamples: int = 200, seed: int = 0,
                own: Mapping[str, tuple[FloatArray, FloatArray]] | None = None,
                block_rows: FloatArray | None = None) -> LinkSelection:
    """Rank links by how well a payload on each explains the residual.

    ``stats``: link → per-block normal equations ``(H (B, 10, 10), g (B, 10))`` of that link's
    unweighted OLS problem (``block_statistics``); ``block_energy``: (B,) ``Σ‖δE‖²`` per block
    over all DoF rows. A link's cost is the residual energy left after its OLS fit, the rows
    it cannot touch included. ``own``: for a candidate with per-sample unknowns of its own (a
    body held by two links and its internal wrench), ``(block energy (B,), dimensions removed
    per block (B,))`` of the residual with them eliminated, and ``stats`` then holds the
    normal equations of that problem; ``block_rows`` (B,): residual dimensions per block. Its
    cost is its residual energy per remaining dimension scaled to all ``block_rows``
    (unknowns free at each sample also absorb noise: compared per degree of freedom left).
    """
    names = list(stats)
    if len(names) < 2:
        raise PipelineError("link selection needs at least two candidate links")
    energy = float(np.sum(block_energy))
    if energy <= 0:
        raise PipelineError("the residual is exactly zero: there is nothing to identify")

    def explained_energy(H: FloatArray, g: FloatArray) -> float:
        scale = np.sqrt(np.maximum(np.diag(H), 1e-300))
        x = np.linalg.lstsq(H / np.outer(scale, scale), g / scale, rcond=None)[0]
        return float(x @ (g / scale))

    own = own or {}
    if own and block_rows is None:
        raise PipelineError("candidates with their own per-sample unknowns need block_rows")

    def cost_of(name: str, pick: slice | NDArray[np.int64]) -> float:
        H, g = stats[name]
        if name not in own:
            return float(np.sum(block_energy[pick])) - explained_energy(H[pick].sum(0), g[pick].sum(0))
        assert block_rows is not None
        energy_c, removed = own[name]
        rows_total = float(np.sum(block_rows[pick]))
        left = float(np.sum(energy_c[pick])) - explained_energy(H[pick].sum(0), g[pick].sum(0))
        return left * rows_total / max(rows_total - float(np.sum(removed[pick])), 1.0)

    everything = slice(None)
    cost = {n: cost_of(n, everything) for n in names}
    order = sorted(names, key=lambda n: cost[n])
    best, runner = order[0], order[1]
    rng = np.random.default_rng(seed)
    n_blocks = len(block_energy)
    wins = 0
    for _ in range(n_resamples):
        pick = rng.integers(0, n_blocks, n_blocks)
        costs = {n: cost_of(n, pick) for n in names}
        wins += int(min(costs, key=lambda n: costs[n]) == best)
    return LinkSelection(
        best=best, runner_up=runner, cost=cost,
        explained={n: 1.0 - cost[n] / energy for n in names},
        margin=(cost[runner] - cost[best]) / max(cost[best], 1e-300),
        confidence=wins / n_resamples if n_resamples else math.nan,
    )
