"""Tests of the simulator's platforms (car, handheld, legged, indoor), the worlds made for
them (indoor, stairwell, garage, campus, construction), moving objects and vegetation
clutter, and that the original worlds with the car give the scans they gave before."""
from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dbicp_ros import se3
from dbicp_ros.errors import ConfigError
from dbicp_ros.sim import SENSORS, WORLD_KINDS, make_trajectory, make_world
from dbicp_ros.sim.platforms import PLATFORM_FOR_WORLD, PLATFORMS, get_platform
from dbicp_ros.sim.sequence import SimulatedSequence, make_simulated_sequence

NEW_WORLDS = ("indoor", "stairwell", "garage", "campus", "construction")
# A platform that fits each world (the ICP and clearance tests use it).
FITTING_PLATFORM = PLATFORM_FOR_WORLD

# Recorded before platforms, new worlds, moving objects and vegetation existed (commit
# 872e9bf): make_world(kind, 11, 150) meshes, make_trajectory(world, 5, default_rng(4)) last
# position, and make_simulated_sequence(kind, vlp16 at 360 columns, 3, 11): its last pose's
# position, points per scan and the sum of each scan's points. The car rides on wheels and
# a suspension since the car's attitude stopped following the slope at one point (the
# forest pitched it at up to 170 deg/s): on the uneven ground of plain and forest its motion
# changed on purpose, so only their meshes are checked; on the flat corridor and street it
# is the same to the digit.
BEFORE = {
    "corridor": {"mesh_sha256": "e372a9ac43215e53f4de2cced2f274cb72132514364525b69658e6691d4c240f", "triangles": 630,
                 "last_pose_t": [4.079798007725, -0.428518542345, 1.729946840774],
                 "seq_last_pose_t": [6.489059862946, 0.259148010828, 1.729994908039],
                 "points": [5564, 5566, 5576],
                 "sums": [[-61.21528496, -1054.345285396, 54.043708829], [-174.104762319, -1188.854569324, 35.091553586],
                          [-222.065585061, -1316.508590764, 25.911422079]]},
    "plain": {"mesh_sha256": "1501b2ff908bf118b2b9adb6bc486f0e40d15317234c16d9d310854ccfb62e0e", "triangles": 61740},
    "street": {"mesh_sha256": "d312ef78469dceff5db54a2d73df170ebc6707cf269481e135ca25ccde3aacf1", "triangles": 134894,
               "last_pose_t": [4.079811686322, -0.633576201382, 1.729946840774],
               "seq_last_pose_t": [6.489077911106, 0.383968777778, 1.729994908039],
               "points": [5023, 5057, 5040],
               "sums": [[184.664077361, 1723.691437074, 5402.684876632], [-1238.245778175, 2235.289493583, 5506.00218782],
                        [-3586.833576317, 1362.818202182, 5445.117032186]]},
    "forest": {"mesh_sha256": "76a26e23ee7d16760ffd4ce0a0965434054b1274e32b477da142d8cae67931b0", "triangles": 222086},
}


def _mesh_sha256(world) -> str:
    digest = hashlib.sha256()
    for material in sorted(world.meshes):
        vertices, triangles = world.meshes[material]
        digest.update(material.encode())
        digest.update(vertices.tobytes())
        digest.update(triangles.tobytes())
    return digest.hexdigest()


def _euler_rates_deg(trajectory, step: float = 0.01) -> np.ndarray:
    """Largest |d/dt| of yaw, pitch, roll (ZYX Euler angles of T_world_sensor), deg/s, from
    the trajectory's own interpolated poses every `step` seconds."""
    start, end = trajectory.fine_times[0], trajectory.fine_times[-1]
    times = np.linspace(start, end, int((end - start) / step) + 1)
    step = times[1] - times[0]
    euler = Rotation.from_matrix(trajectory.pose_at(times)[:, :3, :3]).as_euler("ZYX")
    euler[:, 0] = np.unwrap(euler[:, 0])
    return np.degrees(np.abs(np.diff(euler, axis=0)).max(axis=0) / step)


# --- the original worlds and the car are unchanged -----------------------------------------

