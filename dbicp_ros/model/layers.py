"""Building blocks of the FlowNet3D-style network: always-on dropout, shared MLPs, set conv
(also the flow embedding), set upconv, feature propagation.

Tensors are channels-last ((B, N, C) points, (B, S, K, C) groups); positions are metres and
a block divides neighbour offsets by its radius. Every MLP layer is Linear -> BatchNorm
(optional) -> ReLU -> MCDropout, active in train() and eval() alike (Monte-Carlo dropout),
with one mask per point on grouped tensors. Neighbour indices come from `neighbours.py`.
`fold_batch_norm` turns a network into its inference form.
"""
from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import torch
from torch import Tensor, nn

from dbicp_ros.model.neighbours import gather


# Dropout masks compare 16-bit uniform integers with a threshold, three of them from each
# 64-bit draw of torch's generator (`random_` on int64 fills 63 uniform bits; the low 48 are
# used): faster on a CPU than `torch.rand(...) < keep`, and the masks are a large part of
# the MC passes (benchmarks/bench_model.py). The drop probability is p
# rounded to a multiple of 2^-16 (`effective_keep`, within 2^-17 of 1 - p).
# (TorchScript cannot read module globals: the functions below spell 16 and 2^16 = 65536.)
MASK_BITS = 16


def effective_keep(p: float) -> float:
    """The keep probability the masks of dropout probability p have: round((1 - p) 2^16) / 2^16."""
    return float(round((1.0 - p) * 65536.0)) / 65536.0


def keep_mask(shape: List[int], keep: float, device: torch.device) -> Tensor:
    """A Bernoulli(keep) bool mask of `shape`, keep a multiple of 2^-16 in (0, 1] (see
    MASK_BITS), from torch's global generator (so torch.manual_seed repeats it)."""
    numel = 1
    for size in shape:
        numel *= size
    words = (numel + 2) // 3
    raw = torch.empty([words], dtype=torch.int64, device=device).random_()
    fields = torch.stack([raw & 65535, (raw >> 16) & 65535, (raw >> 32) & 65535], dim=1)
    threshold = int(round(keep * 65536.0))
    return (fields < threshold).view(-1)[:numel].view(shape)


class MCDropout(nn.Module):
    """Dropout with probability p that stays on regardless of train()/eval().

    forward(x, shared_dim): when shared_dim >= 0 the Bernoulli mask has size 1 along that
    dimension (shared by its entries). Units are kept with probability
    `effective_keep(p)` (1 - p to 2^-17, see MASK_BITS) and scaled by its inverse, so the
    expectation is unchanged. p = 0 is the identity (a layer before the network's dropout
    start point)."""

    def __init__(self, p: float):
        super().__init__()
        if not 0.0 <= p < 1.0 or (p > 0.0 and effective_keep(p) <= 0.0):
            raise ValueError(f"dropout probability must be in [0, 1 - 2^-17), got {p}")
        self.p = float(p)

    def forward(self, x: Tensor, shared_dim: int = -1) -> Tensor:
        if self.p == 0.0:
            return x
        shape = list(x.shape)
        if shared_dim >= 0:
            shape[shared_dim] = 1
        keep = effective_keep(self.p)
        mask = keep_mask(shape, keep, x.device)
        return x * (mask.to(x.dtype) * (1.0 / keep))


class NormReLUDropout(nn.Module):
    """BatchNorm over the last (channel) dimension (optional), ReLU, MCDropout."""

    def __init__(self, channels: int, batch_norm: bool, dropout_p: float):
        super().__init__()
        self.norm = nn.BatchNorm1d(channels) if batch_norm else None
        self.dropout = MCDropout(dropout_p)

    def forward(self, x: Tensor, shared_dim: int = -1) -> Tensor:
        return self.dropout(self.activate(x), shared_dim)

    def activate(self, x: Tensor) -> Tensor:
        """The deterministic part: BatchNorm (if any) and ReLU, no dropout."""
        norm = self.norm
        if norm is not None:
            shape = x.shape
            x = norm(x.reshape(-1, shape[-1])).view(shape)
        return torch.relu(x)


