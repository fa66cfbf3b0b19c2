"""Clouds in several frames -> one feature vector per frame, with the robot state concatenated late."""

from __future__ import annotations

import torch
from lerobot.utils.constants import OBS_STATE
from torch import Tensor, nn

from fm_il.frames import FRAME_CLOUDS_KEY, FRAME_GOALS_KEY, GOAL_KEY, POINT_CLOUD_KEY
from lerobot_policy_fm_il.backbones import LearnedSE3, MultiFramePointNet, MultiFrameSparseResNet
from lerobot_policy_fm_il.common.config import PointCloudPolicyConfig

XYZ_RGB = 6  # a cloud's channels before its segmentation ones


class MultiFrameEncoder(nn.Module):
    """``batch`` -> ``(B, F, feature_dim)``: per frame, backbone(cloud in that frame) ++ state ++ goal in
    that frame ("late state": the state joins after pooling, as in the paper)."""

    def __init__(self, config: PointCloudPolicyConfig):
        super().__init__()
        self.frames = list(config.policy_frames())
        self.use_goal = config.use_goal
        self.geometry_scale = config.geometry_scale
        n_frames, n_ch = len(self.frames), config.input_features[POINT_CLOUD_KEY].shape[-1]
        # without segmentation the backbone reads xyz and rgb (the first 6 channels) only
        self.channels = n_ch if config.segmentation else min(n_ch, XYZ_RGB)
        n_ch = self.channels
        impl = config.pointnet_impl
        self.se3 = LearnedSE3(n_frames, n_ch, impl=impl) if config.learned_se3 else None
        if config.backbone == "pointnet":
            self.backbone = MultiFramePointNet(n_frames, n_ch, config.point_mlp, impl=impl)
        else:
            # voxel_size is in metres: in the scaled unit it is voxel_size * geometry_scale
            voxel = config.voxel_size * config.geometry_scale
            self.backbone = MultiFrameSparseResNet(n_frames, n_ch, config.sparse_channels, voxel)
        self.robot_state_dim = config.input_features[OBS_STATE].shape[0]
        self.state_dim = self.robot_state_dim + (3 if config.use_goal else 0)  # per frame: state ++ goal
        self.feature_dim = self.backbone.out_dim + self.state_dim

    def inputs(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """Clouds ``(F, B, N, C)`` and per-frame low-dim inputs ``(F, B, S)`` from a preprocessed batch
        (xyz and goal multiplied by ``geometry_scale``). The preprocessor checked the cloud (finite, its
        shape) before moving it into the frames."""
        if FRAME_CLOUDS_KEY not in batch:
            raise KeyError(
                f"{FRAME_CLOUDS_KEY!r} is missing: run the policy's preprocessor (it moves {POINT_CLOUD_KEY} into "
                f"the frames {self.frames}) before calling the policy"
            )
        clouds = batch[FRAME_CLOUDS_KEY]
        if clouds.ndim != 4 or clouds.shape[1] != len(self.frames):
            raise ValueError(
                f"{FRAME_CLOUDS_KEY} must have shape (batch, {len(self.frames)} frames {self.frames}, points, "
                f"channels), got {tuple(clouds.shape)}: preprocess with this policy's own processor"
            )
        clouds = clouds.transpose(0, 1)  # (F, B, N, C), as the processor laid it out in memory
        if clouds.shape[-1] > self.channels:  # segmentation=False
            clouds = clouds[..., : self.channels].contiguous()
        state = batch[OBS_STATE].expand(len(self.frames), *batch[OBS_STATE].shape)
        if self.use_goal:
            if FRAME_GOALS_KEY not in batch:
                raise KeyError(
                    f"{FRAME_GOALS_KEY!r} is missing: the batch has no {GOAL_KEY!r} to move into the frames"
                )
            state = torch.cat([state, batch[FRAME_GOALS_KEY].transpose(0, 1) * self.geometry_scale], dim=-1)
        if self.geometry_scale != 1.0:
            clouds = torch.cat([clouds[..., :3] * self.geometry_scale, clouds[..., 3:]], dim=-1)
        return clouds, state

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        clouds, states = self.inputs(batch)
        if self.se3 is not None:
            clouds = self.se3(clouds)
        feats = self.backbone(clouds)  # (F, B, D)
        return torch.cat([feats, states], dim=-1).transpose(0, 1)  # (B, F, D + S)
