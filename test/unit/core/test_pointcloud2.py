"""Tests of dbicp_ros.pointcloud2 on real rclpy sensor_msgs messages and rosbags messages.

Hand-built messages are packed here with ``struct`` (one point at a time), independently of
the codec's own encoder, so that decoding is checked against an independent byte layout.
"""
from __future__ import annotations

import array
import math
import struct
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from dbicp_ros import pointcloud2 as pc2

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def _hand_built(fields, struct_format, rows_of_points, point_step, row_padding=0, big_endian=False):
    """An rclpy PointCloud2 with ``rows_of_points[r][c]`` packed by ``struct_format`` (which
    must cover the point's fields; the rest of ``point_step`` is filled with 0xAB bytes, as is
    the ``row_padding`` at the end of every row)."""
    order = ">" if big_endian else "<"
    packed_size = struct.calcsize(order + struct_format)
    assert packed_size <= point_step
    height = len(rows_of_points)
    width = len(rows_of_points[0])
    data = bytearray()
    for row in rows_of_points:
        for values in row:
            data += struct.pack(order + struct_format, *values)
            data += b"\xab" * (point_step - packed_size)
        data += b"\xab" * row_padding
    msg = PointCloud2()
    msg.header = Header(frame_id="lidar")
    msg.height = height
    msg.width = width
    msg.fields = [PointField(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields]
    msg.is_bigendian = big_endian
    msg.point_step = point_step
    msg.row_step = width * point_step + row_padding
    msg.data = array.array("B", bytes(data))
    msg.is_dense = False
    return msg


def _random_cloud(rng, num_points):
    xyz = rng.uniform(-80.0, 80.0, size=(num_points, 3))
    intensity = rng.uniform(0.0, 255.0, size=num_points).astype(np.float32)
    ring = rng.integers(0, 32, size=num_points).astype(np.uint16)
    time = rng.uniform(0.0, 0.1, size=num_points).astype(np.float32)
    return xyz, intensity, ring, time


def test_codec_imports_without_rclpy():
    code = (
        "import sys, dbicp_ros.pointcloud2\n"
        "bad = [m for m in ('rclpy', 'sensor_msgs', 'rosbags') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_rclpy_round_trip_with_extra_fields():
    rng = np.random.default_rng(0)
    xyz, intensity, ring, time = _random_cloud(rng, 5000)
    msg = pc2.create_cloud(Header(frame_id="lidar"), xyz, {"intensity": intensity, "ring": ring, "t": time})
    assert isinstance(msg, PointCloud2)
    assert msg.header.frame_id == "lidar"
    assert (msg.height, msg.width, msg.is_dense, msg.is_bigendian) == (1, 5000, True, False)
    assert [(f.name, f.datatype) for f in msg.fields] == [
        ("x", PointField.FLOAT32), ("y", PointField.FLOAT32), ("z", PointField.FLOAT32),
        ("intensity", PointField.FLOAT32), ("ring", PointField.UINT16), ("t", PointField.FLOAT32),
    ]
    assert msg.row_step == msg.point_step * msg.width == len(msg.data)

    points = pc2.read_points(msg, ("x", "y", "z", "intensity", "ring", "t"))
    assert points.dtype == np.float64 and points.shape == (5000, 6)
    np.testing.assert_array_equal(points[:, :3], xyz.astype(np.float32).astype(np.float64))
    np.testing.assert_array_equal(points[:, 3], intensity)
    np.testing.assert_array_equal(points[:, 4], ring)
    np.testing.assert_array_equal(points[:, 5], time)
    np.testing.assert_array_equal(pc2.read_xyz(msg), points[:, :3])

    structured = pc2.read_structured(msg)
    assert structured.dtype["ring"] == np.uint16 and structured.dtype["x"] == np.float32
    np.testing.assert_array_equal(structured["ring"], ring)


def test_rclpy_serialization_then_decoding_with_rclpy_and_rosbags():
    from rclpy.serialization import deserialize_message, serialize_message

    rng = np.random.default_rng(1)
    xyz, intensity, _, _ = _random_cloud(rng, 1000)
    msg = pc2.create_cloud(Header(frame_id="lidar"), xyz, {"intensity": intensity})
    raw = serialize_message(msg)

    again = deserialize_message(raw, PointCloud2)
    np.testing.assert_array_equal(pc2.read_points(again, ("x", "y", "z", "intensity")),
                                  pc2.read_points(msg, ("x", "y", "z", "intensity")))
    from_rosbags = TYPESTORE.deserialize_cdr(raw, "sensor_msgs/msg/PointCloud2")
    np.testing.assert_array_equal(pc2.read_xyz(from_rosbags), xyz.astype(np.float32))


def test_rosbags_round_trip_through_cdr():
    rng = np.random.default_rng(2)
    xyz, intensity, ring, time = _random_cloud(rng, 3000)
    header = TYPESTORE.types["std_msgs/msg/Header"](
        stamp=TYPESTORE.types["builtin_interfaces/msg/Time"](sec=12, nanosec=345), frame_id="lidar_top"
    )
    msg = pc2.create_cloud_rosbags(TYPESTORE, header, xyz, {"intensity": intensity, "ring": ring, "time": time})
    assert msg.__msgtype__ == "sensor_msgs/msg/PointCloud2"
    raw = TYPESTORE.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2")
    decoded = TYPESTORE.deserialize_cdr(raw, "sensor_msgs/msg/PointCloud2")
    assert isinstance(decoded.data, np.ndarray) and decoded.data.dtype == np.uint8
    assert decoded.header.frame_id == "lidar_top" and decoded.header.stamp.nanosec == 345

    points = pc2.read_points(decoded, ("x", "y", "z", "intensity", "ring", "time"))
    np.testing.assert_array_equal(points[:, :3], xyz.astype(np.float32))
    np.testing.assert_array_equal(points[:, 3], intensity)
    np.testing.assert_array_equal(points[:, 4], ring)
    np.testing.assert_array_equal(points[:, 5], time)

    # The same bytes are readable by rclpy, field for field.
    from rclpy.serialization import deserialize_message

    as_rclpy = deserialize_message(bytes(raw), PointCloud2)
    np.testing.assert_array_equal(pc2.read_points(as_rclpy, ("x", "y", "z", "ring")), points[:, [0, 1, 2, 4]])


def test_hand_built_point_and_row_padding():
    # x y z float32 at 0, 4, 8; 4 padding bytes; intensity float32 at 16; ring uint16 at 20;
    # point_step 32 (PCL style), 12 bytes of padding after every row of 3 points.
    fields = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 16, 7, 1), ("ring", 20, 4, 1)]
    rows = [
        [(1.0, 2.0, 3.0, 0.0, 10.0, 0), (4.0, 5.0, 6.0, 0.0, 20.0, 1), (7.0, 8.0, 9.0, 0.0, 30.0, 2)],
        [(-1.0, -2.0, -3.0, 0.0, 40.0, 3), (0.5, 0.25, 0.125, 0.0, 50.0, 4), (1e3, -1e3, 2.5, 0.0, 60.0, 65535)],
    ]  # (x, y, z, unused, intensity, ring)
    msg = _hand_built(fields, "fff4xfH", [[(p[0], p[1], p[2], p[4], p[5]) for p in row] for row in rows],
                      point_step=32, row_padding=12)
    assert msg.row_step == 3 * 32 + 12 and len(msg.data) == 2 * msg.row_step

    points = pc2.read_points(msg, ("x", "y", "z", "intensity", "ring"))
    expected = np.array([[p[0], p[1], p[2], p[4], p[5]] for row in rows for p in row], dtype=np.float64)
    np.testing.assert_array_equal(points, expected)
    organized = pc2.read_structured(msg, organized=True)
    assert organized.shape == (2, 3)
    assert organized["ring"][1, 2] == 65535 and organized.dtype["ring"] == np.uint16


