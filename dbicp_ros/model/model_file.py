"""The exported model file: TorchScript export of a CovarianceNet with its metadata, and
verified loading.

`export_model` writes `<name>.pt` (the `torch.jit.script` module: forward(reading, reference,
T_hat, num_samples, seed) -> (mean_xi, cov_aleatoric, cov_epistemic), metres and radians,
scaling and calibration inside), `<name>.json` (the metadata, METADATA_FORMAT_VERSION) and
the file's entry in the models manifest (`manifest.json`: the sha256 of both files).
`load_model` checks the metadata format version, the sha256 recorded in the metadata and,
where a manifest exists, both files against it; a mismatch raises ModelIntegrityError
naming the file. dbicp_ros.model.loader is the way callers read a model; the file layout is
in docs/architecture.md.
"""
from __future__ import annotations

import json
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Tuple

import numpy as np
import torch

from dbicp_ros import __version__ as DBICP_VERSION
from dbicp_ros.errors import ModelError
from dbicp_ros.files import atomic_write, atomic_write_text, file_sha256, utc_now
from dbicp_ros.model.network import INPUT_ALIGNMENTS, STAGES, CovarianceNet, count_parameters

METADATA_FORMAT_VERSION = 1
MANIFEST_FORMAT_VERSION = 1
DEFAULT_MANIFEST_NAME = "manifest.json"


# The calibrations a model carries (metadata output): the one for raw sweeps (not deskewed,
# as its training data) is inside the module (calibration_std_scale and its mean-corrected
# twin); one for deskewed sweeps (deskewed by the node or upstream), when fitted
# (`dbicp calibrate` on deskewed replays), is output.calibration_deskewed, and the caller
# applies it on top (covariance.learned). `calibration_factors` reads either.
CALIBRATION_RAW = "raw"
CALIBRATION_DESKEWED = "deskewed"
DESKEWED_CALIBRATION_TEXT = "deskewed sweeps: forward's covs * r r^T, r = calibration_deskewed / calibration_std_scale"


def calibration_factors(metadata: dict, deskewed: bool) -> tuple[str, np.ndarray, np.ndarray]:
    """(which, std_scale (6,), std_scale_mean_corrected (6,)) of a model's metadata: its
    calibration for deskewed sweeps when `deskewed` and it has one (CALIBRATION_DESKEWED),
    else the one inside its module (CALIBRATION_RAW). ModelError for factors that are not 6
    positive finite numbers."""
    output = metadata.get("output") or {}
    block = output.get("calibration_deskewed") if deskewed else None
    which, source = (CALIBRATION_DESKEWED, block) if block else (CALIBRATION_RAW, output)
    factors = []
    for key in ("std_scale", "std_scale_mean_corrected"):
        name = key if which == CALIBRATION_DESKEWED else f"calibration_{key}"
        try:
            values = np.asarray(source[name], dtype=np.float64)
        except (KeyError, TypeError, ValueError):
            raise ModelError(f"metadata output has no usable {name} ({which} sweeps)") from None
        if values.shape != (6,) or not np.all(np.isfinite(values)) or np.any(values <= 0.0):
            raise ModelError(f"metadata {name} ({which} sweeps) must be 6 positive finite numbers, got "
                             f"{source[name]!r}")
        factors.append(values)
    return which, factors[0], factors[1]


class ModelIntegrityError(ModelError):
    """A model file does not match the sha256 its metadata or the manifest records."""


@dataclass(frozen=True)
class ExportedModel:
    """Where an export went: model and metadata paths, the model's sha256, the metadata."""

    model_path: Path
    metadata_path: Path
    sha256: str
    metadata: dict


def metadata_path_for(model_path) -> Path:
    """The metadata file next to a model file: `<name>.pt` -> `<name>.json`."""
    return Path(model_path).with_suffix(".json")


