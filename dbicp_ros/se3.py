"""SE(3) and SO(3) for dbicp_ros: hat/vee, exp/log, adjoint, Jacobians, quaternions and the
compounding of uncertain poses.

A pose is a 4x4 float64 ``T_a_b`` mapping points of frame b into frame a (metres, radians);
a tangent vector is ``xi = [rho; phi]``, translation first; uncertain poses use the right
perturbation ``T = T_bar exp(xi)``. Functions are batched over leading dimensions where they
say so and raise ``ValueError`` on bad input. ``check_transform`` / ``check_rotation`` are
the package's one pose check (``ORTHONORMAL_TOL``). numpy only, so the node's hot path has
no extra runtime dependency. Conventions and design: docs/architecture.md.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

# Below this angle (rad) the trigonometric coefficients are evaluated by their Taylor series
# (terms up to theta^10: truncation error < 1e-20 there). Above it the closed forms' loss to
# cancellation, times the powers of hat(phi) they multiply, stays below ~1e-14 absolute.
SERIES_ANGLE = 0.1
# Above pi - NEAR_PI_ANGLE, log_so3 reads the rotation axis from the symmetric part of R.
NEAR_PI_ANGLE = 1e-2
# Tolerance on R^T R = I and on the bottom row of T when inputs are checked: round-off of
# compounded float64 poses. Not meant for rotations read from text with 6-7 significant
# digits (they miss it after a few compositions): readers re-orthonormalise those
# (`nearest_rotation`).
ORTHONORMAL_TOL = 1e-5

# Taylor coefficients, in powers of theta^2, of the angle functions used below.
_NTERMS = 6
# sin(t)/t
_A_SERIES = [(-1) ** k / math.factorial(2 * k + 1) for k in range(_NTERMS)]
# (1 - cos t)/t^2
_B_SERIES = [(-1) ** k / math.factorial(2 * k + 2) for k in range(_NTERMS)]
# (t - sin t)/t^3
_C_SERIES = [(-1) ** k / math.factorial(2 * k + 3) for k in range(_NTERMS)]
# (t^2 + 2 cos t - 2)/(2 t^4)
_D_SERIES = [(-1) ** k / math.factorial(2 * k + 4) for k in range(_NTERMS)]
# (2 t - 3 sin t + t cos t)/(2 t^5)
_E_SERIES = [(-1) ** k * (k + 1) / math.factorial(2 * k + 5) for k in range(_NTERMS)]
# 1/t^2 - (1 + cos t)/(2 t sin t) = (1 - u cot u)/t^2 with u = t/2 (Bernoulli numbers)
_F_SERIES = [1 / 12, 1 / 720, 1 / 30240, 1 / 1209600, 1 / 47900160]
# t/(2 sin t)
_LOG_SERIES = [1 / 2, 1 / 12, 7 / 720, 31 / 30240, 127 / 1209600]


def _series(theta2: np.ndarray, coefficients: Sequence[float]) -> np.ndarray:
    """Evaluate sum_k c_k theta^(2k) by Horner's rule."""
    out = np.full_like(theta2, coefficients[-1])
    for c in reversed(coefficients[:-1]):
        out = out * theta2 + c
    return out


# ----------------------------------------------------------------------------- validation

