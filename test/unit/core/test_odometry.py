"""The ROS-free odometry core and the covariance estimator interface (no DDS).

A sensor mounted on a moving base with a non-trivial extrinsic drives through a simulated
street (dbicp_ros.sim, Ouster OS1-64, ~58k points a scan); the odometry must follow the
known base motion, use the constant-velocity prior, and drop and count bad input without
losing its state.
"""
from __future__ import annotations

import numpy as np
import pytest

from dbicp_ros import se3
from dbicp_ros.covariance.estimate import CovarianceEstimate, ensure_spd
from dbicp_ros.covariance.estimators import make_covariance_estimator
from dbicp_ros.odometry import (DROP_COVARIANCE_INVALID, DROP_INVALID_STAMP, DROP_NON_FINITE_POINTS,
                                DROP_PREPROCESS_FAILED, DROP_REGISTRATION_FAILED,
                                DROP_STAMP_NOT_INCREASING, DROP_TOO_FEW_POINTS, LidarOdometry,
                                constant_velocity_guess)
from dbicp_ros.registration import ICPConfig

T_BASE_SENSOR = se3.transform_from_xyz_rpy((0.4, -0.1, 1.73), (0.0, 0.02, 0.15))
NUM_SCANS = 12
# Scan-to-scan ICP with 2048 samples on this drive (about 5 m in 11 registrations): each
# registration is off by at most 2 cm and 0.14 degree, the accumulated pose by at most 9 cm
# and 0.47 degree (measured); the tolerances leave 1.4x to 2x on top.
STEP_POSITION_TOLERANCE_M = 0.04
STEP_ROTATION_TOLERANCE_RAD = np.deg2rad(0.25)
DRIFT_ROTATION_TOLERANCE_RAD = np.deg2rad(0.8)


def pose_tolerance(distance_m: float) -> float:
    """Accumulated position tolerance: 3 cm plus 2% of the distance driven."""
    return 0.03 + 0.02 * distance_m


@pytest.fixture(scope="module")
def drive():
    """(stamps (n,), scans [(N, 3)] sensor frame, T_odom_base true (n, 4, 4))."""
    from dbicp_ros.sim import SENSORS, make_trajectory, make_world, simulate_scan

    world = make_world("street", seed=5, length=120.0)
    rng = np.random.default_rng(5)
    trajectory = make_trajectory(world, NUM_SCANS, rng, speed_range=(3.0, 6.0), start_time=50.0)
    scans = [simulate_scan(world, SENSORS["os1_64"], T, rng) for T in trajectory.poses]
    T_world_base = trajectory.poses @ se3.inverse(T_BASE_SENSOR)
    return trajectory.stamps, scans, se3.inverse(T_world_base[0]) @ T_world_base


def make_odometry(source: str = "hessian", **kwargs) -> LidarOdometry:
    return LidarOdometry(ICPConfig(), make_covariance_estimator(source), T_BASE_SENSOR, **kwargs)


def assert_spd(cov: np.ndarray) -> None:
    np.testing.assert_array_equal(cov, cov.T)
    np.linalg.cholesky(cov)