def export_model(model: CovarianceNet, model_path, *, icp_config: Any = None,
                 initial_guess_strategy: Any = None, training_manifest: Any = None,
                 metrics: Any = None, manifest_path=None, notes: Any = None,
                 deskewed_calibration: Any = None) -> ExportedModel:
    """Script `model`, save it to `model_path` (`.pt`) with `<name>.json` metadata beside it,
    and record both sha256 in the manifest at `manifest_path` (created or updated; None
    skips the manifest).

    deskewed_calibration: {"std_scale": 6 factors, "std_scale_mean_corrected": 6 factors},
    the model's calibration for deskewed sweeps (output.calibration_deskewed, see
    calibration_factors), or None: it has none.

    icp_config (a dict or anything with `to_dict()`, e.g. ICPConfig), initial_guess_strategy,
    training_manifest, metrics and notes are stored as given (JSON-serialisable; numpy
    scalars and arrays are converted); None is stored as null.
    """
    if not isinstance(model, CovarianceNet):
        raise ValueError(f"export_model takes a CovarianceNet, got {type(model).__name__}")
    _check_deskewed_calibration(deskewed_calibration)
    model_path = Path(model_path)
    if model_path.suffix != ".pt":
        raise ValueError(f"model_path must end in .pt, got {model_path}")
    model_path.parent.mkdir(parents=True, exist_ok=True)

    was_training = model.training
    model.eval()
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*torch.jit.script.*deprecated.*")
            scripted = torch.jit.script(model)
    finally:
        model.train(was_training)
    atomic_write(model_path, lambda tmp: torch.jit.save(scripted, str(tmp)))
    digest = file_sha256(model_path)

    config = model.config
    metadata = {
        "format_version": METADATA_FORMAT_VERSION,
        "model_file": model_path.name,
        "model_sha256": digest,
        "config_name": config.name,
        "network_config": config.to_dict(),
        "num_parameters": count_parameters(model),
        "interface": ("forward(reading_points (N,3), reference_points (M,3), T_hat (4,4), "
                      "num_samples=20, seed=-1) -> (mean_xi (6,), cov_aleatoric (6,6), "
                      "cov_epistemic (6,6)); cov_total = cov_aleatoric + cov_epistemic"),
        "input": {
            "reading_points": "filtered reading cloud (scan i+1), its sensor frame, metres",
            "reference_points": "filtered reference cloud (scan i), its sensor frame, metres",
            "T_hat": ("ICP estimate mapping reading points into the reference frame"
                      if config.input_alignment == "estimate" else
                      "pass the initial guess T_init ICP started from (network_config.input_alignment "
                      "initial_guess), mapping reading points into the reference frame"),
            "alignment": config.input_alignment,
            "network_frame": ("reading sensor frame; reference mapped by the given transform's inverse "
                              f"({INPUT_ALIGNMENTS[config.input_alignment]}^-1)"),
            "position_scale_m": config.position_scale,
            "offset_scale": "per layer: its radius in metres",
            "min_points": config.min_points,
            "max_points": config.max_points,
        },
        "output": {
            "xi": "log(T_hat^-1 T)^vee, [rho; phi], right perturbation, metres and radians",
            "xi_scale": list(config.xi_scale),
            "log_d_range_scaled": [config.log_d_min, config.log_d_max],
            "combination": "cov_epistemic = 1/N sum (mu_n - mean)(mu_n - mean)^T, "
                           "cov_aleatoric = 1/N sum Sigma_n, both times s s^T (s = calibration_std_scale)",
            "calibration_std_scale": list(config.calibration_std_scale),
            "calibration_std_scale_mean_corrected": list(config.calibration_std_scale_mean_corrected),
            "mean_corrected": "cov of xi - mean_xi = forward's cov * r r^T, r = mean_corrected_rescale()",
            "calibration_deskewed": _to_jsonable(deskewed_calibration),
            "deskewed": DESKEWED_CALIBRATION_TEXT,
        },
        "dropout": {"p": config.dropout_p, "start": config.dropout_start,
                    "stochastic_stages": list(STAGES[STAGES.index(config.dropout_start):])},
        "icp_config": _to_jsonable(icp_config.to_dict() if hasattr(icp_config, "to_dict") else icp_config),
        "initial_guess_strategy": _to_jsonable(initial_guess_strategy),
        "training_data_manifest": _to_jsonable(training_manifest),
        "metrics": _to_jsonable(metrics),
        "notes": _to_jsonable(notes),
        "torch_version": torch.__version__,
        "dbicp_ros_version": DBICP_VERSION,
        "exported_utc": utc_now(),
    }
    metadata_path = metadata_path_for(model_path)
    atomic_write_text(metadata_path, json.dumps(metadata, indent=2) + "\n")
    if manifest_path is not None:
        update_manifest(manifest_path, model_path, metadata_path, config.name,
                        metadata["exported_utc"])
    return ExportedModel(model_path, metadata_path, digest, metadata)


