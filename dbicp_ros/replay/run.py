"""Replay one recording: open it (readers), run the pipeline (dbicp_ros/pipeline.py), score
every covariance method (evaluation.replay_metrics) and write the report folder.

`run_replay(input, options)` checks the input and the scan range, then loads the model and
returns the records in memory (what `dbicp calibrate` fits on); `write_replay_outputs(run,
out)` writes the report folder under `out` only (without ground truth: the trajectory,
odometry.mcap and report.md). Ctrl-C (and SIGTERM through the command line) stops after
the current scan: the pairs so far are a valid, smaller replay, written like a complete
one. Errors: InputError for the data, ConfigError for settings and arguments, ModelError
for a model that cannot be loaded or verified.
"""
from __future__ import annotations

import datetime
import hashlib
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dbicp_ros import __version__ as PACKAGE_VERSION, native_threads
from dbicp_ros.errors import ConfigError, InputError
from dbicp_ros.evaluation.replay_metrics import FAILURE_THRESHOLD
from dbicp_ros.settings import NodeSettings
from dbicp_ros.pipeline import (INIT_MODES, METHODS, MODEL_METHODS, Estimators, PairRecord,
                                build_estimators, make_odometry, replay, replay_paper, scan_indices,
                                settings_from_parameter_file)
from dbicp_ros.readers.scan import ScanSequence

IDENTITY_HASH_LIMIT_BYTES = 1 << 30  # folders up to 1 GiB are hashed, larger ones sized only


@dataclass(frozen=True)
class SourceOptions:
    """How to read an input: points_topic (bags; None: the only PointCloud2 topic),
    gt_topic (bags: Odometry, PoseStamped or PoseWithCovarianceStamped; None: the only such
    topic), gt_file (TUM or KITTI pose file, replaces the source's own ground truth),
    gt_format ("tum" | "kitti" | None: detected), sequence (KITTI root: which sequence),
    drop_uncovered (drop scans outside the ground-truth time range instead of failing)."""

    points_topic: str | None = None
    gt_topic: str | None = None
    gt_file: Path | None = None
    gt_format: str | None = None
    sequence: str | None = None
    drop_uncovered: bool = False


@dataclass(frozen=True)
class ReplayOptions:
    """What to replay: params_files (the node's parameter YAMLs, later ones winning; none:
    the defaults),
    overrides (node parameter name -> value, e.g. model_path, mc_samples), methods, the scan
    range start / end (exclusive; None: all) / stride, init ("constant-velocity" or "paper"),
    inits (K guesses per pair for paper), seed (of the paper guesses), progress (a tqdm bar
    on stderr), plots, strict (None: the strict_parameters of the file and overrides),
    model_named (the command named the model: --model; None: any model_path but the
    default), require_ground_truth (an input without it is an InputError; --init paper
    always needs it) and failure_threshold ((metres, degrees): a pair whose error exceeds
    either failed; metrics.json's `failures`)."""

    source: SourceOptions = SourceOptions()
    params_files: tuple[Path, ...] = ()
    overrides: dict = field(default_factory=dict)
    methods: tuple[str, ...] = METHODS
    start: int = 0
    end: int | None = None
    stride: int = 1
    init: str = "constant-velocity"
    inits: int = 4
    seed: int = 0
    progress: bool = True
    plots: bool = True
    strict: bool | None = None
    model_named: bool | None = None
    require_ground_truth: bool = False
    failure_threshold: tuple[float, float] = FAILURE_THRESHOLD


@dataclass
class ReplayRun:
    """A finished (or interrupted) replay: the records of the registered pairs, the settings
    and estimators used, the input's identity, drop counts, scan count, timing, and
    `scan_truth`: the scans the records name (reference and reading), {"scan_index" (M,),
    "stamp" (M,) s, "T_world_sensor" (M, 4, 4) ground truth}, or None."""

    input: Path
    records: list[PairRecord]
    settings: NodeSettings
    estimators: Estimators
    options: ReplayOptions
    identity: dict
    scans: int
    first_stamp: float | None
    drop_counts: dict[str, int]
    interrupted: bool
    run_time_s: float
    frame_id: str = ""
    scan_truth: dict | None = None


