"""The Deep Bayesian ICP covariance network (FlowNet3D-style), configs `paper`, `realtime`
and `fast`.

It reads the filtered pair as the ICP chain outputs it, with the reference mapped into the
reading frame by `T_hat^-1`, so the misalignment it sees is exactly `xi` (right
perturbation, frame of scan i+1) and no adjoint has to be learned. One stochastic pass
predicts 27 numbers: the mean of `xi / xi_scale` and an LDL^T covariance (`gaussian.py`),
returned in metres and radians. Every MLP layer from `dropout_start` on carries an
always-on `MCDropout`; the stages before it and the neighbour indices (`neighbours.py`) run
once per pair. Topology, units and the MC-dropout scheme: docs/architecture.md.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import torch
from torch import Tensor, nn

from dbicp_ros.model.gaussian import NUM_GAUSSIAN_PARAMS, ldl_to_covariance, soft_clamp
from dbicp_ros.model.inference import combine_mc_samples
from dbicp_ros.model.layers import (FeaturePropagation, FlowRegression, GaussianHead, SetConv,
                                    SetUpConv)
from dbicp_ros.model.neighbours import (ball_query, fixed_permutation, inverse_distance_weights,
                                        inverse_transform_points, knn, nearest_centre,
                                        sample_order)

STAGES = ("sa1", "sa2", "flow_embedding", "sa3", "sa4", "up3", "up2", "up1", "fp0",
          "regression", "head")
# Dropout masks (NetworkConfig.dropout_masks): per point and channel, or per channel.
DROPOUT_MASKS = ("element", "channel")
_SA1, _SA2, _FE, _SA3, _SA4, _UP3, _UP2, _UP1, _FP0, _REG, _HEAD = range(len(STAGES))
_NUM_STAGES = len(STAGES)


GROUPINGS = ("ball", "partition")

# Channels of `motion_features`: translation (3), rotation (3) and their two norms.
MOTION_FEATURES = 8
# The state dict entry of the head's weights on them (GaussianHead.context_map).
MOTION_WEIGHTS = "head.context_map.weight"


def motion_features(transform: Tensor, translation_scale: float, rotation_scale: float) -> Tensor:
    """(B, MOTION_FEATURES) float32 description of a batch of rigid transforms (B, 4, 4)
    that map reading points into the reference frame (the motion of the reading sensor
    over the pair, REP 103 axes): [t / translation_scale (3), s / rotation_scale (3),
    |t| / translation_scale, |s| / rotation_scale], with t the translation (m) and
    s = vee(R - R^T) / 2 = sin(angle) * axis (rad for small angles; monotone in the angle
    up to 90 deg, more than any scan-to-scan rotation). No log map: the network needs a
    smooth description of the motion's size and direction, not its exact coordinates."""
    transform = transform.to(torch.float64)
    t = transform[:, 0:3, 3]
    r = transform[:, 0:3, 0:3]
    s = 0.5 * torch.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], dim=1)
    t = t / translation_scale
    s = s / rotation_scale
    norms = [t.norm(2, [1], True), s.norm(2, [1], True)]
    return torch.cat([t, s] + norms, dim=1).to(torch.float32)


def widen_for_motion(model_state: Dict[str, Tensor], config: "NetworkConfig") -> Dict[str, Tensor]:
    """The state dict of a network that does not read the motion (`head_reads_motion`
    off), completed for `config` (the same network with it on): the head's `context_map`
    added with zero weights, so the widened network computes exactly what the parent did
    and a fine-tuning learns the new weights from there. ValueError when `model_state` is
    not such a parent of `config`."""
    if not config.head_reads_motion:
        raise ValueError("widen_for_motion needs a config with head_reads_motion on")
    if MOTION_WEIGHTS in model_state:
        raise ValueError(f"the state already holds {MOTION_WEIGHTS}: its network reads the motion")
    width = config.head_fc[0] if config.head_fc else NUM_GAUSSIAN_PARAMS
    first = "head.fc.0.linear.weight" if config.head_fc else "head.out.weight"
    if first not in model_state:
        raise ValueError(f"the state has no {first}: not a CovarianceNet")
    state = dict(model_state)
    state[MOTION_WEIGHTS] = model_state[first].new_zeros(width, MOTION_FEATURES)
    return state

# The transform the caller maps the reference through (NetworkConfig.input_alignment), by
# the RegistrationResult and data set field that holds it: ICP's estimate T_hat (the
# paper's input), or the initial guess T_init ICP started from, known before ICP runs.
INPUT_ALIGNMENTS = {"estimate": "T_hat", "initial_guess": "T_init"}


def aligning_transform(config, registration):
    """The (4, 4) transform a network of `config` (see `input_alignment`) reads the pair of
    `registration` through: its T_hat or its T_init (INPUT_ALIGNMENTS). `registration` is a
    RegistrationResult, or a mapping of data set fields (then arrays over registrations)."""
    field = INPUT_ALIGNMENTS[input_alignment(config)]
    return registration[field] if isinstance(registration, dict) else getattr(registration, field)


