"""Round trips of every dataset reader against files written here, plus the shared nuScenes data.

Every layout is written by hand in tmp_path (binary layouts with numpy / rosbags writers, text
layouts as text) from known points and poses, then read back through `open_sequence`.
"""
from __future__ import annotations

import logging
import pickle
from pathlib import Path

import numpy as np
import pytest

from dbicp_ros import se3
from dbicp_ros.errors import InputError
from dbicp_ros.readers import (KittiSequence, PcdFolderSequence, RosbagSequence,
                                detect_layout, interpolate_poses, open_sequence, read_kitti_poses,
                                read_pcd, read_tum_poses, relative_motion, write_kitti_poses,
                                write_tum_poses)
from dbicp_ros.pointcloud2 import create_cloud_rosbags

RNG_SEED = 7

# LiDAR -> cam0 extrinsic of the shape KITTI uses (axes permuted, small offsets).
TR_CAM0_VELO = np.array([
    [0.0, -1.0, 0.0, -0.02],
    [0.0, 0.0, -1.0, -0.07],
    [1.0, 0.0, 0.0, -0.27],
    [0.0, 0.0, 0.0, 1.0],
])
TR_CAM0_VELO[:3, :3] = se3.exp_so3([0.01, -0.02, 0.015]) @ TR_CAM0_VELO[:3, :3]


# ---------------------------------------------------------------------------- motion and scans
V_WORLD = np.array([2.0, 0.5, 0.1])       # m/s, fixed frame
W_WORLD = np.array([0.02, -0.01, 0.3])    # rad/s, fixed frame
R_START = se3.exp_so3([0.1, 0.05, -0.2])
P_START = np.array([1.0, -2.0, 0.5])


def pose_at(t) -> np.ndarray:
    """T_world_body(t) with constant linear and angular velocity in the fixed frame: exactly
    what linear-translation + slerp interpolation reproduces."""
    T = np.eye(4)
    T[:3, :3] = se3.exp_so3(np.asarray(W_WORLD) * t) @ R_START
    T[:3, 3] = P_START + V_WORLD * t
    return T


def poses_at(stamps) -> np.ndarray:
    return np.stack([pose_at(t) for t in stamps])


def scans_of_world(T_world_lidar: np.ndarray, n_points: int = 200, seed: int = RNG_SEED):
    """Scan i = one fixed world point set seen from T_world_lidar[i], so that
    relative_motion(i, j) @ p_j == p_i exactly (up to float32 storage)."""
    rng = np.random.default_rng(seed)
    world = rng.uniform(-20.0, 20.0, size=(n_points, 3))
    scans = []
    for T in T_world_lidar:
        Tinv = se3.inverse(T)
        scans.append((world @ Tinv[:3, :3].T + Tinv[:3, 3]).astype(np.float32))
    return scans


def assert_maps_scans(seq, scan_points, atol=1e-4):
    """relative_motion(seq, i, j) maps the stored points of scan j onto those of scan i."""
    for i, j in [(0, 1), (1, 2), (0, len(seq) - 1)]:
        T_ij = relative_motion(seq, i, j)
        m = min(len(scan_points[i]), len(scan_points[j]))   # scans may be cut to distinct sizes
        p_j = np.asarray(scan_points[j][:m], dtype=np.float64)
        np.testing.assert_allclose(p_j @ T_ij[:3, :3].T + T_ij[:3, 3], scan_points[i][:m], atol=atol)


# ---------------------------------------------------------------------------- KITTI
def write_kitti(root: Path, T_lidar: np.ndarray, stamps, scans, name="00", pose_in_sequence=False,
                with_calib=True):
    seq_dir = root / "sequences" / name
    (seq_dir / "velodyne").mkdir(parents=True)
    rng = np.random.default_rng(RNG_SEED)
    intensities = []
    for k, xyz in enumerate(scans):
        intensity = rng.uniform(0, 1, size=(len(xyz), 1)).astype(np.float32)
        intensities.append(intensity[:, 0])
        np.hstack([xyz, intensity]).astype("<f4").tofile(seq_dir / "velodyne" / f"{k:06d}.bin")
    if with_calib:
        p0 = "P0: 7.1e+02 0 6.0e+02 0 0 7.1e+02 1.8e+02 0 0 0 1 0"
        tr = "Tr: " + " ".join(repr(float(v)) for v in TR_CAM0_VELO[:3].reshape(-1))
        (seq_dir / "calib.txt").write_text(p0 + "\n" + tr + "\n")
    (seq_dir / "times.txt").write_text("".join(f"{t:e}\n" for t in stamps))
    T_cam = TR_CAM0_VELO @ T_lidar @ se3.inverse(TR_CAM0_VELO)
    text = "".join(" ".join(f"{v:.12e}" for v in T[:3].reshape(-1)) + "\n" for T in T_cam)
    pose_file = seq_dir / "poses.txt" if pose_in_sequence else root / "poses" / f"{name}.txt"
    pose_file.parent.mkdir(parents=True, exist_ok=True)
    pose_file.write_text(text)
    return seq_dir, intensities


