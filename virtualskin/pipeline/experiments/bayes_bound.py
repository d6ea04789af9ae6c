"""The Bayes-error bound of every truth episode of a simulated dataset, per episode and pair.

``episode_bounds(dataset, label, robot)`` reads the dataset's truth (``truth.link``, force,
point), the cached outputs of the estimate ``label`` (stage ``state``: the poses; stage
``wrench``: the tared residual and its noise model, ``Wrench.noise()``) and the estimate's
per-sample links, and for each truth episode (a maximal run of one non-empty truth link;
its plateau as ``evaluate.plateau_mask``) computes with ``stages.bayes``:

- the contact's signature ``s``: the mean over the plateau of ``J_kᵀ(q_t) [F_t; x_t × F_t]``
  (truth force and point, estimated poses, every ``SIGNATURE_STRIDE``-th sample);
- ``Σ_mean`` from the noise model over the plateau and the estimate's tare window
  (``bayes.contact_noise``);
- every searched link's hypothesis set at the plateau's middle pose: a force at any of its
  surface points (``geometry="mesh"``: the mesh's distinct vertices, at most
  ``max_points`` of them, a seeded subsample; ``"ellipsoid"``: ``max_points`` Fibonacci
  points of its ellipsoid), and without geometry its 6-D wrench span;
- the nearest rival and its whitened distance ``d``, the pairwise error ``Φ(−d/2)``, and the
  Monte-Carlo accuracy among the searched links of the Bayes rule (``accuracy``, the bound)
  and of the GLRT (``accuracy_glrt``), ``draws`` draws (links whose noise-free distance
  exceeds ``PRUNE_D`` are left out of the draws: they never win); the same without
  geometry (``accuracy_wrench``: 6-D spans, Bayes rule);
- diagnostics: ``self_d`` (the distance of ``s`` to its own link's sampled set: what the
  surface sampling costs, 0 for a perfect sampling), ``white_share`` (the white term's
  share of the noise along the discriminant to the nearest rival; the rest is bias), and
  ``realized_chi2``: the whitened squared norm, per row, of the realized mean error
  ``mean(δE) − s`` over the plateau (about 1 when the noise model is right, ≫ 1 when the
  residual's mean error is larger than the model says).

``format_bounds`` renders them as a table per parent/child pair with the campaign's
expected accuracy bound (the sum of the episodes' Bayes-rule accuracies) and the issue's bar.
Run as ``python -m virtualskin.pipeline.experiments.bayes_bound DATASET [--label L]``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from virtualskin.data import schema
from virtualskin.errors import PipelineError, VirtualSkinError
from virtualskin.files import atomic_write_text
from virtualskin.models.conventions import FloatArray
from virtualskin.models.kinematics import link_poses
from virtualskin.pipeline import dynamics as dyn
from virtualskin.pipeline.cache import StageCache, decode
from virtualskin.pipeline.estimate import VARIANTS, estimate, load, robot_of
from virtualskin.pipeline.evaluate import EvaluateParams, plateau_mask
from virtualskin.pipeline.stages import bayes
from virtualskin.pipeline.stages.feet import unsensed_contacts
from virtualskin.pipeline.stages.locate import unknown_feet
from virtualskin.pipeline.stages.observability import pose_columns
from virtualskin.pipeline.stages.registry import Stage, provider
from virtualskin.pipeline.stages.state import State
from virtualskin.pipeline.stages.wrench import Wrench

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel

NOISE_SOURCES = ("model", "realized")
"""Where ``Σ_mean`` comes from: the noise model, or the episodes' realized mean errors."""

GEOMETRIES = ("mesh", "ellipsoid")
"""Surface samples of the hypothesis sets: mesh vertices or ellipsoid points."""

PRUNE_D = 12.0
"""Links whose noise-free whitened distance to the signature exceeds this are left out of
the Monte-Carlo draws (a pairwise error Φ(−6) ≈ 1e-9)."""