def input_alignment(config) -> str:
    """`input_alignment` of `config`, a NetworkConfig or its `to_dict()` (a model file's
    metadata "network_config"); "estimate" where the field is absent (files exported before
    it existed). ValueError for an unknown value."""
    if isinstance(config, NetworkConfig):
        return config.input_alignment
    value = str(config.get("input_alignment", "estimate"))
    if value not in INPUT_ALIGNMENTS:
        raise ValueError(f"input_alignment must be one of {tuple(INPUT_ALIGNMENTS)}, got {value!r}")
    return value


@dataclass(frozen=True)
class SetConvSpec:
    """A set conv: ball `radius` (m), sampling `ratio` of the previous level's points,
    `nsample` neighbours at most, MLP channel sizes. grouping "ball": the nsample nearest
    points within the radius (FlowNet3D); "partition": every point joins its nearest centre
    only (no cap, each point read once, radius only scales the offsets; much cheaper at
    sa1, see benchmarks/bench_model.py)."""

    radius: float
    ratio: float
    nsample: int
    mlp: Tuple[int, ...]
    grouping: str = "ball"


@dataclass(frozen=True)
class FlowEmbeddingSpec:
    """The flow embedding: `nsample` nearest reference points of each reading point (kNN),
    offsets divided by `offset_scale` (m), MLP channel sizes."""

    nsample: int
    offset_scale: float
    mlp: Tuple[int, ...]


@dataclass(frozen=True)
class UpConvSpec:
    """A set upconv: ball `radius` (m) into the sparse level, `nsample` neighbours, the
    grouping MLP `mlp` (may be empty) and the per-point MLP `mlp2` after the skip concat."""

    radius: float
    nsample: int
    mlp: Tuple[int, ...]
    mlp2: Tuple[int, ...]


_DEFAULT_XI_SCALE = (0.01, 0.01, 0.01) + (math.radians(0.05),) * 3


@dataclass(frozen=True)
class NetworkConfig:
    """Every hyper-parameter of a CovarianceNet (JSON-serialisable with `to_dict`).

    set_convs: (sa1, sa2, sa3, sa4); flow_embedding after sa2; upconvs onto levels 3, 2 and
    optionally 1 (2 or 3 entries); feature_propagation: MLP of the interpolation onto the
    input points (needs 3 upconvs; empty for none). dropout_start: a name in `STAGES`.
    dropout_masks: "element" (a mask per point and channel) or "channel" (in the per-point
    MLPs of the regression layer and the head, one mask per channel shared by every point
    of the cloud, so that a pass drops a feature everywhere rather than at scattered points,
    which the head's max pooling would mostly hide); the set convs always use "element".
    xi_scale: per-component scale of xi (m, m, m, rad, rad, rad). log_d_min/log_d_max:
    bounds of the scaled log-variances. max_points: largest cloud accepted (size of the
    sampling permutation); min_points: smallest.
    head_reads_motion: the head's fully connected layers also read `motion_features` of the
    aligning transform (T_hat or T_init, see input_alignment), scaled by motion_scale
    (metres, radians): (1.0, 0.05) puts a car's 10 Hz step (up to 2.5 m, 0.16 rad) at a
    few units.
    input_alignment: what the caller maps the reference through (INPUT_ALIGNMENTS):
    "estimate", ICP's T_hat (the paper, the default), or "initial_guess", the T_init ICP
    started from, so that the network can run while ICP does. The target is xi =
    log(T_hat^-1 T) either way; the network code is the same, only its input differs, so a
    model is trained, calibrated, evaluated and run with one alignment.
    calibration_std_scale: per-component factors on the standard deviations of xi that
    `forward` applies to both covariance parts (cov * s s^T), fitted after training on
    validation data by `dbicp export --calibrate-on` (dbicp_ros/covariance/calibration.py);
    ones = uncalibrated. calibration_std_scale_mean_corrected: the same, fitted for the
    covariance of the residual xi - mean_xi (a node with mean correction on). Neither
    touches the weights or `predict_scaled`, so training never sees them.
    """

    name: str
    set_convs: Tuple[SetConvSpec, SetConvSpec, SetConvSpec, SetConvSpec]
    flow_embedding: FlowEmbeddingSpec
    upconvs: Tuple[UpConvSpec, ...]
    feature_propagation: Tuple[int, ...]
    regression_mlp: Tuple[int, ...]
    head_point_mlp: Tuple[int, ...]
    head_fc: Tuple[int, ...]
    head_reads_features: bool = False
    head_reads_motion: bool = False
    motion_scale: Tuple[float, float] = (1.0, 0.05)
    dropout_p: float = 0.1
    dropout_start: str = "sa1"
    dropout_masks: str = "element"
    batch_norm: bool = True
    position_scale: float = 20.0
    xi_scale: Tuple[float, ...] = _DEFAULT_XI_SCALE
    log_d_min: float = -12.0
    log_d_max: float = 10.0
    max_points: int = 16384
    min_points: int = 32
    sampling_seed: int = 0
    input_alignment: str = "estimate"
    calibration_std_scale: Tuple[float, ...] = (1.0,) * 6
    calibration_std_scale_mean_corrected: Tuple[float, ...] = (1.0,) * 6

    def __post_init__(self):
        if len(self.set_convs) != 4:
            raise ValueError(f"set_convs needs 4 entries (sa1..sa4), got {len(self.set_convs)}")
        if len(self.upconvs) not in (2, 3):
            raise ValueError(f"upconvs needs 2 or 3 entries, got {len(self.upconvs)}")
        if self.feature_propagation and len(self.upconvs) != 3:
            raise ValueError("feature_propagation needs 3 upconvs (up3, up2, up1)")
        if self.dropout_start not in STAGES:
            raise ValueError(f"dropout_start must be one of {STAGES}, got {self.dropout_start!r}")
        if not 0.0 <= self.dropout_p < 1.0:
            raise ValueError(f"dropout_p must be in [0, 1), got {self.dropout_p}")
        if self.dropout_masks not in DROPOUT_MASKS:
            raise ValueError(f"dropout_masks must be one of {DROPOUT_MASKS}, got {self.dropout_masks!r}")
        if self.input_alignment not in INPUT_ALIGNMENTS:
            raise ValueError(f"input_alignment must be one of {tuple(INPUT_ALIGNMENTS)}, "
                             f"got {self.input_alignment!r}")
        if len(self.motion_scale) != 2 or not all(math.isfinite(v) and v > 0.0 for v in self.motion_scale):
            raise ValueError(f"motion_scale needs 2 positive finite entries (m, rad), got {self.motion_scale}")
        if len(self.xi_scale) != 6 or min(self.xi_scale) <= 0.0:
            raise ValueError(f"xi_scale needs 6 positive entries, got {self.xi_scale}")
        if not self.log_d_max > self.log_d_min:
            raise ValueError("log_d_max must exceed log_d_min")
        for name in ("calibration_std_scale", "calibration_std_scale_mean_corrected"):
            value = getattr(self, name)
            if len(value) != 6 or not all(math.isfinite(v) and v > 0.0 for v in value):
                raise ValueError(f"{name} needs 6 positive finite entries, got {value}")
        for spec in self.set_convs:
            if not 0.0 < spec.ratio <= 1.0 or spec.radius <= 0.0 or spec.nsample < 1 or not spec.mlp:
                raise ValueError(f"invalid set conv {spec}")
            if spec.grouping not in GROUPINGS:
                raise ValueError(f"set conv grouping must be one of {GROUPINGS}, got {spec.grouping!r}")
        if self.position_scale <= 0.0 or self.min_points < 1 or self.max_points < self.min_points:
            raise ValueError("position_scale, min_points and max_points must be positive and ordered")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "NetworkConfig":
        """Inverse of `to_dict` (lists from JSON become tuples)."""
        d = dict(d)
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown NetworkConfig fields: {sorted(unknown)}")
        d["set_convs"] = tuple(SetConvSpec(s["radius"], s["ratio"], s["nsample"], tuple(s["mlp"]),
                                           s.get("grouping", "ball"))
                               for s in d["set_convs"])
        fe = d["flow_embedding"]
        d["flow_embedding"] = FlowEmbeddingSpec(fe["nsample"], fe["offset_scale"], tuple(fe["mlp"]))
        d["upconvs"] = tuple(UpConvSpec(u["radius"], u["nsample"], tuple(u["mlp"]), tuple(u["mlp2"]))
                             for u in d["upconvs"])
        for key in ("feature_propagation", "regression_mlp", "head_point_mlp", "head_fc", "xi_scale", "motion_scale",
                    "calibration_std_scale", "calibration_std_scale_mean_corrected"):
            if key in d:
                d[key] = tuple(d[key])
        return cls(**d)

    def replace(self, **changes) -> "NetworkConfig":
        return dataclasses.replace(self, **changes)


