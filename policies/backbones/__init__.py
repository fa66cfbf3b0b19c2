"""Point-cloud backbones shared by the fm-il policies."""

from lerobot_policy_fm_il.backbones.mlp import MLP
from lerobot_policy_fm_il.backbones.pointnet import PointNet

__all__ = ["MLP", "PointNet"]
