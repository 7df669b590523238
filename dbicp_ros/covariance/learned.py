"""The learned covariance source: an exported Deep Bayesian ICP network run with MC dropout.

`LearnedCovariance(model_path, icp_config, ...)` loads a model file through
dbicp_ros.model.loader and checks it (sha256 against its metadata and the manifest.json
beside it; ICP settings equal to `icp_config` but for FIELDS_NOT_LEARNED; num_samples within
the model's max_points; ModelError otherwise). Called with a RegistrationResult it returns
the combined MC-dropout covariance of xi (aleatoric + epistemic, calibrated), its parts and
the predicted mean. What runs is the file's compiled form or its AOTInductor artefact
(`model_runtime`, loader.select_runtime). A model read through T_init predicts beside ICP
(`prepare_pair`) in a child process (dbicp_ros.covariance.model_process) or on a worker
thread. The formulas, the checks and the dropout seeds: docs/architecture.md.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from dbicp_ros.covariance.estimate import CovarianceEstimate, check_estimate
from dbicp_ros.errors import ConfigError, CovarianceInvalid, ModelError
from dbicp_ros import cpu_affinity
from dbicp_ros.covariance.model_process import ModelProcess, ModelProcessFailed
from dbicp_ros.model import INPUT_ALIGNMENTS, input_alignment, mc_dropout_predict
from dbicp_ros.covariance.calibration import apply_std_scale
from dbicp_ros.model.loader import MODEL_RUNTIMES, load_network, select_runtime
from dbicp_ros.model.model_file import CALIBRATION_RAW, calibration_factors
from dbicp_ros.registration import ICPConfig
from dbicp_ros.registration.config import FIELDS_NOT_LEARNED
# TorchScript's profiling executor optimises a module during its first two calls, which are
# far slower than the others; running them at load keeps them off the scans.
WARMUP_PASSES = 2
WARMUP_SEED = 0
WARMUP_HALF_WIDTH_M = 20.0
# Where a model read through the initial guess predicts beside ICP (LearnedCovariance worker).
WORKERS = ("process", "thread")


def icp_mismatches(model_icp: Mapping[str, Any], icp_config: ICPConfig) -> list[str]:
    """Human-readable differences `icp.<field>: node X, model Y` between the ICP settings a
    model was trained with (a flat mapping as ICPConfig.to_dict writes, read by
    ICPConfig.from_record) and `icp_config`, ignoring FIELDS_NOT_LEARNED. Raises ValueError
    when the model's settings are not a valid ICPConfig."""
    if not isinstance(model_icp, Mapping):
        raise ValueError(f"the model's ICP settings must be a mapping, got {type(model_icp).__name__}")
    differences = icp_config.differences(ICPConfig.from_record(model_icp), ignore=FIELDS_NOT_LEARNED)
    return [f"icp.{name}: node {node_value}, model {model_value}"
            for name, (node_value, model_value) in differences.items()]