SIGNATURE_STRIDE = 10
"""Every this many plateau samples enter the mean signature (a standing pose barely moves)."""

BAR = 0.90
"""The issue's bar on the strict episode accuracy."""

BAR_MARGIN = 0.05
"""Where the bound lies below ``BAR``, the bar is the bound less this."""


@dataclass(frozen=True)
class EpisodeBound:
    """The bound of one truth episode (module docstring); times [s], distances whitened."""

    truth_link: str
    start: float
    end: float
    samples: int
    n_eff: float
    rival: str
    d: float
    pairwise_error: float
    accuracy: float
    accuracy_se: float
    accuracy_glrt: float
    runner_up: str
    rival_wrench: str
    d_wrench: float
    pairwise_error_wrench: float
    accuracy_wrench: float
    self_d: float
    white_share: float
    realized_chi2: float
    parent_child: bool
    estimated_link: str

    @property
    def right(self) -> bool:
        """The estimate's majority link over the plateau is the truth link."""
        return self.estimated_link == self.truth_link


# =========================================================================== inputs
def stage_output(directory: Path, label: str, stage: str, cls: type[Any]) -> Any:
    """The cached output of ``stage`` of the estimate ``label`` (its key from
    ``estimates-<label>.json``), checked against its manifest's sha256."""
    path = schema.params_path(directory, label)
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
        key = record["stages"][stage]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise PipelineError(f"{path}: no {stage} stage of estimate '{label}' ({err}); run "
                            f"vskin estimate {directory} first") from err
    cache = StageCache(directory)
    status, manifest, problem = cache.inspect(stage, key)
    if status != "ok" or manifest is None:
        raise PipelineError(f"{directory}: the {stage} artifact {key} of estimate '{label}' "
                            f"is {status} {problem}; estimate it again")
    try:
        return decode(cls, pd.read_parquet(cache.paths(stage, key)[0]), manifest["description"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise PipelineError(f"{directory}: the {stage} artifact {key} is unreadable: {err}"
                            ) from err


def _wrench_stage(directory: Path, label: str) -> Stage:
    """The stage that filled the ``wrench`` slot of the estimate ``label`` (``wrench``,
    ``wrench-fused`` or ``momentum``), from its variant in ``estimates-<label>.json``."""
    path = schema.params_path(directory, label)
    try:
        variant = json.loads(path.read_text(encoding="utf-8")).get("variant", label)
        return provider(variant, "wrench")
    except (OSError, ValueError, AttributeError, PipelineError):
        return provider(label if label in VARIANTS else "dynamic", "wrench")


def _outputs(directory: Path, label: str) -> tuple[State, Wrench]:
    """State and wrench of the estimate ``label``; estimated first (default parameters)
    when the label is a variant and its artifacts are missing."""
    try:
        return (stage_output(directory, label, "state", State),
                stage_output(directory, label, _wrench_stage(directory, label).name, Wrench))
    except PipelineError:
        if label not in VARIANTS:
            raise
    estimate(directory, (label,), log=None)
    return (stage_output(directory, label, "state", State),
            stage_output(directory, label, _wrench_stage(directory, label).name, Wrench))


def episodes(truth_link: np.ndarray) -> list[tuple[str, int, int]]:
    """``(link, first, last + 1)`` of every maximal run of one non-empty truth link."""
    links = np.asarray(truth_link).astype(str)
    change = np.flatnonzero(links[1:] != links[:-1]) + 1
    bounds = np.concatenate([[0], change, [len(links)]])
    return [(links[a], int(a), int(b)) for a, b in itertools.pairwise(bounds)
            if links[a]]


@dataclass(frozen=True)
class Surface:
    """A link's surface samples, link frame: ``points (P, 3)`` [m], unit ``normals (P, 3)``,
    ``spacing`` [m] the median distance of a point to its nearest neighbour (the 1σ of the
    tangent-plane prior around each point)."""

    points: FloatArray
    normals: FloatArray
    spacing: float


def surface_samples(robot: RobotModel, links: Sequence[str], geometry: str, max_points: int,
                    seed: int = 0) -> list[Surface]:
    """Per link its ``Surface``: ``max_points`` points drawn uniformly over the mesh's area
    (seeded) with their faces' normals, spacing ``√(area / points)``; or ``max_points``
    Fibonacci points on its ellipsoid with the ellipsoid's normals, spacing the median
    nearest-neighbour distance."""
    from scipy.spatial import cKDTree

    if geometry not in GEOMETRIES:
        raise PipelineError(f"geometry '{geometry}' is not one of: " + ", ".join(GEOMETRIES))
    out = []
    rng = np.random.default_rng(seed)
    for name in links:
        shape = robot.geometry[name]
        ellipsoid = shape.ellipsoid
        rotation = np.asarray(ellipsoid.rotation)
        axes = np.asarray(ellipsoid.semi_axes)
        center = np.asarray(ellipsoid.center)
        spacing = None
        if geometry == "mesh" and len(shape.vertices) and len(shape.faces):
            corners = np.asarray(shape.vertices, dtype=float)[np.asarray(shape.faces,
                                                                         dtype=np.int64)]
            cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
            area = 0.5 * np.linalg.norm(cross, axis=1)
            face = rng.choice(len(area), max_points, p=area / area.sum())
            u, v = rng.random(max_points), rng.random(max_points)
            flip = u + v > 1.0
            u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
            chosen = corners[face]
            points = (chosen[:, 0] + u[:, None] * (chosen[:, 1] - chosen[:, 0])
                      + v[:, None] * (chosen[:, 2] - chosen[:, 0]))
            normals = cross[face]
            spacing = float(np.sqrt(area.sum() / max_points))
        else:
            k = np.arange(max_points) + 0.5
            polar = np.arccos(1.0 - 2.0 * k / max_points)
            azimuth = np.pi * (1.0 + 5.0**0.5) * k
            unit = np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar),
                             np.cos(polar)], axis=1)
            points = (unit * axes) @ rotation.T + center
            normals = np.zeros_like(points)
        length = np.linalg.norm(normals, axis=1)
        analytic = ((points - center) @ rotation / axes**2) @ rotation.T  # ellipsoid normal
        normals = np.where(length[:, None] > 1e-12, normals / np.maximum(length, 1e-300)[:, None],
                           analytic / np.linalg.norm(analytic, axis=1, keepdims=True))
        if spacing is None:
            distance, _ = cKDTree(points).query(points, k=2)
            spacing = float(np.median(distance[:, 1]))
        out.append(Surface(points, normals, spacing))
    return out


