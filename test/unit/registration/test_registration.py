"""Tests of the ICP chain: ICPConfig loading, crop and sampling, normals, point-to-plane ICP."""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.distance import cdist

from dbicp_ros import se3
from dbicp_ros.errors import ConfigError
from dbicp_ros.registration import (ICPConfig, PreparedScan, point_to_plane_residuals, prepare_scan,
                                    register)
from dbicp_ros.registration import preprocess
from dbicp_ros.registration.icp import robust_weights
from structured_scene import Rectangle, corridor_scene, pose, room_scene, scan_pair, structured_scene

REPO_ROOT = Path(__file__).resolve().parents[3]

# 1 m forward, 3 degrees of yaw between the scans; the guess is off by 20 cm and 1 degree.
T_WORLD_I = pose(z=1.5)
T_WORLD_J = pose(x=1.0, z=1.5, yaw=np.radians(3.0))
GUESS_ERROR = np.array([0.2, 0.0, 0.0, 0.0, 0.0, np.radians(1.0)])


@pytest.fixture(scope="module")
def room_pair():
    """Two 40k-point scans of the room scene (5 mm noise) and the true T."""
    return scan_pair(room_scene(), T_WORLD_I, T_WORLD_J, 40_000, 0.005, seed=3)


@pytest.fixture(scope="module")
def room_registration(room_pair):
    points_i, points_j, T = room_pair
    config = ICPConfig()
    reference = prepare_scan(points_i, config, 1)
    reading = prepare_scan(points_j, config, 2)
    result = register(reading, reference, T @ se3.exp(GUESS_ERROR), config)
    return reading, reference, result, T, config


# ----------------------------------------------------------------------------- config

def test_config_defaults_follow_the_paper():
    config = ICPConfig()
    assert (config.num_samples, config.normal_neighbours) == (2048, 30)
    assert config.max_correspondence_distance == 1.0 and config.max_iterations == 50
    assert math.isinf(config.normal_max_radius)


def test_config_from_dict_round_trip_and_unknown_key():
    config = ICPConfig.from_dict({"max_range": 60, "num_samples": 1024, "seed": 7})
    assert config.max_range == 60.0 and isinstance(config.max_range, float)
    assert ICPConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match="max_rnage"):
        ICPConfig.from_dict({"max_rnage": 60})


@pytest.mark.parametrize("values, message", [
    ({"min_range": 5.0, "max_range": 2.0}, "min_range < max_range"),
    ({"num_samples": True}, "num_samples must be an integer"),
    ({"num_samples": 10.5}, "num_samples must be an integer"),
    ({"normal_neighbours": 2}, "normal_neighbours must be >= 3"),
    ({"max_correspondence_distance": 0.0}, "max_correspondence_distance must be > 0"),
    ({"sensor_noise_std": float("nan")}, "sensor_noise_std is NaN"),
    ({"relative_rmse": "small"}, "relative_rmse must be a number"),
])
def test_config_rejects_bad_values(values, message):
    with pytest.raises(ValueError, match=message):
        ICPConfig.from_dict(values)


def test_config_from_yaml_flat_and_section(tmp_path):
    flat = tmp_path / "flat.yaml"
    flat.write_text("min_range: 2.0\nnum_samples: 512\n")
    assert ICPConfig.from_yaml(flat) == ICPConfig(min_range=2.0, num_samples=512)
    section = tmp_path / "section.yaml"
    section.write_text("dataset: {name: kitti}\nicp:\n  max_iterations: 20\n  normal_max_radius: .inf\n")
    assert ICPConfig.from_yaml(section) == ICPConfig(max_iterations=20)
    bad = tmp_path / "bad.yaml"
    bad.write_text("icp:\n  max_iteration: 20\n")
    with pytest.raises(ValueError, match="max_iteration"):
        ICPConfig.from_yaml(bad)


def test_config_from_ros_parameter_file(tmp_path):
    nested = tmp_path / "node.yaml"
    nested.write_text("covariance_node:\n  ros__parameters:\n    odom_frame: odom\n"
                      "    icp:\n      max_range: 80.0\n      seed: 3\n")
    assert ICPConfig.from_yaml(nested) == ICPConfig(max_range=80.0, seed=3)
    dotted = tmp_path / "dotted.yaml"
    dotted.write_text("/**:\n  ros__parameters:\n    icp.max_range: 70.0\n")
    assert ICPConfig.from_yaml(dotted) == ICPConfig(max_range=70.0)
    unknown = tmp_path / "unknown.yaml"
    unknown.write_text("covariance_node:\n  ros__parameters:\n    icp:\n      voxel_size: 0.1\n")
    with pytest.raises(ValueError, match="voxel_size"):
        ICPConfig.from_yaml(unknown)