def test_organized_cloud_with_nans():
    height, width = 4, 5
    rng = np.random.default_rng(3)
    xyz = rng.normal(size=(height, width, 3))
    xyz[0, 1] = np.nan
    xyz[2, 3, 2] = np.inf
    xyz[3, 0, 0] = -np.inf
    intensity = rng.uniform(size=(height, width)).astype(np.float32)
    msg = pc2.create_cloud(Header(frame_id="lidar"), xyz, {"intensity": intensity})
    assert (msg.height, msg.width, msg.is_dense) == (height, width, False)

    all_points = pc2.read_points(msg, ("x", "y", "z", "intensity"), skip_nonfinite=False)
    assert all_points.shape == (height * width, 4)
    np.testing.assert_array_equal(all_points[:, :3], xyz.reshape(-1, 3).astype(np.float32))
    np.testing.assert_array_equal(all_points[:, 3], intensity.reshape(-1))

    finite = np.isfinite(xyz.reshape(-1, 3)).all(axis=1)
    assert finite.sum() == height * width - 3
    np.testing.assert_array_equal(pc2.read_xyz(msg), xyz.reshape(-1, 3)[finite].astype(np.float32))
    # Only the requested fields decide which points are skipped.
    assert len(pc2.read_points(msg, ("intensity",))) == height * width
    assert len(pc2.read_points(msg, ("x", "y"))) == height * width - 2
    assert pc2.read_structured(msg, organized=True).shape == (height, width)


