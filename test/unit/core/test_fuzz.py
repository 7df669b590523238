"""Property-based fuzzing (hypothesis) of the two entry points bad input reaches first: the
PointCloud2 codec and `LidarOdometry.process`.

Properties: no exception other than the documented ValueError escapes the codec; whatever
the odometry is fed (valid, malformed and hostile scans, stamps with duplicates, reorderings,
jumps back and long gaps) nothing escapes it, every update it returns is finite and
symmetric positive definite, and its counters add up to the scans it was given.
"""
from __future__ import annotations

import array
from types import SimpleNamespace

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dbicp_ros import pointcloud2 as pc2
from dbicp_ros import se3
from dbicp_ros.covariance.estimators import make_covariance_estimator
from dbicp_ros.odometry import LidarOdometry
from dbicp_ros.registration import ICPConfig
from structured_scene import pose, scan_from_pose, structured_scene

DATATYPES = sorted(pc2.DATATYPE_TO_DTYPE)
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _message(fields, point_step, width, height, row_step, data, big_endian=False):
    """A duck-typed PointCloud2 (the codec's documented input) with `data` as bytes."""
    return SimpleNamespace(
        height=height, width=width, is_bigendian=big_endian, point_step=point_step,
        row_step=row_step, data=data, is_dense=False,
        fields=[SimpleNamespace(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields])


@st.composite
def valid_clouds(draw):
    """(message bytes built by the codec's encoder, the xyz it holds) for random extra columns,
    dtypes, padding and organized shapes."""
    height = draw(st.integers(1, 3))
    width = draw(st.integers(0, 40))
    xyz = draw(st.lists(st.floats(-1e4, 1e4, width=32), min_size=3 * height * width,
                        max_size=3 * height * width))
    xyz = np.asarray(xyz, dtype=np.float32).reshape(height, width, 3)
    extra_names = draw(st.lists(st.sampled_from(["intensity", "ring", "t", "reflectivity"]),
                                unique=True, max_size=3))
    extra = {name: np.zeros((height, width), dtype=pc2.DATATYPE_TO_DTYPE[draw(st.sampled_from(DATATYPES))])
             for name in extra_names}
    xyz_dtype = draw(st.sampled_from([np.float32, np.float64]))
    if height == 1:  # unorganized: (N, 3) points and (N,) columns
        xyz, extra = xyz[0], {name: column[0] for name, column in extra.items()}
    msg = pc2.create_cloud(SimpleNamespace(frame_id="lidar"), xyz, extra, xyz_dtype=xyz_dtype)
    return msg, xyz.reshape(-1, 3).astype(np.float64)


@FUZZ
@given(valid_clouds())
def test_valid_clouds_decode_to_their_points(cloud):
    msg, xyz = cloud
    np.testing.assert_array_equal(pc2.read_xyz(msg), xyz)


@st.composite
def hostile_clouds(draw):
    """Arbitrary headers and bytes: random fields (names, offsets, datatypes, counts, some
    unknown), point and row steps, sizes, endianness, truncated or random data."""
    names = st.sampled_from(["x", "y", "z", "intensity", "", "x"])
    fields = draw(st.lists(st.tuples(names, st.integers(-4, 64), st.integers(-1, 10), st.integers(-1, 4)),
                           max_size=6))
    point_step = draw(st.integers(-2, 64))
    width = draw(st.integers(-1, 50))
    height = draw(st.integers(-1, 3))
    row_step = draw(st.one_of(st.just(max(point_step, 0) * max(width, 0)), st.integers(-4, 4000)))
    data = draw(st.binary(max_size=4000))
    return _message(fields, point_step, width, height, row_step, data, draw(st.booleans()))


@FUZZ
@given(hostile_clouds())
def test_hostile_clouds_decode_or_raise_value_error(msg):
    try:
        points = pc2.read_xyz(msg)
    except ValueError as error:
        assert str(error)
        return
    assert points.ndim == 2 and points.shape[1] == 3 and points.dtype == np.float64
    assert np.isfinite(points).all()


@FUZZ
@given(valid_clouds(), st.data())
def test_mutated_valid_clouds_decode_or_raise_value_error(cloud, data):
    msg, _ = cloud
    raw = bytes(msg.data)
    mutation = data.draw(st.sampled_from(["truncate", "point_step", "width", "row_step", "datatype",
                                          "drop_z", "offset", "flip_bytes"]))
    fields = [(f.name, f.offset, f.datatype, f.count) for f in msg.fields]
    point_step, width, row_step = msg.point_step, msg.width, msg.row_step
    if mutation == "truncate":
        raw = raw[:data.draw(st.integers(0, max(len(raw) - 1, 0)))]
    elif mutation == "point_step":
        point_step = data.draw(st.integers(-1, 2 * point_step + 1))
    elif mutation == "width":
        width = data.draw(st.integers(width + 1, width + 10 ** 6))
    elif mutation == "row_step":
        row_step = data.draw(st.integers(-1, row_step * 2 + 1))
    elif mutation == "datatype":
        k = data.draw(st.integers(0, len(fields) - 1))
        fields[k] = (fields[k][0], fields[k][1], data.draw(st.integers(-5, 20)), fields[k][3])
    elif mutation == "drop_z":
        fields = [f for f in fields if f[0] != "z"]
    elif mutation == "offset":
        k = data.draw(st.integers(0, len(fields) - 1))
        fields[k] = (fields[k][0], data.draw(st.integers(-8, 4 * point_step)), fields[k][2], fields[k][3])
    else:
        raw = bytes(b ^ 0xFF for b in raw)  # NaN, inf and huge values in the coordinates
    mutated = _message(fields, point_step, width, msg.height, row_step, array.array("B", raw))
    try:
        points = pc2.read_xyz(mutated)
    except ValueError:
        return
    assert points.ndim == 2 and points.shape[1] == 3 and np.isfinite(points).all()


# --------------------------------------------------------------------------- odometry

SCENE = structured_scene()
CONFIG = ICPConfig(num_samples=512, max_iterations=20)
NUM_POINTS = 4000


def _room_scan(k: int) -> np.ndarray:
    """Scan k of a slow walk through the test scene (5 cm and 1 degree per scan)."""
    return scan_from_pose(SCENE, pose(x=0.05 * k, yaw=np.deg2rad(1.0) * k, z=1.0), NUM_POINTS, 0.005,
                          np.random.default_rng(k))


SCANS = [_room_scan(k) for k in range(8)]

EVENTS = st.sampled_from(["good", "good", "good", "good", "nan_points", "few_points", "empty",
                          "huge", "far_away", "duplicate_stamp", "step_back", "jump_back", "gap",
                          "nan_stamp"])


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(EVENTS, min_size=1, max_size=14), st.integers(0, 2 ** 16))
def test_odometry_survives_any_sequence_of_events(events, seed):
    rng = np.random.default_rng(seed)
    odometry = LidarOdometry(CONFIG, make_covariance_estimator("hessian"), min_points=100)
    stamp, k, published, references = 100.0, 0, 0, 0
    for event in events:
        points = SCANS[k % len(SCANS)]
        scan_stamp = stamp + 0.1
        if event == "good":
            k, stamp = k + 1, scan_stamp
        elif event == "nan_points":
            points = points.copy()
            points[rng.integers(0, len(points), 10)] = np.nan
        elif event == "few_points":
            points = points[:rng.integers(1, 100)]
        elif event == "empty":
            points = np.zeros((0, 3))
        elif event == "huge":
            points = points * 1e12
        elif event == "far_away":
            points = points + np.array([0.0, 0.0, 500.0])
        elif event == "duplicate_stamp":
            scan_stamp = stamp
        elif event == "step_back":
            scan_stamp = stamp - 0.05
        elif event == "jump_back":
            scan_stamp = stamp = stamp - 30.0
            k = 0
        elif event == "gap":
            scan_stamp = stamp = stamp + 30.0
            k += 1
        elif event == "nan_stamp":
            scan_stamp = float("nan")
        dropped_before = odometry.dropped_total
        update = odometry.process(points, scan_stamp)
        if update is not None:
            published += 1
            for cov in (update.cov_rel_sensor, update.cov_rel_base, update.cov_odom_base, update.cov_twist):
                assert np.isfinite(cov).all()
                np.testing.assert_array_equal(cov, cov.T)
                np.linalg.cholesky(cov)
            assert np.isfinite(update.T_odom_base).all() and np.isfinite(update.twist).all()
            se3.log(update.T_odom_base)  # a valid rigid transform
        elif odometry.dropped_total == dropped_before:
            references += 1  # the first scan, or the first after a reset: a new reference
            assert odometry.last_drop_reason is None
        else:
            assert odometry.last_drop_reason in odometry.drop_counts and odometry.last_drop_detail
    assert published + odometry.dropped_total + references == len(events)
    assert references <= 1 + odometry.resets


def test_fuzzed_odometry_scans_register_when_good():
    """The fuzz scans themselves are registrable: the good path is exercised, not only drops."""
    odometry = LidarOdometry(CONFIG, make_covariance_estimator("hessian"), min_points=100)
    updates = [odometry.process(scan, 100.0 + 0.1 * k) for k, scan in enumerate(SCANS)]
    assert all(u is not None for u in updates[1:]), odometry.drop_counts
    # 35 cm walked; fresh random surface samples every scan (no ray casting) leave ~10 cm.
    assert np.linalg.norm(updates[-1].T_odom_base[:3, 3] - [0.35, 0.0, 0.0]) < 0.2
