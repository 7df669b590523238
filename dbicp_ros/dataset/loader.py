"""Read an ICP-error data set (a folder of shards and its manifest.json) for training and
evaluation.

    dataset = load_dataset("data/train")
    len(dataset)                         registrations in the data set
    dataset.manifest, dataset.settings   the manifest and its build settings
    dataset.icp_config, dataset.strategy ICPConfig and initial-guess strategy it was built with
    dataset.arrays(["xi", "cov_censi"])  fields concatenated over all shards (in shard order)
    dataset.iter_shards(fields)          one shard's arrays at a time (bounded memory)
    dataset[i]                           registration i as a dict of arrays
Field meanings, units and frames: dataset.shards.SHARD_FIELDS.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator

import numpy as np

from dbicp_ros.dataset import manifest as manifest_io
from dbicp_ros.dataset.initial_guess import strategy_from_dict
from dbicp_ros.dataset.shards import SHARD_FIELDS, read_shard
from dbicp_ros.errors import InputError
from dbicp_ros.files import file_sha256
from dbicp_ros.registration import ICPConfig


class IcpErrorDataset:
    """A built data set; shards are read lazily (see the module docstring)."""

    def __init__(self, root: Path, manifest: dict) -> None:
        self.root = root
        self.manifest = manifest
        self.shards: list[dict] = list(manifest["shards"])
        counts = np.array([entry["num_registrations"] for entry in self.shards], dtype=np.int64)
        self._offsets = np.concatenate([[0], np.cumsum(counts)])
        self._cached: tuple[int, dict] | None = None

    @property
    def settings(self) -> dict:
        return self.manifest["settings"]

    @property
    def icp_config(self) -> ICPConfig:
        return ICPConfig.from_record(self.settings["icp_config"])

    @property
    def pair_stride(self) -> int:
        """s: the pairs are (i, i+s) (dataset.builder; 1 for manifests without the field)."""
        return int(self.settings.get("pair_stride", 1))

    @property
    def strategy(self):
        return strategy_from_dict(self.settings["strategy"])

    @property
    def sources(self) -> list[dict]:
        return list(self.settings["sources"])

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def __repr__(self) -> str:
        return f"IcpErrorDataset({str(self.root)!r}, {len(self)} registrations, {len(self.shards)} shards)"

    def shard_arrays(self, position: int, fields=None) -> dict[str, np.ndarray]:
        """Arrays of the shard at `position` in `self.shards` (all fields or `fields`)."""
        if not 0 <= position < len(self.shards):
            raise IndexError(f"shard position {position} out of range for {len(self.shards)} shards")
        return read_shard(self.root / self.shards[position]["file"], fields)

    def iter_shards(self, fields=None) -> Iterator[dict[str, np.ndarray]]:
        """Each shard's arrays in turn."""
        for position in range(len(self.shards)):
            yield self.shard_arrays(position, fields)

    def arrays(self, fields=None) -> dict[str, np.ndarray]:
        """The fields (default: all) concatenated over every shard, first axis = registration."""
        names = list(SHARD_FIELDS) if fields is None else list(fields)
        parts: dict[str, list[np.ndarray]] = {name: [] for name in names}
        for shard in self.iter_shards(names):
            for name in names:
                parts[name].append(shard[name])
        if not self.shards:
            raise InputError(f"{self.root}: the data set holds no shards")
        return {name: np.concatenate(values) for name, values in parts.items()}

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        if not isinstance(i, (int, np.integer)):
            raise TypeError(f"registration index must be an integer, got {type(i).__name__}")
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"registration {i} out of range for {n}")
        i = int(i) % n
        position = int(np.searchsorted(self._offsets, i, side="right") - 1)
        if self._cached is None or self._cached[0] != position:
            self._cached = (position, self.shard_arrays(position))
        local = i - int(self._offsets[position])
        return {name: array[local] for name, array in self._cached[1].items()}

    def verify(self) -> None:
        """Check every shard file against the manifest's sha256; ValueError listing failures."""
        bad = [entry["file"] for entry in self.shards
               if not (self.root / entry["file"]).is_file()
               or file_sha256(self.root / entry["file"]) != entry["sha256"]]
        if bad:
            raise InputError(f"{self.root}: shards missing or not matching the manifest: {', '.join(bad)}")


def load_dataset(path: str | os.PathLike, verify: bool = False, allow_partial: bool = False
                 ) -> IcpErrorDataset:
    """Open the data set at `path` (its folder, or a manifest file in it).

    verify: check every shard's sha256 first. allow_partial: accept a manifest that does not
    (yet) list every planned shard (an interrupted build or one job's part); otherwise that
    raises ValueError."""
    path = Path(path)
    manifest_path = path / manifest_io.MANIFEST_NAME if path.is_dir() else path
    manifest = manifest_io.load_manifest(manifest_path)
    root = manifest_path.parent
    planned = manifest["plan"]["num_shards"]
    if not allow_partial and len(manifest["shards"]) != planned:
        raise InputError(f"{manifest_path}: {len(manifest['shards'])} of {planned} planned shards are "
                         "built; finish (or merge) the build, or pass allow_partial=True")
    dataset = IcpErrorDataset(root, manifest)
    if verify:
        dataset.verify()
    return dataset
