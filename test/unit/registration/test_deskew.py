"""Constant-velocity deskewing (dbicp_ros.registration.deskew): the deskew of a known motion,
per-point times from fields of every unit and reference and from azimuths, the checks of
bad times, the `deskew.` settings, the odometry's drops, the PointCloud2 field reading, the
simulator's time field and the data set builder. The node over DDS is in test_node_e2e.py,
the replay in test_replay.py."""
from __future__ import annotations

import numpy as np
import pytest

from dbicp_ros import se3
from dbicp_ros.covariance.estimators import make_covariance_estimator
from dbicp_ros.errors import ConfigError, InputError
from dbicp_ros.odometry import DROP_INVALID_POINT_TIMES, DROP_MISSING_POINT_TIMES, LidarOdometry
from dbicp_ros.registration import ICPConfig
from dbicp_ros.registration.deskew import (MAX_POINT_TIME_OFFSET_S, DeskewSettings, azimuth_point_times,
                                           check_point_times, constant_velocity_twist, deskew_points,
                                           deskewed_scan, point_times_from_field, scan_point_times,
                                           scan_times_from_extra)

from structured_scene import scan_from_pose, structured_scene

# A car-like motion: 14 m/s forward, a little sideways and up, turning at 0.3 rad/s with
# some pitch and roll rate.
TWIST = np.array([14.0, 0.3, -0.1, 0.02, -0.03, 0.3])
SWEEP_S = 0.1


