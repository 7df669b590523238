"""The training loop of the covariance network: Gaussian NLL with the LDL covariance,
AdamW, validation with MC dropout each epoch, checkpoints, exact resume, time budget,
fine-tuning and multi-process DistributedDataParallel.

The loss is the NLL of the scaled target `xi / xi_scale` under the network's single-pass
mean and covariance (`gaussian_nll_ldl`); logged NLLs are in physical units (metres,
radians). Each epoch ends with MC-dropout validation scored by `evaluation.metrics`; the
best checkpoint has the lowest validation NLL. Checkpoints hold every generator state, so a
resumed run takes exactly the steps an uninterrupted one takes; only rank 0 writes. Loss,
validation, determinism and the distributed scheme: docs/architecture.md.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

import dbicp_ros
from dbicp_ros.dataset import load_dataset
from dbicp_ros.errors import ConfigError
from dbicp_ros.evaluation.metrics import evaluate
from dbicp_ros.model import (DROPOUT_MASKS, INPUT_ALIGNMENTS, STAGES, NetworkConfig, build_model, gaussian_nll_ldl,
                             network_config, network_from_weights, widen_for_motion)
from dbicp_ros.model.network import MOTION_WEIGHTS
from dbicp_ros.training import distributed as dist_utils
from dbicp_ros.training import runlog
from dbicp_ros.files import utc_now
from dbicp_ros.model.loader import LoadedNetwork, load_network
from dbicp_ros.model.checkpoint import BEST_NAME, LAST_NAME, load_checkpoint, save_checkpoint
from dbicp_ros.training.data import (PairDataset, check_same_icp_config, collate_pairs, dataset_reference,
                                     evenly_spaced, open_datasets, pair_fields)
from dbicp_ros.training.distributed import SINGLE, DistContext
from dbicp_ros.training.predict import covariance_parts_summary, mc_predictions
from dbicp_ros.training.progress import progress_bar

BEST_METRICS = ("nll", "nll_mean_corrected")
STATE_FINISHED = "finished"
STATE_STOPPED = "stopped"
DEVICES = ("cpu", "cuda", "auto")


@dataclass(frozen=True)
class TrainSettings:
    """Settings of a training run (the `dbicp train` options).

    data, val:      training data set folders and the validation data set folder.
    out:            run folder (checkpoints, metrics.jsonl, loss_curve.png, summary.json).
    config:         network config name ('realtime', 'paper') or a NetworkConfig JSON file;
                    None: 'realtime', or the parent's config when fine-tuning.
    epochs:         epochs to train in total (may be raised on --resume to train longer).
    batch_size:     registrations per step and process.
    lr, lr_decay:   AdamW learning rate, multiplied by lr_decay after every epoch.
    weight_decay:   AdamW decoupled weight decay.
    dropout:        dropout probability replacing the config's (None: keep it).
    dropout_start:  first stochastic stage (a name in STAGES) replacing the config's (None:
                    keep it); dropout carries no weights, so a fine-tuning may move it.
    dropout_masks:  'element' or 'channel' replacing the config's (None: keep it); see
                    NetworkConfig.dropout_masks.
    input_alignment: 'estimate' or 'initial_guess' replacing the config's (None: keep
                    it): the transform the pair is read through, each registration's
                    T_hat or T_init (NetworkConfig.input_alignment).
    head_reads_motion: give the network the motion input (NetworkConfig.head_reads_motion);
                    a parent without it is widened with zero weights for it
                    (network.widen_for_motion), so the run starts from what the parent
                    computes. False: keep the config's (a parent's motion input stays).
    motion_lr_factor: the motion weights' learning rate over `lr` (they start at zero
                    while the rest starts trained; 1: the same rate).
    grad_clip:      clip the gradient norm to this (0: no clipping).
    seed:           seed of the initial weights, the epoch orders and the dropout masks.
    init_from:      checkpoint or exported model whose weights start the run (fine-tuning).
    resume:         continue the run in `out` from last.pt (a fresh start if there is none).
    max_minutes:    stop cleanly (checkpoint first) once this much wall time has passed.
    checkpoint_minutes: write last.pt this often within an epoch.
    val_mc_samples: N of the MC-dropout validation.
    val_max_pairs:  validate on this many evenly spaced pairs (None: all).
    exclude_environments: environment labels whose training registrations are left out.
    best_metric:    'nll' (combined covariance, zero mean) or 'nll_mean_corrected'.
    device:         'cpu', 'cuda' or 'auto'; backend: torch.distributed backend.
    threads:        torch threads per process (None: cores / local processes).
    progress, log_every: progress bars; a step record in metrics.jsonl every log_every steps.
    """

    data: tuple
    val: str
    out: str
    config: str | None = None
    epochs: int = 30
    batch_size: int = 8
    lr: float = 1e-3
    lr_decay: float = 1.0
    weight_decay: float = 0.0
    dropout: float | None = None
    dropout_start: str | None = None
    dropout_masks: str | None = None
    input_alignment: str | None = None
    head_reads_motion: bool = False
    motion_lr_factor: float = 1.0
    grad_clip: float = 10.0
    seed: int = 0
    init_from: str | None = None
    resume: bool = False
    max_minutes: float | None = None
    checkpoint_minutes: float = 10.0
    val_mc_samples: int = 8
    val_max_pairs: int | None = None
    best_metric: str = "nll"
    device: str = "cpu"
    backend: str = "auto"
    threads: int | None = None
    progress: bool = True
    log_every: int = 20
    exclude_environments: tuple = ()

    # Settings a --resume must not change (the rest may: epochs, budget, device, logging).
    # The data sets themselves are compared by content (shard sha256), not by folder, so a
    # run resumes on a rebuilt copy of its data elsewhere.
    FIXED_ON_RESUME = ("batch_size", "lr", "lr_decay", "weight_decay", "dropout", "dropout_start", "dropout_masks",
                       "input_alignment", "head_reads_motion", "motion_lr_factor", "grad_clip", "seed", "init_from",
                       "val_mc_samples", "val_max_pairs", "best_metric", "exclude_environments")

    def __post_init__(self) -> None:
        data = (self.data,) if isinstance(self.data, (str, os.PathLike)) else tuple(self.data)
        if not data:
            raise ConfigError("give at least one training data set (--data DIR)")
        object.__setattr__(self, "data", tuple(str(Path(p).resolve()) for p in data))
        object.__setattr__(self, "val", str(Path(self.val).resolve()))
        object.__setattr__(self, "exclude_environments", tuple(sorted(map(str, self.exclude_environments))))
        object.__setattr__(self, "out", str(Path(self.out).resolve()))
        if self.init_from is not None:
            object.__setattr__(self, "init_from", str(Path(self.init_from).resolve()))
        _positive_int(self, "epochs")
        _positive_int(self, "batch_size")
        _positive_int(self, "val_mc_samples")
        _positive_int(self, "log_every")
        if self.val_max_pairs is not None:
            _positive_int(self, "val_max_pairs")
        if self.threads is not None:
            _positive_int(self, "threads")
        if int(self.seed) != self.seed or self.seed < 0:
            raise ConfigError(f"seed must be a non-negative integer, got {self.seed}")
        for name in ("lr", "lr_decay", "checkpoint_minutes", "motion_lr_factor"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"{name} must be a positive number, got {value}")
        for name in ("weight_decay", "grad_clip"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"{name} must be a non-negative number, got {value}")
        if self.dropout is not None and not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.dropout_start is not None and self.dropout_start not in STAGES:
            raise ConfigError(f"dropout_start must be one of {', '.join(STAGES)}, got {self.dropout_start!r}")
        if self.dropout_masks is not None and self.dropout_masks not in DROPOUT_MASKS:
            raise ConfigError(f"dropout_masks must be one of {', '.join(DROPOUT_MASKS)}, got {self.dropout_masks!r}")
        if self.input_alignment is not None and self.input_alignment not in INPUT_ALIGNMENTS:
            raise ConfigError(f"input_alignment must be one of {', '.join(INPUT_ALIGNMENTS)}, "
                              f"got {self.input_alignment!r}")
        if self.max_minutes is not None and not self.max_minutes >= 0.0:
            raise ConfigError(f"max_minutes must be >= 0, got {self.max_minutes}")
        if self.best_metric not in BEST_METRICS:
            raise ConfigError(f"best_metric must be one of {BEST_METRICS}, got {self.best_metric!r}")
        if self.device not in DEVICES:
            raise ConfigError(f"device must be one of {DEVICES}, got {self.device!r}")
        if self.backend not in dist_utils.BACKENDS:
            raise ConfigError(f"backend must be one of {dist_utils.BACKENDS}, got {self.backend!r}")

    def fixed(self) -> dict:
        return {name: getattr(self, name) for name in self.FIXED_ON_RESUME}

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def _positive_int(settings, name: str) -> None:
    value = getattr(settings, name)
    if isinstance(value, bool) or int(value) != value or value < 1:
        raise ConfigError(f"{name} must be a positive integer, got {value!r}")
    object.__setattr__(settings, name, int(value))


# -- preparation (also run by the parent before spawning, so bad arguments fail early) -----

@dataclass
class RunPlan:
    """What a run starts from: the network config, the checkpoint to resume (or None) and
    the parent network of a fine-tuning (or None)."""

    network_config: NetworkConfig
    resume_state: dict | None
    parent: LoadedNetwork | None
    icp_config: dict = field(default_factory=dict)


def resolve_config(spec: str | None) -> NetworkConfig:
    """A NetworkConfig from a shipped name or a JSON file of NetworkConfig.to_dict()."""
    if spec is None:
        return network_config("realtime")
    from dbicp_ros.model import CONFIGS

    if spec in CONFIGS:
        return network_config(spec)
    path = Path(spec)
    if path.suffix != ".json" or not path.is_file():
        raise ConfigError(f"--config must be one of {sorted(CONFIGS)} or a NetworkConfig .json file, "
                         f"got {spec!r}")
    try:
        return NetworkConfig.from_dict(json.loads(path.read_text()))
    except (json.JSONDecodeError, KeyError, TypeError) as error:
        raise ConfigError(f"{path}: not a NetworkConfig JSON file ({error})") from None


# NetworkConfig fields that hold no weights: a fine-tuning may start from a network that
# differs in them.
WEIGHTLESS_FIELDS = ("dropout_p", "dropout_start", "dropout_masks", "input_alignment",
                     "calibration_std_scale", "calibration_std_scale_mean_corrected")


def _with_overrides(config: NetworkConfig, settings: "TrainSettings") -> NetworkConfig:
    """`config` with the dropout probability, start stage and masks, the input alignment
    and the motion input the settings override."""
    if settings.head_reads_motion:
        config = config.replace(head_reads_motion=True)
    if settings.dropout is not None:
        config = config.replace(dropout_p=settings.dropout)
    if settings.dropout_start is not None:
        config = config.replace(dropout_start=settings.dropout_start)
    if settings.dropout_masks is not None:
        config = config.replace(dropout_masks=settings.dropout_masks)
    if settings.input_alignment is not None:
        config = config.replace(input_alignment=settings.input_alignment)
    return config


def _without(config: dict, *keys: str) -> dict:
    return {key: value for key, value in json.loads(json.dumps(config)).items() if key not in keys}


def _shard_hashes(training_data: dict) -> dict:
    """The shard sha256 lists of a run's training and validation data (its content)."""
    return {"train": [[shard["sha256"] for shard in ref["shards"]] for ref in training_data["train"]],
            "val": [shard["sha256"] for shard in training_data["val"]["shards"]]}


