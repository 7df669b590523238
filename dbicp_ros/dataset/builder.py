"""Build the ICP-error data set: registrations of consecutive scans from drawn initial guesses.

For every pair (i, i+s) of every source (s = `pair_stride`, default 1), with ground truth
`T_gt = inv(T_i) T_{i+s}` (maps the reading into the reference), the builder draws K initial
guesses (dataset.initial_guess), runs the project's ICP chain from each, and stores what the
network reads and learns (dataset.shards): the filtered pair, T_hat, T_gt, T_init,
xi = log(T_hat^-1 T_gt) = [rho; phi], the ICP diagnostics and the analytic covariances.
Shard s draws everything from `SeedSequence(seed, spawn_key=(s,))`, so its content depends
only on the settings; shards are written atomically and a build resumes where it stopped.
Optional deskewing follows the node's. Sampling, determinism, deskewing, stride and
skipped registrations: docs/architecture.md.
"""
from __future__ import annotations

import contextlib
import dataclasses
import logging
import multiprocessing
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

import dbicp_ros
from dbicp_ros import se3
from dbicp_ros.covariance.analytic import censi_covariance, hessian_covariance
from dbicp_ros.dataset import manifest as manifest_io
from dbicp_ros.dataset.initial_guess import PairMotion, strategy_from_dict
from dbicp_ros.dataset.shards import SHARD_FIELDS, shard_file_name, write_shard
from dbicp_ros.files import file_sha256, temporary_pattern
from dbicp_ros.dataset.sources import source_from_dict, source_scan_pattern
from dbicp_ros.errors import ConfigError, CovarianceInvalid, InputError, RegistrationFailed
from dbicp_ros.readers import relative_motion
from dbicp_ros.registration import ICPConfig, crop_and_sample, prepare_scan, register
from dbicp_ros.registration.deskew import DeskewSettings, check_azimuth_applies, deskewed_scan

LOGGER = logging.getLogger(__name__)