def export_metadata_copy(base_path, base_metadata: dict, model_path, *, metrics: Any, notes: Any,
                         deskewed_calibration: Any, manifest_path=None) -> ExportedModel:
    """The model file at `base_path` (its metadata `base_metadata`) as `model_path`: the same
    bytes, so the same module and sha256, with new metrics, notes and calibration for deskewed
    sweeps (see export_model) in `<name>.json` and the manifest at `manifest_path` (None skips
    it). For a change that leaves the module as it is (`dbicp calibrate` on deskewed sweeps)."""
    base_path, model_path = Path(base_path), Path(model_path)
    if model_path.suffix != ".pt":
        raise ValueError(f"model_path must end in .pt, got {model_path}")
    _check_deskewed_calibration(deskewed_calibration)
    model_path.parent.mkdir(parents=True, exist_ok=True)
    if model_path.resolve() != base_path.resolve():
        data = base_path.read_bytes()
        atomic_write(model_path, lambda tmp: Path(tmp).write_bytes(data))
    digest = file_sha256(model_path)
    if digest != base_metadata.get("model_sha256"):
        raise ModelIntegrityError(f"{base_path}: its sha256 {digest} is not the one its metadata records")
    metadata = dict(base_metadata)
    metadata.update({"model_file": model_path.name,
                     "output": {**(base_metadata.get("output") or {}),
                                "calibration_deskewed": _to_jsonable(deskewed_calibration),
                                "deskewed": DESKEWED_CALIBRATION_TEXT},
                     "metrics": _to_jsonable(metrics), "notes": _to_jsonable(notes),
                     "dbicp_ros_version": DBICP_VERSION, "exported_utc": utc_now()})
    metadata_path = metadata_path_for(model_path)
    atomic_write_text(metadata_path, json.dumps(metadata, indent=2) + "\n")
    if manifest_path is not None:
        update_manifest(manifest_path, model_path, metadata_path, str(metadata.get("config_name")),
                        metadata["exported_utc"])
    return ExportedModel(model_path, metadata_path, digest, metadata)


def _check_deskewed_calibration(deskewed_calibration: Any) -> None:
    """ValueError unless `deskewed_calibration` is None or a valid output.calibration_deskewed
    (calibration_factors)."""
    if deskewed_calibration is None:
        return
    try:
        calibration_factors({"output": {"calibration_deskewed": dict(deskewed_calibration)}}, deskewed=True)
    except (ModelError, TypeError, ValueError) as error:
        raise ValueError(f"deskewed_calibration: {error}") from None


def update_manifest(manifest_path, model_path, metadata_path, config_name: str,
                    exported_utc: str) -> dict:
    """Add or replace the entry of `model_path` in the manifest (created if absent)."""
    manifest_path = Path(manifest_path)
    manifest = _read_manifest(manifest_path) if manifest_path.exists() else {
        "format_version": MANIFEST_FORMAT_VERSION, "models": {}}
    key = _manifest_key(manifest_path, model_path)
    manifest["models"][key] = {
        "sha256": file_sha256(model_path),
        "metadata": _manifest_key(manifest_path, metadata_path),
        "metadata_sha256": file_sha256(metadata_path),
        "config": config_name,
        "exported_utc": exported_utc,
    }
    manifest["models"] = dict(sorted(manifest["models"].items()))
    manifest_path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(manifest_path, json.dumps(manifest, indent=2) + "\n")
    return manifest