def prepare_run(settings: TrainSettings, world_size: int = 1) -> RunPlan:
    """Check the settings against the data, the run folder and --init-from / --resume;
    ValueError or FileNotFoundError naming the problem."""
    train_sets = open_datasets(settings.data)
    val_set = load_dataset(settings.val)
    icp_config = check_same_icp_config(train_sets + [val_set])
    run_dir = Path(settings.out)
    last = run_dir / LAST_NAME
    if last.is_file() and not settings.resume:
        raise ConfigError(f"{run_dir} already holds a run ({LAST_NAME}); pass --resume to continue "
                         "it or choose another --out")
    if settings.resume and last.is_file():
        state = load_checkpoint(last)
        saved = state["settings"]
        defaults = {f.name: f.default for f in dataclasses.fields(TrainSettings)}
        differing = sorted(  # a setting older runs did not record counts as its default
            key for key, value in settings.fixed().items()
            if json.loads(json.dumps(value)) != json.loads(json.dumps(saved.get(key, defaults[key]))))
        if _shard_hashes(state["training_data"]) != _shard_hashes(
                {"train": [dataset_reference(d) for d in train_sets], "val": dataset_reference(val_set)}):
            differing.append("data or val (shard contents)")
        if differing:
            raise ConfigError(f"--resume: {', '.join(differing)} differ from the run in {run_dir} "
                             f"(saved: {', '.join(f'{k}={saved.get(k)!r}' for k in differing)})")
        config = NetworkConfig.from_dict(state["network_config"])
        if settings.config is not None:
            wanted = resolve_config(settings.config)
            wanted = _with_overrides(wanted, settings)
            if wanted.to_dict() != config.to_dict():
                raise ConfigError(f"--resume: --config {settings.config} is not the network of the run "
                                 f"in {run_dir} ({config.name})")
        if state["world_size"] != world_size:
            raise ConfigError(f"--resume: the run in {run_dir} trained with {state['world_size']} "
                             f"processes; resume it with the same number (got {world_size})")
        return RunPlan(network_config=config, resume_state=state, parent=None, icp_config=icp_config)
    parent = None
    if settings.init_from is not None:
        parent = load_network(settings.init_from, eager=True)
        # A calibration belongs to one set of weights: fine-tuning starts uncalibrated
        # (`dbicp export --calibrate-on` fits the new one).
        config = NetworkConfig.from_dict(parent.network_config).replace(
            calibration_std_scale=(1.0,) * 6, calibration_std_scale_mean_corrected=(1.0,) * 6)
        if settings.config is not None:
            wanted = resolve_config(settings.config)
            if _without(wanted.to_dict(), *WEIGHTLESS_FIELDS) != _without(config.to_dict(), *WEIGHTLESS_FIELDS):
                raise ConfigError(f"--config {settings.config} is not the network of --init-from "
                                 f"{settings.init_from} ({config.name}); omit --config when fine-tuning")
    else:
        config = resolve_config(settings.config)
    config = _with_overrides(config, settings)
    return RunPlan(network_config=config, resume_state=None, parent=parent, icp_config=icp_config)