@pytest.fixture
def kitti(tmp_path):
    stamps = np.arange(4) * 0.1 + 0.005
    T_world = poses_at(stamps)
    T_lidar = se3.inverse(T_world[0]) @ T_world          # scan 0 at the identity
    scans = scans_of_world(T_lidar)
    seq_dir, intensities = write_kitti(tmp_path, T_lidar, stamps, scans)
    return dict(root=tmp_path, seq_dir=seq_dir, stamps=stamps, T_lidar=T_lidar, scans=scans,
                intensities=intensities)


def test_kitti_round_trip_in_lidar_frame(kitti):
    for seq in (open_sequence(kitti["seq_dir"]), open_sequence(kitti["root"], sequence=0),
                KittiSequence(kitti["root"], sequence="00")):
        assert isinstance(seq, KittiSequence) and len(seq) == 4 and seq.frame_id == "velodyne"
        np.testing.assert_allclose(seq.stamps, kitti["stamps"])
        np.testing.assert_allclose(seq.gt_poses, kitti["T_lidar"], atol=1e-9)
        np.testing.assert_allclose(seq.gt_poses[0], np.eye(4), atol=1e-12)
        scan = seq[2]
        assert scan.index == 2 and scan.source_index == 2 and scan.stamp == pytest.approx(0.205)
        assert scan.points.dtype == np.float64 and scan.points.shape == (200, 3)
        np.testing.assert_array_equal(scan.points, kitti["scans"][2].astype(np.float64))
        np.testing.assert_array_equal(scan.extra["intensity"], kitti["intensities"][2])
        np.testing.assert_allclose(seq.T_cam0_velo, TR_CAM0_VELO, atol=1e-12)
        assert_maps_scans(seq, kitti["scans"])


def test_kitti_camera_poses_are_not_lidar_poses(kitti):
    """Guard the Tr conversion: reading the cam0 poses directly would give other motions."""
    seq = open_sequence(kitti["seq_dir"])
    T_cam = read_kitti_poses(kitti["root"] / "poses" / "00.txt")
    assert not np.allclose(se3.inverse(T_cam[0]) @ T_cam[1], relative_motion(seq, 0, 1), atol=1e-3)


def test_kitti_pose_file_in_sequence_folder(tmp_path):
    stamps = np.arange(3) * 0.1
    T_lidar = poses_at(stamps)
    scans = scans_of_world(T_lidar, n_points=50)
    seq_dir, _ = write_kitti(tmp_path, T_lidar, stamps, scans, name="07", pose_in_sequence=True)
    seq = open_sequence(seq_dir)
    np.testing.assert_allclose(seq.gt_poses, T_lidar, atol=1e-9)
    assert_maps_scans(seq, scans)


def test_kitti_without_poses_and_malformed(kitti, tmp_path):
    seq_dir = kitti["seq_dir"]
    (kitti["root"] / "poses" / "00.txt").unlink()
    seq = open_sequence(seq_dir)
    assert seq.gt_poses is None and len(seq) == 4
    with pytest.raises(ValueError, match="ground-truth"):
        relative_motion(seq, 0, 1)
    # Truncated .bin: a clear error when the scan is read.
    bin_file = seq_dir / "velodyne" / "000001.bin"
    bin_file.write_bytes(bin_file.read_bytes()[:-6])
    with pytest.raises(ValueError, match="truncated"):
        seq[1]
    # Wrong number of stamps.
    (seq_dir / "times.txt").write_text("0.0\n0.1\n")
    with pytest.raises(ValueError, match="2 stamps for 4 scans"):
        open_sequence(seq_dir)
    # Root without sequence id.
    with pytest.raises(ValueError, match="sequence="):
        open_sequence(kitti["root"])


def test_kitti_poses_need_calibration(tmp_path):
    stamps = np.arange(2) * 0.1
    seq_dir, _ = write_kitti(tmp_path, poses_at(stamps), stamps,
                             scans_of_world(poses_at(stamps), 10), with_calib=False)
    with pytest.raises(ValueError, match="calib.txt"):
        open_sequence(seq_dir)


def test_kitti_pose_count_mismatch(kitti):
    pose_file = kitti["root"] / "poses" / "00.txt"
    pose_file.write_text("\n".join(pose_file.read_text().splitlines()[:3]) + "\n")
    with pytest.raises(ValueError, match="3 poses for 4 scans"):
        open_sequence(kitti["seq_dir"])


# ---------------------------------------------------------------------------- PCD
FIELDS_HEADER = ("FIELDS x y z intensity ring _ normal\nSIZE 4 4 4 4 2 2 8\nTYPE F F F F U U F\n"
                 "COUNT 1 1 1 1 1 1 2\n")


def pcd_columns(n, seed=RNG_SEED):
    rng = np.random.default_rng(seed)
    xyz = rng.normal(0, 5, size=(n, 3)).astype(np.float32)
    intensity = rng.uniform(0, 255, size=n).astype(np.float32)
    ring = rng.integers(0, 64, size=n).astype(np.uint16)
    normal = rng.normal(size=(n, 2))
    return xyz, intensity, ring, normal


