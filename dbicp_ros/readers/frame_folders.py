"""File listing helpers shared by the folder readers."""
from __future__ import annotations

import math
from pathlib import Path

from dbicp_ros.errors import InputError


def sorted_frames(folder: Path, suffix: str) -> list[Path]:
    """Files `folder/*suffix` in frame order: numerically by stem (0, 1, 2, ..., 10) when
    every stem is an integer, otherwise lexicographically. ValueError when there are none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder} is not a directory")
    files = [p for p in folder.iterdir() if p.suffix == suffix and p.is_file()]
    if not files:
        raise InputError(f"{folder} holds no {suffix} files")
    if all(p.stem.isdigit() for p in files):
        return sorted(files, key=lambda p: int(p.stem))
    return sorted(files, key=lambda p: p.name)


def read_stamps(path: Path, count: int) -> list[float]:
    """One stamp (seconds) per line from a KITTI-style times.txt; ValueError unless it holds
    exactly `count` finite numbers."""
    stamps = []
    for lineno, line in enumerate(Path(path).read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            stamp = float(line.split()[0])
        except ValueError:
            raise InputError(f"{path}:{lineno}: not a time stamp: {line[:80]!r}") from None
        if not math.isfinite(stamp):
            raise InputError(f"{path}:{lineno}: non-finite time stamp")
        stamps.append(stamp)
    if len(stamps) != count:
        raise InputError(f"{path} holds {len(stamps)} stamps for {count} scans")
    return stamps