def test_config_reads_the_shipped_node_parameters():
    path = REPO_ROOT / "config" / "covariance_node.yaml"
    if not path.exists():
        pytest.skip("config/covariance_node.yaml is not written yet")
    config = ICPConfig.from_yaml(path)
    assert isinstance(config, ICPConfig) and config.num_samples > 0


# ----------------------------------------------------------------------------- preprocessing

def test_crop_keeps_points_in_the_range():
    directions = np.random.default_rng(0).normal(size=(6, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    ranges = np.array([0.5, 1.0, 3.0, 99.0, 100.0, 150.0])
    kept = preprocess.crop_indices(directions * ranges[:, None], 1.0, 100.0)
    assert kept.tolist() == [1, 2, 3, 4]


def test_sampling_is_deterministic_by_seed(room_pair):
    points = room_pair[0]
    config = ICPConfig()
    first, again, other = (prepare_scan(points, config, seed) for seed in (5, 5, 6))
    np.testing.assert_array_equal(first.indices, again.indices)
    np.testing.assert_array_equal(first.normals, again.normals)
    assert not np.array_equal(first.indices, other.indices)
    assert len(first) == 2048 and len(np.unique(first.indices)) == 2048
    np.testing.assert_array_equal(first.points, points[first.indices])
    generator = np.random.default_rng(5)
    np.testing.assert_array_equal(prepare_scan(points, config, generator).indices, first.indices)


def test_small_scan_keeps_every_point():
    points = structured_scene().sample(500, np.random.default_rng(1)) + [0.0, 0.0, 30.0]
    scan = prepare_scan(points, ICPConfig(), 0)
    assert len(scan) == 500 and scan.num_cropped == 500
    np.testing.assert_array_equal(scan.indices, np.arange(500))


def test_normals_at_samples_equal_open3d_on_the_full_cloud(room_pair):
    points = room_pair[0]
    config = ICPConfig(min_range=1.0, max_range=7.0)
    scan = prepare_scan(points, config, 4)
    kept = preprocess.crop_indices(points, config.min_range, config.max_range)
    assert scan.num_cropped == len(kept) < len(points)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[kept]))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=config.normal_neighbours))
    expected = np.asarray(cloud.normals)[np.searchsorted(kept, scan.indices)]
    cosine = np.abs(np.einsum("ij,ij->i", scan.normals, expected))
    assert cosine.min() > 1.0 - 1e-9
    # Oriented towards the sensor origin.
    assert np.all(np.einsum("ij,ij->i", scan.normals, scan.points) <= 0.0)


@pytest.mark.parametrize("max_radius", [np.inf, 0.08])
def test_full_cloud_neighbourhoods_are_the_exact_nearest(room_pair, max_radius):
    """The float32 pykdtree search finds the same k nearest points as scipy's float64
    cKDTree, radius cap included."""
    from scipy.spatial import cKDTree

    cloud = room_pair[0]
    query = np.random.default_rng(4).choice(len(cloud), 500, replace=False)
    indices, valid = preprocess.neighbourhoods(cloud, query, 10, max_radius)
    distances, expected = cKDTree(cloud).query(cloud[query], k=10, distance_upper_bound=max_radius)
    expected_valid = np.isfinite(distances)
    np.testing.assert_array_equal(valid.sum(axis=1), expected_valid.sum(axis=1))
    for row in range(len(query)):
        assert set(indices[row][valid[row]]) == set(expected[row][expected_valid[row]])
    if np.isfinite(max_radius):
        assert not valid.all(), "the cap should drop some neighbours in this scene"