def tangent_basis(normals: FloatArray) -> FloatArray:
    """``(P, 3, 2)``: two orthonormal directions across each unit normal ``(P, 3)``."""
    helper = np.where(np.abs(normals[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]),
                      np.array([[0.0, 1.0, 0.0]]))
    first = np.cross(normals, helper)
    first /= np.linalg.norm(first, axis=1, keepdims=True)
    second = np.cross(normals, first)
    return np.stack([first, second], axis=2)


def parent_child(robot: RobotModel, a: str, b: str) -> bool:
    """Whether one of the two links is the other's kinematic parent."""
    if not a or not b:
        return False
    ja, jb = robot.link(a).joint_id, robot.link(b).joint_id
    return bool(robot.model.parents[ja] == jb or robot.model.parents[jb] == ja)


# =========================================================================== the bound
def episode_bounds(dataset: str | Path, label: str, robot: RobotModel, *,
                   geometry: str = "mesh", max_points: int = 3000, draws: int = 4000,
                   seed: int = 0, plateau_fraction: float = EvaluateParams.plateau_fraction,
                   noise: str = "model") -> list[EpisodeBound]:
    """The bound of every truth episode of ``dataset`` with the noise model of the estimate
    ``label`` (module docstring). ``draws``: Monte-Carlo draws per episode (seeded by
    ``seed``). ``noise``: ``"model"`` (``Σ_mean`` of the noise model) or ``"realized"``
    (per row, the larger of the model's white term and the mean square over the episodes of
    the realized mean error ``mean(δE) − s``: a diagnostic that uses the truth)."""
    data = load(dataset)
    directory = Path(data.path)
    signals = data.signals
    missing = [c for c in (schema.TRUTH_LINK, *schema.TRUTH_FORCE_COLUMNS,
                           *schema.TRUTH_POINT_COLUMNS) if c not in signals.columns]
    if missing:
        raise PipelineError(f"{directory} has no simulation truth ({', '.join(missing)}): the "
                            "bound needs the truth contacts")
    state, wrench = _outputs(directory, label)
    tare_samples, tare_statistic = _tare(directory, label, signals[schema.TIME].to_numpy())
    model = wrench.noise()
    if model is None:
        raise PipelineError(f"estimate '{label}' of {directory} carries no noise model (a "
                            "momentum estimate?): use a dynamic or static one")
    links = tuple(wrench.links) if wrench.links else tuple(robot.search_links)
    truth_force = signals[list(schema.TRUTH_FORCE_COLUMNS)].to_numpy(dtype=float)
    truth_point = signals[list(schema.TRUTH_POINT_COLUMNS)].to_numpy(dtype=float)
    truth_link = signals[schema.TRUTH_LINK].to_numpy().astype(str)
    plateau = plateau_mask(truth_force, truth_link, plateau_fraction)
    estimated = _estimated_links(directory, label, len(signals))
    surfaces = surface_samples(robot, links, geometry, max_points, seed)
    rng = np.random.default_rng(seed)
    chosen = []
    for link, first, last in episodes(truth_link):
        rows = first + np.flatnonzero(plateau[first:last])
        if link in links and len(rows):
            s = _signature(robot, link, rows, state, truth_force, truth_point)
            realized = np.mean(wrench.delta_E[rows], axis=0) - s
            chosen.append((link, first, last, rows, s, realized))
    if noise not in NOISE_SOURCES:
        raise PipelineError(f"noise '{noise}' is not one of: " + ", ".join(NOISE_SOURCES))
    pooled = (np.mean([c[5] ** 2 for c in chosen], axis=0) if chosen else np.zeros(0))
    out = []
    for link, first, last, rows, s, realized in chosen:
        contact = bayes.contact_noise(model, rows, tare_samples, tare_statistic)
        if noise == "realized":  # the model's white term, the rest of the realized error as bias
            excess = np.maximum(pooled - np.diag(contact.white_mean), 0.0)
            contact = bayes.ContactNoise(contact.covariance, contact.effective_samples,
                                         np.diag(excess))
        out.append(_episode(robot, links, link, rows, state, wrench, model, contact, s,
                            realized, surfaces, draws, rng, estimated,
                            float(signals[schema.TIME].iloc[first]),
                            float(signals[schema.TIME].iloc[last - 1])))
    return out