@pytest.mark.parametrize("kind", sorted(BEFORE))
def test_original_worlds_and_car_give_the_same_scans_as_before(kind):
    before = BEFORE[kind]
    world = make_world(kind, 11, length=150.0)
    assert _mesh_sha256(world) == before["mesh_sha256"] and world.num_triangles == before["triangles"]
    if "last_pose_t" not in before:
        return
    trajectory = make_trajectory(world, 5, np.random.default_rng(4))
    np.testing.assert_allclose(trajectory.poses[-1][:3, 3], before["last_pose_t"], atol=1e-9)
    sequence = make_simulated_sequence(kind, SENSORS["vlp16"].replace(azimuth_steps=360), 3, 11)
    np.testing.assert_allclose(sequence.gt_poses[-1][:3, 3], before["seq_last_pose_t"], atol=1e-9)
    scans = [sequence[k].points for k in range(3)]
    assert [len(points) for points in scans] == before["points"]
    np.testing.assert_allclose([points.sum(axis=0) for points in scans], before["sums"], rtol=1e-7, atol=1e-6)


# --- platforms --------------------------------------------------------------------------------

@pytest.mark.parametrize("platform, world_kind, scans", [
    ("handheld", "campus", 400), ("legged", "garage", 500), ("indoor", "indoor", 500), ("car", "street", 200)])
def test_platform_speed_and_rate_bounds(platform, world_kind, scans):
    spec = PLATFORMS[platform]
    world = make_world(world_kind, 2, length=300.0)
    trajectory = make_trajectory(world, scans, np.random.default_rng(2), platform=platform)
    lo, hi = spec.speed_range
    # Speed from the poses themselves: horizontal sensor displacement per 0.1 s.
    speed = np.linalg.norm(np.diff(trajectory.poses[:, :2, 3], axis=0), axis=1) * 10.0
    assert speed.max() <= hi + 0.15
    assert np.all((trajectory.speeds >= 0.0) & (trajectory.speeds <= hi + 1e-9))
    assert np.mean(trajectory.speeds) > lo
    if platform == "car":
        assert np.ptp(trajectory.poses[:, 2, 3]) < 0.05  # the street is flat
        return
    rates = _euler_rates_deg(trajectory)
    assert rates[0] <= spec.peak_yaw_rate_deg() + 0.5
    assert rates[1:].max() <= spec.peak_tilt_rate_deg() + 0.5
    height = trajectory.poses[:, 2, 3]
    if platform == "handheld":
        assert rates[0] <= 90.0 + 0.5 and rates[1:].max() <= 60.0 + 0.5
        assert rates[0] > 40.0 and rates[1:].min() > 15.0  # strong, fast rotations
        assert np.all(trajectory.speeds >= 0.0) and np.median(trajectory.speeds) >= lo
    else:
        # Turns on the spot: standing still while the heading swings by more than 45 deg.
        standing = trajectory.speeds < 1e-3
        assert standing.any()
        yaw = np.unwrap(np.arctan2(trajectory.poses[:, 1, 0], trajectory.poses[:, 0, 0]))
        assert np.degrees(np.ptp(yaw[standing])) > 45.0
        assert np.linalg.norm(np.diff(trajectory.poses[standing, :2, 3], axis=0), axis=1).max() < 0.02
    if platform == "legged":
        # Gait bob in height on level ground: centimetres, and at least a centimetre.
        assert 0.01 < np.ptp(height) < 0.15
    if platform == "indoor":
        assert np.ptp(height) < 1e-3  # planar on the flat floor
        tilt = np.degrees(np.arccos(np.clip(trajectory.poses[:, 2, 2], -1.0, 1.0)))
        assert tilt.max() < 0.3


def _rotation_rates_deg(trajectory) -> np.ndarray:
    """Rotation angle between consecutive scan poses over the scan period, deg/s."""
    relative = np.einsum("kji,kjl->kil", trajectory.poses[:-1, :3, :3], trajectory.poses[1:, :3, :3])
    angles = np.linalg.norm(Rotation.from_matrix(relative).as_rotvec(), axis=1)
    return np.degrees(angles) / np.diff(trajectory.stamps)