def write_pcd(path: Path, xyz, intensity, ring, normal, data="binary", width=None, height=1):
    n = len(xyz)
    width = n // height if width is None else width
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n" + FIELDS_HEADER
              + f"WIDTH {width}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n"
              f"DATA {data}\n")
    if data == "ascii":
        rows = [f"{x!r} {y!r} {z!r} {i!r} {r} 0 {a!r} {b!r}"
                for (x, y, z), i, r, (a, b) in zip(xyz.tolist(), intensity.tolist(),
                                                    ring.tolist(), normal.tolist())]
        path.write_text(header + "\n".join(rows) + "\n")
        return
    record = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"),
                       ("ring", "<u2"), ("pad", "<u2"), ("normal", "<f8", (2,))])
    rows = np.zeros(n, dtype=record)
    rows["x"], rows["y"], rows["z"] = xyz.T
    rows["intensity"], rows["ring"], rows["normal"] = intensity, ring, normal
    path.write_bytes(header.encode("ascii") + rows.tobytes())


@pytest.mark.parametrize("data", ["ascii", "binary"])
def test_pcd_round_trip(tmp_path, data):
    columns = pcd_columns(30)
    path = tmp_path / f"cloud_{data}.pcd"
    write_pcd(path, *columns, data=data, height=3)
    cloud = read_pcd(path)
    xyz, intensity, ring, normal = columns
    assert len(cloud) == 30 and (cloud.width, cloud.height) == (10, 3) and cloud.data == data
    assert list(cloud.fields) == ["x", "y", "z", "intensity", "ring", "_", "normal"]
    np.testing.assert_array_equal(cloud.xyz(), xyz.astype(np.float64))
    np.testing.assert_array_equal(cloud.fields["intensity"], intensity)
    assert cloud.fields["ring"].dtype == np.uint16
    np.testing.assert_array_equal(cloud.fields["ring"], ring)
    np.testing.assert_array_equal(cloud.fields["normal"], normal)


def test_pcd_agrees_with_open3d(tmp_path):
    """An independent parser reads the same xyz from a file written by open3d."""
    o3d = pytest.importorskip("open3d")
    xyz = np.random.default_rng(RNG_SEED).normal(size=(50, 3))
    for ascii_mode in (True, False):
        path = tmp_path / f"o3d_{ascii_mode}.pcd"
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
        assert o3d.io.write_point_cloud(str(path), cloud, write_ascii=ascii_mode)
        np.testing.assert_allclose(read_pcd(path).xyz(), xyz, atol=1e-6)


def test_pcd_malformed(tmp_path):
    columns = pcd_columns(5)
    path = tmp_path / "bad.pcd"
    write_pcd(path, *columns)
    raw = path.read_bytes()
    path.write_bytes(raw[:-10])
    with pytest.raises(ValueError, match="truncated"):
        read_pcd(path)
    path.write_bytes(raw.replace(b"DATA binary", b"DATA binary_compressed"))
    with pytest.raises(ValueError, match="binary_compressed"):
        read_pcd(path)
    path.write_bytes(raw.replace(b"SIZE 4 4 4 4 2 2 8", b"SIZE 4 4 4"))
    with pytest.raises(ValueError, match="SIZE"):
        read_pcd(path)
    path.write_bytes(raw.replace(b"POINTS 5", b"POINTS 6"))
    with pytest.raises(ValueError, match="POINTS"):
        read_pcd(path)
    path.write_bytes(raw.replace(b"TYPE F F F F U U F", b"TYPE F F F F U U X"))
    with pytest.raises(ValueError, match="TYPE"):
        read_pcd(path)
    path.write_text("VERSION 0.7\nFIELDS x y z\n")
    with pytest.raises(ValueError, match="DATA"):
        read_pcd(path)
    write_pcd(path, *columns, data="ascii")
    path.write_text(path.read_text() + "1.0\n")
    with pytest.raises(ValueError, match="ascii data holds"):
        read_pcd(path)


def write_pcd_folder(root: Path, T_world_lidar, scans, with_poses=True):
    (root / "clouds").mkdir(parents=True)
    for k, xyz in enumerate(scans):
        n = len(xyz)
        _, intensity, ring, normal = pcd_columns(n, seed=k)
        write_pcd(root / "clouds" / f"{k}.pcd", xyz, intensity, ring, normal)
    if with_poses:
        (root / "poses").mkdir()
        for k, T in enumerate(T_world_lidar):
            (root / "poses" / f"{k}.txt").write_text(" ".join(repr(float(v)) for v in T[:3].reshape(-1)))