# -- the network's differentiable pass as a module forward (for DDP) ------------------------

def parameter_groups(model: nn.Module, motion_lr_factor: float) -> list:
    """The optimizer's parameter groups: the motion weights (MOTION_WEIGHTS, when the
    network has them) with lr_factor `motion_lr_factor`, every other parameter with 1."""
    named = dict(model.named_parameters())
    motion = [named.pop(MOTION_WEIGHTS)] if MOTION_WEIGHTS in named else []
    groups = [{"params": list(named.values()), "lr_factor": 1.0}]
    if motion:
        groups.append({"params": motion, "lr_factor": float(motion_lr_factor)})
    return groups


class ScaledForward(nn.Module):
    """`forward` = CovarianceNet.predict_scaled: DistributedDataParallel synchronises the
    gradients of what runs through `forward`, so training calls the network through this."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, reading_points, reference_points, T_hat):
        return self.net.predict_scaled(reading_points, reference_points, T_hat)


def rank_seed(seed: int, rank: int) -> int:
    """Seed of rank `rank`'s dropout generator."""
    return int(np.random.SeedSequence([int(seed), int(rank)]).generate_state(1, dtype=np.uint64)[0] >> 1)


def state_digest(module: nn.Module) -> str:
    """sha256 over a module's parameters and buffers (names and bytes, sorted by name)."""
    digest = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def _resolve_device(choice: str, context: DistContext) -> torch.device:
    if choice == "auto":
        choice = "cuda" if torch.cuda.is_available() else "cpu"
    if choice == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError("--device cuda: CUDA is not available here")
        device = torch.device("cuda", context.local_rank % torch.cuda.device_count())
        torch.cuda.set_device(device)
        return device
    return torch.device("cpu")


