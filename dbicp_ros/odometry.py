"""ROS-free LiDAR odometry: consecutive-scan ICP with propagated 6x6 covariances.

`LidarOdometry.process` registers each scan (the reading, i+1) to the one before it (the
reference, i) with point-to-plane ICP from a constant-velocity guess, estimates the
covariance of the registration, and compounds the pose, its covariance and the twist.
Bad input, failed or diverged registrations and invalid covariances drop the scan with a
reason (`drop_counts`); time jumps back reset the odometry, and gaps and repeated failures
re-anchor it (thresholds in `OdometryLimits`, node parameters under `limits.`).
Frames (REP 105): odom, base_link, and the sensor at `T_base_sensor`; metres, radians,
seconds; right-perturbation covariances. Conventions, covariance propagation, deskewing
and recovery rules: docs/architecture.md.
"""
from __future__ import annotations

import dataclasses
import time
from collections import Counter, deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from dbicp_ros import se3
from dbicp_ros.covariance.estimate import CovarianceEstimate, ensure_spd
from dbicp_ros.covariance.estimators import CovarianceEstimator
from dbicp_ros.covariance.outcome import (OutcomeFeatures, OutcomeSettings, PriorSpread, failure_covariance,
                                          failure_probability, with_failure)
from dbicp_ros.cpu_affinity import worker_pool
from dbicp_ros.errors import ConfigError, CovarianceInvalid, InputError, RegistrationFailed
from dbicp_ros.parameters import check_fields, parameter
from dbicp_ros.registration import (CroppedScan, ICPConfig, PreparedScan, RegistrationResult, SampledScan, crop_scan,
                                    sample_scan, scan_normals)
from dbicp_ros.registration.deskew import (check_point_times, constant_velocity_twist, deskew_points,
                                           deskew_prepared_scan)
from dbicp_ros.registration.hypotheses import (HypothesisOutcome, HypothesisSettings, RegistrationHistory,
                                               register_with_hypotheses, yaw_turn_bound)

DROP_INVALID_STAMP = "invalid_stamp"
DROP_STAMP_NOT_INCREASING = "stamp_not_increasing"
DROP_NON_FINITE_POINTS = "non_finite_points"
DROP_TOO_FEW_POINTS = "too_few_points"
DROP_PREPROCESS_FAILED = "preprocess_failed"
DROP_REGISTRATION_FAILED = "registration_failed"
DROP_REGISTRATION_DIVERGED = "registration_diverged"
DROP_COVARIANCE_INVALID = "covariance_invalid"
DROP_MISSING_POINT_TIMES = "missing_point_times"  # deskewing, but the scan has no per-point times
DROP_INVALID_POINT_TIMES = "invalid_point_times"  # deskewing, times not finite or far off the stamp
DROP_REASONS = (DROP_INVALID_STAMP, DROP_STAMP_NOT_INCREASING, DROP_NON_FINITE_POINTS,
                DROP_TOO_FEW_POINTS, DROP_MISSING_POINT_TIMES, DROP_INVALID_POINT_TIMES,
                DROP_PREPROCESS_FAILED, DROP_REGISTRATION_FAILED,
                DROP_REGISTRATION_DIVERGED, DROP_COVARIANCE_INVALID)
# What an update publishes: ICP's registration, or the constant-velocity prior's motion when
# every hypothesis diverged (with the failure covariance).
PUBLISHED_REGISTRATION = "registration"
PUBLISHED_PRIOR = "prior"
# Drops after which the recovery rule (module docstring) may re-anchor on the newest scan.
_REGISTRATION_DROPS = (DROP_REGISTRATION_FAILED, DROP_REGISTRATION_DIVERGED)