def test_pose_follows_the_ground_truth(drive):
    stamps, scans, T_true = drive
    odometry = make_odometry()
    assert odometry.process(scans[0], stamps[0]) is None  # the first scan is the reference
    distance = 0.0
    for k in range(1, NUM_SCANS):
        update = odometry.process(scans[k], stamps[k])
        assert update is not None, odometry.last_drop_detail
        T_rel_true = se3.inverse(T_true[k - 1]) @ T_true[k]
        distance += np.linalg.norm(T_rel_true[:3, 3])
        step_error = se3.inverse(T_rel_true) @ update.T_rel_base
        assert np.linalg.norm(step_error[:3, 3]) < STEP_POSITION_TOLERANCE_M, k
        assert np.linalg.norm(se3.log_so3(step_error[:3, :3])) < STEP_ROTATION_TOLERANCE_RAD, k
        error = se3.inverse(T_true[k]) @ update.T_odom_base
        assert np.linalg.norm(error[:3, 3]) < pose_tolerance(distance), (k, error[:3, 3])
        assert np.linalg.norm(se3.log_so3(error[:3, :3])) < DRIFT_ROTATION_TOLERANCE_RAD, k
        # Extrinsic: base motion and covariance are the sensor ones moved by T_bs and Ad(T_bs).
        np.testing.assert_allclose(update.T_rel_base,
                                   T_BASE_SENSOR @ update.T_rel_sensor @ se3.inverse(T_BASE_SENSOR),
                                   atol=1e-12)
        Ad = se3.adjoint(T_BASE_SENSOR)
        np.testing.assert_allclose(update.cov_rel_base, Ad @ update.cov_rel_sensor @ Ad.T, rtol=1e-9,
                                   atol=1e-18)
        for cov in (update.cov_rel_sensor, update.cov_rel_base, update.cov_odom_base, update.cov_twist):
            assert_spd(cov)
        assert update.dt == pytest.approx(stamps[k] - stamps[k - 1])
        assert set(update.timings_ms) == {"preprocess", "reference_wait", "registration", "covariance",
                                          "integration", "total"}
    assert distance > 3.0
    assert odometry.dropped_total == 0


def test_pose_covariance_accumulates_by_compounding(drive):
    stamps, scans, _ = drive
    odometry = make_odometry(order=2)
    odometry.process(scans[0], stamps[0])
    first = odometry.process(scans[1], stamps[1])
    # odom is the base pose at the first scan: the first pose is the first motion.
    np.testing.assert_allclose(first.T_odom_base, first.T_rel_base, atol=1e-12)
    np.testing.assert_allclose(first.cov_odom_base, first.cov_rel_base, rtol=1e-9, atol=1e-18)
    second = odometry.process(scans[2], stamps[2])
    T_expected, cov_expected = se3.compose_uncertain(first.T_odom_base, first.cov_odom_base,
                                                     second.T_rel_base, second.cov_rel_base, order=2)
    np.testing.assert_allclose(second.T_odom_base, T_expected, atol=1e-12)
    np.testing.assert_allclose(second.cov_odom_base, cov_expected, rtol=1e-9, atol=1e-18)
    assert np.trace(second.cov_odom_base) > np.trace(first.cov_odom_base)


def test_twist_is_the_body_velocity_of_the_base(drive):
    stamps, scans, T_true = drive
    odometry = make_odometry()
    odometry.process(scans[0], stamps[0])
    update = odometry.process(scans[1], stamps[1])
    dt = stamps[1] - stamps[0]
    twist_true = se3.log(se3.inverse(T_true[0]) @ T_true[1]) / dt
    np.testing.assert_allclose(update.twist[:3], twist_true[:3], atol=STEP_POSITION_TOLERANCE_M / dt)
    np.testing.assert_allclose(update.twist[3:], twist_true[3:], atol=STEP_ROTATION_TOLERANCE_RAD / dt)
    J_inv = se3.inverse_right_jacobian(se3.log(update.T_rel_base))
    np.testing.assert_allclose(update.cov_twist, J_inv @ update.cov_rel_base @ J_inv.T / dt ** 2, rtol=1e-9)


def test_constant_velocity_prior_scales_with_the_time_ratio(drive):
    stamps, scans, _ = drive
    odometry = make_odometry()
    odometry.process(scans[0], stamps[0])
    first = odometry.process(scans[1], stamps[1])
    np.testing.assert_allclose(first.result.T_init, np.eye(4))  # no motion known yet
    # Skip scan 2: dt doubles, so the guess is the last motion applied twice.
    after_gap = odometry.process(scans[3], stamps[3])
    ratio = (stamps[3] - stamps[1]) / (stamps[1] - stamps[0])
    expected = se3.exp(ratio * se3.log(first.T_rel_sensor))
    np.testing.assert_allclose(after_gap.result.T_init, expected, atol=1e-12)
    np.testing.assert_allclose(constant_velocity_guess(first.T_rel_sensor, 0.1, 0.2),
                               first.T_rel_sensor @ first.T_rel_sensor, atol=1e-9)
    np.testing.assert_allclose(constant_velocity_guess(None, None, 0.1), np.eye(4))


