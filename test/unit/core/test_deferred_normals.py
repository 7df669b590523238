"""A scan's normals computed on a worker thread after its update is returned
(LidarOdometry(defer_normals=True), the node's and the replay's default) give bit-identical
outputs to computing them in line (defer_normals=False), on simulated street scans (Ouster
OS1-64, about 58k points): every T_hat, filtered pair, information, covariance, pose and
the reference kept for the next scan; also when duplicated points make samples degenerate
(the reading registers with all its samples, the reference keeps those with a normal), when
a scan's normals fail (it is registered, cannot be the reference, and the scan after it
becomes the reference), and with the next scan's crop and neighbour tree built ahead
(`crop_ahead`). The replay loop, which reads and crops scan i+1 on a background thread
while scan i registers (dbicp_ros.pipeline.replay), gives the records of the sequential
loop.
"""
from __future__ import annotations

import numpy as np
import pytest

from dbicp_ros import se3
from dbicp_ros.covariance.estimators import make_covariance_estimator
from dbicp_ros.covariance.outcome import with_failure
from dbicp_ros.odometry import LidarOdometry
from dbicp_ros.pipeline import build_estimators, make_odometry, replay
from dbicp_ros.readers.scan import ScanSequence
from dbicp_ros.registration import ICPConfig, crop_scan, prepare_scan, sample_scan
from dbicp_ros.settings import load_settings

T_BASE_SENSOR = se3.transform_from_xyz_rpy((0.4, -0.1, 1.73), (0.0, 0.02, 0.15))
NUM_SCANS = 6


@pytest.fixture(scope="module")
def drive():
    """(stamps (n,), scans [(N, 3)] sensor frame)."""
    from dbicp_ros.sim import SENSORS, make_trajectory, make_world, simulate_scan

    world = make_world("street", seed=11, length=100.0)
    rng = np.random.default_rng(11)
    trajectory = make_trajectory(world, NUM_SCANS, rng, speed_range=(3.0, 6.0), start_time=10.0)
    return trajectory.stamps, [simulate_scan(world, SENSORS["os1_64"], T, rng) for T in trajectory.poses]


def with_duplicates(points: np.ndarray, count: int, copies: int, seed: int) -> np.ndarray:
    """The scan with `count` of its points repeated `copies` more times: a sample drawn on
    one of them has a single-point neighbourhood (degenerate, its normal dropped)."""
    chosen = np.random.default_rng(seed).choice(len(points), size=count, replace=False)
    return np.concatenate([points, np.repeat(points[chosen], copies, axis=0)])


def run(scans, stamps, defer: bool, ahead: bool = False):
    odometry = LidarOdometry(ICPConfig(), make_covariance_estimator("hessian"), T_BASE_SENSOR,
                             defer_normals=defer)
    outputs = []
    for points, stamp in zip(scans, stamps):
        cropped = odometry.crop_ahead(points) if ahead else None
        update = odometry.process(points if cropped is None else cropped.points, stamp, ahead=cropped)
        reference = odometry.reference_scan()
        kept = (None, None, None) if reference is None else (
            reference.points.copy(), reference.normals.copy(), reference.indices.copy())
        outputs.append((update, odometry.last_drop_reason, odometry.reanchors, *kept))
    return outputs


def assert_identical(first, second) -> None:
    assert len(first) == len(second)
    for (update_a, drop_a, reanchors_a, *reference_a), (update_b, drop_b, reanchors_b, *reference_b) in zip(
            first, second):
        assert (drop_a, reanchors_a) == (drop_b, reanchors_b)
        for a, b in zip(reference_a, reference_b):
            assert (a is None) == (b is None)
            if a is not None:
                np.testing.assert_array_equal(a, b)
        assert (update_a is None) == (update_b is None)
        if update_a is None:
            continue
        for name in ("T_rel_sensor", "cov_rel_sensor", "T_rel_base", "cov_rel_base", "T_odom_base",
                     "cov_odom_base", "twist", "cov_twist"):
            np.testing.assert_array_equal(getattr(update_a, name), getattr(update_b, name), err_msg=name)
        for name in ("T_hat", "T_init", "reading_points", "reference_points", "reading_inliers",
                     "reference_inliers", "reference_inlier_normals", "information"):
            np.testing.assert_array_equal(getattr(update_a.result, name), getattr(update_b.result, name),
                                          err_msg=name)
        for name in ("fitness", "inlier_rmse", "num_iterations", "converged", "residual_variance"):
            assert getattr(update_a.result, name) == getattr(update_b.result, name), name


def test_deferred_normals_give_the_in_line_outputs(drive):
    stamps, scans = drive
    in_line = run(scans, stamps, defer=False)
    assert sum(update is not None for update, *_ in in_line) == NUM_SCANS - 1
    deferred = run(scans, stamps, defer=True)
    assert_identical(in_line, deferred)
    assert "normals" in in_line[1][0].timings_ms and "reference_wait" in in_line[1][0].timings_ms
    assert "normals" not in deferred[1][0].timings_ms and "reference_wait" in deferred[1][0].timings_ms


def test_a_reading_registers_with_all_its_samples_the_reference_with_those_with_a_normal(drive):
    stamps, scans = drive
    config = ICPConfig()
    copies = config.normal_neighbours + 2  # more copies than a neighbourhood holds
    scans = [with_duplicates(points, 600, copies, seed) for seed, points in enumerate(scans)]
    rng = np.random.default_rng(config.seed)
    sampled = sample_scan(crop_scan(scans[0], config), config, rng)
    prepared = prepare_scan(scans[0], config, np.random.default_rng(config.seed))
    assert len(prepared) < len(sampled) == config.num_samples  # this drive drops samples
    in_line = run(scans, stamps, defer=False)
    for k, (update, *_) in enumerate(in_line[1:], start=1):
        assert len(update.result.reading_points) == config.num_samples
        assert len(update.result.reference_points) < config.num_samples
        # the filtered pair: the reference as the scan before kept it
        np.testing.assert_array_equal(update.result.reference_points, in_line[k - 1][3])
    assert_identical(in_line, run(scans, stamps, defer=True))
    assert_identical(in_line, run(scans, stamps, defer=True, ahead=True))


