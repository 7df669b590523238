"""Tests of the LiDAR simulator (dbicp_ros.sim): worlds, sensors, trajectories, ray
casting, writers, preview and the `dbicp sim` command."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dbicp_ros.sim import (SENSORS, WORLD_KINDS, make_trajectory, make_world, simulate_scan,
                           simulate_sweep)
from dbicp_ros.sim.platforms import PLATFORMS
from dbicp_ros.sim.terrain import Terrain
from dbicp_ros.sim.trajectory import suspension_response, wheel_ground_attitude


def _translation(x, y, z):
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


# --- worlds ---------------------------------------------------------------------------

@pytest.mark.parametrize("kind", WORLD_KINDS)
def test_world_is_determined_by_seed(kind):
    a, b = make_world(kind, 7, length=150.0), make_world(kind, 7, length=150.0)
    c = make_world(kind, 8, length=150.0)
    assert a.meshes.keys() == b.meshes.keys()
    for material in a.meshes:
        np.testing.assert_array_equal(a.meshes[material][0], b.meshes[material][0])
        np.testing.assert_array_equal(a.meshes[material][1], b.meshes[material][1])
    np.testing.assert_array_equal(a.path, b.path)
    assert a.path_length >= 150.0
    differs = a.meshes.keys() != c.meshes.keys() or any(
        a.meshes[m][0].shape != c.meshes[m][0].shape or not np.array_equal(a.meshes[m][0], c.meshes[m][0])
        for m in a.meshes)
    assert differs


def test_make_world_rejects_bad_input():
    with pytest.raises(ValueError, match="unknown world kind"):
        make_world("moon", 0)
    with pytest.raises(ValueError, match="length"):
        make_world("plain", 0, length=5.0)


def test_corridor_has_no_feature_along_its_axis():
    world = make_world("corridor", 1, length=200.0)
    sensor = SENSORS["vlp16"].noiseless()
    a = simulate_scan(world, sensor, _translation(50.0, 0.0, 1.5), np.random.default_rng(0))
    b = simulate_scan(world, sensor, _translation(57.0, 0.0, 1.5), np.random.default_rng(0))
    # Moving 7 m along the axis changes nothing the sensor sees within its range.
    near_a = a[np.linalg.norm(a, axis=1) < 40.0]
    near_b = b[np.linalg.norm(b, axis=1) < 40.0]
    assert abs(len(near_a) - len(near_b)) <= 0.001 * len(near_a)
    np.testing.assert_allclose(np.sort(near_a[:, 1]), np.sort(near_b[:, 1]), atol=1e-3)


# --- sensors and ray casting ----------------------------------------------------------

def test_scan_is_determined_by_seed(street, street_trajectory):
    sensor, T = SENSORS["hdl32"], street_trajectory.poses[3]
    a = simulate_scan(street, sensor, T, np.random.default_rng(11))
    b = simulate_scan(street, sensor, T, np.random.default_rng(11))
    c = simulate_scan(street, sensor, T, np.random.default_rng(12))
    np.testing.assert_array_equal(a, b)
    assert a.shape != c.shape or not np.array_equal(a, c)


@pytest.mark.parametrize("name, low, high", [
    ("hdl64", 100_000, 130_000), ("hdl32", 25_000, 34_700), ("vlp16", 18_000, 28_800),
    ("os1_64", 45_000, 65_536)])
def test_scan_size_and_ranges_are_plausible(street, street_trajectory, name, low, high):
    sensor = SENSORS[name]
    points = simulate_scan(street, sensor, street_trajectory.poses[10], np.random.default_rng(0))
    assert points.dtype == np.float64 and points.shape[1] == 3
    assert low <= len(points) <= high
    ranges = np.linalg.norm(points, axis=1)
    assert ranges.min() >= sensor.min_range and ranges.max() <= sensor.max_range


@pytest.mark.parametrize("name", sorted(name for name, sensor in SENSORS.items() if sensor.spinning))
def test_beam_elevations_match_the_model(street, street_trajectory, name):
    sensor = SENSORS[name].replace(beam_jitter_std_deg=0.0)
    scan = simulate_sweep(street, sensor, street_trajectory.poses[5], np.random.default_rng(0),
                          street_trajectory.pose_at, street_trajectory.stamps[5])
    elevation = np.degrees(np.arctan2(scan.points[:, 2], np.linalg.norm(scan.points[:, :2], axis=1)))
    expected = np.asarray(sensor.elevations_deg)[scan.ring]
    np.testing.assert_allclose(elevation, expected, atol=1e-9)
    # Most beams see something in a street.
    assert len(np.unique(scan.ring)) >= 0.8 * sensor.num_beams


def test_hdl64_layout_spans_the_kitti_field_of_view():
    elevations = np.asarray(SENSORS["hdl64"].elevations_deg)
    assert len(elevations) == 64
    assert elevations.max() == pytest.approx(2.0, abs=0.05)
    assert elevations.min() == pytest.approx(-24.9, abs=0.1)
    assert len(SENSORS["hdl32"].elevations_deg) == 32 and min(SENSORS["hdl32"].elevations_deg) == pytest.approx(-30.67)
    np.testing.assert_allclose(np.diff(SENSORS["vlp16"].elevations_deg), 2.0)


def test_range_noise_has_the_configured_std(street, street_trajectory):
    clean = SENSORS["vlp16"].noiseless()
    noisy = clean.replace(range_noise_std=0.03)
    T = street_trajectory.poses[8]
    a = simulate_sweep(street, clean, T, np.random.default_rng(4))
    b = simulate_sweep(street, noisy, T, np.random.default_rng(4))
    # Same rays (same draws) -> compare return by return along the ray.
    key_a = a.ring.astype(np.int64) * 10_000 + np.round((a.time + 0.05) * 1e5).astype(np.int64)
    key_b = b.ring.astype(np.int64) * 10_000 + np.round((b.time + 0.05) * 1e5).astype(np.int64)
    common, ia, ib = np.intersect1d(key_a, key_b, return_indices=True)
    assert len(common) > 0.99 * len(a)
    delta = np.linalg.norm(b.points[ib], axis=1) - np.linalg.norm(a.points[ia], axis=1)
    assert np.std(delta) == pytest.approx(0.03, rel=0.05)
    assert abs(np.mean(delta)) < 0.002


def test_elevation_bias_bends_the_floor():
    world = make_world("corridor", 1, length=200.0)
    height = 1.5
    sensor = SENSORS["hdl64"].noiseless().replace(elevation_bias_deg=0.2, azimuth_steps=90)
    scan = simulate_sweep(world, sensor, _translation(50.0, 0.0, height), np.random.default_rng(0))
    forward = np.abs(np.arctan2(scan.points[:, 1], scan.points[:, 0])) < 0.05  # floor ahead
    ring = scan.ring[forward]
    elevation = np.radians(np.asarray(sensor.elevations_deg)[ring])
    ranges = np.linalg.norm(scan.points[forward], axis=1)
    on_floor = elevation < np.radians(-12.0)  # steep beams hit the floor before the walls
    assert on_floor.sum() >= 20
    # The true beam is 0.2 deg higher than reported, so it reaches the floor farther away.
    np.testing.assert_allclose(ranges[on_floor], height / np.sin(-(elevation[on_floor] + np.radians(0.2))),
                               rtol=1e-5)


def test_per_laser_range_offsets_are_fixed_for_the_unit(street, street_trajectory):
    clean = SENSORS["vlp16"].noiseless()
    unit = clean.replace(beam_range_offset_std=0.05, calibration_seed=3)
    _, offsets = unit.beam_errors()
    np.testing.assert_array_equal(offsets, unit.replace().beam_errors()[1])  # same unit, same errors
    assert not np.array_equal(offsets, unit.replace(calibration_seed=4).beam_errors()[1])
    T = street_trajectory.poses[8]
    a = simulate_sweep(street, clean, T, np.random.default_rng(4))
    b = simulate_sweep(street, unit, T, np.random.default_rng(4))
    assert len(a) == len(b)  # no return crosses a range limit here
    delta = np.linalg.norm(b.points, axis=1) - np.linalg.norm(a.points, axis=1)
    np.testing.assert_allclose(delta, offsets[a.ring], atol=1e-6)


def test_dropouts_remove_the_configured_fraction(street, street_trajectory):
    clean = SENSORS["hdl32"].noiseless()
    T = street_trajectory.poses[8]
    full = len(simulate_scan(street, clean, T, np.random.default_rng(1)))
    dropped = len(simulate_scan(street, clean.replace(dropout_prob=0.2), T, np.random.default_rng(1)))
    assert dropped / full == pytest.approx(0.8, abs=0.01)


def test_sensor_catalogue_has_the_layouts_users_have():
    for family, half_fov in (("os0", 45.0), ("os1", 22.5), ("os2", 11.25)):
        for beams in (32, 64, 128):
            sensor = SENSORS[f"{family}_{beams}"]
            assert sensor.num_beams == beams and sensor.fixed_columns
            assert min(sensor.elevations_deg) == pytest.approx(-half_fov)
            assert max(sensor.elevations_deg) == pytest.approx(half_fov)
    for name, beams, low, high in (("vlp32c", 32, -25.0, 15.0), ("hesai_xt32", 32, -16.0, 15.0),
                                   ("hesai_p64", 64, -25.0, 15.0)):
        sensor = SENSORS[name]
        assert sensor.num_beams == beams and not sensor.fixed_columns
        assert min(sensor.elevations_deg) == pytest.approx(low) and max(sensor.elevations_deg) == pytest.approx(high)
        assert len(set(sensor.elevations_deg)) == beams


def test_at_rate_halves_the_columns_of_a_fixed_firing_rate_only():
    velodyne, ouster = SENSORS["hdl64"], SENSORS["os1_128"]
    assert velodyne.at_rate(10.0) == velodyne
    assert velodyne.at_rate(20.0).azimuth_steps == round(velodyne.azimuth_steps / 2)
    assert velodyne.at_rate(20.0).sweep_period == pytest.approx(0.05)
    assert ouster.at_rate(20.0).azimuth_steps == ouster.azimuth_steps
    with pytest.raises(ValueError, match="rate"):
        velodyne.at_rate(0.0)


def test_randomised_sensor_draws_every_effect_within_its_range():
    from dataclasses import fields

    from dbicp_ros.sim.sensors import NoiseRanges, randomised_sensor

    base = SENSORS["hesai_p64"]
    draws = [randomised_sensor(base, np.random.default_rng(seed)) for seed in range(40)]
    assert randomised_sensor(base, np.random.default_rng(3)) == draws[3]
    for field in fields(NoiseRanges):
        low, high = getattr(NoiseRanges(), field.name)
        values = np.array([getattr(d, field.name) for d in draws])
        assert values.min() >= low and values.max() <= high, field.name
        assert values.std() > 0.1 * (high - low) / np.sqrt(12) or field.name in ("range_noise_std", "mixed_pixel_prob")
    assert len({d.calibration_seed for d in draws}) == len(draws)
    assert all(d.elevations_deg == base.elevations_deg and d.azimuth_steps == base.azimuth_steps for d in draws)
    noise = np.array([d.range_noise_std for d in draws])
    assert noise.min() < 0.012 and noise.max() > 0.04  # log-uniform over [0.5, 8] cm


def test_randomised_layout_stretches_shifts_and_thins_a_spinning_sensor():
    from dbicp_ros.sim.sensors import LayoutRanges, randomised_layout

    ranges = LayoutRanges()
    for name in ("hdl64", "os1_128", "hesai_xt32", "vlp16"):
        base = SENSORS[name]
        base_el = np.sort(base.elevations_deg)
        draws = [randomised_layout(base, np.random.default_rng(seed)) for seed in range(40)]
        assert randomised_layout(base, np.random.default_rng(7)) == draws[7]  # one draw per seed
        spans = np.array([np.ptp(d.elevations_deg) for d in draws]) / np.ptp(base_el)
        assert spans.min() >= ranges.fov_scale[0] - 1e-9 and spans.max() <= ranges.fov_scale[1] + 1e-9
        assert spans.min() < 0.8 and spans.max() > 1.3  # the field of view does vary
        counts = {len(d.elevations_deg) for d in draws}
        if len(base_el) >= 2 * ranges.min_beams:
            assert counts == {len(base_el), len(base_el) // 2}  # every second beam, from the lowest
        else:
            assert counts == {len(base_el)}  # never below min_beams
        for d in draws:
            assert np.all(np.abs(d.elevations_deg) <= ranges.max_elevation_deg)
            assert np.all(np.diff(np.sort(d.elevations_deg)) > 0)  # distinct beams
            assert 0.5 * base.azimuth_steps - 1 <= d.azimuth_steps <= 1.5 * base.azimuth_steps + 1
            # the measurement effects are the sensor's own (randomised_sensor draws those)
            assert (d.range_noise_std, d.calibration_seed, d.name) == (base.range_noise_std, base.calibration_seed, base.name)
    assert randomised_layout(SENSORS["livox_avia"], np.random.default_rng(0)) == SENSORS["livox_avia"]


def test_a_randomised_layout_sequence_scans_with_its_drawn_layout(tmp_path):
    from dbicp_ros.sim.recording import record_simulation
    from dbicp_ros.sim.sequence import sequence_sensor

    recording = record_simulation(tmp_path / "out", "corridor", SENSORS["os1_64"], 2, 4, output_format="kitti",
                                  randomise_layout=True, world_length=300.0)
    drawn = sequence_sensor(SENSORS["os1_64"], 4, 10.0, randomise_layout=True)
    assert recording.metadata["randomise_layout"] is True
    assert recording.metadata["sensor"]["elevations_deg"] == pytest.approx(list(drawn.elevations_deg))
    assert drawn.elevations_deg != SENSORS["os1_64"].elevations_deg
    scan = np.fromfile(next((tmp_path / "out" / "kitti").rglob("*.bin")), dtype=np.float32).reshape(-1, 4)
    elevation = np.degrees(np.arctan2(scan[:, 2], np.hypot(scan[:, 0], scan[:, 1])))
    low, high = min(drawn.elevations_deg), max(drawn.elevations_deg)
    assert np.percentile(elevation, 1) > low - 1.0 and np.percentile(elevation, 99) < high + 1.0


def test_mixed_pixels_return_short_of_the_surface(street, street_trajectory):
    clean = SENSORS["hdl32"].noiseless()
    T = street_trajectory.poses[8]
    a = simulate_sweep(street, clean, T, np.random.default_rng(4))
    b = simulate_sweep(street, clean.replace(mixed_pixel_prob=0.2), T, np.random.default_rng(4))
    assert len(b) <= len(a)  # a mixed pixel nearer than min_range is lost
    range_a = {(int(r), float(t)): np.linalg.norm(p) for r, t, p in zip(a.ring, a.time, a.points)}
    shorter = [np.linalg.norm(p) < range_a[(int(r), float(t))] - 1e-6
               for r, t, p in zip(b.ring, b.time, b.points) if (int(r), float(t)) in range_a]
    assert np.mean(shorter) == pytest.approx(0.2, abs=0.03)


def test_low_intensity_dropout_takes_dark_returns_first(street, street_trajectory):
    clean = SENSORS["hdl32"].noiseless()
    T = street_trajectory.poses[8]
    full = simulate_sweep(street, clean, T, np.random.default_rng(2))
    dark = simulate_sweep(street, clean.replace(low_intensity_dropout_prob=1.0, low_intensity=0.1), T,
                          np.random.default_rng(2))
    assert len(dark) < len(full)
    assert np.mean(dark.intensity < 0.05) < 0.5 * np.mean(full.intensity < 0.05)
    assert np.all(np.isin(dark.intensity, full.intensity))


def test_randomised_sequence_records_its_drawn_sensor(tmp_path):
    from dbicp_ros.sim.recording import record_simulation
    from dbicp_ros.sim.sequence import sequence_sensor

    recording = record_simulation(tmp_path / "out", "corridor", SENSORS["vlp16"], 2, 4, output_format="kitti",
                                  randomise_noise=True, world_length=300.0)
    drawn = sequence_sensor(SENSORS["vlp16"], 4, 10.0, randomise_noise=True)
    assert recording.metadata["randomise_noise"] is True
    assert recording.metadata["sensor"]["range_noise_std"] == pytest.approx(drawn.range_noise_std)
    assert drawn.range_noise_std != SENSORS["vlp16"].range_noise_std


def test_motion_distortion_changes_a_moving_scan_only(street, street_trajectory):
    sensor = SENSORS["vlp16"].noiseless()
    k = 12
    T, stamp = street_trajectory.poses[k], street_trajectory.stamps[k]
    assert street_trajectory.speeds[k] > 5.0
    still = simulate_scan(street, sensor, T, np.random.default_rng(0))
    static = simulate_scan(street, sensor, T, np.random.default_rng(0),
                           pose_at=lambda times: np.broadcast_to(T, (len(times), 4, 4)), stamp=stamp)
    moving = simulate_sweep(street, sensor, T, np.random.default_rng(0),
                            pose_at=street_trajectory.pose_at, stamp=stamp)
    np.testing.assert_array_equal(still, static)
    assert moving.points.shape != still.shape or np.abs(moving.points - still).max() > 0.1
    # Returns fired at the reference time (forward column) see the undistorted world.
    forward = np.abs(moving.time) < 0.002
    assert forward.sum() > 10
    world_points = moving.points[forward] @ T[:3, :3].T + T[:3, 3]
    distances = np.min(np.linalg.norm(
        world_points[:, None, :] - (still @ T[:3, :3].T + T[:3, 3])[None, ::7, :], axis=2), axis=1)
    assert np.median(distances) < 0.3


def test_simulate_rejects_bad_pose(street):
    with pytest.raises(ValueError, match="T_world_sensor"):
        simulate_scan(street, SENSORS["vlp16"], np.eye(3), np.random.default_rng(0))
    with pytest.raises(ValueError, match="rng"):
        simulate_scan(street, SENSORS["vlp16"], np.eye(4), 0)
    with pytest.raises(ValueError, match="min_range"):
        SENSORS["vlp16"].replace(min_range=200.0)


# --- trajectories ---------------------------------------------------------------------

def test_trajectory_rate_speed_and_attitude(street_trajectory):
    trajectory = street_trajectory
    np.testing.assert_allclose(np.diff(trajectory.stamps), 0.1)
    steps = np.linalg.norm(np.diff(trajectory.poses[:, :3, 3], axis=0), axis=1)
    assert np.all(steps <= 15.0 * 0.1 + 1e-6)
    assert np.all((trajectory.speeds >= 0.0) & (trajectory.speeds <= 12.0 + 1e-9))
    np.testing.assert_allclose(trajectory.pose_at(trajectory.stamps), trajectory.poses)
    R = trajectory.poses[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    tilt = np.degrees(np.arccos(np.clip(R[:, 2, 2], -1, 1)))  # angle of body z from vertical
    assert tilt.max() < 3.0
    relative = trajectory.relative_poses()
    np.testing.assert_allclose(trajectory.poses[:-1] @ relative, trajectory.poses[1:], atol=1e-9)


def test_trajectory_turns_in_the_street_and_follows_terrain():
    world = make_world("street", 3, length=600.0)
    trajectory = make_trajectory(world, 400, np.random.default_rng(2), speed_range=(5.0, 15.0))
    yaw = np.unwrap(np.arctan2(trajectory.poses[:, 1, 0], trajectory.poses[:, 0, 0]))
    assert np.ptp(yaw) > np.radians(80)  # took at least one 90-degree corner
    forest = make_world("forest", 2, length=200.0)
    trajectory = make_trajectory(forest, 50, np.random.default_rng(2), mount_height=1.5)
    # The body's ground reference point, 1.5 m below the sensor along the body z axis, rides
    # within the suspension's travel of the mean height under the four wheels, and follows
    # the ground's hills.
    car = PLATFORMS["car"]
    reference = trajectory.poses[:, :3, 3] - 1.5 * trajectory.poses[:, :3, 2]
    yaw = np.arctan2(trajectory.poses[:, 1, 0], trajectory.poses[:, 0, 0])
    under_wheels, _, _ = wheel_ground_attitude(forest, reference[:, :2], yaw, car)
    assert np.abs(reference[:, 2] - under_wheels).max() < 0.15
    assert np.ptp(under_wheels) > 0.2  # uneven ground
    assert np.corrcoef(reference[:, 2], under_wheels)[0, 1] > 0.9


def test_wheels_on_a_tilted_plane_give_its_slope():
    # A plane rising 0.1 m per metre along x: a car heading +x pitches nose up by
    # arctan(0.1); heading +y it rolls left side down (the ground rises to its right).
    plane = Terrain(amplitudes=np.array([1000.0]), wave_vectors=np.array([[1e-4, 0.0]]),
                    phases=np.array([0.0]))
    world = SimpleNamespace(terrain=plane)
    car = PLATFORMS["car"]
    xy = np.array([[0.0, 0.0], [0.0, 0.0]])
    height, pitch, roll = wheel_ground_attitude(world, xy, np.array([0.0, np.pi / 2]), car)
    np.testing.assert_allclose(height, 0.0, atol=1e-6)
    np.testing.assert_allclose(pitch, [-np.arctan(0.1), 0.0], atol=1e-6)
    np.testing.assert_allclose(roll, [0.0, -np.arctan(0.1)], atol=1e-6)


def test_suspension_passes_slow_ground_and_soaks_up_fast_bumps():
    dt = 1.0 / 200.0
    t = np.arange(0.0, 20.0, dt)
    car = PLATFORMS["car"]
    ground = np.column_stack([np.sin(2 * np.pi * 0.1 * t), np.sin(2 * np.pi * 6.0 * t)])
    body = suspension_response(ground, dt, car.suspension_frequency_hz, car.suspension_damping)
    settled = t > 5.0
    slow, fast = (np.ptp(body[settled, c]) / np.ptp(ground[settled, c]) for c in range(2))
    assert 0.97 < slow < 1.03  # a hill: the body follows it
    assert fast < 0.25  # 6 Hz bumps, 4.6 times the natural frequency
    np.testing.assert_allclose(body[0], ground[0])  # starts at rest on the ground


def test_the_car_slows_for_rough_ground_and_tilts_like_a_car():
    # The forest's small terrain waves (4-15 m) tilted a car on one contact point at up to
    # 170 deg/s; on its wheels, slowing for bumps, its pitch and roll rates stay those of a car.
    car = PLATFORMS["car"]
    for seed in (953, 954):
        forest = make_world("forest", seed, length=400.0)
        trajectory = make_trajectory(forest, 60, np.random.default_rng(seed))
        times = np.linspace(trajectory.stamps[0], trajectory.stamps[-1], 600)
        euler = Rotation.from_matrix(trajectory.pose_at(times)[:, :3, :3]).as_euler("ZYX")
        tilt_rates = np.degrees(np.abs(np.diff(euler[:, 1:], axis=0)) / (times[1] - times[0]))
        assert np.median(tilt_rates) < car.max_tilt_rate_deg
        assert np.percentile(tilt_rates, 95) < 2.0 * car.max_tilt_rate_deg
        assert np.median(trajectory.speeds) < 6.0  # slower than on the plain roads
    plain = make_world("plain", 953, length=400.0)
    assert np.median(make_trajectory(plain, 60, np.random.default_rng(953)).speeds) > 6.0


def test_trajectory_rejects_bad_input(street):
    with pytest.raises(ValueError, match="num_scans"):
        make_trajectory(street, 0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="speed_range"):
        make_trajectory(street, 5, np.random.default_rng(0), speed_range=(5.0, 1.0))
    with pytest.raises(ValueError, match="larger length"):
        make_trajectory(make_world("plain", 0, length=50.0), 100, np.random.default_rng(0),
                        speed_range=(10.0, 15.0))
    trajectory = make_trajectory(street, 3, np.random.default_rng(0))
    with pytest.raises(ValueError, match="outside"):
        trajectory.pose_at([100.0])


# --- simulated sequence, writers, preview, command line --------------------------------

@pytest.fixture(scope="module")
def small_sequence(street, street_trajectory):
    from dbicp_ros.sim.sequence import SimulatedSequence

    sensor = SENSORS["vlp16"].replace(azimuth_steps=600)
    return SimulatedSequence(street, sensor, street_trajectory, seed=9)


def test_simulated_sequence_is_a_scan_sequence(small_sequence):
    from dbicp_ros.readers.scan import relative_motion

    assert len(small_sequence) == 30
    later = small_sequence[4]
    first = small_sequence[0]
    again = small_sequence[4]
    np.testing.assert_array_equal(later.points, again.points)  # independent of read order
    assert first.points.shape != later.points.shape or not np.array_equal(first.points, later.points)
    assert set(later.extra) == {"intensity", "ring", "time"}
    assert np.all((later.extra["intensity"] >= 0) & (later.extra["intensity"] <= 1))
    assert later.extra["intensity"].max() > 0.1
    T = relative_motion(small_sequence, 3, 4)
    np.testing.assert_allclose(T, small_sequence.trajectory.relative_poses()[3], atol=1e-12)


def test_kitti_folder_round_trip(tmp_path, small_sequence):
    from dbicp_ros.sim.writers import KITTI_TR, write_kitti_sequence

    sweeps = [small_sequence.sweep(k) for k in range(5)]
    assert write_kitti_sequence(tmp_path, sweeps) == 5
    for k, sweep in enumerate(sweeps):
        cloud = np.fromfile(tmp_path / "velodyne" / f"{k:06d}.bin", dtype=np.float32).reshape(-1, 4)
        np.testing.assert_allclose(cloud[:, :3], sweep.points, atol=1e-4)
        np.testing.assert_allclose(cloud[:, 3], sweep.intensity)
    calib = {line.split(":")[0]: np.array(line.split(":")[1].split(), dtype=float)
             for line in (tmp_path / "calib.txt").read_text().splitlines()}
    assert {"P0", "P1", "P2", "P3", "Tr"} <= calib.keys()
    Tr = np.vstack([calib["Tr"].reshape(3, 4), [0, 0, 0, 1]])
    np.testing.assert_allclose(Tr, KITTI_TR, atol=1e-11)
    cam = np.loadtxt(tmp_path / "poses.txt").reshape(-1, 3, 4)
    cam = np.concatenate([cam, np.tile([[[0, 0, 0, 1.0]]], (len(cam), 1, 1))], axis=1)
    np.testing.assert_allclose(cam[0], np.eye(4), atol=1e-12)
    lidar = np.linalg.inv(Tr) @ cam @ Tr
    truth = np.linalg.inv(sweeps[0].T_world_sensor) @ np.stack([s.T_world_sensor for s in sweeps])
    np.testing.assert_allclose(lidar, truth, atol=1e-9)
    times = np.loadtxt(tmp_path / "times.txt")
    np.testing.assert_allclose(times, np.arange(5) * 0.1, atol=1e-9)
    # The project's KITTI reader sees the same scans and poses.
    from dbicp_ros.readers.kitti import KittiSequence

    read = KittiSequence(tmp_path)
    assert len(read) == 5
    np.testing.assert_allclose(read.gt_poses, truth, atol=1e-9)
    np.testing.assert_allclose(read[2].points, sweeps[2].points, atol=1e-4)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_rosbag2_round_trip(tmp_path, small_sequence, storage):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    from dbicp_ros import se3
    from dbicp_ros.pointcloud2 import read_points
    from dbicp_ros.sim.writers import write_rosbag2

    sweeps = [small_sequence.sweep(k) for k in range(4)]
    twists = small_sequence.trajectory.twist_at(small_sequence.stamps[:4])
    bag = tmp_path / "bag"
    assert write_rosbag2(bag, sweeps, "velodyne", storage=storage, twists=twists) == 4
    typestore = get_typestore(Stores.ROS2_JAZZY)
    clouds, odometry = [], []
    suffix = {"sqlite3": ".db3", "mcap": ".mcap"}[storage]
    assert len(list(bag.glob(f"*{suffix}"))) == 1
    with Reader(bag) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        assert counts == {"/points": 4, "/ground_truth": 4}
        for connection, timestamp, raw in reader.messages():
            msg = typestore.deserialize_cdr(raw, connection.msgtype)
            stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            assert stamp_ns == timestamp
            (clouds if connection.topic == "/points" else odometry).append(msg)
    for sweep, cloud, odom, twist in zip(sweeps, clouds, odometry, twists):
        assert cloud.header.frame_id == "velodyne"
        decoded = read_points(cloud, ("x", "y", "z", "intensity", "ring", "time"))
        np.testing.assert_allclose(decoded[:, :3], sweep.points, atol=1e-4)
        np.testing.assert_array_equal(decoded[:, 4], sweep.ring)
        np.testing.assert_allclose(decoded[:, 5], sweep.time, atol=1e-7)
        assert (odom.header.frame_id, odom.child_frame_id) == ("map", "velodyne")
        p, q = odom.pose.pose.position, odom.pose.pose.orientation
        np.testing.assert_allclose([p.x, p.y, p.z], sweep.T_world_sensor[:3, 3], atol=1e-9)
        np.testing.assert_allclose(se3.quaternion_to_rotation([q.x, q.y, q.z, q.w]),
                                   sweep.T_world_sensor[:3, :3], atol=1e-9)
        np.testing.assert_allclose(odom.twist.twist.linear.x, twist[0])
    assert twists[:, 0].min() > 5.0  # forward speed along the sensor's x axis
    with pytest.raises(ValueError, match="already exists"):
        write_rosbag2(bag, sweeps, "velodyne", storage=storage)


def test_preview_png(tmp_path, small_sequence):
    from dbicp_ros.sim.preview import save_preview

    path = save_preview(small_sequence[0].points, tmp_path / "bev.png")
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    with pytest.raises(ValueError, match="points"):
        save_preview(np.zeros((4, 2)), tmp_path / "bad.png")


def test_dbicp_sim_command(tmp_path, capsys):
    from dbicp_ros.cli import main

    out = tmp_path / "run"
    code = main(["sim", "--world", "corridor", "--sensor", "vlp16", "--scans", "3", "--seed", "2",
                 "--azimuth-steps", "360", "--out", str(out), "--format", "both",
                 "--storage", "mcap", "--preview", str(out / "preview.png")])
    assert code == 0
    assert sorted(p.name for p in (out / "kitti" / "velodyne").iterdir()) == [
        "000000.bin", "000001.bin", "000002.bin"]
    assert (out / "rosbag2" / "metadata.yaml").is_file()
    assert (out / "preview.png").stat().st_size > 1000
    import json

    metadata = json.loads((out / "sim.json").read_text())
    assert metadata["world"]["kind"] == "corridor" and metadata["sensor"]["azimuth_steps"] == 360
    assert '"scans": 3' in capsys.readouterr().out
    assert main(["sim", "--scans", "0", "--out", str(tmp_path / "x")]) == 2
    assert capsys.readouterr().err.strip() == "dbicp sim: error: --scans must be >= 1, got 0"
    # The same folder again: rosbag2 writes a new directory, so nothing is overwritten.
    assert main(["sim", "--world", "corridor", "--sensor", "vlp16", "--scans", "1", "--out", str(out),
                 "--format", "rosbag2"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["sim", "--world", "moon", "--out", str(tmp_path / "y")]) == 2  # argparse: bad choice


def test_record_simulation_writes_what_the_sequence_holds(tmp_path):
    """The library call behind `dbicp sim`: the KITTI scans are the simulated sweeps, sim.json
    records the settings and the environment label that the readers' sources pick up."""
    import json

    from dbicp_ros.errors import ConfigError
    from dbicp_ros.sim.recording import record_simulation, recorded_environment, sensor_with_overrides
    from dbicp_ros.sim.sequence import make_simulated_sequence

    sensor = sensor_with_overrides("vlp16", 10.0, azimuth_steps=360, dropout_prob=None)
    assert sensor.azimuth_steps == 360 and sensor.dropout_prob == SENSORS["vlp16"].dropout_prob
    recording = record_simulation(tmp_path / "out", "plain", sensor, 2, 5, output_format="kitti")
    metadata = json.loads((tmp_path / "out" / "sim.json").read_text())
    assert metadata == recording.metadata and metadata["environment"] == "plain"
    assert recording.summary()["scans"] == 2 and not (tmp_path / "out" / "rosbag2").exists()
    expected = list(make_simulated_sequence("plain", sensor, 2, 5, world_length=metadata["world"]["length_m"]).sweeps())
    for index, sweep in enumerate(expected):
        written = np.fromfile(tmp_path / "out" / "kitti" / "velodyne" / f"{index:06d}.bin", dtype="<f4").reshape(-1, 4)
        np.testing.assert_allclose(written[:, :3], sweep.points, atol=1e-5)
    assert metadata["points_per_scan"]["min"] == min(len(sweep) for sweep in expected)
    assert recorded_environment(tmp_path / "out" / "kitti") == "plain"
    assert recorded_environment(tmp_path / "out") == "plain"
    assert recorded_environment(tmp_path) is None
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "sim.json").write_text("{not json")
    assert recorded_environment(tmp_path / "bad") is None
    with pytest.raises(ConfigError, match="already holds"):
        record_simulation(tmp_path / "out", "plain", sensor, 2, 5, output_format="kitti")
    for bad in ({"scans": 0}, {"output_format": "zip"}, {"preview": tmp_path / "p.png", "preview_scan": 2}):
        with pytest.raises(ConfigError):
            record_simulation(tmp_path / "other", "plain", sensor, **{"scans": 2, "seed": 5, **bad})
    with pytest.raises(ConfigError, match="unknown sensor overrides"):
        sensor_with_overrides("vlp16", 10.0, colour="red")
    with pytest.raises(ConfigError, match="rate"):
        sensor_with_overrides("vlp16", 0.0)