class LinearBlock(nn.Module):
    """One MLP layer: Linear -> BatchNorm (optional) -> ReLU -> MCDropout."""

    def __init__(self, c_in: int, c_out: int, batch_norm: bool, dropout_p: float):
        super().__init__()
        self.linear = nn.Linear(c_in, c_out)
        self.act = NormReLUDropout(c_out, batch_norm, dropout_p)

    def forward(self, x: Tensor, shared_dim: int = -1) -> Tensor:
        return self.act(self.linear(x), shared_dim)


class PointMLP(nn.Module):
    """A stack of LinearBlocks applied to every point (B, N, C_in) -> (B, N, mlp[-1]),
    dropout masks per point and channel, or per channel only, shared by the N points of a
    cloud, when `channel_masks` (mask_shared_dim 1: the points dimension)."""

    def __init__(self, c_in: int, mlp: Sequence[int], batch_norm: bool, dropout_p: float,
                 channel_masks: bool = False):
        super().__init__()
        if len(mlp) == 0:
            raise ValueError("PointMLP needs at least one layer")
        sizes = [c_in] + list(mlp)
        self.blocks = nn.ModuleList(
            [LinearBlock(sizes[i], sizes[i + 1], batch_norm, dropout_p) for i in range(len(mlp))])
        self.out_channels = sizes[-1]
        self.mask_shared_dim = 1 if channel_masks else -1

    def forward(self, x: Tensor) -> Tensor:
        for block in self.blocks:
            x = block(x, self.mask_shared_dim)
        return x


