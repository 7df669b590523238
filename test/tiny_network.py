"""Tiny network configs for tests: the paper's topology (set convs, flow embedding, upconvs,
head) at a few thousand parameters, so that a forward pass, an export or a training step
takes milliseconds. One definition; tests vary it with NetworkConfig.replace."""
from __future__ import annotations

from dbicp_ros.model.network import FlowEmbeddingSpec, NetworkConfig, SetConvSpec, UpConvSpec

# Up to 1024 points per cloud, ball-query grouping; dropout from the regression layer on.
TINY = NetworkConfig(
    name="tiny",
    set_convs=(SetConvSpec(2.0, 0.5, 8, (8, 16)), SetConvSpec(4.0, 0.5, 8, (16, 16)),
               SetConvSpec(8.0, 0.5, 8, (16,)), SetConvSpec(16.0, 0.5, 4, (32,))),
    flow_embedding=FlowEmbeddingSpec(8, 4.0, (16, 16)),
    upconvs=(UpConvSpec(9.6, 4, (), (16,)), UpConvSpec(4.8, 4, (16,), (16,))),
    feature_propagation=(), regression_mlp=(16,), head_point_mlp=(16,), head_fc=(16,),
    dropout_p=0.2, dropout_start="regression", min_points=16, max_points=1024)

# The same for the node's 2048-point clouds: partition grouping in the first layer (a ball
# query over 2048 points is the slow part) and room for 4096 points.
TINY_2048 = TINY.replace(
    set_convs=(SetConvSpec(2.0, 0.25, 8, (8, 16), grouping="partition"),) + TINY.set_convs[1:],
    max_points=4096)