def test_pcd_folder_numeric_order_and_poses(tmp_path):
    n = 12                                    # 0..11: lexicographic order would put 10 after 1
    T_world = poses_at(np.arange(n) * 0.5)
    T_lidar = se3.inverse(T_world[0]) @ T_world
    scans = [xyz[: 20 + k] for k, xyz in enumerate(scans_of_world(T_lidar, n_points=40))]
    write_pcd_folder(tmp_path, T_lidar, scans)
    seq = open_sequence(tmp_path)
    assert isinstance(seq, PcdFolderSequence) and len(seq) == n
    assert [p.stem for p in seq.scan_files] == [str(k) for k in range(n)]
    np.testing.assert_allclose(seq.stamps, np.arange(n) / 2.0)   # nominal 2 Hz stamps
    np.testing.assert_allclose(seq.gt_poses, T_lidar, atol=1e-12)
    for k in (0, 1, 10, 11):
        scan = seq[k]
        assert len(scan.points) == 20 + k
        np.testing.assert_array_equal(scan.points, scans[k].astype(np.float64))
        assert set(scan.extra) == {"intensity", "ring"}
    assert_maps_scans(seq, scans)
    (tmp_path / "poses" / "5.txt").unlink()
    with pytest.raises(ValueError, match="lacks pose files"):
        open_sequence(tmp_path)


def test_pcd_folder_rate_and_plain_folder(tmp_path):
    scans = scans_of_world(poses_at([0.0, 0.1, 0.2]), n_points=15)
    write_pcd_folder(tmp_path, None, scans, with_poses=False)
    seq = open_sequence(tmp_path / "clouds", rate_hz=10.0)
    assert seq.gt_poses is None and len(seq) == 3
    np.testing.assert_allclose(seq.stamps, [0.0, 0.1, 0.2])
    with pytest.raises(ValueError, match="rate_hz"):
        open_sequence(tmp_path, rate_hz=0.0)
    with pytest.raises(ValueError, match="do not apply"):
        open_sequence(tmp_path, cloud_topic="/points")


# ---------------------------------------------------------------------------- bags
CLOUD_STAMPS = 100.0 + np.arange(6) * 0.1 + 0.025     # header stamps of the scans, s
GT_STAMPS = 100.0 + np.arange(14) * 0.05              # 20 Hz ground truth, from 100.0 s
RECEIVE_DELAY_NS = 5_000_000                           # bag time = header stamp + 5 ms
T_BASE_LIDAR = np.eye(4)
T_BASE_LIDAR[:3, :3] = se3.exp_so3([0.0, 0.05, 0.02])
T_BASE_LIDAR[:3, 3] = [1.2, 0.0, 1.8]


def _ns(t: float) -> int:
    return int(round(t * 1e9))


def _time(typestore, t):
    ns = _ns(t)
    return typestore.types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)


def _header(typestore, t, frame_id, ros1):
    Header = typestore.types["std_msgs/msg/Header"]
    stamp = _time(typestore, t)
    return Header(seq=0, stamp=stamp, frame_id=frame_id) if ros1 else Header(stamp=stamp, frame_id=frame_id)


def _pose_msg(typestore, T):
    types = typestore.types
    q = se3.rotation_to_quaternion(T[:3, :3])
    return types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
        orientation=types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))


def gt_message(typestore, msgtype, t, T, child_frame_id, ros1=False):
    types = typestore.types
    header = _header(typestore, t, "odom", ros1)
    pose = _pose_msg(typestore, T)
    if msgtype == "geometry_msgs/msg/PoseStamped":
        return types[msgtype](header=header, pose=pose)
    with_cov = types["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))
    if msgtype == "geometry_msgs/msg/PoseWithCovarianceStamped":
        return types[msgtype](header=header, pose=with_cov)
    twist = types["geometry_msgs/msg/TwistWithCovariance"](
        twist=types["geometry_msgs/msg/Twist"](linear=types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                                               angular=types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)),
        covariance=np.zeros(36))
    return types[msgtype](header=header, child_frame_id=child_frame_id, pose=with_cov, twist=twist)


def bag_scans():
    """Scan k seen from the LiDAR at CLOUD_STAMPS[k] of the base trajectory pose_at."""
    T_world_lidar = poses_at(CLOUD_STAMPS) @ T_BASE_LIDAR
    scans = scans_of_world(T_world_lidar, n_points=100)
    return [xyz[: 60 + 5 * k] for k, xyz in enumerate(scans)], T_world_lidar


def write_bag(path: Path, storage: str | None, gt_type: str | None, child_frame_id="base_link",
              extra_cloud_before_gt=False, second_gt_topic: str | None = None):
    """A rosbag2 (storage "sqlite3" / "mcap") or, with storage None, a ROS 1 bag; with
    second_gt_topic the ground truth is written on that topic too."""
    from rosbags.typesys import Stores, get_typestore

    ros1 = storage is None
    typestore = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_JAZZY)
    serialize = typestore.serialize_ros1 if ros1 else typestore.serialize_cdr
    scans, T_world_lidar = bag_scans()
    stamps = list(CLOUD_STAMPS)
    if extra_cloud_before_gt:
        scans, stamps = [scans[0][:10]] + scans, [GT_STAMPS[0] - 0.05] + stamps
    if ros1:
        from rosbags.rosbag1 import Writer
        writer = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=9, storage_plugin=plugin)
    cloud_type = "sensor_msgs/msg/PointCloud2"
    with writer:
        clouds = writer.add_connection("/points", cloud_type, typestore=typestore)
        gt = writer.add_connection("/ground_truth", gt_type, typestore=typestore) if gt_type else None
        gt2 = writer.add_connection(second_gt_topic, gt_type, typestore=typestore) if second_gt_topic else None
        messages = []
        for k, (xyz, t) in enumerate(zip(scans, stamps)):
            intensity = np.full(len(xyz), float(k), dtype=np.float32)
            msg = create_cloud_rosbags(typestore, _header(typestore, t, "lidar", ros1), xyz,
                                       extra={"intensity": intensity})
            messages.append((_ns(t) + RECEIVE_DELAY_NS, clouds, serialize(msg, cloud_type)))
        if gt_type:
            for t in GT_STAMPS:
                msg = gt_message(typestore, gt_type, t, pose_at(t), child_frame_id, ros1)
                messages.append((_ns(t) + RECEIVE_DELAY_NS, gt, serialize(msg, gt_type)))
                if gt2 is not None:
                    messages.append((_ns(t) + RECEIVE_DELAY_NS, gt2, serialize(msg, gt_type)))
        for bag_ns, connection, raw in sorted(messages, key=lambda m: m[0]):
            writer.write(connection, bag_ns, raw)
    return scans, T_world_lidar


