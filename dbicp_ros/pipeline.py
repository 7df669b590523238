"""The offline pipeline of the node's own code: ScanSequence -> LidarOdometry.process -> one
record per scan, with every covariance method evaluated on the same registration.

The node's scan callback (dbicp_ros/covariance_node.py) and `replay` call the same
`LidarOdometry`; nothing of the odometry is written twice. What `replay` adds is what the
node cannot know: the ground truth of each pair, the registration error
`xi = log(T_hat^-1 T)^vee = [rho; phi]` (right perturbation, frame of the reading scan i+1,
metres and radians; T_hat is ICP's `result.T_hat`) and the covariance of that xi from every
requested method, computed on `update.result` so that ICP runs once per pair and methods
differ only in their covariance:

- `model`: the learned network with MC dropout, total covariance (aleatoric + epistemic);
- `model-aleatoric`: its aleatoric part only (the same estimate, not a second run);
- `hessian`, `censi`, `constant`: the analytic sources (dbicp_ros/covariance/analytic.py).

When the odometry itself runs the model (covariance_source model, or auto with the model
file present) the model's estimate is the odometry's own `update.covariance`; otherwise the
model runs once more on the same result.

Two initial-guess modes:
- "constant-velocity" (`replay`): exactly the node: LidarOdometry with its
  constant-velocity prior, extrinsic and compounding; a dropped scan keeps the reference,
  so the next pair spans the gap (its ground truth does too).
- "paper" (`replay_paper`): the paper's protocol: for each consecutive pair K guesses
  drawn around the ground truth (dbicp_ros.dataset.initial_guess.PaperGuess), ICP from
  each; no trajectory.

Ground truth: `seq.gt_poses` are T_world_lidar (sensor frame), so the ground-truth motion
of a pair (ref, read) is `inv(T_world_lidar[ref]) T_world_lidar[read]` (sensor frame of the
reference), the T of xi.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

import numpy as np

from dbicp_ros import se3
from dbicp_ros.covariance.estimators import CovarianceEstimate, make_covariance_estimator
from dbicp_ros.odometry import LidarOdometry
from dbicp_ros.readers.scan import ScanSequence
from dbicp_ros.registration import ICPConfig, prepare_scan, register

METHODS = ("model", "model-aleatoric", "hessian", "censi", "constant")
MODEL_METHODS = ("model", "model-aleatoric")
INIT_MODES = ("constant-velocity", "paper")


@dataclass(frozen=True)
class ReplaySettings:
    """What the replay needs of the node's configuration (the names of its parameters):
    icp_config, T_base_sensor (4x4, maps sensor points into base_link), compounding_order,
    min_points, covariance_source, model_path, mc_samples, model_threads,
    model_mean_correction, constant_covariance_std (m, m, m, rad, rad, rad), odom_frame,
    base_frame, and `parameters` (every parameter value by dotted name, for metrics.json)."""

    icp_config: ICPConfig
    T_base_sensor: np.ndarray
    compounding_order: int
    min_points: int
    covariance_source: str
    model_path: str
    mc_samples: int
    model_threads: int
    model_mean_correction: bool
    constant_covariance_std: tuple[float, ...]
    odom_frame: str
    base_frame: str
    parameters: dict = field(default_factory=dict)


def settings_from_parameter_file(path: str | Path | None,
                                 overrides: Mapping[str, Any] | None = None) -> ReplaySettings:
    """The node's settings from its parameter YAML (`covariance_node: {ros__parameters:
    {...}}` or a bare `ros__parameters` / flat mapping; nested sections flatten to dotted
    names such as icp.max_range) over the declared defaults, with `overrides` (dotted name ->
    value) on top. None reads only the defaults. Raises ConfigError naming the file or the
    parameter.

    The one place the replay reads the node's parameters: today through the node module's
    `settings_from_parameters` (imported here, so rclpy is loaded), to be switched to the
    core configuration module when it lands."""
    import yaml

    from dbicp_ros.errors import ConfigError

    values: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        try:
            document = yaml.safe_load(path.read_text())
        except (OSError, yaml.YAMLError) as error:
            raise ConfigError(f"--params {path}: cannot read the parameter file: {error}") from None
        values = _flatten(_ros_parameters(document, path))
    values.update(overrides or {})
    from dbicp_ros.covariance_node import all_parameters, settings_from_parameters

    declared = {spec.name: spec.default for spec in all_parameters()}
    unknown = sorted(set(values) - set(declared))
    if unknown:
        raise ConfigError(f"{path or 'overrides'}: unknown node parameter(s) {unknown}; the node "
                          f"declares {sorted(declared)}")
    merged = {**declared, **values}
    try:
        node = settings_from_parameters(merged)
    except ValueError as error:
        raise ConfigError(f"{path or 'parameters'}: {error}") from None
    return ReplaySettings(
        icp_config=node.icp_config, T_base_sensor=node.T_base_sensor,
        compounding_order=node.compounding_order, min_points=node.min_points,
        covariance_source=node.covariance_source, model_path=node.model_path,
        mc_samples=node.mc_samples, model_threads=node.model_threads,
        model_mean_correction=node.model_mean_correction,
        constant_covariance_std=tuple(node.constant_covariance_std),
        odom_frame=node.odom_frame, base_frame=node.base_frame,
        parameters={name: (list(v) if isinstance(v, tuple) else v) for name, v in merged.items()})


def _ros_parameters(document, path: Path) -> dict:
    if document is None:
        return {}
    if not isinstance(document, dict):
        from dbicp_ros.errors import ConfigError

        raise ConfigError(f"--params {path}: expected a YAML mapping, got {type(document).__name__}")
    for value in document.values():
        if isinstance(value, dict) and "ros__parameters" in value:
            return value["ros__parameters"] or {}
    return document.get("ros__parameters", document) or {}


def _flatten(mapping: Mapping, prefix: str = "") -> dict:
    flat: dict[str, Any] = {}
    for key, value in mapping.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(_flatten(value, f"{name}."))
        else:
            flat[name] = value
    return flat


@dataclass
class Estimators:
    """The covariance estimators of a replay: `odometry` (what LidarOdometry runs, the
    node's resolved source), `odometry_source` (its name), `extra` (method -> estimator for
    the methods not read from the odometry's estimate) and `model_info` (the learned model's
    describe() or None)."""

    odometry: Callable
    odometry_source: str
    odometry_source_reason: str
    extra: dict[str, Callable]
    methods: tuple[str, ...]
    model_info: dict | None = None


def build_estimators(settings: ReplaySettings, methods: tuple[str, ...] = METHODS) -> Estimators:
    """The odometry's estimator (the node's covariance_source, auto resolved as the node
    does) and one estimator per extra method. Raises ModelError for a model that cannot be
    loaded, ConfigError for unknown methods."""
    from dbicp_ros.covariance.estimators import resolve_covariance_source
    from dbicp_ros.errors import ConfigError, ModelError

    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        raise ConfigError(f"unknown method(s) {unknown}; choose from {', '.join(METHODS)}")
    if not methods:
        raise ConfigError("no covariance method selected")
    s = settings
    params = {
        "hessian": {},
        "censi": {"sensor_noise_std": s.icp_config.sensor_noise_std},
        "constant": {"std": list(s.constant_covariance_std)},
        "model": {"model_path": s.model_path, "icp_config": s.icp_config, "mc_samples": s.mc_samples,
                  "seed": s.icp_config.seed, "num_threads": s.model_threads,
                  "mean_correction": s.model_mean_correction},
    }

    def make(source: str):
        try:
            return make_covariance_estimator(source, **params[source])
        except (ValueError, FileNotFoundError, RuntimeError) as error:
            if source == "model":
                raise ModelError(f"model {s.model_path}: {error}") from None
            raise ConfigError(f"covariance method {source}: {error}") from None

    try:
        source, reason = resolve_covariance_source(s.covariance_source, s.model_path)
    except ValueError as error:
        raise ConfigError(str(error)) from None
    if s.model_mean_correction and source != "model":
        raise ConfigError(f"model_mean_correction needs the learned model, but the covariance source "
                          f"is {source} ({reason})")
    odometry = make(source)
    extra: dict[str, Callable] = {}
    needs_model = any(m in MODEL_METHODS for m in methods)
    if needs_model and source != "model":
        extra["model"] = make("model")
    for method in methods:
        if method not in MODEL_METHODS and method != source:
            extra[method] = make(method)
    learned = odometry.learned if source == "model" else getattr(extra.get("model"), "learned", None)
    return Estimators(odometry, source, reason, extra, tuple(methods),
                      None if learned is None else learned.describe())


def make_odometry(settings: ReplaySettings, estimators: Estimators) -> LidarOdometry:
    """The node's LidarOdometry for these settings (same arguments as CovarianceNode)."""
    return LidarOdometry(settings.icp_config, estimators.odometry, settings.T_base_sensor,
                         order=settings.compounding_order, min_points=settings.min_points,
                         mean_correction=settings.model_mean_correction)


@dataclass(frozen=True)
class PairRecord:
    """One registered pair (reading scan `index`, reference scan `reference_index`, both
    positions in the sequence).

    stamp, dt: reading stamp and time since the reference (s).
    T_hat: ICP's estimate (sensor frame, reading -> reference), T_gt: the ground truth of the
        same motion or None, xi: log(T_hat^-1 T_gt)^vee [rho; phi] (m, rad) or None.
    covs: method -> (6,6) covariance of xi; cov_aleatoric, cov_epistemic, mean_xi: the
        model's parts (None without the model).
    T_rel_base: the motion the odometry compounds (base frame; T_hat with mean correction
        applied); T_odom_base, cov_odom_base: the published pose and its covariance (right
        perturbation, base frame); twist, cov_twist: the published twist (base_link).
    guess: which initial guess (0 in constant-velocity mode), fitness, inlier_rmse (m),
        iterations, converged: ICP diagnostics; timings_ms: the odometry's stage times.
    """

    index: int
    reference_index: int
    stamp: float
    dt: float
    T_hat: np.ndarray
    T_gt: np.ndarray | None
    xi: np.ndarray | None
    covs: dict[str, np.ndarray]
    cov_aleatoric: np.ndarray | None
    cov_epistemic: np.ndarray | None
    mean_xi: np.ndarray | None
    T_rel_base: np.ndarray | None
    T_odom_base: np.ndarray | None
    cov_odom_base: np.ndarray | None
    twist: np.ndarray | None
    cov_twist: np.ndarray | None
    guess: int
    fitness: float
    inlier_rmse: float
    iterations: int
    converged: bool
    timings_ms: dict[str, float] = field(default_factory=dict)


def scan_indices(length: int, start: int = 0, end: int | None = None, stride: int = 1) -> range:
    """The scan positions `start, start + stride, ...` below `end` (exclusive; None: all),
    checked against the sequence length; ConfigError otherwise."""
    from dbicp_ros.errors import ConfigError

    end = length if end is None else end
    if stride < 1:
        raise ConfigError(f"--stride must be >= 1, got {stride}")
    if not 0 <= start < length:
        raise ConfigError(f"--start {start} is outside the {length} scans of the input")
    if not start < end <= length:
        raise ConfigError(f"--end {end} must lie in ({start}, {length}] (scan indices, end exclusive)")
    indices = range(start, end, stride)
    if len(indices) < 2:
        raise ConfigError(f"scans {start}..{end} with stride {stride} hold fewer than two scans: "
                          "no pair to register")
    return indices


def ground_truth_motion(seq: ScanSequence, reference_index: int, index: int) -> np.ndarray | None:
    """inv(T_world_lidar[reference]) T_world_lidar[index] or None without ground truth."""
    if seq.gt_poses is None:
        return None
    return se3.inverse(seq.gt_poses[reference_index]) @ seq.gt_poses[index]


def _method_covariances(estimate: CovarianceEstimate, odometry_source: str, result,
                        estimators: Estimators) -> tuple[dict[str, np.ndarray], CovarianceEstimate | None]:
    """method -> covariance of xi for this registration, and the model's estimate."""
    model_estimate = estimate if odometry_source == "model" else None
    if model_estimate is None and "model" in estimators.extra:
        model_estimate = estimators.extra["model"](result)
    covs: dict[str, np.ndarray] = {}
    for method in estimators.methods:
        if method == "model":
            covs[method] = model_estimate.cov
        elif method == "model-aleatoric":
            covs[method] = model_estimate.cov_aleatoric
        elif method == odometry_source:
            covs[method] = estimate.cov
        else:
            covs[method] = estimators.extra[method](result).cov
    return covs, model_estimate


def prefetched_scans(seq: ScanSequence, indices: range) -> Iterator[tuple[int, Any]]:
    """(i, seq[i]) for i in indices, reading scan i+1 in a background thread while the
    caller processes scan i (reading and decoding a cloud is a fifth of a scan's time on a
    bag; registration and the model release the GIL most of the time). All reads of `seq`
    happen in that one thread, one at a time; a reader error surfaces at its scan."""
    from concurrent.futures import ThreadPoolExecutor

    order = list(indices)
    if not order:
        return
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="scan-reader") as reader:
        pending = reader.submit(seq.__getitem__, order[0])
        for position, i in enumerate(order):
            scan = pending.result()
            if position + 1 < len(order):
                pending = reader.submit(seq.__getitem__, order[position + 1])
            yield i, scan


def replay(seq: ScanSequence, odometry: LidarOdometry, estimators: Estimators,
           indices: range) -> Iterator[PairRecord | None]:
    """Feed the scans at `indices` to `odometry.process` in order, as the node would receive
    them; yield one PairRecord per registered scan and None for the first scan and for each
    dropped one (then `odometry.last_drop_reason` says why). ValueError from a reader (a
    corrupt message) propagates."""
    reference_index: int | None = None
    for i, scan in prefetched_scans(seq, indices):
        update = odometry.process(scan.points, scan.stamp)
        if update is None:
            if odometry.last_drop_reason is None:  # the first scan became the reference
                reference_index = i
            yield None
            continue
        result = update.result
        try:
            covs, model_estimate = _method_covariances(update.covariance, estimators.odometry_source,
                                                       result, estimators)
        except ValueError as error:  # an extra method failed on this pair: counted, not fatal
            odometry.drop_counts["method_covariance_invalid"] += 1
            odometry.last_drop_reason, odometry.last_drop_detail = "method_covariance_invalid", str(error)
            reference_index = i
            yield None
            continue
        T_gt = ground_truth_motion(seq, reference_index, i)
        yield PairRecord(
            index=i, reference_index=reference_index, stamp=update.stamp, dt=update.dt,
            T_hat=result.T_hat, T_gt=T_gt, xi=None if T_gt is None else se3.xi_error(result.T_hat, T_gt),
            covs=covs,
            cov_aleatoric=None if model_estimate is None else model_estimate.cov_aleatoric,
            cov_epistemic=None if model_estimate is None else model_estimate.cov_epistemic,
            mean_xi=None if model_estimate is None else model_estimate.mean,
            T_rel_base=update.T_rel_base, T_odom_base=update.T_odom_base,
            cov_odom_base=update.cov_odom_base, twist=update.twist, cov_twist=update.cov_twist,
            guess=0, fitness=float(result.fitness), inlier_rmse=float(result.inlier_rmse),
            iterations=int(result.num_iterations), converged=bool(result.converged),
            timings_ms=dict(update.timings_ms))
        reference_index = i


def replay_paper(seq: ScanSequence, settings: ReplaySettings, estimators: Estimators, indices: range,
                 num_guesses: int, seed: int = 0) -> Iterator[PairRecord | None]:
    """The paper's protocol on consecutive scans of `indices`: K = num_guesses initial
    guesses per pair around the ground truth (PaperGuess, random stream seeded by `seed`),
    ICP from each (the node's chain: prepare_scan, register), every method on each result.
    Needs ground truth. Yields the K records of each pair, None for a failed registration
    (and for the first scan). No pose is compounded (T_odom_base etc. are None)."""
    from dbicp_ros.dataset.initial_guess import PairMotion, PaperGuess
    from dbicp_ros.errors import InputError

    if seq.gt_poses is None:
        raise InputError(f"{seq.name}: --init paper draws guesses around the ground truth; the input has none")
    if int(num_guesses) < 1:
        from dbicp_ros.errors import ConfigError

        raise ConfigError(f"--inits must be >= 1, got {num_guesses}")
    strategy = PaperGuess()
    guess_rng = np.random.default_rng(seed)
    sampling_rng = np.random.default_rng(settings.icp_config.seed)
    reference, reference_index, reference_stamp = None, None, None
    for i in indices:
        scan = seq[i]
        try:
            prepared = prepare_scan(scan.points, settings.icp_config, sampling_rng)
        except ValueError:
            yield None
            continue
        if reference is None:
            reference, reference_index, reference_stamp = prepared, i, scan.stamp
            yield None
            continue
        T_gt = ground_truth_motion(seq, reference_index, i)
        draw = strategy.sample(PairMotion(T_gt=T_gt), int(num_guesses), guess_rng)
        for k, T_init in enumerate(draw.T_init):
            try:
                result = register(prepared, reference, T_init, settings.icp_config)
                estimate = estimators.odometry(result)
                covs, model_estimate = _method_covariances(estimate, estimators.odometry_source, result,
                                                           estimators)
            except ValueError:
                yield None
                continue
            yield PairRecord(
                index=i, reference_index=reference_index, stamp=scan.stamp, dt=scan.stamp - reference_stamp,
                T_hat=result.T_hat, T_gt=T_gt, xi=se3.xi_error(result.T_hat, T_gt), covs=covs,
                cov_aleatoric=None if model_estimate is None else model_estimate.cov_aleatoric,
                cov_epistemic=None if model_estimate is None else model_estimate.cov_epistemic,
                mean_xi=None if model_estimate is None else model_estimate.mean,
                T_rel_base=None, T_odom_base=None, cov_odom_base=None, twist=None, cov_twist=None,
                guess=k, fitness=float(result.fitness), inlier_rmse=float(result.inlier_rmse),
                iterations=int(result.num_iterations), converged=bool(result.converged))
        reference, reference_index, reference_stamp = prepared, i, scan.stamp
