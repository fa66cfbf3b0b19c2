"""Clouds in several frames -> one feature vector per frame, with the robot state concatenated late."""

from __future__ import annotations

import torch
from lerobot.utils.constants import OBS_STATE
from torch import Tensor, nn

from fm_il.frames import GOAL_KEY, POINT_CLOUD_KEY, frame_cloud_key, frame_goal_key
from lerobot_policy_fm_il.backbones import LearnedSE3, MultiFramePointNet, MultiFrameSparseResNet
from lerobot_policy_fm_il.common.config import PointCloudPolicyConfig
from lerobot_policy_fm_il.common.frame_transform import check_point_cloud


class MultiFrameEncoder(nn.Module):
    """``batch`` -> ``(B, F, feature_dim)``: per frame, backbone(cloud in that frame) ++ state ++ goal in
    that frame ("late state": the state joins after pooling, as in the paper)."""

    def __init__(self, config: PointCloudPolicyConfig):
        super().__init__()
        self.frames = list(config.policy_frames())
        self.use_goal = config.use_goal
        self.geometry_scale = config.geometry_scale
        n_frames, n_ch = len(self.frames), config.input_features[POINT_CLOUD_KEY].shape[-1]
        impl = config.pointnet_impl
        self.se3 = LearnedSE3(n_frames, n_ch, impl=impl) if config.learned_se3 else None
        if config.backbone == "pointnet":
            self.backbone = MultiFramePointNet(n_frames, n_ch, config.point_mlp, impl=impl)
        else:
            # voxel_size is in metres: in the scaled unit it is voxel_size * geometry_scale
            voxel = config.voxel_size * config.geometry_scale
            self.backbone = MultiFrameSparseResNet(n_frames, n_ch, config.sparse_channels, voxel)
        self.state_dim = config.input_features[OBS_STATE].shape[0] + (3 if config.use_goal else 0)
        self.feature_dim = self.backbone.out_dim + self.state_dim

    def inputs(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """Clouds ``(F, B, N, C)`` and per-frame low-dim inputs ``(F, B, S)`` from a preprocessed batch
        (xyz and goal multiplied by ``geometry_scale``)."""
        clouds, states = [], []
        for frame in self.frames:
            key = frame_cloud_key(frame)
            if key not in batch:
                raise KeyError(
                    f"{key!r} is missing: run the policy's preprocessor (it moves {POINT_CLOUD_KEY} into "
                    f"the frames {self.frames}) before calling the policy"
                )
            if batch[key].ndim != 3:
                check_point_cloud(batch[key], key)  # raises the shape error
            clouds.append(batch[key])
            state = [batch[OBS_STATE]]
            if self.use_goal:
                goal_key = frame_goal_key(frame)
                if goal_key not in batch:
                    raise KeyError(
                        f"{goal_key!r} is missing: the batch has no {GOAL_KEY!r} to move into {frame!r}"
                    )
                state.append(batch[goal_key] * self.geometry_scale)
            states.append(torch.cat(state, dim=-1))
        try:
            stacked = torch.stack(clouds)
        except RuntimeError as exc:
            shapes = {f: tuple(c.shape) for f, c in zip(self.frames, clouds, strict=True)}
            raise ValueError(f"the frames' point clouds differ in shape: {shapes}") from exc
        check_point_cloud(stacked.flatten(0, 1), "the frames' point clouds")  # one finiteness pass
        if self.geometry_scale != 1.0:
            stacked = torch.cat([stacked[..., :3] * self.geometry_scale, stacked[..., 3:]], dim=-1)
        return stacked, torch.stack(states)

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        clouds, states = self.inputs(batch)
        if self.se3 is not None:
            clouds = self.se3(clouds)
        feats = self.backbone(clouds)  # (F, B, D)
        return torch.cat([feats, states], dim=-1).transpose(0, 1)  # (B, F, D + S)
