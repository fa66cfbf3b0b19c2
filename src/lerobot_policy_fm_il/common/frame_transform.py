"""LeRobot processor steps that re-express the stored point cloud in candidate frames.

The dataset stores one fused cloud in the capture (world) frame plus every candidate frame's pose.
``FrameTransformProcessorStep`` adds the cloud in each requested frame, ``observation.point_cloud.frames``
``(B, F, N, C)`` (xyz moved into the frame, rgb and segmentation kept), and the goal in each,
``observation.goal_pos.frames`` ``(B, F, 3)``: the layout the policies' encoder reads as it is.
It runs inside the policy's preprocessor, before any normalisation, so a per-channel normaliser never
sees (or distorts) the frame-dependent coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from lerobot.configs.types import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import ObservationProcessorStep, ProcessorStepRegistry

from fm_il import se3
from fm_il.frames import (
    FRAME_CLOUDS_KEY,
    FRAME_GOALS_KEY,
    GOAL_KEY,
    POINT_CLOUD_KEY,
    check_frames,
    pose_key,
    posed_frames,
)


def check_point_cloud(pc: Any, key: str = POINT_CLOUD_KEY) -> None:
    """Raise a clear error for a cloud that is not a finite ``(B, N, C >= 3)`` tensor."""
    if not isinstance(pc, torch.Tensor):
        raise TypeError(f"{key} must be a torch.Tensor, got {type(pc).__name__}")
    if pc.ndim != 3 or pc.shape[-1] < 3:
        raise ValueError(f"{key} must have shape (batch, n_points, channels >= 3), got {tuple(pc.shape)}")
    # One reduction instead of isfinite's four elementwise passes (a NaN or inf anywhere makes the sum
    # non-finite); only then the exact check, which also lets a sum that merely overflowed pass.
    if not torch.isfinite(pc.sum()) and not torch.isfinite(pc).all():
        bad = (~torch.isfinite(pc)).any(dim=-1).any(dim=-1).nonzero().flatten().tolist()
        raise ValueError(f"{key} contains NaN or inf values (batch rows {bad[:8]})")


@ProcessorStepRegistry.register("fm_il_frame_transform")
@dataclass
class FrameTransformProcessorStep(ObservationProcessorStep):
    """Point cloud (and goal) from the capture frame into each of ``frames``."""

    frames: list[str] = field(default_factory=lambda: ["ee"])
    point_cloud_key: str = POINT_CLOUD_KEY
    goal_key: str = GOAL_KEY

    def __post_init__(self) -> None:
        self.frames = list(self.frames)
        check_frames(self.frames)

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        if self.point_cloud_key not in observation:
            raise KeyError(
                f"the observation has no {self.point_cloud_key!r} (keys: {sorted(observation)}); "
                "fm-il policies need the fused point cloud"
            )
        pc = observation[self.point_cloud_key]
        if isinstance(pc, torch.Tensor) and pc.ndim == 2:
            pc = pc.unsqueeze(0)
        check_point_cloud(pc, self.point_cloud_key)
        goal = observation.get(self.goal_key)
        poses = []
        for frame in self.frames:
            key = pose_key(frame)
            if key not in observation:
                have = posed_frames(observation)
                raise KeyError(
                    f"frame {frame!r} needs {key!r}, which the observation lacks; it has poses for {have}"
                )
            pose = observation[key]
            if pose.shape != (pc.shape[0], 7):
                raise ValueError(
                    f"{key} must have shape ({pc.shape[0]}, 7) [xyz + wxyz quaternion], got {tuple(pose.shape)}"
                )
            poses.append(pose)
        # All frames in one batched op (F, B, ...): at batch 1 the per-op overhead is the cost.
        pose = torch.stack(poses).to(pc.dtype)
        rot = se3.quat_to_matrix(pose[..., 3:7])  # once per frame, for the cloud and the goal
        xyz = se3.points_to_frame(pc[..., :3], pose, rot)  # (F, B, N, 3)
        rest = pc[..., 3:].expand(len(self.frames), *pc.shape[:-1], pc.shape[-1] - 3)
        # (F, B, ...) in memory, seen batch first: the encoder's transpose back is free.
        observation[FRAME_CLOUDS_KEY] = torch.cat([xyz, rest], dim=-1).transpose(0, 1)
        if goal is not None:
            goals = se3.points_to_frame(goal.to(pc.dtype).reshape(pc.shape[0], 1, 3), pose, rot)[:, :, 0]
            observation[FRAME_GOALS_KEY] = goals.transpose(0, 1)
        return observation

    def get_config(self) -> dict[str, Any]:
        return {"frames": self.frames, "point_cloud_key": self.point_cloud_key, "goal_key": self.goal_key}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        obs = features.get(PipelineFeatureType.OBSERVATION, {})
        if self.point_cloud_key in obs:
            n = len(self.frames)
            obs[FRAME_CLOUDS_KEY] = PolicyFeature(FeatureType.STATE, (n, *obs[self.point_cloud_key].shape))
            if self.goal_key in obs:
                obs[FRAME_GOALS_KEY] = PolicyFeature(FeatureType.STATE, (n, 3))
        return features