def input_identity(path: Path) -> dict:
    """{"path", "sha256" (a file, or a folder up to 1 GiB: sha256 over its files' relative
    paths and sha256), "size_bytes", "files"}."""
    path = Path(path)
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    size = sum(p.stat().st_size for p in files)
    identity: dict[str, Any] = {"path": str(path), "size_bytes": int(size), "files": len(files), "sha256": None}
    if size <= IDENTITY_HASH_LIMIT_BYTES:
        from dbicp_ros.files import file_sha256 as sha256_file

        if path.is_file():
            identity["sha256"] = sha256_file(path)
        else:
            digest = hashlib.sha256()
            for p in files:
                digest.update(f"{p.relative_to(path).as_posix()} {sha256_file(p)}\n".encode())
            identity["sha256"] = digest.hexdigest()
    return identity


def open_input(path: Path, source: SourceOptions, require_ground_truth: bool = True) -> ScanSequence:
    """The ScanSequence of `path` with its ground truth when it has one
    (readers.open_sequence); InputError for a missing input or topic, a corrupt bag, ground
    truth that does not cover the scans, and no ground truth with `require_ground_truth`."""
    from dbicp_ros.readers import detect_layout, open_sequence
    from dbicp_ros.readers.rosbag import GROUND_TRUTH_TYPES, GT_TOPIC_AUTO, bag_topics

    path = Path(path)
    try:
        layout = detect_layout(path, source.sequence)
    except ValueError as error:
        raise InputError(str(error)) from None
    options: dict[str, Any] = {}
    if layout == "rosbag":
        topics = _bag_topics(path, bag_topics)
        listing = ", ".join(f"{name} ({msgtype})" for name, msgtype in topics.items()) or "none"
        if source.points_topic is not None and source.points_topic not in topics:
            raise InputError(f"{path}: points topic {source.points_topic!r} is not in the bag; topics: {listing}")
        gt_topic = source.gt_topic
        if gt_topic is not None and gt_topic not in topics:
            raise InputError(f"{path}: ground-truth topic {gt_topic!r} is not in the bag; topics: {listing}")
        if gt_topic is None and source.gt_file is None:
            gt_topic = GT_TOPIC_AUTO  # the reader takes the bag's only pose topic (error if several)
            if not any(msgtype in GROUND_TRUTH_TYPES for msgtype in topics.values()):
                if require_ground_truth:
                    raise InputError(f"{path}: no ground truth: the bag has no Odometry, PoseStamped or "
                                     f"PoseWithCovarianceStamped topic (topics: {listing}); pass --gt-file")
                gt_topic = None
        options = {"cloud_topic": source.points_topic, "gt_topic": gt_topic}
    elif source.points_topic is not None or source.gt_topic is not None:
        raise ConfigError(f"{path} is a {layout} folder: --points-topic and --gt-topic apply to bags only")
    if layout == "kitti" and source.sequence is not None:
        options["sequence"] = source.sequence
    try:
        seq = open_sequence(path, gt_file=source.gt_file, gt_format=source.gt_format,
                            out_of_range="drop" if source.drop_uncovered else "error", **options)
    except ValueError as error:
        message = str(error)
        if "outside the ground-truth time range" in message and not source.drop_uncovered:
            message += " (pass --drop-uncovered to replay only the covered scans)"
        raise InputError(message) from None
    except Exception as error:  # rosbags / storage errors of a corrupt file
        raise InputError(f"{path}: cannot read the input: {type(error).__name__}: {error}") from None
    if seq.gt_poses is None and require_ground_truth:
        seq.close()
        raise InputError(f"{path}: no ground truth for the {layout} input; pass --gt-file (TUM or KITTI)"
                         + (" or --gt-topic" if layout == "rosbag" else ""))
    return seq