def test_a_scan_whose_normals_fail_is_registered_and_the_next_becomes_the_reference(drive):
    stamps, scans = drive
    config = ICPConfig()
    # Scan 2 is mostly copies of a few points: too few samples keep a normal.
    few = scans[2][np.random.default_rng(3).choice(len(scans[2]), size=40, replace=False)]
    broken = list(scans)
    broken[2] = np.concatenate([np.repeat(few, 200, axis=0), scans[2][::400]])
    with pytest.raises(Exception, match="samples have a normal"):
        prepare_scan(broken[2], config, 0)
    in_line = run(broken, stamps, defer=False)
    assert [update is not None for update, *_ in in_line] == [False, True, True, False, True, True]
    assert [reanchors for _, _, reanchors, *_ in in_line] == [0, 0, 1, 1, 1, 1]
    assert in_line[2][3] is None  # no reference after scan 2, scan 3 is the next
    assert all(drop is None for _, drop, *_ in in_line)
    # the pose is held over the pair 2 -> 3 (re-anchoring): scan 4 composes onto scan 2's pose
    T_4 = in_line[2][0].T_odom_base @ in_line[4][0].T_rel_base
    np.testing.assert_allclose(in_line[4][0].T_odom_base, T_4, atol=1e-12)
    assert_identical(in_line, run(broken, stamps, defer=True))


def test_the_crop_and_tree_built_ahead_give_the_same_outputs(drive):
    stamps, scans = drive
    ahead = run(scans, stamps, defer=True, ahead=True)
    assert_identical(run(scans, stamps, defer=True), ahead)
    assert "normals" in ahead[1][0].timings_ms  # a tree built ahead leaves the queries, run in line
    # A cloud that cannot be cropped gives no crop ahead, and process drops it as before.
    odometry = LidarOdometry(ICPConfig(), make_covariance_estimator("hessian"), T_BASE_SENSOR)
    assert odometry.crop_ahead(np.full((200, 3), 0.1)) is None


class InMemoryScans(ScanSequence):
    """A ScanSequence over arrays in memory (float32 points, as a PointCloud2 decodes)."""

    def __init__(self, scans, stamps):
        super().__init__(np.asarray(stamps), "os_sensor", "in-memory drive")
        self.scans = [np.asarray(points, dtype=np.float32) for points in scans]

    def _read_frame(self, k: int):
        return self.scans[k], {}


def test_the_pipelined_replay_gives_the_records_of_the_sequential_loop(drive, monkeypatch):
    import dbicp_ros.odometry

    crops_in_process = []

    def counted_crop(points, config, build_tree=False):
        if not build_tree:  # process cropping the scan itself, not crop_ahead
            crops_in_process.append(len(points))
        return crop_scan(points, config, build_tree)

    monkeypatch.setattr(dbicp_ros.odometry, "crop_scan", counted_crop)
    stamps, scans = drive
    scans = list(scans)
    scans[3] = scans[3][:50]  # too few points: dropped, the reference kept
    seq = InMemoryScans(scans, stamps)
    settings = load_settings(None, {"covariance_source": "hessian"})
    estimators = build_estimators(settings, ("hessian", "censi"))
    records = list(replay(seq, make_odometry(settings, estimators.odometry), estimators, range(len(seq))))
    assert [record is None for record in records] == [True, False, False, True, False, False]
    assert crops_in_process == []  # every scan's crop and tree came from the reader thread
    sequential = LidarOdometry(settings.icp_config, estimators.odometry, settings.T_base_sensor,
                               order=settings.odometry.compounding_order, min_points=settings.odometry.min_points,
                               limits=settings.limits, defer_normals=False)
    for k, record in enumerate(records):
        update = sequential.process(seq[k].points, seq[k].stamp)
        assert (update is None) == (record is None)
        if update is None:
            continue
        np.testing.assert_array_equal(record.T_hat, update.result.T_hat)
        np.testing.assert_array_equal(record.covs["hessian"], update.cov_rel_sensor)
        # Every method's covariance grows with the failure model as the published one does.
        censi = estimators.extra["censi"](update.result).cov
        if update.failure_probability > 0.0:
            censi = with_failure(censi, update.failure_probability, update.cov_failure)
        np.testing.assert_array_equal(record.covs["censi"], censi)
        for name in ("T_rel_base", "T_odom_base", "cov_odom_base", "twist", "cov_twist"):
            np.testing.assert_array_equal(getattr(record, name), getattr(update, name), err_msg=name)


def test_close_finishes_the_last_normals_and_stops_the_worker(drive):
    """LidarOdometry.close (the node calls it before tearing itself down): the last scan's
    deferred normals are finished, no worker thread is left, and a later scan still
    registers against that reference (a pool is started again when needed)."""
    import threading

    stamps, scans = drive
    odometry = LidarOdometry(ICPConfig(), make_covariance_estimator("hessian"), T_BASE_SENSOR)
    for points, stamp in zip(scans[:2], stamps[:2]):
        odometry.process(points, stamp)
    odometry.close()
    assert not any(t.name.startswith("dbicp-normals") and t.is_alive() for t in threading.enumerate())
    assert odometry.reference_scan() is not None  # finished, not cancelled
    odometry.close()  # idempotent
    assert odometry.process(scans[2], stamps[2]) is not None
    odometry.close()