def distorted_sweep(points_at_stamp: np.ndarray, twist: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Each point as a sensor moving with `twist` reports it: in the frame of its own time,
    `exp(tau twist)^-1 p`."""
    motions = se3.inverse(se3.exp(times[:, None] * twist[None, :]))
    return np.einsum("nij,nj->ni", motions[:, :3, :3], points_at_stamp) + motions[:, :3, 3]


def test_deskew_restores_a_sweep_distorted_by_a_known_constant_velocity():
    rng = np.random.default_rng(0)
    truth = scan_from_pose(structured_scene(), np.eye(4), 20000, 0.0, rng)
    # Column times (many points share one, as in a spinning sensor) and per-point times (Livox).
    for times in (azimuth_point_times(truth, SWEEP_S).round(4), rng.uniform(-SWEEP_S / 2, SWEEP_S / 2, len(truth))):
        distorted = distorted_sweep(truth, TWIST, times)
        assert np.abs(distorted - truth).max() > 0.5  # 14 m/s over 50 ms: the distortion is large
        np.testing.assert_allclose(deskew_points(distorted, times, TWIST), truth, rtol=0, atol=1e-9)
    # zero times or zero motion change nothing
    np.testing.assert_allclose(deskew_points(truth, np.zeros(len(truth)), TWIST), truth, atol=1e-12)
    np.testing.assert_allclose(deskew_points(truth, times, np.zeros(6)), truth, atol=1e-12)
    with pytest.raises(ValueError, match="twist"):
        deskew_points(truth, times, np.array([np.nan, 0, 0, 0, 0, 0]))


def test_constant_velocity_twist_reproduces_the_last_motion():
    T_rel = se3.exp(0.1 * TWIST)
    np.testing.assert_allclose(constant_velocity_twist(T_rel, 0.1), TWIST, atol=1e-12)
    np.testing.assert_allclose(se3.exp(0.1 * constant_velocity_twist(T_rel, 0.1)), T_rel, atol=1e-12)
    assert constant_velocity_twist(None, None) is None
    with pytest.raises(ValueError):
        constant_velocity_twist(T_rel, 0.0)


@pytest.mark.parametrize("unit, scale", [("s", 1.0), ("ms", 1e3), ("us", 1e6), ("ns", 1e9)])
def test_time_field_units_and_references(unit, scale):
    offsets = np.array([-0.05, -0.01, 0.0, 0.0123456, 0.05])
    np.testing.assert_allclose(point_times_from_field(offsets * scale, 1234.5, unit, "stamp"), offsets,
                               rtol=0, atol=1e-12)
    stamp = 1_700_000_000.25  # an absolute clock: offsets survive the float64 subtraction to < 1 us
    np.testing.assert_allclose(point_times_from_field((stamp + offsets) * scale, stamp, unit, "absolute"),
                               offsets, rtol=0, atol=1e-6)
    # Ouster `t`: uint32 nanoseconds from the stamp, as the codec reads it (float64)
    raw = np.array([0, 50_000_000, 99_999_999], dtype=np.uint32).astype(np.float64)
    np.testing.assert_allclose(point_times_from_field(raw, 0.0, "ns", "stamp"), [0.0, 0.05, 0.099999999])
    with pytest.raises(ConfigError, match="unit"):
        point_times_from_field(offsets, 0.0, "min", "stamp")
    with pytest.raises(ConfigError, match="reference"):
        point_times_from_field(offsets, 0.0, "s", "start")


def test_azimuth_times_match_the_simulators_column_times():
    from dbicp_ros.sim.sensors import get_sensor

    sensor = get_sensor("hdl64")
    azimuths = sensor.column_azimuths()
    points = np.stack([np.cos(azimuths), np.sin(azimuths), np.zeros_like(azimuths)], axis=1) * 10.0
    times = azimuth_point_times(points, sensor.sweep_period)
    np.testing.assert_allclose(times, sensor.column_times(), rtol=0, atol=1e-12)
    assert times.min() >= -sensor.sweep_period / 2 and times.max() < sensor.sweep_period / 2
    # stamped at the start of the sweep, facing the rear: every time in [0, T)
    start = azimuth_point_times(points, 0.1, stamp_azimuth=np.pi, stamp_fraction=0.0)
    assert start.min() >= 0.0 and start.max() < 0.1
    np.testing.assert_allclose(start, sensor.column_times() + 0.05, atol=1e-12)


def test_bad_point_times_are_refused_with_the_reason():
    assert check_point_times(np.zeros(3), 3).shape == (3,)
    with pytest.raises(InputError, match="2 point times for 3 points"):
        check_point_times(np.zeros(2), 3)
    with pytest.raises(InputError, match="1 of 3 point times are not finite"):
        check_point_times(np.array([0.0, np.nan, 0.0]), 3)
    with pytest.raises(InputError, match="time_unit"):  # nanoseconds read as seconds
        check_point_times(np.array([0.0, 5e7]), 2)
    assert MAX_POINT_TIME_OFFSET_S >= 0.2  # a 5 Hz sweep stamped at its start fits


def test_deskew_settings_and_parameters():
    from dbicp_ros.settings import load_settings, settings_from_parameters

    assert not DeskewSettings().enabled and DeskewSettings().mode == "none"
    settings = settings_from_parameters({"deskew.mode": "field", "deskew.time_field": "t",
                                         "deskew.time_unit": "ns"}).deskew
    assert settings.enabled and (settings.time_field, settings.time_unit) == ("t", "ns")
    assert load_settings().deskew == DeskewSettings()  # config/covariance_node.yaml: off
    assert not DeskewSettings().sweeps_deskewed and settings.sweeps_deskewed
    # upstream: the sweeps arrive deskewed, nothing is done to them here
    upstream = settings_from_parameters({"deskew.mode": "upstream"}).deskew
    assert upstream.sweeps_deskewed and not upstream.enabled
    for values, message in (({"deskew.mode": "on"}, "deskew.mode"), ({"deskew.time_unit": "sec"}, "time_unit"),
                            ({"deskew.stamp_fraction": 1.5}, "stamp_fraction"),
                            ({"deskew.scan_period": 0.0}, "scan_period"), ({"deskew.time_field": ""}, "time_field"),
                            ({"deskew.mode": False}, "deskew.mode")):  # YAML `off` is a boolean
        with pytest.raises(ConfigError, match=message):
            settings_from_parameters(values)


def test_scan_point_times_of_each_mode():
    points = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    assert scan_point_times(DeskewSettings(), points, 5.0, None) is None
    assert scan_point_times(DeskewSettings(mode="upstream"), points, 5.0, None) is None
    assert scan_times_from_extra(DeskewSettings(mode="upstream"), points, 5.0, {}) is None
    azimuth = scan_point_times(DeskewSettings(mode="azimuth"), points, 5.0, None)
    np.testing.assert_allclose(azimuth, [0.0, -0.025])  # +y fires a quarter sweep before +x
    field = DeskewSettings(mode="field", time_field="t", time_unit="ms")
    np.testing.assert_allclose(scan_point_times(field, points, 5.0, np.array([1.0, 2.0])), [1e-3, 2e-3])
    with pytest.raises(InputError, match="no per-point field 't'"):
        scan_point_times(field, points, 5.0, None)
    with pytest.raises(InputError, match=r"fields: x, y, z, intensity, ring\)"):
        scan_times_from_extra(field, points, 5.0, {"intensity": np.zeros(2), "ring": np.zeros(2)})


# ----------------------------------------------------------------------------- odometry

def moving_scans(num_scans: int, twist: np.ndarray, seed: int = 1):
    """Distorted sweeps of the walled yard from a sensor moving with a constant `twist`
    (10 Hz, stamps at mid-sweep), their per-point times and the true poses at the stamps."""
    rng = np.random.default_rng(seed)
    scene = structured_scene()
    poses = [se3.exp(k * 0.1 * twist) for k in range(num_scans)]
    scans, times = [], []
    start = se3.transform_from_xyz_rpy((-10.0, -3.0, 1.5), (0.0, 0.0, 0.0))
    for k in range(num_scans):
        T_world_sensor = start @ poses[k]
        truth = scan_from_pose(scene, T_world_sensor, 30000, 0.005, rng)
        tau = azimuth_point_times(truth, SWEEP_S).round(4)
        scans.append(distorted_sweep(truth, twist, tau))
        times.append(tau)
    return scans, times, [start @ p for p in poses]


def odometry(deskew: bool) -> LidarOdometry:
    return LidarOdometry(ICPConfig(max_correspondence_distance=2.0), make_covariance_estimator("hessian"),
                         deskew=deskew)


def step_rotation_errors_rad(deskew: bool, scans, times, poses) -> np.ndarray:
    """|rotation error| of each registration after the first (rad)."""
    odom = odometry(deskew)
    errors = []
    for k, (points, tau) in enumerate(zip(scans, times)):
        update = odom.process(points, 100.0 + 0.1 * k, tau if deskew else None)
        if update is not None and k >= 2:
            truth = se3.inverse(poses[k - 1]) @ poses[k]
            errors.append(np.linalg.norm(se3.log(se3.inverse(truth) @ update.T_rel_sensor)[3:]))
    assert odom.dropped_total == 0, odom.drop_counts
    return np.array(errors)


def test_deskewing_removes_the_rotation_bias_of_a_fast_turn():
    """Turning at 1.5 rad/s (a handheld sensor; 8.6 degrees per sweep) distorts the scans so
    that ICP misses the rotation by 0.0039 rad (0.22 degree) per scan on average; deskewed,
    by 0.0010 rad (measured on this drive: 0.0030-0.0045 rad without, 0.0004-0.0015 with)."""
    scans, times, poses = moving_scans(6, np.array([3.0, 0.0, 0.0, 0.0, 0.0, 1.5]))
    without = step_rotation_errors_rad(False, scans, times, poses)
    with_deskew = step_rotation_errors_rad(True, scans, times, poses)
    assert without.mean() > 0.003 and with_deskew.mean() < 0.35 * without.mean(), (with_deskew, without)


def test_odometry_drops_scans_without_or_with_bad_point_times():
    scans, times, _ = moving_scans(3, TWIST * 0.2)
    odom = odometry(True)
    assert odom.process(scans[0], 1.0, times[0]) is None and odom.last_drop_reason is None
    assert odom.process(scans[1], 1.1, None) is None
    assert odom.last_drop_reason == DROP_MISSING_POINT_TIMES
    assert odom.process(scans[1], 1.1, times[1] * 1e9) is None  # ns read as s
    assert odom.last_drop_reason == DROP_INVALID_POINT_TIMES and "time_unit" in odom.last_drop_detail
    assert odom.process(scans[1], 1.1, times[1][:-1]) is None
    assert odom.last_drop_reason == DROP_INVALID_POINT_TIMES
    assert odom.process(scans[1], 1.1, times[1]) is not None  # the reference was kept
    assert odom.drop_counts == {DROP_MISSING_POINT_TIMES: 1, DROP_INVALID_POINT_TIMES: 2}
    update = odom.process(scans[2], 1.2, times[2])
    assert "deskew" in update.timings_ms
    with pytest.raises(ValueError, match="deskewing is off"):
        odometry(False).process(scans[0], 1.0, times[0])


# ----------------------------------------------------------------------------- codec, simulator, builder

def test_the_codec_reads_a_time_field_aligned_with_the_finite_points():
    from dbicp_ros.pointcloud2 import MissingField, encode_points, read_xyz_and_field

    class Cloud:
        def __init__(self, columns, dtypes):
            self.fields, self.point_step, self.data = encode_points(columns, dtypes)
            self.height, self.width, self.is_bigendian, self.is_dense = 1, len(columns["x"]), False, False
            self.row_step = self.point_step * self.width

    x = np.array([1.0, np.nan, 3.0, 4.0])
    t = np.array([0, 1_000, 2_000, 3_000], dtype=np.uint32)
    cloud = Cloud({"x": x, "y": np.zeros(4), "z": np.ones(4), "t": t}, {"t": np.uint32})
    xyz, values = read_xyz_and_field(cloud, "t")
    np.testing.assert_array_equal(xyz[:, 0], [1.0, 3.0, 4.0])
    np.testing.assert_array_equal(values, [0.0, 2000.0, 3000.0])
    with pytest.raises(MissingField, match=r"no field 'time'; fields are \['x', 'y', 'z', 't'\]"):
        read_xyz_and_field(cloud, "time")
    vector = Cloud({"x": x, "y": np.zeros(4), "z": np.ones(4), "t": np.zeros((4, 2), np.float32)}, {})
    with pytest.raises(ValueError, match="count 2"):
        read_xyz_and_field(vector, "t")


def test_simulated_time_field_deskews_the_simulators_distortion():
    """The simulator's `time` field (seconds from the stamp) with the true motion undoes its
    motion distortion: the returns land where a sensor resting at the stamp's pose sees them."""
    from dbicp_ros.sim.sequence import make_simulated_sequence
    from dbicp_ros.sim.sensors import get_sensor

    sequence = make_simulated_sequence("street", get_sensor("vlp16").noiseless(), 4, 3, speed_range=(12.0, 14.0))
    trajectory, k = sequence.trajectory, 2
    scan = sequence[k]
    assert scan.extra["time"].min() < -0.04 and scan.extra["time"].max() > 0.04
    T_rel = se3.inverse(trajectory.poses[k - 1]) @ trajectory.poses[k]
    deskewed = deskewed_scan(DeskewSettings(mode="field"), scan.points, scan.stamp, scan.extra, T_rel,
                             float(trajectory.stamps[k] - trajectory.stamps[k - 1]))
    motions = se3.inverse(trajectory.poses[k])[None] @ trajectory.pose_at(scan.stamp + scan.extra["time"])
    truth = np.einsum("nij,nj->ni", motions[:, :3, :3], scan.points) + motions[:, :3, 3]
    before, after = (np.linalg.norm(p - truth, axis=1) for p in (scan.points, deskewed))
    assert np.median(before) > 0.2 and np.median(after) < 0.1 * np.median(before), (np.median(before),
                                                                                    np.median(after))
    # the azimuth-derived times are the field's, up to the beam jitter of the returns
    azimuth = azimuth_point_times(scan.points, sequence.sensor.sweep_period)
    assert np.median(np.abs(azimuth - scan.extra["time"])) < 1e-4


def test_data_set_builder_deskews_with_the_ground_truth_prior(tmp_path):
    from dbicp_ros.dataset import BuildSettings, SimulatedSource, build_dataset, make_strategy, read_shard
    from dbicp_ros.dataset.builder import prepare_pair, scan_points

    source = SimulatedSource(world="street", sensor="vlp16", num_scans=4, seed=3)
    deskew = DeskewSettings(mode="field")
    settings = BuildSettings(icp_config=ICPConfig(), strategy=make_strategy("paper"), sources=(source,),
                             guesses=1, pairs_per_shard=3, deskew=deskew)
    assert BuildSettings.from_dict(settings.to_dict()) == settings
    off = BuildSettings(icp_config=ICPConfig(), strategy=make_strategy("paper"), sources=(source,),
                        deskew=DeskewSettings())
    assert off.deskew is None and "deskew" not in off.to_dict()  # older manifests stay valid
    report = build_dataset(tmp_path / "set", settings, progress=False)
    shard = read_shard(tmp_path / "set" / report.manifest["shards"][0]["file"])
    seq = source.open()
    T_prev = se3.inverse(seq.gt_poses[0]) @ seq.gt_poses[1]
    expected = deskewed_scan(deskew, seq[2].points, seq[2].stamp, seq[2].extra, T_prev,
                             float(seq.stamps[1] - seq.stamps[0]))
    np.testing.assert_array_equal(scan_points(seq, seq[2], deskew), expected)
    assert not np.array_equal(expected, seq[2].points)
    for j in (0, 1):  # the first two under the motion between them: both scans of pair 0 deskewed
        np.testing.assert_array_equal(scan_points(seq, seq[j], deskew), deskewed_scan(
            deskew, seq[j].points, seq[j].stamp, seq[j].extra, T_prev, float(seq.stamps[1] - seq.stamps[0])))
    # pair 1 -> 2 (the second stored registration) was sampled from the deskewed scans
    seed = int(shard["sampling_seed"][1])
    _, reading = prepare_pair(scan_points(seq, seq[1], deskew), expected, settings.icp_config, seed)
    np.testing.assert_allclose(shard["reading_points"][1], reading.points.astype(np.float32))


def test_data_set_builder_refuses_a_source_without_the_time_field(tmp_path):
    import replay_inputs
    from dbicp_ros.dataset import BuildSettings, SequenceSource, build_dataset, make_strategy

    folder = replay_inputs.write_kitti(tmp_path / "kitti", replay_inputs.simulate(3))
    settings = BuildSettings(icp_config=ICPConfig(), strategy=make_strategy("paper"),
                             sources=(SequenceSource(str(folder)),), guesses=1, deskew=DeskewSettings(mode="field"))
    with pytest.raises(InputError, match="no per-point field 'time'.*deskew.mode azimuth"):
        build_dataset(tmp_path / "set", settings, progress=False)