def test_normal_radius_cap_drops_isolated_samples():
    rng = np.random.default_rng(2)
    plane = np.column_stack([rng.uniform(-5, 5, 3000), rng.uniform(-5, 5, 3000), np.full(3000, -1.5)])
    stray = np.array([[0.0, 0.0, 40.0], [30.0, 0.0, 0.0]])
    points = np.concatenate([plane, stray])
    capped = prepare_scan(points, ICPConfig(num_samples=4000, normal_max_radius=1.0), 0)
    assert len(capped) == 3000 and capped.indices.max() < 3000
    uncapped = prepare_scan(points, ICPConfig(num_samples=4000), 0)
    assert len(uncapped) == 3002
    np.testing.assert_allclose(np.abs(capped.normals[:, 2]), 1.0, atol=1e-9)


# ----------------------------------------------------------------------------- ICP

def test_icp_recovers_a_known_motion():
    points_i, points_j, T = scan_pair(room_scene(), T_WORLD_I, T_WORLD_J, 60_000, 0.005, seed=11)
    config = ICPConfig(num_samples=8192)
    reference = prepare_scan(points_i, config, 1)
    reading = prepare_scan(points_j, config, 2)
    result = register(reading, reference, T @ se3.exp(GUESS_ERROR), config)
    xi = se3.xi_error(result.T_hat, T)
    assert np.linalg.norm(xi[:3]) < 0.004
    assert np.degrees(np.linalg.norm(xi[3:])) < 0.05
    assert result.converged and result.num_iterations < config.max_iterations


def test_icp_with_the_paper_settings(room_registration):
    reading, reference, result, T, config = room_registration
    xi = se3.xi_error(result.T_hat, T)
    # 2048 random samples: the sampling itself costs millimetres (measured 2-8 mm, < 0.07 deg).
    assert np.linalg.norm(xi[:3]) < 0.012
    assert np.degrees(np.linalg.norm(xi[3:])) < 0.1
    np.testing.assert_array_equal(result.T_init, T @ se3.exp(GUESS_ERROR))
    assert result.reading_points is reading.points and result.reference_points is reference.points


def test_result_correspondences_are_the_nearest_matches_at_T_hat(room_registration):
    """The estimate rests on the nearest matches within the fine pass's distance (the
    default chain's); fitness and inlier RMSE are those within max_correspondence_distance."""
    reading, reference, result, _, config = room_registration
    assert 0.0 < config.fine_correspondence_distance < config.max_correspondence_distance
    moved = reading.points @ result.T_hat[:3, :3].T + result.T_hat[:3, 3]
    distances = cdist(moved, reference.points)
    nearest = distances.argmin(axis=1)
    used = distances.min(axis=1) < config.fine_correspondence_distance
    np.testing.assert_array_equal(result.reading_inliers, reading.points[used])
    np.testing.assert_array_equal(result.reference_inliers, reference.points[nearest[used]])
    np.testing.assert_array_equal(result.reference_inlier_normals, reference.normals[nearest[used]])
    judged = distances.min(axis=1) < config.max_correspondence_distance
    assert result.fitness == pytest.approx(judged.mean())
    judged_residuals = point_to_plane_residuals(result.T_hat, reading.points[judged],
                                                reference.points[nearest[judged]],
                                                reference.normals[nearest[judged]])
    assert result.inlier_rmse == pytest.approx(np.sqrt(np.mean(judged_residuals ** 2)))
    residuals = point_to_plane_residuals(result.T_hat, result.reading_inliers, result.reference_inliers,
                                         result.reference_inlier_normals)
    assert result.residual_variance == pytest.approx(residuals @ residuals / (len(residuals) - 6))


def test_information_matches_finite_differences(room_registration):
    _, _, result, _, _ = room_registration
    p, q, n = result.reading_inliers, result.reference_inliers, result.reference_inlier_normals
    step = 1e-6
    columns = []
    for axis in range(6):
        delta = np.zeros(6)
        delta[axis] = step
        plus = point_to_plane_residuals(result.T_hat @ se3.exp(delta), p, q, n)
        minus = point_to_plane_residuals(result.T_hat @ se3.exp(-delta), p, q, n)
        columns.append((plus - minus) / (2 * step))
    jacobian = np.column_stack(columns)
    np.testing.assert_allclose(result.information, jacobian.T @ jacobian,
                               rtol=1e-6, atol=1e-6 * np.abs(result.information).max())