def test_rotation_scale_slows_the_handheld_turns_and_keeps_its_speeds():
    handheld = PLATFORMS["handheld"]
    calm = handheld.with_rotation_scale(0.4)
    assert handheld.with_rotation_scale(1.0) is handheld
    assert (calm.look_yaw_rate_deg, calm.look_tilt_rate_deg, calm.path_yaw_rate_deg, calm.shake_rate_deg) == (
        pytest.approx(20.0), pytest.approx((8.8, 20.8)), pytest.approx(12.0), pytest.approx(3.2))
    assert (calm.speed_range, calm.gait_height, calm.sway_deg) == (
        handheld.speed_range, handheld.gait_height, handheld.sway_deg)
    assert PLATFORMS["legged"].with_rotation_scale(0.5).turn_rate_deg == pytest.approx(30.0)
    world = make_world("campus", 2, length=300.0)
    usual = make_trajectory(world, 300, np.random.default_rng(2), platform=handheld)
    slow = make_trajectory(world, 300, np.random.default_rng(2), platform=calm)
    assert np.median(_rotation_rates_deg(slow)) < 0.6 * np.median(_rotation_rates_deg(usual))
    assert _euler_rates_deg(slow)[0] <= calm.peak_yaw_rate_deg() + 0.5
    assert _euler_rates_deg(slow)[1:].max() <= calm.peak_tilt_rate_deg() + 0.5
    assert np.all(slow.speeds <= handheld.speed_range[1] + 1e-9) and np.mean(slow.speeds) > handheld.speed_range[0]
    for bad in (0.0, -1.0, float("nan"), float("inf"), True, "fast"):
        with pytest.raises(ConfigError, match="rotation scale"):
            handheld.with_rotation_scale(bad)


@pytest.mark.parametrize("platform", sorted(PLATFORMS))
def test_platform_trajectory_is_determined_by_seed(platform):
    world = make_world("garage", 1, length=200.0)
    a = make_trajectory(world, 40, np.random.default_rng(7), platform=platform)
    b = make_trajectory(world, 40, np.random.default_rng(7), platform=platform)
    c = make_trajectory(world, 40, np.random.default_rng(8), platform=platform)
    np.testing.assert_array_equal(a.poses, b.poses)
    np.testing.assert_array_equal(a.fine_positions, b.fine_positions)
    assert not np.allclose(a.poses, c.poses)


def test_platform_rejects_bad_input():
    world = make_world("garage", 1, length=100.0)
    with pytest.raises(ConfigError, match="unknown platform"):
        make_trajectory(world, 5, np.random.default_rng(0), platform="boat")
    with pytest.raises(ConfigError, match="at most 1.8"):
        make_trajectory(world, 5, np.random.default_rng(0), platform="handheld", speed_range=(0.5, 3.0))
    with pytest.raises(ConfigError, match="at most 25"):
        make_trajectory(world, 5, np.random.default_rng(0), speed_range=(0.0, 30.0))
    with pytest.raises(ConfigError, match="mount_height"):
        make_trajectory(world, 5, np.random.default_rng(0), platform="legged", mount_height=-1.0)
    assert get_platform(PLATFORMS["legged"]) is PLATFORMS["legged"]
    # The car accepts up to 25 m/s.
    street = make_world("street", 1, length=400.0)
    fast = make_trajectory(street, 30, np.random.default_rng(0), speed_range=(20.0, 25.0))
    assert fast.speeds.max() > 15.0


# --- the new worlds ---------------------------------------------------------------------------