# The paper's Table of layers; set upconvs, feature propagation and regression as in
# FlowNet3D's updated version (upconv radii 1.2 x the target level's set conv radius).
PAPER_CONFIG = NetworkConfig(
    name="paper",
    set_convs=(SetConvSpec(2.0, 1.0, 16, (32, 32, 64)),
               SetConvSpec(4.0, 0.25, 16, (64, 64, 128)),
               SetConvSpec(8.0, 0.25, 8, (128, 128, 256)),
               SetConvSpec(16.0, 0.125, 8, (256, 256, 512))),
    flow_embedding=FlowEmbeddingSpec(32, 4.0, (128, 128, 128)),
    upconvs=(UpConvSpec(9.6, 8, (), (256, 256)),
             UpConvSpec(4.8, 8, (128, 128, 256), (256,)),
             UpConvSpec(2.4, 8, (128, 128, 256), (256,))),
    feature_propagation=(256, 256),
    regression_mlp=(128,),
    head_point_mlp=(64, 128, 256),
    head_fc=(256, 128),
    head_reads_features=False,
    dropout_p=0.1,
    dropout_start="sa1",
)

# Sized for the node's time budget (20 MC samples per scan; times per N and per dropout
# start: benchmarks/bench_model.py, see docs/benchmarks.md). The paper's topology
# and radii with 512 / 128 / 32 / 8 points per level, partition grouping at sa1 (the ball
# query over 2048 points cost more than the rest of the backbone), kNN 16 in the flow
# embedding, upsampling back to the sa2 level only, and the head also reading the upsampled
# features. Dropout from the regression layer on: the later dropout starts, the cheaper N
# passes are, since the layers before it run once.
REALTIME_CONFIG = NetworkConfig(
    name="realtime",
    set_convs=(SetConvSpec(2.0, 0.25, 16, (32, 32, 64), grouping="partition"),
               SetConvSpec(4.0, 0.25, 16, (64, 64, 128)),
               SetConvSpec(8.0, 0.25, 8, (128, 128, 256)),
               SetConvSpec(16.0, 0.25, 8, (256, 256)),
               ),
    flow_embedding=FlowEmbeddingSpec(16, 4.0, (128, 128, 128)),
    upconvs=(UpConvSpec(9.6, 8, (), (256,)),
             UpConvSpec(4.8, 8, (128, 128), (128,))),
    feature_propagation=(),
    regression_mlp=(64,),
    head_point_mlp=(64, 128),
    head_fc=(128, 64),
    head_reads_features=True,
    dropout_p=0.1,
    dropout_start="regression",
)

