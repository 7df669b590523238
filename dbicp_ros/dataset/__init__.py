"""The ICP-error data set: registrations of consecutive scans from drawn initial guesses,
stored in shards with a manifest, for training and evaluating covariance models.

- initial_guess: the `paper`, `constant-velocity` and `mixture` guess strategies.
- sources:       recorded sequences (dbicp_ros.readers readers) and simulated ones.
- shards:        the shard file format (.npz) and its fields.
- manifest:      manifest.json (settings, plan, checksums) and the merge of split builds.
- builder:       build_dataset (deterministic, resumable, parallel, split in jobs).
- loader:        load_dataset for training and `dbicp evaluate`.
"""
from dbicp_ros.dataset.builder import BuildReport, BuildSettings, build_dataset, merge_dataset
from dbicp_ros.dataset.initial_guess import (STRATEGIES, ConstantVelocityGuess, MixtureGuess,
                                             PairMotion, PaperGuess, WideGuess, make_strategy,
                                             strategy_from_dict)
from dbicp_ros.dataset.loader import IcpErrorDataset, load_dataset
from dbicp_ros.dataset.shards import SHARD_FIELDS, read_shard
from dbicp_ros.dataset.sources import SequenceSource, SimulatedSource, source_from_dict

__all__ = [
    "SHARD_FIELDS", "STRATEGIES", "BuildReport", "BuildSettings", "ConstantVelocityGuess",
    "IcpErrorDataset", "MixtureGuess", "PairMotion", "PaperGuess", "WideGuess", "SequenceSource",
    "SimulatedSource", "build_dataset", "load_dataset", "make_strategy", "merge_dataset",
    "read_shard", "source_from_dict", "strategy_from_dict",
]
