"""The noise model: per-row white noise behind unknown feet, the friction band, locate's quiet rule."""

from __future__ import annotations

import numpy as np
import pytest

from virtualskin.errors import PipelineError
from virtualskin.models.robot import RobotModel
from virtualskin.pipeline import dynamics as dyn
from virtualskin.pipeline.stages import feet, noise
from virtualskin.pipeline.stages.locate import LocateParams, row_scales, row_scales_all


@pytest.fixture(scope="module")
def stock() -> RobotModel:
    return RobotModel.load("g1-stock")


def test_projected_row_sigma_recovers_the_rows_noise_behind_the_feet(stock):
    """Known per-row σ, foot wrenches that change every sample: the feet are projected out,
    and the non-negative least squares gives back σ (within 10 %) on the rows the feet do
    not absorb; the absorbed ones are floored, not zero."""
    n = 3000
    rng = np.random.default_rng(0)
    q = np.tile(stock.neutral_q(), (n, 1))
    q[:, 2] = 0.75
    q[:, 7:] += rng.normal(0.0, 0.02, (n, stock.nv - 6))
    terms = dyn.StateTerms(dyn.estimator_model(stock), q, np.zeros((n, stock.nv))).frames()
    columns = feet.foot_columns(
        feet.contact_jacobians(stock, terms.jacobian, terms.frame_ids,
                               feet.unsensed_contacts(stock)), np.ones((n, 2), dtype=bool))
    sigma = rng.uniform(0.1, 1.0, stock.nv)
    delta = (np.einsum("nvm,nm->nv", columns, rng.normal(0.0, 100.0, (n, 12)))
             + rng.normal(size=(n, stock.nv)) * sigma)
    basis = feet.foot_basis(columns)
    projected = feet.project_out(basis, delta)
    got = noise.projected_row_sigma(projected, feet.complement(basis), floor=0.1)
    mix = np.mean(feet.complement(basis) ** 2, axis=0)
    seen = np.diag(mix) > 0.5  # rows mostly outside the feet's span
    assert seen.sum() >= 15
    np.testing.assert_allclose(got[seen], sigma[seen], rtol=0.1)
    assert np.all(got >= 0.1 * np.median(got[3:]) - 1e-12)
    # exact data: zeros, not a division by zero
    assert np.all(noise.projected_row_sigma(0.0 * projected, feet.complement(basis), 0.1) == 0)


def test_the_friction_band(stock):
    params = noise.NoiseParams()
    coulomb, viscous = noise.friction_priors(stock, params)
    j = stock.joint_names.index("left_knee_joint")
    assert coulomb[j] == 2.4 and viscous[j] == 0.24
    dq = np.zeros((3, stock.nv - 6))
    dq[1, j], dq[2, j] = 1.0, -2.0
    band = noise.friction_band(dq, coulomb, viscous, params)
    root3 = 1.0  # band_fraction 1: the bound is the 1σ
    assert band[0, j] == pytest.approx(2.4 / root3)  # standstill: ±C
    assert band[1, j] == pytest.approx((2.4 + 0.24) / root3)  # moving, uncompensated
    assert band[2, j] == pytest.approx((2.4 + 0.48) / root3)
    compensated = noise.friction_band(dq, coulomb, viscous,
                                      noise.NoiseParams(friction_compensated=True))
    assert compensated[0, j] == pytest.approx(2.4 / root3) and compensated[1, j] == 0.0
    full = noise.joint_band(stock, dq, params)
    assert full.shape == (3, stock.nv) and np.all(full[:, 0:6] == 0.0)
    # torque sensors: no band; an explicit amplitude per joint overrides the priors
    g1 = RobotModel.load("g1")
    assert np.all(noise.friction_priors(g1, params)[0] == 0.0)
    given = noise.NoiseParams(coulomb_nm=(1.0,) * (stock.nv - 6))
    assert np.all(noise.friction_priors(g1, given)[0] == 1.0)
    with pytest.raises(PipelineError, match="coulomb_nm has 2 values"):
        noise.friction_priors(stock, noise.NoiseParams(coulomb_nm=(1.0, 2.0)))
    uniform = noise.friction_band(dq, coulomb, viscous,
                                  noise.NoiseParams(band_fraction=1 / np.sqrt(3.0)))
    assert uniform[0, j] == pytest.approx(2.4 / np.sqrt(3.0))
    with pytest.raises(PipelineError, match="coulomb_nm"):
        noise.NoiseParams(coulomb_nm=(-1.0,))