class SetConv(nn.Module):
    """FlowNet3D's set conv (PointNet++ set abstraction), also its flow embedding.

    For centre i with neighbours j (indices from a ball query or kNN), the shared MLP reads
    [f_j, (x_j - x_i) / offset_scale, g_i] (source feature, scaled offset, optional centre
    feature) and the result is max-pooled over j: (B, S, mlp[-1]).

    The first layer is linear, so it is evaluated as (W_f f_j + W_x x_j/s + b) gathered,
    minus (W_x x_i/s - W_g g_i) per centre: the same function as concatenating first, with
    the large matmul done once per point instead of once per (centre, neighbour).

    With partition=True the same layer groups differently: every source point belongs to
    its nearest centre only and each centre max-pools over its members (no nsample cap,
    each point read once, about 4 x fewer MLP rows than 16-neighbour balls)."""

    def __init__(self, c_src: int, c_centre: int, mlp: Sequence[int], offset_scale: float,
                 batch_norm: bool, dropout_p: float, partition: bool = False):
        super().__init__()
        if len(mlp) == 0:
            raise ValueError("SetConv needs at least one MLP layer")
        if partition and c_centre > 0:
            raise ValueError("partition grouping takes no centre features")
        self.partition = bool(partition)
        if offset_scale <= 0.0:
            raise ValueError(f"offset_scale must be positive, got {offset_scale}")
        self.c_src = int(c_src)
        self.c_centre = int(c_centre)
        self.inv_scale = 1.0 / float(offset_scale)
        self.first = nn.Linear(c_src + 3 + c_centre, mlp[0])
        # The last layer's dropout is applied after pooling (see the module docstring).
        self.first_act = NormReLUDropout(mlp[0], batch_norm, dropout_p if len(mlp) > 1 else 0.0)
        sizes = list(mlp)
        self.rest = nn.ModuleList([
            LinearBlock(sizes[i], sizes[i + 1], batch_norm,
                        dropout_p if i + 2 < len(sizes) else 0.0)
            for i in range(len(sizes) - 1)])
        self.pool_dropout = MCDropout(dropout_p)
        self.out_channels = sizes[-1]

    def forward(self, src_xyz: Tensor, src_features: Tensor, centre_xyz: Tensor,
                centre_features: Optional[Tensor], grouping: Tensor) -> Tensor:
        """src_xyz (B, N, 3), src_features (B, N, c_src), centre_xyz (B, S, 3),
        centre_features (B, S, c_centre) or None -> (B, S, C). grouping: neighbour indices
        (B, S, K) into src (ball query / kNN), or with partition=True the nearest-centre
        assignment (B, N) of every source point."""
        if self.partition:
            return self._forward_partition(src_xyz, src_features, centre_xyz, grouping)
        return self._forward_grouped(src_xyz, src_features, centre_xyz, centre_features, grouping)

    def _forward_grouped(self, src_xyz: Tensor, src_features: Tensor, centre_xyz: Tensor,
                         centre_features: Optional[Tensor], indices: Tensor) -> Tensor:
        point_term, centre_term = self._first_layer_terms(src_xyz, src_features, centre_xyz,
                                                          centre_features)
        x = gather(point_term, indices) - centre_term.unsqueeze(2)
        x = self.first_act(x, 2)
        for block in self.rest:
            x = block(x, 2)
        return self.pool_dropout(x.amax(dim=2))

    def _forward_partition(self, src_xyz: Tensor, src_features: Tensor, centre_xyz: Tensor,
                           assignment: Tensor) -> Tensor:
        """Partition grouping: each source point belongs to one centre,
        assignment (B, N) int64 (its nearest centre), and every centre max-pools over its
        members -> (B, S, C). Every source point is read exactly once. Dropout masks of the
        inner layers are drawn per source point; the last layer's, per centre after pooling.
        A centre without members (only possible with duplicate centres) gets zeros."""
        point_term, centre_term = self._first_layer_terms(src_xyz, src_features, centre_xyz, None)
        x = point_term - gather(centre_term, assignment)
        x = self.first_act(x)
        for block in self.rest:
            x = block(x)
        batch, num_centres, channels = centre_xyz.shape[0], centre_xyz.shape[1], x.shape[2]
        offsets = torch.arange(batch, device=assignment.device).unsqueeze(1) * num_centres
        target = (assignment + offsets).reshape(-1, 1).expand(-1, channels)
        pooled = torch.zeros(batch * num_centres, channels, dtype=x.dtype, device=x.device)
        pooled = pooled.scatter_reduce(0, target, x.reshape(-1, channels), reduce="amax",
                                       include_self=False)
        return self.pool_dropout(pooled.view(batch, num_centres, channels))

    def _first_layer_terms(self, src_xyz: Tensor, src_features: Tensor, centre_xyz: Tensor,
                           centre_features: Optional[Tensor]) -> Tuple[Tensor, Tensor]:
        """(W_f f_j + W_x x_j/s + b) per source point, (W_x x_i/s - W_g g_i) per centre."""
        c_src = self.c_src
        weight = self.first.weight
        w_xyz = weight[:, c_src:c_src + 3] * self.inv_scale
        point_term = torch.addmm(self.first.bias, src_features.reshape(-1, c_src),
                                 weight[:, :c_src].t())
        point_term = point_term.view(src_xyz.shape[0], src_xyz.shape[1], -1) + src_xyz @ w_xyz.t()
        centre_term = centre_xyz @ w_xyz.t()
        if centre_features is not None:
            centre_term = centre_term - centre_features @ weight[:, c_src + 3:].t()
        return point_term, centre_term


class SetUpConv(nn.Module):
    """FlowNet3D's set upconv: features of a sparse level propagated to a dense level.

    Each dense point groups sparse neighbours (indices (B, S_dense, K) into the sparse
    level), a set conv MLP (`mlp`, or plain max pooling of [f_j, scaled offset] when `mlp` is
    empty, as in FlowNet3D's first upconv) pools them, the result is concatenated with the
    dense level's skip features and passed through the per-point `mlp2`."""

    def __init__(self, c_sparse: int, c_skip: int, mlp: Sequence[int], mlp2: Sequence[int],
                 offset_scale: float, batch_norm: bool, dropout_p: float):
        super().__init__()
        if len(mlp) > 0:
            self.group: Optional[SetConv] = SetConv(c_sparse, 0, mlp, offset_scale, batch_norm,
                                                    dropout_p)
            c_pooled = mlp[-1]
        else:
            self.group = None
            c_pooled = c_sparse + 3
        self.inv_scale = 1.0 / float(offset_scale)
        self.post = PointMLP(c_pooled + c_skip, mlp2, batch_norm, dropout_p)
        self.out_channels = self.post.out_channels

    def forward(self, sparse_xyz: Tensor, sparse_features: Tensor, dense_xyz: Tensor,
                skip_features: Tensor, indices: Tensor) -> Tensor:
        """-> (B, S_dense, mlp2[-1])."""
        group = self.group
        if group is not None:
            pooled = group(sparse_xyz, sparse_features, dense_xyz, None, indices)
        else:
            offsets = (gather(sparse_xyz, indices) - dense_xyz.unsqueeze(2)) * self.inv_scale
            grouped = torch.cat([gather(sparse_features, indices), offsets], dim=-1)
            pooled = grouped.amax(dim=2)
        return self.post(torch.cat([pooled, skip_features], dim=-1))