class LearnedCovariance:
    """An exported covariance model, verified and ready: a CovarianceEstimator
    (dbicp_ros/covariance/estimators.py), `estimator(result) -> CovarianceEstimate`.

    Args:
        model_path: the model file (`NAME.pt`, with `NAME.json` and `manifest.json` beside it).
        icp_config: the ICPConfig of the registrations this will be asked about.
        mc_samples: N >= 1 Monte-Carlo dropout passes per registration.
        seed: seed of the per-call dropout seeds (int >= 0), or None for torch's unseeded
            global generator.
        num_threads: when given (>= 1), `torch.set_num_threads(num_threads)` for this
            process (one thread is the robust choice on a shared CPU).
        warmup: run WARMUP_PASSES passes on a synthetic pair now (see WARMUP_PASSES).
        mean_correction: the caller corrects T_hat by the predicted mean, so return the
            covariance of the residual xi - mean (its own calibration, docs/architecture.md).
        model_runtime: what runs (MODEL_RUNTIMES): "compiled" the compiled form of the file
            (dbicp_ros.model.runtime); "file" the file's TorchScript module as it is (the reference the
            compiled form is checked against); "aot" the AOTInductor artefact of the file
            for this N built on this machine (dbicp_ros.model.aot, `dbicp compile-model`),
            checked at load, ModelError when there is none usable; "auto" that artefact when
            usable, else the compiled form (`runtime` says why).
        worker: where an "initial_guess" model predicts beside ICP (WORKERS, docs/architecture.md):
            "process" (a child process, started now and ready when this returns) or
            "thread". Without effect for a model read through T_hat.
        deskewed_sweeps: the sweeps are deskewed (by the node or upstream): use the model's
            calibration for deskewed sweeps when it has one (`calibration`).

    Attributes: source ("model"), predicts_mean (True), mean_correction, path, name (file
    stem), sha256, config_name, num_parameters, input_alignment ("estimate" or
    "initial_guess", docs/architecture.md), calibration (the one in use: "raw", or "deskewed"
    when the sweeps are and the model has a calibration for them, model_file.calibration_factors),
    pairs_prepared (calls answered by a `prepare_pair` prediction made beside ICP), worker
    ("process" or "thread"; "thread" once the process failed or was closed; "none" for a
    model read through T_hat), worker_failures (child
    processes that failed while running), last_worker_failure (why the last one failed, or
    None), metadata, mc_samples, last_seed, file_module (the file's TorchScript module),
    module (what runs: the AOTInductor form, the compiled form or file_module), runtime
    ("aot", "compiled", "file", "compiled (...why the AOTInductor artefact was not used)"
    or "file (...why the compiled form was not used)").

    Raises ModelError (naming the file) when the model cannot be loaded or verified or its
    ICP settings differ from `icp_config`, ConfigError on bad arguments. Calling it returns
    the checked estimate (CovarianceInvalid for a non-finite or non-SPD output, or a pair
    the module refuses); `predict` returns the model's output unchecked.
    """

    source = "model"
    predicts_mean = True

    def __init__(self, model_path, icp_config: ICPConfig, mc_samples: int = 20, seed: int | None = 0,
                 num_threads: int | None = None, warmup: bool = True, mean_correction: bool = False,
                 model_runtime: str = "compiled", worker: str = "thread", deskewed_sweeps: bool = False):
        if worker not in WORKERS:
            raise ConfigError(f"worker must be one of {', '.join(WORKERS)}, got {worker!r}")
        if model_runtime not in MODEL_RUNTIMES:
            raise ConfigError(f"model_runtime must be one of {', '.join(MODEL_RUNTIMES)}, got {model_runtime!r}")
        if not isinstance(icp_config, ICPConfig):
            raise ConfigError(f"icp_config must be an ICPConfig, got {type(icp_config).__name__}")
        if not _is_integer(mc_samples, minimum=1):
            raise ConfigError(f"mc_samples must be an integer >= 1, got {mc_samples!r}")
        if seed is not None and not _is_integer(seed, minimum=0):
            raise ConfigError(f"seed must be an integer >= 0 or None, got {seed!r}")
        if num_threads is not None and not _is_integer(num_threads, minimum=1):
            raise ConfigError(f"num_threads must be an integer >= 1 or None, got {num_threads!r}")
        self.path = Path(model_path)
        self.name = self.path.stem
        network = load_network(self.path, require_manifest=True, exported_only=True)
        self.file_module, self.metadata = network.model, network.metadata
        self.sha256 = str(self.metadata["model_sha256"])
        self.config_name = str(self.metadata.get("config_name"))
        self.num_parameters = self.metadata.get("num_parameters")
        try:
            self.input_alignment = input_alignment(self.metadata.get("network_config") or {})
            self.calibration, self._std_scale, self._std_scale_mean_corrected = calibration_factors(
                self.metadata, bool(deskewed_sweeps))
        except (ValueError, ModelError) as error:
            raise ModelError(f"model {self.path}: {error}") from None
        self._aligning_field = INPUT_ALIGNMENTS[self.input_alignment]  # T_hat or T_init
        self.pairs_prepared = 0
        self._prepared = None
        self._pair_worker = None
        self.worker_failures = 0
        self.last_worker_failure: str | None = None
        self._check_compatible(icp_config)
        self.worker = worker if self.input_alignment == "initial_guess" else "none"
        self._model_process = None
        try:
            if self.worker == "process":  # it loads while this process does
                self._model_process = ModelProcess(
                    self.path, icp_config, {"mc_samples": int(mc_samples),  # the threads this process uses
                                            "num_threads": num_threads or torch.get_num_threads(),
                                            "warmup": warmup, "mean_correction": bool(mean_correction),
                                            "model_runtime": model_runtime,
                                            "deskewed_sweeps": bool(deskewed_sweeps)},
                    cpus=cpu_affinity.worker_cpus())
            self._load_runtime(icp_config, model_runtime, mc_samples, seed, num_threads, warmup, mean_correction)
            if self._model_process is not None:
                self._model_process.wait_ready()
        except ModelProcessFailed as failure:
            self.close()
            raise ModelError(f"model {self.path}: {failure}") from None
        except BaseException:
            self.close()
            raise

    def _load_runtime(self, icp_config, model_runtime, mc_samples, seed, num_threads, warmup,
                      mean_correction) -> None:
        """What runs here, its mean-corrected rescale, threads, seeds and warm-up."""
        self.module, self.runtime = self._runtime_module(model_runtime, int(mc_samples))
        self.mean_correction = bool(mean_correction)
        # the calibration in use over the one inside the module (ones for the raw calibration)
        if self.calibration == CALIBRATION_RAW:
            self._rescale = (self.module.mean_corrected_rescale().double().numpy()
                             if self.mean_correction else np.ones(6))
        else:
            inside = np.asarray(self.metadata["output"]["calibration_std_scale"], dtype=np.float64)
            self._rescale = (self._std_scale_mean_corrected if self.mean_correction else self._std_scale) / inside
        if num_threads is not None:
            torch.set_num_threads(int(num_threads))
        self.mc_samples = int(mc_samples)
        self._seeds = None if seed is None else np.random.default_rng(int(seed))
        self.last_seed: int | None = None
        if warmup:
            self._warm_up(icp_config)

    def __call__(self, result) -> CovarianceEstimate:
        """The checked estimate for a RegistrationResult: its filtered pair read through its
        T_hat (or its T_init, for an "initial_guess" model: the prediction `prepare_pair`
        started for this pair, when there is one)."""
        prepared = self._take_prepared(result)
        if prepared is not None:
            self.last_seed, future = prepared
            self.pairs_prepared += 1
            return check_estimate(future.result(), self.source)
        seed = self._next_seed()
        self.last_seed = seed
        estimate = self.predict(result.reading_points, result.reference_points,
                                getattr(result, self._aligning_field), seed)
        return check_estimate(estimate, self.source)

    def prepare_pair(self, reading_points: np.ndarray, reference_points: np.ndarray,
                     T_init: np.ndarray) -> None:
        """The next call's pair and the guess ICP starts from are known (the odometry:
        before ICP). An "initial_guess" model starts its whole prediction on a worker
        thread now; the call whose RegistrationResult holds these very point arrays and
        this T_init takes it. Any other model starts its per-cloud work on the reading
        (`prepare_reading`)."""
        if self.input_alignment != "initial_guess":
            self.prepare_reading(reading_points)
            return
        self._wait_prepared()
        seed = self._next_seed()
        T_init = np.array(T_init, dtype=np.float64)
        if self._model_process is not None:
            future = _ProcessPrediction(self, (reading_points, reference_points, T_init, seed))
        else:
            if self._pair_worker is None:
                self._pair_worker = cpu_affinity.worker_pool("dbicp-model")
            future = self._pair_worker.submit(self.predict, reading_points, reference_points, T_init, seed)
        self._prepared = (reading_points, reference_points, T_init, seed, future)

    def prepare_reading(self, reading_points: np.ndarray) -> None:
        """The reading (N, 3) of the next call is known (the node: before ICP): let the
        compiled form start its per-cloud work on it (`InferenceNetwork.prepare_reading`).
        Nothing for the file's module as it is, or for malformed points (the call reports)."""
        prepare = getattr(self.module, "prepare_reading", None)
        points = np.asarray(reading_points)
        if (prepare is None or points.ndim != 2 or points.shape[1:] != (3,)
                or not np.issubdtype(points.dtype, np.floating)):
            return
        prepare(torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)))

    def close(self) -> None:
        """Wait for a prediction `prepare_pair` started, stop its worker (thread or process)
        and the compiled form's thread, if it has one (`InferenceNetwork.close`). Idempotent."""
        self._wait_prepared()
        if self._model_process is not None:  # a later prepare_pair uses the thread
            self._model_process.close()
            self._model_process = None
            self.worker = "thread"
        if self._pair_worker is not None:
            self._pair_worker.shutdown(wait=True)
            self._pair_worker = None
        close = getattr(getattr(self, "module", None), "close", None)
        if close is not None:
            close()

    @property
    def worker_pid(self) -> int | None:
        """The process id of the model's process while it runs, else None."""
        return None if self._model_process is None else self._model_process.pid

    def worker_text(self) -> str:
        """Where the prediction runs, for logs: "predicting after ICP" (a model read through
        T_hat), "predicting beside ICP in process PID (runtime R)", "... on a thread"."""
        if self.worker == "none":
            return "predicting after ICP"
        if self._model_process is not None:
            return (f"predicting beside ICP in process {self._model_process.pid} "
                    f"(runtime {self._model_process.runtime})")
        failed = ("" if self.last_worker_failure is None
                  else f" (the model's process failed: {self.last_worker_failure})")
        return "predicting beside ICP on a thread" + failed

    def _process_failed(self, failure: ModelProcessFailed) -> None:
        """The child failed while running: it is stopped (ModelProcess did); count it and
        go on with the thread."""
        self._model_process = None
        self.worker_failures += 1
        self.last_worker_failure = str(failure)
        self.worker = "thread"

    def _next_seed(self) -> int | None:
        return None if self._seeds is None else int(self._seeds.integers(0, 2 ** 31 - 1))

    def _take_prepared(self, result):
        """(seed, future) of the prediction prepared for `result`'s pair, or None (none
        prepared, or one for another pair: it is waited for and dropped, so that the module
        never runs twice at once)."""
        prepared, self._prepared = self._prepared, None
        if prepared is None:
            return None
        reading, reference, T_init, seed, future = prepared
        if (reading is result.reading_points and reference is result.reference_points
                and np.array_equal(T_init, result.T_init)):
            return seed, future
        _wait(future)
        return None

    def _wait_prepared(self) -> None:
        """Wait for a prepared prediction no call took (its registration was dropped) and
        drop it."""
        prepared, self._prepared = self._prepared, None
        if prepared is not None:
            _wait(prepared[4])

    def predict(self, reading_points: np.ndarray, reference_points: np.ndarray, T_hat: np.ndarray,
                seed: int | None = None) -> CovarianceEstimate:
        """`mc_samples` MC-dropout passes on one pair (reading (N,3) and reference (M,3) in
        their sensor frames [m], T_hat (4,4) reading -> reference) with dropout seed `seed`:
        cov = cov_aleatoric + cov_epistemic, mean of xi, timings_ms["model_inference"].
        A pair the module refuses (e.g. fewer points than it takes) raises
        CovarianceInvalid: there is no covariance for it."""
        start = time.perf_counter()
        try:
            prediction = mc_dropout_predict(self.module, reading_points, reference_points, T_hat,
                                            self.mc_samples, seed)
        except (torch.jit.Error, RuntimeError) as error:
            raise CovarianceInvalid(f"model {self.path.name} failed on this pair: {_last_line(error)}") from None
        inference_ms = 1e3 * (time.perf_counter() - start)
        cov_aleatoric = apply_std_scale(prediction.cov_aleatoric, self._rescale)
        cov_epistemic = apply_std_scale(prediction.cov_epistemic, self._rescale)
        return CovarianceEstimate(cov=cov_aleatoric + cov_epistemic, cov_aleatoric=cov_aleatoric,
                                  cov_epistemic=cov_epistemic, mean=prediction.mean_xi,
                                  timings_ms={"model_inference": inference_ms})

    @property
    def runtime_fallbacks(self) -> int | None:
        """Calls the AOTInductor artefact did not serve so far (another N, shapes outside
        the artefact's, or a shape relation it refused; the TorchScript form answered
        them), or None when the artefact is not in use."""
        count = getattr(self.module, "aot_fallbacks", None)
        return None if count is None else int(count)

    def describe(self) -> dict[str, Any]:
        """What identifies this model and its use (for logs and diagnostics)."""
        return {"name": self.name, "path": str(self.path), "sha256": self.sha256,
                "config": self.config_name, "num_parameters": self.num_parameters,
                "mc_samples": self.mc_samples, "mean_correction": self.mean_correction,
                "runtime": self.runtime, "input_alignment": self.input_alignment,
                "worker": self.worker, "calibration": self.calibration,
                "calibration_std_scale": [float(v) for v in self._std_scale]}

    def _runtime_module(self, model_runtime: str, mc_samples: int):
        """(what runs, `runtime`) for `model_runtime` (class docstring)."""
        return select_runtime(self.file_module, self.metadata, self.path, model_runtime, mc_samples)

    def _check_compatible(self, icp_config: ICPConfig) -> None:
        model_icp = self.metadata.get("icp_config")
        if model_icp is None:
            raise ModelError(f"model {self.path} records no ICP settings (metadata icp_config is null), "
                             "so it cannot be checked against the node's icp.* parameters; export it "
                             "with `dbicp export` from a training checkpoint")
        try:
            differences = icp_mismatches(model_icp, icp_config)
        except ValueError as error:
            raise ModelError(f"model {self.path}: invalid ICP settings in its metadata: {error}") from None
        if differences:
            raise ModelError(
                f"model {self.path} was trained on registrations with other ICP settings than the "
                f"node's icp.* parameters ({'; '.join(differences)}); set the icp.* parameters to the "
                "model's, use a model trained with these settings, or choose covariance_source "
                "hessian, censi or constant")
        max_points = (self.metadata.get("input") or {}).get("max_points")
        if max_points is not None and icp_config.num_samples > int(max_points):
            raise ModelError(f"model {self.path} takes at most {max_points} points per cloud, but "
                             f"icp.num_samples is {icp_config.num_samples}")

    def _warm_up(self, icp_config: ICPConfig) -> None:
        inputs = self.metadata.get("input") or {}
        count = int(np.clip(icp_config.num_samples, inputs.get("min_points", 1),
                            inputs.get("max_points", icp_config.num_samples)))
        rng = np.random.default_rng(WARMUP_SEED)
        for _ in range(WARMUP_PASSES):
            reading = rng.uniform(-WARMUP_HALF_WIDTH_M, WARMUP_HALF_WIDTH_M, size=(count, 3))
            reference = rng.uniform(-WARMUP_HALF_WIDTH_M, WARMUP_HALF_WIDTH_M, size=(count, 3))
            self.predict(reading, reference, np.eye(4), WARMUP_SEED)


