"""The form of an exported model that the node runs: the verified file's weights, compiled
for inference with the package's network code.

`compile_for_inference(module, metadata)` rebuilds the network of the file's metadata with
the file's weights (`network_from_weights`), folds every BatchNorm into the linear layer in
front of it, scripts it and checks it against the file before it is used: the same dropout
layers, and with dropout off the file's mean and covariance on a fixed check pair to a
relative 1e-4. The file stays the model; this is the same function evaluated faster (the N
Monte-Carlo passes as one batch, a scan's sampling and grouping computed once and, with
`prepare_reading`, beside ICP). Its dropout masks come from the package's mask generator,
so a given seed gives other masks than the file's: the same covariance in distribution.
Details: docs/architecture.md.
"""
from __future__ import annotations

import warnings
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from typing import Optional, Tuple

import numpy as np
import torch
from torch import Tensor, nn

from dbicp_ros import se3
from dbicp_ros.cpu_affinity import worker_pool
from dbicp_ros.errors import ModelError
from dbicp_ros.model.layers import fold_batch_norm
from dbicp_ros.model.network import network_from_weights

# The check pair: two noisy random clouds (metres), a fixed small motion as T_hat (so that a
# network reading the motion is checked on it too), one pass with this seed.
CHECK_POINTS = 1024
CHECK_SEED = 12345
CHECK_RTOL = 1e-4


class InferenceNetwork(nn.Module):
    """The compiled network with the levels of the last reading cloud remembered.

    forward(reading (N,3), reference (M,3), T_hat (4,4), num_samples=20, seed=-1) returns
    what the file's forward returns: (mean_xi (6,), cov_aleatoric (6,6), cov_epistemic (6,6)),
    metres and radians, float64, calibrated. When `reference` equals the previous call's
    `reading` (the scan that was the reading is the reference now), its `cloud_levels` are
    reused instead of recomputed; the result is the same either way.
    mean_corrected_rescale() as the file's. Attributes: compiled (the TorchScript module),
    levels_reused (calls that reused the reference's levels), levels_prepared (calls whose
    reading's levels `prepare_reading` had computed)."""

    def __init__(self, compiled: torch.jit.ScriptModule):
        super().__init__()
        self.compiled = compiled
        self.levels_reused = 0
        self.levels_prepared = 0
        self._last_points: Optional[Tensor] = None
        self._last_levels = None
        self._pending: Optional[Tuple[Tensor, Future]] = None
        self._worker: Optional[ThreadPoolExecutor] = None
        # In eval mode from the start, so that a caller that restores the train/eval flag
        # (mc_dropout_predict) does not walk every submodule twice a call.
        self.eval()


    def prepare_reading(self, reading_points: Tensor) -> None:
        """Start computing the `cloud_levels` of the next call's reading (N, 3) float32 on a
        worker thread, while the caller does something else (the node: ICP); `forward` uses
        them when its reading equals these points, else computes them itself. The result
        is the same either way (torch releases the GIL, so on a second core this takes the
        levels off the scan's critical path)."""
        if self._worker is None:
            self._worker = worker_pool("dbicp-levels")
        self._pending = (reading_points, self._worker.submit(self._levels_no_grad, reading_points))

    def close(self) -> None:
        """Wait for a prepared reading's levels still being computed and stop the worker
        thread (a later `prepare_reading` starts it again)."""
        if self._worker is not None:
            self._worker.shutdown(wait=True)
            self._worker = None

    def _levels_no_grad(self, points: Tensor):
        with torch.no_grad():
            return self.compiled.cloud_levels(points)

    def forward(self, reading_points: Tensor, reference_points: Tensor, T_hat: Tensor,
                num_samples: int = 20, seed: int = -1) -> Tuple[Tensor, Tensor, Tensor]:
        reference_levels = None
        if _same_cloud(self._last_points, reference_points):
            reference_levels = self._last_levels
            self.levels_reused += 1
        self._last_points = self._last_levels = None
        reading_levels = self._prepared_levels(reading_points)
        if reading_levels is None:
            reading_levels = self.compiled.cloud_levels(reading_points)
        outputs = self._predict(reading_points, reference_points, T_hat, reading_levels, reference_levels,
                                num_samples, seed)
        self._last_points, self._last_levels = reading_points, reading_levels
        return outputs

    def _predict(self, reading_points: Tensor, reference_points: Tensor, T_hat: Tensor, reading_levels,
                 reference_levels, num_samples: int, seed: int) -> Tuple[Tensor, Tensor, Tensor]:
        """The prediction once the reading's levels are known (the reference's when reused,
        else None): the compiled form's `predict_with_levels` (dbicp_ros.model.aot replaces it
        with an AOTInductor artefact)."""
        return self.compiled.predict_with_levels(reading_points, reference_points, T_hat, reading_levels,
                                                 reference_levels, num_samples, seed)

    def mean_corrected_rescale(self) -> Tensor:
        return self.compiled.mean_corrected_rescale()

    def _prepared_levels(self, reading_points: Tensor):
        """The levels `prepare_reading` computed for these points, or None (other points,
        nothing prepared, or the preparation failed: forward then computes and reports)."""
        pending, self._pending = self._pending, None
        if pending is None or not _same_cloud(pending[0], reading_points):
            return None
        try:
            levels = pending[1].result()
        except Exception:  # noqa: BLE001 - forward computes them again and raises what it raises
            return None
        self.levels_prepared += 1
        return levels


