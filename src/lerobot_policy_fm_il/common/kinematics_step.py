"""The LeRobot processor step that computes the robot's frames and camera poses from its joints.

A real robot reports its joint positions (and a mobile base its odometry), not the poses of its frames:
``KinematicsProcessorStep`` turns ``observation.joints`` into ``observation.pose.<frame>`` for the robot's frames
(base, hands; ``world`` too) and ``observation.camera_pose.<camera>`` for the cameras the robot carries, by the
forward kinematics of fm-il's robot models (``fm_il.kinematics``), so that the depth-to-cloud and frame-transform
steps that follow it read only what a robot has. MuJoCo runs on the CPU: the joints are copied there and the
poses come back on the joints' device.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import ObservationProcessorStep, ProcessorStepRegistry

from fm_il.frames import JOINTS_KEY, camera_key_name, camera_pose_key, pose_key
from fm_il.kinematics import task_kinematics

WORLD_POSE = np.array([0, 0, 0, 1, 0, 0, 0], dtype=np.float64)


@ProcessorStepRegistry.register("fm_il_kinematics")
@dataclass
class KinematicsProcessorStep(ObservationProcessorStep):
    """``observation.joints`` ``(B, J)`` -> the robot's frame poses and its cameras' poses ``(B, 7)``."""

    task: str = "PickObject-v0"
    camera_mount: str | None = None

    def __post_init__(self) -> None:
        self._kinematics = task_kinematics(self.task, self.camera_mount)

    def keys(self) -> dict[str, str]:
        """What each pose ``RobotKinematics.poses`` returns becomes in the observation."""
        kin = self._kinematics
        frames = {
            name: pose_key(name) for name in kin.poses(np.zeros(len(kin.joints))) if name not in kin.cameras
        }
        return frames | {cam: camera_pose_key(camera_key_name(cam)) for cam in kin.cameras}

    def pose_keys(self) -> list[str]:
        """Every pose key the step writes (the robot's frames, ``world``, the cameras)."""
        return [*self.keys().values(), pose_key("world")]

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        kin = self._kinematics
        if JOINTS_KEY not in observation:
            raise KeyError(f"the observation has no {JOINTS_KEY!r} (the robot's joint positions: "
                           f"{', '.join(kin.joints)}); the kinematics step computes the frames from it: record the joints, or "
                           "evaluate a policy trained on RGB-D data with --env.observation=rgbd")  # fmt: skip
        joints = observation[JOINTS_KEY]
        batch = joints.reshape(1, -1) if joints.ndim == 1 else joints
        if batch.shape[-1] != len(kin.joints):
            raise ValueError(f"{JOINTS_KEY} must have {len(kin.joints)} values per row ({', '.join(kin.joints)}) "
                             f"for {self.task}, got shape {tuple(joints.shape)}")  # fmt: skip
        rows = [kin.poses(q) for q in batch.detach().to("cpu", torch.float64).numpy()]
        for name, key in self.keys().items():
            observation[key] = torch.as_tensor(np.stack([r[name] for r in rows]), dtype=torch.float32,
                                               device=joints.device)  # fmt: skip
        observation[pose_key("world")] = torch.as_tensor(WORLD_POSE, dtype=torch.float32,
                                                         device=joints.device).expand(len(rows), 7)  # fmt: skip
        return observation

    def get_config(self) -> dict[str, Any]:
        return {"task": self.task, "camera_mount": self.camera_mount}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        obs = features.get(PipelineFeatureType.OBSERVATION, {})
        for key in self.pose_keys():
            obs[key] = PolicyFeature(FeatureType.STATE, (7,))
        return features
