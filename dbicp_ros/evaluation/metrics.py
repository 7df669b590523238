"""Calibration metrics of predicted registration covariances: the one implementation that
training validation, the model card, the replay tool and `dbicp evaluate` call.

Inputs: errors ``xi`` (N, 6) = log(T_hat^-1 T)^vee in [rho; phi] (metres, radians; right
perturbation, frame of scan i+1) and covariances ``cov`` (N, 6, 6) of that xi, or one
(6, 6) for every sample. Parts: "full" (6 dof), "translation" (xi[:3], cov[:3, :3]) and
"rotation" (xi[3:], cov[3:, 3:]). Linear algebra goes through Cholesky factors, so a
covariance that is not symmetric positive definite raises ValueError naming the sample.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.stats import chi2

from dbicp_ros import se3

PARTS = {"translation": slice(0, 3), "rotation": slice(3, 6), "full": slice(0, 6)}
_LOG_2PI = float(np.log(2.0 * np.pi))


# ----------------------------------------------------------------------------- validation

def _check_xi(xi, name: str = "xi") -> np.ndarray:
    try:
        a = np.asarray(xi, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric array") from exc
    if a.ndim != 2 or a.shape[1] != 6:
        raise ValueError(f"{name} must have shape (N, 6) in [rho; phi] order, got {a.shape}")
    if a.shape[0] == 0:
        raise ValueError(f"{name} is empty: at least one sample is needed")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains non-finite values (nan or inf)")
    return a


def _check_cov(cov, n: int) -> np.ndarray:
    try:
        a = np.asarray(cov, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError("cov must be a numeric array") from exc
    if a.shape == (6, 6):
        a = np.broadcast_to(a, (n, 6, 6))
    if a.shape != (n, 6, 6):
        raise ValueError(f"cov must have shape ({n}, 6, 6) or (6, 6) to match xi, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("cov contains non-finite values (nan or inf)")
    scale = np.maximum(np.abs(a).max(axis=(1, 2)), np.finfo(float).tiny)
    asym = np.abs(a - np.swapaxes(a, 1, 2)).max(axis=(1, 2))
    bad = np.flatnonzero(asym > 1e-6 * scale)
    if bad.size:
        raise ValueError(f"cov[{bad[0]}] is not symmetric ({bad.size} of {n} samples)")
    return 0.5 * (a + np.swapaxes(a, 1, 2))


def _check_part(part: str) -> slice:
    if part not in PARTS:
        raise ValueError(f"part must be one of {sorted(PARTS)}, got {part!r}")
    return PARTS[part]


def _cholesky(cov: np.ndarray, what: str) -> np.ndarray:
    """Batched lower Cholesky factor; ValueError naming the first non-SPD sample."""
    try:
        return np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        for i, c in enumerate(cov):
            try:
                np.linalg.cholesky(c)
            except np.linalg.LinAlgError:
                raise ValueError(
                    f"{what}[{i}] is not symmetric positive definite "
                    f"(smallest eigenvalue {np.linalg.eigvalsh(c).min():.3g})") from None
        raise


def _mahalanobis_squared(xi: np.ndarray, cov: np.ndarray, sl: slice, what: str):
    """(d^2 (N,), log det (N,)) of the part sl, from one Cholesky factorisation."""
    L = _cholesky(np.ascontiguousarray(cov[:, sl, sl]), what)
    z = np.linalg.solve(L, xi[:, sl, None])[..., 0]
    logdet = 2.0 * np.log(np.diagonal(L, axis1=1, axis2=2)).sum(axis=1)
    return np.sum(z * z, axis=1), logdet


def _prepare(xi, cov, mean=None) -> tuple[np.ndarray, np.ndarray]:
    xi = _check_xi(xi)
    if mean is not None:
        mean = _check_xi(mean, "mean")
        if mean.shape != xi.shape:
            raise ValueError(f"mean must have the shape of xi {xi.shape}, got {mean.shape}")
        xi = xi - mean
    return xi, _check_cov(cov, xi.shape[0])


# ----------------------------------------------------------------------------- metrics

def nne(xi, cov) -> dict[str, float]:
    """Normalised Norm Error (Censi 2007; the paper's eq. NNE), per part:
    mean_n sqrt(||xi_n,part||^2 / tr(cov_n,part)). Only the diagonal of cov enters.

    Ideal is near 1 (exactly E[sqrt(chi2_d / d)] ~= 0.921 for a calibrated isotropic 3-d
    part); below means pessimistic (too large) covariances, above optimistic ones.
    Returns {"translation": float, "rotation": float}."""
    xi, cov = _prepare(xi, cov)
    out = {}
    for part in ("translation", "rotation"):
        sl = PARTS[part]
        trace = np.trace(cov[:, sl, sl], axis1=1, axis2=2)
        bad = np.flatnonzero(trace <= 0.0)
        if bad.size:
            raise ValueError(f"cov[{bad[0]}] has a non-positive {part} trace")
        out[part] = float(np.mean(np.sqrt(np.sum(xi[:, sl] ** 2, axis=1) / trace)))
    return out


def mahalanobis_squared(xi, cov, part: str = "full") -> np.ndarray:
    """Per-sample squared Mahalanobis distance xi_part^T cov_part^-1 xi_part (N,), using the
    marginal block of the part. For calibrated Gaussian errors it is chi-square with
    dim(part) degrees of freedom."""
    sl = _check_part(part)
    xi, cov = _prepare(xi, cov)
    return _mahalanobis_squared(xi, cov, sl, "cov")[0]


def mahalanobis(xi, cov) -> dict[str, float]:
    """Mahalanobis D_M per part, RMS form: sqrt(mean_n(xi_n^T S_n^-1 xi_n / dim)).

    For a calibrated covariance the quantity inside the square root has expectation exactly
    1 (each term is chi2_dim / dim), so D_M -> 1; scaling the covariance by c scales D_M by
    1/sqrt(c). Below 1: pessimistic, above: optimistic. (The paper's eq. D_M averages the
    square roots instead, whose calibrated value E[sqrt(chi2_d / d)] is below 1: 0.921 for
    d = 3, 0.959 for d = 6.) Returns {"translation", "rotation", "full"}."""
    xi, cov = _prepare(xi, cov)
    out = {}
    for part, sl in PARTS.items():
        d2 = _mahalanobis_squared(xi, cov, sl, "cov")[0]
        out[part] = float(np.sqrt(np.mean(d2) / (sl.stop - sl.start)))
    return out


def _check_level(level: float) -> float:
    level = float(level)
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    return level


def coverage(xi, cov, level: float = 0.95, part: str = "full") -> float:
    """Fraction of samples inside the `level` confidence ellipsoid of their covariance:
    d^2 <= chi2.ppf(level, dim(part)). Calibrated: equal to `level`; higher: pessimistic."""
    level = _check_level(level)
    sl = _check_part(part)
    d2 = mahalanobis_squared(xi, cov, part)
    return float(np.mean(d2 <= chi2.ppf(level, sl.stop - sl.start)))


def gaussian_nll(xi, cov, mean=None) -> float:
    """Mean negative log-likelihood [nats] of xi under N(mean, cov), full 6 dof:
    mean_n 0.5 (r_n^T cov_n^-1 r_n + log det cov_n + 6 log 2 pi), r_n = xi_n - mean_n
    (mean = 0 when None). Lower is better; it rewards both calibration and sharpness."""
    xi, cov = _prepare(xi, cov, mean)
    d2, logdet = _mahalanobis_squared(xi, cov, PARTS["full"], "cov")
    return float(np.mean(0.5 * (d2 + logdet + 6.0 * _LOG_2PI)))


def fit_constant_covariance(xi) -> np.ndarray:
    """Maximum-likelihood zero-mean constant covariance of the errors: (1/N) sum xi_n xi_n^T
    (6, 6). No constant covariance has a lower gaussian_nll on these errors, so it is the
    reference a heteroscedastic (per-pair) estimate must beat."""
    xi = _check_xi(xi)
    if xi.shape[0] < 6:
        raise ValueError(
            f"at least 6 samples are needed to fit a 6x6 covariance, got {xi.shape[0]}")
    cov = xi.T @ xi / xi.shape[0]
    cov = 0.5 * (cov + cov.T)
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        raise ValueError("the errors do not span all 6 dimensions: the fitted covariance "
                         "is singular") from None
    return cov


def trajectory_mahalanobis(T_hats: Sequence[np.ndarray], covs: Sequence[np.ndarray],
                           T_gts: Sequence[np.ndarray], order: int = 4) -> dict[str, np.ndarray]:
    """Consistency of compounded covariances along a trajectory.

    T_hats[k], covs[k]: the k-th relative estimate T_hat_k,k+1 (4, 4) and the covariance
    (6, 6) of its error xi_k (T_k,k+1 = T_hat_k,k+1 exp(xi_k)); T_gts[k]: the relative
    ground truth T_k,k+1. Estimates are compounded with se3.compose_uncertain_chain(order)
    to T_hat_0,k+1 with covariance cov_0,k+1 (right perturbation, frame k+1), ground truth by
    plain products; the accumulated error is xi_0,k+1 = se3.xi_error(T_hat_0,k+1, T_0,k+1).

    Returns, per step k (arrays of length N = len(T_hats)): "translation", "rotation",
    "full" the single-sample D_M sqrt(xi^T S^-1 xi / dim) of each part, "xi" (N, 6) the
    accumulated errors and "cov" (N, 6, 6) the compounded covariances. Over many calibrated
    trajectories the RMS of each D_M column is 1."""
    n = len(T_hats)
    if n == 0:
        raise ValueError("T_hats is empty: at least one relative pose is needed")
    if len(covs) != n or len(T_gts) != n:
        raise ValueError(f"T_hats, covs and T_gts must have equal lengths, got "
                         f"{n}, {len(covs)} and {len(T_gts)}")
    chain = se3.compose_uncertain_chain(list(zip(T_hats, covs)), order=order)
    T_hat_acc = np.stack([T for T, _ in chain])
    cov_acc = np.stack([c for _, c in chain])
    T_gt_acc = np.empty_like(T_hat_acc)
    T_gt = np.eye(4)
    for k, T in enumerate(T_gts):
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_gts[{k}] must be 4x4, got {T.shape}")
        T_gt = T_gt @ T
        T_gt_acc[k] = T_gt
    xi = se3.xi_error(T_hat_acc, T_gt_acc)
    out: dict[str, np.ndarray] = {}
    for part, sl in PARTS.items():
        d2 = _mahalanobis_squared(xi, cov_acc, sl, "compounded cov")[0]
        out[part] = np.sqrt(d2 / (sl.stop - sl.start))
    out["xi"] = xi
    out["cov"] = cov_acc
    return out


def evaluate(xi, cov, mean=None) -> dict[str, float]:
    """Every single-pair metric of errors xi (N, 6) under predicted N(mean, cov): one row of
    a results table. With `mean` given, every metric reads the residual xi - mean.

    Keys: nne_t, nne_r (NNE); dm_t, dm_r, dm_full (RMS Mahalanobis D_M);
    coverage95_full, coverage95_t, coverage95_r, coverage99_full, coverage99_t,
    coverage99_r (chi-square ellipsoid coverage); nll (mean Gaussian NLL, nats, 6 dof);
    n (number of samples)."""
    xi, cov = _prepare(xi, cov, mean)
    row: dict[str, float] = {}
    nne_parts = nne(xi, cov)
    row["nne_t"], row["nne_r"] = nne_parts["translation"], nne_parts["rotation"]
    short = {"full": "full", "translation": "t", "rotation": "r"}
    d2 = {}
    logdet_full = None
    for part, sl in PARTS.items():
        d2[part], logdet = _mahalanobis_squared(xi, cov, sl, "cov")
        if part == "full":
            logdet_full = logdet
        row[f"dm_{short[part]}"] = float(np.sqrt(np.mean(d2[part]) / (sl.stop - sl.start)))
    for level, tag in ((0.95, "95"), (0.99, "99")):
        for part, sl in PARTS.items():
            threshold = chi2.ppf(level, sl.stop - sl.start)
            row[f"coverage{tag}_{short[part]}"] = float(np.mean(d2[part] <= threshold))
    row["nll"] = float(np.mean(0.5 * (d2["full"] + logdet_full + 6.0 * _LOG_2PI)))
    row["n"] = int(xi.shape[0])
    return row


# ----------------------------------------------------------------------------- consistency tests

def anees(xi, cov, part: str = "full") -> float:
    """Average normalised estimation error squared per degree of freedom (Bar-Shalom, Li and
    Kirubarajan 2001, Sec. 5.4): (1 / (N d)) sum_n xi_n^T S_n^-1 xi_n over the part's d
    components. Calibrated Gaussian errors give N d ANEES ~ chi2(N d), so ANEES -> 1;
    above: optimistic (over-confident) covariances. Equal to D_M squared of the part."""
    sl = _check_part(part)
    d2 = mahalanobis_squared(xi, cov, part)
    return float(np.mean(d2) / (sl.stop - sl.start))


def anees_band(n: int, dof: int = 6, level: float = 0.95) -> tuple[float, float]:
    """Two-sided `level` acceptance interval of `anees` for n independent samples of dof
    components: [chi2.ppf((1 - level) / 2, n dof), chi2.ppf((1 + level) / 2, n dof)] / (n dof).
    An ANEES outside it rejects the hypothesis that the covariances are consistent."""
    level = _check_level(level)
    n, dof = int(n), int(dof)
    if n < 1 or dof < 1:
        raise ValueError(f"anees_band needs n >= 1 samples and dof >= 1, got n={n}, dof={dof}")
    k = n * dof
    return (float(chi2.ppf(0.5 * (1.0 - level), k) / k), float(chi2.ppf(0.5 * (1.0 + level), k) / k))


CALIBRATION_LEVELS = tuple(np.round(np.concatenate([np.arange(0.1, 0.95, 0.05), [0.95, 0.99]]), 2))


def calibration_curve(xi, cov, levels: Sequence[float] = CALIBRATION_LEVELS,
                      part: str = "full") -> dict[str, list[float]]:
    """Expected against observed coverage: for each confidence level p (default 0.10, 0.15,
    ..., 0.90, 0.95, 0.99) the fraction of samples inside their p chi-square ellipsoid.
    A calibrated covariance lies on the diagonal, an over-confident one below it.
    Returns {"expected": levels, "observed": fractions}."""
    sl = _check_part(part)
    levels = [_check_level(level) for level in levels]
    d2 = mahalanobis_squared(xi, cov, part)
    dof = sl.stop - sl.start
    return {"expected": [float(p) for p in levels],
            "observed": [float(np.mean(d2 <= chi2.ppf(p, dof))) for p in levels]}


def relative_pose_nees(T_hats: Sequence[np.ndarray], covs: Sequence[np.ndarray],
                       T_gts: Sequence[np.ndarray], window: int, order: int = 4) -> np.ndarray:
    """Normalised NEES (per degree of freedom, 6 dof) of the relative pose over `window`
    consecutive steps, for every start k = 0 .. N - window: the estimates T_hat_k..k+w-1 with
    their covariances compounded by se3.compose_uncertain_chain(order) against the product of
    the ground truths T_gts[k..k+w-1] (same conventions as trajectory_mahalanobis). Its mean
    is 1 for calibrated, independent registrations. Returns (N - window + 1,); empty when
    the trajectory is shorter than the window."""
    window = int(window)
    if window < 1:
        raise ValueError(f"window must be >= 1 step, got {window}")
    n = len(T_hats)
    if len(covs) != n or len(T_gts) != n:
        raise ValueError(f"T_hats, covs and T_gts must have equal lengths, got "
                         f"{n}, {len(covs)} and {len(T_gts)}")
    values = []
    for start in range(0, n - window + 1):
        T_hat_w, cov_w = se3.compose_uncertain_chain(
            list(zip(T_hats[start:start + window], covs[start:start + window])), order=order)[-1]
        T_gt_w = np.eye(4)
        for T in T_gts[start:start + window]:
            T_gt_w = T_gt_w @ np.asarray(T, dtype=np.float64)
        xi = se3.xi_error(T_hat_w, T_gt_w)[None, :]
        d2 = _mahalanobis_squared(xi, np.asarray(cov_w)[None], PARTS["full"], "compounded cov")[0]
        values.append(float(d2[0]) / 6.0)
    return np.asarray(values, dtype=np.float64)