def _same_cloud(a: Optional[Tensor], b: Tensor) -> bool:
    return a is not None and a.shape == b.shape and a.dtype == b.dtype and torch.equal(a, b)


def compile_for_inference(module: torch.jit.ScriptModule, metadata: dict) -> InferenceNetwork:
    """The node's form of a loaded model file (module docstring). `module` and `metadata`
    are what `load_model` returns. Raises ModelError when the file's weights do not fit the
    network of its metadata, or when the compiled network does not reproduce the file's
    output on the check pair (a file exported by code that computes something else)."""
    network = inference_network(module, metadata)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*torch.jit.*deprecated.*")
        compiled = torch.jit.script(network)
    compiled.eval()
    _check_same_function(module, compiled, metadata)
    return InferenceNetwork(compiled)


def inference_network(module, metadata: dict) -> nn.Module:
    """The file's weights in the package's network of its metadata, eval mode, BatchNorm
    folded: the eager module `compile_for_inference` scripts (and dbicp_ros.model.aot exports)."""
    network = network_from_weights(metadata["network_config"], module.state_dict(), only_known_keys=True)
    network.eval()
    fold_batch_norm(network)
    return network


def check_pair(metadata: dict, points: int = CHECK_POINTS) -> Tuple[Tensor, Tensor, Tensor]:
    """The check pair (reading (n, 3), reference (n, 3) float32 metres, T_hat (4, 4) float64:
    0.5 m forward, 0.1 m left, 2 deg of yaw): `points` (CHECK_POINTS) noisy random points,
    clipped to the model's input range, seeded with CHECK_SEED."""
    inputs = metadata.get("input") or {}
    count = int(np.clip(points, inputs.get("min_points", 1), inputs.get("max_points", points)))
    rng = np.random.default_rng(CHECK_SEED)
    reading = torch.from_numpy(rng.uniform(-20.0, 20.0, (count, 3)).astype(np.float32))
    reference = reading + torch.from_numpy(rng.normal(0.0, 0.05, (count, 3)).astype(np.float32))
    T_hat = np.eye(4)
    T_hat[:3, :3] = se3.exp_so3([0.0, 0.0, np.radians(2.0)])
    T_hat[:3, 3] = [0.5, 0.1, 0.0]
    return reading, reference, torch.from_numpy(T_hat)


def output_mismatch(expected, got) -> Optional[str]:
    """None when got's mean_xi and cov_aleatoric (the first two outputs) equal expected's
    to CHECK_RTOL (relative to each output's largest finite entry), else which differs and by
    how much."""
    for name, a, b in zip(("mean_xi", "cov_aleatoric"), expected, got):
        scale = float(torch.nan_to_num(a, nan=0.0, posinf=0.0, neginf=0.0).abs().max())
        if a.shape != b.shape:
            return f"{name} has shape {tuple(b.shape)}, not {tuple(a.shape)}"
        if not torch.allclose(a, b, rtol=CHECK_RTOL, atol=CHECK_RTOL * scale + 1e-30, equal_nan=True):
            return f"{name} (max difference {float((a - b).abs().max()):.3g}, scale {scale:.3g})"
    return None


def _check_same_function(file_module, compiled, metadata: dict) -> None:
    """The compiled network is the file's: the same dropout layers and probabilities, and,
    with every dropout switched off in both (the deterministic function the masks act on),
    the same output on the check pair."""
    file_dropout, compiled_dropout = dropout_layers(file_module), dropout_layers(compiled)
    if {name: float(layer.p) for name, layer in file_dropout.items()} != \
            {name: float(layer.p) for name, layer in compiled_dropout.items()}:
        raise ModelError("the network rebuilt from the model's metadata does not reproduce the file's "
                         "dropout layers: the file was exported by code that computes another function")
    reading, reference, T_hat = check_pair(metadata)
    with dropout_off(file_dropout), dropout_off(compiled_dropout), torch.no_grad():
        expected = file_module(reading, reference, T_hat, 2, CHECK_SEED)
        got = compiled(reading, reference, T_hat, 2, CHECK_SEED)
    mismatch = output_mismatch(expected, got)
    if mismatch is not None:
        raise ModelError(f"the network rebuilt from the model's weights does not reproduce the file's "
                         f"{mismatch}: the file was exported by code that computes another function")
    if not torch.allclose(file_module.mean_corrected_rescale(), compiled.mean_corrected_rescale(), rtol=1e-12):
        raise ModelError("the network rebuilt from the model's metadata has another mean-corrected calibration "
                         "than the file")


def dropout_layers(module) -> dict:
    """The MCDropout layers of a network or TorchScript module, by name."""
    return {name: layer for name, layer in module.named_modules()
            if getattr(layer, "original_name", type(layer).__name__) == "MCDropout"}


@contextmanager
def dropout_off(layers: dict):
    """Every layer's probability p set to 0 (identity) inside the block, restored after."""
    saved = {name: float(layer.p) for name, layer in layers.items()}
    try:
        for layer in layers.values():
            layer.p = 0.0
        yield
    finally:
        for name, layer in layers.items():
            layer.p = saved[name]
