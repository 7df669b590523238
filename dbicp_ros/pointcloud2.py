"""PointCloud2 codec in numpy: any field layout to arrays and back.

Decoding is duck-typed: anything with the ``sensor_msgs/msg/PointCloud2`` attributes
(rclpy messages, rosbags messages, hand-built objects). Points are returned as stored: in
the frame ``msg.header.frame_id``, metres (REP 103); organized clouds are flattened row by
row. The bytes are read with one numpy structured dtype, no Python loop over points. Only
numpy is imported here (``create_cloud`` imports ``sensor_msgs`` when called), so replay
and training use this module without a ROS installation.
"""
from __future__ import annotations

import array
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

# sensor_msgs/msg/PointField datatype constants.
INT8 = 1
UINT8 = 2
INT16 = 3
UINT16 = 4
INT32 = 5
UINT32 = 6
FLOAT32 = 7
FLOAT64 = 8

DATATYPE_TO_DTYPE: dict[int, np.dtype] = {
    INT8: np.dtype(np.int8),
    UINT8: np.dtype(np.uint8),
    INT16: np.dtype(np.int16),
    UINT16: np.dtype(np.uint16),
    INT32: np.dtype(np.int32),
    UINT32: np.dtype(np.uint32),
    FLOAT32: np.dtype(np.float32),
    FLOAT64: np.dtype(np.float64),
}

_KIND_SIZE_TO_DATATYPE = {(dtype.kind, dtype.itemsize): code for code, dtype in DATATYPE_TO_DTYPE.items()}

XYZ = ("x", "y", "z")


@dataclass(frozen=True)
class FieldSpec:
    """One PointField: ``count`` values of ``datatype`` starting ``offset`` bytes into a point."""

    name: str
    offset: int
    datatype: int
    count: int = 1

    @property
    def dtype(self) -> np.dtype:
        """Native-endian numpy dtype of one value of this field."""
        return DATATYPE_TO_DTYPE[self.datatype]

    @property
    def nbytes(self) -> int:
        """Bytes the field occupies inside a point (``count * itemsize``)."""
        return self.count * self.dtype.itemsize