GT_TYPES = ["nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped",
            "geometry_msgs/msg/PoseWithCovarianceStamped"]


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
@pytest.mark.parametrize("gt_type", GT_TYPES)
def test_rosbag2_round_trip(tmp_path, storage, gt_type):
    path = tmp_path / "bag"
    scans, T_world_lidar = write_bag(path, storage, gt_type)
    assert detect_layout(path) == "rosbag"
    seq = open_sequence(path, cloud_topic="/points", gt_topic="/ground_truth",
                        T_gtframe_lidar=T_BASE_LIDAR)
    assert isinstance(seq, RosbagSequence) and len(seq) == len(scans) and seq.frame_id == "lidar"
    assert seq.gt_frame_id == "odom"
    np.testing.assert_allclose(seq.stamps, CLOUD_STAMPS, atol=1e-6)
    # Scan stamps fall between ground-truth stamps: interpolation must give the exact motion.
    np.testing.assert_allclose(seq.gt_poses, T_world_lidar, atol=1e-9)
    for k in (3, 0, 5, 1):                       # random access, lazy reads
        scan = seq[k]
        np.testing.assert_array_equal(scan.points, scans[k].astype(np.float64))
        np.testing.assert_array_equal(scan.extra["intensity"], np.full(len(scans[k]), float(k)))
        assert scan.stamp == pytest.approx(CLOUD_STAMPS[k], abs=1e-6)
    assert_maps_scans(seq, scans, atol=2e-4)
    clone = pickle.loads(pickle.dumps(seq))      # worker processes reopen the bag
    np.testing.assert_array_equal(clone[4].points, scans[4].astype(np.float64))
    seq.close()
    clone.close()


def test_rosbag2_bare_storage_file_and_auto_topic(tmp_path):
    write_bag(tmp_path / "bag", "mcap", None)
    mcap_file = next((tmp_path / "bag").glob("*.mcap"))
    with open_sequence(mcap_file) as seq:
        assert seq.cloud_topic == "/points" and seq.gt_poses is None and len(seq) == 6


def test_rosbag_ground_truth_topic_auto(tmp_path):
    """gt_topic="auto": the only pose topic is the ground truth; none gives no ground truth;
    several are refused with the candidates named."""
    _, T_world_lidar = write_bag(tmp_path / "one", "mcap", "geometry_msgs/msg/PoseStamped")
    with open_sequence(tmp_path / "one", gt_topic="auto", T_gtframe_lidar=T_BASE_LIDAR) as seq:
        assert seq.gt_topic == "/ground_truth"
        np.testing.assert_allclose(seq.gt_poses, T_world_lidar, atol=1e-9)
    write_bag(tmp_path / "none", "sqlite3", None)
    with open_sequence(tmp_path / "none", gt_topic="auto") as seq:
        assert seq.gt_topic is None and seq.gt_poses is None
    write_bag(tmp_path / "two", "sqlite3", "nav_msgs/msg/Odometry", second_gt_topic="/odom")
    with pytest.raises(InputError, match=r"2 ground-truth candidate topics \(/ground_truth "
                                         r"\(nav_msgs/msg/Odometry\), /odom \(nav_msgs/msg/Odometry\)\); pass gt_topic"):
        open_sequence(tmp_path / "two", gt_topic="auto")


def test_data_set_source_finds_the_bag_ground_truth_or_says_what_to_give(tmp_path):
    """A data set source of a bag without gt options takes its only pose topic; a bag with
    none is refused naming the topic types looked for and the options to give."""
    from dbicp_ros.dataset import SequenceSource

    write_bag(tmp_path / "posed", "mcap", "geometry_msgs/msg/PoseWithCovarianceStamped")
    with SequenceSource(str(tmp_path / "posed")).open() as seq:
        assert seq.gt_topic == "/ground_truth" and seq.gt_poses is not None
    write_bag(tmp_path / "bare", "mcap", None)
    with pytest.raises(InputError, match="the bag has no Odometry / PoseStamped / PoseWithCovarianceStamped "
                                         "topic; give gt_file=POSES or gt_topic=TOPIC"):
        SequenceSource(str(tmp_path / "bare")).open()