def load_model(model_path, manifest_path=None) -> Tuple[torch.jit.ScriptModule, dict]:
    """Load an exported model: (TorchScript module in eval mode, metadata dict).

    manifest_path: the manifest to verify against; None uses `manifest.json` in the model's
    folder when it exists. With a manifest, the model must be listed and both files must
    match its sha256; the model must always match the sha256 in its metadata.

    Raises:
        FileNotFoundError: model or metadata file missing.
        ModelIntegrityError: a sha256 mismatch, or a manifest that does not list the model.
        ValueError: unsupported metadata or manifest format version.
    """
    model_path = Path(model_path)
    if not model_path.is_file():
        raise FileNotFoundError(f"model file not found: {model_path}")
    metadata_path = metadata_path_for(model_path)
    if not metadata_path.is_file():
        raise FileNotFoundError(f"metadata file of {model_path} not found: {metadata_path}")
    metadata = json.loads(metadata_path.read_text())
    version = metadata.get("format_version")
    if version != METADATA_FORMAT_VERSION:
        raise ValueError(f"{metadata_path}: unsupported metadata format_version {version!r} "
                         f"(this dbicp_ros reads {METADATA_FORMAT_VERSION})")
    digest = file_sha256(model_path)
    if digest != metadata.get("model_sha256"):
        raise ModelIntegrityError(f"{model_path}: sha256 {digest} does not match the metadata's "
                                  f"{metadata.get('model_sha256')} ({metadata_path})")
    if manifest_path is None and (model_path.parent / DEFAULT_MANIFEST_NAME).is_file():
        manifest_path = model_path.parent / DEFAULT_MANIFEST_NAME
    if manifest_path is not None:
        _verify_against_manifest(Path(manifest_path), model_path, metadata_path, digest)
    module = torch.jit.load(str(model_path), map_location="cpu")
    module.eval()
    return module, metadata


def _verify_against_manifest(manifest_path: Path, model_path: Path, metadata_path: Path,
                             digest: str) -> None:
    if not manifest_path.is_file():
        raise FileNotFoundError(f"manifest not found: {manifest_path}")
    manifest = _read_manifest(manifest_path)
    key = _manifest_key(manifest_path, model_path)
    entry = manifest["models"].get(key)
    if entry is None:
        raise ModelIntegrityError(f"{model_path} is not listed in {manifest_path} (as {key!r}); "
                                  "export it with a manifest or pass the right manifest_path")
    if entry.get("sha256") != digest:
        raise ModelIntegrityError(f"{model_path}: sha256 {digest} does not match {manifest_path} "
                                  f"({entry.get('sha256')}); the file was modified or replaced")
    metadata_digest = file_sha256(metadata_path)
    if entry.get("metadata_sha256") != metadata_digest:
        raise ModelIntegrityError(f"{metadata_path}: sha256 {metadata_digest} does not match "
                                  f"{manifest_path} ({entry.get('metadata_sha256')})")


def _read_manifest(manifest_path: Path) -> dict:
    manifest = json.loads(manifest_path.read_text())
    if manifest.get("format_version") != MANIFEST_FORMAT_VERSION or not isinstance(manifest.get("models"), dict):
        raise ValueError(f"{manifest_path}: not a models manifest of format_version "
                         f"{MANIFEST_FORMAT_VERSION} (got {manifest.get('format_version')!r})")
    return manifest


def _manifest_key(manifest_path: Path, file_path) -> str:
    return Path(os.path.relpath(Path(file_path).resolve(), Path(manifest_path).resolve().parent)).as_posix()


def _to_jsonable(value: Any) -> Any:
    """Round-trip through JSON, converting numpy scalars and arrays; raises ValueError on
    anything else that JSON cannot hold."""
    def default(obj):
        if isinstance(obj, np.ndarray):
            return obj.tolist()
        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, Path):
            return str(obj)
        raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")
    try:
        return json.loads(json.dumps(value, default=default))
    except TypeError as exc:
        raise ValueError(f"export metadata must be JSON-serialisable: {exc}") from exc
