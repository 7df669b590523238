"""`dbicp calibrate`: fit a model's covariance calibration on replayed recordings and write
the calibrated copy, verified like any exported model.

The replays (one per recording, the same settings and model) give the errors xi and the
model's covariances of their pairs, pooled; with the calibration they used divided out, one
standard-deviation factor for translation and one for rotation are fitted by maximum
likelihood, about T_hat and mean-corrected, with the failure model's growth held fixed.
Replays of raw sweeps (deskew.mode none) refit the calibration inside the module; replays of
deskewed ones fit the model's calibration for deskewed sweeps (output.calibration_deskewed)
and keep the module's bytes. Written: NEW.pt, NEW.json and its manifest.json entry beside
it, loadable by `covariance_node -p model_path:=/abs/NEW.pt`. Details: docs/architecture.md.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from dbicp_ros.errors import ConfigError, InputError
from dbicp_ros.replay.run import ReplayRun


def failure_growth(record, outcome) -> np.ndarray:
    """p times the failure covariance that the failure model added to this record's
    covariance (covariance.outcome.with_failure; zeros with the outcome model off)."""
    from dbicp_ros.covariance.outcome import failure_covariance

    if record.prior_spread is None or record.failure_probability <= 0.0:
        return np.zeros((6, 6))
    return record.failure_probability * failure_covariance(record.prior_spread, outcome)


def calibrate_from_replays(runs: Sequence[ReplayRun], out: Path, max_error_m: float | None = None) -> dict:
    """Fit on the model covariances of the runs' pairs, pooled (each pair weighs the same,
    whichever recording holds it), and export the calibrated copy to `out` (.pt); returns
    the summary (paths, sha256, factors, metrics before and after).

    max_error_m: pairs whose translation error |xi[:3]| exceeds it (metres) are left out of
    the fit as failed registrations (ICP converged to a wrong solution, e.g. the first pairs
    of a fast recording where the constant-velocity prior still starts from rest): a
    variance factor describes noise, and a few metre-sized failures would inflate it for
    every other pair. They are counted and listed in the fit; None keeps every pair."""
    from dbicp_ros.covariance.calibration import OffsetExceedsErrors, apply_std_scale, fit_block_std_scale
    from dbicp_ros.evaluation.metrics import evaluate
    from dbicp_ros.model import build_model, export_model
    from dbicp_ros.model.loader import load_network
    from dbicp_ros.model.model_file import CALIBRATION_DESKEWED, CALIBRATION_RAW, DEFAULT_MANIFEST_NAME, \
        calibration_factors, export_metadata_copy

    out = Path(out)
    if out.suffix != ".pt":
        raise ConfigError(f"--out must name a .pt file, got {out}")
    runs = list(runs)
    if not runs:
        raise ConfigError("calibrate needs at least one replayed recording")
    run = runs[0]  # the settings and the model of every run
    info = run.estimators.model_info
    if info is None or "model" not in run.estimators.methods:
        raise ConfigError("calibrate needs the learned model (pass --model or set model_path)")
    if any((other.estimators.model_info or {}).get("sha256") != info["sha256"] for other in runs[1:]):
        raise ConfigError("the replays to calibrate on ran different models; replay them with one")
    base_path = Path(info["path"])
    if out.resolve() == base_path.resolve():
        raise ConfigError(f"--out {out} is the base model itself; write the calibrated copy elsewhere")
    inputs = ", ".join(str(other.input) for other in runs)
    # the calibration fitted: for the sweeps ICP read in these replays
    sweeps = CALIBRATION_DESKEWED if run.settings.deskew.sweeps_deskewed else CALIBRATION_RAW
    records = [r for other in runs for r in other.records if r.xi is not None]
    excluded = []
    if max_error_m is not None:
        if not (np.isfinite(max_error_m) and max_error_m > 0.0):
            raise ConfigError(f"--max-error-m must be > 0 metres, got {max_error_m}")
        excluded = [r for r in records if float(np.linalg.norm(r.xi[:3])) > max_error_m]
        records = [r for r in records if float(np.linalg.norm(r.xi[:3])) <= max_error_m]
    if len(records) < 6:
        raise InputError(f"{inputs}: {len(records)} registered pairs; at least 6 are needed to fit a calibration")
    base = load_network(base_path, eager=True, exported_only=True)
    base_model, metadata = base.model, base.metadata
    config = base_model.config
    mean_correction = run.settings.model_mean_correction
    # the factors the replays applied (the base's calibration for these sweeps, or its raw one)
    base_calibration, base_scale, base_scale_mean_corrected = calibration_factors(
        metadata, sweeps == CALIBRATION_DESKEWED)
    used = base_scale_mean_corrected if mean_correction else base_scale
    xi = np.stack([r.xi for r in records])
    # The model's own covariance, before the chain's failure model grew it (the calibration
    # scales it), and the growth the node adds to it at run time (fixed in the fit).
    cov = np.stack([r.cov_aleatoric + r.cov_epistemic for r in records])
    growth = np.stack([failure_growth(r, run.settings.outcome) for r in records])
    mean = np.stack([r.mean_xi for r in records])
    cov_raw = apply_std_scale(cov, 1.0 / used)
    unfitted = {}

    def fit_variant(name: str, residual_mean, base_scale, in_use: bool) -> np.ndarray:
        """The factors of one variant (about T_hat, or mean-corrected); a variant the node does
        not use keeps the base model's factors where the growth alone covers its errors."""
        try:
            return fit_block_std_scale(xi, cov_raw, residual_mean, offset=growth)
        except OffsetExceedsErrors as error:
            if in_use:
                raise
            unfitted[name] = f"kept the base model's factors: {error}"
            return np.asarray(base_scale, dtype=float)

    try:
        scale = fit_variant("std_scale", None, base_scale, not mean_correction)
        scale_mean_corrected = fit_variant("std_scale_mean_corrected", mean, base_scale_mean_corrected,
                                           mean_correction)
    except OffsetExceedsErrors as error:
        raise InputError(f"{inputs}: cannot fit the calibration: {error}; the fixed part is the failure model's "
                         "growth: calibrate the model's own covariance with outcome.enabled false") from None
    except ValueError as error:
        raise InputError(f"{inputs}: cannot fit the calibration: {error}") from None
    new_used = scale_mean_corrected if mean_correction else scale
    reference = mean if mean_correction else None
    fit = {
        "method": "maximum-likelihood factors for translation and rotation on replayed recordings (dbicp calibrate)",
        "recordings": [{"path": other.identity.get("path"), "sha256": other.identity.get("sha256"),
                        "pairs": sum(r.xi is not None for r in other.records)} for other in runs],
        "scan_range": {"start": run.options.start, "end": run.options.end, "stride": run.options.stride},
        "init": run.options.init,
        "num_pairs": len(records),
        "excluded_pairs": {"max_error_m": max_error_m,
                           "reading_indices": [int(r.index) for r in excluded],
                           "translation_errors_m": [round(float(np.linalg.norm(r.xi[:3])), 4) for r in excluded]},
        "mc_samples": run.settings.mc_samples,
        "calibration": sweeps, "deskew_mode": run.settings.deskew.mode,
        "mean_correction": mean_correction,
        # the base's factors are in its metadata (output), found by its sha256
        "base_model": {"path": str(base_path), "sha256": info["sha256"], "calibration": base_calibration},
        "std_scale": scale.tolist(),
        "std_scale_mean_corrected": scale_mean_corrected.tolist(),
        "failure_growth_included": bool(np.any(growth)),
        "unfitted": unfitted,
        "metrics_before": _key_metrics(evaluate(xi, cov + growth, mean=reference)),
        "metrics_after": _key_metrics(evaluate(xi, apply_std_scale(cov_raw, new_used) + growth, mean=reference)),
    }
    metrics = dict(metadata.get("metrics") or {})
    notes = dict(metadata.get("notes") or {})
    notes["recalibrated_from"] = {"model": str(base_path), "sha256": info["sha256"], "calibration": sweeps}
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise InputError(f"--out {out}: cannot create the folder: {error}") from None
    manifest_path = out.parent / DEFAULT_MANIFEST_NAME
    if sweeps == CALIBRATION_DESKEWED:  # the module as it was (the same bytes), this calibration beside it
        metrics["calibration_deskewed"] = fit
        factors = {"std_scale": fit["std_scale"], "std_scale_mean_corrected": fit["std_scale_mean_corrected"]}
        exported = export_metadata_copy(base_path, metadata, out, metrics=metrics, notes=notes,
                                        deskewed_calibration=factors, manifest_path=manifest_path)
    else:  # the module rebuilt with the new raw factors; a calibration for deskewed sweeps carried over
        if "calibration" in metrics:
            metrics["base_calibration"] = metrics.pop("calibration")
        metrics["calibration"] = fit
        calibrated = build_model(config.replace(
            calibration_std_scale=tuple(float(v) for v in scale),
            calibration_std_scale_mean_corrected=tuple(float(v) for v in scale_mean_corrected)))
        calibrated.load_state_dict(base_model.state_dict())
        exported = export_model(calibrated, out, icp_config=metadata.get("icp_config"),
                                initial_guess_strategy=metadata.get("initial_guess_strategy"),
                                training_manifest=metadata.get("training_data_manifest"), metrics=metrics,
                                manifest_path=manifest_path, notes=notes,
                                deskewed_calibration=(metadata.get("output") or {}).get("calibration_deskewed"))
    return {"model": str(exported.model_path), "metadata": str(exported.metadata_path),
            "manifest": str(manifest_path), "sha256": exported.sha256,
            "base_model": str(base_path), "recording_sha256": [other.identity.get("sha256") for other in runs],
            "num_pairs": len(records), "calibration": sweeps, "excluded_pairs": fit["excluded_pairs"],
            "std_scale": fit["std_scale"], "std_scale_mean_corrected": fit["std_scale_mean_corrected"],
            "before": fit["metrics_before"], "after": fit["metrics_after"]}


def _key_metrics(metrics: dict) -> dict:
    """The metrics a calibration record keeps (D_M, coverage, NLL)."""
    return {k: metrics[k] for k in ("dm_t", "dm_r", "dm_full", "coverage95_full", "nll")}
