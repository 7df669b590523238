"""The ICP chain of dbicp_ros: `prepare_scan` once per scan, `register` per pair.

Paper setup (Deep Bayesian ICP, after Landry et al. 2019): range crop, 2048 random points,
normals from the nearest points of the full cropped cloud (`normal_neighbours`: the paper's
10, the default 30), point-to-plane Gauss-Newton ICP of the reading (scan i+1) to the
reference (scan i). The node prepares each scan once and uses it as the reading now and as
the reference at the next scan. `T_hat` maps reading points into the reference frame; the
registration error is xi = log(T_hat^-1 T)^vee = [rho; phi], a right perturbation in the
reading frame, metres and radians. ICP stops on converged tolerances, max_iterations or a
limit cycle. Derivation and stopping rules: docs/architecture.md.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from dbicp_ros import se3
from dbicp_ros.errors import RegistrationFailed
from dbicp_ros.registration import preprocess
from dbicp_ros.registration.config import ICPConfig

# Gauss-Newton steps ignore the directions whose information is below this fraction of the
# largest eigenvalue of J^T J (numerically unconstrained: a corridor's axis).
STEP_RCOND = 1e-12
# Correspondence queries reach this multiple of max_correspondence_distance, so that points
# without a match need no new query until they have moved by the difference.
SEARCH_SLACK = 1.5
# Tolerance on |normal| = 1 when a PreparedScan is checked.
UNIT_TOL = 1e-6


@dataclass(frozen=True, eq=False)
class PreparedScan:
    """A scan ready for ICP, sensor frame, metres.

    Attributes:
        points: (M, 3) the sampled points.
        normals: (M, 3) unit normals at the samples, from the normal_neighbours nearest
            points of the full cropped cloud, oriented towards the sensor origin.
        indices: (M,) indices of the samples in the input cloud of `prepare_scan`.
        num_cropped: points left by the range crop (the cloud the normals come from);
            M < num_samples tells that the scan had fewer points than asked for (or that
            samples with degenerate neighbourhoods were dropped).
    """

    points: np.ndarray
    normals: np.ndarray
    indices: np.ndarray
    num_cropped: int

    def __post_init__(self) -> None:
        points = np.asarray(self.points, dtype=np.float64)
        normals = np.asarray(self.normals, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"PreparedScan.points must have shape (M, 3), got {points.shape}")
        if normals.shape != points.shape:
            raise ValueError(f"PreparedScan.normals must have the shape of points {points.shape}, "
                             f"got {normals.shape}")
        if not (np.isfinite(points).all() and np.isfinite(normals).all()):
            raise ValueError("PreparedScan points or normals are not finite")
        if len(normals) and np.abs(np.einsum("ij,ij->i", normals, normals) - 1.0).max() > UNIT_TOL:
            raise ValueError("PreparedScan.normals must be unit vectors")
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "normals", normals)
        object.__setattr__(self, "indices", np.asarray(self.indices, dtype=np.int64).reshape(-1))

    def __len__(self) -> int:
        return len(self.points)


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """Result of `register`. Frames: reading = scan i+1, reference = scan i; metres.

    Attributes:
        T_hat: (4, 4) maps reading points into the reference frame.
        T_init: (4, 4) the initial guess ICP started from.
        fitness: fraction of the reading points matched within max_correspondence_distance
            at T_hat [-] (after a fine pass too: what ranking, gates and the failure model read).
        inlier_rmse: sqrt(mean r^2) of those matches' point-to-plane residuals at T_hat [m].
        num_iterations: Gauss-Newton iterations done, of both passes with a fine pass [-].
        converged: the tolerances were met before max_iterations (in the pass that gave T_hat).
        iteration_limit_reached: the pass that gave T_hat ran to max_iterations without
            meeting the tolerances (what limits.reject_unconverged rejects).
        reading_points: (M, 3) the reading's samples (reading frame), exactly as the
            network reads them.
        reference_points: (K, 3) the reference's samples (reference frame).
        reading_inliers: (C, 3) matched reading points at T_hat, reading frame (p).
        reference_inliers: (C, 3) their reference matches, reference frame (q).
        reference_inlier_normals: (C, 3) unit normals at q, reference frame (n).
        information: (6, 6) Gauss-Newton information J^T J of the residuals
            r = n . (T_hat exp(xi) p - q) w.r.t. xi = [rho; phi] at 0 [1, m; m, m^2].
        residual_variance: sum r^2 / (C - 6) [m^2].
    """

    T_hat: np.ndarray
    T_init: np.ndarray
    fitness: float
    inlier_rmse: float
    num_iterations: int
    converged: bool
    iteration_limit_reached: bool
    reading_points: np.ndarray
    reference_points: np.ndarray
    reading_inliers: np.ndarray
    reference_inliers: np.ndarray
    reference_inlier_normals: np.ndarray
    information: np.ndarray
    residual_variance: float

    @property
    def num_correspondences(self) -> int:
        return len(self.reading_inliers)


@dataclass(frozen=True, eq=False)
class CroppedScan:
    """A scan after the range crop, before sampling (sensor frame, metres).

    Attributes:
        points: (N, 3) float64, the cloud given to `crop_scan` (finite).
        kept: (K,) indices of the points within [min_range, max_range] m, in order.
        cloud: (K, 3) float64 contiguous, points[kept]: what is sampled and what the
            normals' neighbours come from.
        tree: the NeighbourTree of `cloud` when built ahead (`crop_scan(build_tree=True)`),
            else None (the normals build it).
    """

    points: np.ndarray
    kept: np.ndarray
    cloud: np.ndarray
    tree: preprocess.NeighbourTree | None = None


@dataclass(frozen=True, eq=False)
class SampledScan:
    """A cropped scan and its random samples, before their normals: all that ICP needs of a
    READING (`register` reads the reading's points only; the reference's normals are the
    point-to-plane normals). Attributes: cropped (CroppedScan), samples (M,) indices into
    cropped.cloud, sorted; points (M, 3) float64, cropped.cloud[samples]."""

    cropped: CroppedScan
    samples: np.ndarray
    points: np.ndarray

    def __len__(self) -> int:
        return len(self.points)


def prepare_scan(points_full: np.ndarray, config: ICPConfig, rng: np.random.Generator | int,
                 timings: dict | None = None) -> PreparedScan:
    """Crop, sample and estimate normals of one scan (sensor frame, metres):
    `scan_normals(sample_scan(crop_scan(points_full, config), config, rng), config)`.

    points_full: (N, 3) finite points. rng: the generator of the random sampling (an int
    seeds a new one). timings: if given, receives the wall time of the stages "crop",
    "sample" and "normals" in milliseconds. Raises ValueError for a malformed or non-finite
    cloud (the caller's checks), RegistrationFailed for fewer than normal_neighbours points
    left by the crop or fewer than min_correspondences samples with a normal."""
    clock = _StageClock(timings)
    cropped = crop_scan(points_full, config)
    rng = _generator(rng)
    clock.lap("crop")
    sampled = sample_scan(cropped, config, rng)
    clock.lap("sample")
    scan = scan_normals(sampled, config)
    clock.lap("normals")
    return scan


def crop_and_sample(points_full: np.ndarray, config: ICPConfig, rng: np.random.Generator | int) -> SampledScan:
    """`sample_scan(crop_scan(points_full, config), config, rng)`: a scan as a READING
    registers (all its samples; `register` reads no normal of the reading), with the same
    random draw as `prepare_scan`. Raises as crop_scan does."""
    return sample_scan(crop_scan(points_full, config), config, rng)


def crop_scan(points_full: np.ndarray, config: ICPConfig, build_tree: bool = False) -> CroppedScan:
    """The range crop of one scan (N, 3) [m], sensor frame; with `build_tree` also the
    NeighbourTree of the cropped cloud (what the normals search; no random choice involved).
    Raises ValueError for a malformed or non-finite cloud, RegistrationFailed for fewer than
    normal_neighbours points in [min_range, max_range]."""
    points = np.asarray(points_full, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points_full must have shape (N, 3), got {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError(f"points_full has {int((~np.isfinite(points).all(axis=1)).sum())} "
                         f"non-finite points")
    kept = preprocess.crop_indices(points, config.min_range, config.max_range)
    if len(kept) < config.normal_neighbours:
        raise RegistrationFailed(f"{len(kept)} of {len(points)} points lie in the range "
                         f"[{config.min_range}, {config.max_range}] m, fewer than "
                         f"normal_neighbours={config.normal_neighbours}")
    cloud = np.ascontiguousarray(points.take(kept, axis=0))
    return CroppedScan(points, kept, cloud, preprocess.NeighbourTree(cloud) if build_tree else None)


def sample_scan(cropped: CroppedScan, config: ICPConfig, rng: np.random.Generator | int) -> SampledScan:
    """`config.num_samples` random points of the cropped cloud (all of them when it has no
    more), drawn with `rng` (the only random choice of the chain)."""
    samples = preprocess.sample_indices(len(cropped.cloud), config.num_samples, _generator(rng))
    return SampledScan(cropped, samples, cropped.cloud[samples])


def scan_normals(sampled: SampledScan, config: ICPConfig) -> PreparedScan:
    """The normals at the samples from their normal_neighbours nearest points of the full
    cropped cloud, oriented towards the sensor origin; a sample whose neighbourhood is
    degenerate (preprocess.DEGENERATE_NEIGHBOURHOOD, or fewer than 3 neighbours within
    normal_max_radius) is dropped. Raises RegistrationFailed for fewer than
    min_correspondences samples left. No random choice and no shared state: it may run on a
    worker thread (pykdtree and numpy release the GIL) while ICP runs on `sampled`."""
    cloud, samples = sampled.cropped.cloud, sampled.samples
    neighbours, valid = preprocess.neighbourhoods(cloud, samples, config.normal_neighbours,
                                                  config.normal_max_radius, sampled.cropped.tree)
    normals, ok = preprocess.normals_from_neighbourhoods(cloud[neighbours],
                                                         None if valid.all() else valid)
    sample_points = sampled.points
    if not ok.all():
        samples, normals, sample_points = samples[ok], normals[ok], cloud[samples[ok]]
    if len(samples) < config.min_correspondences:
        raise RegistrationFailed(f"only {len(samples)} samples have a normal, fewer than "
                         f"min_correspondences={config.min_correspondences}")
    normals = preprocess.orient_towards_origin(sample_points, normals)
    return PreparedScan(sample_points, normals, sampled.cropped.kept[samples], len(cloud))


def register(reading: PreparedScan | SampledScan, reference: PreparedScan, T_init: np.ndarray,
             config: ICPConfig) -> RegistrationResult:
    """Point-to-plane ICP of `reading` (scan i+1) to `reference` (scan i) from `T_init`.

    Of the reading only its points are read (the residuals use the reference's normals), so
    a SampledScan, whose normals are still being computed, registers exactly as the
    PreparedScan of the same points. With `fine_correspondence_distance` set (> 0 and below
    max_correspondence_distance) a second pass refines T_hat matching only within it: the
    result's correspondences, information and residual variance are the fine pass's, its
    fitness and inlier RMSE those at max_correspondence_distance at the refined T_hat (so
    that every registration is judged alike), its num_iterations those of both passes; a
    fine pass with too few correspondences leaves the first pass's result. With
    fine_kernel_scale > 0 a robust pass refines the fine pass's result (`_robust_refinement`).

    Returns the RegistrationResult at T_hat (final correspondences, information, residual
    variance). Raises ValueError when a scan is not a PreparedScan or T_init is not a finite
    rigid transform (the caller's bugs); RegistrationFailed when a scan has fewer points
    than min_correspondences, an iteration has fewer than min_correspondences matches, or
    the estimate stops being finite."""
    if not isinstance(reading, (PreparedScan, SampledScan)):
        raise ValueError(f"reading must be a PreparedScan or SampledScan, got {type(reading).__name__}")
    if not isinstance(reference, PreparedScan):
        raise ValueError(f"reference must be a PreparedScan, got {type(reference).__name__}")
    for name, scan in (("reading", reading), ("reference", reference)):
        if len(scan) < config.min_correspondences:
            raise RegistrationFailed(f"{name} has {len(scan)} points, fewer than "
                             f"min_correspondences={config.min_correspondences}")
    T_init = _rigid(T_init)
    tree = cKDTree(reference.points)  # one k-d tree of the reference for every pass
    result = _register_pass(reading, reference, T_init, config, tree)
    fine = config.fine_correspondence_distance
    if 0.0 < fine < config.max_correspondence_distance:
        fine_config = dataclasses.replace(config, max_correspondence_distance=fine, fine_correspondence_distance=0.0)
        try:
            refined = _register_pass(reading, reference, result.T_hat, fine_config, tree)
        except RegistrationFailed:
            # Too few correspondences within the fine distance: the main pass's result stands.
            return result
        if config.fine_kernel_scale > 0.0:
            refined = _robust_refinement(reading, reference, refined, fine_config, tree, config)
        # The statistics at the main distance, where every registration is judged alike.
        main_distance = _NearestReference(reference.points, config.max_correspondence_distance, tree)
        judged = _match(reading, reference, main_distance, refined.T_hat, config,
                        result.num_iterations + refined.num_iterations)
        result = dataclasses.replace(refined, T_init=T_init, fitness=judged.fitness, inlier_rmse=judged.rmse,
                                     num_iterations=result.num_iterations + refined.num_iterations)
    return result


def _robust_refinement(reading: PreparedScan | SampledScan, reference: PreparedScan, refined: RegistrationResult,
                       fine_config: ICPConfig, tree: cKDTree, config: ICPConfig) -> RegistrationResult:
    """The fine pass's result `refined`, refined again with the Geman-McClure kernel of
    config.fine_kernel_scale; kept only within config.fine_kernel_max_change of `refined`
    (m, rad), else `refined` stands, as it does when the robust pass fails. Its iterations
    are added to the fine pass's."""
    try:
        robust = _register_pass(reading, reference, refined.T_hat, fine_config, tree, config.fine_kernel_scale)
    except RegistrationFailed:
        return refined
    change = se3.log(se3.inverse(refined.T_hat) @ robust.T_hat)
    max_translation, max_rotation = config.fine_kernel_max_change
    if np.linalg.norm(change[:3]) > max_translation or np.linalg.norm(change[3:]) > max_rotation:
        return dataclasses.replace(refined, num_iterations=refined.num_iterations + robust.num_iterations)
    return dataclasses.replace(robust, T_init=refined.T_init,
                               num_iterations=refined.num_iterations + robust.num_iterations)


def _register_pass(reading: PreparedScan | SampledScan, reference: PreparedScan, T_init: np.ndarray,
                   config: ICPConfig, tree: cKDTree, kernel_scale: float = 0.0) -> RegistrationResult:
    """One run of Gauss-Newton point-to-plane ICP from T_init (a rigid (4, 4)) at
    config.max_correspondence_distance (see `register`); `tree` holds reference.points;
    kernel_scale > 0 (m) weighs each step's residuals (`robust_weights`)."""
    nearest = _NearestReference(reference.points, config.max_correspondence_distance, tree)
    T_hat = T_init.copy()
    match = _match(reading, reference, nearest, T_hat, config, 0)
    history = [(T_hat, match)]
    first_seen = {_pairs_key(match): 0}
    converged = False
    iteration = 0
    while iteration < config.max_iterations and not converged:
        iteration += 1
        T_hat = T_hat @ se3.exp(_gauss_newton_step(match, kernel_scale))
        if not np.isfinite(T_hat).all():
            raise RegistrationFailed(f"ICP diverged: T_hat is not finite after iteration {iteration}")
        previous, match = match, _match(reading, reference, nearest, T_hat, config, iteration)
        history.append((T_hat, match))
        converged = (_small_change(match.fitness, previous.fitness, config.relative_fitness)
                     and _small_change(match.rmse, previous.rmse, config.relative_rmse))
        key = _pairs_key(match)
        start = first_seen.setdefault(key, iteration)
        if not converged and start < iteration and not _same_pairs(match, previous) \
                and _same_pairs(match, history[start][1]):
            # A limit cycle: these correspondences recur after others; keep its best state.
            T_hat, match = min(history[start:], key=lambda state: state[1].rmse)
            break
    count = len(match.residuals)
    information = match.jacobian.T @ match.jacobian
    residual_variance = float(match.residuals @ match.residuals) / (count - 6)
    if not (np.isfinite(information).all() and np.isfinite(residual_variance)):
        raise RegistrationFailed("ICP information or residual variance is not finite")
    return RegistrationResult(
        T_hat=T_hat, T_init=T_init, fitness=match.fitness, inlier_rmse=match.rmse,
        num_iterations=iteration, converged=converged,
        iteration_limit_reached=not converged and iteration >= config.max_iterations,
        reading_points=reading.points, reference_points=reference.points,
        reading_inliers=reading.points[match.reading_index],
        reference_inliers=reference.points[match.reference_index],
        reference_inlier_normals=reference.normals[match.reference_index],
        information=0.5 * (information + information.T), residual_variance=residual_variance)


def point_to_plane_jacobian(T_hat: np.ndarray, reading_inliers: np.ndarray,
                            reference_normals: np.ndarray) -> np.ndarray:
    """Rows J_k = n_k^T R_hat [I, -hat(p_k)] = [m_k, p_k x m_k], m_k = R_hat^T n_k (C, 6):
    d r_k / d xi of r_k = n_k . (T_hat exp(xi) p_k - q_k) at xi = 0."""
    m = reference_normals @ T_hat[:3, :3]
    return np.concatenate([m, np.cross(reading_inliers, m)], axis=1)


def point_to_plane_residuals(T_hat: np.ndarray, reading_inliers: np.ndarray,
                             reference_inliers: np.ndarray, reference_normals: np.ndarray) -> np.ndarray:
    """r_k = n_k . (T_hat p_k - q_k) (C,) [m]."""
    moved = reading_inliers @ T_hat[:3, :3].T + T_hat[:3, 3]
    return np.einsum("ij,ij->i", reference_normals, moved - reference_inliers)


@dataclass(frozen=True, eq=False)
class _Match:
    """Correspondences at one T_hat with their residuals and Jacobian rows."""

    reading_index: np.ndarray
    reference_index: np.ndarray
    residuals: np.ndarray
    jacobian: np.ndarray
    fitness: float
    rmse: float


class _NearestReference:
    """Nearest reference sample of each moved reading point, exactly as a fresh k-d tree
    query would give it, re-querying only the points whose match the motion since their
    last query could have changed.

    A query (k = 2, out to SEARCH_SLACK x max_correspondence_distance) gives a point's
    nearest sample at d1 and a lower bound d2 on the distance of every other sample. Moved
    by s since then, the point is still nearest to the same sample while d1 + 2 s < d2 (the
    triangle inequality); a point with no sample within the search radius R still has none
    within max_correspondence_distance while R - s >= max_correspondence_distance. Near
    convergence the points move by microns and almost no query is repeated."""

    def __init__(self, reference_points: np.ndarray, max_distance: float, tree: cKDTree | None = None) -> None:
        self.tree = cKDTree(reference_points) if tree is None else tree
        self.reference_points = reference_points
        self.max_distance = max_distance
        self.search_radius = SEARCH_SLACK * max_distance
        self.queried_at: np.ndarray | None = None
        self.nearest = self.first = self.others = None

    def match(self, moved: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(reading indices, their reference indices) of the points whose nearest sample is
        closer than max_distance."""
        if self.queried_at is None:
            count = len(moved)
            self.queried_at = np.empty_like(moved)
            self.nearest = np.empty(count, dtype=np.int64)
            self.first, self.others = np.empty(count), np.empty(count)
            stale = np.arange(count)
        else:
            shift = np.sqrt(np.einsum("ij,ij->i", moved - self.queried_at, moved - self.queried_at))
            found = np.isfinite(self.first)
            stale = np.flatnonzero(np.where(found, self.first + 2.0 * shift >= self.others,
                                            self.search_radius - shift < self.max_distance))
        if len(stale):
            distances, nearest = self.tree.query(moved[stale], k=2, distance_upper_bound=self.search_radius)
            self.queried_at[stale] = moved[stale]
            self.nearest[stale] = nearest[:, 0]
            self.first[stale] = distances[:, 0]
            self.others[stale] = np.minimum(distances[:, 1], self.search_radius)
        found = np.flatnonzero(np.isfinite(self.first))
        offsets = moved[found] - self.reference_points[self.nearest[found]]
        close = np.einsum("ij,ij->i", offsets, offsets) < self.max_distance * self.max_distance
        reading_index = found[close]
        return reading_index, self.nearest[reading_index]


def _match(reading: PreparedScan, reference: PreparedScan, nearest: _NearestReference,
           T_hat: np.ndarray, config: ICPConfig, iteration: int) -> _Match:
    moved = reading.points @ T_hat[:3, :3].T + T_hat[:3, 3]
    reading_index, reference_index = nearest.match(moved)
    if len(reading_index) < config.min_correspondences:
        raise RegistrationFailed(f"ICP found {len(reading_index)} correspondences closer than "
                         f"{config.max_correspondence_distance} m at iteration {iteration}, fewer "
                         f"than min_correspondences={config.min_correspondences}")
    normals = reference.normals[reference_index]
    inliers = reading.points[reading_index]
    residuals = point_to_plane_residuals(T_hat, inliers, reference.points[reference_index], normals)
    jacobian = point_to_plane_jacobian(T_hat, inliers, normals)
    return _Match(reading_index, reference_index, residuals, jacobian,
                  fitness=len(reading_index) / len(reading),
                  rmse=float(np.sqrt(residuals @ residuals / len(residuals))))


def _gauss_newton_step(match: _Match, kernel_scale: float = 0.0) -> np.ndarray:
    """delta minimising sum w_k (r_k + J_k delta)^2, by the pseudo-inverse of J^T W J
    (STEP_RCOND); w_k = 1 (least squares) or, with kernel_scale k > 0 (m), the Geman-McClure
    weights `robust_weights(r, k)`."""
    J, r = match.jacobian, match.residuals
    if kernel_scale > 0.0:
        weights = robust_weights(r, kernel_scale)
        information, gradient = (J * weights[:, None]).T @ J, J.T @ (weights * r)
    else:
        information, gradient = J.T @ J, J.T @ r
    eigenvalues, eigenvectors = np.linalg.eigh(information)
    keep = eigenvalues > STEP_RCOND * eigenvalues[-1]
    projected = eigenvectors[:, keep].T @ gradient
    return -(eigenvectors[:, keep] @ (projected / eigenvalues[keep]))


def robust_weights(residuals: np.ndarray, kernel_scale: float) -> np.ndarray:
    """IRLS weights (C,) of point-to-plane residuals (m): (k^2 / (k^2 + r^2))^2 of the
    Geman-McClure kernel rho(r) = r^2 / 2 / (1 + r^2 / k^2) with scale k = kernel_scale (m);
    ones when kernel_scale is 0 (least squares)."""
    residuals = np.asarray(residuals, dtype=float)
    if kernel_scale <= 0.0:
        return np.ones_like(residuals)
    k2 = float(kernel_scale) ** 2
    return np.square(k2 / (k2 + np.square(residuals)))


def _pairs_key(match: _Match) -> int:
    return hash((match.reading_index.tobytes(), match.reference_index.tobytes()))


def _same_pairs(a: _Match, b: _Match) -> bool:
    return (np.array_equal(a.reading_index, b.reading_index)
            and np.array_equal(a.reference_index, b.reference_index))


def _small_change(new: float, old: float, tolerance: float) -> bool:
    return abs(new - old) <= tolerance * abs(old)


def _rigid(T_init) -> np.ndarray:
    try:
        T = np.array(T_init, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"T_init must be a 4x4 numeric array: {error}") from error
    if T.shape != (4, 4):
        raise ValueError(f"T_init must have shape (4, 4), got {T.shape}")
    try:
        se3.inverse(T)
    except ValueError as error:
        raise ValueError(f"T_init is not a rigid transform: {error}") from error
    return T


class _StageClock:
    """Writes the milliseconds since the previous lap into `timings[stage]` (if any)."""

    def __init__(self, timings: dict | None) -> None:
        self.timings = timings
        self.last = time.perf_counter()

    def lap(self, stage: str) -> None:
        if self.timings is not None:
            now = time.perf_counter()
            self.timings[stage] = 1e3 * (now - self.last)
            self.last = now


def _generator(rng) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        return np.random.default_rng(int(rng))
    raise ValueError(f"rng must be a numpy.random.Generator or an integer seed, got {type(rng).__name__}")