# -- the run ------------------------------------------------------------------------------

def train(settings: TrainSettings, context: DistContext = SINGLE, backend: str | None = None) -> dict:
    """Run (or continue) the training described by `settings` in this process as rank
    `context.rank` of `context.world_size`; returns the session summary (also written to
    RUN_DIR/summary.json): state "finished" or "stopped" (time budget), epochs, steps,
    best validation, elapsed time, per-rank state digests."""
    clock = time.monotonic()
    device = _resolve_device(settings.device, context)
    if context.distributed:
        dist_utils.init_process_group(
            context, dist_utils.resolve_backend(backend or settings.backend, device))
    try:
        return _Run(settings, context, device, clock).run()
    finally:
        if context.distributed:
            dist_utils.shutdown()


def local_processes(context: DistContext) -> int:
    if "LOCAL_WORLD_SIZE" in os.environ:
        return max(1, int(os.environ["LOCAL_WORLD_SIZE"]))
    return context.world_size


class _Run:
    """One session of a run on one rank (see the module docstring)."""

    def __init__(self, settings: TrainSettings, context: DistContext, device: torch.device, clock: float):
        self.settings = settings
        self.context = context
        self.device = device
        self.clock = clock
        self.run_dir = Path(settings.out)
        self.main = context.is_main
        threads = settings.threads or max(1, (os.cpu_count() or 1) // local_processes(context))
        torch.set_num_threads(threads)

    # ---------------------------------------------------------------- set-up
    def _setup(self) -> None:
        settings, context = self.settings, self.context
        plan = prepare_run(settings, context.world_size)
        self.plan = plan
        train_sets = open_datasets(settings.data)
        val_set = load_dataset(settings.val)
        self.training_data = {"train": [dataset_reference(d) for d in train_sets],
                              "val": dataset_reference(val_set)}
        self.strategy = train_sets[0].settings["strategy"]
        alignment = plan.network_config.input_alignment
        self.train_data = PairDataset(train_sets, settings.exclude_environments, alignment)
        self.training_data["excluded_environments"] = list(settings.exclude_environments)
        rows = evenly_spaced(len(val_set), settings.val_max_pairs)
        fields = pair_fields(alignment)
        arrays = val_set.arrays(fields)
        self.val = {name: arrays[name][rows] for name in fields}
        self.val["T_input"] = self.val.pop(INPUT_ALIGNMENTS[alignment])

        torch.manual_seed(settings.seed)  # identical initial weights on every rank
        state = plan.resume_state
        if state is not None:
            self.model = network_from_weights(plan.network_config, state["model_state"])
            self.parent_model = state["parent_model"]
        elif plan.parent is not None:
            parent_state = plan.parent.model.state_dict()
            if plan.network_config.head_reads_motion and not plan.parent.network_config.get("head_reads_motion"):
                parent_state = widen_for_motion(parent_state, plan.network_config)
            self.model = network_from_weights(plan.network_config, parent_state)
            self.parent_model = plan.parent.describe()
        else:
            self.model = build_model(plan.network_config)
            self.parent_model = None
        self.model.to(self.device)
        self.log_scale = float(torch.log(self.model.xi_scale.double()).sum())
        forward = ScaledForward(self.model)
        if context.distributed:
            device_ids = [self.device.index] if self.device.type == "cuda" else None
            forward = nn.parallel.DistributedDataParallel(forward, device_ids=device_ids)
        self.forward = forward
        self.optimizer = torch.optim.AdamW(parameter_groups(self.model, settings.motion_lr_factor),
                                           lr=settings.lr, weight_decay=settings.weight_decay)
        self.sampler = torch.utils.data.DistributedSampler(
            self.train_data, num_replicas=context.world_size, rank=context.rank, shuffle=True,
            seed=settings.seed, drop_last=False)
        self.batches_per_epoch = math.ceil(len(self.sampler) / settings.batch_size)

        if state is not None:
            self.optimizer.load_state_dict(state["optimizer_state"])
            self.epoch = int(state["epoch"])
            self.batch_in_epoch = int(state["batch_in_epoch"])
            self.global_step = int(state["global_step"])
            self.best = dict(state["best"])
            self.history = list(state["history"])
            self.elapsed_before = float(state["elapsed_seconds"])
            self.sessions = int(state["sessions"]) + 1
            mine = state["rank_states"][context.rank]
            torch.set_rng_state(mine["torch_rng"])
            if self.device.type == "cuda" and mine.get("cuda_rng") is not None:
                torch.cuda.set_rng_state(mine["cuda_rng"], self.device)
            self.loss_sum, self.loss_count = float(mine["loss_sum"]), float(mine["loss_count"])
        else:
            self.epoch = self.batch_in_epoch = self.global_step = 0
            self.best = {"metric": settings.best_metric, "value": math.inf, "epoch": None}
            self.history = []
            self.elapsed_before = 0.0
            self.sessions = 1
            torch.manual_seed(rank_seed(settings.seed, context.rank))
            self.loss_sum = self.loss_count = 0.0

        if self.main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            if state is not None:
                runlog.truncate_records(self.run_dir, self.global_step)
            else:
                (self.run_dir / runlog.METRICS_NAME).unlink(missing_ok=True)
            runlog.append_record(self.run_dir, {
                "type": "session", "event": "start", "session": self.sessions,
                "global_step": self.global_step, "epoch": self.epoch,
                "batch_in_epoch": self.batch_in_epoch, "world_size": context.world_size,
                "device": str(self.device), "threads": torch.get_num_threads(),
                "num_train": len(self.train_data), "num_val": len(self.val["xi"]),
                "network_config": plan.network_config.name, "parent_model": self.parent_model,
                "utc": utc_now()})
        dist_utils.barrier(context)

    # ---------------------------------------------------------------- helpers
    def _elapsed(self) -> float:
        return time.monotonic() - self.clock

    def _over_budget(self) -> bool:
        limit = self.settings.max_minutes
        return limit is not None and self._elapsed() >= 60.0 * limit

    def _rank_state(self) -> dict:
        cuda = torch.cuda.get_rng_state(self.device) if self.device.type == "cuda" else None
        return {"torch_rng": torch.get_rng_state(), "cuda_rng": cuda,
                "loss_sum": float(self.loss_sum), "loss_count": float(self.loss_count)}

    def _checkpoint(self, best: bool = False) -> None:
        """Write last.pt (and best.pt); collective: every rank contributes its RNG state."""
        rank_states = dist_utils.gather_objects(self.context, self._rank_state())
        if not self.main:
            return
        state = {
            "network_config": self.plan.network_config.to_dict(),
            "model_state": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            "optimizer_state": self.optimizer.state_dict(),
            "epoch": self.epoch, "batch_in_epoch": self.batch_in_epoch,
            "global_step": self.global_step, "world_size": self.context.world_size,
            "rank_states": rank_states, "best": self.best, "history": self.history,
            "settings": json.loads(json.dumps(self.settings.fixed())),
            "training_data": self.training_data, "icp_config": self.plan.icp_config,
            "initial_guess_strategy": self.strategy, "parent_model": self.parent_model,
            "elapsed_seconds": self.elapsed_before + self._elapsed(), "sessions": self.sessions,
            "package_version": str(dbicp_ros.__version__), "torch_version": str(torch.__version__),
        }
        save_checkpoint(state, self.run_dir / LAST_NAME)
        if best:
            save_checkpoint(state, self.run_dir / BEST_NAME)

    def _step(self, batch) -> float:
        reading, reference, T_hat, xi = (t.to(self.device) for t in batch)
        mu_scaled, l_lower, log_d = self.forward(reading, reference, T_hat)
        loss = gaussian_nll_ldl(self.model.scale_xi(xi.float()), mu_scaled, l_lower, log_d).mean()
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite training loss at epoch {self.epoch + 1}, step "
                                     f"{self.global_step + 1}; lower --lr or set --grad-clip")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.settings.grad_clip > 0.0:
            nn.utils.clip_grad_norm_(self.model.parameters(), self.settings.grad_clip)
        self.optimizer.step()
        return float(loss.detach())

    # ---------------------------------------------------------------- validation
    def validate(self) -> dict:
        """Metrics of the MC-dropout prediction on the validation pairs (same on all ranks)."""
        context, val = self.context, self.val
        count = len(val["xi"])
        mine = np.arange(context.rank, count, context.world_size)
        prediction = mc_predictions(self.model, val["reading_points"][mine], val["reference_points"][mine],
                                    val["T_input"][mine], self.settings.val_mc_samples, seed=0,
                                    pair_ids=mine, progress=self.main and self.settings.progress,
                                    description="validation")
        parts = dist_utils.gather_objects(context, (mine, prediction))
        per_pair = ("mean_xi", "cov_aleatoric", "cov_epistemic")
        full = {key: np.empty((count,) + prediction[key].shape[1:]) for key in per_pair}
        for rows, part in parts:
            for key in full:
                full[key][rows] = part[key]
        xi = val["xi"]
        cov_total = full["cov_aleatoric"] + full["cov_epistemic"]
        record = {"val_num_pairs": int(count), "val_mc_samples": self.settings.val_mc_samples}
        try:
            record["val"] = evaluate(xi, cov_total)
            record["val_aleatoric"] = evaluate(xi, full["cov_aleatoric"])
            record["val_mean_corrected"] = evaluate(xi, cov_total, mean=full["mean_xi"])
            record["val_covariance_parts"] = covariance_parts_summary(full)
        except ValueError as error:  # a degenerate prediction: this epoch cannot be the best
            record["val"] = {"nll": math.inf, "error": str(error)}
            record["val_mean_corrected"] = {"nll": math.inf, "error": str(error)}
        value = self._metric(record)
        agreed = dist_utils.gather_objects(context, value)
        if any(v != value and not (math.isinf(v) and math.isinf(value)) for v in agreed):
            raise RuntimeError(f"ranks disagree on the validation {self.settings.best_metric}: {agreed}")
        return record

    def _metric(self, record: dict) -> float:
        key = "val" if self.settings.best_metric == "nll" else "val_mean_corrected"
        return float(record[key]["nll"])

    # ---------------------------------------------------------------- loop
    def run(self) -> dict:
        self._setup()
        settings, context = self.settings, self.context
        last_checkpoint = time.monotonic()
        state = STATE_FINISHED
        while self.epoch < settings.epochs:
            lr = settings.lr * settings.lr_decay ** self.epoch
            for group in self.optimizer.param_groups:
                group["lr"] = lr * group.get("lr_factor", 1.0)  # (groups of runs saved before it: 1)
            self.sampler.set_epoch(self.epoch)
            order = list(self.sampler)[self.batch_in_epoch * settings.batch_size:]
            loader = torch.utils.data.DataLoader(
                self.train_data, batch_size=settings.batch_size, sampler=order,
                collate_fn=collate_pairs, generator=torch.Generator().manual_seed(0))
            bar = progress_bar(self.batches_per_epoch, self.main and settings.progress,
                               f"epoch {self.epoch + 1}/{settings.epochs}", unit="batch",
                               initial=self.batch_in_epoch)
            stopped = False
            try:
                for batch in loader:
                    loss = self._step(batch)
                    size = batch[0].shape[0]
                    self.loss_sum += loss * size
                    self.loss_count += size
                    self.batch_in_epoch += 1
                    self.global_step += 1
                    bar.update(1)
                    bar.set_postfix(nll=f"{loss + self.log_scale:.3f}")
                    if self.main and self.global_step % settings.log_every == 0:
                        runlog.append_record(self.run_dir, {
                            "type": "step", "epoch": self.epoch, "global_step": self.global_step,
                            "nll": loss + self.log_scale, "nll_scaled": loss, "lr": lr})
                    due = time.monotonic() - last_checkpoint >= 60.0 * settings.checkpoint_minutes
                    due, over = dist_utils.any_rank(context, [due, self._over_budget()])
                    if due or over:
                        self._checkpoint()
                        last_checkpoint = time.monotonic()
                    if over:
                        stopped = True
                        break
            finally:
                bar.close()
            if stopped:
                state = STATE_STOPPED
                break
            self._end_epoch(lr)
            last_checkpoint = time.monotonic()
            if dist_utils.any_rank(context, [self._over_budget()])[0] and self.epoch < settings.epochs:
                state = STATE_STOPPED
                break
        return self._finish(state)

    def _end_epoch(self, lr: float) -> None:
        context = self.context
        dist_utils.broadcast_buffers(context, self.model)
        total, count = dist_utils.all_sum(context, [self.loss_sum, self.loss_count])
        train_scaled = total / count if count else math.nan
        record = {"type": "epoch", "epoch": self.epoch, "lr": lr,
                  "train_nll": train_scaled + self.log_scale, "train_nll_scaled": train_scaled,
                  "train_registrations": int(count)}
        started = time.monotonic()
        record.update(self.validate())
        record["val_seconds"] = time.monotonic() - started
        value = self._metric(record)
        improved = value < self.best["value"]
        if improved:
            self.best = {"metric": self.settings.best_metric, "value": value, "epoch": self.epoch}
        self.epoch += 1
        self.batch_in_epoch = 0
        self.loss_sum = self.loss_count = 0.0
        record["global_step"] = self.global_step
        record["elapsed_seconds"] = self.elapsed_before + self._elapsed()
        record["best_epoch"] = self.best["epoch"]
        self.history.append(record)
        self._checkpoint(best=improved)
        if self.main:
            runlog.append_record(self.run_dir, record)
            runlog.write_loss_curve(self.run_dir, self.history, self.best["epoch"])
            val = record["val"]
            print(f"epoch {self.epoch}/{self.settings.epochs}: train NLL {record['train_nll']:.3f}, "
                  f"val NLL {val['nll']:.3f} (D_M t {val.get('dm_t', math.nan):.2f} "
                  f"r {val.get('dm_r', math.nan):.2f}, cov95 {val.get('coverage95_full', math.nan):.3f})"
                  f"{' best' if improved else ''}, {record['elapsed_seconds'] / 60.0:.1f} min",
                  file=sys.stderr, flush=True)

    def _finish(self, state: str) -> dict:
        digests = dist_utils.gather_objects(self.context, state_digest(self.model))
        summary = {
            "state": state, "run_dir": str(self.run_dir), "epochs_done": self.epoch,
            "epochs": self.settings.epochs, "batch_in_epoch": self.batch_in_epoch,
            "global_step": self.global_step, "best": self.best,
            "elapsed_seconds": self.elapsed_before + self._elapsed(),
            "session_seconds": self._elapsed(), "sessions": self.sessions,
            "world_size": self.context.world_size, "rank_state_sha256": digests,
            "checkpoint": str(self.run_dir / LAST_NAME),
            "best_checkpoint": str(self.run_dir / BEST_NAME) if self.best["epoch"] is not None else None,
        }
        if self.main:
            runlog.append_record(self.run_dir, {"type": "session", "event": "stop", "state": state,
                                                "global_step": self.global_step, "epoch": self.epoch,
                                                "utc": utc_now()})
            runlog.write_summary(self.run_dir, summary)
        dist_utils.barrier(self.context)
        return summary