@pytest.mark.parametrize("kind", NEW_WORLDS)
def test_new_world_is_modest_and_its_path_has_clearance(kind):
    world = make_world(kind, 5, length=200.0)
    assert kind in WORLD_KINDS and world.kind == kind and world.path_length >= 200.0
    np.testing.assert_allclose(world.path[0], [0.0, 0.0], atol=1e-9)
    assert world.num_triangles < 150_000
    platform = PLATFORMS[FITTING_PLATFORM[kind]]
    trajectory = make_trajectory(world, 300, np.random.default_rng(5), platform=platform.name)
    origins = trajectory.poses[::3, :3, 3]
    # Horizontal rays in 16 directions, one up and one down, from the sensor along the way.
    angles = np.linspace(0.0, 2.0 * np.pi, 16, endpoint=False)
    directions = np.vstack([np.column_stack([np.cos(angles), np.sin(angles), np.zeros(16)]),
                            [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]])
    rays = np.concatenate([np.repeat(origins, len(directions), axis=0),
                           np.tile(directions, (len(origins), 1))], axis=1).astype(np.float32)
    distance = world.cast_rays(rays)["t_hit"].reshape(len(origins), len(directions))
    assert distance[:, :16].min() > 0.3  # nothing within 30 cm of the sensor sideways
    assert distance[:, 16].min() > 0.3  # nor above it
    # The walking surface is under the sensor, about the mount height down.
    np.testing.assert_allclose(distance[:, 17], platform.mount_height, atol=0.25)


def test_stairwell_path_climbs_and_the_trajectory_follows_it():
    world = make_world("stairwell", 2, length=120.0)
    assert world.path_height is not None and len(world.path_height) == len(world.path)
    assert world.path_height[-1] > 15.0 and np.all(np.diff(world.path_height) >= -1e-9)
    trajectory = make_trajectory(world, 200, np.random.default_rng(2), platform="legged")
    height = trajectory.poses[:, 2, 3]
    assert height[-1] - height[0] > 3.0
    # The sensor is the mount height (plus the gait's bob) above the path's surface.
    contact = trajectory.poses[:, :3, 3] - [0.0, 0.0, PLATFORMS["legged"].mount_height]
    from scipy.spatial import cKDTree

    # The path passes over itself once a storey: the nearest path point in 3-D.
    surface = np.column_stack([world.path, world.path_height])
    distance, _ = cKDTree(surface).query(contact)
    assert distance.max() < 0.1


def test_world_options_are_checked():
    with pytest.raises(ConfigError, match="moving_objects is made for"):
        make_world("forest", 0, length=100.0, moving_objects=3)
    with pytest.raises(ConfigError, match="vegetation is made for"):
        make_world("street", 0, length=100.0, vegetation=2)
    with pytest.raises(ConfigError, match="non-negative"):
        make_world("plain", 0, length=100.0, vegetation=-1)


# --- moving objects and vegetation ------------------------------------------------------------

def test_moving_objects_move_between_scans_and_leave_the_rest_alone():
    static = make_world("street", 3, length=200.0)
    busy = make_world("street", 3, length=200.0, moving_objects=40)
    assert _mesh_sha256(busy) == _mesh_sha256(static) and len(busy.movers) == 40
    assert {m.material for m in busy.movers} == {"car", "person"}
    trajectory = make_trajectory(static, 20, np.random.default_rng(3))
    sensor = SENSORS["vlp16"].replace(azimuth_steps=720).noiseless()
    quiet = SimulatedSequence(static, sensor, trajectory, seed=3, motion_distortion=False)
    moving = SimulatedSequence(busy, sensor, trajectory, seed=3, motion_distortion=False)
    np.testing.assert_array_equal(quiet.gt_poses, moving.gt_poses)  # ground truth: the sensor's
    changed = []
    for k in (5, 15):
        a, b = quiet.sweep(k), moving.sweep(k)
        key_a = a.ring.astype(np.int64) * 100_000 + np.round((a.time + 0.1) * 1e6).astype(np.int64)
        key_b = b.ring.astype(np.int64) * 100_000 + np.round((b.time + 0.1) * 1e6).astype(np.int64)
        common, ia, ib = np.intersect1d(key_a, key_b, return_indices=True)
        shorter = np.linalg.norm(b.points[ib], axis=1) < np.linalg.norm(a.points[ia], axis=1) - 0.05
        longer = np.linalg.norm(b.points[ib], axis=1) > np.linalg.norm(a.points[ia], axis=1) + 1e-4
        assert not longer.any()  # movers only ever occlude the static world
        changed.append(set(common[shorter]))
    assert len(changed[0]) > 20 and len(changed[1]) > 20
    assert changed[0] != changed[1]  # they moved between the two stamps
    # The same pose at two stamps: only the movers differ.
    pose = trajectory.poses[5]
    first = busy.cast_rays(_fan(pose), stamp=0.0)["t_hit"]
    later = busy.cast_rays(_fan(pose), stamp=3.0)["t_hit"]
    fixed = static.cast_rays(_fan(pose), stamp=0.0)["t_hit"]
    np.testing.assert_array_equal(fixed, static.cast_rays(_fan(pose), stamp=3.0)["t_hit"])
    assert not np.array_equal(first, later)