RESAMPLE_POLICIES = ("guess", "pair")
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass(frozen=True)
class BuildSettings:
    """Everything that determines the data set's content (manifest `settings`).

    icp_config:      ICP configuration of every registration.
    strategy:        initial-guess strategy (dataset.initial_guess).
    sources:         SequenceSource / SimulatedSource descriptions.
    guesses:         K, guesses per pair.
    pairs_per_shard: consecutive pairs per shard.
    resample:        "guess" (new sampling per registration) or "pair" (one per pair).
    seed:            base seed of every random draw.
    deskew:          DeskewSettings of the scans (module docstring) or None: not deskewed.
    pair_stride:     s, the pairs are (i, i+s) (module docstring); 1: consecutive scans.
    """

    icp_config: ICPConfig
    strategy: object
    sources: tuple
    guesses: int = 2
    pairs_per_shard: int = 64
    resample: str = "guess"
    seed: int = 0
    deskew: DeskewSettings | None = None
    pair_stride: int = 1

    def __post_init__(self) -> None:
        if not self.sources:
            raise ConfigError("a data set needs at least one source")
        for name in ("guesses", "pairs_per_shard", "pair_stride"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise ConfigError(f"{name} must be a positive integer, got {value}")
        if self.resample not in RESAMPLE_POLICIES:
            raise ConfigError(f"resample must be one of {RESAMPLE_POLICIES}, got {self.resample!r}")
        if int(self.seed) != self.seed or self.seed < 0:
            raise ConfigError(f"seed must be a non-negative integer, got {self.seed}")
        object.__setattr__(self, "sources", tuple(self.sources))
        if self.deskew is not None and not self.deskew.enabled:
            object.__setattr__(self, "deskew", None)
        if self.deskew is not None:
            for source in self.sources:
                check_azimuth_applies(self.deskew, source_scan_pattern(source), f"source {source.name}")

    def to_dict(self) -> dict:
        deskew = {} if self.deskew is None else {"deskew": dataclasses.asdict(self.deskew)}
        stride = {} if self.pair_stride == 1 else {"pair_stride": int(self.pair_stride)}  # none: stride 1
        return {**deskew, **stride,
            "icp_config": self.icp_config.to_dict(),
            "strategy": self.strategy.to_dict(),
            "guesses": int(self.guesses),
            "pairs_per_shard": int(self.pairs_per_shard),
            "resample": self.resample,
            "seed": int(self.seed),
            "seed_derivation": manifest_io.SEED_DERIVATION,
            "sources": [source.to_dict() for source in self.sources],
        }

    @classmethod
    def from_dict(cls, spec: dict) -> "BuildSettings":
        return cls(icp_config=ICPConfig.from_record(spec["icp_config"]),
                   strategy=strategy_from_dict(spec["strategy"]),
                   sources=tuple(source_from_dict(s) for s in spec["sources"]),
                   guesses=spec["guesses"], pairs_per_shard=spec["pairs_per_shard"],
                   resample=spec["resample"], seed=spec["seed"],
                   deskew=DeskewSettings(**spec["deskew"]) if spec.get("deskew") else None,
                   pair_stride=spec.get("pair_stride", 1))


@dataclass
class BuildReport:
    """What `build_dataset` did: the manifest written, shards built now and shards kept."""

    manifest: dict
    manifest_path: Path
    built: list[int]
    reused: list[int]

    @property
    def complete(self) -> bool:
        """True when every planned shard is built (always true for a job i/n's own shards)."""
        return len(self.manifest["shards"]) == len(self.job_plan)

    @property
    def job_plan(self) -> list[dict]:
        job = self.manifest["job"]
        return [e for e in self.manifest["plan"]["shards"] if e["index"] % job["count"] == job["index"]]


def plan_shards(num_pairs: list[int], guesses: int, pairs_per_shard: int) -> list[dict]:
    """The shard plan: per source, its pairs in chunks of pairs_per_shard, indexed globally.

    num_pairs[s] is the number of pairs of source s (len(seq) - pair_stride)."""
    plan = []
    for source_index, count in enumerate(num_pairs):
        for first in range(0, int(count), int(pairs_per_shard)):
            pairs = min(int(pairs_per_shard), int(count) - first)
            index = len(plan)
            plan.append({"index": index, "file": shard_file_name(index), "source_index": source_index,
                         "first_pair": first, "num_pairs": pairs,
                         "num_registrations": pairs * int(guesses)})
    return plan


def shard_rng(seed: int, shard_index: int) -> np.random.Generator:
    """The generator of shard `shard_index`: SeedSequence(seed, spawn_key=(shard_index,))."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(int(shard_index),)))


def pair_motion(seq, pair: int, stride: int = 1) -> PairMotion:
    """Ground truth of pair (pair, pair+stride), the previous pair's (pair-stride, pair; none
    for the first `stride` pairs) and the stamps' intervals."""
    stamps = seq.stamps
    dt = float(stamps[pair + stride] - stamps[pair])
    if pair < stride:
        return PairMotion(T_gt=relative_motion(seq, pair, pair + stride), dt=dt)
    return PairMotion(T_gt=relative_motion(seq, pair, pair + stride),
                      T_prev=relative_motion(seq, pair - stride, pair), dt=dt,
                      dt_prev=float(stamps[pair] - stamps[pair - stride]))


def scan_points(seq, scan, deskew: DeskewSettings | None) -> np.ndarray:
    """The points of `scan` (seq[scan.index]), deskewed under the ground-truth motion of the
    two scans before it (scans 0 and 1: of scans 0 and 1) when `deskew` is given (module
    docstring)."""
    if deskew is None:
        return scan.points
    j = scan.index
    first = max(j - 2, 0)
    T_prev = relative_motion(seq, first, first + 1)
    dt_prev = float(seq.stamps[first + 1] - seq.stamps[first])
    try:
        return deskewed_scan(deskew, scan.points, scan.stamp, scan.extra, T_prev, dt_prev)
    except InputError as error:
        raise InputError(f"{seq.name}: scan {j}: {error}") from None


