"""Training data: the registrations of ICP-error data sets as a torch Dataset.

An item is what the network reads and learns, exactly as the data set stores it and as the
exported model receives it in the node: the filtered pair (float32 metres, each cloud in
its sensor frame), the transform the network maps the reference through (`T_hat`, or
`T_init` for `input_alignment` "initial_guess") and the target `xi` = log(T_hat^-1 T_gt)
in [rho; phi]. Nothing is normalised or augmented here, so training and the exported model
share one input preparation. The arrays of every data set are loaded into memory once per
training process. Details: docs/architecture.md.
"""
from __future__ import annotations

import os
from typing import Sequence

import numpy as np
import torch

from dbicp_ros.dataset import IcpErrorDataset, load_dataset
from dbicp_ros.dataset.manifest import MANIFEST_NAME
from dbicp_ros.errors import ConfigError, InputError
from dbicp_ros.files import file_sha256
from dbicp_ros.model.network import INPUT_ALIGNMENTS
from dbicp_ros.registration.config import FIELDS_NOT_LEARNED, ICPConfig


def pair_fields(input_alignment: str = "estimate") -> tuple[str, ...]:
    """The data set fields an item is made of, for a network of this `input_alignment`:
    the two clouds, the aligning transform's field (INPUT_ALIGNMENTS: T_hat or T_init) and
    xi."""
    if input_alignment not in INPUT_ALIGNMENTS:
        raise ConfigError(f"input_alignment must be one of {', '.join(INPUT_ALIGNMENTS)}, "
                          f"got {input_alignment!r}")
    return ("reading_points", "reference_points", INPUT_ALIGNMENTS[input_alignment], "xi")


def open_datasets(paths: Sequence[str | os.PathLike]) -> list[IcpErrorDataset]:
    """Load the complete data sets at `paths`; FileNotFoundError / ValueError name the one
    that is missing or incomplete."""
    if not paths:
        raise ConfigError("no data set given")
    return [load_dataset(path) for path in paths]


def icp_mismatch(a: dict, b: dict) -> list[str]:
    """Names of the ICPConfig fields (flat dicts, ICPConfig.to_dict(); missing fields take
    the defaults) whose values differ, sorted, ignoring FIELDS_NOT_LEARNED: the rule the
    node applies to a model (ICPConfig.differences). ValueError for an invalid mapping."""
    return sorted(ICPConfig.from_record(a).differences(ICPConfig.from_record(b), ignore=FIELDS_NOT_LEARNED))


def check_same_icp_config(datasets: Sequence[IcpErrorDataset]) -> dict:
    """The ICP configuration (dict) shared by every data set; ValueError naming the data
    sets and the fields when they were built with different ICP settings (a network learns
    the errors of one ICP chain, and a batch needs one cloud size)."""
    reference = datasets[0].icp_config.to_dict()
    for dataset in datasets[1:]:
        differing = icp_mismatch(reference, dataset.icp_config.to_dict())
        if differing:
            raise ConfigError(f"{dataset.root} was built with other ICP settings than {datasets[0].root} "
                             f"(differing: {', '.join(differing)}); train on data of one ICP chain")
    return reference


def dataset_reference(dataset: IcpErrorDataset) -> dict:
    """What a trained model records about a data set: its folder, the sha256 of its
    manifest.json, size, build settings and the sha256 of every shard."""
    manifest_path = dataset.root / MANIFEST_NAME
    return {
        "path": str(dataset.root.resolve()),
        "manifest_sha256": file_sha256(manifest_path),
        "num_registrations": len(dataset),
        "settings": dataset.settings,
        "shards": [{"file": entry["file"], "sha256": entry["sha256"]} for entry in dataset.shards],
    }


class PairDataset(torch.utils.data.Dataset):
    """The registrations of one or more data sets, concatenated in the order given.

    `dataset[i]` -> (reading_points (M,3) float32, reference_points (M,3) float32,
    T_input (4,4) float64, xi (6,) float64), torch tensors; `collate_pairs` stacks a batch.
    T_input is each registration's T_hat, or its T_init when `input_alignment` is
    "initial_guess" (the network's NetworkConfig.input_alignment).
    All data sets must share the ICP configuration (check_same_icp_config). Registrations
    whose environment label is in `exclude_environments` are left out (a model trained
    without one environment, to measure what its epistemic part sees there)."""

    def __init__(self, datasets: Sequence[IcpErrorDataset], exclude_environments: Sequence[str] = (),
                 input_alignment: str = "estimate"):
        if not datasets:
            raise ConfigError("PairDataset needs at least one data set")
        check_same_icp_config(datasets)
        fields = pair_fields(input_alignment)
        transform_field = INPUT_ALIGNMENTS[input_alignment]
        excluded = set(exclude_environments)
        parts = []
        for dataset in datasets:
            arrays = dataset.arrays(fields + ("environment",))
            keep = ~np.isin(arrays["environment"].astype(str), sorted(excluded))
            parts.append({name: arrays[name][keep] for name in fields})
        self.reading_points = np.concatenate([p["reading_points"] for p in parts]).astype(np.float32, copy=False)
        self.reference_points = np.concatenate([p["reference_points"] for p in parts]).astype(np.float32, copy=False)
        self.T_input = np.concatenate([p[transform_field] for p in parts]).astype(np.float64, copy=False)
        self.xi = np.concatenate([p["xi"] for p in parts]).astype(np.float64, copy=False)
        if len(self.xi) == 0:
            raise InputError("the training data sets hold no registrations")
        for name, values in ((transform_field, self.T_input), ("reading_points", self.reading_points),
                             ("reference_points", self.reference_points), ("xi", self.xi)):
            if not np.all(np.isfinite(values)):
                raise InputError(f"the data sets contain non-finite {name}")

    def __len__(self) -> int:
        return int(self.xi.shape[0])

    def __getitem__(self, index: int):
        return (torch.from_numpy(self.reading_points[index]), torch.from_numpy(self.reference_points[index]),
                torch.from_numpy(self.T_input[index]), torch.from_numpy(self.xi[index]))


def collate_pairs(items):
    """Stack a list of PairDataset items into batched tensors (B, M, 3), (B, M, 3),
    (B, 4, 4), (B, 6)."""
    return tuple(torch.stack([item[k] for item in items]) for k in range(4))


def evenly_spaced(count: int, limit: int | None) -> np.ndarray:
    """Indices 0..count-1, or `limit` of them evenly spread over the range when
    limit < count (the fixed validation subset, the calibration subset)."""
    if limit is None or limit >= count:
        return np.arange(count)
    if limit < 1:
        raise ConfigError(f"an evenly spaced subset needs at least one pair, got {limit}")
    return np.unique(np.linspace(0, count - 1, int(limit)).round().astype(np.int64))