def _as_array(x, name: str, trailing: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric array, got {type(x).__name__}") from exc
    if a.ndim < len(trailing) or a.shape[a.ndim - len(trailing):] != trailing:
        want = "(..., " + ", ".join(map(str, trailing)) + ")"
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains non-finite values (nan or inf)")
    return a


def _check_rotations(R: np.ndarray, name: str) -> None:
    eye = np.eye(3)
    err = np.abs(np.swapaxes(R, -1, -2) @ R - eye).max(axis=(-2, -1))
    if np.any(err > ORTHONORMAL_TOL):
        raise ValueError(
            f"{name} is not a rotation (not orthonormal): max |R^T R - I| = {float(err.max()):.3g} "
            f"> {ORTHONORMAL_TOL:g}")
    if np.any(np.linalg.det(R) < 0.0):
        raise ValueError(f"{name} is a reflection (det < 0), not a rotation")


def _as_rotation(R, name: str = "R") -> np.ndarray:
    a = _as_array(R, name, (3, 3))
    _check_rotations(a, name)
    return a


def _as_transform(T, name: str = "T") -> np.ndarray:
    a = _as_array(T, name, (4, 4))
    bottom = a[..., 3, :]
    if np.any(np.abs(bottom - np.array([0.0, 0.0, 0.0, 1.0])) > ORTHONORMAL_TOL):
        raise ValueError(f"{name} is not homogeneous: its last row (the bottom row) must be [0, 0, 0, 1]")
    _check_rotations(a[..., :3, :3], f"{name}[:3, :3]")
    return a


def check_rotation(R, what: str = "R") -> np.ndarray:
    """R (..., 3, 3) as float64 rotation matrices: finite, R^T R = I within ORTHONORMAL_TOL,
    det > 0; ValueError naming `what` otherwise."""
    return _as_rotation(R, what)


def check_transform(T, what: str = "T") -> np.ndarray:
    """T (..., 4, 4) as float64 rigid transforms [[R, t], [0, 1]]: finite, bottom row
    [0, 0, 0, 1] and R a rotation within ORTHONORMAL_TOL; ValueError naming `what`
    otherwise. The package's one pose check."""
    return _as_transform(T, what)


def nearest_rotation(M) -> np.ndarray:
    """The rotation (..., 3, 3) nearest to M (..., 3, 3) in the Frobenius norm, U V^T of
    the SVD M = U S V^T with the sign of the last singular direction flipped where that
    would be a reflection: re-orthonormalises a rotation stored with a few significant
    digits (for which it moves each entry by about the rounding). ValueError when M is
    not finite or far from a rotation (max |M^T M - I| > 1e-2: not a rounded rotation)."""
    M = _as_array(M, "M", (3, 3))
    err = np.abs(np.swapaxes(M, -1, -2) @ M - np.eye(3)).max(axis=(-2, -1))
    if np.any(err > 1e-2) or np.any(np.linalg.det(M) <= 0.0):
        raise ValueError(f"matrix is not a (rounded) rotation: max |M^T M - I| = {float(np.max(err)):.3g}"
                         " or det <= 0")
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def orthonormalised(T, what: str = "T") -> np.ndarray:
    """A copy of the poses T (..., 4, 4) with the rotation block replaced by its
    nearest_rotation and the bottom row set to [0, 0, 0, 1] exactly (it must be within
    ORTHONORMAL_TOL of it); ValueError naming `what` for non-finite or non-rigid input."""
    T = _as_array(T, what, (4, 4)).copy()
    if np.any(np.abs(T[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])) > ORTHONORMAL_TOL):
        raise ValueError(f"{what} is not homogeneous: its last row (the bottom row) must be [0, 0, 0, 1]")
    try:
        T[..., :3, :3] = nearest_rotation(T[..., :3, :3])
    except ValueError as error:
        raise ValueError(f"{what}[:3, :3]: {error}") from None
    T[..., 3, :] = (0.0, 0.0, 0.0, 1.0)
    return T


# nearest_psd's floor on the eigenvalues, relative to the largest one.
PSD_FLOOR = 1e-12


def _as_covariance(cov, name: str) -> np.ndarray:
    """A single 6x6 covariance: finite, symmetric (then symmetrised), positive semidefinite."""
    a = _as_array(cov, name, (6, 6))
    if a.shape != (6, 6):
        raise ValueError(f"{name} must have shape (6, 6), got {a.shape}")
    scale = max(float(np.abs(a).max()), np.finfo(float).tiny)
    if np.abs(a - a.T).max() > 1e-6 * scale:
        raise ValueError(f"{name} is not symmetric")
    a = 0.5 * (a + a.T)
    if np.linalg.eigvalsh(a).min() < -1e-9 * scale:
        raise ValueError(f"{name} is not positive semidefinite")
    return a


def nearest_psd(cov, floor: float = PSD_FLOOR) -> np.ndarray:
    """The symmetric positive definite matrix next to `cov` (n, n): its symmetric part with
    every eigenvalue below `floor` times the largest raised to that (the nearest such matrix
    in the Frobenius norm). Compounding many or large covariances to 4th order can leave
    truncation and round-off error of either sign; this projection keeps an accumulated
    covariance a covariance. A matrix already above the floor is returned symmetrised."""
    a = np.asarray(cov, dtype=np.float64)
    a = 0.5 * (a + a.T)
    values, vectors = np.linalg.eigh(a)
    lowest = floor * max(float(values[-1]), np.finfo(float).tiny)
    if values[0] >= lowest:
        return a
    projected = (vectors * np.maximum(values, lowest)) @ vectors.T
    return 0.5 * (projected + projected.T)


# ----------------------------------------------------------------------------- hat / vee

def hat_so3(phi) -> np.ndarray:
    """Skew matrix of phi (..., 3) -> (..., 3, 3), ``hat_so3(a) @ b = cross(a, b)``."""
    return _hat_so3(_as_array(phi, "phi", (3,)))


def _hat_so3(phi: np.ndarray) -> np.ndarray:
    """hat_so3 of a checked float64 array (the functions below check their input once)."""
    out = np.zeros(phi.shape[:-1] + (3, 3))
    x, y, z = phi[..., 0], phi[..., 1], phi[..., 2]
    out[..., 0, 1], out[..., 0, 2] = -z, y
    out[..., 1, 0], out[..., 1, 2] = z, -x
    out[..., 2, 0], out[..., 2, 1] = -y, x
    return out


