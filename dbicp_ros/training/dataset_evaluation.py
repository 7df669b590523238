"""The evaluation of one ICP-error data set (what `dbicp evaluate` prints): every covariance
method scored over the data set's registrations, overall, per environment label, the
model's covariance parts and, on request, along trajectories.

    result = evaluate_dataset("data/test", model_path="models/realtime.pt", mc_samples=20)
    print(report.format_evaluation(result))

The methods and metrics are those of dbicp_ros.evaluation.report; the model is read by
dbicp_ros.model.loader and predicts with training.predict. A model trained on data of other
ICP settings is refused (ModelError) unless allow_icp_mismatch. ConfigError for a bad
option, InputError for a data set that cannot be read or leaves nothing to score.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from dbicp_ros.errors import ConfigError, InputError, ModelError
from dbicp_ros.evaluation import report

DEFAULT_ANALYTIC = ("hessian", "censi", "constant-fit")


def resolve_methods(requested: Sequence[str] | None, with_model: bool, mean_corrected: bool) -> list[str]:
    """The rows to compute, in table order: `requested` (None: hessian, censi, constant-fit
    and, with a model, model), "model" expanded to model and model-aleatoric, plus
    model-mean-corrected when `mean_corrected`. ConfigError for an unknown method or for
    model rows without a model."""
    if requested is None:
        requested = list(DEFAULT_ANALYTIC) + (["model"] if with_model else [])
    methods: list[str] = []
    for method in requested:
        if method not in report.METHODS:
            raise ConfigError(f"unknown method {method!r}; choose from {', '.join(report.METHODS)}")
        expanded = ["model", "model-aleatoric"] if method == "model" else [method]
        methods.extend(m for m in expanded if m not in methods)
    if mean_corrected and "model-mean-corrected" not in methods:
        methods.append("model-mean-corrected")
    model_rows = [m for m in methods if m.startswith("model")]
    if model_rows and not with_model:
        raise ConfigError(f"methods {', '.join(model_rows)} need a model (--model)")
    return methods


def load_evaluation_network(model_path: str | os.PathLike, manifest_path=None, device: str = "cpu",
                            model_runtime: str = "file", mc_samples: int = 20):
    """The network of `model_path` (exported model or training checkpoint, read by
    dbicp_ros.model.loader) for prediction on `device` ("cpu" or "cuda"), and the
    `runtime` text of what runs. model_runtime: "file" the stored network as it is (a
    checkpoint's, or the exported file's TorchScript module); for an exported model on the
    CPU also "compiled", "aot" or "auto", the forms the node runs for N = `mc_samples`
    (`loader.select_runtime`, the node's choice). ModelError when the model is missing,
    fails its sha256 check, cannot be loaded or has no such form; ConfigError for an
    unavailable device or a runtime the model or device cannot have."""
    import torch

    from dbicp_ros.model.loader import MODEL_RUNTIMES, load_network, select_runtime

    if device not in ("cpu", "cuda"):
        raise ConfigError(f"device must be 'cpu' or 'cuda', got {device!r}")
    if model_runtime not in MODEL_RUNTIMES:
        raise ConfigError(f"--model-runtime must be one of {', '.join(MODEL_RUNTIMES)}, got {model_runtime!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device cuda: CUDA is not available here")
    if model_runtime != "file" and device != "cpu":
        raise ConfigError(f"--model-runtime {model_runtime} runs on the CPU only (the node's forms); "
                          "use --model-runtime file with --device cuda")
    network = load_network(model_path, manifest_path=manifest_path)
    if model_runtime != "file":
        if network.kind != "exported":
            raise ConfigError(f"--model-runtime {model_runtime} needs an exported model (models/NAME.pt); "
                              f"{model_path} is a training checkpoint")
        network.model, network.runtime = select_runtime(network.model, network.metadata, model_path,
                                                        model_runtime, int(mc_samples))
    if device == "cuda":
        network.model.to("cuda")
    return network


def icp_mismatch_message(network, model_path, data_dir, data_icp: dict) -> str | None:
    """A sentence naming the ICP settings in which the network's training data differs from
    the data set's (`data_icp`, ICPConfig.to_dict()), None when they agree."""
    from dbicp_ros.training.data import icp_mismatch

    differing = icp_mismatch(network.icp_config, data_icp)
    if not differing:
        return None
    pairs = ", ".join(f"{k}: model {network.icp_config.get(k)!r} vs data {data_icp.get(k)!r}" for k in differing)
    return f"{model_path} was trained on data of other ICP settings than {data_dir} (differing: {pairs})"


def evaluate_dataset(data_dir: str | os.PathLike, model_path: str | os.PathLike | None = None, *,
                     manifest_path: str | os.PathLike | None = None, mc_samples: int = 20, seed: int = 0,
                     methods: Sequence[str] | None = None, mean_corrected: bool = False,
                     trajectories: bool = False, trajectory_guess: int = 0, by_source: bool = False,
                     ood_environment: str | None = None, max_rotation_error_deg: float | None = None,
                     allow_icp_mismatch: bool = False, device: str = "cpu", model_runtime: str = "file",
                     progress: bool = False, on_warning: Callable[[str], None] | None = None) -> dict:
    """Score every covariance method over the data set in `data_dir` (a `dbicp dataset`
    folder).

    model_path:      exported model (models/NAME.pt) or training checkpoint; None scores
                     the analytic methods only. manifest_path: the models manifest to
                     verify an exported model against (None: manifest.json beside it).
    mc_samples:      MC-dropout samples per pair (>= 1); pair i uses the seed `seed + i`.
    methods:         rows (see resolve_methods); mean_corrected adds model-mean-corrected.
    trajectories:    also score chains of consecutive pairs of guess index trajectory_guess.
    by_source:       also score every source (sequence) alone, with its true motion
                     (report.evaluate_sources).
    ood_environment: an environment label the model never trained on: report its mean
                     epistemic trace over the other environments' (the paper's Fig. 3 check).
    max_rotation_error_deg: score only registrations whose true rotation error |phi| is at
                     most this many degrees (> 0), counting the others as left out.
    allow_icp_mismatch: evaluate a model trained with other ICP settings (a warning).
    device, model_runtime: where and in which form the network runs (load_evaluation_network;
                     the result's model.runtime says which form ran and why).
    on_warning:      called with each warning as soon as it is known (they are also in the
                     result's "warnings").

    Returns the JSON-able result: data, num_registrations, num_left_out,
    max_rotation_error_deg, icp_config, methods {method: metrics.evaluate row},
    by_environment {label: {method: row}} (constant-fit fitted per label), warnings, and
    with a model "model" (its description, mc_samples, seed, covariance_parts per label,
    epistemic_ratio with ood_environment), with trajectories "trajectories" (see
    report.evaluate_trajectories), with by_source "by_source" (report.evaluate_sources).
    report.format_evaluation prints it."""
    from dbicp_ros.dataset import load_dataset
    from dbicp_ros.model.network import INPUT_ALIGNMENTS, aligning_transform, input_alignment
    from dbicp_ros.training.predict import covariance_parts_summary, mc_predictions

    if isinstance(mc_samples, bool) or int(mc_samples) != mc_samples or mc_samples < 1:
        raise ConfigError(f"--mc-samples must be >= 1, got {mc_samples}")
    if int(seed) != seed or seed < 0:
        raise ConfigError(f"--seed must be >= 0, got {seed}")
    if max_rotation_error_deg is not None and not max_rotation_error_deg > 0.0:
        raise ConfigError(f"--max-rotation-error-deg must be > 0, got {max_rotation_error_deg}")
    if ood_environment is not None and model_path is None:
        raise ConfigError("--ood-environment needs --model")
    selected = resolve_methods(methods, model_path is not None, mean_corrected)
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise InputError(f"--data {data_dir}: no such data set folder")
    dataset = load_dataset(data_dir)
    warnings: list[str] = []

    def warn(message: str) -> None:
        warnings.append(message)
        if on_warning is not None:
            on_warning(message)

    network = None
    if model_path is not None:
        network = load_evaluation_network(model_path, manifest_path, device, model_runtime, mc_samples)
        data_icp = dataset.icp_config.to_dict()
        if network.icp_config is None:
            warn(f"{model_path} records no ICP settings; cannot check them against the data")
        else:
            message = icp_mismatch_message(network, model_path, data_dir, data_icp)
            if message is not None:
                if not allow_icp_mismatch:
                    raise ModelError(message + "; pass --allow-icp-mismatch to evaluate anyway")
                warn(message)

    fields = ["xi", "cov_hessian", "cov_censi", "environment"]
    if trajectories:
        fields += ["T_hat"]
    if network is not None:
        aligned_by = INPUT_ALIGNMENTS[input_alignment(network.network_config)]
        fields += ["reading_points", "reference_points", aligned_by]
    if trajectories:
        fields += ["T_gt", "source_index", "pair_index", "guess_index"]
    if by_source:
        fields += ["T_gt", "source_index", "stamp_reference", "stamp_reading"]
    fields = list(dict.fromkeys(fields))
    arrays = dataset.arrays(fields)
    total = len(arrays["xi"])
    if total == 0:
        raise InputError(f"{data_dir} holds no registrations to score")
    if max_rotation_error_deg is not None:
        keep = np.linalg.norm(arrays["xi"][:, 3:], axis=1) <= np.radians(max_rotation_error_deg)
        if not keep.any():
            raise InputError(f"no registration has a rotation error within {max_rotation_error_deg} deg")
        arrays = {key: value[keep] for key, value in arrays.items()}
    xi = arrays["xi"]
    labels = sorted(set(arrays["environment"].tolist()))
    if ood_environment is not None and ood_environment not in labels:
        # Checked before the (long) prediction; report.epistemic_ratio checks it again.
        raise ConfigError(f"--ood-environment {ood_environment!r} is not in the data set "
                          f"(labels: {', '.join(labels)})")

    prediction = None
    if network is not None:
        prediction = mc_predictions(network.model, arrays["reading_points"], arrays["reference_points"],
                                    aligning_transform(network.network_config, arrays), int(mc_samples),
                                    seed=int(seed),
                                    progress=progress, description="model")
    estimates = report.method_estimates(arrays, selected, prediction)
    environments = report.environment_rows(arrays["environment"])
    result = {"data": str(data_dir), "num_registrations": int(len(xi)),
              "num_left_out": int(total - len(xi)), "max_rotation_error_deg": max_rotation_error_deg,
              "icp_config": dataset.icp_config.to_dict(),
              "methods": report.evaluate_methods(xi, estimates),
              "by_environment": {label: report.evaluate_methods(xi, estimates, rows)
                                 for label, rows in environments.items()},
              "warnings": warnings}
    if prediction is not None:
        parts = {"all": covariance_parts_summary(prediction)}
        parts.update({label: covariance_parts_summary(prediction, rows) for label, rows in environments.items()})
        result["model"] = {**network.describe(), "runtime": network.runtime, "mc_samples": int(mc_samples),
                           "seed": int(seed),
                           "covariance_parts": parts}
        if ood_environment is not None:
            result["model"]["epistemic_ratio"] = report.epistemic_ratio(parts, ood_environment)
    if by_source:
        result["by_source"] = report.evaluate_sources(arrays, estimates, _source_names(dataset.sources))
    if trajectories:
        result["trajectories"] = report.evaluate_trajectories(arrays, estimates, trajectory_guess,
                                                              dataset.pair_stride)
    return result


def _source_names(sources: list[dict]) -> dict[int, str]:
    """{source index: its name} (a simulated source's world, sensor and seed; a recording's
    file name) for every source description of the manifest that still parses."""
    from dbicp_ros.dataset.sources import source_from_dict

    names = {}
    for index, spec in enumerate(sources):
        try:
            names[index] = source_from_dict(spec).name
        except (ConfigError, InputError):  # a description this code cannot read: the index names it
            continue
    return names