def test_ros1_bag_round_trip(tmp_path):
    path = tmp_path / "run.bag"
    scans, T_world_lidar = write_bag(path, None, "nav_msgs/msg/Odometry")
    with open_sequence(path, gt_topic="/ground_truth", T_gtframe_lidar=T_BASE_LIDAR) as seq:
        assert isinstance(seq, RosbagSequence) and len(seq) == 6
        np.testing.assert_allclose(seq.gt_poses, T_world_lidar, atol=1e-9)
        np.testing.assert_array_equal(seq[2].points, scans[2].astype(np.float64))
        assert_maps_scans(seq, scans, atol=2e-4)


def test_rosbag_odometry_child_frame(tmp_path):
    """An Odometry of another body needs the extrinsic; of the LiDAR itself it does not."""
    write_bag(tmp_path / "base", "sqlite3", "nav_msgs/msg/Odometry", child_frame_id="base_link")
    with pytest.raises(ValueError, match="T_gtframe_lidar"):
        open_sequence(tmp_path / "base", gt_topic="/ground_truth")
    write_bag(tmp_path / "lidar", "sqlite3", "nav_msgs/msg/Odometry", child_frame_id="lidar")
    seq = open_sequence(tmp_path / "lidar", gt_topic="/ground_truth")
    np.testing.assert_allclose(seq.gt_poses, poses_at(CLOUD_STAMPS), atol=1e-9)


def test_rosbag_stamps_and_out_of_range(tmp_path, caplog):
    path = tmp_path / "bag"
    scans, T_world_lidar = write_bag(path, "sqlite3", "geometry_msgs/msg/PoseStamped",
                                     extra_cloud_before_gt=True)
    with caplog.at_level(logging.WARNING):
        seq = open_sequence(path, gt_topic="/ground_truth", T_gtframe_lidar=T_BASE_LIDAR)
    assert "dropping 1 of 7 scans" in caplog.text
    assert len(seq) == 6 and list(seq.source_indices) == [1, 2, 3, 4, 5, 6]
    np.testing.assert_allclose(seq.gt_poses, T_world_lidar, atol=1e-9)
    assert seq[0].index == 0 and seq[0].source_index == 1
    np.testing.assert_array_equal(seq[0].points, scans[1].astype(np.float64))
    with pytest.raises(ValueError, match="outside the ground-truth time range"):
        open_sequence(path, gt_topic="/ground_truth", out_of_range="error")
    # Receive times instead of header stamps, for scans and ground truth alike.
    seq_bag = open_sequence(path, gt_topic="/ground_truth", T_gtframe_lidar=T_BASE_LIDAR,
                            stamp_source="bag")
    np.testing.assert_allclose(seq_bag.stamps, CLOUD_STAMPS + RECEIVE_DELAY_NS * 1e-9, atol=1e-6)
    np.testing.assert_allclose(seq_bag.gt_poses, T_world_lidar, atol=1e-9)


def test_rosbag_malformed(tmp_path):
    path = tmp_path / "bag"
    write_bag(path, "mcap", "nav_msgs/msg/Odometry")
    with pytest.raises(ValueError, match="'/lidar' is not in the bag"):
        open_sequence(path, cloud_topic="/lidar")
    with pytest.raises(ValueError, match="has type nav_msgs/msg/Odometry, expected sensor_msgs"):
        open_sequence(path, cloud_topic="/ground_truth")
    with pytest.raises(ValueError, match="has type sensor_msgs/msg/PointCloud2, expected"):
        open_sequence(path, gt_topic="/points")
    with pytest.raises(ValueError, match="'/odom' is not in the bag"):
        open_sequence(path, gt_topic="/odom")
    with pytest.raises(ValueError, match="stamp_source"):
        open_sequence(path, stamp_source="receive")
    with pytest.raises(ValueError, match="either gt_topic or gt_file"):
        open_sequence(path, gt_topic="/ground_truth", gt_file=tmp_path / "x.txt")
    with pytest.raises(ValueError, match="4x4"):
        open_sequence(path, gt_topic="/ground_truth", T_gtframe_lidar=np.eye(3))
    with pytest.raises(ValueError, match="unknown layout"):
        open_sequence(tmp_path)
    with pytest.raises(ValueError, match="does not exist"):
        open_sequence(tmp_path / "nothing")