def test_locate_row_scales_are_the_shared_quiet_rule():
    """``row_scales``/``row_scales_all`` are ``quiet_row_sigma`` normalized (one rule)."""
    rng = np.random.default_rng(1)
    n, nv = 400, 12
    delta = rng.normal(size=(n, nv)) * np.linspace(0.2, 2.0, nv)
    force = np.zeros((n, 3))
    force[300:] = 30.0
    params = LocateParams()
    sigma = noise.quiet_row_sigma(delta, np.linalg.norm(force, axis=1) < params.quiet_force_n,
                                  "noise", params.weight_floor)
    assert sigma is not None
    np.testing.assert_allclose(row_scales_all(delta, force, params),
                               sigma / np.sqrt(np.mean(sigma[3:] ** 2)), rtol=1e-12)
    np.testing.assert_allclose(row_scales(delta, force, params),
                               sigma[3:] / np.sqrt(np.mean(sigma[3:] ** 2)), rtol=1e-12)


def test_scales_keep_exact_rows_conditioned():
    """Near-exact rows beside friction-band rows are floored at a share of the median."""
    white = np.array([1e-6] * 6 + [1e-6] * 4)
    band = np.zeros((2, 10))
    band[:, 6:] = 1.0
    scales = noise.NoiseModel(white, band, floor=0.1).scales()
    assert scales[:, 0:6].min() == pytest.approx(0.1 * scales[:, 6:].max())
    assert np.all(noise.NoiseModel(np.zeros(10), np.zeros((2, 10))).scales() == 1.0)


def test_calibration_band_known_answer() -> None:
    """The torque scale's 1σ times the torque change since the tare, and a calibration's
    friction 1σ where it compensates a moving joint, in quadrature; nothing for a robot with
    torque sensors and no calibration (its torque constant is exact)."""
    import numpy as np

    from virtualskin.models.robot import RobotModel
    from virtualskin.pipeline.stages.noise import NoiseParams, calibration_band, joint_band

    stock, g1 = RobotModel.load("g1-stock"), RobotModel.load("g1")
    nj = len(stock.joint_names)
    dq = np.zeros((2, nj))
    dq[1] = 1.0  # sample 1: every joint sliding at 1 rad/s
    tau_change = np.full((2, nj), 10.0)
    prior = calibration_band(stock, dq, tau_change, NoiseParams())
    np.testing.assert_allclose(prior, 0.05 * 10.0)  # the config's torque_constant_error
    calibrated = NoiseParams(friction_compensated=True, scale_std=(0.01,) * nj,
                             coulomb_std_nm=(0.03,) * nj, viscous_std_nms=(0.04,) * nj)
    band = calibration_band(stock, dq, tau_change, calibrated)
    np.testing.assert_allclose(band[0], 0.1)  # still: only the scale's part
    np.testing.assert_allclose(band[1], np.sqrt(0.1**2 + 0.03**2 + 0.04**2))
    assert not calibration_band(g1, dq, tau_change, NoiseParams()).any()
    rows = joint_band(stock, dq, calibrated, tau_change)
    assert rows.shape == (2, 6 + nj) and not rows[:, :6].any()
    np.testing.assert_allclose(rows[1, 6:], band[1])  # compensated: no friction band moving