def test_bad_scans_are_dropped_counted_and_the_reference_kept(drive):
    stamps, scans, T_true = drive
    odometry = make_odometry()
    odometry.process(scans[0], stamps[0])
    nan_scan = scans[1].copy()
    nan_scan[5] = np.nan
    bad = [
        (scans[1], stamps[0], DROP_STAMP_NOT_INCREASING),
        (scans[1], stamps[0] - 0.3, DROP_STAMP_NOT_INCREASING),  # below limits.time_jump_back_s
        (scans[1], float("nan"), DROP_INVALID_STAMP),
        (nan_scan, stamps[1], DROP_NON_FINITE_POINTS),
        (np.zeros((0, 3)), stamps[1], DROP_TOO_FEW_POINTS),
        (scans[1][:50], stamps[1], DROP_TOO_FEW_POINTS),
        (np.full((200, 3), 150.0), stamps[1], DROP_PREPROCESS_FAILED),  # all beyond max_range
        (scans[1] + np.array([0.0, 0.0, 60.0]), stamps[1], DROP_REGISTRATION_FAILED),  # no overlap
    ]
    for points, stamp, reason in bad:
        assert odometry.process(points, stamp) is None
        assert odometry.last_drop_reason == reason, (reason, odometry.last_drop_detail)
        assert odometry.last_drop_detail
    assert odometry.drop_counts == {DROP_STAMP_NOT_INCREASING: 2, DROP_INVALID_STAMP: 1,
                                    DROP_NON_FINITE_POINTS: 1, DROP_TOO_FEW_POINTS: 2,
                                    DROP_PREPROCESS_FAILED: 1, DROP_REGISTRATION_FAILED: 1}
    assert odometry.dropped_total == 8
    np.testing.assert_array_equal(odometry.T_odom_base, np.eye(4))  # state untouched
    # The reference is still scan 0: scan 2 registers across the gap and follows the truth.
    update = odometry.process(scans[2], stamps[2])
    assert update is not None and odometry.last_drop_reason is None
    assert update.dt == pytest.approx(stamps[2] - stamps[0])
    error = se3.inverse(T_true[2]) @ update.T_odom_base
    assert np.linalg.norm(error[:3, 3]) < STEP_POSITION_TOLERANCE_M
    with pytest.raises(ValueError, match="shape"):
        odometry.process(np.zeros((10, 2)), stamps[3])


def test_a_non_spd_covariance_is_dropped_never_returned(drive):
    stamps, scans, _ = drive
    calls = []

    class Indefinite:  # a CovarianceEstimator that skips the estimate check
        source, predicts_mean, mean_correction = "indefinite", False, False

        def __call__(self, result):
            calls.append(result)
            return CovarianceEstimate(np.diag([1e-4, 1e-4, 1e-4, 1e-6, 1e-6, -1e-6]))

    odometry = LidarOdometry(ICPConfig(), Indefinite(), T_BASE_SENSOR)
    odometry.process(scans[0], stamps[0])
    assert odometry.process(scans[1], stamps[1]) is None
    assert odometry.last_drop_reason == DROP_COVARIANCE_INVALID and len(calls) == 1
    np.testing.assert_array_equal(odometry.cov_odom_base, np.zeros((6, 6)))