def vee_so3(Phi) -> np.ndarray:
    """Inverse of hat_so3: (..., 3, 3) -> (..., 3). Reads the antisymmetric part of Phi."""
    return _vee_so3(_as_array(Phi, "Phi", (3, 3)))


def _vee_so3(Phi: np.ndarray) -> np.ndarray:
    return 0.5 * np.stack([Phi[..., 2, 1] - Phi[..., 1, 2],
                           Phi[..., 0, 2] - Phi[..., 2, 0],
                           Phi[..., 1, 0] - Phi[..., 0, 1]], axis=-1)


def hat(xi) -> np.ndarray:
    """se(3) matrix of xi = [rho; phi] (..., 6) -> (..., 4, 4) = [[hat_so3(phi), rho], [0, 0]]."""
    xi = _as_array(xi, "xi", (6,))
    out = np.zeros(xi.shape[:-1] + (4, 4))
    out[..., :3, :3] = hat_so3(xi[..., 3:])
    out[..., :3, 3] = xi[..., :3]
    return out


def vee(Xi) -> np.ndarray:
    """Inverse of hat: (..., 4, 4) -> (..., 6) = [rho; phi]."""
    Xi = _as_array(Xi, "Xi", (4, 4))
    return np.concatenate([Xi[..., :3, 3], vee_so3(Xi[..., :3, :3])], axis=-1)


def small_adjoint(xi) -> np.ndarray:
    """ad(xi) (..., 6, 6) = [[hat_so3(phi), hat_so3(rho)], [0, hat_so3(phi)]], the matrix of the
    Lie bracket: ``hat(small_adjoint(x) @ y) = hat(x) hat(y) - hat(y) hat(x)``
    (Barfoot's 'curly hat')."""
    xi = _as_array(xi, "xi", (6,))
    out = np.zeros(xi.shape[:-1] + (6, 6))
    phi_hat = hat_so3(xi[..., 3:])
    out[..., :3, :3] = phi_hat
    out[..., 3:, 3:] = phi_hat
    out[..., :3, 3:] = hat_so3(xi[..., :3])
    return out


# ----------------------------------------------------------------------------- SO(3)

def _angle_coefficients(phi: np.ndarray, closed_form, series) -> np.ndarray:
    """closed_form(theta) where theta >= SERIES_ANGLE, the Taylor series below it."""
    return _coefficient(_angle(phi), closed_form, series)