class FeaturePropagation(nn.Module):
    """PointNet++ feature propagation: inverse-distance interpolation of sparse features at
    dense points (indices and weights (B, S_dense, k)), concatenated with the dense skip
    features, through a per-point MLP."""

    def __init__(self, c_sparse: int, c_skip: int, mlp: Sequence[int], batch_norm: bool,
                 dropout_p: float):
        super().__init__()
        self.post = PointMLP(c_sparse + c_skip, mlp, batch_norm, dropout_p)
        self.out_channels = self.post.out_channels

    def forward(self, sparse_features: Tensor, skip_features: Tensor, indices: Tensor,
                weights: Tensor) -> Tensor:
        interpolated = (gather(sparse_features, indices) * weights.unsqueeze(-1)).sum(dim=2)
        return self.post(torch.cat([interpolated, skip_features], dim=-1))


class FlowRegression(nn.Module):
    """FlowNet3D's regression layer: per-point MLP then a linear map to a 3-vector."""

    def __init__(self, c_in: int, mlp: Sequence[int], batch_norm: bool, dropout_p: float,
                 channel_masks: bool = False):
        super().__init__()
        self.mlp = PointMLP(c_in, mlp, batch_norm, dropout_p, channel_masks)
        self.out = nn.Linear(self.mlp.out_channels, 3)

    def forward(self, x: Tensor) -> Tensor:
        return self.out(self.mlp(x))

    def first_activation(self, x: Tensor) -> Tensor:
        """The deterministic start of `forward`: the first MLP layer before its dropout."""
        first = self.mlp.blocks[0]
        return first.act.activate(first.linear(x))

    def from_first_activation(self, activation: Tensor) -> Tensor:
        """The rest of `forward` from `first_activation`'s output (any batch size): the
        first layer's dropout, the other layers, the 3-vector. The same masks in the same
        order as `forward`."""
        x = activation
        shared = self.mlp.mask_shared_dim
        for i, block in enumerate(self.mlp.blocks):
            if i == 0:
                x = block.act.dropout(x, shared)
            else:
                x = block(x, shared)
        return self.out(x)