def test_icp_matches_open3d_point_to_plane(room_registration):
    """One pass (Open3D has no fine pass) reaches Open3D's point-to-plane T_hat."""
    reading, reference, fine_result, _, fine_config = room_registration
    config = dataclasses.replace(fine_config, fine_correspondence_distance=0.0)
    result = register(reading, reference, fine_result.T_init, config)
    registration = o3d.pipelines.registration
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(reading.points))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(reference.points))
    target.normals = o3d.utility.Vector3dVector(reference.normals)
    theirs = registration.registration_icp(
        source, target, config.max_correspondence_distance, result.T_init,
        registration.TransformationEstimationPointToPlane(),
        registration.ICPConvergenceCriteria(1e-9, 1e-9, 100))
    assert len(theirs.correspondence_set) == result.num_correspondences
    assert np.abs(se3.xi_error(result.T_hat, theirs.transformation)).max() < 1e-6


def test_iteration_limit_reports_not_converged(room_registration):
    reading, reference, result, _, config = room_registration
    limited = register(reading, reference, result.T_init, dataclasses.replace(
        config, max_iterations=1, fine_correspondence_distance=0.0))
    assert limited.num_iterations == 1 and not limited.converged and limited.iteration_limit_reached
    # With the fine pass, each pass runs to the limit: two iterations in all.
    limited = register(reading, reference, result.T_init, dataclasses.replace(config, max_iterations=1))
    assert limited.num_iterations == 2 and not limited.converged and limited.iteration_limit_reached
    assert result.converged and not result.iteration_limit_reached


def test_limit_cycle_stops_early_at_its_best_state():
    """A case (found by search) where the correspondences circle through four sets from
    iteration 4 on: register stops when a set recurs (iteration 8) instead of running to
    max_iterations, and returns the cycle's state with the lowest inlier RMSE (the 7th). The
    search used normals from 10 neighbours and one pass (the chain before v2.3)."""
    points_i, points_j, T = scan_pair(room_scene(), T_WORLD_I, T_WORLD_J, 40_000, 0.01, seed=15)
    config = ICPConfig(normal_neighbours=10, fine_correspondence_distance=0.0)
    reference, reading = prepare_scan(points_i, config, 1), prepare_scan(points_j, config, 2)
    T_init = T @ se3.exp(GUESS_ERROR)
    result = register(reading, reference, T_init, config)
    assert not result.converged and result.num_iterations == 8
    cycle = {k: register(reading, reference, T_init, dataclasses.replace(config, max_iterations=k))
             for k in range(4, 8)}
    assert not any(state.converged for state in cycle.values())
    np.testing.assert_array_equal(result.T_hat, cycle[7].T_hat)
    np.testing.assert_array_equal(result.reading_inliers, cycle[7].reading_inliers)
    assert result.inlier_rmse == min(state.inlier_rmse for state in cycle.values())


def test_fine_pass_removes_the_pull_of_what_only_one_scan_sees():
    """A 10 m x 2.5 m panel 0.7 m in front of a wall is in the reading only (a parked van
    that appeared). Matched out to 1 m, its points pull the alignment towards the wall
    (measured: 0.31 m along x); a fine pass within 0.5 m leaves them out (measured: 3 cm,
    most of it along z). Without the fine pass register is the single pass it was."""
    points_i, points_j, T = scan_pair(room_scene(), T_WORLD_I, T_WORLD_J, 40_000, 0.005, seed=3)
    panel_world = Rectangle((7.3, -5.0, 0.0), (0.0, 10.0, 0.0), (0.0, 0.0, 2.5)).sample(
        8000, np.random.default_rng(5))
    T_sensor_world = se3.inverse(T_WORLD_J)
    reading_points = np.vstack([points_j, panel_world @ T_sensor_world[:3, :3].T + T_sensor_world[:3, 3]])
    single = ICPConfig(fine_correspondence_distance=0.0)
    fine = ICPConfig(fine_correspondence_distance=0.5)
    reference, reading = prepare_scan(points_i, single, 1), prepare_scan(reading_points, single, 2)
    T_init = T @ se3.exp(GUESS_ERROR)
    first = register(reading, reference, T_init, single)
    refined = register(reading, reference, T_init, fine)
    assert np.linalg.norm(se3.xi_error(first.T_hat, T)[:3]) > 0.2
    assert np.linalg.norm(se3.xi_error(refined.T_hat, T)[:3]) < 0.05
    # The estimate rests on the matches within 0.5 m; it is judged (fitness, inlier RMSE) at
    # the main distance, as a single pass ending at the refined T_hat would be.
    assert refined.num_iterations > first.num_iterations
    np.testing.assert_array_equal(refined.T_init, T_init)
    moved = refined.reading_inliers @ refined.T_hat[:3, :3].T + refined.T_hat[:3, 3]
    assert np.linalg.norm(moved - refined.reference_inliers, axis=1).max() < 0.5
    assert len(refined.reading_inliers) < refined.fitness * len(reading)
    moved_all = reading.points @ refined.T_hat[:3, :3].T + refined.T_hat[:3, 3]
    within = np.linalg.norm(moved_all[:, None, :] - reference.points[None, :, :], axis=2).min(axis=1) < 1.0
    assert refined.fitness == pytest.approx(within.mean())
    assert 0.0 < refined.inlier_rmse < first.inlier_rmse + 0.1
    # A fine distance at or above the main one is no second pass.
    same = register(reading, reference, T_init, ICPConfig(fine_correspondence_distance=1.0))
    assert ICPConfig().fine_correspondence_distance == 0.5  # the node's chain
    # Fewer correspondences within 0.5 m than min_correspondences: the first pass stands.
    strict = dataclasses.replace(fine, min_correspondences=len(refined.reading_inliers) + 1)
    kept = register(reading, reference, T_init, strict)
    assert first.fitness * len(reading) >= strict.min_correspondences
    np.testing.assert_array_equal(kept.T_hat, first.T_hat)
    assert kept.num_iterations == first.num_iterations
    np.testing.assert_array_equal(same.T_hat, first.T_hat)
    assert same.num_iterations == first.num_iterations