def test_dbicp_sim_help_names_units(capsys):
    from dbicp_ros.cli import main

    assert main(["sim", "--help"]) == 0
    text = capsys.readouterr().out
    for phrase in ("m/s", "Hz", "degrees", "--storage", "--preview", "--format"):
        assert phrase in text


# --- physics check: the corridor is under-constrained along its axis (paper, Fig. 1) ----

def _icp_errors(kind: str, seed: int):
    """ICP errors xi = log(T_hat^-1 T) (30, 6) on simulated HDL-64E scans (1000 columns, to
    keep the test fast) with the paper's initial guesses (two per pair), over three pairs at
    each of five constant speeds from 2 to 14 m/s (a world per speed), and the world x axis
    (the corridor's) in each reading frame (30, 3)."""
    from dbicp_ros import se3
    from dbicp_ros.dataset.initial_guess import PairMotion, PaperGuess
    from dbicp_ros.registration.config import ICPConfig
    from dbicp_ros.registration.icp import prepare_scan, register
    from dbicp_ros.sim.sequence import SimulatedSequence

    sensor = SENSORS["hdl64"].replace(azimuth_steps=1000)
    config, guess = ICPConfig(), PaperGuess()
    xis, axes = [], []
    for j, speed in enumerate((2.0, 5.0, 8.0, 11.0, 14.0)):
        world = make_world(kind, seed + j, length=150.0)
        trajectory = make_trajectory(world, 4, np.random.default_rng(seed + j), speed_range=(speed, speed))
        sequence = SimulatedSequence(world, sensor, trajectory, seed=seed + j)
        prepared = [prepare_scan(scan.points, config, np.random.default_rng([seed, j, k]))
                    for k, scan in enumerate(sequence)]
        rng = np.random.default_rng([seed, j])
        for k, T in enumerate(trajectory.relative_poses()):
            for T_init in guess.sample(PairMotion(T_gt=T), 2, rng).T_init:
                result = register(prepared[k + 1], prepared[k], T_init, config)
                xis.append(se3.xi_error(result.T_hat, T))
                axes.append(trajectory.poses[k + 1][:3, :3].T @ [1.0, 0.0, 0.0])
    return np.array(xis), np.array(axes)


@pytest.mark.timeout(120)
def test_corridor_icp_error_spreads_along_its_axis():
    corridor_xi, axis = _icp_errors("corridor", seed=4)
    street_xi, _ = _icp_errors("street", seed=4)
    along = np.einsum("ni,ni->n", corridor_xi[:, :3], axis)
    across = corridor_xi[:, :3] - along[:, None] * axis
    along_std = np.std(along)
    across_std = np.std(across, axis=0).max()  # worst direction across the axis
    street_std = np.std(street_xi[:, :3], axis=0).max()  # worst translation axis
    print(f"corridor along {along_std * 100:.2f} cm, across {across_std * 100:.2f} cm; "
          f"street worst axis {street_std * 100:.2f} cm")
    assert along_std > 4.0 * across_std
    assert along_std > 4.0 * street_std
