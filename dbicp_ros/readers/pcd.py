"""PCD file parser (Point Cloud Library format, versions 0.5 to 0.7), numpy only.

Supported: DATA ascii and DATA binary (little-endian, one record of all fields per point),
arbitrary FIELDS with SIZE / TYPE (I signed, U unsigned, F float) / COUNT, organised
clouds (HEIGHT > 1, flattened row by row). DATA binary_compressed (LZF) raises a ValueError
that says how to convert the file. VIEWPOINT is returned but not applied: points are given
as stored (for the readers here, the sensor frame).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dbicp_ros.errors import InputError

_KIND = {"I": "i", "U": "u", "F": "f"}
_VALID_SIZES = {"I": (1, 2, 4, 8), "U": (1, 2, 4, 8), "F": (4, 8)}
_MAX_HEADER_BYTES = 1 << 16


@dataclass
class PcdCloud:
    """A parsed PCD file.

    fields:    name -> (N,) array, or (N, COUNT) for fields with COUNT > 1, in the file's
               numeric type; repeated names (e.g. PCL's "_" padding) get suffixes _1, _2.
    width, height: as in the header (N = width * height).
    viewpoint: (7,) tx ty tz qw qx qy qz of the acquisition viewpoint (not applied).
    data:      "ascii" or "binary".
    """

    fields: dict[str, np.ndarray]
    width: int
    height: int
    viewpoint: np.ndarray = field(default_factory=lambda: np.array([0, 0, 0, 1, 0, 0, 0.0]))
    data: str = "binary"

    def __len__(self) -> int:
        return self.width * self.height

    def xyz(self) -> np.ndarray:
        """(N,3) float64 x, y, z columns (all points, finite or not)."""
        missing = [name for name in ("x", "y", "z") if name not in self.fields]
        if missing:
            raise InputError(f"PCD cloud has no field(s) {missing}; fields are {list(self.fields)}")
        return np.stack([self.fields[n].astype(np.float64) for n in ("x", "y", "z")], axis=1)


def _parse_header(raw: bytes, path: Path) -> tuple[dict[str, list[str]], int]:
    """Header entries (keyword -> values) and the byte offset where the data starts."""
    entries: dict[str, list[str]] = {}
    offset = 0
    while True:
        end = raw.find(b"\n", offset)
        if end < 0 or end > _MAX_HEADER_BYTES:
            raise InputError(f"{path}: PCD header has no DATA line")
        line = raw[offset:end].decode("ascii", errors="replace").strip()
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        keyword, *values = line.split()
        keyword = keyword.upper()
        entries[keyword] = values
        if keyword == "DATA":
            return entries, offset


def _int_entry(entries: dict[str, list[str]], key: str, path: Path) -> int:
    values = entries.get(key)
    if not values or len(values) != 1 or not values[0].isdigit():
        raise InputError(f"{path}: PCD header {key} must be one non-negative integer, got {values}")
    return int(values[0])


def _layout(entries: dict[str, list[str]], path: Path) -> tuple[list[str], np.dtype]:
    """Unique field names and the little-endian structured dtype of one point record."""
    names = entries.get("FIELDS")
    if not names:
        raise InputError(f"{path}: PCD header has no FIELDS line")
    sizes = entries.get("SIZE")
    types = entries.get("TYPE")
    counts = entries.get("COUNT", ["1"] * len(names))
    for key, values in (("SIZE", sizes), ("TYPE", types), ("COUNT", counts)):
        if values is None or len(values) != len(names):
            raise InputError(f"{path}: PCD header {key} has {0 if values is None else len(values)} "
                             f"entries for {len(names)} FIELDS")
    unique: list[str] = []
    formats = []
    for name, size, typ, count in zip(names, sizes, types, counts):
        typ = typ.upper()
        if typ not in _KIND or not size.isdigit() or int(size) not in _VALID_SIZES[typ]:
            raise InputError(f"{path}: PCD field {name!r} has unsupported TYPE {typ} SIZE {size}")
        if not count.isdigit() or int(count) < 1:
            raise InputError(f"{path}: PCD field {name!r} has invalid COUNT {count}")
        base, k = name, 1
        while name in unique:
            name = f"{base}_{k}"
            k += 1
        unique.append(name)
        scalar = np.dtype(f"<{_KIND[typ]}{size}")
        formats.append(scalar if int(count) == 1 else np.dtype((scalar, (int(count),))))
    return unique, np.dtype({"names": unique, "formats": formats})


def read_pcd(path) -> PcdCloud:
    """Parse a PCD file; ValueError names the file and the problem for malformed input."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"PCD file {path} does not exist")
    raw = path.read_bytes()
    entries, offset = _parse_header(raw, path)
    names, record = _layout(entries, path)
    width = _int_entry(entries, "WIDTH", path)
    height = _int_entry(entries, "HEIGHT", path) if "HEIGHT" in entries else 1
    n_points = _int_entry(entries, "POINTS", path) if "POINTS" in entries else width * height
    if n_points != width * height:
        raise InputError(f"{path}: PCD header POINTS {n_points} != WIDTH {width} x HEIGHT {height}")
    viewpoint = np.array([0, 0, 0, 1, 0, 0, 0.0])
    if "VIEWPOINT" in entries:
        try:
            viewpoint = np.array([float(v) for v in entries["VIEWPOINT"]])
        except ValueError:
            viewpoint = np.empty(0)
        if viewpoint.size != 7:
            raise InputError(f"{path}: PCD header VIEWPOINT must hold 7 numbers, got "
                             f"{entries['VIEWPOINT']}")
    data_format = entries["DATA"][0].lower() if entries["DATA"] else ""
    if data_format == "binary":
        needed = n_points * record.itemsize
        if len(raw) - offset < needed:
            raise InputError(f"{path}: PCD binary data is truncated: {len(raw) - offset} bytes "
                             f"for {n_points} points of {record.itemsize} bytes ({needed} bytes)")
        records = np.frombuffer(raw, dtype=record, count=n_points, offset=offset)
        fields = {name: np.array(records[name]) for name in names}
    elif data_format == "ascii":
        tokens = raw[offset:].split()
        widths = [int(np.prod(record[name].shape, dtype=int)) for name in names]
        per_point = sum(widths)
        if len(tokens) != n_points * per_point:
            raise InputError(f"{path}: PCD ascii data holds {len(tokens)} values, expected "
                             f"{n_points} points x {per_point} values")
        try:
            values = np.array(tokens, dtype=np.float64).reshape(n_points, per_point)
        except ValueError:
            raise InputError(f"{path}: PCD ascii data contains a non-numeric value") from None
        fields = {}
        starts = np.cumsum([0, *widths])
        for name, start, width_f in zip(names, starts, widths):
            sub = record[name]
            scalar = (sub.base if sub.shape else sub).newbyteorder("=")
            block = values[:, start:start + width_f]
            if scalar.kind in "iu" and not np.all(np.isfinite(block) & (block == np.round(block))):
                raise InputError(f"{path}: PCD ascii field {name!r} of integer TYPE holds a "
                                 "non-integer value")
            fields[name] = (block if sub.shape else block[:, 0]).astype(scalar)
    elif data_format == "binary_compressed":
        raise InputError(f"{path}: PCD DATA binary_compressed (LZF) is not supported; convert "
                         "it to binary first (e.g. pcl_convert_pcd_ascii_binary <in> <out> 1, "
                         "or open3d.io.write_point_cloud(..., compressed=False))")
    else:
        raise InputError(f"{path}: unknown PCD DATA format {entries['DATA']}")
    return PcdCloud(fields=fields, width=width, height=height, viewpoint=viewpoint,
                    data=data_format)