class GaussianHead(nn.Module):
    """The final MLP: per-point MLP over the regression output (and the point's position),
    max pooling over the points, fully connected layers (Linear -> ReLU -> MCDropout, no
    BatchNorm on the pooled vector) and a linear map to `num_outputs` numbers.
    With `context_channels` > 0 the head also reads a per-pair input (B, context_channels),
    the network's motion features, through its own linear map `context_map` (no bias)
    added to the first fully connected layer's pre-activation (the output's when there are
    no fully connected layers). `context_map` starts at zero: the head computes what it
    would without the input until training moves it, and as a parameter of its own it can
    be given its own learning rate.

    The output layer starts small (weights x 0.01, zero bias) so that an untrained head
    predicts a zero mean and a unit covariance in the network's scaled units."""

    def __init__(self, c_in: int, point_mlp: Sequence[int], fc: Sequence[int],
                 num_outputs: int, batch_norm: bool, dropout_p: float, channel_masks: bool = False,
                 context_channels: int = 0):
        super().__init__()
        self.point_mlp = PointMLP(c_in, point_mlp, batch_norm, dropout_p, channel_masks)
        sizes: List[int] = [self.point_mlp.out_channels] + list(fc)
        self.fc = nn.ModuleList([LinearBlock(sizes[i], sizes[i + 1], False, dropout_p)
                                 for i in range(len(fc))])
        self.out = nn.Linear(sizes[-1], num_outputs)
        with torch.no_grad():
            self.out.weight.mul_(0.01)
            self.out.bias.zero_()
        self.context_channels = int(context_channels)
        if self.context_channels > 0:
            self.context_map: Optional[nn.Linear] = nn.Linear(
                self.context_channels, sizes[1] if len(fc) > 0 else num_outputs, bias=False)
            with torch.no_grad():
                self.context_map.weight.zero_()
        else:
            self.context_map = None

    def forward(self, x: Tensor, context: Optional[Tensor] = None) -> Tensor:
        """x (B, N, c_in), context (B, context_channels), None when context_channels is 0
        -> (B, num_outputs)."""
        return self._pool_and_regress(self.point_mlp(x), context)

    def first_layer_fixed(self, fixed: Tensor, offset: int) -> Tensor:
        """The first point-MLP layer's linear map of the input channels from `offset` on
        (`fixed` (B, N, c_in - offset)), bias included: the part of the first layer that
        does not depend on the channels before `offset`."""
        linear = self.point_mlp.blocks[0].linear
        return torch.nn.functional.linear(fixed, linear.weight[:, offset:], linear.bias)

    def from_first_layer_fixed(self, varying: Tensor, fixed_term: Tensor,
                               context: Optional[Tensor] = None) -> Tensor:
        """`forward` of the input [varying, fixed] given `first_layer_fixed(fixed, C)` for
        varying (B, N, C): the same function and the same masks in the same order."""
        x = varying
        shared = self.point_mlp.mask_shared_dim
        for i, block in enumerate(self.point_mlp.blocks):
            if i == 0:
                weight = block.linear.weight[:, :varying.shape[-1]]
                x = block.act(torch.matmul(x, weight.t()) + fixed_term, shared)
            else:
                x = block(x, shared)
        return self._pool_and_regress(x, context)

    def _pool_and_regress(self, point_features: Tensor, context: Optional[Tensor]) -> Tensor:
        pooled = point_features.amax(dim=1)
        context_term: Optional[Tensor] = None
        context_map = self.context_map
        if context_map is not None:
            if context is None or context.dim() != 2 or context.shape[1] != self.context_channels:
                raise ValueError("the head reads a context (B, " + str(self.context_channels) + ")")
            context_term = context_map(context.to(pooled.dtype))
        for i, block in enumerate(self.fc):
            if i == 0 and context_term is not None:
                pooled = block.act(block.linear(pooled) + context_term, -1)
            else:
                pooled = block(pooled)
        if len(self.fc) == 0 and context_term is not None:
            return self.out(pooled) + context_term
        return self.out(pooled)


def fold_batch_norm(model: nn.Module) -> nn.Module:
    """Fold every BatchNorm of `model` into the Linear in front of it, in place, for inference.

    In eval mode BatchNorm is the per-channel affine map y = s (x - mean) + beta with
    s = gamma / sqrt(running_var + eps). Every norm here follows a linear map of the layer's
    input: a LinearBlock's `linear`, or a SetConv's `first` layer (evaluated as a gathered
    point term minus a centre term, both linear in its weight, so scaling the weight's rows
    by s and mapping the bias b to s (b - mean) + beta folds the norm exactly). The norms are
    removed (set to None): the result computes what the eval-mode network computes, up to
    float rounding, and is for inference only (training it would train without BatchNorm).
    Returns `model`."""
    for module in model.modules():
        if isinstance(module, LinearBlock):
            _fold_into(module.linear, module.act)
        elif isinstance(module, SetConv):
            _fold_into(module.first, module.first_act)
    return model


def _fold_into(linear: nn.Linear, act: NormReLUDropout) -> None:
    norm = act.norm
    if norm is None:
        return
    if norm.training or norm.running_mean is None or norm.running_var is None:
        raise ValueError("fold_batch_norm needs BatchNorm layers in eval mode with running statistics")
    with torch.no_grad():
        scale = norm.weight / torch.sqrt(norm.running_var + norm.eps)
        linear.weight.mul_(scale.unsqueeze(1))
        linear.bias.copy_(scale * (linear.bias - norm.running_mean) + norm.bias)
    act.norm = None