def test_reset_starts_a_new_odom_frame(drive):
    stamps, scans, _ = drive
    odometry = make_odometry()
    odometry.process(scans[0], stamps[0])
    odometry.process(scans[1], stamps[1])
    odometry.process(scans[0], stamps[0])  # stamp going back: dropped
    odometry.reset()
    np.testing.assert_array_equal(odometry.T_odom_base, np.eye(4))
    assert odometry.process(scans[0], stamps[0]) is None and odometry.last_drop_reason is None
    update = odometry.process(scans[1], stamps[1])
    np.testing.assert_allclose(update.T_odom_base, update.T_rel_base, atol=1e-12)
    np.testing.assert_allclose(update.result.T_init, np.eye(4))
    assert odometry.drop_counts[DROP_STAMP_NOT_INCREASING] == 1  # counters survive a reset


def test_constructor_validates_its_arguments():
    estimator = make_covariance_estimator("hessian")
    with pytest.raises(ValueError, match="order"):
        LidarOdometry(ICPConfig(), estimator, order=3)
    with pytest.raises(ValueError, match="T_base_sensor"):
        LidarOdometry(ICPConfig(), estimator, T_base_sensor=np.eye(3))
    with pytest.raises(ValueError, match="orthonormal"):
        LidarOdometry(ICPConfig(), estimator, T_base_sensor=np.diag([2.0, 1.0, 1.0, 1.0]))


# ----------------------------------------------------------------------------- estimators

def test_estimators_give_spd_covariances_of_each_source(drive):
    from dbicp_ros.covariance import analytic
    from dbicp_ros.registration import prepare_scan, register

    stamps, scans, _ = drive
    config = ICPConfig()
    reference = prepare_scan(scans[0], config, np.random.default_rng(0))
    reading = prepare_scan(scans[1], config, np.random.default_rng(1))
    result = register(reading, reference, np.eye(4), config)
    std = np.array([0.1, 0.1, 0.1, 0.01, 0.01, 0.01])
    expected = {
        "hessian": analytic.hessian_covariance(result),
        "censi": analytic.censi_covariance(result, 0.03),
        "constant": np.diag(std ** 2),
    }
    params = {"hessian": {}, "censi": {"sensor_noise_std": 0.03}, "constant": {"std": std}}
    for source, cov in expected.items():
        estimate = make_covariance_estimator(source, **params[source])(result)
        assert isinstance(estimate, CovarianceEstimate)
        np.testing.assert_allclose(estimate.cov, cov, rtol=1e-12, atol=0)
        assert_spd(estimate.cov)
        assert estimate.cov_aleatoric is None and estimate.mean is None


def test_estimator_factory_rejects_bad_sources_and_parameters():
    with pytest.raises(ValueError, match="covariance_source 'model' needs"):
        make_covariance_estimator("model", model_path="x.pt", mc_samples=10)
    with pytest.raises(ValueError, match="unknown covariance source"):
        make_covariance_estimator("guess")
    with pytest.raises(ValueError, match="sensor_noise_std"):
        make_covariance_estimator("censi")
    with pytest.raises(ValueError, match="> 0"):
        make_covariance_estimator("censi", sensor_noise_std=0.0)
    with pytest.raises(ValueError, match="6 values"):
        make_covariance_estimator("constant", std=[0.1] * 5)
    with pytest.raises(ValueError, match="no parameter"):
        make_covariance_estimator("hessian", std=[0.1] * 6)


def test_ensure_spd_rejects_what_cannot_be_published():
    good = np.diag([1e-4, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6])
    np.testing.assert_array_equal(ensure_spd(good), good)
    nearly = good.copy()
    nearly[0, 1] = 1e-20  # round-off asymmetry is symmetrised away
    assert np.array_equal(ensure_spd(nearly), ensure_spd(nearly).T)
    asymmetric = good.copy()
    asymmetric[0, 1] = 1e-5
    singular = good.copy()
    singular[5, 5] = 0.0
    nan = good.copy()
    nan[2, 2] = np.nan
    for cov, message in ((asymmetric, "symmetric"), (singular, "positive definite"),
                         (nan, "non-finite"), (np.zeros((6, 6)), "zero"), (np.eye(5), "6x6")):
        with pytest.raises(ValueError, match=message):
            ensure_spd(cov)


