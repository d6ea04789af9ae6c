"""The Bayes bound on the G1: locate does not beat it; the driver on an estimated push."""

from __future__ import annotations

import numpy as np
import pytest

from virtualskin.models.kinematics import link_poses
from virtualskin.pipeline import dynamics as dyn
from virtualskin.pipeline import estimate
from virtualskin.pipeline.experiments import bayes_bound as bb
from virtualskin.pipeline.experiments import synthetic_dataset as syn
from virtualskin.pipeline.stages import bayes
from virtualskin.pipeline.stages.locate import Kinematics, LocateParams, kinematics, locate_samples
from virtualskin.pipeline.stages.observability import observability_poses, pose_columns


def _inward_push(robot, q, link, surface, index, magnitude=10.0):
    """World point [m] and force [N] of a push along the inward normal of the ellipsoid
    sample ``index`` of ``link``."""
    R, p = link_poses(robot, q[None], (link,))
    rotation, origin = R[0, 0], p[0, 0]
    normal = rotation @ surface.normals[index]
    centre = np.asarray(robot.geometry[link].ellipsoid.center)
    outward = np.sign(np.dot(surface.points[index] - centre, surface.normals[index])) or 1.0
    return rotation @ surface.points[index] + origin, -magnitude * outward * normal


@pytest.mark.parametrize("links", [
    ("right_shoulder_roll_link", "right_shoulder_pitch_link"),
    ("waist_roll_link", "torso_link"),
])
def test_locate_does_not_beat_the_bayes_rule(g1, links) -> None:
    """10 N inward pushes at points drawn uniformly over either link's ellipsoid (the Bayes
    rule's prior: equal links, uniform points), their mean residuals drawn from a noise
    model scaled so that the pair is hard: locate's closed form (line ``wrench``, the same
    ellipsoids, the rows weighted by the same noise) is right no more often than the
    Bayes rule, within 3 standard errors of both."""
    q = observability_poses(g1, 1)[0]
    surfaces = bb.surface_samples(g1, links, "ellipsoid", 1000)
    columns = pose_columns(g1, q[None], links, (), 1)[0]
    rng = np.random.default_rng(7)
    contacts = []
    for k in range(2):
        for index in rng.choice(len(surfaces[k].points), 20, replace=False):
            point, force = _inward_push(g1, q, links[k], surfaces[k], int(index))
            contacts.append((k, bayes.signature(columns.wrench[k], point, force), force))
    sigma = np.full(g1.nv, 0.2)
    sigma[0:3] = 0.9
    whiten = np.diag(1.0 / sigma)
    distances = []
    for k, s, _ in contacts:
        hypotheses, _ = bb.link_hypotheses(g1, q, links, surfaces, whiten, s)
        distances.append(np.sqrt(bayes.set_distances(hypotheses[1 - k],
                                                     (whiten @ s)[:, None])[0][0]))
    sigma = sigma * float(np.median(distances)) / 1.0  # median d of the pairs: 1
    whiten = np.diag(1.0 / sigma)
    per_contact = 100
    right_bayes = 0
    residuals, truths = [], []
    for k, s, _ in contacts:
        hypotheses, _ = bb.link_hypotheses(g1, q, links, surfaces, whiten, s)
        result = bayes.accuracies(whiten @ s, hypotheses, k, per_contact, rng)
        right_bayes += int(result["bayes"].wins[k])
        residuals.append(s[None] + rng.normal(size=(per_contact, g1.nv)) * sigma)
        truths.append(np.full(per_contact, k))
    draws = per_contact * len(contacts)
    bound = right_bayes / draws
    # locate on the same kind of residuals, rows divided by their relative noise
    residual = np.concatenate(residuals)
    qs = np.repeat(q[None], draws, axis=0)
    kin = kinematics(g1, qs, links)
    relative = sigma / np.sqrt(np.mean(sigma[3:] ** 2))
    weighted = Kinematics(kin.J_world / relative, kin.support, kin.R_world_link,
                          kin.p_world_link)
    force = np.einsum("nij,nj->ni", dyn.R_world_base_of(qs), residual[:, 0:3])
    located = locate_samples(weighted, residual / relative, force,
                             [g1.geometry[name] for name in links],
                             LocateParams(weights="uniform"), links)
    right = float(np.mean(located.best == np.concatenate(truths)))
    error = np.sqrt((bound * (1 - bound) + right * (1 - right)) / draws)
    print(f"bayes {bound:.3f} locate {right:.3f} ± {error:.3f}")
    assert 0.5 < bound < 0.97  # a hard case, not a trivial one
    assert right <= bound + 3 * error


def test_episode_bounds_of_an_estimated_push(g1, tmp_path) -> None:
    """A still robot pushed once, white torque noise of 0.3 N·m (static variant, exact
    otherwise): the realized mean error over the plateau is what the noise model and the
    tare's error say (χ²/nv near 1, with one episode's spread; without the tare's term it
    is about 5), the episode and its fields are right."""
    q = syn.standing_configuration(g1, seed=1)
    push = syn.inward_push(g1, "left_elbow_link", q, 10.0, start=0.8, end=2.6, seed=2)
    frame = syn.static_push_dataset(g1, [push], q, duration=3.0, rate_hz=500.0,
                                    noise_tau_nm=0.3, seed=4)
    dataset = syn.write_dataset(tmp_path / "ds", frame, g1)
    estimate(dataset, ("static",), log=None)
    (bound,) = bb.episode_bounds(dataset, "static", g1, max_points=500, draws=400)
    assert bound.truth_link == "left_elbow_link"
    assert abs(bound.start - push.start) < 0.01 and abs(bound.end - push.end) < 0.01
    plateau = ((frame["t"] >= push.start + push.ramp * 0.95)
               & (frame["t"] <= push.end - push.ramp * 0.95))
    assert abs(bound.samples - int(plateau.sum())) <= 2
    assert 0.4 < bound.realized_chi2 < 2.0
    assert bound.rival in g1.search_links and bound.rival != bound.truth_link
    # no band (sensed feet): the bias is the tare's median over its 250 samples
    tare = int(np.sum(frame["t"] < 0.5))
    assert bound.white_share == pytest.approx(1 / (1 + np.pi / 2 * bound.samples / tare),
                                              rel=0.02)
    assert 0.0 <= bound.accuracy <= 1.0 and bound.d > 0
    text = bb.format_bounds([bound])
    assert "left_elbow_link" in text and "expected episodes right" in text
    # the diagnostic noise source is, per row, at least the model's
    (realized,) = bb.episode_bounds(dataset, "static", g1, max_points=500, draws=100,
                                    noise="realized")
    assert realized.d <= bound.d * (1 + 1e-9)