@dataclass(frozen=True)
class CloudLayout:
    """The byte layout of one point: fields, ``point_step`` (bytes per point) and byte order.

    Build it with ``CloudLayout.from_msg(msg)`` (validates the fields) or
    ``CloudLayout.packed(dtypes)`` (fields packed with natural alignment, for encoding).
    """

    fields: tuple[FieldSpec, ...]
    point_step: int
    is_bigendian: bool = False

    def __post_init__(self) -> None:
        _validate_fields(self.fields, self.point_step)

    @classmethod
    def from_msg(cls, msg: Any) -> "CloudLayout":
        """Layout of a PointCloud2-like message; ValueError if its fields are malformed."""
        for attribute in ("fields", "point_step", "is_bigendian"):
            if not hasattr(msg, attribute):
                raise ValueError(f"PointCloud2 message has no attribute {attribute!r}")
        fields = tuple(_field_spec(field, index) for index, field in enumerate(msg.fields))
        return cls(fields, _non_negative_int(msg.point_step, "point_step"), bool(msg.is_bigendian))

    @classmethod
    def packed(
        cls,
        dtypes: Mapping[str, Any],
        counts: Mapping[str, int] | None = None,
        point_step: int | None = None,
        is_bigendian: bool = False,
    ) -> "CloudLayout":
        """Fields in the order of ``dtypes``, each aligned to its item size; ``point_step``
        defaults to the packed size rounded up to the largest item size and may be given
        larger to leave padding at the end of each point (e.g. 32 bytes as PCL does)."""
        counts = dict(counts or {})
        fields = []
        offset = 0
        alignment = 1
        for name, dtype_like in dtypes.items():
            datatype = datatype_of(dtype_like, name)
            itemsize = DATATYPE_TO_DTYPE[datatype].itemsize
            count = counts.get(name, 1)
            offset = -(-offset // itemsize) * itemsize
            fields.append(FieldSpec(name, offset, datatype, count))
            offset += itemsize * count
            alignment = max(alignment, itemsize)
        natural_step = -(-offset // alignment) * alignment
        if point_step is None:
            point_step = natural_step
        elif point_step < offset:
            raise ValueError(f"point_step {point_step} is smaller than the {offset} bytes the fields need")
        return cls(tuple(fields), int(point_step), bool(is_bigendian))

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(field.name for field in self.fields)

    def field(self, name: str) -> FieldSpec:
        """The field called ``name``; ValueError naming the available fields otherwise."""
        for field in self.fields:
            if field.name == name:
                return field
        raise ValueError(f"PointCloud2 has no field {name!r}; fields are {list(self.names)}")

    def dtype(self, names: Iterable[str] | None = None) -> np.dtype:
        """Structured dtype of one stored point (item size ``point_step``, the message's byte
        order); restricted to ``names`` when given. Fields with ``count > 1`` are subarrays."""
        selected = self.fields if names is None else [self.field(name) for name in names]
        order = ">" if self.is_bigendian else "<"
        formats = []
        for field in selected:
            base = field.dtype.newbyteorder(order)
            formats.append(base if field.count == 1 else np.dtype((base, (field.count,))))
        return np.dtype(
            {
                "names": [field.name for field in selected],
                "formats": formats,
                "offsets": [field.offset for field in selected],
                "itemsize": self.point_step,
            }
        )


def datatype_of(dtype_like: Any, name: str = "column") -> int:
    """PointField datatype constant of a numpy scalar dtype (byte order ignored)."""
    try:
        dtype = np.dtype(dtype_like)
    except TypeError as error:
        raise ValueError(f"{name}: {dtype_like!r} is not a numpy dtype") from error
    datatype = _KIND_SIZE_TO_DATATYPE.get((dtype.kind, dtype.itemsize))
    if datatype is None:
        supported = ", ".join(str(d) for d in DATATYPE_TO_DTYPE.values())
        raise ValueError(f"{name}: dtype {dtype} has no PointField datatype (supported: {supported})")
    return datatype


# ----------------------------------------------------------------------------------------------
# decoding


def read_structured(msg: Any, organized: bool = False) -> np.ndarray:
    """All fields of the cloud as a numpy structured array with the message's own dtypes.

    Returns a packed, native-endian copy: shape ``(height * width,)``, or ``(height, width)``
    when ``organized`` is true. Fields with ``count > 1`` are subarray fields of shape
    ``(count,)``. Non-finite points are kept (skip them with ``read_points``).
    """
    layout, view = _stored_points(msg)
    native = np.dtype(
        [
            (field.name, field.dtype) if field.count == 1 else (field.name, field.dtype, (field.count,))
            for field in layout.fields
        ]
    )
    out = np.empty(view.shape, dtype=native)
    for field in layout.fields:
        out[field.name] = view[field.name]
    return out if organized else out.reshape(-1)


def read_points(
    msg: Any,
    field_names: Sequence[str] = XYZ,
    skip_nonfinite: bool = True,
) -> np.ndarray:
    """The requested fields as an ``(N, k)`` float64 array, one row per point.

    ``k`` is the number of requested values per point: ``len(field_names)`` when every field has
    ``count == 1``; a field with ``count > 1`` contributes ``count`` consecutive columns. With
    ``skip_nonfinite`` a point is dropped when any requested value is NaN or infinite (integer
    fields are always finite). Rows of an organized cloud are concatenated row by row.
    """
    if isinstance(field_names, str):
        raise ValueError(f"field_names must be a sequence of names, not the string {field_names!r}")
    field_names = tuple(field_names)
    if not field_names:
        raise ValueError("field_names is empty")
    layout, view = _stored_points(msg)
    return _point_rows(layout, view.reshape(-1), field_names, skip_nonfinite)


def _point_rows(layout: CloudLayout, flat: np.ndarray, field_names: Sequence[str],
                skip_nonfinite: bool) -> np.ndarray:
    """``read_points`` on a validated layout and its flat structured view of the points."""
    fields = [layout.field(name) for name in field_names]
    points = np.empty((len(flat), sum(field.count for field in fields)), dtype=np.float64)
    finite = None
    column = 0
    for field in fields:
        values = flat[field.name]
        points[:, column : column + field.count] = values.reshape(len(flat), field.count)
        column += field.count
        if skip_nonfinite and field.dtype.kind == "f":
            field_finite = np.isfinite(values)
            if field.count > 1:
                field_finite = field_finite.all(axis=1)
            finite = field_finite if finite is None else finite & field_finite
    if finite is not None and not finite.all():
        points = np.compress(finite, points, axis=0)  # several times faster than points[finite]
    return points


def read_xyz(msg: Any) -> np.ndarray:
    """``(N, 3)`` float64 x, y, z in metres (frame ``msg.header.frame_id``), NaN/inf removed."""
    layout, view = _stored_points(msg)
    _check_xyz(layout)
    return _point_rows(layout, view.reshape(-1), XYZ, skip_nonfinite=True)


def _check_xyz(layout: CloudLayout) -> None:
    missing = [name for name in XYZ if name not in layout.names]
    if missing:
        raise ValueError(f"PointCloud2 lacks the coordinate field(s) {missing}; fields are {list(layout.names)}")
    for name in XYZ:
        if layout.field(name).count != 1:
            raise ValueError(f"PointCloud2 field {name!r} has count {layout.field(name).count}, expected 1")


def read_xyz_and_fields(msg: Any, field_names: Sequence[str] | None = None
                        ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """``(N, 3)`` float64 x, y, z (as ``read_xyz``) and the ``(N,)`` float64 values of the
    scalar fields (``count == 1``) ``field_names`` of the same points, the points with a
    non-finite coordinate removed from all of them. The cloud is parsed once, and each field
    is converted straight from the message's buffer into its own contiguous array.
    ``field_names`` None: every scalar field other than x, y, z, in the message's order.
    ``MissingField`` for a field the cloud lacks, ValueError for a malformed cloud or a
    requested field with ``count != 1``."""
    layout, view = _stored_points(msg)
    _check_xyz(layout)
    flat = view.reshape(-1)
    if field_names is None:
        field_names = [field.name for field in layout.fields if field.count == 1 and field.name not in XYZ]
    columns = {}
    for name in field_names:
        if name not in layout.names:
            raise MissingField(f"PointCloud2 has no field {name!r}; fields are {list(layout.names)}")
        if layout.field(name).count != 1:
            raise ValueError(f"PointCloud2 field {name!r} has count {layout.field(name).count}, expected 1")
        columns[name] = flat[name].astype(np.float64)
    xyz = _point_rows(layout, flat, XYZ, skip_nonfinite=False)
    if not np.isfinite(xyz).all():  # the flat check first: the per-point one costs more
        finite = np.isfinite(xyz).all(axis=1)
        xyz = np.compress(finite, xyz, axis=0)
        columns = {name: np.compress(finite, values) for name, values in columns.items()}
    return xyz, columns


def read_xyz_and_field(msg: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    """``(N, 3)`` float64 x, y, z (as ``read_xyz``) and the ``(N,)`` float64 values of the
    scalar field ``name`` of the same points (e.g. per-point times), the points with a
    non-finite coordinate removed from both. ``MissingField`` (a ValueError naming the fields
    there are) when the cloud has no field ``name``; ValueError for a malformed cloud or a
    field with ``count != 1``."""
    xyz, columns = read_xyz_and_fields(msg, (name,))
    return xyz, columns[name]


class MissingField(ValueError):
    """A PointCloud2 lacks a field it was asked for."""


def data_as_uint8(data: Any) -> np.ndarray:
    """A flat ``uint8`` view (no copy where possible) of message data given as bytes,
    bytearray, memoryview, array.array, a numpy array or a sequence of ints in [0, 255]."""
    if isinstance(data, np.ndarray):
        if data.dtype == np.uint8 or data.dtype == np.int8:
            return np.ascontiguousarray(data).reshape(-1).view(np.uint8)
        raise ValueError(f"PointCloud2 data is a numpy array of dtype {data.dtype}; expected uint8")
    if isinstance(data, (bytes, bytearray, memoryview, array.array)):
        if isinstance(data, array.array) and data.typecode not in ("B", "b"):
            raise ValueError(f"PointCloud2 data is an array.array of typecode {data.typecode!r}; expected 'B'")
        return np.frombuffer(data, dtype=np.uint8)
    if isinstance(data, (list, tuple)):
        return _ints_to_uint8(np.asarray(data))
    raise ValueError(f"PointCloud2 data of type {type(data).__name__} is not a byte buffer")


def _ints_to_uint8(values: np.ndarray) -> np.ndarray:
    if values.size and (values.dtype.kind not in "iu" or values.min() < 0 or values.max() > 255):
        raise ValueError("PointCloud2 data must hold integers in [0, 255]")
    return values.astype(np.uint8).reshape(-1)


def _stored_points(msg: Any) -> tuple[CloudLayout, np.ndarray]:
    """Validated layout and a zero-copy ``(height, width)`` structured view of the points."""
    for attribute in ("height", "width", "row_step", "data"):
        if not hasattr(msg, attribute):
            raise ValueError(f"PointCloud2 message has no attribute {attribute!r}")
    layout = CloudLayout.from_msg(msg)
    height = _non_negative_int(msg.height, "height")
    width = _non_negative_int(msg.width, "width")
    row_step = _non_negative_int(msg.row_step, "row_step")
    data = data_as_uint8(msg.data)
    if height * width == 0:
        if len(data) != row_step * height:
            raise ValueError(f"empty PointCloud2 (height {height}, width {width}) carries {len(data)} data bytes")
        return layout, np.empty((height, width), dtype=layout.dtype())
    if layout.point_step == 0:
        raise ValueError("PointCloud2 point_step is 0 for a non-empty cloud")
    if not layout.fields:
        raise ValueError("PointCloud2 has no fields")
    if row_step < width * layout.point_step:
        raise ValueError(
            f"PointCloud2 row_step {row_step} is smaller than width * point_step = "
            f"{width} * {layout.point_step} = {width * layout.point_step}"
        )
    if len(data) != row_step * height:
        raise ValueError(
            f"PointCloud2 data has {len(data)} bytes; row_step * height = {row_step} * {height} = "
            f"{row_step * height}"
        )
    view = np.ndarray(
        shape=(height, width),
        dtype=layout.dtype(),
        buffer=data,
        offset=0,
        strides=(row_step, layout.point_step),
    )
    return layout, view


def _field_spec(field: Any, index: int) -> FieldSpec:
    for attribute in ("name", "offset", "datatype", "count"):
        if not hasattr(field, attribute):
            raise ValueError(f"PointCloud2 field #{index} has no attribute {attribute!r}")
    name = field.name
    if not isinstance(name, str) or not name:
        raise ValueError(f"PointCloud2 field #{index} has an empty or non-string name {name!r}")
    datatype = _non_negative_int(field.datatype, f"field {name!r} datatype")
    if datatype not in DATATYPE_TO_DTYPE:
        raise ValueError(f"PointCloud2 field {name!r} has unknown datatype {datatype} (valid: 1..8)")
    return FieldSpec(
        name,
        _non_negative_int(field.offset, f"field {name!r} offset"),
        datatype,
        _non_negative_int(field.count, f"field {name!r} count"),
    )


def _validate_fields(fields: Sequence[FieldSpec], point_step: int) -> None:
    seen: set[str] = set()
    for field in fields:
        if field.name in seen:
            raise ValueError(f"PointCloud2 field {field.name!r} appears twice")
        seen.add(field.name)
        if field.datatype not in DATATYPE_TO_DTYPE:
            raise ValueError(f"PointCloud2 field {field.name!r} has unknown datatype {field.datatype} (valid: 1..8)")
        if field.count < 1:
            raise ValueError(f"PointCloud2 field {field.name!r} has count {field.count}; expected >= 1")
        if field.offset < 0 or field.offset + field.nbytes > point_step:
            raise ValueError(
                f"PointCloud2 field {field.name!r} (offset {field.offset}, {field.nbytes} bytes) lies "
                f"outside point_step {point_step}"
            )
    ordered = sorted(fields, key=lambda f: f.offset)
    for previous, current in zip(ordered, ordered[1:]):
        if current.offset < previous.offset + previous.nbytes:
            raise ValueError(f"PointCloud2 fields {previous.name!r} and {current.name!r} overlap")


def _non_negative_int(value: Any, what: str) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"PointCloud2 {what} must be an integer, got {value!r}")
    if value < 0:
        raise ValueError(f"PointCloud2 {what} is negative ({value})")
    return int(value)


# ----------------------------------------------------------------------------------------------
# encoding


def encode_points(
    columns: Mapping[str, Any],
    dtypes: Mapping[str, Any] | None = None,
    point_step: int | None = None,
    is_bigendian: bool = False,
) -> tuple[list[FieldSpec], int, bytes]:
    """Pack named columns into PointCloud2 bytes; returns ``(fields, point_step, data)``.

    ``columns`` maps field names to arrays of shape ``(N,)`` (or ``(N, count)`` for a field
    with ``count > 1``), in field order. ``dtypes`` gives a field's stored dtype; by default
    x, y, z are float32 and other columns keep their own dtype (which must be one of the
    eight PointField types). Values are checked to fit integer dtypes exactly. ``point_step``
    may exceed the packed size to leave padding. ``data`` is ``row_step = N * point_step``
    bytes, in big-endian order when ``is_bigendian``.
    """
    layout, points = _pack(columns, dtypes, point_step, is_bigendian)
    return list(layout.fields), layout.point_step, points.tobytes()


def _pack(
    columns: Mapping[str, Any],
    dtypes: Mapping[str, Any] | None,
    point_step: int | None,
    is_bigendian: bool,
) -> tuple[CloudLayout, np.ndarray]:
    """Layout and the packed structured array (``(N,)``, item size ``point_step``)."""
    if not columns:
        raise ValueError("encode_points needs at least one column")
    dtypes = dict(dtypes or {})
    unknown = set(dtypes) - set(columns)
    if unknown:
        raise ValueError(f"dtypes given for missing column(s) {sorted(unknown)}")
    arrays: dict[str, np.ndarray] = {}
    counts: dict[str, int] = {}
    stored: dict[str, Any] = {}
    num_points = None
    for name, column in columns.items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"column name {name!r} is not a non-empty string")
        values = np.asarray(column)
        if values.ndim not in (1, 2):
            raise ValueError(f"column {name!r} has shape {values.shape}; expected (N,) or (N, count)")
        if num_points is None:
            num_points = len(values)
        elif len(values) != num_points:
            raise ValueError(f"column {name!r} has {len(values)} points; earlier columns have {num_points}")
        if values.ndim == 2 and values.shape[1] < 1:
            raise ValueError(f"column {name!r} has shape {values.shape}; count must be >= 1")
        counts[name] = 1 if values.ndim == 1 else values.shape[1]
        if name in dtypes:
            stored[name] = dtypes[name]
        elif name in XYZ:
            stored[name] = np.float32
        else:
            if (values.dtype.kind, values.dtype.itemsize) not in _KIND_SIZE_TO_DATATYPE:
                raise ValueError(
                    f"column {name!r} has dtype {values.dtype}, which no PointField datatype holds; "
                    f"give its stored dtype in dtypes (e.g. dtypes={{{name!r}: numpy.uint16}})"
                )
            stored[name] = values.dtype
        arrays[name] = values
    layout = CloudLayout.packed(stored, counts, point_step, is_bigendian)
    points = np.zeros(num_points, dtype=layout.dtype())
    for field in layout.fields:
        values = arrays[field.name]
        _check_representable(values, field)
        points[field.name] = values
    return layout, points


def _check_representable(values: np.ndarray, field: FieldSpec) -> None:
    """ValueError if ``values`` cannot be stored as ``field.dtype`` without changing them
    (non-numeric input, non-integral or out-of-range values for integer fields)."""
    if values.dtype.kind not in "biuf":
        raise ValueError(f"column {field.name!r} has dtype {values.dtype}; expected numbers")
    target = field.dtype
    if values.size == 0:
        return
    if target.kind == "f":
        if values.dtype.kind == "f" and values.dtype.itemsize > target.itemsize:
            finite = np.isfinite(values)
            if (finite & (np.abs(values) > np.finfo(target).max)).any():
                raise ValueError(f"column {field.name!r} has values beyond the range of {target}")
        return
    if values.dtype.kind == "f":
        if not np.isfinite(values).all():
            raise ValueError(f"column {field.name!r} has non-finite values; its field type is {target}")
        if not (values == np.round(values)).all():
            raise ValueError(f"column {field.name!r} has non-integral values; its field type is {target}")
    info = np.iinfo(target)
    if values.min() < info.min or values.max() > info.max:
        raise ValueError(
            f"column {field.name!r} has values in [{values.min()}, {values.max()}] outside the "
            f"range of {target} [{info.min}, {info.max}]"
        )


def _cloud_columns(xyz: Any, extra: Mapping[str, Any] | None) -> tuple[dict[str, np.ndarray], int, int]:
    """Flat columns (x, y, z, extra...) and (height, width) from ``xyz`` (N,3) or (H,W,3)."""
    xyz = np.asarray(xyz)
    if xyz.ndim == 2 and xyz.shape[1] == 3:
        height, width = 1, xyz.shape[0]
    elif xyz.ndim == 3 and xyz.shape[2] == 3:
        height, width = xyz.shape[:2]
    else:
        raise ValueError(f"xyz has shape {xyz.shape}; expected (N, 3) or (height, width, 3)")
    flat = xyz.reshape(-1, 3)
    columns: dict[str, np.ndarray] = {"x": flat[:, 0], "y": flat[:, 1], "z": flat[:, 2]}
    for name, values in (extra or {}).items():
        if name in columns:
            raise ValueError(f"extra column {name!r} duplicates a coordinate")
        values = np.asarray(values)
        if values.shape[:2] == (height, width) and xyz.ndim == 3:
            values = values.reshape((height * width,) + values.shape[2:])
        if len(values) != height * width:
            raise ValueError(f"extra column {name!r} has shape {values.shape}; the cloud has {height * width} points")
        columns[name] = values
    return columns, height, width


def _encoded_cloud(xyz, extra, dtypes, point_step, xyz_dtype):
    columns, height, width = _cloud_columns(xyz, extra)
    stored = {name: xyz_dtype for name in XYZ}
    stored.update(dtypes or {})
    layout, points = _pack(columns, stored, point_step, False)
    is_dense = bool(
        np.isfinite(columns["x"]).all() and np.isfinite(columns["y"]).all() and np.isfinite(columns["z"]).all()
    )
    return layout, points.reshape(-1).view(np.uint8), height, width, is_dense


def create_cloud(
    header: Any,
    xyz: Any,
    extra: Mapping[str, Any] | None = None,
    dtypes: Mapping[str, Any] | None = None,
    point_step: int | None = None,
    xyz_dtype: Any = np.float32,
) -> Any:
    """An rclpy ``sensor_msgs.msg.PointCloud2`` holding ``xyz`` and ``extra`` columns.

    ``header`` is a ``std_msgs.msg.Header`` (``frame_id`` is the frame of ``xyz``, metres).
    ``xyz`` is ``(N, 3)`` (unorganized, height 1) or ``(height, width, 3)`` (organized; then
    extra columns are ``(height, width)`` or flat ``(height * width,)``). x, y, z are stored as
    ``xyz_dtype`` (float32 by default); extra columns as ``dtypes[name]`` or their own dtype.
    Little-endian, no row padding; ``is_dense`` is true when every coordinate is finite.
    """
    from sensor_msgs.msg import PointCloud2, PointField  # rclpy only when building rclpy messages

    layout, data, height, width, is_dense = _encoded_cloud(xyz, extra, dtypes, point_step, xyz_dtype)
    msg = PointCloud2()
    msg.header = header
    msg.height = height
    msg.width = width
    msg.fields = [
        PointField(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count) for f in layout.fields
    ]
    msg.is_bigendian = False
    msg.point_step = layout.point_step
    msg.row_step = layout.point_step * width
    buffer = array.array("B")
    buffer.frombytes(memoryview(data))
    msg.data = buffer
    msg.is_dense = is_dense
    return msg


def create_cloud_rosbags(
    typestore: Any,
    header: Any,
    xyz: Any,
    extra: Mapping[str, Any] | None = None,
    dtypes: Mapping[str, Any] | None = None,
    point_step: int | None = None,
    xyz_dtype: Any = np.float32,
) -> Any:
    """The rosbags ``sensor_msgs/msg/PointCloud2`` of ``typestore`` (e.g.
    ``get_typestore(Stores.ROS2_JAZZY)``) holding ``xyz`` and ``extra``; ``header`` is that
    typestore's ``std_msgs/msg/Header``. Same layout rules as ``create_cloud``."""
    try:
        cloud_type = typestore.types["sensor_msgs/msg/PointCloud2"]
        field_type = typestore.types["sensor_msgs/msg/PointField"]
    except (AttributeError, KeyError, TypeError) as error:
        raise ValueError("typestore does not provide sensor_msgs/msg/PointCloud2 and PointField") from error
    layout, data, height, width, is_dense = _encoded_cloud(xyz, extra, dtypes, point_step, xyz_dtype)
    return cloud_type(
        header=header,
        height=height,
        width=width,
        fields=[field_type(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count) for f in layout.fields],
        is_bigendian=False,
        point_step=layout.point_step,
        row_step=layout.point_step * width,
        data=data,
        is_dense=is_dense,
    )