def _tare(directory: Path, label: str, t: FloatArray) -> tuple[int, str]:
    """Samples of the tare window and its statistic, from the estimate's parameters (the
    wrench stage's; 0 samples without a tare)."""
    record = json.loads(schema.params_path(directory, label).read_text(encoding="utf-8"))
    chosen = record.get("params", {}).get(_wrench_stage(directory, label).params, {})
    wrench = chosen.get("wrench", chosen)  # the fused stage nests its wrench parameters
    tare_s = wrench.get("tare_s")
    if tare_s is None:
        return 0, "median"
    return int(np.sum(t < t[0] + float(tare_s))), str(wrench.get("tare_statistic", "median"))


def _signature(robot: RobotModel, link: str, rows: np.ndarray, state: State,
               truth_force: FloatArray, truth_point: FloatArray) -> FloatArray:
    """Mean over the plateau ``rows`` (every ``SIGNATURE_STRIDE``-th) of ``J_kᵀ(q_t) w_t``
    (nv,) [N, N·m]: the truth's wrench at the estimated poses."""
    sampled = rows[::SIGNATURE_STRIDE]
    signatures = [bayes.signature(c.wrench[0], truth_point[i], truth_force[i])
                  for c, i in zip(pose_columns(robot, state.q[sampled], (link,), (), 1), sampled,
                                  strict=True)]
    return np.asarray(np.mean(signatures, axis=0))