@dataclass(frozen=True)
class OdometryLimits:
    """Thresholds of the recovery rules (module docstring), the `limits` section of the
    configuration (ROS parameters `limits.<field>`; unit, meaning and bounds are each field's
    metadata, dbicp_ros.parameters). Invalid values raise ConfigError naming the parameter."""

    PARAMETER_PREFIX: ClassVar[str] = "limits."

    time_jump_back_s: float = parameter(
        0.5, "s", "A stamp this much earlier than the reference scan's (a looping bag, a "
        "restarted driver) resets the odometry: new odom origin, fresh motion model; smaller "
        "steps back and duplicates are dropped (stamp_not_increasing).",
        minimum=0.0, minimum_exclusive=True)
    gap_periods: float = parameter(
        3.0, "", "Pairs of scans more than this many input periods apart (the median spacing of "
        "the last pairs) are gaps: registered from the last motion unscaled (no velocity "
        "extrapolation), re-anchored on the newer scan when that fails.", minimum=1.0)
    max_gap_s: float = parameter(
        float("inf"), "s", "Pairs of scans farther apart are gaps too, whatever the input period.",
        minimum=0.0, minimum_exclusive=True, allow_inf=True)
    min_fitness: float = parameter(
        0.2, "", "Registrations that match a smaller fraction of the reading diverged "
        "(registration_diverged); 0 disables the check.", minimum=0.0)
    max_inlier_rmse: float = parameter(
        0.5, "m", "Registrations with a larger point-to-plane inlier RMSE diverged.",
        minimum=0.0, minimum_exclusive=True, allow_inf=True)
    max_speed: float = parameter(
        40.0, "m/s", "Registrations whose base motion is faster diverged.",
        minimum=0.0, minimum_exclusive=True, allow_inf=True)
    max_angular_speed: float = parameter(
        4.0, "rad/s", "Registrations whose base rotation is faster diverged.",
        minimum=0.0, minimum_exclusive=True, allow_inf=True)
    reject_unconverged: bool = parameter(
        True, "", "Registrations that ran to icp.max_iterations without meeting the "
        "convergence tolerances diverged.")

    def __post_init__(self) -> None:
        check_fields(self)
        if self.min_fitness >= 1.0:
            raise ConfigError(f"parameter limits.min_fitness must be < 1, got {self.min_fitness}")

    def divergence(self, result: RegistrationResult, T_rel_base: np.ndarray, dt: float,
                   max_iterations: int) -> str | None:
        """Why the registration `result` (base motion `T_rel_base` over `dt` s) diverged,
        or None when it passes every limit."""
        speed = float(np.linalg.norm(T_rel_base[:3, 3])) / dt
        angular_speed = float(np.linalg.norm(se3.log_so3(T_rel_base[:3, :3]))) / dt
        if result.fitness < self.min_fitness:
            return f"fitness {result.fitness:.3f} < min_fitness {self.min_fitness}"
        if result.inlier_rmse > self.max_inlier_rmse:
            return f"inlier RMSE {result.inlier_rmse:.3f} m > max_inlier_rmse {self.max_inlier_rmse} m"
        if speed > self.max_speed:
            return f"speed {speed:.2f} m/s > max_speed {self.max_speed} m/s"
        if angular_speed > self.max_angular_speed:
            return (f"angular speed {angular_speed:.3f} rad/s > max_angular_speed "
                    f"{self.max_angular_speed} rad/s")
        if self.reject_unconverged and result.iteration_limit_reached:
            return f"not converged after icp.max_iterations = {max_iterations} iterations"
        return None


@dataclass(frozen=True)
class OdometryUpdate:
    """The result of one registered scan (stamp seconds; poses 4x4; covariances 6x6 of the
    right perturbation [rho; phi] in m and rad; twist [v; w] in m/s and rad/s).

    Attributes:
        stamp, dt: stamp of the reading scan and time since the reference scan (s).
        T_rel_sensor, cov_rel_sensor: the published motion (scan i+1 -> scan i, sensor frame):
            T_hat (with mean correction T_hat exp(mean), while result.T_hat stays ICP's; the
            prior's motion when `published` is "prior") and the covariance of xi (frame of
            scan i+1): the estimator's, grown by the failure model (`failure_probability`
            times `cov_failure`, covariance.outcome.with_failure).
        T_rel_base, cov_rel_base: the same motion of base_link (base i+1 -> base i).
        T_odom_base, cov_odom_base: accumulated pose of base_link in odom, covariance of
            its right perturbation (base frame).
        twist, cov_twist: body velocity in base_link (child frame) and its covariance
            ((m/s)^2, (rad/s)^2).
        covariance: the estimator's full output for this registration (sensor frame), as
            the estimator gave it.
        result: the RegistrationResult kept (T_init holds the initial guess it started from).
        hypothesis: how it was found (registration.hypotheses.HypothesisOutcome).
        published, failure_probability, cov_failure: "registration" or "prior", the failure
            model's probability (1 for the prior) and the failure covariance (None when the
            outcome model is off).
        prior_spread: the variances (6,) of the constant-velocity prior's recent errors, m^2
            and rad^2, that the failure covariance grew from, before its factors and floor:
            zeros before any registration was accepted, None with the outcome model off.
            `dbicp fit-outcome` fits the factors on them.
        timings_ms: wall time per stage, milliseconds: preprocess (crop and sampling),
            reference_wait (waiting for the reference's normals, deferred from the scan
            before: about 0 when a core was free), registration, covariance, integration,
            normals (this scan's own, computed in line: only with `defer_normals` off),
            total (all of these).
    """

    stamp: float
    dt: float
    T_rel_sensor: np.ndarray
    cov_rel_sensor: np.ndarray
    T_rel_base: np.ndarray
    cov_rel_base: np.ndarray
    T_odom_base: np.ndarray
    cov_odom_base: np.ndarray
    twist: np.ndarray
    cov_twist: np.ndarray
    covariance: CovarianceEstimate
    result: RegistrationResult
    timings_ms: dict[str, float] = field(default_factory=dict)
    hypothesis: HypothesisOutcome | None = None
    published: str = PUBLISHED_REGISTRATION
    failure_probability: float = 0.0
    cov_failure: np.ndarray | None = None
    prior_spread: np.ndarray | None = None