def prepare_pair(reference_full: np.ndarray, reading_full: np.ndarray, config: ICPConfig,
                 sampling_seed: int) -> tuple:
    """(reference PreparedScan, reading SampledScan) of scan i (N,3) and scan i+1 (N',3),
    sensor frames, sampled with default_rng(sampling_seed): the reference first, then the
    reading (the node's chain: a reading registers with all its samples)."""
    rng = np.random.default_rng(int(sampling_seed))
    return prepare_scan(reference_full, config, rng), crop_and_sample(reading_full, config, rng)


def _registration_record(reference, reading, T_init, T_gt, config, censi_noise_std) -> dict:
    """ICP of the prepared pair from T_init and the stored fields of the registration."""
    result = register(reading, reference, T_init, config)
    for name in ("reading_points", "reference_points"):
        count = len(getattr(result, name))
        if count != config.num_samples:
            raise InputError(f"{name} holds {count} points, the data set needs exactly "
                             f"num_samples = {config.num_samples}")
    return {
        "reading_points": np.asarray(result.reading_points, dtype=np.float32),
        "reference_points": np.asarray(result.reference_points, dtype=np.float32),
        "T_hat": np.asarray(result.T_hat, dtype=np.float64),
        "T_gt": np.asarray(T_gt, dtype=np.float64),
        "T_init": np.asarray(T_init, dtype=np.float64),
        "xi": se3.xi_error(result.T_hat, T_gt),
        "fitness": float(result.fitness),
        "inlier_rmse": float(result.inlier_rmse),
        "num_iterations": int(result.num_iterations),
        "converged": bool(result.converged),
        "cov_hessian": hessian_covariance(result),
        "cov_censi": censi_covariance(result, censi_noise_std),
    }


# -- one shard (runs in a worker process or in the caller) ----------------------------------

_OPEN_SOURCES: dict[str, object] = {}
_PROGRESS_QUEUE = None


def _open_source(source) -> object:
    """The opened sequence of a source, cached per process (one at a time)."""
    key = repr(source.to_dict())
    if key not in _OPEN_SOURCES:
        _OPEN_SOURCES.clear()
        _OPEN_SOURCES[key] = source.open()
    return _OPEN_SOURCES[key]


def build_shard(settings: BuildSettings, entry: dict, output: str | os.PathLike,
                on_registration: Callable[[], None] | None = None) -> dict:
    """Build shard `entry` (a plan entry) into `output`; returns the entry with its sha256,
    the number of registrations stored and the skipped ones."""
    source = settings.sources[entry["source_index"]]
    seq = _open_source(source)
    config = settings.icp_config
    censi_noise_std = config.sensor_noise_std if source.censi_noise_std is None else source.censi_noise_std
    K = int(settings.guesses)
    rng = shard_rng(settings.seed, entry["index"])
    records: list[dict] = []
    skipped: list[dict] = []
    stride = int(settings.pair_stride)
    next_scan = None
    for pair in range(entry["first_pair"], entry["first_pair"] + entry["num_pairs"]):
        motion = pair_motion(seq, pair, stride)
        draw = settings.strategy.sample(motion, K, rng)
        if settings.resample == "guess":
            seeds = rng.integers(0, np.iinfo(np.uint64).max, size=K, dtype=np.uint64, endpoint=True)
        else:
            seeds = np.repeat(rng.integers(0, np.iinfo(np.uint64).max, dtype=np.uint64, endpoint=True), K)
        reference_scan = next_scan if next_scan is not None and next_scan.index == pair else seq[pair]
        reading_scan = seq[pair + stride]
        next_scan = reading_scan
        reference_points = scan_points(seq, reference_scan, settings.deskew)
        reading_points = scan_points(seq, reading_scan, settings.deskew)
        prepared = None
        for k in range(K):
            label = {"source_index": entry["source_index"], "pair_index": pair, "guess_index": k,
                     "environment": source.environment, "guess_strategy": draw.strategy[k],
                     "sampling_seed": seeds[k], "stamp_reference": reference_scan.stamp,
                     "stamp_reading": reading_scan.stamp}
            try:
                if settings.resample == "guess" or prepared is None:
                    prepared = prepare_pair(reference_points, reading_points, config, int(seeds[k]))
                record = _registration_record(*prepared, draw.T_init[k], motion.T_gt, config,
                                              censi_noise_std)
                records.append({**record, **label})
            except (RegistrationFailed, CovarianceInvalid, InputError) as error:  # an unusable pair; bugs surface
                skipped.append({"pair_index": pair, "guess_index": k, "reason": str(error)})
                LOGGER.warning("%s pair %d guess %d skipped: %s", source.name, pair, k, error)
            if on_registration is not None:
                on_registration()
    digest = write_shard(Path(output) / entry["file"], _stack(records, config.num_samples))
    return {**entry, "num_registrations": len(records), "sha256": digest, "skipped": skipped}