def test_robust_weights_are_geman_mcclure():
    r = np.array([0.0, 0.05, -0.1, 0.3, 3.0])
    np.testing.assert_array_equal(robust_weights(r, 0.0), np.ones(5))  # least squares
    w = robust_weights(r, 0.1)
    np.testing.assert_allclose(w, (0.01 / (0.01 + r ** 2)) ** 2)
    assert w[0] == 1.0 and w[2] == pytest.approx(0.25) and w[4] < 1e-5
    assert np.all(np.diff(robust_weights(np.abs(r), 0.1)) <= 0.0)  # farther pulls less


def test_robust_pass_refines_what_least_squares_lets_pull_and_never_moves_it_far():
    """A 10 m x 2.5 m panel 0.3 m in front of a wall, in the reading only (a van that drove
    up), lies inside the fine pass's 0.5 m and pulls the least-squares estimate towards the
    wall. With 1,000 points on it the pull is 2.7 cm (measured); the robust pass (kernel
    0.1 m) removes it (0.1 cm). With 8,000 the pull is 13.7 cm: farther than the robust pass
    may move the fine pass's result (fine_kernel_max_change, 5 cm), so least squares stands."""
    points_i, points_j, T = scan_pair(room_scene(), T_WORLD_I, T_WORLD_J, 40_000, 0.005, seed=3)
    T_sensor_world = se3.inverse(T_WORLD_J)
    least_squares = ICPConfig()
    robust = ICPConfig(fine_kernel_scale=0.1)
    assert least_squares.fine_kernel_scale == 0.0 and least_squares.fine_kernel_max_change == (0.05, 0.0087)
    reference = prepare_scan(points_i, least_squares, 1)
    T_init = T @ se3.exp(GUESS_ERROR)
    results = {}
    for panel_points in (1000, 8000):
        panel_world = Rectangle((7.7, -5.0, 0.0), (0.0, 10.0, 0.0), (0.0, 0.0, 2.5)).sample(
            panel_points, np.random.default_rng(5))
        reading_points = np.vstack([points_j, panel_world @ T_sensor_world[:3, :3].T + T_sensor_world[:3, 3]])
        reading = prepare_scan(reading_points, least_squares, 2)
        results[panel_points] = [register(reading, reference, T_init, config) for config in (least_squares, robust)]
    pulled, refined = (np.linalg.norm(se3.xi_error(r.T_hat, T)[:3]) for r in results[1000])
    assert 0.02 < pulled < 0.05 and refined < 0.005
    assert results[1000][1].num_iterations > results[1000][0].num_iterations  # the robust pass ran
    far_pull, kept = results[8000]
    assert np.linalg.norm(se3.xi_error(far_pull.T_hat, T)[:3]) > 0.1
    np.testing.assert_array_equal(kept.T_hat, far_pull.T_hat)
    # Without a fine pass there is no robust pass: the single least-squares pass.
    reading = prepare_scan(points_j, least_squares, 2)
    single = register(reading, reference, T_init, ICPConfig(fine_correspondence_distance=0.0))
    single_robust = register(reading, reference, T_init, ICPConfig(fine_correspondence_distance=0.0,
                                                                   fine_kernel_scale=0.1))
    np.testing.assert_array_equal(single.T_hat, single_robust.T_hat)