# ---------------------------------------------------------------------------- pose files
def test_tum_and_kitti_pose_files(tmp_path):
    stamps = 5.0 + np.arange(4) * 0.3
    T = poses_at(stamps)
    tum = tmp_path / "gt.tum"
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, pose in zip(stamps, T):
        q = se3.rotation_to_quaternion(pose[:3, :3])
        lines.append(" ".join(repr(float(v)) for v in [t, *pose[:3, 3], *q]))
    tum.write_text("\n".join(lines) + "\n\n")
    read_stamps, read_T = read_tum_poses(tum)
    np.testing.assert_allclose(read_stamps, stamps)
    np.testing.assert_allclose(read_T, T, atol=1e-12)
    kitti = tmp_path / "gt.txt"
    kitti.write_text("".join(" ".join(repr(float(v)) for v in pose[:3].reshape(-1)) + "\n" for pose in T))
    np.testing.assert_allclose(read_kitti_poses(kitti), T, atol=1e-15)
    # The writers produce what the readers read.
    write_tum_poses(tmp_path / "w.tum", stamps, T)
    write_kitti_poses(tmp_path / "w.txt", T)
    np.testing.assert_allclose(read_tum_poses(tmp_path / "w.tum")[1], T, atol=1e-12)
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "w.txt"), T, atol=1e-15)
    # Malformed lines name the file and line.
    tum.write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="gt.tum:2: expected 8 numbers"):
        read_tum_poses(tum)
    tum.write_text("1.0 0 0 0 0 0 0 2\n")
    with pytest.raises(ValueError, match="unit quaternion"):
        read_tum_poses(tum)
    kitti.write_text("1 0 0 0 0 1 0 0 0 0 1 x\n")
    with pytest.raises(ValueError, match="not a line of numbers"):
        read_kitti_poses(kitti)


def test_gt_file_alongside_sources(tmp_path):
    # A PCD folder without poses (nominal 2 Hz stamps) + a TUM file at 4 Hz: interpolated.
    n = 5
    scans = scans_of_world(poses_at(np.arange(n) * 0.5), n_points=20)
    write_pcd_folder(tmp_path / "pcd", None, scans, with_poses=False)
    tum_stamps = np.arange(-1, 2 * n + 1) * 0.25
    write_tum_poses(tmp_path / "gt.tum", tum_stamps, poses_at(tum_stamps))
    seq = open_sequence(tmp_path / "pcd", gt_file=tmp_path / "gt.tum")
    np.testing.assert_allclose(seq.gt_poses, poses_at(np.arange(n) * 0.5), atol=1e-9)
    assert_maps_scans(seq, scans)
    # A bag without ground truth + a KITTI file of base_link poses, one per scan.
    scans_bag, T_world_lidar = write_bag(tmp_path / "bag", "sqlite3", None)
    write_kitti_poses(tmp_path / "base.txt", poses_at(CLOUD_STAMPS))
    seq = open_sequence(tmp_path / "bag", gt_file=tmp_path / "base.txt", gt_format="kitti",
                        T_gtframe_lidar=T_BASE_LIDAR)
    np.testing.assert_allclose(seq.gt_poses, T_world_lidar, atol=1e-12)
    # A TUM file that covers only part of the scans: drop (default) or error.
    write_tum_poses(tmp_path / "short.tum", tum_stamps[:6], poses_at(tum_stamps[:6]))
    short = open_sequence(tmp_path / "pcd", gt_file=tmp_path / "short.tum")
    assert len(short) == 3 and list(short.source_indices) == [0, 1, 2]
    with pytest.raises(ValueError, match="outside the ground-truth time range"):
        open_sequence(tmp_path / "pcd", gt_file=tmp_path / "short.tum", out_of_range="error")
    with pytest.raises(ValueError, match="holds 6 poses for 5 scans"):
        write_kitti_poses(tmp_path / "six.txt", poses_at(np.arange(6)))
        open_sequence(tmp_path / "pcd", gt_file=tmp_path / "six.txt")
    with pytest.raises(ValueError, match="gt_format"):
        open_sequence(tmp_path / "pcd", gt_file=tmp_path / "gt.tum", gt_format="euroc")


# ---------------------------------------------------------------------------- interpolation
def test_interpolation_at_midpoints_of_constant_twist():
    stamps_gt = np.arange(10) * 0.1
    midpoints = stamps_gt[:-1] + 0.05
    poses, inside = interpolate_poses(stamps_gt, poses_at(stamps_gt), midpoints)
    assert inside.all()
    np.testing.assert_allclose(poses, poses_at(midpoints), atol=1e-12)
    # A constant body twist (screw motion) is matched to second order: error ~ dt^2.
    xi = np.array([3.0, 0.0, 0.2, 0.0, 0.05, 0.4])
    for dt, bound in ((0.1, 2e-3), (0.05, 5e-4)):
        s = np.arange(5) * dt
        poses, _ = interpolate_poses(s, se3.exp(s[:, None] * xi), s[:-1] + dt / 2)
        err = np.linalg.norm(se3.log(se3.inverse(se3.exp((s[:-1, None] + dt / 2) * xi)) @ poses), axis=1)
        assert err.max() < bound and err.max() > 0.0
    # Exact stamps return the stamped poses; outside the range nothing is extrapolated.
    poses, inside = interpolate_poses(stamps_gt, poses_at(stamps_gt), [0.0, 0.9, -0.01, 0.95])
    np.testing.assert_array_equal(inside, [True, True, False, False])
    np.testing.assert_allclose(poses[:2], poses_at([0.0, 0.9]), atol=1e-12)
    assert np.isnan(poses[2:]).all()
    with pytest.raises(ValueError, match="strictly increasing"):
        interpolate_poses(stamps_gt[::-1], poses_at(stamps_gt), [0.5])