def _stack(records: list[dict], num_samples: int) -> dict[str, np.ndarray]:
    arrays = {}
    for name, (dtype, trailing) in SHARD_FIELDS.items():
        shape = tuple(num_samples if size == "M" else size for size in trailing)
        if records:
            values = [record[name] for record in records]
            arrays[name] = np.array(values, dtype=str) if dtype == "unicode" else np.stack(
                [np.asarray(v, dtype=dtype) for v in values])
        else:
            arrays[name] = np.zeros((0,) + shape, dtype=str if dtype == "unicode" else dtype)
    return arrays


def _worker_init(queue) -> None:
    global _PROGRESS_QUEUE
    _PROGRESS_QUEUE = queue


def _worker_build(task: tuple[dict, dict, str]) -> dict:
    settings_dict, entry, output = task
    queue = _PROGRESS_QUEUE
    return build_shard(BuildSettings.from_dict(settings_dict), entry, output,
                       on_registration=(lambda: queue.put(1)) if queue is not None else None)


# -- the whole build -------------------------------------------------------------------------

def build_dataset(output: str | os.PathLike, settings: BuildSettings, *, workers: int = 1,
                  job: tuple[int, int] = (0, 1), progress: bool = True,
                  overwrite: bool = False) -> BuildReport:
    """Build (or resume) the data set in folder `output`.

    workers: processes building shards in parallel ('spawn' context; 1 builds in this
        process). job: (i, n) builds only the shards with index % n == i and writes
        manifest-i-of-n.json (merge the parts with merge_dataset); (0, 1) writes
        manifest.json. overwrite: start afresh when the folder holds a data set with other
        settings (else ValueError).
    """
    if int(workers) != workers or workers < 1:
        raise ConfigError(f"workers must be a positive integer, got {workers}")
    job_index, job_count = int(job[0]), int(job[1])
    if job_count < 1 or not 0 <= job_index < job_count:
        raise ConfigError(f"job must be (i, n) with 0 <= i < n, got {job}")
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    settings_dict = settings.to_dict()
    stride = int(settings.pair_stride)
    num_pairs = [len(source.open()) - stride for source in settings.sources]
    for source, count in zip(settings.sources, num_pairs):
        if count < 1:
            raise InputError(f"source {source.name} has fewer than {stride + 1} scans (pair stride {stride})")
    plan = plan_shards(num_pairs, settings.guesses, settings.pairs_per_shard)
    manifest_path = output / manifest_io.manifest_name(job_index, job_count)
    manifest = _resume_or_new(manifest_path, settings_dict, plan, job_index, job_count, overwrite)
    _OPEN_SOURCES.clear()

    mine = [entry for entry in plan if entry["index"] % job_count == job_index]
    known = {entry["index"]: entry for entry in manifest["shards"]}
    reused, todo = [], []
    for entry in mine:
        path = output / entry["file"]
        for stale in output.glob(temporary_pattern(entry["file"])):  # left by a killed worker of this job
            stale.unlink()
        recorded = known.get(entry["index"])
        if recorded is not None and path.is_file() and file_sha256(path) == recorded["sha256"]:
            reused.append(entry["index"])
        else:
            todo.append(entry)
    manifest_io.save_manifest(manifest, manifest_path)

    total = sum(entry["num_registrations"] for entry in todo)
    bar = _progress_bar(total, progress, f"dataset {output.name}")
    built: list[int] = []

    def finished(entry: dict) -> None:
        manifest_io.record_shard(manifest, entry)
        manifest_io.save_manifest(manifest, manifest_path)
        built.append(entry["index"])

    try:
        if workers == 1 or len(todo) <= 1:
            for entry in todo:
                finished(build_shard(settings, entry, output, on_registration=lambda: bar.update(1)))
        else:
            _build_parallel(todo, settings_dict, output, int(workers), bar, finished)
    finally:
        bar.close()
        _OPEN_SOURCES.clear()
    return BuildReport(manifest=manifest, manifest_path=manifest_path, built=sorted(built),
                       reused=reused)