def _fan(pose: np.ndarray) -> np.ndarray:
    """3600 horizontal rays around the sensor at `pose`, 1 m above the road, (R, 6)."""
    angles = np.linspace(0.0, 2.0 * np.pi, 3600, endpoint=False)
    origin = pose[:3, 3] - [0.0, 0.0, 0.73]
    directions = np.column_stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)])
    return np.concatenate([np.broadcast_to(origin, directions.shape), directions], axis=1).astype(np.float32)


def test_a_mover_holding_the_sensor_is_left_out():
    from dbicp_ros.sim.movers import movers_meshes

    world = make_world("campus", 1, length=100.0, moving_objects=5)
    mover = world.movers[0]
    position, _ = mover.pose_at(2.0)
    inside = np.array([position + [0.0, 0.0, 1.0]])
    far = np.array([position + [30.0, 30.0, 1.0]])
    assert "person" not in movers_meshes([mover], 2.0, inside)
    assert len(movers_meshes([mover], 2.0, far)["person"]) == 1


@pytest.mark.parametrize("kind", ("plain", "campus", "forest"))
def test_vegetation_is_added_clutter_only(kind):
    bare = make_world(kind, 4, length=60.0)
    grown = make_world(kind, 4, length=60.0, vegetation=3)
    assert "vegetation" in grown.meshes and "vegetation" not in bare.meshes
    for material in bare.meshes:
        np.testing.assert_array_equal(bare.meshes[material][0], grown.meshes[material][0])
    vertices, triangles = grown.meshes["vegetation"]
    assert len(triangles) > 1000 and len(vertices) == 3 * len(triangles)  # triangle soup
    height = vertices[:, 2] - grown.terrain.height(vertices[:, 0], vertices[:, 1])
    assert np.percentile(height, 99) < 1.5 and height.min() > -0.3  # low, on the ground
    again = make_world(kind, 4, length=60.0, vegetation=3)
    np.testing.assert_array_equal(again.meshes["vegetation"][0], vertices)


# --- ICP on consecutive scans of every world --------------------------------------------------

@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", WORLD_KINDS)
def test_icp_converges_close_to_the_truth(kind):
    """The package's ICP (default ICPConfig) registers two consecutive simulated sweeps
    (OS1-64 at 512 columns, no motion distortion) from an initial guess 31 cm and 3.4 deg
    off to within 8 cm and 0.3 deg of the truth (1 deg in the narrow stairwell, where the
    sensor's 45 deg field of view sees little beyond the shaft's walls); along the
    corridor's axis and in the plain's x, y and yaw, which those worlds leave
    unconstrained, only to the constrained components."""
    from dbicp_ros.registration import ICPConfig, prepare_scan, register

    world = make_world(kind, 1, length=150.0)
    trajectory = make_trajectory(world, 14, np.random.default_rng(1), platform=FITTING_PLATFORM[kind])
    sensor = SENSORS["os1_64"].replace(azimuth_steps=512)
    sequence = SimulatedSequence(world, sensor, trajectory, seed=1, motion_distortion=False)
    config = ICPConfig()
    reference, reading = (prepare_scan(sequence[k].points, config, np.random.default_rng(k)) for k in (12, 13))
    T = trajectory.relative_poses()[12]
    T_init = T @ se3.exp(np.array([0.25, -0.15, 0.10, 0.02, -0.02, 0.05]))
    result = register(reading, reference, T_init, config)
    xi = se3.xi_error(result.T_hat, T)
    print(kind, json.dumps({"xi_cm_deg": [*np.round(xi[:3] * 100, 2), *np.round(np.degrees(xi[3:]), 3)]}))
    if kind == "corridor":
        axis = trajectory.poses[13][:3, :3].T @ [1.0, 0.0, 0.0]
        across = xi[:3] - (xi[:3] @ axis) * axis
        assert np.linalg.norm(across) < 0.03 and np.degrees(np.linalg.norm(xi[3:])) < 0.3
    elif kind == "plain":
        assert abs(xi[2]) < 0.03 and np.degrees(np.abs(xi[3:5])).max() < 0.3
    else:
        rotation_tolerance = 1.0 if kind == "stairwell" else 0.3
        assert np.linalg.norm(xi[:3]) < 0.08 and np.degrees(np.linalg.norm(xi[3:])) < rotation_tolerance


