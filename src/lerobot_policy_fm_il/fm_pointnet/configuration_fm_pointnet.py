"""Config of the single-frame BC policy (the paper's single-frame baseline): the frame is a config field."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig

from lerobot_policy_fm_il.common.config import PointCloudPolicyConfig


@PreTrainedConfig.register_subclass("fm_pointnet")
@dataclass
class FMPointNetConfig(PointCloudPolicyConfig):
    """One backbone on the cloud in ``frame`` (``--policy.frame=ee``), state late, action MLP [192, 128].
    The name is historical: ``--policy.backbone=sparse_conv`` swaps the PointNet for SparseResNet10."""

    frame: str = "ee"

    def policy_frames(self) -> list[str]:
        return [self.frame]