def run_spawned(settings: TrainSettings, context: DistContext, backend: str) -> None:
    """Entry point of a process started by `distributed.spawn` (dbicp train --nproc)."""
    train(settings, context, backend)


def launch_training(settings: TrainSettings, nproc: int = 1) -> tuple[dict, bool]:
    """Train as `dbicp train` does: in this process, in every rank of a torchrun launch
    (RANK / WORLD_SIZE / LOCAL_RANK set), or in `nproc` processes spawned here
    (DistributedDataParallel, settings.backend). The data, configuration and run folder
    are checked (prepare_run) before anything runs. Returns (the run summary, whether this
    process is the main one, which alone prints it). ConfigError for an inconsistent nproc."""
    launched = dist_utils.context_from_env()
    if launched is not None and nproc != 1:
        raise ConfigError("--nproc spawns processes itself; do not combine it with torchrun")
    if isinstance(nproc, bool) or int(nproc) != nproc or nproc < 1:
        raise ConfigError(f"--nproc must be >= 1, got {nproc}")
    prepare_run(settings, launched.world_size if launched is not None else nproc)
    if launched is not None:
        return train(settings, launched), launched.is_main
    if nproc > 1:
        dist_utils.spawn(nproc, run_spawned, (settings,), settings.backend)
        return json.loads((Path(settings.out) / runlog.SUMMARY_NAME).read_text()), True
    return train(settings), True