# --- the command lines and the data set's simulated sources ----------------------------------

def _assert_kitti_scan_is(out, index: int, expected: SimulatedSequence) -> None:
    """Scan `index` that `dbicp sim` wrote under out/kitti holds the points of `expected`'s."""
    written = np.fromfile(out / "kitti" / "velodyne" / f"{index:06d}.bin", dtype="<f4").reshape(-1, 4)
    np.testing.assert_allclose(written[:, :3], expected[index].points, atol=1e-5)


def test_dbicp_sim_platform_world_options(tmp_path, capsys):
    from dbicp_ros.cli import main

    out = tmp_path / "campus"
    code = main(["sim", "--world", "campus", "--sim-platform", "handheld", "--sim-moving-objects", "4",
                 "--sim-vegetation", "1", "--sensor", "vlp16", "--azimuth-steps", "180", "--scans", "2",
                 "--seed", "1", "--out", str(out), "--format", "kitti"])
    assert code == 0
    metadata = json.loads((out / "sim.json").read_text())
    assert metadata["platform"] == "handheld" and metadata["environment"] == "campus"
    assert metadata["trajectory"]["speed_range_mps"] == [0.5, 1.8]
    assert metadata["trajectory"]["mount_height_m"] == PLATFORMS["handheld"].mount_height
    assert metadata["world"]["moving_objects"] == 4 and metadata["world"]["vegetation_per_100m2"] == 1
    expected = make_simulated_sequence("campus", SENSORS["vlp16"].replace(azimuth_steps=180), 2, 1,
                                       platform="handheld", moving_objects=4, vegetation=1,
                                       world_length=metadata["world"]["length_m"])
    _assert_kitti_scan_is(out, 1, expected)
    capsys.readouterr()
    assert main(["sim", "--sim-platform", "handheld", "--max-speed", "3", "--scans", "2",
                 "--out", str(tmp_path / "fast")]) == 2
    assert "at most 1.8" in capsys.readouterr().err
    assert main(["sim", "--world", "street", "--sim-vegetation", "2", "--scans", "2",
                 "--out", str(tmp_path / "street")]) == 2
    assert "vegetation is made for" in capsys.readouterr().err


def test_dbicp_sim_rotation_scale(tmp_path, capsys):
    from dbicp_ros.cli import main

    out = tmp_path / "calm"
    assert main(["sim", "--world", "campus", "--sim-platform", "handheld", "--rotation-scale", "0.4",
                 "--sensor", "vlp16", "--azimuth-steps", "180", "--scans", "3", "--seed", "1",
                 "--out", str(out), "--format", "kitti"]) == 0
    metadata = json.loads((out / "sim.json").read_text())
    assert metadata["platform"] == "handheld" and metadata["platform_rotation_scale"] == 0.4
    expected = make_simulated_sequence("campus", SENSORS["vlp16"].replace(azimuth_steps=180), 3, 1,
                                       platform="handheld", rotation_scale=0.4,
                                       world_length=metadata["world"]["length_m"])
    usual = make_simulated_sequence("campus", SENSORS["vlp16"].replace(azimuth_steps=180), 3, 1,
                                    platform="handheld", world_length=metadata["world"]["length_m"])
    assert not np.allclose(expected.gt_poses, usual.gt_poses)
    _assert_kitti_scan_is(out, 2, expected)
    capsys.readouterr()
    assert main(["sim", "--sim-platform", "handheld", "--rotation-scale", "0", "--scans", "2",
                 "--out", str(tmp_path / "none")]) == 2
    assert "rotation scale must be a positive number" in capsys.readouterr().err