def _resume_or_new(manifest_path: Path, settings_dict: dict, plan: list[dict], job_index: int,
                   job_count: int, overwrite: bool) -> dict:
    if manifest_path.is_file() and not overwrite:
        manifest = manifest_io.load_manifest(manifest_path)
        differing = manifest_io.settings_mismatch(manifest["settings"], settings_dict)
        if differing or manifest["plan"]["shards"] != plan:
            what = ", ".join(differing) if differing else "the shard plan (source lengths)"
            raise ConfigError(f"{manifest_path} describes a data set built with other settings "
                             f"({what}); use another output folder or overwrite=True (--overwrite)")
        return manifest
    return manifest_io.new_manifest(settings_dict, plan, dbicp_ros.__version__, job_index, job_count)


def _build_parallel(todo, settings_dict, output, workers, bar, finished) -> None:
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()

    def drain() -> None:
        while queue.get() is not None:
            bar.update(1)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    tasks = [(settings_dict, entry, str(output)) for entry in todo]
    try:
        with _single_threaded_children(), context.Pool(min(workers, len(todo)), initializer=_worker_init,
                                                       initargs=(queue,)) as pool:
            for entry in pool.imap_unordered(_worker_build, tasks):
                finished(entry)
    finally:
        queue.put(None)
        reader.join(timeout=5.0)


@contextlib.contextmanager
def _single_threaded_children():
    """Spawned workers inherit OMP/BLAS thread limits of 1 (unless the user set them), so N
    workers use N cores instead of N times every core."""
    previous = {name: os.environ.get(name) for name in _THREAD_VARIABLES}
    for name in _THREAD_VARIABLES:
        os.environ.setdefault(name, "1")
    try:
        yield
    finally:
        for name, value in previous.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def _progress_bar(total: int, enabled: bool, description: str):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, unit="reg", desc=description, dynamic_ncols=True)


def merge_dataset(output: str | os.PathLike, parts: list[str | os.PathLike] | None = None,
                  verify: bool = True) -> dict:
    """Merge the manifests of a split build (`--shard i/n` jobs) into output/manifest.json.

    parts: manifest files (default: every manifest-i-of-n.json in `output`). verify: check
    that each shard file is in `output` with the recorded sha256 (ValueError listing the
    ones that are not). Returns the merged manifest."""
    output = Path(output)
    paths = [Path(p) for p in parts] if parts else manifest_io.part_manifests(output)
    if not paths:
        raise InputError(f"{output}: no manifest-i-of-n.json files to merge")
    merged = manifest_io.merge_manifests([manifest_io.load_manifest(p) for p in paths],
                                         dbicp_ros.__version__)
    if verify:
        bad = [entry["file"] for entry in merged["shards"]
               if not (output / entry["file"]).is_file()
               or file_sha256(output / entry["file"]) != entry["sha256"]]
        if bad:
            raise InputError(f"{output}: {len(bad)} shard files are missing or differ from their "
                             f"manifest checksums: {', '.join(bad[:10])}")
    manifest_io.save_manifest(merged, output / manifest_io.MANIFEST_NAME)
    return merged