class ScanDropped(Exception):
    """Internal: a scan is dropped for `reason` (one of DROP_REASONS)."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def constant_velocity_guess(T_rel_prev: np.ndarray | None, dt_prev: float | None,
                            dt: float, max_gap_s: float = np.inf) -> np.ndarray:
    """Initial guess for the next relative motion: `exp((dt / dt_prev) log(T_rel_prev))`,
    identity when there is no previous motion, and `T_rel_prev` unscaled when either pair
    spans more than `max_gap_s` seconds (no velocity extrapolation over a gap)."""
    if T_rel_prev is None or dt_prev is None:
        return np.eye(4)
    if dt > max_gap_s or dt_prev > max_gap_s:
        return np.array(T_rel_prev, dtype=float)
    return se3.exp((dt / dt_prev) * se3.log(T_rel_prev))


def mean_corrected_transform(T_hat: np.ndarray, mean_xi: np.ndarray) -> np.ndarray:
    """`T_hat exp(mean_xi^)`: the registration corrected by the predicted mean of its error
    xi = log(T_hat^-1 T)^vee ([rho; phi], m and rad, right perturbation)."""
    mean_xi = np.asarray(mean_xi, dtype=float)
    if mean_xi.shape != (6,) or not np.isfinite(mean_xi).all():
        raise ValueError(f"mean of xi must be 6 finite numbers, got {mean_xi.tolist()}")
    return np.asarray(T_hat, dtype=float) @ se3.exp(mean_xi)


def twist_from_motion(T_rel_base: np.ndarray, cov_rel_base: np.ndarray,
                      dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Body twist [v; w] (m/s, rad/s, frame of the later pose) that moves by `T_rel_base`
    in `dt` seconds, and its covariance `J_r^-1 cov J_r^-T / dt^2` (right perturbation)."""
    if not dt > 0.0:
        raise ValueError(f"dt must be > 0 seconds, got {dt}")
    xi_motion = se3.log(T_rel_base)
    J_r_inv = se3.inverse_right_jacobian(xi_motion)
    return xi_motion / dt, J_r_inv @ cov_rel_base @ J_r_inv.T / dt ** 2