# The realtime topology with about a quarter of its multiply-adds
# ahead of the dropout point (half the channels at sa1-sa4, flow embedding kNN 8 with two
# 64-channel layers), so that dropout can act earlier for the same time per scan
# (measured per dropout start by benchmarks/bench_model.py --configs fast).
FAST_CONFIG = NetworkConfig(
    name="fast",
    set_convs=(SetConvSpec(2.0, 0.25, 16, (16, 16, 32), grouping="partition"),
               SetConvSpec(4.0, 0.25, 16, (32, 32, 64)),
               SetConvSpec(8.0, 0.25, 8, (64, 64, 128)),
               SetConvSpec(16.0, 0.25, 8, (128, 128)),
               ),
    flow_embedding=FlowEmbeddingSpec(8, 4.0, (64, 64)),
    upconvs=(UpConvSpec(9.6, 8, (), (128,)),
             UpConvSpec(4.8, 8, (64,), (64,))),
    feature_propagation=(),
    regression_mlp=(32,),
    head_point_mlp=(32, 64),
    head_fc=(64, 32),
    head_reads_features=True,
    dropout_p=0.1,
    dropout_start="up2",
)

CONFIGS = {"paper": PAPER_CONFIG, "realtime": REALTIME_CONFIG, "fast": FAST_CONFIG}


def network_config(name: str) -> NetworkConfig:
    """The shipped config called `name` ('paper', 'realtime' or 'fast')."""
    if name not in CONFIGS:
        raise ValueError(f"unknown network config {name!r}; choose one of {sorted(CONFIGS)}")
    return CONFIGS[name]


def build_model(config) -> "CovarianceNet":
    """A freshly initialised CovarianceNet from a NetworkConfig, its dict or a config name."""
    if isinstance(config, str):
        config = network_config(config)
    elif isinstance(config, dict):
        config = NetworkConfig.from_dict(config)
    elif not isinstance(config, NetworkConfig):
        raise ValueError(f"config must be a NetworkConfig, a dict or a name, got {type(config).__name__}")
    return CovarianceNet(config)


def network_from_weights(config, model_state, only_known_keys: bool = False) -> "CovarianceNet":
    """The CovarianceNet of `config` (as build_model takes it) with the weights of the state
    dict `model_state` (a training checkpoint's model_state, another network's
    state_dict()): the one way a stored network is rebuilt. only_known_keys: drop entries
    the network does not hold as state (a TorchScript module's state dict also lists its
    non-persistent buffers, the calibration, which the rebuilt network takes from its
    config). ModelError when the weights do not fit the network."""
    from dbicp_ros.errors import ModelError

    model = build_model(config)
    if only_known_keys:
        expected = model.state_dict().keys()
        model_state = {key: value for key, value in model_state.items() if key in expected}
    try:
        model.load_state_dict(model_state)
    except RuntimeError as error:
        raise ModelError(f"the stored weights do not fit the {model.config.name} network: "
                         f"{str(error).splitlines()[0]}") from None
    return model


def _count(n: int, ratio: float) -> int:
    return max(1, int(round(n * ratio)))