def test_xyz_and_fields_are_the_finite_rows_of_read_points():
    """read_xyz_and_fields (the bag reader's decoding): the x, y, z and scalar fields of the
    points with finite coordinates, as read_points gives them, on clean and NaN clouds."""
    rng = np.random.default_rng(5)
    xyz = rng.normal(size=(50, 3))
    extra = {"intensity": rng.uniform(size=50).astype(np.float32),
             "ring": rng.integers(0, 64, 50).astype(np.uint16), "t": rng.uniform(size=50)}
    for holes in ([], [3, 17, 49]):
        cloud = xyz.copy()
        cloud[holes, 1] = np.nan
        msg = pc2.create_cloud(Header(frame_id="lidar"), cloud, extra, dtypes={"t": np.float64})
        rows = pc2.read_points(msg, ("x", "y", "z", "intensity", "ring", "t"), skip_nonfinite=False)
        finite = np.isfinite(rows[:, :3]).all(axis=1)
        points, columns = pc2.read_xyz_and_fields(msg, ["intensity", "ring", "t"])
        np.testing.assert_array_equal(points, rows[finite, :3])
        for c, name in enumerate(("intensity", "ring", "t"), start=3):
            assert columns[name].dtype == np.float64 and columns[name].flags.c_contiguous
            np.testing.assert_array_equal(columns[name], rows[finite, c])
        assert len(points) == 50 - len(holes)
        every_scalar_field = pc2.read_xyz_and_fields(msg)[1]  # the bag reader's call
        assert list(every_scalar_field) == ["intensity", "ring", "t"]
        for name, values in every_scalar_field.items():
            np.testing.assert_array_equal(values, columns[name])
    with pytest.raises(pc2.MissingField, match="no field 'time'"):
        pc2.read_xyz_and_fields(msg, ["time"])


def test_big_endian_hand_built():
    fields = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("ring", 12, 4, 1), ("t", 16, 6, 1)]
    points = [(1.5, -2.25, 1e-3, 7, 123456789), (100.0, 0.0, -7.75, 65535, 4294967295)]
    msg = _hand_built(fields, "fffHxxI", [points], point_step=20, big_endian=True)
    decoded = pc2.read_points(msg, ("x", "y", "z", "ring", "t"))
    expected = np.array(points, dtype=np.float64)
    expected[:, :3] = expected[:, :3].astype(np.float32)
    np.testing.assert_array_equal(decoded, expected)
    structured = pc2.read_structured(msg)
    assert structured.dtype["t"] == np.uint32 and structured.dtype["t"].isnative
    # Read as little-endian, the same bytes mean something else: the flag is honoured.
    msg.is_bigendian = False
    assert not np.array_equal(pc2.read_points(msg, ("ring", "t")), expected[:, 3:])


def test_float64_xyz():
    xyz = np.array([[1.0 + 1e-12, -2.0, math.pi], [1e6 + 0.123456789, 2e-9, -3.0]])
    msg = pc2.create_cloud(Header(), xyz, xyz_dtype=np.float64)
    assert all(f.datatype == PointField.FLOAT64 for f in msg.fields) and msg.point_step == 24
    np.testing.assert_array_equal(pc2.read_xyz(msg), xyz)

    hand = _hand_built([("x", 0, 8, 1), ("y", 8, 8, 1), ("z", 16, 8, 1), ("intensity", 24, 7, 1)], "dddf",
                       [[(*p, 9.0) for p in xyz]], point_step=32)
    np.testing.assert_array_equal(pc2.read_points(hand, ("x", "y", "z", "intensity")),
                                  np.column_stack([xyz, [9.0, 9.0]]))