class LidarOdometry:
    """Scan-to-scan LiDAR odometry with covariance propagation (see the module docstring).

    Args:
        icp_config: ICP settings (ICPConfig); its seed seeds the point sampling.
        covariance_estimator: a CovarianceEstimator (dbicp_ros.covariance.estimators),
            `estimator(result) -> CovarianceEstimate` with `source`, `predicts_mean` and
            `mean_correction`.
        T_base_sensor: fixed extrinsic, 4x4, maps sensor points into base_link.
        order: compounding order of the pose covariance, 2 or 4 (Barfoot and Furgale 2014).
        min_points: scans with fewer points (after non-finite check) are dropped.
        mean_correction: replace T_hat by `T_hat exp(estimate.mean)` (module docstring);
            needs an estimator with `predicts_mean` True and the same `mean_correction`.
        limits: thresholds of the recovery rules (OdometryLimits; defaults when None).
        hypotheses: when a suspect registration is tried again from other initial guesses
            (registration.hypotheses.HypothesisSettings; defaults when None).
        outcome: the failure model that grows the published covariance, and the prior's
            motion published when every hypothesis diverged (covariance.outcome.
            OutcomeSettings; defaults when None; disabled: diverged pairs are dropped).
        deskew: deskew every scan with its per-point times before sampling (module
            docstring); `process` then needs `point_times`.
        defer_normals: compute a scan's normals (the k-d tree of its full cropped cloud,
            k-NN, eigenvectors: the largest preprocessing cost) on a worker thread once
            its update is returned, i.e. while the caller publishes it and waits for the
            next scan, instead of in line before returning (False). A reading registers
            with all its samples (ICP reads only the reference's normals), so its normals
            are needed only when it becomes the reference: the next scan waits for them
            if they are not done ("reference_wait"). Not for a scan whose crop and tree
            were built ahead (`crop_ahead`, the replay's reader thread): the queries left
            take a few milliseconds, less than handing them to a thread that shares the
            cores with the reader. The outputs are the same either way
            (test/unit/core/test_deferred_normals.py).

    Counters (lifetime, they survive `reset`): `hypothesis_counts` (registrations kept, by
    the hypothesis that won), `suspect_pairs` (registrations tried again), `drop_counts` by reason, `resets` (time
    jumps back), `reanchors` (failed registrations that moved the reference on, and
    scans whose normals failed after their registration, which cannot be a reference: those
    also in `lost_references`, `last_reanchor_detail` saying why).

    Invalid arguments raise ConfigError.
    """

    def __init__(self, icp_config: ICPConfig, covariance_estimator: CovarianceEstimator,
                 T_base_sensor: np.ndarray | None = None, order: int = 4, min_points: int = 100,
                 mean_correction: bool = False, limits: OdometryLimits | None = None,
                 deskew: bool = False, defer_normals: bool = True, hypotheses: HypothesisSettings | None = None,
                 outcome: OutcomeSettings | None = None):
        limits = OdometryLimits() if limits is None else limits
        if not isinstance(limits, OdometryLimits):
            raise ConfigError(f"limits must be an OdometryLimits, got {type(limits).__name__}")
        T_base_sensor = np.eye(4) if T_base_sensor is None else T_base_sensor
        if np.shape(T_base_sensor) != (4, 4):
            raise ConfigError(f"T_base_sensor must be a finite 4x4 matrix, got shape {np.shape(T_base_sensor)}")
        try:
            T_base_sensor = se3.check_transform(T_base_sensor, "T_base_sensor")
        except ValueError as error:
            raise ConfigError(str(error)) from None
        if order not in (2, 4):
            raise ConfigError(f"compounding order must be 2 or 4, got {order}")
        if int(min_points) < 1:
            raise ConfigError(f"min_points must be >= 1, got {min_points}")
        if mean_correction and not covariance_estimator.predicts_mean:
            raise ConfigError("mean_correction needs a covariance estimator that predicts the mean of xi "
                              f"(the learned model); {covariance_estimator.source} does not")
        if covariance_estimator.predicts_mean and bool(mean_correction) != bool(covariance_estimator.mean_correction):
            raise ConfigError(f"mean_correction is {'on' if mean_correction else 'off'} here but "
                              f"{'off' if mean_correction else 'on'} in the {covariance_estimator.source} "
                              "estimator, whose covariance calibration must match it; pass the same "
                              "mean_correction to both")
        self.config = icp_config
        self.estimate_covariance = covariance_estimator
        self.T_base_sensor = T_base_sensor
        self.order = int(order)
        self.min_points = int(min_points)
        self.mean_correction = bool(mean_correction)
        self.limits = limits
        self.deskew = bool(deskew)
        self.defer_normals = bool(defer_normals)
        self._normals_worker: ThreadPoolExecutor | None = None
        self._Ad_base_sensor = se3.adjoint(T_base_sensor)
        # base_link's z axis in the sensor frame: what the yaw sweep turns about.
        self._up_sensor = T_base_sensor[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        self.drop_counts: Counter[str] = Counter()
        self.last_drop_reason: str | None = None
        self.last_drop_detail: str | None = None
        self.resets = 0
        self.reanchors = 0
        self.last_reset_detail: str | None = None
        self.last_reanchor_detail: str | None = None
        self.lost_references = 0
        self.hypotheses = HypothesisSettings() if hypotheses is None else hypotheses
        if not isinstance(self.hypotheses, HypothesisSettings):
            raise ConfigError(f"hypotheses must be a HypothesisSettings, got {type(hypotheses).__name__}")
        self.hypothesis_counts: Counter[str] = Counter()
        self.suspect_pairs = 0
        self._history = RegistrationHistory(self.hypotheses.history)
        self.outcome = OutcomeSettings() if outcome is None else outcome
        if not isinstance(self.outcome, OutcomeSettings):
            raise ConfigError(f"outcome must be an OutcomeSettings, got {type(outcome).__name__}")
        self._spread = PriorSpread(self.outcome.spread_history)
        self.prior_published = 0
        self.last_prior_detail: str | None = None
        # Spacing (s) of the last pairs: the input period the gap rule measures against.
        self._recent_dt: deque[float] = deque(maxlen=10)
        self.reset()

    def reset(self) -> None:
        """Forget the reference scan, the motion model and the pose: the next scan starts a
        new odom frame. Drop counters are lifetime diagnostics and survive a reset."""
        self._rng = np.random.default_rng(self.config.seed)
        # The reference scan, or the Future of its normals while they are computed.
        self._reference: PreparedScan | Future | None = None
        self._reference_stamp: float | None = None
        self._T_rel_prev: np.ndarray | None = None
        self._dt_prev: float | None = None
        self._failed_since_reference = 0
        self.T_odom_base = np.eye(4)
        self.cov_odom_base = np.zeros((6, 6))

    @property
    def dropped_total(self) -> int:
        """Number of scans dropped since construction."""
        return int(sum(self.drop_counts.values()))

    def crop_ahead(self, points: np.ndarray) -> CroppedScan | None:
        """The range crop and the neighbour tree of a scan (N, 3) that `process` will be
        given next, computed now: it reads only the ICP settings, so it may run on another
        thread while `process` registers the scan before (the replay does). Returns None
        when the crop fails (process meets the same failure and drops the scan). Pass the
        result as `process(ahead.points, ..., ahead=ahead)`."""
        try:
            return crop_scan(points, self.config, build_tree=True)
        except (ValueError, RegistrationFailed):
            return None

    def process(self, points: np.ndarray, stamp: float,
                point_times: np.ndarray | None = None, ahead: CroppedScan | None = None) -> OdometryUpdate | None:
        """Register a scan (N, 3) in the sensor frame, stamped `stamp` seconds, to the
        previous one. `point_times` (N,): seconds of each point from `stamp`, needed when
        deskewing (a scan without them is dropped as missing_point_times) and refused
        otherwise. `ahead`: `crop_ahead(points)` of this very array, used when the cloud
        to prepare is that array (not when deskewing moved it): the same result, its crop
        and tree already built. Returns None for the first scan and for a dropped scan (then
        `last_drop_reason` says why); raises ValueError for a wrong array shape or point
        times without deskewing, and lets any error other than RegistrationFailed /
        CovarianceInvalid (a bug) propagate."""
        points = np.asarray(points, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be an (N, 3) array, got shape {points.shape}")
        if point_times is not None and not self.deskew:
            raise ValueError("point_times given but deskewing is off (LidarOdometry(deskew=True))")
        self.last_drop_reason = self.last_drop_detail = None
        try:
            return self._process(points, float(stamp), point_times, ahead)
        except ScanDropped as drop:
            self.drop_counts[drop.reason] += 1
            self.last_drop_reason, self.last_drop_detail = drop.reason, drop.detail
            return None

    def _process(self, points: np.ndarray, stamp: float, point_times: np.ndarray | None,
                 ahead: CroppedScan | None) -> OdometryUpdate | None:
        timer = _StageTimer()
        dt = self._check_input(points, stamp)
        times = None
        if self.deskew:
            points, times = self._deskewed(points, point_times)
            timer.lap("deskew")
        cropped = ahead if isinstance(ahead, CroppedScan) and ahead.points is points else None
        if cropped is None:
            cropped = _dropping(RegistrationFailed, DROP_PREPROCESS_FAILED, crop_scan, points, self.config)
        sampled = sample_scan(cropped, self.config, self._rng)
        timer.lap("preprocess")
        reference = self.reference_scan()
        timer.lap("reference_wait")
        if reference is None:
            self._set_reference(sampled, times, None, stamp, timer)
            return None
        max_gap_s = self.gap_threshold_s()
        self._recent_dt.append(dt)
        T_init = constant_velocity_guess(self._T_rel_prev, self._dt_prev, dt, max_gap_s)
        self._announce_pair(sampled.points, reference.points, T_init)
        spread = self._spread.variances()  # the prior's recent errors, before this pair
        try:
            hypothesis = _dropping(RegistrationFailed, DROP_REGISTRATION_FAILED, register_with_hypotheses,
                                   sampled, reference, T_init, self.config, self.hypotheses, self._history,
                                   lambda candidate: self._divergence(candidate, dt) is None,
                                   self._up_sensor,
                                   yaw_turn_bound(spread[3:], len(self._spread), self.hypotheses,
                                                  self.limits.max_angular_speed * dt))
            result = hypothesis.result
            divergence = self._divergence(result, dt)
            if divergence is not None and not self.outcome.enabled:
                raise ScanDropped(DROP_REGISTRATION_DIVERGED, divergence)
        except ScanDropped:
            self._after_failed_registration(sampled, times, stamp, dt, max_gap_s, timer)
            raise
        self.hypothesis_counts[hypothesis.chosen] += 1
        self.suspect_pairs += int(hypothesis.suspect)
        timer.lap("registration")
        estimate = _dropping(CovarianceInvalid, DROP_COVARIANCE_INVALID, self.estimate_covariance, result)
        timer.lap("covariance")
        published, probability, cov_failure = self._assess(hypothesis, divergence, spread)
        update = _dropping(CovarianceInvalid, DROP_COVARIANCE_INVALID, self._integrate, result, estimate,
                           stamp, dt, T_init if published == PUBLISHED_PRIOR else None, probability, cov_failure)
        timer.lap("integration")
        self._commit(sampled, times, update, timer)
        if published == PUBLISHED_REGISTRATION:
            self._history.add(result)
            if probability < 0.5:
                self._spread.add(T_init, update.T_rel_sensor)
        return dataclasses.replace(update, timings_ms=timer.finish(), hypothesis=hypothesis, published=published,
                                   failure_probability=probability, cov_failure=cov_failure,
                                   prior_spread=None if cov_failure is None else spread)

    def _assess(self, hypothesis: HypothesisOutcome, divergence: str | None,
                spread_variances: np.ndarray) -> tuple[str, float, np.ndarray | None]:
        """(what is published, the probability that the registration failed, the failure
        covariance grown from `spread_variances`): the registration with the failure model's
        probability, or, when every hypothesis diverged, the prior's motion with probability 1
        (counted in `prior_published`, `last_prior_detail` saying why)."""
        if not self.outcome.enabled:
            return PUBLISHED_REGISTRATION, 0.0, None
        cov_failure = failure_covariance(spread_variances, self.outcome)
        if divergence is not None:
            self.prior_published += 1
            self.last_prior_detail = divergence
            return PUBLISHED_PRIOR, 1.0, cov_failure
        features = OutcomeFeatures(hypothesis.fitness_ratio, hypothesis.rmse_ratio,
                                   hypothesis.disagreement_m / self.config.max_correspondence_distance)
        return PUBLISHED_REGISTRATION, failure_probability(features, self.outcome), cov_failure

    def close(self) -> None:
        """Finish the work still running on worker threads and stop them: the last scan's
        deferred normals (kept: a later `process` still finds them) and the covariance
        estimator's own workers (its `close`, when it has one). Call it before the process
        tears its runtimes down (the node: before destroying itself), so that no worker is
        inside native code then. Idempotent; `process` works after it (a pool is started
        again when needed)."""
        if self._normals_worker is not None:
            self._normals_worker.shutdown(wait=True)
            self._normals_worker = None
        close_estimator = getattr(self.estimate_covariance, "close", None)
        if close_estimator is not None:
            close_estimator()

    def reference_scan(self) -> PreparedScan | None:
        """The reference scan with its normals, waiting for them if they are still being
        computed (`defer_normals`); None when there is none, or when its normals failed
        (it cannot be a reference: the scan being processed becomes it, counted in
        `reanchors`, the pose held over that pair as for a re-anchoring)."""
        if isinstance(self._reference, Future):
            try:
                self._reference = self._reference.result()
            except RegistrationFailed as error:
                self._lose_reference(str(error))
        return self._reference

    def _lose_reference(self, detail: str) -> None:
        self._reference = None
        self.reanchors += 1
        self.lost_references += 1
        self.last_reanchor_detail = f"the reference scan's normals failed: {detail}"

    def _announce_pair(self, reading_points: np.ndarray, reference_points: np.ndarray,
                       T_init: np.ndarray) -> None:
        """Let the covariance estimator start its work while ICP runs: on the pair and the
        initial guess (a learned model that reads the pair through T_init predicts beside
        ICP), or on the reading alone (the learned model's grouping)."""
        prepare_pair = getattr(self.estimate_covariance, "prepare_pair", None)
        if prepare_pair is not None:
            prepare_pair(reading_points, reference_points, T_init)
            return
        prepare_reading = getattr(self.estimate_covariance, "prepare_reading", None)
        if prepare_reading is not None:
            prepare_reading(reading_points)

    def _deskewed(self, points: np.ndarray, point_times: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        """The scan moved into the frame of its stamp under the last motion's twist, and None;
        before any motion is known, the scan as it is and its times (it is deskewed once
        registered, `_commit`)."""
        if point_times is None:
            raise ScanDropped(DROP_MISSING_POINT_TIMES, "deskewing is on but the scan has no per-point times")
        times = _dropping(InputError, DROP_INVALID_POINT_TIMES, check_point_times, point_times, len(points))
        twist = constant_velocity_twist(self._T_rel_prev, self._dt_prev)
        return (points, times) if twist is None else (deskew_points(points, times, twist), None)

    def _divergence(self, result: RegistrationResult, dt: float) -> str | None:
        T_rel_base = self.T_base_sensor @ result.T_hat @ se3.inverse(self.T_base_sensor)
        return self.limits.divergence(result, T_rel_base, dt, self.config.max_iterations)

    def gap_threshold_s(self) -> float:
        """Seconds beyond which a pair is a gap: limits.gap_periods times the median spacing
        of the last pairs (the measured input period), at most limits.max_gap_s; before any
        pair, limits.max_gap_s."""
        if not self._recent_dt:
            return self.limits.max_gap_s
        return min(self.limits.max_gap_s, self.limits.gap_periods * float(np.median(self._recent_dt)))

    def _after_failed_registration(self, sampled: SampledScan, times: np.ndarray | None, stamp: float,
                                   dt: float, max_gap_s: float, timer: _StageTimer) -> None:
        """The re-anchoring rule (module docstring): keep the reference once, unless the
        pair spans a gap or the previous registration against it failed too."""
        self._failed_since_reference += 1
        if dt > max_gap_s or self._failed_since_reference > 1:
            self._set_reference(sampled, times, None, stamp, timer)
            self.reanchors += 1

    def _check_input(self, points: np.ndarray, stamp: float) -> float | None:
        if not np.isfinite(stamp):
            raise ScanDropped(DROP_INVALID_STAMP, f"stamp {stamp} is not finite")
        dt = None
        if self._reference_stamp is not None:
            dt = stamp - self._reference_stamp
            if dt < -self.limits.time_jump_back_s:
                self.last_reset_detail = (f"stamp {stamp:.9f} s is {-dt:.3f} s before the reference "
                                          f"scan's (limits.time_jump_back_s {self.limits.time_jump_back_s} s)")
                self.reset()
                self.resets += 1
                dt = None
            elif not dt > 0.0:
                raise ScanDropped(DROP_STAMP_NOT_INCREASING,
                                  f"stamp {stamp:.9f} s is not after the reference scan's "
                                  f"{self._reference_stamp:.9f} s")
        if not np.isfinite(points).all():  # (the flat check; the per-point count only for the message)
            finite = np.isfinite(points).all(axis=1)
            raise ScanDropped(DROP_NON_FINITE_POINTS,
                              f"{int((~finite).sum())} of {len(points)} points are not finite")
        if len(points) < self.min_points:
            raise ScanDropped(DROP_TOO_FEW_POINTS, f"{len(points)} points, need at least {self.min_points}")
        return dt

    def _integrate(self, result: RegistrationResult, estimate: CovarianceEstimate, stamp: float, dt: float,
                   T_published: np.ndarray | None = None, failure_probability: float = 0.0,
                   cov_failure: np.ndarray | None = None) -> OdometryUpdate:
        """The update of a registration: its motion (`T_published` instead when the prior's
        motion is published) with the estimate's covariance grown by the failure model
        (covariance.outcome.with_failure), compounded into the pose and the twist."""
        T_bs, Ad_bs = self.T_base_sensor, self._Ad_base_sensor
        T_rel_sensor = result.T_hat if T_published is None else np.asarray(T_published, dtype=float)
        if self.mean_correction and T_published is None:
            if estimate.mean is None:
                raise CovarianceInvalid("mean_correction is on but the covariance estimate has no mean")
            T_rel_sensor = mean_corrected_transform(result.T_hat, estimate.mean)
        cov_rel_sensor = ensure_spd(estimate.cov, "registration covariance")  # the estimator's own
        if cov_failure is not None and failure_probability > 0.0:
            cov_rel_sensor = with_failure(cov_rel_sensor, failure_probability, cov_failure)
        T_rel_base = T_bs @ T_rel_sensor @ se3.inverse(T_bs)
        cov_rel_base = ensure_spd(Ad_bs @ cov_rel_sensor @ Ad_bs.T, "base-frame registration covariance")
        T_odom_base, cov_odom_base = se3.compose_uncertain(self.T_odom_base, self.cov_odom_base,
                                                           T_rel_base, cov_rel_base, order=self.order)
        twist, cov_twist = twist_from_motion(T_rel_base, cov_rel_base, dt)
        return OdometryUpdate(
            stamp=stamp, dt=dt,
            T_rel_sensor=T_rel_sensor, cov_rel_sensor=cov_rel_sensor,
            T_rel_base=T_rel_base, cov_rel_base=cov_rel_base,
            T_odom_base=T_odom_base, cov_odom_base=ensure_spd(se3.nearest_psd(cov_odom_base), "pose covariance"),
            twist=twist, cov_twist=ensure_spd(cov_twist, "twist covariance"),
            covariance=estimate, result=result)

    def _set_reference(self, sampled: SampledScan, times: np.ndarray | None, twist: np.ndarray | None,
                       stamp: float, timer: _StageTimer) -> None:
        """The scan becomes the reference: its normals (`reference_normals`) computed on the
        worker thread (`defer_normals`, unless its tree was built ahead) or here, timed as
        "normals"."""
        self._reference_stamp = stamp
        self._failed_since_reference = 0
        if self.defer_normals and sampled.cropped.tree is None:
            if self._normals_worker is None:
                self._normals_worker = worker_pool("dbicp-normals")
            self._reference = self._normals_worker.submit(reference_normals, sampled, self.config, times, twist)
            return
        try:
            self._reference = reference_normals(sampled, self.config, times, twist)
        except RegistrationFailed as error:
            self._lose_reference(str(error))
        timer.lap("normals")

    def _commit(self, sampled: SampledScan, times: np.ndarray | None, update: OdometryUpdate,
                timer: _StageTimer) -> None:
        # A scan registered before any motion was known (times given) is deskewed with this one.
        twist = None if times is None else constant_velocity_twist(update.T_rel_sensor, update.dt)
        self._set_reference(sampled, times, twist, update.stamp, timer)
        self._T_rel_prev, self._dt_prev = update.T_rel_sensor, update.dt
        self.T_odom_base, self.cov_odom_base = update.T_odom_base, update.cov_odom_base


def reference_normals(sampled: SampledScan, config: ICPConfig, times: np.ndarray | None = None,
                      twist: np.ndarray | None = None) -> PreparedScan:
    """What a scan needs to be the reference: the normals at its samples
    (registration.scan_normals; samples with degenerate neighbourhoods dropped), deskewed
    afterwards under `twist` with its per-point `times` when both are given
    (deskew_prepared_scan). No random draw and no shared state: it runs on the worker
    thread. Raises RegistrationFailed when too few samples have a normal."""
    scan = scan_normals(sampled, config)
    if times is not None and twist is not None:
        scan = deskew_prepared_scan(scan, times, twist)
    return scan


def _dropping(error_type: type[Exception], reason: str, function, *args):
    """`function(*args)`, with an `error_type` turned into a drop for `reason`; any other
    error propagates."""
    try:
        return function(*args)
    except error_type as error:
        raise ScanDropped(reason, str(error)) from error


class _StageTimer:
    """Wall-clock laps in milliseconds."""

    def __init__(self):
        self._start = self._last = time.perf_counter()
        self.laps_ms: dict[str, float] = {}

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.laps_ms[stage] = 1e3 * (now - self._last)
        self._last = now

    def finish(self) -> dict[str, float]:
        self.laps_ms["total"] = 1e3 * (time.perf_counter() - self._start)
        return dict(self.laps_ms)
