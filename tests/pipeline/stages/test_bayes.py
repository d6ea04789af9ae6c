"""The Bayes-error bound's maths against known answers: Φ(−d/2), scipy, locate's decision."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.special import ndtr

from virtualskin.pipeline.stages import bayes
from virtualskin.pipeline.stages.noise import NoiseModel


def _correlated_covariance(nv: int, rng: np.random.Generator) -> np.ndarray:
    A = rng.normal(size=(nv, nv))
    return A @ A.T / nv + 0.1 * np.eye(nv)


@pytest.mark.parametrize("d", [1.0, 2.5])
def test_simple_hypotheses_error_matches_phi(d: float) -> None:
    """Two simple hypotheses a Mahalanobis distance d apart in correlated noise: the
    Monte-Carlo error of the minimum-distance rule is Φ(−d/2) within 3 standard errors."""
    rng = np.random.default_rng(3)
    nv = 8
    covariance = _correlated_covariance(nv, rng)
    whiten = bayes.whitener(covariance)
    factor = np.linalg.cholesky(covariance)
    s = rng.normal(size=nv)
    direction = factor @ rng.normal(size=nv)  # raw separation with a Mahalanobis norm of d
    direction *= d / np.linalg.norm(whiten @ direction)
    truth = bayes.members(np.zeros((1, nv, 0)), whiten, offsets=s[None])
    rival = bayes.members(np.zeros((1, nv, 0)), whiten, offsets=(s + direction)[None])
    s_white = whiten @ s
    distance, _ = bayes.set_distances(rival, s_white[:, None])
    assert np.sqrt(distance[0]) == pytest.approx(d, rel=1e-9)
    results = bayes.accuracies(s_white, [truth, rival], 0, 40_000, np.random.default_rng(0))
    expected = float(ndtr(-d / 2))
    assert float(bayes.pairwise_error(d)) == pytest.approx(expected)
    for result in results.values():  # one member each: both rules are the nearest mean
        assert abs((1 - result.accuracy) - expected) < 3 * result.stderr


def test_composite_hypotheses_with_a_shared_nuisance_direction() -> None:
    """Both hypotheses free along a common direction u (whitened ⊥ to their separation):
    the projection removes u exactly, so the error is still Φ(−d/2)."""
    rng = np.random.default_rng(5)
    nv, d = 6, 1.5
    whiten = np.eye(nv)
    u = np.zeros(nv)
    u[0] = 1.0
    separation = np.zeros(nv)
    separation[1] = d
    s = rng.normal(size=nv)
    s[0] = 0.0
    truth = bayes.members(u[None, :, None], whiten, offsets=s[None])
    rival = bayes.members(u[None, :, None], whiten, offsets=(s + separation)[None])
    results = bayes.accuracies(s + 3.0 * u, [truth, rival], 0, 40_000,
                               np.random.default_rng(1))
    for result in results.values():
        assert abs((1 - result.accuracy) - float(ndtr(-d / 2))) < 3 * result.stderr


def _ellipsoid_point(center: np.ndarray, axes: np.ndarray, angles: np.ndarray) -> np.ndarray:
    polar, azimuth = angles
    unit = np.array([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar),
                     np.cos(polar)])
    return np.asarray(center + axes * unit)


def _fibonacci(count: int) -> np.ndarray:
    k = np.arange(count) + 0.5
    polar = np.arccos(1.0 - 2.0 * k / count)
    azimuth = np.pi * (1.0 + 5.0**0.5) * k
    return np.stack([polar, azimuth], axis=1)


def test_surface_search_agrees_with_scipy_minimize() -> None:
    """The brute-force distance to a point-force set over an ellipsoid's sampled points
    agrees with scipy's minimize over the ellipsoid's two angles (multi-start) and with a
    much finer sampling: within 0.5 % at 4000 points, above it by at most 10 % at 400."""
    rng = np.random.default_rng(11)
    nv = 12
    J = rng.normal(size=(nv, 6))
    center, axes = np.array([0.1, -0.05, 0.3]), np.array([0.06, 0.04, 0.03])
    whiten = np.diag(1.0 / rng.uniform(0.5, 2.0, nv))
    # the truth: a force at a point of another "link" (other columns)
    s = bayes.signature(rng.normal(size=(nv, 6)), np.array([0.0, 0.1, 0.2]),
                        np.array([3.0, -4.0, 5.0]))
    s_white = whiten @ s

    def distance_at(angles: np.ndarray) -> float:
        point = _ellipsoid_point(center, axes, angles)
        hypothesis = bayes.members(bayes.point_columns(J, point[None]), whiten)
        return float(bayes.set_distances(hypothesis, s_white[:, None])[0][0])

    def brute(count: int) -> float:
        angles = _fibonacci(count)
        points = np.stack([_ellipsoid_point(center, axes, a) for a in angles])
        hypothesis = bayes.members(bayes.point_columns(J, points), whiten)
        return float(np.sqrt(bayes.set_distances(hypothesis, s_white[:, None])[0][0]))

    starts = _fibonacci(30)
    best = min(minimize(distance_at, a, method="Nelder-Mead",
                        options={"xatol": 1e-8, "fatol": 1e-12}).fun for a in starts)
    exact = float(np.sqrt(best))
    assert exact > 0.1  # a real separation, not a coincidence of zeros
    assert brute(4000) == pytest.approx(exact, rel=5e-3)
    assert exact * (1 - 1e-9) <= brute(400) <= 1.10 * exact


def test_contact_noise_from_the_noise_model() -> None:
    """Σ_mean = diag(white²)/(n/τ) + diag(mean band²) over the contact's samples."""
    white = np.array([1.0, 2.0, 0.5])
    band = np.zeros((10, 3))
    band[2:6, 2] = 0.3
    model = NoiseModel(white, band, correlation=2.0)
    mask = np.zeros(10, dtype=bool)
    mask[2:8] = True
    noise = bayes.contact_noise(model, mask)
    assert noise.effective_samples == pytest.approx(3.0)
    expected = np.diag(white**2 / 3.0 + np.array([0.0, 0.0, 0.3**2 * 4 / 6]))
    np.testing.assert_allclose(noise.mean_covariance, expected)
    separation = np.array([0.0, 0.0, 1.0])
    share = bayes.white_share(noise, separation)
    assert share == pytest.approx((0.25 / 3) / (0.25 / 3 + 0.06))