def _bag_topics(path: Path, bag_topics) -> dict[str, str]:
    try:
        return bag_topics(path)
    except ValueError as error:
        raise InputError(str(error)) from None
    except Exception as error:  # a corrupt file: rosbags' own error types
        raise InputError(f"{path}: cannot open the bag (corrupt or truncated?): "
                         f"{type(error).__name__}: {error}") from None


def replay_settings(options: ReplayOptions, on_warning=None) -> NodeSettings:
    """The node's settings of a replay (its parameter file and overrides), judged as the
    node judges them (settings.load_settings; warnings to `on_warning`, None: dropped, for
    a caller that has already shown them)."""
    if options.init not in INIT_MODES:
        raise ConfigError(f"--init must be one of {INIT_MODES}, got {options.init!r}")
    return settings_from_parameter_file(options.params_files or None, options.overrides, strict=options.strict,
                                        on_warning=on_warning or (lambda message: None))


def prepare(options: ReplayOptions, settings: NodeSettings | None = None) -> tuple[NodeSettings, Estimators]:
    """The settings (`replay_settings` unless given) and estimators of a replay: the model
    loads here (ConfigError / ModelError)."""
    settings = settings or replay_settings(options)
    native_threads.configure(settings.odometry.library_threads)  # as the node: before the model
    return settings, build_estimators(settings, tuple(options.methods), options.model_named)


def check_input(path: Path, options: ReplayOptions) -> None:
    """The cheap checks of one input before anything loads: it exists and has a known
    layout (InputError)."""
    from dbicp_ros.readers import detect_layout

    try:
        detect_layout(Path(path), options.source.sequence)
    except ValueError as error:
        raise InputError(str(error)) from None


def run_replay(path: Path, options: ReplayOptions, prepared: tuple[NodeSettings, Estimators] | None = None,
               settings: NodeSettings | None = None, announce=None) -> ReplayRun:
    """Replay one input (see the module docstring): the input is opened and the scan range
    checked first, the model loaded after (`prepare`, unless `prepared`; then
    `announce(estimators)`, if given); KeyboardInterrupt ends it early with `interrupted`
    set."""
    started = time.perf_counter()
    from dbicp_ros.registration.deskew import check_azimuth_applies
    from dbicp_ros.sim.recording import recorded_scan_pattern

    settings = prepared[0] if prepared is not None else settings or replay_settings(options)
    path = Path(path)
    check_azimuth_applies(settings.deskew, recorded_scan_pattern(path), str(path))
    seq = open_input(path, options.source, options.require_ground_truth or options.init == "paper")
    odometry = None
    estimators = None
    try:
        indices = scan_indices(len(seq), options.start, options.end, options.stride)
        settings, estimators = prepared or prepare(options, settings)
        if announce is not None:
            announce(estimators)
        if options.init == "paper":
            stream = replay_paper(seq, settings, estimators, indices, options.inits, options.seed)
            total = len(indices)
        else:
            odometry = make_odometry(settings, estimators.odometry)
            stream = replay(seq, odometry, estimators, indices, settings.deskew)
            total = len(indices)
        records, interrupted = _collect(stream, total, options, path.name)
        drops = {} if odometry is None else {k: int(v) for k, v in odometry.drop_counts.items()}
        if options.init == "paper":  # K registrations per consecutive pair were attempted
            drops = {"registration_failed": max(0, (len(indices) - 1) * options.inits - len(records))}
        first_stamp = None
        if records:
            first_stamp = float(seq.stamps[records[0].reference_index])
        frame_id = seq.frame_id
        scan_truth = scan_ground_truth(seq, records)
    except ValueError as error:
        if isinstance(error, (ConfigError, InputError)):
            raise
        raise InputError(f"{path}: {error}") from None
    finally:
        if odometry is not None:
            odometry.close()  # the last scan's deferred normals, and the estimator's workers
        elif estimators is not None and prepared is None:
            estimators.close()
        seq.close()
    return ReplayRun(input=path, records=records, settings=settings, estimators=estimators, options=options,
                     identity=input_identity(path), scans=len(indices), first_stamp=first_stamp,
                     drop_counts=drops, interrupted=interrupted, run_time_s=time.perf_counter() - started,
                     frame_id=frame_id, scan_truth=scan_truth)