class CovarianceNet(nn.Module):
    """Predicts the Gaussian of the ICP error xi of one registered pair (see module doc).

    Methods (all TorchScript-exported):
      forward(reading (N,3), reference (M,3), T_hat (4,4), num_samples=20, seed=-1)
          -> (mean_xi (6,), cov_aleatoric (6,6), cov_epistemic (6,6)), metres and radians,
          float64, the paper's MC-dropout combination of `num_samples` passes times the
          calibration (config.calibration_std_scale), no autograd.
      predict_with_levels(reading, reference, T_hat, reading_levels, reference_levels,
          num_samples=20, seed=-1) -> forward's output, with either cloud's `cloud_levels`
          given (None: computed).
      cloud_levels(points (N,3)) -> the sampling and sa1/sa2 grouping of one cloud.
      mean_corrected_rescale() -> (6,) factors turning forward's covariances into those of
          the mean-corrected residual.
      sample(reading, reference, T_hat, num_samples, seed=-1) -> (mu (S,6), cov (S,6,6))
          the individual passes, physical units, float64, uncalibrated.
      predict_scaled(reading (B,N,3), reference (B,M,3), T_hat (B,4,4))
          -> (mu_scaled (B,6), l_lower (B,15), log_d (B,6)) one stochastic pass in scaled
          units, differentiable: what training fits with `gaussian_nll_ldl`.
    `seed >= 0` seeds torch's global generator first (same seed, same masks).
    """

    def __init__(self, config: NetworkConfig):
        super().__init__()
        self.config = config
        sa1, sa2, sa3, sa4 = config.set_convs
        fe = config.flow_embedding
        start = STAGES.index(config.dropout_start)
        self.dropout_stage = start
        self.num_stages = _NUM_STAGES
        # MC passes as one batch when only the sparse levels are stochastic (_stochastic_passes).
        self.batch_passes = start >= _UP3
        bn = config.batch_norm

        def p(stage: int) -> float:
            return config.dropout_p if stage >= start else 0.0

        # Scalars read inside TorchScript methods.
        self.ratios = [float(s.ratio) for s in config.set_convs]
        self.radii = [float(s.radius) for s in config.set_convs]
        self.nsamples = [int(s.nsample) for s in config.set_convs]
        self.partition = [s.grouping == "partition" for s in config.set_convs]
        self.fe_nsample = int(fe.nsample)
        self.up_radii = [float(u.radius) for u in config.upconvs]
        self.up_nsamples = [int(u.nsample) for u in config.upconvs]
        self.num_upconvs = len(config.upconvs)
        self.use_fp0 = len(config.feature_propagation) > 0
        self.head_reads_features = bool(config.head_reads_features)
        self.head_reads_motion = bool(config.head_reads_motion)
        self.motion_translation_scale = float(config.motion_scale[0])
        self.motion_rotation_scale = float(config.motion_scale[1])
        self.inv_position_scale = 1.0 / float(config.position_scale)
        self.log_d_min = float(config.log_d_min)
        self.log_d_max = float(config.log_d_max)
        self.min_points = int(config.min_points)
        self.max_points = int(config.max_points)

        self.register_buffer("xi_scale", torch.tensor(config.xi_scale, dtype=torch.float32))
        # From the config, not the state dict (persistent=False): checkpoints stay loadable
        # whatever calibration the config carries.
        self.register_buffer("calibration_std_scale",
                             torch.tensor(config.calibration_std_scale, dtype=torch.float64),
                             persistent=False)
        self.register_buffer("calibration_std_scale_mean_corrected",
                             torch.tensor(config.calibration_std_scale_mean_corrected, dtype=torch.float64),
                             persistent=False)
        self.register_buffer("permutation", fixed_permutation(config.max_points, config.sampling_seed))

        part = [s.grouping == "partition" for s in config.set_convs]
        self.sa1 = SetConv(3, 0, sa1.mlp, sa1.radius, bn, p(_SA1), part[0])
        self.sa2 = SetConv(sa1.mlp[-1], 0, sa2.mlp, sa2.radius, bn, p(_SA2), part[1])
        c2 = sa2.mlp[-1]
        self.flow_embedding = SetConv(c2, c2, fe.mlp, fe.offset_scale, bn, p(_FE))
        self.sa3 = SetConv(fe.mlp[-1], 0, sa3.mlp, sa3.radius, bn, p(_SA3), part[2])
        self.sa4 = SetConv(sa3.mlp[-1], 0, sa4.mlp, sa4.radius, bn, p(_SA4), part[3])
        u3, u2 = config.upconvs[0], config.upconvs[1]
        self.up3 = SetUpConv(sa4.mlp[-1], sa3.mlp[-1], u3.mlp, u3.mlp2, u3.radius, bn, p(_UP3))
        self.up2 = SetUpConv(self.up3.out_channels, c2 + fe.mlp[-1], u2.mlp, u2.mlp2, u2.radius,
                             bn, p(_UP2))
        channels = self.up2.out_channels
        if self.num_upconvs == 3:
            u1 = config.upconvs[2]
            self.up1: Optional[SetUpConv] = SetUpConv(channels, sa1.mlp[-1], u1.mlp, u1.mlp2,
                                                      u1.radius, bn, p(_UP1))
            channels = self.up1.out_channels
        else:
            self.up1 = None
        if self.use_fp0:
            self.fp0: Optional[FeaturePropagation] = FeaturePropagation(
                channels, 3, config.feature_propagation, bn, p(_FP0))
            channels = self.fp0.out_channels
        else:
            self.fp0 = None
        channel_masks = config.dropout_masks == "channel"
        self.regression = FlowRegression(channels, config.regression_mlp, bn, p(_REG), channel_masks)
        head_in = 6 + (channels if config.head_reads_features else 0)
        self.head = GaussianHead(head_in, config.head_point_mlp, config.head_fc,
                                 NUM_GAUSSIAN_PARAMS, bn, p(_HEAD), channel_masks,
                                 MOTION_FEATURES if config.head_reads_motion else 0)

    # ------------------------------------------------------------------ public methods
    def forward(self, reading_points: Tensor, reference_points: Tensor, T_hat: Tensor,
                num_samples: int = 20, seed: int = -1) -> Tuple[Tensor, Tensor, Tensor]:
        """MC-dropout prediction for one pair: (mean_xi, cov_aleatoric, cov_epistemic), both
        covariances multiplied by s s^T with s = calibration_std_scale."""
        return self.predict_with_levels(reading_points, reference_points, T_hat, None, None,
                                        num_samples, seed)

    @torch.jit.export
    def predict_with_levels(self, reading_points: Tensor, reference_points: Tensor, T_hat: Tensor,
                            reading_levels: Optional[Dict[str, Tensor]],
                            reference_levels: Optional[Dict[str, Tensor]],
                            num_samples: int = 20, seed: int = -1) -> Tuple[Tensor, Tensor, Tensor]:
        """`forward` with the `cloud_levels` of either cloud given when already known (None:
        computed here): a scan that was the reading of one pair is the reference of the
        next, and its levels do not depend on the frame it is seen in."""
        with torch.no_grad():
            mu, cov = self._sample(reading_points, reference_points, T_hat, num_samples, seed,
                                   reading_levels, reference_levels)
            mean_xi, cov_aleatoric, cov_epistemic = combine_mc_samples(mu, cov)
            outer = self.calibration_std_scale.unsqueeze(1) * self.calibration_std_scale.unsqueeze(0)
            return mean_xi, cov_aleatoric * outer, cov_epistemic * outer

    @torch.jit.export
    def cloud_levels(self, points: Tensor) -> Dict[str, Tensor]:
        """The sampling and set-conv grouping of one cloud (N, 3) in metres, any frame:
        "order1" (the level-1 points' indices into the cloud), "idx_sa1" and "idx_sa2" (the
        sa1 and sa2 groupings), batch 1. Only distances between points of the cloud enter,
        so a rigid motion of the cloud leaves them unchanged (up to float rounding)."""
        return self._cloud_levels(points.to(torch.float32).unsqueeze(0))

    @torch.jit.export
    def mean_corrected_rescale(self) -> Tensor:
        """(6,) float64 factors r with cov_mean_corrected = cov * r r^T for a `forward` output
        `cov`: calibration_std_scale_mean_corrected / calibration_std_scale (ones when
        uncalibrated). What a caller that corrects T_hat by mean_xi applies."""
        return self.calibration_std_scale_mean_corrected / self.calibration_std_scale

    @torch.jit.export
    def sample(self, reading_points: Tensor, reference_points: Tensor, T_hat: Tensor,
               num_samples: int, seed: int = -1) -> Tuple[Tensor, Tensor]:
        """`num_samples` stochastic passes for one pair: mu (S, 6) and cov (S, 6, 6) of xi,
        metres and radians. The deterministic stages run once."""
        return self._sample(reading_points, reference_points, T_hat, num_samples, seed, None, None)

    def _sample(self, reading_points: Tensor, reference_points: Tensor, T_hat: Tensor,
                num_samples: int, seed: int, reading_levels: Optional[Dict[str, Tensor]],
                reference_levels: Optional[Dict[str, Tensor]]) -> Tuple[Tensor, Tensor]:
        if num_samples < 1:
            raise ValueError("num_samples must be >= 1, got " + str(num_samples))
        self._check_pair(reading_points, reference_points, T_hat)
        if seed >= 0:
            torch.manual_seed(seed)
        geometry = self._geometry(reading_points.unsqueeze(0), reference_points.unsqueeze(0),
                                  T_hat.unsqueeze(0), reading_levels, reference_levels)
        cached = self._run_stages(geometry, self._input_features(geometry), 0, self.dropout_stage)
        mu_scaled, l_lower, log_d = self._split(self._stochastic_passes(geometry, cached, num_samples))
        return self.to_physical(mu_scaled, l_lower, log_d)

    @torch.jit.export
    def predict_scaled(self, reading_points: Tensor, reference_points: Tensor,
                       T_hat: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        """One stochastic pass over a batch: (mu_scaled (B,6), l_lower (B,15), log_d (B,6))."""
        if reading_points.dim() != 3 or reference_points.dim() != 3 or T_hat.dim() != 3:
            raise ValueError("predict_scaled takes batches (B,N,3), (B,M,3), (B,4,4)")
        for b in range(reading_points.shape[0]):
            self._check_pair(reading_points[b], reference_points[b], T_hat[b])
        geometry = self._geometry(reading_points, reference_points, T_hat, None, None)
        features = self._run_stages(geometry, self._input_features(geometry), 0, self.num_stages)
        return self._split(features["out"])

    @torch.jit.export
    def to_physical(self, mu_scaled: Tensor, l_lower: Tensor, log_d: Tensor) -> Tuple[Tensor, Tensor]:
        """Scaled outputs -> (mu (..,6), Sigma (..,6,6)) in metres and radians, float64
        (L D L^T of a float32 L would lose positive definiteness at high condition numbers)."""
        scale = self.xi_scale.to(torch.float64)
        cov_scaled = ldl_to_covariance(l_lower.to(torch.float64), log_d.to(torch.float64))
        return mu_scaled.to(torch.float64) * scale, cov_scaled * scale.unsqueeze(-1) * scale

    @torch.jit.export
    def scale_xi(self, xi: Tensor) -> Tensor:
        """Training target: xi (.., 6) in metres and radians -> xi / xi_scale."""
        return xi / self.xi_scale

    # ------------------------------------------------------------------ internals
    def _check_pair(self, reading: Tensor, reference: Tensor, T_hat: Tensor) -> None:
        for cloud, name in [(reading, "reading_points"), (reference, "reference_points")]:
            if cloud.dim() != 2 or cloud.shape[1] != 3:
                raise ValueError(name + " must have shape (N, 3), got " + str(cloud.shape))
            n = cloud.shape[0]
            if n < self.min_points or n > self.max_points:
                raise ValueError(name + " has " + str(n) + " points; the model takes "
                                 + str(self.min_points) + " to " + str(self.max_points))
        if T_hat.dim() != 2 or T_hat.shape[0] != 4 or T_hat.shape[1] != 4:
            raise ValueError("T_hat must have shape (4, 4), got " + str(T_hat.shape))

    def _split(self, out: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        mu_scaled = out[:, 0:6]
        l_lower = out[:, 6:21]
        log_d = soft_clamp(out[:, 21:27], self.log_d_min, self.log_d_max)
        return mu_scaled, l_lower, log_d

    def _stochastic_passes(self, g: Dict[str, Tensor], cached: Dict[str, Tensor],
                           num_samples: int) -> Tensor:
        """The stages from the dropout start on, `num_samples` times, for one pair whose
        deterministic stages are `cached`: raw outputs (num_samples, 27).

        With dropout from up3 on (the sparse levels: 128 points or fewer in the shipped
        configs) all passes run as one batch of num_samples copies of the pair: every copy
        draws its own dropout masks, so the passes are independent samples as in a loop, in a
        few large ops instead of num_samples x as many small ones (faster than a loop,
        benchmarks/bench_model.py). Earlier dropout starts (the paper's sa1)
        run one pass per sample: a batch would hold num_samples copies of the dense levels."""
        if self.dropout_stage == 9 and num_samples > 1:
            return self._passes_from_regression(g, cached, num_samples)
        if self.batch_passes and num_samples > 1:
            g_batch = {name: _repeat_batch(value, num_samples) for name, value in g.items()}
            f_batch = {name: _repeat_batch(value, num_samples) for name, value in cached.items()}
            return self._run_stages(g_batch, f_batch, self.dropout_stage, self.num_stages)["out"]
        outputs: List[Tensor] = []
        for _ in range(num_samples):
            outputs.append(self._run_stages(g, cached, self.dropout_stage, self.num_stages)["out"])
        return torch.cat(outputs, dim=0)

    def _passes_from_regression(self, g: Dict[str, Tensor], cached: Dict[str, Tensor],
                                num_samples: int) -> Tensor:
        """`_stochastic_passes` for dropout from the regression layer on (the shipped
        `realtime` config), with what does not depend on the masks computed once: the
        regression's first layer up to its dropout, and the head's first linear map of
        [position / position_scale, features] (only the flow, 3 channels, changes between
        passes). The same function, masks and mask order as the batched stages."""
        top = cached["top"]
        activation = self.regression.first_activation(top)
        parts = [cached["top_xyz"] * self.inv_position_scale]
        if self.head_reads_features:
            parts.append(top)
        fixed_term = self.head.first_layer_fixed(torch.cat(parts, dim=-1), 3)
        flow = self.regression.from_first_activation(_repeat_batch(activation, num_samples))
        motion: Optional[Tensor] = None
        if self.head_reads_motion:
            motion = _repeat_batch(g["motion"], num_samples)
        return self.head.from_first_layer_fixed(flow, _repeat_batch(fixed_term, num_samples), motion)

    def _geometry(self, reading: Tensor, reference: Tensor, T_hat: Tensor,
                  reading_levels: Optional[Dict[str, Tensor]],
                  reference_levels: Optional[Dict[str, Tensor]]) -> Dict[str, Tensor]:
        """Sampled levels and neighbour indices of a batch of pairs (metres, reading frame).
        The levels of each cloud (`_cloud_levels`) are computed in the cloud's own frame
        unless given (batch 1 only)."""
        reading = reading.to(torch.float32)
        reference_own = reference.to(torch.float32)
        reference = inverse_transform_points(reference.to(torch.float64),
                                             T_hat.to(torch.float64)).to(torch.float32)
        if reading_levels is None:
            reading_levels = self._cloud_levels(reading)
        if reference_levels is None:
            reference_levels = self._cloud_levels(reference_own)
        g: Dict[str, Tensor] = {"xyz0_1": reading, "xyz0_2": reference}
        if self.head_reads_motion:
            g["motion"] = motion_features(T_hat, self.motion_translation_scale, self.motion_rotation_scale)
        for c, levels in [("1", reading_levels), ("2", reference_levels)]:
            xyz1 = g["xyz0_" + c].index_select(1, levels["order1"])
            g["xyz1_" + c] = xyz1
            g["xyz2_" + c] = xyz1[:, :_count(xyz1.shape[1], self.ratios[1])]
            g["idx_sa1_" + c] = levels["idx_sa1"]
            g["idx_sa2_" + c] = levels["idx_sa2"]
        xyz1, xyz2 = g["xyz1_1"], g["xyz2_1"]
        xyz3 = xyz2[:, :_count(xyz2.shape[1], self.ratios[2])]
        xyz4 = xyz3[:, :_count(xyz3.shape[1], self.ratios[3])]
        g["xyz3"] = xyz3
        g["xyz4"] = xyz4
        g["idx_fe"] = knn(xyz2, g["xyz2_2"], self.fe_nsample)[0]
        g["idx_sa3"] = self._grouping(2, xyz3, xyz2)
        g["idx_sa4"] = self._grouping(3, xyz4, xyz3)
        g["idx_up3"] = ball_query(xyz3, xyz4, self.up_radii[0], self.up_nsamples[0])
        g["idx_up2"] = ball_query(xyz2, xyz3, self.up_radii[1], self.up_nsamples[1])
        if self.num_upconvs == 3:
            g["idx_up1"] = ball_query(xyz1, xyz2, self.up_radii[2], self.up_nsamples[2])
        if self.use_fp0:
            idx, weights = inverse_distance_weights(g["xyz0_1"], xyz1, 3)
            g["idx_fp0"] = idx
            g["w_fp0"] = weights
        return g

    def _cloud_levels(self, xyz0: Tensor) -> Dict[str, Tensor]:
        """Levels 1 and 2 of a batch of clouds (B, N, 3): see `cloud_levels`."""
        order = sample_order(self.permutation, xyz0.shape[1])
        m1 = _count(xyz0.shape[1], self.ratios[0])
        order1 = order[:m1]
        xyz1 = xyz0.index_select(1, order1)
        xyz2 = xyz1[:, :_count(m1, self.ratios[1])]
        return {"order1": order1, "idx_sa1": self._grouping(0, xyz1, xyz0),
                "idx_sa2": self._grouping(1, xyz2, xyz1)}

    def _grouping(self, level: int, centres: Tensor, points: Tensor) -> Tensor:
        """Ball-query indices (B, S, K) or the partition assignment (B, N) of set conv `level`."""
        if self.partition[level]:
            return nearest_centre(points, centres)
        return ball_query(centres, points, self.radii[level], self.nsamples[level])

    def _input_features(self, g: Dict[str, Tensor]) -> Dict[str, Tensor]:
        return {"f0_1": g["xyz0_1"] * self.inv_position_scale,
                "f0_2": g["xyz0_2"] * self.inv_position_scale}

    def _run_stages(self, g: Dict[str, Tensor], features: Dict[str, Tensor], first: int,
                    last: int) -> Dict[str, Tensor]:
        """Run stages first..last-1 on a copy of `features` (names: f<level>_<cloud>,
        e2 flow embedding, f3, f4, u<level> upsampled, flow, out)."""
        # Stage numbers are literals (TorchScript cannot read module globals): the index of
        # each stage in STAGES.
        f = features.copy()
        if first <= 0 < last:
            f["f1_1"] = self.sa1(g["xyz0_1"], f["f0_1"], g["xyz1_1"], None, g["idx_sa1_1"])
            f["f1_2"] = self.sa1(g["xyz0_2"], f["f0_2"], g["xyz1_2"], None, g["idx_sa1_2"])
        if first <= 1 < last:
            f["f2_1"] = self.sa2(g["xyz1_1"], f["f1_1"], g["xyz2_1"], None, g["idx_sa2_1"])
            f["f2_2"] = self.sa2(g["xyz1_2"], f["f1_2"], g["xyz2_2"], None, g["idx_sa2_2"])
        if first <= 2 < last:
            f["e2"] = self.flow_embedding(g["xyz2_2"], f["f2_2"], g["xyz2_1"], f["f2_1"], g["idx_fe"])
        if first <= 3 < last:
            f["f3"] = self.sa3(g["xyz2_1"], f["e2"], g["xyz3"], None, g["idx_sa3"])
        if first <= 4 < last:
            f["f4"] = self.sa4(g["xyz3"], f["f3"], g["xyz4"], None, g["idx_sa4"])
        if first <= 5 < last:
            f["u3"] = self.up3(g["xyz4"], f["f4"], g["xyz3"], f["f3"], g["idx_up3"])
        if first <= 6 < last:
            skip = torch.cat([f["f2_1"], f["e2"]], dim=-1)
            f["u2"] = self.up2(g["xyz3"], f["u3"], g["xyz2_1"], skip, g["idx_up2"])
            f["top"] = f["u2"]
            f["top_xyz"] = g["xyz2_1"]
        up1 = self.up1
        if up1 is not None and first <= 7 < last:
            f["u1"] = up1(g["xyz2_1"], f["u2"], g["xyz1_1"], f["f1_1"], g["idx_up1"])
            f["top"] = f["u1"]
            f["top_xyz"] = g["xyz1_1"]
        fp0 = self.fp0
        if fp0 is not None and first <= 8 < last:
            f["u0"] = fp0(f["u1"], f["f0_1"], g["idx_fp0"], g["w_fp0"])
            f["top"] = f["u0"]
            f["top_xyz"] = g["xyz0_1"]
        if first <= 9 < last:
            f["flow"] = self.regression(f["top"])
        if first <= 10 < last:
            parts = [f["flow"], f["top_xyz"] * self.inv_position_scale]
            if self.head_reads_features:
                parts.append(f["top"])
            motion: Optional[Tensor] = None
            if self.head_reads_motion:
                motion = g["motion"]
            f["out"] = self.head(torch.cat(parts, dim=-1), motion)

        return f


def _repeat_batch(tensor: Tensor, count: int) -> Tensor:
    """A batch-1 tensor (1, ...) seen as `count` copies (count, ...), without a copy."""
    sizes = list(tensor.shape)
    sizes[0] = count
    return tensor.expand(sizes)


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
