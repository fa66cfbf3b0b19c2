"""Behaviour-cloning skeleton shared by the fm-il policies: encoder -> action head -> MSE."""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION
from torch import Tensor

from lerobot_policy_fm_il.common.config import PointCloudPolicyConfig
from lerobot_policy_fm_il.common.encoder import MultiFrameEncoder


class PointCloudPolicy(PreTrainedPolicy):
    """Subclasses build ``self.head`` in ``build_head`` and map ``(B, F, D)`` features to ``(B, A)``
    actions in ``head_forward`` (normalised action space, no squashing: BC regresses it directly)."""

    config_class = PointCloudPolicyConfig
    name = "fm_il_point_cloud"

    def __init__(self, config: PointCloudPolicyConfig, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.action_dim = config.output_features[ACTION].shape[0]
        self.encoder = MultiFrameEncoder(config)
        self.build_head()

    def build_head(self) -> None:
        raise NotImplementedError

    def head_forward(self, features: Tensor) -> Tensor:
        raise NotImplementedError

    def get_optim_params(self):
        return self.parameters()

    def reset(self) -> None:
        """Stateless: nothing to clear between episodes."""

    def predict(self, batch: dict[str, Tensor]) -> Tensor:
        """Normalised action ``(B, A)`` from a preprocessed batch."""
        return self.head_forward(self.encoder(batch))

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        pred = self.predict(batch)
        loss = F.mse_loss(pred, batch[ACTION])
        return loss, {"mse": loss.item(), **self.train_info()}

    def train_info(self) -> dict[str, float]:
        """Extra scalars for the training log."""
        return {}

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        return self.predict(batch).unsqueeze(1)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        return self.predict(batch)