def test_a_bug_in_an_estimator_propagates_instead_of_becoming_a_drop(drive):
    """Only RegistrationFailed and CovarianceInvalid are drops: a plain ValueError or
    TypeError (a programming error) leaves LidarOdometry.process."""
    from dbicp_ros.errors import CovarianceInvalid

    stamps, scans, _ = drive

    class Raising:
        source, predicts_mean, mean_correction = "raising", False, False

        def __init__(self, error):
            self.error = error

        def __call__(self, result):
            raise self.error

    for error in (ValueError("a bug"), TypeError("another bug")):
        odometry = LidarOdometry(ICPConfig(), Raising(error), T_BASE_SENSOR)
        odometry.process(scans[0], stamps[0])
        with pytest.raises(type(error), match="bug"):
            odometry.process(scans[1], stamps[1])
        assert odometry.dropped_total == 0
    odometry = LidarOdometry(ICPConfig(), Raising(CovarianceInvalid("no covariance")), T_BASE_SENSOR)
    odometry.process(scans[0], stamps[0])
    assert odometry.process(scans[1], stamps[1]) is None
    assert odometry.drop_counts == {DROP_COVARIANCE_INVALID: 1}


def test_registration_failures_are_typed(drive):
    from dbicp_ros.errors import RegistrationFailed
    from dbicp_ros.registration import prepare_scan, register

    stamps, scans, _ = drive
    config = ICPConfig()
    with pytest.raises(RegistrationFailed, match="normal_neighbours"):
        prepare_scan(np.full((200, 3), 0.1), config, 0)  # every point closer than min_range
    reference = prepare_scan(scans[0], config, 0)
    far = prepare_scan(scans[1] + np.array([50.0, 0.0, 0.0]), config, 1)
    with pytest.raises(RegistrationFailed, match="correspondences"):
        register(far, reference, np.eye(4), config)
    with pytest.raises(ValueError, match="rigid") as raised:  # a caller's bug, not a failed pair
        register(far, reference, np.diag([2.0, 1.0, 1.0, 1.0]), config)
    assert not isinstance(raised.value, RegistrationFailed)


# ----------------------------------------------------------------------------- recovery

def test_a_jump_back_in_time_resets_the_odometry_and_it_carries_on(drive):
    """A bag replayed in a loop: after the last scan the stamps restart at the first; the
    odometry starts a new odom frame there instead of dropping every later scan."""
    stamps, scans, T_true = drive
    odometry = make_odometry()
    first_pass = [odometry.process(scans[k], stamps[k]) for k in range(NUM_SCANS)]
    assert all(u is not None for u in first_pass[1:])
    assert odometry.process(scans[0], stamps[0]) is None  # jump back: reset, new reference
    assert odometry.resets == 1 and "before the reference" in odometry.last_reset_detail
    assert odometry.last_drop_reason is None and odometry.dropped_total == 0
    np.testing.assert_array_equal(odometry.T_odom_base, np.eye(4))
    second_pass = [odometry.process(scans[k], stamps[k]) for k in range(1, NUM_SCANS)]
    assert all(u is not None for u in second_pass), odometry.drop_counts
    np.testing.assert_allclose(second_pass[-1].T_odom_base, first_pass[-1].T_odom_base, atol=1e-9)
    np.testing.assert_allclose(second_pass[0].result.T_init, np.eye(4))  # fresh motion model
    # Small steps back and duplicates are still drops, not resets.
    assert odometry.process(scans[-1], stamps[-1]) is None
    assert odometry.process(scans[-2], stamps[-2]) is None
    assert odometry.drop_counts[DROP_STAMP_NOT_INCREASING] == 2 and odometry.resets == 1