def _angle(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(theta^2, theta or 1 where the series applies, whether it applies) of phi (..., 3)."""
    theta2 = np.sum(phi * phi, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < SERIES_ANGLE
    return theta2, np.where(small, 1.0, theta), small


def _coefficient(angle: tuple[np.ndarray, np.ndarray, np.ndarray], closed_form, series) -> np.ndarray:
    """An angle function of `_angle`'s output. For one vector phi (3,) only the branch its
    angle takes is evaluated, with the very operands the batched form gives it (the same
    value to the bit, test/unit/core/test_se3.py): exp and the Jacobians of single poses are on ICP's
    per-iteration path."""
    theta2, theta_safe, small = angle
    if small.ndim == 0:
        return _series(theta2, series) if small else closed_form(theta_safe)
    return np.where(small, _series(theta2, series), closed_form(theta_safe))


def _sin_over_theta(t):
    return np.sin(t) / t


def _one_minus_cos_over_theta2(t):
    return (1.0 - np.cos(t)) / t ** 2


def _theta_minus_sin_over_theta3(t):
    return (t - np.sin(t)) / t ** 3


def _theta_over_two_sin(t):
    return t / (2.0 * np.sin(t))


def _rodrigues(a: np.ndarray, b: np.ndarray, Phi: np.ndarray, PhiPhi: np.ndarray) -> np.ndarray:
    """I + a Phi + b Phi^2 (..., 3, 3): exp_so3 and the SO(3) Jacobians."""
    return np.eye(3) + a[..., None, None] * Phi + b[..., None, None] * PhiPhi


def exp_so3(phi) -> np.ndarray:
    """Rotation matrix of the rotation vector phi (..., 3) [rad] -> R (..., 3, 3) (Rodrigues)."""
    phi = _as_array(phi, "phi", (3,))
    angle, Phi = _angle(phi), _hat_so3(phi)
    return _rodrigues(_coefficient(angle, _sin_over_theta, _A_SERIES),
                      _coefficient(angle, _one_minus_cos_over_theta2, _B_SERIES), Phi, Phi @ Phi)


def log_so3(R) -> np.ndarray:
    """Rotation vector phi (..., 3) with |phi| <= pi of the rotation R (..., 3, 3).

    The angle is atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2), accurate everywhere. Near 0 the
    scale theta / (2 sin theta) is a Taylor series; above pi - NEAR_PI_ANGLE the axis is read
    from the symmetric part (R + R^T)/2 = cos(theta) I + (1 - cos(theta)) a a^T and its sign
    from vee(R - R^T). At exactly pi, phi and -phi are the same rotation; either is returned.
    """
    return _log_so3(_as_rotation(R))


def _log_so3(R: np.ndarray) -> np.ndarray:
    """log_so3 of checked rotations."""
    w = 2.0 * _vee_so3(R)                         # = 2 sin(theta) a
    sin_theta = 0.5 * np.linalg.norm(w, axis=-1)
    cos_theta = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    theta = np.arctan2(sin_theta, cos_theta)
    small = theta < SERIES_ANGLE
    scale = _coefficient((theta * theta, np.where(small, 1.0, theta), small), _theta_over_two_sin, _LOG_SERIES)
    phi = scale[..., None] * w
    near_pi = theta > np.pi - NEAR_PI_ANGLE
    if np.any(near_pi):
        Rn, wn, tn = R[near_pi], w[near_pi], theta[near_pi]
        cn = np.cos(tn)
        sym = 0.5 * (Rn + np.swapaxes(Rn, -1, -2))
        aat = (sym - cn[:, None, None] * np.eye(3)) / (1.0 - cn)[:, None, None]
        j = np.argmax(np.diagonal(aat, axis1=-2, axis2=-1), axis=-1)
        idx = np.arange(len(j))
        axis = aat[idx, :, j] / np.sqrt(aat[idx, j, j])[:, None]
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        flip = np.sum(axis * wn, axis=-1) < 0.0
        axis[flip] = -axis[flip]
        phi[near_pi] = tn[:, None] * axis
    return phi


def left_jacobian_so3(phi) -> np.ndarray:
    """J_l(phi) (..., 3, 3) = I + (1 - cos t)/t^2 Phi + (t - sin t)/t^3 Phi^2, Phi = hat(phi)."""
    phi = _as_array(phi, "phi", (3,))
    angle, Phi = _angle(phi), _hat_so3(phi)
    return _rodrigues(_coefficient(angle, _one_minus_cos_over_theta2, _B_SERIES),
                      _coefficient(angle, _theta_minus_sin_over_theta3, _C_SERIES), Phi, Phi @ Phi)


def right_jacobian_so3(phi) -> np.ndarray:
    """J_r(phi) = J_l(-phi) = R^T J_l(phi)."""
    return left_jacobian_so3(-_as_array(phi, "phi", (3,)))


def inverse_left_jacobian_so3(phi) -> np.ndarray:
    """J_l(phi)^-1 = I - Phi/2 + (1/t^2 - cot(t/2)/(2t)) Phi^2; valid for |phi| < 2 pi."""
    return _inverse_left_jacobian_so3(_as_array(phi, "phi", (3,)))


def _inverse_left_jacobian_so3(phi: np.ndarray) -> np.ndarray:
    """inverse_left_jacobian_so3 of a checked phi."""
    f = _angle_coefficients(phi, lambda t: 1.0 / t ** 2 - 1.0 / (2.0 * t * np.tan(0.5 * t)),
                            _F_SERIES)
    Phi = _hat_so3(phi)
    return np.eye(3) - 0.5 * Phi + f[..., None, None] * (Phi @ Phi)


def inverse_right_jacobian_so3(phi) -> np.ndarray:
    """J_r(phi)^-1 = J_l(-phi)^-1."""
    return inverse_left_jacobian_so3(-_as_array(phi, "phi", (3,)))


# ----------------------------------------------------------------------------- SE(3)

def _q_block(xi: np.ndarray) -> np.ndarray:
    """Upper-right block Q(rho, phi) of the SE(3) left Jacobian (Barfoot, State Estimation for
    Robotics, eq. 7.86), i.e. sum_n (n+1)!^-1 sum_k phi^k rho phi^(n-1-k) in hat form."""
    rho, phi = xi[..., :3], xi[..., 3:]
    c = _angle_coefficients(phi, _theta_minus_sin_over_theta3, _C_SERIES)
    d = _angle_coefficients(phi, lambda t: (t * t + 2.0 * np.cos(t) - 2.0) / (2.0 * t ** 4),
                            _D_SERIES)
    e = _angle_coefficients(
        phi, lambda t: (2.0 * t - 3.0 * np.sin(t) + t * np.cos(t)) / (2.0 * t ** 5), _E_SERIES)
    P, Rh = hat_so3(phi), hat_so3(rho)
    PR, RP = P @ Rh, Rh @ P
    PRP = PR @ P
    PP = P @ P
    return (0.5 * Rh
            + c[..., None, None] * (PR + RP + PRP)
            + d[..., None, None] * (PP @ Rh + RP @ P - 3.0 * PRP)
            + e[..., None, None] * (PRP @ P + P @ PRP))


def exp(xi) -> np.ndarray:
    """Pose T = expm(hat(xi)) (..., 4, 4) of xi = [rho; phi] (..., 6) [m, rad]."""
    xi = _as_array(xi, "xi", (6,))
    phi = xi[..., 3:]
    angle, Phi = _angle(phi), _hat_so3(phi)
    PhiPhi = Phi @ Phi
    b = _coefficient(angle, _one_minus_cos_over_theta2, _B_SERIES)
    T = np.zeros(xi.shape[:-1] + (4, 4))
    T[..., :3, :3] = _rodrigues(_coefficient(angle, _sin_over_theta, _A_SERIES), b, Phi, PhiPhi)
    J_l = _rodrigues(b, _coefficient(angle, _theta_minus_sin_over_theta3, _C_SERIES), Phi, PhiPhi)
    T[..., :3, 3] = np.einsum("...ij,...j->...i", J_l, xi[..., :3])
    T[..., 3, 3] = 1.0
    return T


def log(T) -> np.ndarray:
    """xi = [rho; phi] (..., 6) with |phi| <= pi and exp(xi) = T, for poses T (..., 4, 4)."""
    T = _as_transform(T)
    phi = _log_so3(T[..., :3, :3])
    rho = np.einsum("...ij,...j->...i", _inverse_left_jacobian_so3(phi), T[..., :3, 3])
    return np.concatenate([rho, phi], axis=-1)


def apply_scaled_exp(xi, scales, points, rotation_only: bool = False) -> np.ndarray:
    """`exp(s_i xi) p_i` for each point p_i (N, 3) and scale s_i (N,) of one twist xi (6,)
    [m, rad]: the pose of each point along the one-parameter motion exp(s xi), applied
    without forming N matrices (a constant-velocity sweep, s the time of each point).
    With `rotation_only` only the rotation is applied (directions, normals).

    Along a fixed xi the rotation axis a = phi / |phi| is fixed and theta_i = s_i |phi|, so
    Rodrigues' formula and the translation J_l(s phi) s rho read, with K = hat(a),
    R p = p + sin(theta) K p + (1 - cos theta) K^2 p and
    t = s rho + (1 - cos theta) / |phi| K rho + (theta - sin theta) / |phi| K^2 rho
    (1 - cos theta evaluated as 2 sin^2(theta / 2)); for |phi| < 1e-12 rad, R = I and
    t = s rho (the neglected rotation moves a point 100 m away by less than 1e-10 m per unit s)."""
    xi = _as_array(xi, "xi", (6,))
    if xi.shape != (6,):
        raise ValueError(f"xi must be one twist of shape (6,), got {xi.shape}")
    points = _as_array(points, "points", (3,))
    scales = np.asarray(scales, dtype=np.float64).reshape(-1)
    if points.ndim != 2 or len(scales) != len(points):
        raise ValueError(f"points must be (N, 3) with N = {len(scales)} scales, got shape {points.shape}")
    rho, phi = xi[:3], xi[3:]
    rate = float(np.linalg.norm(phi))
    if rate < 1e-12:
        return points.copy() if rotation_only else points + scales[:, None] * rho[None, :]
    K = hat_so3(phi / rate)
    theta = scales * rate
    sin_theta = np.sin(theta)
    one_minus_cos = np.sin(0.5 * theta)
    one_minus_cos *= one_minus_cos
    one_minus_cos *= 2.0
    Kp = points @ K.T
    out = Kp @ K.T                    # K^2 p
    out *= one_minus_cos[:, None]
    Kp *= sin_theta[:, None]
    out += Kp
    out += points
    if rotation_only:
        return out
    K_rho = K @ rho
    coefficients = np.stack([scales, one_minus_cos / rate, (theta - sin_theta) / rate], axis=1)
    out += coefficients @ np.stack([rho, K_rho, K @ K_rho])
    return out


def inverse(T) -> np.ndarray:
    """T^-1 = [[R^T, -R^T t], [0, 1]] for poses T (..., 4, 4)."""
    return _inverse(_as_transform(T))


def _inverse(T: np.ndarray) -> np.ndarray:
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def adjoint(T) -> np.ndarray:
    """Ad(T) (..., 6, 6) = [[R, hat(t) R], [0, R]], so that T exp(xi) T^-1 = exp(Ad(T) xi)
    in the [rho; phi] order."""
    return _adjoint(_as_transform(T))


def _adjoint(T: np.ndarray) -> np.ndarray:
    R, t = T[..., :3, :3], T[..., :3, 3]
    out = np.zeros(T.shape[:-2] + (6, 6))
    out[..., :3, :3] = R
    out[..., 3:, 3:] = R
    out[..., :3, 3:] = hat_so3(t) @ R
    return out


def left_jacobian(xi) -> np.ndarray:
    """J_l(xi) (..., 6, 6) = [[J_l(phi), Q], [0, J_l(phi)]]: exp(xi + d) ~= exp(J_l d) exp(xi)."""
    xi = _as_array(xi, "xi", (6,))
    J = left_jacobian_so3(xi[..., 3:])
    out = np.zeros(xi.shape[:-1] + (6, 6))
    out[..., :3, :3] = J
    out[..., 3:, 3:] = J
    out[..., :3, 3:] = _q_block(xi)
    return out


def right_jacobian(xi) -> np.ndarray:
    """J_r(xi) = J_l(-xi): exp(xi + d) ~= exp(xi) exp(J_r(xi) d)."""
    return left_jacobian(-_as_array(xi, "xi", (6,)))


def inverse_left_jacobian(xi) -> np.ndarray:
    """J_l(xi)^-1 = [[J^-1, -J^-1 Q J^-1], [0, J^-1]] with J = J_l(phi); valid for |phi| < 2 pi."""
    xi = _as_array(xi, "xi", (6,))
    J_inv = inverse_left_jacobian_so3(xi[..., 3:])
    out = np.zeros(xi.shape[:-1] + (6, 6))
    out[..., :3, :3] = J_inv
    out[..., 3:, 3:] = J_inv
    out[..., :3, 3:] = -J_inv @ _q_block(xi) @ J_inv
    return out


def inverse_right_jacobian(xi) -> np.ndarray:
    """J_r(xi)^-1 = J_l(-xi)^-1."""
    return inverse_left_jacobian(-_as_array(xi, "xi", (6,)))


def xi_error(T_hat, T) -> np.ndarray:
    """Registration error xi = log(T_hat^-1 T) (..., 6), [rho; phi]: T = T_hat exp(xi), the
    right perturbation, in the frame T_hat and T map from."""
    return log(_inverse(_as_transform(T_hat, "T_hat")) @ _as_transform(T, "T"))


# ----------------------------------------------------------------------------- quaternions

def quaternion_to_rotation(q) -> np.ndarray:
    """Rotation matrix (..., 3, 3) of the quaternion q = (x, y, z, w) (..., 4), ROS order.
    q is normalised first; a (near) zero quaternion raises ValueError."""
    q = _as_array(q, "q", (4,))
    norm = np.linalg.norm(q, axis=-1)
    if np.any(norm < 1e-12):
        raise ValueError("quaternion has (near) zero norm; cannot be normalised")
    x, y, z, w = np.moveaxis(q / norm[..., None], -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    R[..., 0, 1] = 2.0 * (x * y - z * w)
    R[..., 0, 2] = 2.0 * (x * z + y * w)
    R[..., 1, 0] = 2.0 * (x * y + z * w)
    R[..., 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    R[..., 1, 2] = 2.0 * (y * z - x * w)
    R[..., 2, 0] = 2.0 * (x * z - y * w)
    R[..., 2, 1] = 2.0 * (y * z + x * w)
    R[..., 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return R


def pose_from_quaternion(translation, quaternion_xyzw, what: str = "pose",
                         unit_tolerance: float | None = None) -> np.ndarray:
    """4x4 pose [[R(q), t], [0, 1]] of a translation t (3,) [m] and a quaternion
    q = (x, y, z, w) (ROS order), normalised first, so R is orthonormal to round-off.

    ValueError naming `what` for non-finite numbers, a (near) zero quaternion, or, with
    `unit_tolerance` given, a norm farther than that from 1 (for files, where a non-unit
    quaternion means a broken line rather than a rounded one)."""
    q = np.asarray(quaternion_xyzw, dtype=np.float64).reshape(-1)
    t = np.asarray(translation, dtype=np.float64).reshape(-1)
    if q.shape != (4,) or t.shape != (3,):
        raise ValueError(f"{what}: needs a translation of 3 and a quaternion of 4 numbers, got "
                         f"{t.size} and {q.size}")
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
        raise ValueError(f"{what}: pose contains non-finite numbers")
    norm = float(np.linalg.norm(q))
    if norm < 1e-9 or (unit_tolerance is not None and abs(norm - 1.0) > unit_tolerance):
        raise ValueError(f"{what}: quaternion (x, y, z, w) = {q.tolist()} has norm {norm:.6g}, "
                         "expected a unit quaternion")
    T = np.eye(4)
    T[:3, :3] = quaternion_to_rotation(q / norm)
    T[:3, 3] = t
    return T


def rotation_to_quaternion(R) -> np.ndarray:
    """Unit quaternion (x, y, z, w) (..., 4), ROS order, w >= 0, of the rotation R (..., 3, 3).

    Shepperd's method: of the four expressions 4w^2 = 1 + tr R, 4x^2 = 1 + R00 - R11 - R22, ...
    the largest is square-rooted and the other components are divided by it, so no division
    by a small number happens at any angle."""
    R = _as_rotation(R)
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    s21, d21 = R[..., 2, 1] + R[..., 1, 2], R[..., 2, 1] - R[..., 1, 2]
    s02, d02 = R[..., 0, 2] + R[..., 2, 0], R[..., 0, 2] - R[..., 2, 0]
    s10, d10 = R[..., 1, 0] + R[..., 0, 1], R[..., 1, 0] - R[..., 0, 1]
    # Rows: candidates (x, y, z, w) scaled by 4 * (pivot component).
    candidates = np.stack([
        np.stack([1.0 + r00 - r11 - r22, s10, s02, d21], axis=-1),   # pivot x
        np.stack([s10, 1.0 - r00 + r11 - r22, s21, d02], axis=-1),   # pivot y
        np.stack([s02, s21, 1.0 - r00 - r11 + r22, d10], axis=-1),   # pivot z
        np.stack([d21, d02, d10, 1.0 + r00 + r11 + r22], axis=-1),   # pivot w
    ], axis=-2)
    pivot = np.argmax(np.stack([r00, r11, r22, r00 + r11 + r22], axis=-1), axis=-1)
    q = np.take_along_axis(candidates, pivot[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0.0, -q, q)


# ----------------------------------------------------------------------------- uncertain poses

def cov_right_to_left(T, cov_right) -> np.ndarray:
    """Covariance of the left perturbation (T = exp(xi_l) T_bar) equal to the right one
    (T = T_bar exp(xi_r)): xi_l = Ad(T_bar) xi_r, so cov_l = Ad(T_bar) cov_r Ad(T_bar)^T."""
    A = _adjoint(_as_transform(T, "T"))
    cov = _as_covariance(cov_right, "cov_right")
    return A @ cov @ A.T


def cov_left_to_right(T, cov_left) -> np.ndarray:
    """Inverse of cov_right_to_left: cov_r = Ad(T_bar^-1) cov_l Ad(T_bar^-1)^T."""
    A = _adjoint(_inverse(_as_transform(T, "T")))
    cov = _as_covariance(cov_left, "cov_left")
    return A @ cov @ A.T


# Generators of the bracket: small_adjoint(xi) = sum_i xi_i _AD_GENERATORS[i].
_AD_GENERATORS = np.stack([np.zeros((6, 6))] * 6)
for _i in range(6):
    _AD_GENERATORS[_i] = small_adjoint(np.eye(6)[_i])
del _i


def _expected_ad_ad(cov: np.ndarray) -> np.ndarray:
    """E[ad(x) ad(x)] for x ~ N(0, cov) (Barfoot's <<cov>>): sum_ij cov_ij G_i G_j."""
    weighted = np.tensordot(cov, _AD_GENERATORS, axes=(0, 0))       # [j] = sum_i cov_ij G_i
    return np.matmul(weighted, _AD_GENERATORS).sum(axis=0)


def _expected_ad_cov_ad(cov_x: np.ndarray, cov_y: np.ndarray) -> np.ndarray:
    """E[ad(x) y y^T ad(x)^T] for independent x ~ N(0, cov_x), y ~ N(0, cov_y):
    sum_ij cov_x_ij G_i cov_y G_j^T."""
    weighted = np.tensordot(cov_x, _AD_GENERATORS @ cov_y, axes=(0, 0))  # [j] = sum_i ...
    # sum_j weighted_j G_j^T as one (6, 36) @ (36, 6) product.
    left = weighted.transpose(1, 0, 2).reshape(6, 36)
    right = _AD_GENERATORS.transpose(0, 2, 1).reshape(36, 6)
    return left @ right


def compose_uncertain(T1, cov1, T2, cov2, order: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Compound two independent uncertain poses: (T1 @ T2, cov), right perturbation.

    Inputs: T1 = T1_bar exp(a), a ~ N(0, cov1); T2 = T2_bar exp(b), b ~ N(0, cov2); covariances
    6x6 of [rho; phi] [m, rad]. Output: T1 T2 = (T1_bar T2_bar) exp(xi), xi ~ N(0, cov).

    Derivation (Barfoot and Furgale 2014, IEEE T-RO 30(3), converted from their left
    perturbation to the right one):
        T1_bar exp(a) T2_bar exp(b) = T1_bar T2_bar [T2_bar^-1 exp(a) T2_bar] exp(b)
                                    = T1_bar T2_bar exp(x) exp(y),
        x = Ad(T2_bar^-1) a ~ N(0, Sx = Ad(T2_bar^-1) cov1 Ad(T2_bar^-1)^T),  y = b, Sy = cov2.
    So xi = log(exp(x) exp(y)) = x + y + ad(x) y / 2 + ad(x)^2 y / 12 + ad(y)^2 x / 12 + ...
    (Baker-Campbell-Hausdorff). With x, y independent and zero mean, E[xi xi^T] to 4th order
    in the noise is
        order 2:  Sx + Sy
        order 4:  Sx + Sy + (A_x Sy + Sy A_x^T + A_y Sx + Sx A_y^T) / 12 + B / 4,
        A_x = E[ad(x) ad(x)],  A_y = E[ad(y) ad(y)],  B = E[ad(x) Sy ad(x)^T],
    the same formula as Barfoot and Furgale's eq. for the left case (their <<.>> operators
    are these expectations), only with the roles of the factors placed as above. The
    expectations are evaluated exactly from the generators of ad (no block bookkeeping).
    """
    if order not in (2, 4):
        raise ValueError(f"order must be 2 or 4, got {order!r}")
    T1 = _as_transform(T1, "T1")
    T2 = _as_transform(T2, "T2")
    if T1.shape != (4, 4) or T2.shape != (4, 4):
        raise ValueError(f"T1 and T2 must be single 4x4 poses, got {T1.shape} and {T2.shape}")
    cov1 = _as_covariance(cov1, "cov1")
    cov2 = _as_covariance(cov2, "cov2")
    A = _adjoint(_inverse(T2))
    cov_x = A @ cov1 @ A.T
    cov = cov_x + cov2
    if order == 4:
        A_x = _expected_ad_ad(cov_x)
        A_y = _expected_ad_ad(cov2)
        fourth = (A_x @ cov2 + cov2 @ A_x.T + A_y @ cov_x + cov_x @ A_y.T) / 12.0 \
            + _expected_ad_cov_ad(cov_x, cov2) / 4.0
        cov = cov + fourth
    return T1 @ T2, 0.5 * (cov + cov.T)


def compose_uncertain_chain(poses_and_covs: Sequence[tuple[np.ndarray, np.ndarray]],
                            order: int = 4) -> list[tuple[np.ndarray, np.ndarray]]:
    """Accumulate a trajectory of independent uncertain relative poses.

    poses_and_covs: [(T_01, cov_01), (T_12, cov_12), ...], each T_k-1,k (4, 4) with the
    covariance (6, 6) of its right perturbation. Returns [(T_01, cov_01), (T_02, cov_02), ...]
    of the same length: T_0k = T_01 ... T_k-1,k and the covariance of its right perturbation
    (frame k), compounded step by step with compose_uncertain(order), each step's covariance
    projected onto the positive semidefinite cone (`nearest_psd`), as the odometry does with
    the pose it publishes. An empty input gives [].
    """
    if order not in (2, 4):
        raise ValueError(f"order must be 2 or 4, got {order!r}")
    out: list[tuple[np.ndarray, np.ndarray]] = []
    for k, item in enumerate(poses_and_covs):
        try:
            T, cov = item
        except (TypeError, ValueError) as exc:
            raise ValueError(f"poses_and_covs[{k}] must be a (T, cov) pair") from exc
        if not out:
            T = _as_transform(T, f"poses_and_covs[{k}] T")
            if T.shape != (4, 4):
                raise ValueError(f"poses_and_covs[{k}] T must be 4x4, got {T.shape}")
            out.append((T.copy(), _as_covariance(cov, f"poses_and_covs[{k}] cov")))
            continue
        T_prev, cov_prev = out[-1]
        try:
            T_next, cov_next = compose_uncertain(T_prev, cov_prev, T, cov, order=order)
        except ValueError as exc:
            raise ValueError(f"poses_and_covs[{k}]: {exc}") from exc
        out.append((T_next, nearest_psd(cov_next)))
    return out


def transform_from_xyz_rpy(xyz: Sequence[float], rpy: Sequence[float]) -> np.ndarray:
    """A 4x4 transform from a translation (m) and roll, pitch, yaw (rad), URDF convention:
    `R = Rz(yaw) Ry(pitch) Rx(roll)` (rotations about the fixed X, Y, Z axes, in that order).
    Used for the fixed extrinsic T_base_sensor (parameters base_to_sensor.xyz / .rpy).
    Raises ValueError unless both have 3 finite values."""
    # scipy's Euler conversion, imported here so that the rest of se3 stays numpy-only; it
    # gives the same rotation, to the last bit, as the node has always used.
    from scipy.spatial.transform import Rotation

    xyz = np.asarray(xyz, dtype=float)
    rpy = np.asarray(rpy, dtype=float)
    if xyz.shape != (3,) or rpy.shape != (3,):
        raise ValueError(f"xyz and rpy need 3 values each, got shapes {xyz.shape} and {rpy.shape}")
    if not (np.isfinite(xyz).all() and np.isfinite(rpy).all()):
        raise ValueError(f"xyz {xyz.tolist()} and rpy {rpy.tolist()} must be finite")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
    T[:3, 3] = xyz
    return T
