"""FrameMiner-FeatureConcat: per-frame features concatenated into one action MLP."""

from __future__ import annotations

from torch import Tensor

from lerobot_policy_fm_il.backbones import MLP
from lerobot_policy_fm_il.common.policy import PointCloudPolicy
from lerobot_policy_fm_il.frameminer_fc.configuration_frameminer_fc import FrameMinerFCConfig


class FrameMinerFCPolicy(PointCloudPolicy):
    config_class = FrameMinerFCConfig
    name = "frameminer_fc"

    def build_head(self) -> None:
        n_in = len(self.config.frames) * self.encoder.feature_dim
        self.action_head = MLP(n_in, self.config.action_mlp, self.out_dim,
                               last_init_scale=self.config.last_layer_init_scale)  # fmt: skip

    def head_forward(self, features: Tensor) -> Tensor:
        return self.action_head(features.flatten(1))
