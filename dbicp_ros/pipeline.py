"""The offline pipeline of the node's own code: ScanSequence -> LidarOdometry.process -> one
record per scan, with every covariance method evaluated on the same registration.

The node and `replay` build the same `LidarOdometry` from the same settings
(`resolve_covariance`, `make_odometry`); `replay` adds what the node cannot know: the
ground truth of each pair, the registration error `xi = log(T_hat^-1 T)^vee = [rho; phi]`
(right perturbation, frame of the reading scan i+1) and its covariance from every requested
method on the one ICP result. Initial guesses: "constant-velocity" (`replay`, exactly the
node) or "paper" (`replay_paper`, K guesses per pair around the ground truth, no
trajectory). Ground truth: `seq.gt_poses` are T_world_lidar (sensor frame).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

import numpy as np

from dbicp_ros import se3
from dbicp_ros.cpu_affinity import worker_pool
from dbicp_ros.covariance.estimate import CovarianceEstimate
from dbicp_ros.covariance.estimators import CovarianceEstimator, make_covariance_estimator
from dbicp_ros.errors import ConfigError, CovarianceInvalid, InputError, RegistrationFailed
from dbicp_ros.covariance.outcome import with_failure
from dbicp_ros.odometry import PUBLISHED_PRIOR, PUBLISHED_REGISTRATION, LidarOdometry, reference_normals
from dbicp_ros.readers.scan import ScanSequence
from dbicp_ros.registration import PreparedScan, SampledScan, crop_and_sample, register
from dbicp_ros.registration.deskew import DeskewSettings, deskewed_scan, scan_times_from_extra
from dbicp_ros.registration.hypotheses import HypothesisOutcome
from dbicp_ros.settings import NodeSettings, load_settings

METHODS = ("model", "model-aleatoric", "hessian", "censi", "constant")
MODEL_METHODS = ("model", "model-aleatoric")
INIT_MODES = ("constant-velocity", "paper")


def settings_from_parameter_file(path: str | Path | tuple[str | Path, ...] | None,
                                 overrides: Mapping[str, Any] | None = None,
                                 strict: bool | None = None,
                                 on_warning: Callable[[str], None] | None = None) -> NodeSettings:
    """The node's settings from its parameter YAML (the node's own file format,
    dbicp_ros.settings.parameter_file_values; several: later ones win) over the declared
    defaults, with `overrides` (dotted name -> value) on top; None reads only the defaults. Raises ConfigError naming
    the file and the parameter for an invalid value. Names that are not parameters and a
    file without the node's section get the node's verdict (settings.load_settings:
    warnings to `on_warning`, or a ConfigError with `strict` / strict_parameters)."""
    return load_settings(path, overrides, strict=strict, on_warning=on_warning)


@dataclass(frozen=True)
class ResolvedCovariance:
    """The covariance source the odometry runs: `source` (never auto), `reason` (why: auto's
    choice or its fallback), `estimator` (a CovarianceEstimator)."""

    source: str
    reason: str
    estimator: CovarianceEstimator
    fallback: bool = False  # auto fell back to hessian: the caller warns


def estimator_parameters(settings: NodeSettings, source: str) -> dict[str, Any]:
    """The make_covariance_estimator parameters of `source` under these settings (the model
    file resolved at this edge: relative names in the package's models folder)."""
    if source == "model":
        from dbicp_ros.model_paths import existing_model_file

        return {"model_path": existing_model_file(settings.model_path), "icp_config": settings.icp_config,
                "mc_samples": settings.mc_samples, "seed": settings.icp_config.seed,
                "num_threads": settings.model_threads, "mean_correction": settings.model_mean_correction,
                "model_runtime": settings.model_runtime, "worker": settings.model_worker,
                "deskewed_sweeps": settings.deskew.sweeps_deskewed}

    return {"hessian": {},
            "censi": {"sensor_noise_std": settings.icp_config.sensor_noise_std},
            "constant": {"std": settings.constant_covariance_std}}[source]


def resolve_covariance(settings: NodeSettings, model_named: bool | None = None) -> ResolvedCovariance:
    """Resolve covariance_source and build its estimator, as the node does at start:

    - auto: the model of model_path when it exists and can serve the configured ICP chain
      (verified, trained with these icp.* settings); hessian (`fallback`, with the reason
      for the log and /diagnostics) only for the default model_path, when that model is
      missing or cannot serve the chain; a model the user named (`model_named`, None:
      model_paths.model_is_named) raises ConfigError / ModelError instead;
    - model: the model, or ModelError / ConfigError (the node exits 2);
    - hessian, censi, constant: that source.

    model_mean_correction without the model is a ConfigError."""
    from dbicp_ros.errors import ModelError
    from dbicp_ros.model_paths import AUTO, AUTO_FALLBACK, model_is_named, resolve_covariance_source

    named = model_is_named(settings.model_path) if model_named is None else model_named
    source, reason = resolve_covariance_source(settings.covariance_source, settings.model_path, named)
    fallback = source == AUTO_FALLBACK and settings.covariance_source == AUTO
    if source == "model" and settings.covariance_source == AUTO:
        try:
            estimator = make_covariance_estimator("model", **estimator_parameters(settings, "model"))
        except ModelError as error:
            if named:
                raise
            source, reason = AUTO_FALLBACK, (f"auto: the default model cannot serve this configuration "
                                             f"({error}); falling back to {AUTO_FALLBACK}")
            fallback = True
        else:
            return ResolvedCovariance(source, reason, estimator)
    if settings.model_mean_correction and source != "model":
        raise ConfigError(f"parameter model_mean_correction needs the learned model, but the covariance "
                          f"source is {source} ({reason})")
    return ResolvedCovariance(source, reason,
                              make_covariance_estimator(source, **estimator_parameters(settings, source)), fallback)


def calibration_note(model: Mapping[str, Any], deskew: DeskewSettings) -> str | None:
    """A note when the sweeps are deskewed (deskew.mode field, azimuth or upstream) but the
    model (its `describe()`) has no calibration for deskewed sweeps, so that it serves them
    with the one for raw sweeps: conservative on handheld and legged robots
    (docs/node.md, "Deskewing"). None otherwise. The node logs it at start, the replay prints it."""
    from dbicp_ros.model.model_file import CALIBRATION_RAW

    if not deskew.sweeps_deskewed or model["calibration"] != CALIBRATION_RAW:
        return None
    return (f"model {model['name']} has no calibration for deskewed sweeps (deskew.mode {deskew.mode}) and uses "
            "its raw one: its covariance is conservative on handheld and legged robots; `dbicp calibrate` on "
            "deskewed replays adds one")


def make_odometry(settings: NodeSettings, estimator: CovarianceEstimator) -> LidarOdometry:
    """The LidarOdometry of these settings: what the node runs, and the replay with it."""
    return LidarOdometry(settings.icp_config, estimator, settings.T_base_sensor,
                         order=settings.odometry.compounding_order, min_points=settings.odometry.min_points,
                         mean_correction=settings.model_mean_correction, limits=settings.limits,
                         hypotheses=settings.hypotheses, outcome=settings.outcome,
                         deskew=settings.deskew.enabled)


@dataclass
class Estimators:
    """The covariance estimators of a replay: `odometry` (what LidarOdometry runs, the
    node's resolved source), `odometry_source` (its name) and `odometry_source_reason`,
    `extra` (method -> estimator for the methods not read from the odometry's estimate),
    `methods` (the requested ones) and `model_info` (the learned model's describe() or None)."""

    odometry: CovarianceEstimator
    odometry_source: str
    odometry_source_reason: str
    extra: dict[str, CovarianceEstimator]
    methods: tuple[str, ...]
    model_info: dict | None = None
    odometry_fallback: bool = False  # covariance_source auto fell back to hessian

    def close(self) -> None:
        """Stop the estimators' workers (the learned model's process), the odometry's too."""
        for estimator in (self.odometry, *self.extra.values()):
            close = getattr(estimator, "close", None)
            if close is not None:
                close()


def build_estimators(settings: NodeSettings, methods: tuple[str, ...] = METHODS,
                     model_named: bool | None = None) -> Estimators:
    """The odometry's estimator (resolve_covariance: the node's choice, `model_named` as
    there) and one estimator per extra method. Raises ModelError for a model that cannot be
    loaded, ConfigError for unknown methods or settings."""
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        raise ConfigError(f"unknown method(s) {unknown}; choose from {', '.join(METHODS)}")
    if not methods:
        raise ConfigError("no covariance method selected")
    resolved = resolve_covariance(settings, model_named)
    extra: dict[str, CovarianceEstimator] = {}
    if any(m in MODEL_METHODS for m in methods) and resolved.source != "model":
        extra["model"] = make_covariance_estimator("model", **estimator_parameters(settings, "model"))
    for method in methods:
        if method not in MODEL_METHODS and method != resolved.source:
            extra[method] = make_covariance_estimator(method, **estimator_parameters(settings, method))
    learned = resolved.estimator if resolved.source == "model" else extra.get("model")
    return Estimators(resolved.estimator, resolved.source, resolved.reason, extra, tuple(methods),
                      None if learned is None else learned.describe(), resolved.fallback)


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
        iterations, converged: ICP diagnostics; timings_ms: the odometry's stage times;
        odometry_resets: the odometry's reset count at this pair (a new odom origin when
        it changes).
    hypothesis: how the registration was found (registration.hypotheses.HypothesisOutcome:
        the hypothesis kept, the runs tried, the statistics against the recent pairs), None
        outside the odometry's chain. published: "registration" (ICP's T_hat) or "prior"
        (every hypothesis diverged: T_hat is the constant-velocity prior's motion);
        failure_probability: the failure model's probability, by which every method's
        covariance in `covs` was grown (covariance.outcome.with_failure); prior_spread: the
        variances (6,) of the prior's recent errors that the failure covariance grew from
        (None with the outcome model off or outside the odometry's chain).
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
    odometry_resets: int = 0
    hypothesis: HypothesisOutcome | None = None
    published: str = PUBLISHED_REGISTRATION
    failure_probability: float = 0.0
    prior_spread: np.ndarray | None = None


def scan_indices(length: int, start: int = 0, end: int | None = None, stride: int = 1) -> range:
    """The scan positions `start, start + stride, ...` below `end` (exclusive; None: all),
    checked against the sequence length; ConfigError otherwise."""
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


def prefetched_scans(seq: ScanSequence, indices: range,
                     ahead: Callable[[Any], Any] | None = None) -> Iterator[tuple[int, Any, Any]]:
    """(i, seq[i], ahead(seq[i]) or None) for i in indices, reading scan i+1 (and running
    `ahead` on it) in a background thread while the caller processes scan i (reading and
    decoding a cloud is a fifth of a scan's time on a bag, the crop and neighbour tree of
    `LidarOdometry.crop_ahead` half of its preprocessing; registration and the model release
    the GIL most of the time). All reads of `seq` happen in that one thread, one at a time;
    a reader error surfaces at its scan."""
    def read(i: int):
        scan = seq[i]
        return scan, None if ahead is None else ahead(scan)

    order = list(indices)
    if not order:
        return
    with worker_pool("scan-reader") as reader:
        pending = reader.submit(read, order[0])
        for position, i in enumerate(order):
            scan, prepared = pending.result()
            if position + 1 < len(order):
                pending = reader.submit(read, order[position + 1])
            yield i, scan, prepared


def replay(seq: ScanSequence, odometry: LidarOdometry, estimators: Estimators,
           indices: range, deskew: DeskewSettings | None = None) -> Iterator[PairRecord | None]:
    """Feed the scans at `indices` to `odometry.process` in order, as the node would receive
    them; yield one PairRecord per registered scan and None for the first scan and for each
    dropped one (then `odometry.last_drop_reason` says why). ValueError from a reader (a
    corrupt message) propagates.

    `deskew` (the odometry's deskew settings, when it deskews): each scan's per-point times
    come from its `extra` arrays as the node reads them from the PointCloud2
    (registration.deskew.scan_times_from_extra); a first scan without the time field is an
    InputError naming the fields there are, a later one is dropped (missing_point_times).

    Pipelined: scan i+1 is read, decoded, range-cropped and its neighbour tree built
    (`LidarOdometry.crop_ahead`) on a background thread while scan i registers and its
    covariance runs; `process` uses that crop only for the very cloud it prepares, so the
    records are those of the sequential loop. Not ahead: the sampling (its random draw
    depends on whether the scan passes its checks and on resets) and what follows it;
    with deskewing on, only the reading (the cloud moves with the motion of the scan before).
    """
    reference_index: int | None = None
    crop_ahead = None if odometry.deskew else (lambda scan: odometry.crop_ahead(scan.points))
    for position, (i, scan, cropped) in enumerate(prefetched_scans(seq, indices, crop_ahead)):
        reanchors, resets = odometry.reanchors, odometry.resets
        point_times = None
        if deskew is not None and deskew.enabled:
            try:
                point_times = scan_times_from_extra(deskew, scan.points, scan.stamp, scan.extra)
            except InputError as error:
                if position == 0:
                    raise InputError(f"{seq.name}: {error}") from None
        points = scan.points if cropped is None else cropped.points  # the same values, float64
        update = odometry.process(points, scan.stamp, point_times, ahead=cropped)
        if update is None:
            # The scan became the reference: the first one, the first after a reset, or a
            # re-anchoring after a failed pair (dbicp_ros.odometry's recovery rules).
            if odometry.last_drop_reason is None or odometry.reanchors > reanchors or odometry.resets > resets:
                reference_index = i
            yield None
            continue
        result = update.result
        try:
            covs, model_estimate = _method_covariances(update.covariance, estimators.odometry_source,
                                                       result, estimators)
        except CovarianceInvalid as error:  # an extra method failed on this pair: counted, not fatal
            odometry.drop_counts["method_covariance_invalid"] += 1
            odometry.last_drop_reason, odometry.last_drop_detail = "method_covariance_invalid", str(error)
            reference_index = i
            yield None
            continue
        if update.cov_failure is not None and update.failure_probability > 0.0:
            # Every method's covariance grows with the failure model, as the published one does.
            covs = {m: with_failure(c, update.failure_probability, update.cov_failure) for m, c in covs.items()}
        T_hat = update.T_rel_sensor if update.published == PUBLISHED_PRIOR else result.T_hat
        T_gt = ground_truth_motion(seq, reference_index, i)
        yield PairRecord(
            index=i, reference_index=reference_index, stamp=update.stamp, dt=update.dt,
            T_hat=T_hat, T_gt=T_gt, xi=None if T_gt is None else se3.xi_error(T_hat, T_gt),
            covs=covs,
            cov_aleatoric=None if model_estimate is None else model_estimate.cov_aleatoric,
            cov_epistemic=None if model_estimate is None else model_estimate.cov_epistemic,
            mean_xi=None if model_estimate is None else model_estimate.mean,
            T_rel_base=update.T_rel_base, T_odom_base=update.T_odom_base,
            cov_odom_base=update.cov_odom_base, twist=update.twist, cov_twist=update.cov_twist,
            guess=0, fitness=float(result.fitness), inlier_rmse=float(result.inlier_rmse),
            iterations=int(result.num_iterations), converged=bool(result.converged),
            timings_ms=dict(update.timings_ms), odometry_resets=int(odometry.resets), hypothesis=update.hypothesis,
            published=update.published, failure_probability=update.failure_probability,
            prior_spread=update.prior_spread)
        reference_index = i


def replay_paper(seq: ScanSequence, settings: NodeSettings, estimators: Estimators, indices: range,
                 num_guesses: int, seed: int = 0) -> Iterator[PairRecord | None]:
    """The paper's protocol on consecutive scans of `indices`: K = num_guesses initial
    guesses per pair around the ground truth (PaperGuess, random stream seeded by `seed`),
    ICP from each (the node's chain: crop_and_sample, register against the reference's
    normals), every method on each result.
    Needs ground truth. Yields the K records of each pair, None for a failed registration
    (and for the first scan). No pose is compounded (T_odom_base etc. are None).

    With settings.deskew on, each scan is deskewed as the node would with a perfect previous
    registration: under the twist of the ground-truth motion between the two scans of
    `indices` before it (registration.deskew.deskewed_scan; the first two under the motion
    between them, so that both scans of every pair are deskewed)."""
    from dbicp_ros.dataset.initial_guess import PairMotion, PaperGuess

    if seq.gt_poses is None:
        raise InputError(f"{seq.name}: --init paper draws guesses around the ground truth; the input has none")
    if int(num_guesses) < 1:
        raise ConfigError(f"--inits must be >= 1, got {num_guesses}")
    strategy = PaperGuess()
    guess_rng = np.random.default_rng(seed)
    sampling_rng = np.random.default_rng(settings.icp_config.seed)
    reference, reference_index, reference_stamp = None, None, None
    for position, i in enumerate(indices):
        scan = seq[i]
        points = scan.points
        if settings.deskew.enabled:
            first = max(position - 2, 0)
            a, b = indices[first], indices[first + 1]
            T_prev, dt_prev = ground_truth_motion(seq, a, b), float(seq.stamps[b] - seq.stamps[a])
            try:
                points = deskewed_scan(settings.deskew, points, scan.stamp, scan.extra, T_prev, dt_prev)
            except InputError as error:
                raise InputError(f"{seq.name}: scan {i}: {error}") from None
        try:
            sampled = crop_and_sample(points, settings.icp_config, sampling_rng)
        except RegistrationFailed:
            yield None
            continue
        if reference is None:
            reference, reference_index, reference_stamp = _reference_or_none(sampled, settings), i, scan.stamp
            yield None
            continue
        T_gt = ground_truth_motion(seq, reference_index, i)
        draw = strategy.sample(PairMotion(T_gt=T_gt), int(num_guesses), guess_rng)
        for k, T_init in enumerate(draw.T_init):
            try:
                result = register(sampled, reference, T_init, settings.icp_config)
                estimate = estimators.odometry(result)
                covs, model_estimate = _method_covariances(estimate, estimators.odometry_source, result,
                                                           estimators)
            except (RegistrationFailed, CovarianceInvalid):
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
        reference, reference_index, reference_stamp = _reference_or_none(sampled, settings), i, scan.stamp


def _reference_or_none(sampled: SampledScan, settings: NodeSettings) -> PreparedScan | None:
    """A registered scan as the next reference (the odometry's `reference_normals`), or
    None when its normals fail: the scan after it becomes the reference (the odometry's rule)."""
    try:
        return reference_normals(sampled, settings.icp_config)
    except RegistrationFailed:
        return None
