"""The LeRobot processor step that estimates the target frame from RGB-D images (``fm_il.target_estimate``).

The FrameMiners' target frame is the ground-truth pose of the part to interact with; on the RGB-D path no
simulator gives it. ``EstimatedTargetProcessorStep`` takes the robot's own pixels out of every depth map (the
robot alone, placed by its joints, ray-cast through the same calibration: what the robot knows of its body),
back-projects the rest like ``fm_il_depth_to_cloud`` and writes ``observation.pose.target`` from the task's
rule (``TaskSpec.target_estimate``). It runs after ``fm_il_kinematics`` (camera and frame poses) and before
the frame transform.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from lerobot.configs.types import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import ObservationProcessorStep, ProcessorStepRegistry

from fm_il.errors import ConfigError
from fm_il.frames import GOAL_KEY, JOINTS_KEY, depth_key, pose_key
from fm_il.kinematics import task_kinematics
from fm_il.target_estimate import estimate_target_pose
from fm_il.tasks import task_spec
from lerobot_policy_fm_il.common.depth_to_cloud import DEPTH_UNITS, DepthToCloudProcessorStep, _depth_batch

ROBOT_TOLERANCE = 0.02  # metres: a pixel within this of the robot-alone depth (or behind it) shows the robot


@ProcessorStepRegistry.register("fm_il_estimated_target")
@dataclass
class EstimatedTargetProcessorStep(ObservationProcessorStep):
    """RGB-D images, joints and goal -> ``observation.pose.target`` ``(B, 7)``, estimated from the points.

    ``cameras``, ``min_z``, ``max_depth``, ``depth_unit``: as ``fm_il_depth_to_cloud``'s (the same calibration)."""

    task: str = "OpenCabinetDrawer-v0"
    camera_mount: str | None = None
    cameras: dict[str, dict] = field(default_factory=dict)
    min_z: float = 1e-3
    max_depth: float = 5.0
    depth_unit: str = "mm"

    def __post_init__(self) -> None:
        self._how = task_spec(self.task).target_estimate
        if self._how is None:
            raise ConfigError(f"{self.task} has no rule to estimate its target frame from points "
                              "(TaskSpec.target_estimate): train with the frames the robot gives (base, ee)")  # fmt: skip
        self._cloud = DepthToCloudProcessorStep(cameras=self.cameras, n_points=1, min_z=self.min_z,
                                                max_depth=self.max_depth, depth_unit=self.depth_unit)  # fmt: skip
        self._kinematics = task_kinematics(self.task, self.camera_mount)

    def robot_pixels(self, observation: dict[str, Any], row: int, batch: int) -> torch.Tensor:
        """``(M,)`` which of ``fused``'s pixels (cameras in order) show the robot itself. The robot-alone ray
        casting is MuJoCo's (CPU): joints, depth and poses go to the CPU for it, the mask comes back."""
        joints = observation[JOINTS_KEY].reshape(batch, -1)[row].detach().to("cpu", torch.float64).numpy()
        masks = []
        for name, intr in self._cloud._intrinsics.items():
            depth = _depth_batch(observation[depth_key(name)], name).detach().to("cpu", torch.float64)
            observed = depth[row].flatten().numpy() * DEPTH_UNITS[self.depth_unit]
            pose = self._cloud._camera_pose(observation, name, batch, depth)[row].numpy()
            robot = self._kinematics.robot_depth(joints, pose, intr, self.max_depth)
            masks.append(torch.from_numpy((robot > 0) & (robot <= observed + ROBOT_TOLERANCE)))
        return torch.cat(masks)

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        for key in (JOINTS_KEY, *([GOAL_KEY] if self._how.reference == "goal" else [])):
            if key not in observation:
                raise KeyError(
                    f"the observation has no {key!r}, which fm_il_estimated_target needs for {self.task}"
                )
        reference_key = GOAL_KEY if self._how.reference == "goal" else pose_key(self._how.reference)
        if reference_key not in observation or pose_key("base") not in observation:
            raise KeyError(f"the observation has no {reference_key!r} or {pose_key('base')!r}: run fm_il_kinematics "
                           "before fm_il_estimated_target")  # fmt: skip
        points, keep = self._cloud.fused(observation)
        poses = []
        for b in range(points.shape[0]):
            scene = keep[b].cpu() & ~self.robot_pixels(observation, b, points.shape[0])
            xyz = points[b, scene.to(points.device), :3]
            reference = observation[reference_key].reshape(points.shape[0], -1)[b, :3]
            base = observation[pose_key("base")].reshape(points.shape[0], 7)[b, :3]
            poses.append(estimate_target_pose(xyz, reference, base, self._how))
        observation[pose_key("target")] = torch.stack(poses).to(points.device)
        return observation

    def get_config(self) -> dict[str, Any]:
        return {"task": self.task, "camera_mount": self.camera_mount, "cameras": self.cameras, "min_z": self.min_z,
                "max_depth": self.max_depth, "depth_unit": self.depth_unit}  # fmt: skip

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        features.get(PipelineFeatureType.OBSERVATION, {})[pose_key("target")] = PolicyFeature(
            FeatureType.STATE, (7,)
        )
        return features
