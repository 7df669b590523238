"""Shard files of the ICP-error data set: one .npz per shard, readable with numpy alone.

A shard holds `n` registrations, each array's first axis indexing them (pair-major,
guess-minor); `SHARD_FIELDS` lists the fields (the filtered pair, T_hat, T_gt, T_init, xi,
ICP diagnostics, analytic covariances, indices, labels, sampling seeds, stamps), in metres
and radians, frames as in docs/architecture.md. Members are stored uncompressed, without
pickle and with a fixed zip timestamp, so the same arrays give byte-identical files and
checksums; the layout table: docs/architecture.md.
"""
from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np

from dbicp_ros.errors import InputError
from dbicp_ros.files import atomic_write, file_sha256

# name -> (dtype, shape after the registration axis; "M" is the number of sampled points)
SHARD_FIELDS: dict[str, tuple[str, tuple]] = {
    "reading_points": ("float32", ("M", 3)),
    "reference_points": ("float32", ("M", 3)),
    "T_hat": ("float64", (4, 4)),
    "T_gt": ("float64", (4, 4)),
    "T_init": ("float64", (4, 4)),
    "xi": ("float64", (6,)),
    "fitness": ("float64", ()),
    "inlier_rmse": ("float64", ()),
    "num_iterations": ("int32", ()),
    "converged": ("bool", ()),
    "cov_hessian": ("float64", (6, 6)),
    "cov_censi": ("float64", (6, 6)),
    "source_index": ("int32", ()),
    "pair_index": ("int32", ()),
    "guess_index": ("int32", ()),
    "environment": ("unicode", ()),
    "guess_strategy": ("unicode", ()),
    "sampling_seed": ("uint64", ()),
    "stamp_reference": ("float64", ()),
    "stamp_reading": ("float64", ()),
}

_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def shard_file_name(index: int) -> str:
    """File name of shard `index` (e.g. shard-000012.npz)."""
    if int(index) != index or index < 0:
        raise ValueError(f"shard index must be a non-negative integer, got {index}")
    return f"shard-{int(index):06d}.npz"


def check_shard_arrays(arrays: dict[str, np.ndarray], what: str = "shard") -> dict[str, np.ndarray]:
    """The shard arrays cast to their dtypes, in SHARD_FIELDS order; ValueError on a missing
    or extra field, a wrong shape, or registration counts that disagree."""
    missing = [name for name in SHARD_FIELDS if name not in arrays]
    extra = [name for name in arrays if name not in SHARD_FIELDS]
    if missing or extra:
        raise ValueError(f"{what}: missing fields {missing}, unknown fields {extra}")
    count = None
    num_points = None
    checked = {}
    for name, (dtype, trailing) in SHARD_FIELDS.items():
        array = np.asarray(arrays[name])
        if dtype == "unicode":
            if array.dtype.kind not in "UO":
                raise ValueError(f"{what}: field {name!r} must hold strings, got dtype {array.dtype}")
            array = array.astype(str)
        else:
            if dtype == "bool" and array.dtype != bool:
                raise ValueError(f"{what}: field {name!r} must be boolean, got dtype {array.dtype}")
            array = array.astype(dtype, copy=False)
        if array.ndim != 1 + len(trailing):
            raise ValueError(f"{what}: field {name!r} has shape {array.shape}, expected (n, {trailing})")
        expected = []
        for size in trailing:
            if size == "M":
                num_points = array.shape[1] if num_points is None else num_points
                size = num_points
            expected.append(size)
        if tuple(array.shape[1:]) != tuple(expected):
            raise ValueError(f"{what}: field {name!r} has shape {array.shape}, expected (n, {tuple(expected)})")
        count = array.shape[0] if count is None else count
        if array.shape[0] != count:
            raise ValueError(f"{what}: field {name!r} holds {array.shape[0]} registrations, others {count}")
        checked[name] = np.ascontiguousarray(array)
    return checked


def write_shard(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> str:
    """Write a shard atomically (temporary file in the same folder, then rename).

    The file is a standard .npz (uncompressed zip of .npy members) with fixed member
    timestamps, so equal arrays give equal bytes. Returns the file's sha256 (hex)."""
    path = Path(path)
    checked = check_shard_arrays(arrays, what=str(path))

    def write(temporary: Path) -> str:
        with zipfile.ZipFile(temporary, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as archive:
            for name, array in checked.items():
                info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)
                info.external_attr = 0o644 << 16
                with archive.open(info, "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, array, allow_pickle=False)
        return file_sha256(temporary)

    return atomic_write(path, write)


def read_shard(path: str | os.PathLike, fields: list[str] | tuple[str, ...] | None = None
               ) -> dict[str, np.ndarray]:
    """The arrays of a shard (all fields, or only `fields`), loaded into memory.

    Raises FileNotFoundError for a missing file and ValueError for an unreadable one or a
    field it does not hold."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"shard {path} does not exist")
    wanted = list(SHARD_FIELDS) if fields is None else list(fields)
    unknown = [name for name in wanted if name not in SHARD_FIELDS]
    if unknown:
        raise ValueError(f"unknown shard fields {unknown}; known: {', '.join(SHARD_FIELDS)}")
    if not zipfile.is_zipfile(path):
        raise InputError(f"shard {path} is not a readable .npz file (not a zip archive)")
    try:
        with np.load(path, allow_pickle=False) as archive:
            absent = [name for name in wanted if name not in archive.files]
            if absent:
                raise InputError(f"shard {path} lacks fields {absent}")
            return {name: archive[name] for name in wanted}
    except (zipfile.BadZipFile, OSError, EOFError) as error:
        raise InputError(f"shard {path} is not a readable .npz file: {error}") from None



