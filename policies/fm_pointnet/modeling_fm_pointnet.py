"""Single-frame PointNet behaviour cloning (the paper's single-frame baseline)."""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor

from fm_il.frames import GOAL_KEY, POINT_CLOUD_KEY, frame_cloud_key, frame_goal_key
from fm_il.processors import check_point_cloud
from lerobot_policy_fm_il.backbones import MLP, PointNet
from lerobot_policy_fm_il.fm_pointnet.configuration_fm_pointnet import FMPointNetConfig


class FMPointNetPolicy(PreTrainedPolicy):
    config_class = FMPointNetConfig
    name = "fm_pointnet"

    def __init__(self, config: FMPointNetConfig, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        n_channels = config.input_features[POINT_CLOUD_KEY].shape[-1]
        state_dim = config.input_features[OBS_STATE].shape[0] + (3 if config.use_goal else 0)
        action_dim = config.output_features[ACTION].shape[0]
        self.backbone = PointNet(n_channels, config.point_mlp)
        self.action_head = MLP(self.backbone.out_dim + state_dim, config.action_mlp, action_dim,
                               last_init_scale=config.last_layer_init_scale)  # fmt: skip

    def get_optim_params(self):
        return self.parameters()

    def reset(self) -> None:
        """Stateless: nothing to clear between episodes."""

    def _inputs(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        cloud_key = frame_cloud_key(self.config.frame)
        if cloud_key not in batch:
            raise KeyError(
                f"{cloud_key!r} is missing: run the policy's preprocessor (it moves {POINT_CLOUD_KEY} into "
                f"the {self.config.frame!r} frame) before calling the policy"
            )
        cloud = batch[cloud_key]
        check_point_cloud(cloud, cloud_key)
        state = [batch[OBS_STATE]]
        if self.config.use_goal:
            state.append(batch[frame_goal_key(self.config.frame)] if GOAL_KEY in batch else batch[GOAL_KEY])
        return cloud, torch.cat(state, dim=-1)

    def _predict(self, batch: dict[str, Tensor]) -> Tensor:
        cloud, state = self._inputs(batch)
        return self.action_head(torch.cat([self.backbone(cloud), state], dim=-1))

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        pred = self._predict(batch)
        loss = F.mse_loss(pred, batch[ACTION])
        return loss, {"mse": loss.item()}

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        return self._predict(batch).unsqueeze(1)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        return self._predict(batch)