def test_same_inputs_give_the_same_result(room_pair):
    points_i, points_j, T = room_pair
    config = ICPConfig()
    results = [register(prepare_scan(points_j, config, 8), prepare_scan(points_i, config, 9), T, config)
               for _ in range(2)]
    np.testing.assert_array_equal(results[0].T_hat, results[1].T_hat)
    np.testing.assert_array_equal(results[0].information, results[1].information)


def test_corridor_registration_stays_finite():
    points_i, points_j, T = scan_pair(corridor_scene(), pose(z=1.0), pose(x=0.5, z=1.0), 30_000, 0.005, seed=2)
    config = ICPConfig()
    result = register(prepare_scan(points_j, config, 0), prepare_scan(points_i, config, 1), T, config)
    assert np.isfinite(result.T_hat).all() and np.isfinite(result.information).all()
    eigenvalues = np.linalg.eigvalsh(result.information)
    assert eigenvalues[0] < 1e-2 * eigenvalues[-1]


def test_real_nuscenes_pairs(nuscenes_dir):
    """Paper settings on real HDL-32E keyframes (1-4.5 m apart), guess off by 20 cm and
    1 degree. Measured: 1-21 cm and 0.13-0.32 degree over 10 pairs (median 11 cm); the
    reference poses themselves carry centimetre-level noise."""
    def cloud(k):
        return np.asarray(o3d.io.read_point_cloud(str(nuscenes_dir / "clouds" / f"{k}.pcd")).points, dtype=float)

    def scan_pose(k):
        T = np.eye(4)
        T[:3] = np.loadtxt(nuscenes_dir / "poses" / f"{k}.txt").reshape(3, 4)
        return T

    config = ICPConfig()
    errors = []
    for k in (0, 8, 16, 28):
        T = se3.inverse(scan_pose(k)) @ scan_pose(k + 1)
        result = register(prepare_scan(cloud(k + 1), config, 1), prepare_scan(cloud(k), config, 0),
                          T @ se3.exp(GUESS_ERROR), config)
        xi = se3.xi_error(result.T_hat, T)
        errors.append((np.linalg.norm(xi[:3]), np.degrees(np.linalg.norm(xi[3:]))))
    errors = np.array(errors)
    assert errors[:, 0].max() < 0.3 and errors[:, 1].max() < 0.5
    assert np.median(errors[:, 0]) < 0.15


# ----------------------------------------------------------------------------- bad input

def test_prepare_scan_rejects_bad_clouds():
    config = ICPConfig()
    with pytest.raises(ValueError, match="shape"):
        prepare_scan(np.zeros((10, 2)), config, 0)
    with pytest.raises(ValueError, match="non-finite"):
        prepare_scan(np.array([[1.0, 2.0, np.nan]] * 20), config, 0)
    with pytest.raises(ValueError, match="fewer than normal_neighbours"):
        prepare_scan(np.full((50, 3), 200.0), config, 0)
    with pytest.raises(ValueError, match="min_correspondences"):
        prepare_scan(structured_scene().sample(30, np.random.default_rng(0)) + [0, 0, 30.0], config, 0)
    with pytest.raises(ValueError, match="rng"):
        prepare_scan(structured_scene().sample(300, np.random.default_rng(0)), config, None)


def test_degenerate_neighbourhoods_are_dropped():
    line = np.column_stack([np.linspace(2.0, 20.0, 200), np.zeros(200), np.zeros(200)])
    with pytest.raises(ValueError, match="have a normal"):
        prepare_scan(line, ICPConfig(), 0)