def test_every_datatype():
    fields = [("i8", 0, 1, 1), ("u8", 1, 2, 1), ("i16", 2, 3, 1), ("u16", 4, 4, 1), ("i32", 8, 5, 1),
              ("u32", 12, 6, 1), ("f32", 16, 7, 1), ("f64", 24, 8, 1)]
    values = [(-128, 255, -32768, 65535, -2147483648, 4294967295, 3.5, -1e300),
              (127, 0, 32767, 0, 2147483647, 0, -0.0, 2.0 ** -1000)]
    for big_endian in (False, True):
        msg = _hand_built(fields, "bBhH2xiIf4xd", [values], point_step=32, big_endian=big_endian)
        names = [f[0] for f in fields]
        np.testing.assert_array_equal(pc2.read_points(msg, names), np.array(values, dtype=np.float64))
        structured = pc2.read_structured(msg)
        assert [structured.dtype[n] for n in names] == [np.dtype(t) for t in
                                                          ("i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8")]
        assert structured["u32"][0] == 4294967295 and structured["i8"][0] == -128


def test_field_with_count_greater_than_one():
    fields = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("rgb3", 12, 2, 3), ("normal", 16, 7, 3)]
    points = [(1.0, 2.0, 3.0, 10, 20, 30, 0.0, 0.0, 1.0), (4.0, 5.0, 6.0, 40, 50, 60, 1.0, 0.0, 0.0)]
    msg = _hand_built(fields, "fffBBBxfff", [points], point_step=28)
    decoded = pc2.read_points(msg, ("x", "rgb3", "normal"))
    assert decoded.shape == (2, 7)
    np.testing.assert_array_equal(decoded, np.array(points, dtype=np.float64)[:, [0, 3, 4, 5, 6, 7, 8]])
    structured = pc2.read_structured(msg)
    assert structured["rgb3"].shape == (2, 3) and structured.dtype["rgb3"].base == np.uint8

    fields_out, point_step, data = pc2.encode_points(
        {"x": [1.0, 2.0], "y": [0.0, 0.0], "z": [0.0, 0.0], "normal": np.eye(3)[:2]}, dtypes={"normal": np.float32}
    )
    assert [(f.name, f.offset, f.count) for f in fields_out][-1] == ("normal", 12, 3) and point_step == 24
    cloud = SimpleNamespace(height=1, width=2, fields=fields_out, is_bigendian=False, point_step=point_step,
                            row_step=2 * point_step, data=data, is_dense=True)
    np.testing.assert_array_equal(pc2.read_points(cloud, ("normal",)), np.eye(3)[:2])
    with pytest.raises(ValueError, match="count"):
        pc2.read_xyz(SimpleNamespace(**{**vars(cloud), "fields": [
            pc2.FieldSpec("x", 0, 7, 1), pc2.FieldSpec("y", 4, 7, 1), pc2.FieldSpec("z", 8, 7, 4)]}))