def _ar1_rows(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows x_t = φ x_{t−1} + e_t with per-row φ and correlated innovations (covariance Q):
    the stationary covariance is ``Q_ij / (1 − φ_i φ_j)`` and row i's integrated
    autocorrelation time ``(1 + φ_i) / (1 − φ_i)`` (the known answers)."""
    from scipy.signal import lfilter

    rng = np.random.default_rng(seed)
    m = 12
    phi = rng.uniform(0.5, 0.95, m)  # τ from 3 to 39 samples
    A = rng.normal(size=(m, m))
    Q = A @ A.T / m + 0.2 * np.eye(m)
    innovations = rng.normal(size=(n, m)) @ np.linalg.cholesky(Q).T
    x = np.column_stack([lfilter([1.0], [1.0, -phi[j]], innovations[:, j]) for j in range(m)])
    return x, Q / (1.0 - np.outer(phi, phi)), (1.0 + phi) / (1.0 - phi)


def test_white_noise_recovers_a_known_covariance_and_correlation_times():
    """AR(1) rows with a known covariance and per-row τ, interrupted by a 'contact' (|F|
    10 N for 5 s): the force-free stretches outside it and its 0.3 s guard band give Σ within
    3 % (Frobenius), every row's τ within 20 %, and the whitened residual unit covariance."""
    n = 100_000
    x, covariance, tau = _ar1_rows(n, seed=3)
    t = np.arange(n) * 1e-3
    force = np.zeros(n)
    force[40_000:45_000] = 10.0
    params = noise.NoiseParams(weight_floor=1e-3, guard_s=0.2995)
    got = noise.white_noise(t, x, force, 3.0, t < 0.5, params)
    assert got is not None and got.source == "force-free"
    assert got.samples == n - 5000 - 2 * 299  # the contact and 0.3 s on either side
    error = np.linalg.norm(got.covariance - covariance) / np.linalg.norm(covariance)
    assert error < 0.03
    np.testing.assert_allclose(got.tau, tau, rtol=0.2)
    np.testing.assert_allclose(got.white, np.sqrt(np.diag(got.covariance)))
    W = noise.whitener_of(got.covariance)
    assert W is not None
    np.testing.assert_allclose(W @ got.covariance @ W.T, np.eye(12), atol=1e-9)
    assert 0.0 <= got.shrinkage < 0.05  # 95 000 samples: hardly any shrinkage
    # the whitened components are AR mixtures: their mean τ lies within the rows' range
    assert tau.min() * 0.8 < got.correlation < tau.max() * 1.2
    # the plain sample covariance would be the same here; a fixed shrinkage is honoured
    fixed = noise.white_noise(t, x, force, 3.0, t < 0.5, noise.NoiseParams(
        weight_floor=1e-3, guard_s=0.2995, shrinkage=0.5))
    assert fixed is not None and fixed.shrinkage == 0.5
    np.testing.assert_allclose(np.diag(fixed.covariance), np.diag(got.covariance))
    off = ~np.eye(12, dtype=bool)
    np.testing.assert_allclose(fixed.covariance[off], 0.5 * got.covariance[off] / (
        1.0 - got.shrinkage), rtol=1e-9)


def test_shrinkage_grows_when_samples_are_few():
    """Independent rows (true correlation 0): with 60 samples the sample correlations are
    noise and the estimated shrinkage takes most of them away; the shrunk covariance is
    better conditioned than the sample covariance and closer to the truth (identity)."""
    rng = np.random.default_rng(4)
    x = rng.normal(size=(60, 30))
    x -= x.mean(axis=0)
    shrunk, lam = noise.shrunk_covariance(x, effective=60.0)
    sample = x.T @ x / 59.0
    assert lam > 0.5
    assert np.linalg.cond(shrunk) < 0.2 * np.linalg.cond(sample)
    assert np.linalg.norm(shrunk - np.eye(30)) < np.linalg.norm(sample - np.eye(30))
    # correlated samples count less: the same data said to hold 10 independent samples
    assert noise.shrunk_covariance(x, effective=10.0)[1] == 1.0 or (
        noise.shrunk_covariance(x, effective=10.0)[1] > lam)


def test_force_free_stretches_and_the_tare_fallback():
    t = np.arange(1000) * 0.01  # 10 s at 100 Hz
    force = np.zeros(1000)
    force[300:400] = 12.0  # a contact from 3 s to 4 s
    force[600] = np.nan  # a sample without a force counts as not quiet
    free = noise.force_free(t, force, 3.0, 0.245)
    assert not free[276:424].any() and free[275] and free[424]
    assert not free[576:625].any() and free[575] and free[625]
    assert noise.run_lengths(free).tolist() == [276, 152, 375]
    assert noise.force_free(t, np.zeros(1000), 3.0, 0.245).all()
    # the force-free samples fewer than the tare window: the tare window is used
    rng = np.random.default_rng(0)
    delta = rng.normal(size=(1000, 10))
    loud = np.full(1000, 20.0)
    loud[:30] = 0.0
    got = noise.white_noise(t, delta, loud, 3.0, t < 0.5, noise.NoiseParams())
    assert got is not None and got.source == "tare window" and got.samples == 50
    # an exact residual has no white noise model
    assert noise.white_noise(t, 0.0 * delta, force, 3.0, t < 0.5, noise.NoiseParams()) is None


def test_noise_model_whitener_and_effective_samples():
    """``whitener`` whitens the full covariance (else the diagonal of ``white``);
    ``effective_samples`` divides by the correlation time; an old artifact without a
    covariance still gives a (diagonal) model."""
    rng = np.random.default_rng(2)
    A = rng.normal(size=(8, 8))
    covariance = A @ A.T + 0.5 * np.eye(8)
    white = np.sqrt(np.diag(covariance))
    model = noise.NoiseModel(white, np.zeros((3, 8)), 4.0, covariance=covariance)
    W = model.whitener()
    assert W is not None and np.allclose(np.triu(W, 1), 0.0)
    np.testing.assert_allclose(W @ covariance @ W.T, np.eye(8), atol=1e-10)
    assert model.effective_samples(400) == pytest.approx(100.0)
    assert model.effective_samples(2) == 1.0 and model.effective_samples(0) == 0.0
    diagonal = noise.NoiseModel(white, np.zeros((3, 8)))
    np.testing.assert_allclose(diagonal.whitener(), np.diag(1.0 / white))
    assert noise.NoiseModel(np.zeros(8), np.zeros((3, 8))).whitener() is None
    from virtualskin.pipeline.stages.wrench import Wrench

    old = Wrench(delta_E=np.zeros((3, 8)), force_world=np.zeros((3, 3)),
                 moment_world=np.zeros((3, 3)), tare=np.zeros(8), noise_white=white)
    got = old.noise()
    assert got is not None and got.covariance is None and got.tau is None
    np.testing.assert_allclose(got.white_covariance(), np.diag(white**2))


def test_pair_times_are_bartletts_factor():
    """Independent AR(1) columns φ_i, φ_j: the variance of their sample covariance is
    inflated by ``(1 + φ_i φ_j) / (1 − φ_i φ_j)`` (Bartlett), within 20 %; a white column
    paired with a correlated one is not inflated."""
    from scipy.signal import lfilter

    rng = np.random.default_rng(6)
    n = 100_000
    phi = np.array([0.0, 0.5, 0.8, 0.9])
    x = np.column_stack([lfilter([1.0], [1.0, -p], rng.normal(size=n)) for p in phi])
    x -= x.mean(axis=0)
    got = noise.autocorrelation(x, np.array([n])).pair_times()
    product = np.outer(phi, phi)
    np.testing.assert_allclose(got, (1.0 + product) / (1.0 - product), rtol=0.2)
    assert np.all(got[0, 1:] < 1.1)