# ---------------------------------------------------------------------------- real data
def test_shared_nuscenes_sequence(nuscenes_dir):
    seq = open_sequence(nuscenes_dir)
    assert isinstance(seq, PcdFolderSequence) and len(seq) == 39
    assert [int(p.stem) for p in seq.scan_files] == list(range(39))
    np.testing.assert_allclose(seq.gt_poses[0], np.eye(4), atol=1e-9)
    steps = np.linalg.norm([relative_motion(seq, i, i + 1)[:3, 3] for i in range(38)], axis=1)
    assert steps.min() > 1.0 and steps.max() < 4.85            # README: 1.0 to 4.8 m
    assert 85.0 < steps.sum() < 97.0                             # README: about 91 m
    counts = []
    for scan in seq:
        assert scan.points.dtype == np.float64 and np.isfinite(scan.points).all()
        counts.append(len(scan.points))
    assert 34_000 < min(counts) and max(counts) < 35_500            # README: about 34,700
    assert np.median(np.linalg.norm(seq[10].points, axis=1)) < 100.0


def kitti_file_with_six_significant_digits(path: Path, num_poses: int = 120) -> np.ndarray:
    """A curving drive (yaw, pitch and roll rates, 1 m a step) written as KITTI lines with 6
    significant digits (as real KITTI files); returns the exact poses."""
    step = se3.exp(np.array([1.0, 0.02, 0.01, 0.004, 0.003, 0.05]))
    poses = [np.eye(4)]
    for _ in range(num_poses - 1):
        poses.append(poses[-1] @ step)
    path.write_text("".join(" ".join(f"{v:.6g}" for v in T[:3, :4].reshape(-1)) + "\n" for T in poses))
    return np.stack(poses)


def test_kitti_poses_of_six_significant_digits_compound_like_dbicp_evaluate(tmp_path):
    """Regression (`dbicp evaluate --trajectories` on a real KITTI sequence stopped with
    'poses_and_covs[17]: T1[:3, :3] is not a rotation'): poses read from a KITTI file are
    re-orthonormalised, so relative poses compound through se3.compose_uncertain_chain and
    evaluation.metrics.trajectory_mahalanobis however long the chain."""
    from dbicp_ros.evaluation.metrics import trajectory_mahalanobis

    exact = kitti_file_with_six_significant_digits(tmp_path / "00.txt")
    poses = read_kitti_poses(tmp_path / "00.txt")
    np.testing.assert_allclose(poses, exact, rtol=0, atol=2e-3)  # the rounding of 6 digits at 100 m
    rotations = poses[:, :3, :3]
    assert np.abs(np.swapaxes(rotations, 1, 2) @ rotations - np.eye(3)).max() < 1e-14
    relative = [se3.inverse(a) @ b for a, b in zip(poses[:-1], poses[1:])]
    covs = [np.diag([1e-4] * 3 + [1e-6] * 3)] * len(relative)
    chain = se3.compose_uncertain_chain(list(zip(relative, covs)))
    np.testing.assert_allclose(chain[-1][0], se3.inverse(poses[0]) @ poses[-1], atol=1e-9)
    result = trajectory_mahalanobis(relative, covs, relative)
    np.testing.assert_allclose(result["xi"], 0.0, atol=1e-9)
    # The same file read as written (no re-orthonormalisation) fails the one pose check
    # after a few steps: the bug this guards against.
    written = np.loadtxt(tmp_path / "00.txt").reshape(-1, 3, 4)
    raw = np.tile(np.eye(4), (len(written), 1, 1))
    raw[:, :3, :4] = written
    raw_relative = [se3.inverse(a) @ b for a, b in zip(raw[:-1], raw[1:])]
    with pytest.raises(ValueError, match="is not a rotation"):
        se3.compose_uncertain_chain(list(zip(raw_relative, covs)))


def test_nearest_rotation_and_orthonormalised():
    rng = np.random.default_rng(0)
    R = se3.exp_so3(rng.normal(size=(5, 3)))
    noisy = R + rng.uniform(-5e-7, 5e-7, size=R.shape)
    fixed = se3.nearest_rotation(noisy)
    np.testing.assert_allclose(np.swapaxes(fixed, 1, 2) @ fixed, np.broadcast_to(np.eye(3), (5, 3, 3)),
                               atol=1e-14)
    assert np.all(np.linalg.det(fixed) > 0.0)
    np.testing.assert_allclose(fixed, R, atol=2e-6)
    np.testing.assert_allclose(se3.nearest_rotation(R), R, atol=1e-15)  # a rotation stays put
    T = np.eye(4)
    T[:3, :3] = noisy[0]
    T[:3, 3] = (1.0, 2.0, 3.0)
    out = se3.orthonormalised(T, "pose")
    np.testing.assert_array_equal(out[:3, 3], T[:3, 3])
    np.testing.assert_allclose(out[:3, :3], fixed[0], atol=1e-15)
    for bad, message in ((np.diag([1.0, 1.0, -1.0]), "rotation"), (2.0 * np.eye(3), "rotation")):
        with pytest.raises(ValueError, match=message):
            se3.nearest_rotation(bad)
    with pytest.raises(ValueError, match="homogeneous"):
        se3.orthonormalised(np.diag([1.0, 1.0, 1.0, 2.0]))