@pytest.mark.parametrize("container", ["bytes", "bytearray", "memoryview", "array", "numpy", "numpy2d", "list"])
def test_data_containers(container):
    rng = np.random.default_rng(4)
    xyz = rng.normal(size=(50, 3))
    fields, point_step, data = pc2.encode_points({"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]})
    raw = {
        "bytes": data,
        "bytearray": bytearray(data),
        "memoryview": memoryview(data),
        "array": array.array("B", data),
        "numpy": np.frombuffer(data, dtype=np.uint8),
        "numpy2d": np.frombuffer(data, dtype=np.uint8).reshape(50, point_step),
        "list": list(data),
    }[container]
    msg = SimpleNamespace(height=1, width=50, fields=fields, is_bigendian=False, point_step=point_step,
                          row_step=50 * point_step, data=raw, is_dense=True)
    np.testing.assert_array_equal(pc2.read_xyz(msg), xyz.astype(np.float32))


def test_encode_points_layout_and_checks():
    fields, point_step, data = pc2.encode_points(
        {"x": [1.0], "y": [2.0], "z": [3.0], "ring": [5], "intensity": [0.5]},
        dtypes={"ring": np.uint16, "intensity": np.float64},
    )
    assert [(f.name, f.offset, f.datatype) for f in fields] == [
        ("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("ring", 12, 4), ("intensity", 16, 8)]
    assert point_step == 24 and len(data) == 24

    _, padded_step, padded = pc2.encode_points({"x": [1.0, 2.0], "y": [0.0, 0.0], "z": [0.0, 0.0]},
                                               point_step=32, is_bigendian=True)
    assert padded_step == 32 and len(padded) == 64
    assert struct.unpack(">f", padded[32:36])[0] == 2.0

    with pytest.raises(ValueError, match="range"):
        pc2.encode_points({"x": [0.0], "ring": [70000]}, dtypes={"ring": np.uint16})
    with pytest.raises(ValueError, match="non-integral"):
        pc2.encode_points({"x": [0.0], "ring": [1.5]}, dtypes={"ring": np.uint16})
    with pytest.raises(ValueError, match="int64"):
        pc2.encode_points({"x": [0.0], "ring": np.array([1], dtype=np.int64)})
    with pytest.raises(ValueError, match="points"):
        pc2.encode_points({"x": [0.0, 1.0], "y": [0.0]})
    with pytest.raises(ValueError, match="point_step"):
        pc2.encode_points({"x": [0.0], "y": [0.0], "z": [0.0]}, point_step=8)
    with pytest.raises(ValueError, match="range of float32"):
        pc2.encode_points({"x": [1e300]})
    with pytest.raises(ValueError, match="shape"):
        pc2.create_cloud(Header(), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="intensity"):
        pc2.create_cloud(Header(), np.zeros((4, 3)), {"intensity": np.zeros(3, np.float32)})


def test_empty_cloud():
    msg = pc2.create_cloud(Header(), np.zeros((0, 3)))
    assert msg.width == 0 and len(msg.data) == 0
    assert pc2.read_xyz(msg).shape == (0, 3)
    assert pc2.read_structured(msg).shape == (0,)


def _valid_message():
    return pc2.create_cloud(Header(), np.arange(12, dtype=np.float64).reshape(4, 3),
                            {"intensity": np.ones(4, np.float32)})


def _with(msg, **changes):
    attributes = {name: getattr(msg, name) for name in
                  ("height", "width", "fields", "is_bigendian", "point_step", "row_step", "data", "is_dense")}
    attributes.update(changes)
    return SimpleNamespace(**attributes)


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"data": bytes(63)}, "data has 63 bytes"),
        ({"data": bytes(65)}, "data has 65 bytes"),
        ({"row_step": 60, "data": bytes(60)}, "row_step 60 is smaller"),
        ({"height": 2}, "row_step \\* height"),
        ({"point_step": 12, "row_step": 48, "data": bytes(48)}, "'intensity'.*outside point_step"),
        ({"fields": [pc2.FieldSpec("x", 0, 7), pc2.FieldSpec("y", 4, 7)]}, "lacks the coordinate field"),
        ({"fields": [pc2.FieldSpec("x", 0, 7), pc2.FieldSpec("y", 4, 7), pc2.FieldSpec("z", 8, 9)]},
         "unknown datatype 9"),
        ({"fields": [pc2.FieldSpec("x", 0, 7), pc2.FieldSpec("y", 2, 7), pc2.FieldSpec("z", 8, 7)]}, "overlap"),
        ({"fields": [pc2.FieldSpec("x", 0, 7), pc2.FieldSpec("x", 4, 7), pc2.FieldSpec("z", 8, 7)]}, "twice"),
        ({"fields": [pc2.FieldSpec("x", 0, 7), pc2.FieldSpec("y", 4, 7), pc2.FieldSpec("z", 8, 7, 0)]}, "count 0"),
        ({"fields": [pc2.FieldSpec("", 0, 7)]}, "name"),
        ({"point_step": 0, "row_step": 0, "data": b""}, "outside point_step 0"),
        ({"data": "not bytes"}, "not a byte buffer"),
        ({"data": np.zeros(16, dtype=np.float32)}, "dtype float32"),
        ({"data": array.array("f", [0.0] * 16)}, "typecode"),
        ({"width": -4}, "negative"),
        ({"width": 4.0}, "integer"),
    ],
)
def test_malformed_messages_raise_value_error(changes, message):
    msg = _with(_valid_message(), **changes)
    with pytest.raises(ValueError, match=message):
        pc2.read_xyz(msg)


def test_missing_attribute_and_unknown_field_raise_value_error():
    msg = _valid_message()
    with pytest.raises(ValueError, match="no field 'ring'"):
        pc2.read_points(msg, ("x", "ring"))
    with pytest.raises(ValueError, match="string"):
        pc2.read_points(msg, "xyz")
    broken = _with(msg)
    del broken.row_step
    with pytest.raises(ValueError, match="row_step"):
        pc2.read_points(broken)
    with pytest.raises(ValueError, match="typestore"):
        pc2.create_cloud_rosbags(object(), None, np.zeros((1, 3)))
