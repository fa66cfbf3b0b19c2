"""Point-cloud backbones shared by the fm-il policies."""

from lerobot_policy_fm_il.backbones.learned_se3 import LearnedSE3
from lerobot_policy_fm_il.backbones.mlp import MLP
from lerobot_policy_fm_il.backbones.pointnet import MultiFramePointNet, PointNet
from lerobot_policy_fm_il.backbones.sparse_conv import MultiFrameSparseResNet, SparseResNet10

BACKBONES = ("pointnet", "sparse_conv")

__all__ = [
    "BACKBONES", "LearnedSE3", "MLP", "MultiFramePointNet", "MultiFrameSparseResNet", "PointNet",
    "SparseResNet10",
]  # fmt: skip