def test_register_rejects_bad_inputs(room_registration):
    reading, reference, result, T, config = room_registration
    scaled = T.copy()
    scaled[:3, :3] *= 1.1
    with pytest.raises(ValueError, match="T_init is not a rigid transform"):
        register(reading, reference, scaled, config)
    nan = T.copy()
    nan[0, 3] = np.nan
    with pytest.raises(ValueError, match="T_init"):
        register(reading, reference, nan, config)
    with pytest.raises(ValueError, match="shape"):
        register(reading, reference, np.eye(3), config)
    with pytest.raises(ValueError, match="correspondences"):
        register(reading, reference, pose(x=100.0), config)
    with pytest.raises(ValueError, match="PreparedScan"):
        register(reading.points, reference, T, config)
    few = PreparedScan(reading.points[:20], reading.normals[:20], reading.indices[:20], 20)
    with pytest.raises(ValueError, match="fewer than min_correspondences"):
        register(few, reference, T, config)


def test_prepared_scan_validates_its_arrays():
    points = np.zeros((10, 3))
    normals = np.tile([0.0, 0.0, 1.0], (10, 1))
    with pytest.raises(ValueError, match="unit"):
        PreparedScan(points, 2 * normals, np.arange(10), 10)
    with pytest.raises(ValueError, match="finite"):
        PreparedScan(np.full((10, 3), np.inf), normals, np.arange(10), 10)
    with pytest.raises(ValueError, match="shape"):
        PreparedScan(points, normals[:5], np.arange(10), 10)


def test_icp_config_differences_and_the_one_rule_of_what_a_model_learns():
    from dbicp_ros.registration.config import FIELDS_NOT_LEARNED
    from dbicp_ros.training.data import icp_mismatch

    base = ICPConfig()
    other = ICPConfig(num_samples=1024, seed=7, sensor_noise_std=0.05)
    assert base.differences(base) == {}
    assert base.differences(other) == {"num_samples": (2048, 1024), "sensor_noise_std": (0.02, 0.05),
                                       "seed": (0, 7)}  # field order
    assert base.differences(other, ignore=FIELDS_NOT_LEARNED) == {"num_samples": (2048, 1024)}
    assert set(FIELDS_NOT_LEARNED) == {"seed", "sensor_noise_std"}
    with pytest.raises(ValueError, match="unknown ICP setting"):
        base.differences(other, ignore=("sede",))
    # Training data and calibration data follow the node's rule: a data set that differs
    # in the seed or the Censi noise only is accepted (`dbicp export --calibrate-on`).
    noise_only = ICPConfig(seed=3, sensor_noise_std=0.1).to_dict()
    assert icp_mismatch(base.to_dict(), noise_only) == []
    assert icp_mismatch(base.to_dict(), other.to_dict()) == ["num_samples"]


def test_a_record_without_a_later_field_ran_the_chain_before_it():
    """Models and data sets recorded before `fine_correspondence_distance` existed ran the
    single pass: their settings read as 0 there, whatever today's default, so a node with
    the fine pass on refuses them (and a record that names the field keeps it)."""
    from dbicp_ros.covariance.learned import icp_mismatches
    from dbicp_ros.training.data import icp_mismatch

    shipped = json.loads((REPO_ROOT / "models" / "realtime.json").read_text())["icp_config"]
    assert "fine_correspondence_distance" not in shipped
    assert ICPConfig.from_record(shipped).fine_correspondence_distance == 0.0
    assert ICPConfig.from_record({"fine_correspondence_distance": 0.4}).fine_correspondence_distance == 0.4
    old_record = {k: v for k, v in ICPConfig(fine_correspondence_distance=0.0).to_dict().items()
                  if k != "fine_correspondence_distance"}
    assert icp_mismatches(old_record, ICPConfig(fine_correspondence_distance=0.0)) == []
    assert icp_mismatches(old_record, ICPConfig(fine_correspondence_distance=0.5)) == [
        "icp.fine_correspondence_distance: node 0.5, model 0.0"]
    assert icp_mismatch(old_record, ICPConfig(fine_correspondence_distance=0.5).to_dict()) == [
        "fine_correspondence_distance"]
    # The shipped model recorded no kernel: least squares, and a node with one refuses it.
    default_model = json.loads((REPO_ROOT / "models" / "v2_4.json").read_text())["icp_config"]
    assert "fine_kernel_scale" not in default_model
    assert icp_mismatches(default_model, ICPConfig()) == []
    assert icp_mismatches(default_model, ICPConfig(fine_kernel_scale=0.2)) == [
        "icp.fine_kernel_scale: node 0.2, model 0.0"]
    with pytest.raises(ConfigError, match="must be a mapping"):
        ICPConfig.from_record([1, 2])
