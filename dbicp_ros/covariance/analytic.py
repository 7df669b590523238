"""Analytic covariances of the registration error xi = log(T_hat^-1 T)^vee = [rho; phi].

Right perturbation (T = T_hat exp(xi)), reading frame (scan i+1), metres and radians; every
function returns a symmetric positive definite 6x6 matrix in the [rho; phi] order, from the
point-to-plane cost of a RegistrationResult: `hessian_covariance` (residual variance times
the inverse Gauss-Newton information) and `censi_covariance` (Censi 2007: isotropic point
noise through the optimality condition of the estimate). Near-singular information (a
corridor, a plane) is raised to INFORMATION_FLOOR, so the covariance along a degenerate
direction is large but finite. Derivation: docs/architecture.md.
"""
from __future__ import annotations

import numpy as np

from dbicp_ros.registration.icp import (RegistrationResult, point_to_plane_jacobian,
                                        point_to_plane_residuals)

# Eigenvalues of the information J^T J are floored at this fraction of its mean translational
# information trace(J^T J[:3, :3]) / 3 (about C / 3 for C unit-normal residuals). A real
# corridor scan's weakest direction has about 1e-2 of that, so only exact or numerical
# degeneracy is touched; an unconstrained direction then gets a variance of about
# 3e9 s^2 / C (20 m std for s = 1 cm and C = 600), large but finite.
INFORMATION_FLOOR = 1e-9
# Smallest residual variance used by the Hessian covariance [m^2] (a noise-free fit would
# otherwise give a zero covariance): (1 micrometre)^2.
RESIDUAL_VARIANCE_FLOOR = 1e-12


def information_condition_number(information: np.ndarray) -> float:
    """lambda_max / lambda_min of a 6x6 information matrix (inf when singular), before any
    regularisation. Mixed units (m, rad): compare values of similar scenes only."""
    eigenvalues = np.linalg.eigvalsh(_symmetric(information, "information"))
    if eigenvalues[0] <= 0.0:
        return float("inf")
    return float(eigenvalues[-1] / eigenvalues[0])


def regularised_information(information: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(J^T J + Delta, Delta): the information with its eigenvalues raised to at least
    INFORMATION_FLOOR x trace(J^T J[:3, :3]) / 3, and the added PSD part Delta (6x6 each)."""
    information = _symmetric(information, "information")
    floor = INFORMATION_FLOOR * np.trace(information[:3, :3]) / 3.0
    if not floor > 0.0:
        raise ValueError("information has no translational part (trace of its 3x3 block <= 0)")
    eigenvalues, eigenvectors = np.linalg.eigh(information)
    raise_by = np.maximum(floor - eigenvalues, 0.0)
    added = (eigenvectors * raise_by) @ eigenvectors.T
    return _symmetrised(information + added), _symmetrised(added)


def hessian_covariance(result: RegistrationResult) -> np.ndarray:
    """s^2 (J^T J)^-1 (6x6, m and rad): the Gauss-Newton covariance of xi, with s^2 the
    residual variance of the point-to-plane fit (floored at RESIDUAL_VARIANCE_FLOOR) and
    J^T J the (regularised) information of the result."""
    information, _ = regularised_information(result.information)
    variance = max(float(result.residual_variance), RESIDUAL_VARIANCE_FLOOR)
    return _symmetrised(variance * np.linalg.inv(information))


def censi_covariance(result: RegistrationResult, sensor_noise_std: float) -> np.ndarray:
    """Censi (2007) closed-form covariance of xi (6x6, m and rad) for the point-to-plane
    cost, isotropic point noise of std `sensor_noise_std` (m) on both matched points, fixed
    normals (derivation in the module docstring). Recomputes the residuals and Jacobian at
    T_hat from the result's correspondences."""
    sigma = float(sensor_noise_std)
    if not (np.isfinite(sigma) and sigma > 0.0):
        raise ValueError(f"sensor_noise_std must be a finite number > 0 (m), got {sensor_noise_std}")
    T_hat = result.T_hat
    p, q, n = result.reading_inliers, result.reference_inliers, result.reference_inlier_normals
    jacobian = point_to_plane_jacobian(T_hat, p, n)
    residuals = point_to_plane_residuals(T_hat, p, q, n)
    m = n @ T_hat[:3, :3]
    information, added = regularised_information(jacobian.T @ jacobian)
    # sum_k B_k cov(z_k) B_k^T with B_k = d2J/dz_k dxi. The cross products J_k^T m_k^T
    # (r_k D_k)^T vanish (D_k m_k = [0; -m_k x m_k] = 0), leaving
    #   sum_k 4 sigma^2 (|m_k|^2 + |n_k|^2) J_k^T J_k + 4 sigma^2 r_k^2 D_k D_k^T,
    #   D_k D_k^T = [[0, 0], [0, |m_k|^2 I - m_k m_k^T]].
    sigma2 = sigma * sigma
    weights = np.einsum("ij,ij->i", m, m) + np.einsum("ij,ij->i", n, n)
    cross = 4.0 * sigma2 * ((jacobian * weights[:, None]).T @ jacobian)
    r2 = residuals * residuals
    cross[3:, 3:] += 4.0 * sigma2 * (np.eye(3) * float(r2 @ np.einsum("ij,ij->i", m, m))
                                     - (m * r2[:, None]).T @ m)
    # Pseudo-observations of the floor: information Delta with residual variance 2 sigma^2
    # contribute 2 Delta to d2J/dxi2 and 4 (2 sigma^2) Delta to the cross term.
    cross = cross + 8.0 * sigma2 * added
    hessian_inverse = np.linalg.inv(2.0 * information)
    return _symmetrised(hessian_inverse @ cross @ hessian_inverse)


def constant_covariance(std) -> np.ndarray:
    """diag(std^2) (6x6) for std = the standard deviations of [rho; phi] (m, m, m, rad, rad,
    rad), each finite and > 0."""
    std = np.asarray(std, dtype=float)
    if std.shape != (6,) or not np.isfinite(std).all() or np.any(std <= 0.0):
        raise ValueError(f"std needs 6 finite values > 0 (m, m, m, rad, rad, rad), got {std.tolist()}")
    return np.diag(std * std)


def _symmetric(matrix: np.ndarray, name: str) -> np.ndarray:
    matrix = np.asarray(matrix, dtype=float)
    if matrix.shape != (6, 6):
        raise ValueError(f"{name} must be 6x6, got shape {matrix.shape}")
    if not np.isfinite(matrix).all():
        raise ValueError(f"{name} has non-finite entries")
    return _symmetrised(matrix)


def _symmetrised(matrix: np.ndarray) -> np.ndarray:
    return 0.5 * (matrix + matrix.T)