def test_a_long_gap_is_not_extrapolated_and_the_scans_after_it_work(drive):
    """A sensor that stalls 30 s: the pair across the gap starts from the last motion, not
    from the velocity scaled by 300, and the pairs after it use unscaled motion too."""
    stamps, scans, T_true = drive
    odometry = make_odometry()
    shifted = stamps.copy()
    shifted[4:] += 30.0
    updates = [odometry.process(scans[k], shifted[k]) for k in range(NUM_SCANS)]
    assert all(u is not None for u in updates[1:]), odometry.drop_counts
    across = updates[4]
    np.testing.assert_allclose(across.result.T_init, updates[3].T_rel_sensor, atol=1e-12)
    after = updates[5]  # the previous pair spanned the gap: its motion is not rescaled
    np.testing.assert_allclose(after.result.T_init, across.T_rel_sensor, atol=1e-12)
    error = se3.inverse(T_true[-1]) @ updates[-1].T_odom_base
    assert np.linalg.norm(error[:3, 3]) < pose_tolerance(5.0)
    assert odometry.dropped_total == 0 and odometry.reanchors == 0


def test_a_failed_pair_after_a_gap_reanchors_on_the_newest_scan(drive):
    """When the pair across a gap cannot be registered (the robot moved too far), the newest
    scan becomes the reference: the next pair registers again, the pose is held."""
    stamps, scans, _ = drive
    odometry = make_odometry()
    for k in range(3):
        odometry.process(scans[k], stamps[k])
    pose_before = odometry.T_odom_base.copy()
    far = scans[3] + np.array([0.0, 0.0, 60.0])  # nothing overlaps: registration fails
    assert odometry.process(far, stamps[3] + 30.0) is None
    assert odometry.last_drop_reason == DROP_REGISTRATION_FAILED and odometry.reanchors == 1
    np.testing.assert_array_equal(odometry.T_odom_base, pose_before)
    shifted = far.copy()
    update = odometry.process(shifted, stamps[3] + 30.1)  # the same place again: identity
    assert update is not None, odometry.last_drop_detail
    assert np.linalg.norm(update.T_rel_sensor[:3, 3]) < 0.05


def test_two_failures_in_a_row_reanchor_and_the_next_pair_works(drive):
    stamps, scans, _ = drive
    odometry = make_odometry()
    for k in range(3):
        odometry.process(scans[k], stamps[k])
    garbage = [scans[3] + np.array([0.0, 0.0, 60.0]), scans[4] + np.array([0.0, 0.0, 60.0])]
    assert odometry.process(garbage[0], stamps[3]) is None and odometry.reanchors == 0  # kept once
    assert odometry.process(garbage[1], stamps[4]) is None and odometry.reanchors == 1  # moved on
    # The reference is now the second garbage scan; the scan after it fails once against it,
    # (kept once), and the one after that registers against the good scan 5.
    assert odometry.process(scans[5], stamps[5]) is None
    assert odometry.process(scans[6], stamps[6]) is None and odometry.reanchors == 2
    assert odometry.process(scans[7], stamps[7]) is not None, odometry.last_drop_detail
    assert odometry.drop_counts[DROP_REGISTRATION_FAILED] == 4