def _estimated_links(directory: Path, label: str, n: int) -> np.ndarray:
    path = schema.estimates_path(directory, label)
    if not path.exists():
        return np.full(n, "", dtype=object)
    table = pd.read_parquet(path, columns=["link"])
    return np.asarray(table["link"].to_numpy().astype(str))


def _episode(robot: RobotModel, links: tuple[str, ...], link: str, rows: np.ndarray,
             state: State, wrench: Wrench, model: Any, noise: bayes.ContactNoise,
             s: FloatArray, realized: FloatArray, surfaces: list[Surface], draws: int,
             rng: np.random.Generator, estimated: np.ndarray, start: float, end: float
             ) -> EpisodeBound:
    k = links.index(link)
    whiten = bayes.whitener(noise.mean_covariance)
    s_white = whiten @ s
    realized_chi2 = float(np.sum((whiten @ realized) ** 2) / len(s))
    # every link's sets at the plateau's middle pose
    middle = int(rows[len(rows) // 2])
    q_mid = state.q[middle: middle + 1]
    nuisance = _nuisance(robot, state, wrench, model, middle)
    hypotheses, spans = link_hypotheses(robot, q_mid[0], links, surfaces, whiten, s, nuisance)
    s_free = _project(s_white, whiten, nuisance)
    d_points = np.array([np.sqrt(bayes.set_distances(m, s_free[:, None])[0][0])
                         for m in hypotheses])
    d_spans = np.array([np.sqrt(bayes.set_distances(m, s_free[:, None])[0][0])
                        for m in spans])
    self_d = float(d_points[k])
    rival_d, rival = _nearest(d_points, k)
    rival_wd, rival_w = _nearest(d_spans, k)
    chosen = [h for h in range(len(links)) if h == k or d_points[h] <= PRUNE_D]
    result = bayes.accuracies(s_free, [hypotheses[h] for h in chosen], chosen.index(k),
                              draws, rng)
    best = result["bayes"]
    wins = best.wins.copy()
    wins[chosen.index(k)] = -1
    runner = links[chosen[int(np.argmax(wins))]] if len(chosen) > 1 else ""
    result_w = bayes.accuracies(s_free, spans, k, draws, rng)
    separation = _separation(hypotheses[rival], s_free, whiten) if rival >= 0 else s
    majority = _majority(estimated[rows])
    return EpisodeBound(
        truth_link=link, start=start, end=end, samples=len(rows),
        n_eff=float(noise.effective_samples), rival=links[rival] if rival >= 0 else "",
        d=rival_d, pairwise_error=float(bayes.pairwise_error(rival_d)),
        accuracy=best.accuracy, accuracy_se=best.stderr,
        accuracy_glrt=result["glrt"].accuracy, runner_up=runner,
        rival_wrench=links[rival_w] if rival_w >= 0 else "", d_wrench=rival_wd,
        pairwise_error_wrench=float(bayes.pairwise_error(rival_wd)),
        accuracy_wrench=result_w["bayes"].accuracy, self_d=self_d,
        white_share=bayes.white_share(noise, separation), realized_chi2=realized_chi2,
        parent_child=parent_child(robot, link, links[rival]) if rival >= 0 else False,
        estimated_link=majority)


def link_hypotheses(robot: RobotModel, q: FloatArray, links: Sequence[str],
                    surfaces: Sequence[Surface], whiten: FloatArray, s: FloatArray,
                    nuisance: FloatArray | None = None
                    ) -> tuple[list[bayes.Members], list[bayes.Members]]:
    """Each link's hypothesis set at the pose ``q (nq,)``, whitened by ``whiten`` (nv, nv):
    with geometry (a force at any sampled point of its ``surfaces`` entry, the point free
    along the surface's tangent plane with a Gaussian prior of the sampling's spacing, the
    plane's columns linearized about the force that best explains ``s (nv,)`` there), and
    without (its 6-D wrench span). ``nuisance (nv, m)``: raw columns every set shares."""
    columns = pose_columns(robot, np.asarray(q, dtype=float)[None], tuple(links), (), 1)[0]
    R, p = link_poses(robot, np.asarray(q, dtype=float)[None], tuple(links))
    hypotheses, spans = [], []
    prior_free = np.zeros(3)
    for h, surface in enumerate(surfaces):
        points_world = surface.points @ R[0, h].T + p[0, h]
        cols = bayes.point_columns(columns.wrench[h], points_world)
        force = bayes.best_forces(cols, whiten, s)
        tangents = np.einsum("ij,pjk->pik", R[0, h], tangent_basis(surface.normals))
        cols = np.concatenate([cols, bayes.tangent_columns(columns.wrench[h], force, tangents)],
                              axis=2)
        prior = np.concatenate([prior_free, np.full(2, 1.0 / max(surface.spacing, 1e-6))])
        hypotheses.append(bayes.members(cols, whiten, nuisance=nuisance, prior=prior))
        spans.append(bayes.members(columns.wrench[h][None], whiten, nuisance=nuisance))
    return hypotheses, spans


def _nuisance(robot: RobotModel, state: State, wrench: Wrench, model: Any, sample: int
              ) -> FloatArray | None:
    """Raw columns (nv, m) of the stance feet without a sensor at ``sample`` (None when
    every foot is sensed): unknowns every hypothesis shares."""
    if not unsensed_contacts(robot) or wrench.stance.shape[0] != len(state.q):
        return None
    q = state.q[sample: sample + 1]
    terms = dyn.state_terms(robot, q, np.zeros((1, robot.nv)))
    feet = unknown_feet(robot, q, wrench.stance[sample: sample + 1], model, terms)
    return np.asarray(feet.columns[0])


def _project(s_white: FloatArray, whiten: FloatArray, nuisance: FloatArray | None
             ) -> FloatArray:
    if nuisance is None or not nuisance.shape[1]:
        return s_white
    Q = bayes.orthonormal(whiten @ nuisance)
    return np.asarray(s_white - Q @ (Q.T @ s_white))


def _nearest(distances: FloatArray, truth: int) -> tuple[float, int]:
    other = distances.copy()
    other[truth] = np.inf
    if not np.isfinite(other).any():
        return float("inf"), -1
    best = int(np.argmin(other))
    return float(other[best]), best


def _separation(rival: bayes.Members, s_white: FloatArray, whiten: FloatArray) -> FloatArray:
    """Raw separation (nv,) between the signature and its nearest member of ``rival``."""
    distance = bayes.member_distances(rival, s_white[:, None])[:, 0]
    j = int(np.argmin(distance))
    Q = rival.basis[j]
    rest = s_white - rival.offset[j]
    rest = rest - Q @ (Q.T @ rest)
    return np.asarray(np.linalg.solve(whiten, rest))


def _majority(links: np.ndarray) -> str:
    values, counts = np.unique(np.asarray(links).astype(str), return_counts=True)
    return str(values[int(np.argmax(counts))]) if len(values) else ""


# =========================================================================== the table
def campaign_bar(bound: float) -> float:
    """The issue's bar for a campaign whose accuracy bound is ``bound``: ``BAR``, or the
    bound less ``BAR_MARGIN`` where the bound lies below ``BAR``."""
    return BAR if bound >= BAR else bound - BAR_MARGIN


def pair_name(bound: EpisodeBound) -> str:
    """``a ↔ b``, the truth link and its nearest rival in name order."""
    return " ↔ ".join(sorted((bound.truth_link, bound.rival)))


def format_bounds(bounds: Sequence[EpisodeBound]) -> str:
    """A text table of the episodes grouped per pair (truth and nearest rival, parent/child
    pairs first), and the campaign's summed accuracy bound against the measured one."""
    if not bounds:
        return "no truth episode on a searched link"
    groups: dict[str, list[EpisodeBound]] = {}
    for bound in bounds:
        groups.setdefault(pair_name(bound), []).append(bound)
    order = sorted(groups, key=lambda name: (not groups[name][0].parent_child, name))
    header = (f"{'truth link':<26} {'rival':<26} {'n':>5} {'n_eff':>6} {'d':>6} "
              f"{'Φ(-d/2)':>8} {'bayes':>6} {'±':>5} {'GLRT':>6} {'d_6D':>6} {'bay_6D':>6} "
              f"{'white':>5} "
              f"{'χ²/nv':>6} {'self_d':>6} {'estimate':<26}")
    lines = []
    for name in order:
        kind = "parent/child" if groups[name][0].parent_child else "other"
        lines.append(f"-- {name} ({kind})")
        for b in groups[name]:
            mark = "" if b.right else "  (miss)"
            lines.append(
                f"{b.truth_link:<26} {b.rival:<26} {b.samples:>5d} {b.n_eff:>6.0f} "
                f"{b.d:>6.2f} {b.pairwise_error:>8.3f} {b.accuracy:>6.3f} {b.accuracy_se:>5.3f} "
                f"{b.accuracy_glrt:>6.3f} {b.d_wrench:>6.2f} {b.accuracy_wrench:>6.3f} "
                f"{b.white_share:>5.2f} "
                f"{b.realized_chi2:>6.1f} {b.self_d:>6.2f} {b.estimated_link or '-':<26}{mark}")
    total = float(sum(b.accuracy for b in bounds))
    total_w = float(sum(b.accuracy_wrench for b in bounds))
    total_g = float(sum(b.accuracy_glrt for b in bounds))
    right = sum(b.right for b in bounds)
    count = len(bounds)
    share = total / count
    lines.append("")
    lines.append(f"expected episodes right, Bayes bound with geometry: {total:.1f} / {count} "
                 f"({share:.1%}); GLRT: {total_g:.1f}; without geometry (6-D spans): "
                 f"{total_w:.1f} / {count} ({total_w / count:.1%})")
    lines.append(f"measured (the estimate's plateau majority): {right} / {count} "
                 f"({right / count:.1%}); bar: {campaign_bar(share):.1%}")
    return "\n".join([header, *lines])


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m virtualskin.pipeline.experiments.bayes_bound DATASET``: print the table
    (and with ``--json PATH`` write the episodes' bounds there)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset")
    parser.add_argument("--label", default="dynamic")
    parser.add_argument("--geometry", choices=GEOMETRIES, default="mesh")
    parser.add_argument("--max-points", type=int, default=3000)
    parser.add_argument("--draws", type=int, default=4000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise", choices=NOISE_SOURCES, default="model")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    try:
        robot = robot_of(load(args.dataset).meta)
        bounds = episode_bounds(args.dataset, args.label, robot, geometry=args.geometry,
                                max_points=args.max_points, draws=args.draws, seed=args.seed,
                                noise=args.noise)
        print(format_bounds(bounds))
        if args.json:
            atomic_write_text(Path(args.json), json.dumps([asdict(b) for b in bounds],
                                                          indent=1))
    except VirtualSkinError as err:  # one clear line, as the CLI's handler prints
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