class _ProcessPrediction:
    """A prediction sent to the model's process, read like a Future: `result()` is the
    child's estimate, or, when the child failed, this process's own prediction of the same
    pair with the same seed (the owner counts the failure)."""

    def __init__(self, owner: LearnedCovariance, request: tuple):
        self._owner = owner
        self._request = request
        self._process = owner._model_process
        self._failure: ModelProcessFailed | None = None
        try:
            self._process.submit(*request)
        except ModelProcessFailed as failure:
            self._failure = failure

    def result(self) -> CovarianceEstimate:
        if self._failure is None:
            try:
                return self._process.result()
            except ModelProcessFailed as failure:
                self._failure = failure
        if self._owner._model_process is self._process:
            self._owner._process_failed(self._failure)
        return self._owner.predict(*self._request)


def _wait(future) -> None:
    """Wait for `future`, whatever it raised (its result is not used)."""
    try:
        future.result()
    except Exception:  # noqa: BLE001 - an unused prediction's failure has no one to reach
        pass


def _is_integer(value, minimum: int) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, np.integer)) and value >= minimum


def _last_line(error: BaseException) -> str:
    """The message of a TorchScript error without its serialized-code traceback."""
    lines = [line.strip() for line in str(error).strip().splitlines() if line.strip()]
    return lines[-1] if lines else type(error).__name__