def test_a_diverged_registration_publishes_the_prior_or_is_dropped_without_the_outcome_model(drive):
    """Every hypothesis diverged: the prior's motion is published with the failure
    covariance (counted, the reason kept); with the outcome model off the scan is dropped."""
    from dbicp_ros.covariance.outcome import OutcomeSettings
    from dbicp_ros.odometry import DROP_REGISTRATION_DIVERGED, PUBLISHED_PRIOR, OdometryLimits

    stamps, scans, _ = drive
    # The drive moves at 3-6 m/s: a 1 m/s speed limit makes every registration diverged.
    odometry = make_odometry(limits=OdometryLimits(max_speed=1.0), outcome=OutcomeSettings(enabled=False))
    odometry.process(scans[0], stamps[0])
    assert odometry.process(scans[1], stamps[1]) is None
    assert odometry.last_drop_reason == DROP_REGISTRATION_DIVERGED
    assert "max_speed" in odometry.last_drop_detail
    np.testing.assert_array_equal(odometry.T_odom_base, np.eye(4))
    for limits, word in ((OdometryLimits(max_speed=1.0), "max_speed"),
                         (OdometryLimits(min_fitness=0.999), "fitness"),
                         (OdometryLimits(max_inlier_rmse=1e-4), "RMSE"),
                         (OdometryLimits(max_angular_speed=1e-4), "angular")):
        odometry = make_odometry(limits=limits)
        odometry.process(scans[0], stamps[0])
        update = odometry.process(scans[1], stamps[1])
        assert update is not None and update.published == PUBLISHED_PRIOR and update.failure_probability == 1.0
        np.testing.assert_array_equal(update.T_rel_sensor, np.eye(4))  # the prior before any motion is known
        assert odometry.prior_published == 1 and word in odometry.last_prior_detail
        assert odometry.dropped_total == 0
        # The covariance says so: at least the failure covariance's floor on every axis.
        floor = np.asarray(odometry.outcome.failure_floor_std) ** 2
        assert np.all(np.diag(update.cov_rel_sensor) >= floor) and np.all(np.diag(update.cov_failure) >= floor)
        assert_spd(update.cov_odom_base)
    unconverged = LidarOdometry(ICPConfig(max_iterations=1), make_covariance_estimator("hessian"),
                                T_BASE_SENSOR, outcome=OutcomeSettings(enabled=False))
    unconverged.process(scans[0], stamps[0])
    assert unconverged.process(scans[1], stamps[1]) is None
    assert "not converged" in unconverged.last_drop_detail
    lenient = LidarOdometry(ICPConfig(max_iterations=1), make_covariance_estimator("hessian"),
                            T_BASE_SENSOR, limits=OdometryLimits(reject_unconverged=False))
    lenient.process(scans[0], stamps[0])
    assert lenient.process(scans[1], stamps[1]) is not None


def test_only_a_pass_that_ran_out_of_iterations_is_unconverged():
    """With the fine pass, num_iterations counts both passes: a total above
    icp.max_iterations is no divergence unless the pass that gave T_hat ran out."""
    import dataclasses

    from dbicp_ros.odometry import OdometryLimits
    from dbicp_ros.registration import prepare_scan, register

    rng = np.random.default_rng(3)
    points = rng.uniform(-20.0, 20.0, (20_000, 3)) * np.array([1.0, 1.0, 0.1])
    config = ICPConfig()
    scan = prepare_scan(points, config, 0)
    result = register(scan, scan, np.eye(4), config)
    limits, motion = OdometryLimits(), np.eye(4)
    long_but_converged = dataclasses.replace(result, num_iterations=70, converged=False,
                                             iteration_limit_reached=False)
    assert limits.divergence(long_but_converged, motion, 0.1, config.max_iterations) is None
    ran_out = dataclasses.replace(result, converged=False, iteration_limit_reached=True)
    assert "not converged" in limits.divergence(ran_out, motion, 0.1, config.max_iterations)
    assert OdometryLimits(reject_unconverged=False).divergence(ran_out, motion, 0.1, 50) is None


def test_limits_validate_their_values():
    from dbicp_ros.odometry import OdometryLimits

    from dbicp_ros.errors import ConfigError

    for name, bad in (("max_gap_s", 0.0), ("time_jump_back_s", -1.0), ("max_speed", float("nan")),
                      ("min_fitness", 1.0), ("reject_unconverged", 1), ("max_inlier_rmse", True)):
        with pytest.raises(ConfigError, match=f"limits.{name}"):
            OdometryLimits(**{name: bad})
    assert OdometryLimits(max_speed=float("inf")).max_speed == float("inf")  # no limit
    with pytest.raises(ValueError, match="limits"):
        LidarOdometry(ICPConfig(), make_covariance_estimator("hessian"), limits={"max_gap_s": 1.0})