def test_dataset_sources_record_the_platform_and_options():
    import argparse

    from dbicp_ros.commands.dataset import add_parser, settings_from_args
    from dbicp_ros.dataset.sources import SimulatedSource, source_from_dict

    car = SimulatedSource(world="street", sensor="vlp16", num_scans=3, seed=2)
    # A car source's description is the one data sets were built with before platforms existed.
    assert car.to_dict() == {"kind": "sim", "world": "street", "sensor": "vlp16", "num_scans": 3, "seed": 2,
                             "speed_range": [0.0, 15.0], "motion_distortion": True, "environment": "street",
                             "censi_noise_std": SENSORS["vlp16"].range_noise_std}
    walker = SimulatedSource(world="campus", sensor="vlp16", num_scans=3, seed=2, platform="handheld",
                             moving_objects=3, vegetation=1)
    spec = walker.to_dict()
    assert (spec["platform"], spec["moving_objects"], spec["vegetation"], spec["speed_range"]) == (
        "handheld", 3, 1, [0.5, 1.8])
    assert source_from_dict(spec) == walker and walker.name == "sim-campus-vlp16-handheld-seed2"
    sequence = walker.open()
    assert len(sequence.world.movers) == 3 and "vegetation" in sequence.world.meshes
    np.testing.assert_array_equal(sequence.gt_poses, make_simulated_sequence(
        "campus", SENSORS["vlp16"], 3, 2, platform="handheld", moving_objects=3, vegetation=1).gt_poses)
    with pytest.raises(ConfigError, match="at most 1.2"):
        SimulatedSource(world="indoor", platform="indoor", speed_range=(0.0, 3.0))
    with pytest.raises(ConfigError, match="moving_objects is made for"):
        SimulatedSource(world="garage", moving_objects=2)

    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers())
    settings = settings_from_args(parser.parse_args([
        "dataset", "--output", "unused", "--sim-world", "street", "garage", "--sim-platform", "car", "legged",
        "--sim-moving-objects", "6", "--sim-sensor", "vlp16"]))
    described = [(s.world, s.platform, s.moving_objects, s.speed_range) for s in settings.sources]
    assert described == [("street", "car", 6, (0.0, 15.0)), ("street", "legged", 6, (0.3, 1.5)),
                         ("garage", "car", 0, (0.0, 15.0)), ("garage", "legged", 0, (0.3, 1.5))]
    settings = settings_from_args(parser.parse_args([
        "dataset", "--output", "unused", "--sim-world", "campus", "--sim-platform", "handheld",
        "--sim-max-speed", "1.2"]))
    assert settings.sources[0].speed_range == (0.5, 1.2)
    calm = SimulatedSource(world="campus", sensor="vlp16", num_scans=3, seed=2, platform="handheld",
                           rotation_scale=0.4)
    assert calm.to_dict()["rotation_scale"] == 0.4 and "rotation_scale" not in walker.to_dict()
    assert source_from_dict(calm.to_dict()) == calm and calm.name == "sim-campus-vlp16-handheld-turns0.4-seed2"
    np.testing.assert_array_equal(calm.open().gt_poses, make_simulated_sequence(
        "campus", SENSORS["vlp16"], 3, 2, platform="handheld", rotation_scale=0.4).gt_poses)
    with pytest.raises(ConfigError, match="rotation scale"):
        SimulatedSource(world="campus", platform="handheld", rotation_scale=-0.5)
    settings = settings_from_args(parser.parse_args([
        "dataset", "--output", "unused", "--sim-world", "campus", "--sim-platform", "handheld",
        "--sim-rotation-scale", "0.5"]))
    assert settings.sources[0].rotation_scale == 0.5
