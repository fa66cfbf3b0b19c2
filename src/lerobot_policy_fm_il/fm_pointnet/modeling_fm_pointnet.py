"""Single-frame point-cloud behaviour cloning (the paper's single-frame baseline)."""

from __future__ import annotations

from torch import Tensor

from lerobot_policy_fm_il.backbones import MLP
from lerobot_policy_fm_il.common.policy import PointCloudPolicy
from lerobot_policy_fm_il.fm_pointnet.configuration_fm_pointnet import FMPointNetConfig


class FMPointNetPolicy(PointCloudPolicy):
    config_class = FMPointNetConfig
    name = "fm_pointnet"

    def build_head(self) -> None:
        self.action_head = MLP(self.encoder.feature_dim, self.config.action_mlp, self.out_dim,
                               last_init_scale=self.config.last_layer_init_scale)  # fmt: skip

    def head_forward(self, features: Tensor) -> Tensor:
        return self.action_head(features[:, 0])