def test_the_gap_rule_follows_the_measured_input_period(drive):
    """A gap is limits.gap_periods times the measured input period: at 2 Hz a 0.5 s pair is
    no gap (the prior is the velocity scaled), at 10 Hz the same 0.5 s is one (unscaled)."""
    from dbicp_ros.odometry import OdometryLimits
    from dbicp_ros.registration.hypotheses import HypothesisSettings

    stamps, scans, _ = drive
    first_only = HypothesisSettings(enabled=False)  # T_init is then always the prior
    slow = make_odometry(hypotheses=first_only)
    assert slow.gap_threshold_s() == np.inf  # nothing measured yet, and max_gap_s is off
    updates = [slow.process(scans[k], 100.0 + 0.5 * k) for k in range(3)]
    assert slow.gap_threshold_s() == pytest.approx(3.0 * 0.5)
    longer = slow.process(scans[3], 100.0 + 0.5 * 2 + 1.0)  # twice the period: no gap, scaled by 2
    np.testing.assert_allclose(longer.result.T_init, se3.exp(2.0 * se3.log(updates[2].T_rel_sensor)), atol=1e-9)
    fast = make_odometry(hypotheses=first_only)
    updates = [fast.process(scans[k], stamps[k]) for k in range(4)]
    assert fast.gap_threshold_s() == pytest.approx(3.0 * (stamps[1] - stamps[0]))
    across = fast.process(scans[4], stamps[3] + 0.5)  # five periods: a gap, the motion unscaled
    np.testing.assert_allclose(across.result.T_init, updates[3].T_rel_sensor, atol=1e-12)
    bounded = make_odometry(limits=OdometryLimits(max_gap_s=0.2))
    for k in range(3):
        bounded.process(scans[k], 100.0 + 0.5 * k)
    assert bounded.gap_threshold_s() == 0.2


def test_the_yaw_sweep_turns_about_base_links_vertical_axis():
    # A sensor on its side (rolled 90 deg: base_link's z axis is the sensor's y axis) on a
    # base that turned 1 rad between two scans; the first pair's prior is no motion. Only a
    # sweep about base_link's vertical, not about the sensor's z axis, finds the turn.
    from structured_scene import pose, scan_pair, structured_scene

    from dbicp_ros.registration.hypotheses import YAW_SWEEP, HypothesisSettings

    T_base_sensor = se3.transform_from_xyz_rpy((0.1, 0.0, 1.5), (np.pi / 2, 0.0, 0.0))
    T_base_motion = pose(0.4, 0.1, 0.0, yaw=1.0)
    points_i, points_j, _ = scan_pair(structured_scene(), T_base_sensor, T_base_motion @ T_base_sensor,
                                      num_points=20000, noise_std=0.01, seed=4)

    def second_pair(settings):
        odometry = LidarOdometry(ICPConfig(num_samples=1024), make_covariance_estimator("hessian"), T_base_sensor,
                                 hypotheses=settings)
        assert odometry.process(points_i, 0.0) is None
        return odometry.process(points_j, 0.5)

    swept = second_pair(HypothesisSettings(yaw_steps=2, yaw_step_deg=30.0))
    assert swept.hypothesis.chosen == YAW_SWEEP
    error = se3.xi_error(swept.T_rel_base, T_base_motion)
    assert np.linalg.norm(error[:3]) < 0.05 and np.linalg.norm(error[3:]) < np.radians(0.5)
    unswept = second_pair(HypothesisSettings(yaw_steps=0))
    assert unswept is None or np.linalg.norm(se3.xi_error(unswept.T_rel_base, T_base_motion)[3:]) > np.radians(10)
