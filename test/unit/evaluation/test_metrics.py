"""Tests of dbicp_ros.evaluation.metrics on errors drawn from known Gaussians.

Tolerances come from the sampling distributions at N = 5000 (fixed seeds, so the tests are
deterministic; the tolerances say how far a correct implementation could land):
- D_M (RMS form) of a d-dim part: mean(chi2_d / d) has sd sqrt(2 / (d N)), the square root
  halves it: 0.0041 (full), 0.0058 (3-dof part). Tolerance 0.03 (> 5 sd).
- 95 % coverage: binomial sd sqrt(0.95 * 0.05 / N) = 0.0031. Tolerance 0.01 (3.2 sd).
  99 % coverage: sd 0.0014. Tolerance 0.005 (3.6 sd).
- NNE of an isotropic calibrated 3-dof part: E = sqrt(2/3) Gamma(2) / Gamma(3/2) = 0.9213,
  per-sample sd 0.389, sd of the mean 0.0055. Tolerance 0.02 (3.6 sd).
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.special import gamma
from scipy.stats import chi2, multivariate_normal

from dbicp_ros import se3
from dbicp_ros.evaluation import metrics

N = 5000


def random_spd(rng, std_t=0.05, std_r=0.01):
    """A random correlated, anisotropic 6x6 SPD covariance [m^2, rad^2]."""
    scale = np.diag([std_t] * 3 + [std_r] * 3)
    L = scale @ (np.eye(6) + 0.5 * rng.normal(size=(6, 6)))
    return L @ L.T


def heteroscedastic_covs(rng, n):
    """n covariances: random SPD shapes scaled by factors spread over two decades."""
    base = np.stack([random_spd(rng) for _ in range(8)])
    scale = 10.0 ** rng.uniform(-1.0, 1.0, size=n)
    return base[rng.integers(0, 8, size=n)] * scale[:, None, None]


def draw(rng, covs):
    """One zero-mean Gaussian sample per covariance (N, 6, 6) -> (N, 6)."""
    L = np.linalg.cholesky(covs)
    return np.einsum("nij,nj->ni", L, rng.normal(size=covs.shape[:2]))


def calibrated_cases():
    """(xi, cov) pairs: three constant random covariances and one heteroscedastic set."""
    cases = []
    for seed in range(3):
        rng = np.random.default_rng(seed)
        cov = np.broadcast_to(random_spd(rng), (N, 6, 6))
        cases.append((draw(rng, cov), cov))
    rng = np.random.default_rng(10)
    covs = heteroscedastic_covs(rng, N)
    cases.append((draw(rng, covs), covs))
    return cases


CASES = calibrated_cases()


# ----------------------------------------------------------------------------- calibrated errors

@pytest.mark.parametrize("case", range(len(CASES)))
def test_calibrated_mahalanobis_and_coverage(case):
    xi, cov = CASES[case]
    dm = metrics.mahalanobis(xi, cov)
    assert set(dm) == {"translation", "rotation", "full"}
    for part in dm:
        assert abs(dm[part] - 1.0) < 0.03, (part, dm[part])
        assert abs(metrics.coverage(xi, cov, 0.95, part) - 0.95) < 0.01
        assert abs(metrics.coverage(xi, cov, 0.99, part) - 0.99) < 0.005


@pytest.mark.parametrize("case", range(len(CASES)))
def test_covariance_four_times_too_large(case):
    xi, cov = CASES[case]
    dm, dm_scaled = metrics.mahalanobis(xi, cov), metrics.mahalanobis(xi, 4.0 * cov)
    for part in dm:
        assert dm_scaled[part] == pytest.approx(0.5 * dm[part], rel=1e-12)
        assert abs(dm_scaled[part] - 0.5) < 0.015
        assert metrics.coverage(xi, 4.0 * cov, 0.95, part) > 0.999
    # Too small a covariance: optimistic, coverage drops.
    assert metrics.coverage(xi, cov / 4.0, 0.95) < 0.6


def test_nne_isotropic_calibrated_matches_theory():
    rng = np.random.default_rng(20)
    std_t, std_r = 0.2, 0.01
    cov = np.diag([std_t ** 2] * 3 + [std_r ** 2] * 3)
    xi = rng.normal(size=(N, 6)) * np.array([std_t] * 3 + [std_r] * 3)
    expected = np.sqrt(2.0 / 3.0) * gamma(2.0) / gamma(1.5)          # E sqrt(chi2_3 / 3)
    result = metrics.nne(xi, cov)
    assert set(result) == {"translation", "rotation"}
    assert abs(result["translation"] - expected) < 0.02
    assert abs(result["rotation"] - expected) < 0.02
    # NNE scales as 1/sqrt of the covariance scale.
    assert metrics.nne(xi, 4.0 * cov)["rotation"] == pytest.approx(0.5 * result["rotation"])


def test_mahalanobis_squared_matches_explicit_inverse():
    xi, cov = CASES[3]
    for part, sl in metrics.PARTS.items():
        d2 = metrics.mahalanobis_squared(xi, cov, part)
        assert d2.shape == (N,)
        for i in (0, 17, 4999):
            block = cov[i][sl, sl]
            assert d2[i] == pytest.approx(xi[i, sl] @ np.linalg.inv(block) @ xi[i, sl], rel=1e-9)


# ----------------------------------------------------------------------------- likelihood

def test_gaussian_nll_matches_scipy_and_subtracts_the_mean():
    rng = np.random.default_rng(30)
    cov = random_spd(rng)
    mean = rng.normal(size=(50, 6)) * 0.01
    xi = mean + rng.multivariate_normal(np.zeros(6), cov, size=50)
    expected = -np.mean([multivariate_normal(mean[i], cov).logpdf(xi[i]) for i in range(50)])
    assert metrics.gaussian_nll(xi, cov, mean=mean) == pytest.approx(expected, rel=1e-10)
    assert metrics.gaussian_nll(xi - mean, cov) == pytest.approx(expected, rel=1e-10)


def test_fitted_constant_covariance_is_the_best_constant():
    xi, cov_true = CASES[0]
    cov_fit = metrics.fit_constant_covariance(xi)
    assert cov_fit.shape == (6, 6)
    # Close to the truth (sampling error of a covariance entry ~ sqrt(2/N) relative).
    assert np.allclose(cov_fit, cov_true[0], atol=0.05 * np.abs(cov_true[0]).max())
    nll_fit = metrics.gaussian_nll(xi, cov_fit)
    rng = np.random.default_rng(31)
    wrong = [2.0 * cov_fit, 0.5 * cov_fit, np.diag(np.diag(cov_fit)), cov_true[0],
             random_spd(rng)]
    for cov_wrong in wrong:
        assert nll_fit < metrics.gaussian_nll(xi, cov_wrong)


def test_true_heteroscedastic_covariances_beat_the_best_constant():
    xi, covs = CASES[3]
    nll_true = metrics.gaussian_nll(xi, covs)
    nll_const = metrics.gaussian_nll(xi, metrics.fit_constant_covariance(xi))
    assert nll_true < nll_const - 0.5        # scales spread over 2 decades: a large margin


# ----------------------------------------------------------------------------- evaluate

def test_evaluate_row():
    xi, cov = CASES[3]
    row = metrics.evaluate(xi, cov)
    expected_keys = {"nne_t", "nne_r", "dm_t", "dm_r", "dm_full", "nll", "n"} | {
        f"coverage{lvl}_{p}" for lvl in ("95", "99") for p in ("full", "t", "r")}
    assert set(row) == expected_keys
    assert row["n"] == N
    dm = metrics.mahalanobis(xi, cov)
    assert row["dm_t"] == pytest.approx(dm["translation"])
    assert row["dm_r"] == pytest.approx(dm["rotation"])
    assert row["dm_full"] == pytest.approx(dm["full"])
    assert row["nne_t"] == pytest.approx(metrics.nne(xi, cov)["translation"])
    assert row["coverage99_r"] == pytest.approx(metrics.coverage(xi, cov, 0.99, "rotation"))
    assert row["coverage95_full"] == pytest.approx(metrics.coverage(xi, cov, 0.95))
    assert row["nll"] == pytest.approx(metrics.gaussian_nll(xi, cov))
    # With a mean every metric reads the residual.
    shift = np.full((N, 6), 0.3)
    assert metrics.evaluate(xi + shift, cov, mean=shift) == pytest.approx(row)


# ----------------------------------------------------------------------------- trajectory

def simulate_trajectory(rng, steps, cov_scale=1.0):
    """Relative ground truth (1 m forward, small turns), estimates with errors drawn from
    per-step covariances: T_gt = T_hat exp(xi). Returns (T_hats, claimed covs, T_gts)."""
    T_hats, covs, T_gts = [], [], []
    for _ in range(steps):
        motion = np.concatenate([[1.0, 0.0, 0.0], rng.normal(scale=0.05, size=3)])
        T_gt = se3.exp(motion)
        cov = random_spd(rng, std_t=0.02, std_r=0.005) * 10.0 ** rng.uniform(-0.5, 0.5)
        xi = rng.multivariate_normal(np.zeros(6), cov)
        T_hats.append(T_gt @ se3.exp(-xi))
        covs.append(cov * cov_scale)
        T_gts.append(T_gt)
    return T_hats, covs, T_gts


def final_step_dm(seed, trials, steps, cov_scale=1.0):
    rng = np.random.default_rng(seed)
    finals = {"translation": [], "rotation": [], "full": []}
    for _ in range(trials):
        result = metrics.trajectory_mahalanobis(*simulate_trajectory(rng, steps, cov_scale))
        for part in finals:
            assert result[part].shape == (steps,)
            finals[part].append(result[part][-1])
    return {part: np.asarray(v) for part, v in finals.items()}


def test_trajectory_mahalanobis_is_consistent_over_many_trials():
    """300 trajectories of 15 steps. RMS of the final-step D_M: sd ~0.02 (full), ~0.03
    (3-dof parts); tolerance 0.1. Final 95 % coverage: sd 0.013; tolerance 0.045."""
    finals = final_step_dm(seed=40, trials=300, steps=15)
    for part, dm in finals.items():
        assert abs(np.sqrt(np.mean(dm ** 2)) - 1.0) < 0.1, part
    dim = {"translation": 3, "rotation": 3, "full": 6}
    for part, dm in finals.items():
        inside = np.mean(dim[part] * dm ** 2 <= chi2.ppf(0.95, dim[part]))
        assert abs(inside - 0.95) < 0.045, part
    # Claiming half the true covariance is detected: D_M ~ sqrt(2).
    optimistic = final_step_dm(seed=40, trials=100, steps=15, cov_scale=0.5)
    assert np.sqrt(np.mean(optimistic["full"] ** 2)) > 1.25


def test_trajectory_mahalanobis_single_step_equals_single_pair():
    rng = np.random.default_rng(41)
    T_hats, covs, T_gts = simulate_trajectory(rng, 1)
    result = metrics.trajectory_mahalanobis(T_hats, covs, T_gts)
    xi = se3.xi_error(T_hats[0], T_gts[0])[None]
    assert result["full"][0] ** 2 * 6 == pytest.approx(
        metrics.mahalanobis_squared(xi, covs[0])[0])
    assert result["xi"].shape == (1, 6) and result["cov"].shape == (1, 6, 6)


# ----------------------------------------------------------------------------- bad input

def test_bad_input_raises_value_error():
    xi, cov = CASES[0][0][:10], CASES[0][1][:10]
    with pytest.raises(ValueError, match=r"\(N, 6\)"):
        metrics.mahalanobis(xi[:, :5], cov)
    with pytest.raises(ValueError, match="cov must have shape"):
        metrics.mahalanobis(xi, cov[:9])
    with pytest.raises(ValueError, match="non-finite"):
        metrics.nne(np.full((3, 6), np.nan), np.eye(6))
    not_spd = cov.copy()
    not_spd[4] = -np.eye(6)
    with pytest.raises(ValueError, match=r"cov\[4\] is not symmetric positive definite"):
        metrics.gaussian_nll(xi, not_spd)
    asym = cov.copy()
    asym[2, 0, 1] += 1.0
    with pytest.raises(ValueError, match=r"cov\[2\] is not symmetric"):
        metrics.evaluate(xi, asym)
    with pytest.raises(ValueError, match="part"):
        metrics.mahalanobis_squared(xi, cov, part="yaw")
    with pytest.raises(ValueError, match="level"):
        metrics.coverage(xi, cov, level=95)
    with pytest.raises(ValueError, match="mean"):
        metrics.gaussian_nll(xi, cov, mean=np.zeros((9, 6)))
    with pytest.raises(ValueError, match="empty"):
        metrics.evaluate(np.zeros((0, 6)), np.eye(6))
    with pytest.raises(ValueError, match="singular"):
        metrics.fit_constant_covariance(np.tile([1.0, 0, 0, 0, 0, 0], (20, 1)))
    with pytest.raises(ValueError, match="at least 6"):
        metrics.fit_constant_covariance(xi[:3])
    with pytest.raises(ValueError, match="equal lengths"):
        metrics.trajectory_mahalanobis([np.eye(4)], [np.eye(6)], [np.eye(4)] * 2)


# ----------------------------------------------------------------------------- consistency tests

def _calibrated_samples(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(6, 6))
    cov = A @ A.T + 0.5 * np.eye(6)
    xi = rng.multivariate_normal(np.zeros(6), cov, size=n)
    return xi, cov


def test_anees_of_calibrated_errors_lies_in_its_band_and_scales_with_the_covariance():
    from dbicp_ros.evaluation.metrics import anees, anees_band, mahalanobis

    xi, cov = _calibrated_samples(4000)
    low, high = anees_band(len(xi), 6)
    assert low < anees(xi, cov) < high
    assert anees(xi, cov / 4.0) == pytest.approx(4.0 * anees(xi, cov))
    assert anees(xi, cov / 4.0) > high  # over-confident by 2x in sigma: rejected
    assert anees(xi, cov) == pytest.approx(mahalanobis(xi, cov)["full"] ** 2)
    narrow, wide = anees_band(1000, 6), anees_band(10, 6)
    assert wide[0] < narrow[0] < 1.0 < narrow[1] < wide[1]
    with pytest.raises(ValueError):
        anees_band(0, 6)


def test_calibration_curve_follows_the_diagonal_for_calibrated_errors():
    from dbicp_ros.evaluation.metrics import CALIBRATION_LEVELS, calibration_curve

    xi, cov = _calibrated_samples(4000, seed=1)
    curve = calibration_curve(xi, cov)
    assert curve["expected"] == list(CALIBRATION_LEVELS) and curve["expected"][0] == 0.1
    assert curve["expected"][-1] == 0.99
    np.testing.assert_allclose(curve["observed"], curve["expected"], atol=0.03)
    over_confident = calibration_curve(xi, cov / 4.0)
    assert all(o < e - 0.05 for o, e in zip(over_confident["observed"][2:-1], over_confident["expected"][2:-1]))


def test_relative_pose_nees_of_one_step_is_the_nees_of_each_pair():
    from dbicp_ros import se3
    from dbicp_ros.evaluation.metrics import mahalanobis_squared, relative_pose_nees

    rng = np.random.default_rng(2)
    cov = np.diag([1e-4, 1e-4, 4e-4, 1e-6, 1e-6, 4e-6])
    T_gts = [se3.exp(np.array([1.0, 0.1, 0.0, 0.0, 0.0, 0.05]) + rng.normal(0, 0.01, 6)) for _ in range(12)]
    xis = rng.multivariate_normal(np.zeros(6), cov, size=12)
    T_hats = [T @ se3.exp(-xi) for T, xi in zip(T_gts, xis)]  # T = T_hat exp(xi)
    covs = [cov] * 12
    one = relative_pose_nees(T_hats, covs, T_gts, 1)
    np.testing.assert_allclose(one, mahalanobis_squared(xis, cov) / 6.0, rtol=1e-6)
    assert relative_pose_nees(T_hats, covs, T_gts, 10).shape == (3,)
    assert relative_pose_nees(T_hats, covs, T_gts, 50).size == 0
    with pytest.raises(ValueError):
        relative_pose_nees(T_hats, covs, T_gts, 0)