def scan_ground_truth(seq: ScanSequence, records: list[PairRecord]) -> dict | None:
    """The ReplayRun.scan_truth of the scans the records name (sorted positions in the
    sequence), None without records or ground truth."""
    if not records or seq.gt_poses is None:
        return None
    used = np.array(sorted({r.reference_index for r in records} | {r.index for r in records}), dtype=np.int64)
    return {"scan_index": used, "stamp": np.asarray(seq.stamps, float)[used],
            "T_world_sensor": np.asarray(seq.gt_poses, float)[used]}


def _collect(stream, total: int, options: ReplayOptions, name: str) -> tuple[list[PairRecord], bool]:
    from tqdm import tqdm

    records: list[PairRecord] = []
    bar = tqdm(total=total, unit="scan", desc=f"replay {name}", disable=not options.progress,
               dynamic_ncols=True)
    last_index = None
    try:
        for record in stream:
            if record is not None:
                records.append(record)
                if record.index != last_index:
                    bar.update(1)
                    last_index = record.index
            elif options.init != "paper":
                bar.update(1)
        return records, False
    except KeyboardInterrupt:
        return records, True
    finally:
        bar.close()


# ----------------------------------------------------------------------------- scoring

def stacked(records: list[PairRecord], methods: tuple[str, ...]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """xi (N, 6) and method -> covariances (N, 6, 6) of the records."""
    xi = np.stack([r.xi for r in records])
    return xi, {m: np.stack([r.covs[m] for r in records]) for m in methods}


def score(run: ReplayRun) -> tuple[dict, dict | None]:
    """The metrics.json document of a run and the shared trajectory data (or None)."""
    from dbicp_ros.evaluation.replay_metrics import (base_frame_covariances, failure_summary,
                                                      ground_truth_base_motions, method_rows, trajectory_rows)

    records = run.records
    if not records:
        raise InputError(f"{run.input}: no pair was registered"
                         + (" (interrupted)" if run.interrupted else f" (drops: {run.drop_counts})"))
    if not has_ground_truth(run):
        return _odometry_only(run)
    methods = run.estimators.methods
    xi, covs = stacked(records, methods)
    rows, fitted = method_rows(xi, covs)
    failure_covs = dict(covs)
    if fitted is not None:
        failure_covs["constant-fit"] = fitted
    failures = failure_summary(xi, failure_covs, [r.index for r in records], run.options.failure_threshold)
    trajectory = None
    if run.options.init == "constant-velocity":
        T_bs = run.settings.T_base_sensor
        stamps = np.array([run.first_stamp] + [r.stamp for r in records])
        covs_base = {m: base_frame_covariances(c, T_bs) for m, c in covs.items()}
        if fitted is not None:
            covs_base["constant-fit"] = base_frame_covariances(np.broadcast_to(fitted, (len(records), 6, 6)), T_bs)
        per_method, trajectory = trajectory_rows(
            stamps, [r.T_rel_base for r in records], ground_truth_base_motions([r.T_gt for r in records], T_bs),
            covs_base, order=run.settings.odometry.compounding_order)
        for method, row in per_method.items():
            rows[method]["trajectory"] = row
    else:
        for row in rows.values():
            row["trajectory"] = None
    document = dict(rows)
    document["failures"] = failures
    document["meta"] = {**meta(run, fitted), "ground_truth": True}
    return document, trajectory


def has_ground_truth(run: ReplayRun) -> bool:
    """Whether the run's records carry the ground truth of their pairs (an error xi)."""
    return bool(run.records) and all(r.xi is not None for r in run.records)


def estimated_trajectory(run: ReplayRun) -> dict:
    """{"stamps" (N + 1,) s, "estimate" (N + 1, 4, 4)}: base_link in odom from the first
    scan, chaining the motions the odometry compounded (constant-velocity mode)."""
    from dbicp_ros.evaluation.replay_metrics import chain

    stamps = np.array([run.first_stamp] + [r.stamp for r in run.records])
    return {"stamps": stamps, "estimate": chain([r.T_rel_base for r in run.records])}


def _odometry_only(run: ReplayRun) -> tuple[dict, dict]:
    """The metrics.json document of a replay without ground truth: meta with the
    trajectory's length and duration, no method rows (their errors need the ground truth)."""
    trajectory = estimated_trajectory(run)
    steps = np.diff(trajectory["estimate"][:, :3, 3], axis=0)
    document = {"meta": {**meta(run, None), "ground_truth": False,
                         "path_m": round(float(np.linalg.norm(steps, axis=1).sum()), 3),
                         "duration_s": round(float(trajectory["stamps"][-1] - trajectory["stamps"][0]), 3)}}
    return document, trajectory


def meta(run: ReplayRun, fitted: np.ndarray | None) -> dict:
    """The meta object of metrics.json."""
    from dbicp_ros.replay.outputs import epistemic_share_summary

    model = run.estimators.model_info
    return {
        "input": str(run.input),
        "input_identity": run.identity,
        "model": None if model is None else {"path": model["path"], "sha256": model["sha256"],
                                             "config": model["config"], "mc_samples": model["mc_samples"],
                                             "calibration": model["calibration"],
                                             "calibration_std_scale": model["calibration_std_scale"]},
        "model_sha256": None if model is None else model["sha256"],
        "odometry_covariance_source": run.estimators.odometry_source,
        "odometry_covariance_reason": run.estimators.odometry_source_reason,
        "methods": list(run.estimators.methods),
        "init": run.options.init,
        "inits": run.options.inits if run.options.init == "paper" else None,
        "scan_range": {"start": run.options.start, "end": run.options.end, "stride": run.options.stride},
        "scans": run.scans,
        "pairs": len(run.records),
        "dropped": run.drop_counts,
        "interrupted": run.interrupted,
        "constant_fit_std": None if fitted is None else np.sqrt(np.diag(fitted)).tolist(),
        "epistemic_share": epistemic_share_summary(run.records, run.settings.monitoring.epistemic_share_warn),
        "parameters": run.settings.to_parameters(),
        "params_files": [str(path) for path in run.options.params_files],
        "package_version": PACKAGE_VERSION,
        "run_time_s": round(run.run_time_s, 3),
        "scans_per_second": round(run.scans / run.run_time_s, 3) if run.run_time_s > 0 else None,
        "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


# ----------------------------------------------------------------------------- writing

OUTPUT_FILES = ("metrics.json", "per_pair.csv", "estimate.tum", "ground_truth.tum", "odometry.mcap", "pairs.npz",
                "report.md")
IMAGES = {"errors": "errors.png", "trajectory": "trajectory.png", "nees": "nees.png",
          "calibration": "calibration.png"}


GENERIC_FOLDER_NAMES = ("rosbag2", "kitti", "clouds", "velodyne")


def recording_label(path: Path) -> str:
    """How the report and its plots name a recording: its file or folder name, with the
    parent's name for a folder named only by a number or by its layout (KITTI's
    sequences/07, `dbicp sim`'s DIR/rosbag2)."""
    path = Path(path)
    name = path.name or str(path)
    if name.isdigit() or name in GENERIC_FOLDER_NAMES:
        parent = path.resolve().parent.name
        return f"{parent}/{name}" if parent else name
    return name


def write_replay_outputs(run: ReplayRun, out: Path) -> tuple[dict[str, Path], dict]:
    """Write the report folder `out` (created); returns (name -> path of what was written,
    the metrics.json document). Without ground truth: metrics.json (meta), per_pair.csv,
    estimate.tum, odometry.mcap, trajectory.png and report.md."""
    from dbicp_ros.evaluation import plots
    from dbicp_ros.evaluation.metrics import calibration_curve, mahalanobis_squared
    from dbicp_ros.evaluation.replay_report import report_markdown
    from dbicp_ros.replay.outputs import pairs_arrays, per_pair_csv, write_json, write_npz, write_text, write_tum

    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise InputError(f"--out {out}: cannot create the folder: {error}") from None
    document, trajectory = score(run)
    ground_truth = has_ground_truth(run)
    methods = run.estimators.methods
    written: dict[str, Path] = {}
    write_json(out / "metrics.json", document)
    written["metrics.json"] = out / "metrics.json"
    write_text(out / "per_pair.csv", per_pair_csv(run.records, methods))
    written["per_pair.csv"] = out / "per_pair.csv"
    if trajectory is not None:
        write_tum(out / "estimate.tum", trajectory["stamps"], trajectory["estimate"])
        written["estimate.tum"] = out / "estimate.tum"
        if "ground_truth" in trajectory:
            write_tum(out / "ground_truth.tum", trajectory["stamps"], trajectory["ground_truth"])
            written["ground_truth.tum"] = out / "ground_truth.tum"
        written["odometry.mcap"] = _write_mcap(run, out / "odometry.mcap")
        if run.scan_truth is not None:
            write_npz(out / "pairs.npz", pairs_arrays(run.records, methods, run.scan_truth, run.settings.T_base_sensor))
            written["pairs.npz"] = out / "pairs.npz"
    images: dict[str, str] = {}
    if run.options.plots:
        title = f"{recording_label(run.input)}, {len(run.records)} pairs"
        if trajectory is not None:
            cov_pose = np.concatenate([np.zeros((1, 6, 6)), np.stack([r.cov_odom_base for r in run.records])])
            plots.plot_trajectory(out / IMAGES["trajectory"], trajectory["estimate"], trajectory.get("ground_truth"),
                                  cov_pose, run.estimators.odometry_source, title=title)
            images["trajectory"] = IMAGES["trajectory"]
        if ground_truth:
            xi, covs = stacked(run.records, methods)
            index = np.array([r.index for r in run.records], dtype=float)
            if run.options.init == "paper":  # K records per pair: spread them over the pair's index
                index = index + np.array([r.guess for r in run.records]) / max(run.options.inits, 1)
            has_model = "model" in methods and run.records[0].cov_aleatoric is not None
            cov_aleatoric = np.stack([r.cov_aleatoric for r in run.records]) if has_model else None
            plots.plot_errors(out / IMAGES["errors"], index, xi, covs, cov_aleatoric, title=title)
            images["errors"] = IMAGES["errors"]
            nees = {m: mahalanobis_squared(xi, c) for m, c in covs.items()}
            plots.plot_nees(out / IMAGES["nees"], index, nees, title=title)
            images["nees"] = IMAGES["nees"]
            curves = {m: calibration_curve(xi, c) for m, c in covs.items()}
            plots.plot_calibration(out / IMAGES["calibration"], curves, title=title)
            images["calibration"] = IMAGES["calibration"]
        images = {key: images[key] for key in IMAGES if key in images}
        written.update({name: out / name for name in images.values()})
    write_text(out / "report.md", report_markdown(document, images, recording_label(run.input)))
    written["report.md"] = out / "report.md"
    return written, document


def _write_mcap(run: ReplayRun, path: Path) -> Path:
    """odometry.mcap of a constant-velocity run (ros/odometry_bag.py): the node's messages,
    the live topics, and the registered scans when publish_registered_scan is on (the input
    read again, one scan at a time)."""
    from dbicp_ros.ros.odometry_bag import write_odometry_mcap

    if not run.settings.live.publish_registered_scan:
        write_odometry_mcap(path, run.records, run.settings)
        return path
    seq = open_input(run.input, run.options.source, require_ground_truth=False)
    try:
        write_odometry_mcap(path, run.records, run.settings, scan_points=lambda index: seq[index].points)
    finally:
        seq.close()
    return path


def model_methods_available(methods: tuple[str, ...]) -> bool:
    """Whether any method needs the learned model."""
    return any(m in MODEL_METHODS for m in methods)
