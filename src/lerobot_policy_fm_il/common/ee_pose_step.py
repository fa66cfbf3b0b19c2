"""A URDF robot's end-effector frame for the FrameMiners, from LeRobot's own forward kinematics.

LeRobot computes a URDF arm's end-effector pose from its joints with ``ForwardKinematicsJointsToEEObservation``
(``lerobot.robots.so_follower.robot_kinematic_processor``, placo): it writes ``ee.x, ee.y, ee.z`` (metres) and
``ee.wx, ee.wy, ee.wz`` (a rotation vector) into the robot's observation. ``EEPoseProcessorStep`` turns those six
numbers into the pose the frame-transform step reads, ``observation.pose.<frame>`` ``[x, y, z, qw, qx, qy, qz]``,
so a robot's processor chain is LeRobot's FK step, this step, then the policy's preprocessor (depth -> cloud,
frame transform). fm-il's own robots use ``fm_il_kinematics`` (their MJCF) instead.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import ObservationProcessorStep, ProcessorStepRegistry

from fm_il import se3
from fm_il.errors import ConfigError
from fm_il.frames import pose_key

EE_KEYS = ("x", "y", "z", "wx", "wy", "wz")  # what LeRobot's FK step writes, under ``<prefix>.``


@ProcessorStepRegistry.register("fm_il_ee_pose")
@dataclass
class EEPoseProcessorStep(ObservationProcessorStep):
    """``<prefix>.x .. <prefix>.wz`` (LeRobot's FK step) -> ``observation.pose.<frame>`` (float32, ``(7,)``, or
    ``(B, 7)`` when the values come batched). ``keep_source``: leave LeRobot's six keys in the observation."""

    frame: str = "ee"
    prefix: str = "ee"
    keep_source: bool = True

    def __post_init__(self) -> None:
        if not self.frame or not self.prefix:
            raise ConfigError("fm_il_ee_pose needs a frame name and the FK step's key prefix (e.g. 'ee')")

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        keys = [f"{self.prefix}.{k}" for k in EE_KEYS]
        missing = [k for k in keys if k not in observation]
        if missing:
            raise KeyError(f"the observation has no {', '.join(missing)}: run LeRobot's "
                           "ForwardKinematicsJointsToEEObservation (the robot's URDF) before fm_il_ee_pose")  # fmt: skip
        values = [torch.as_tensor(observation[k], dtype=torch.float64) for k in keys]
        v = torch.stack(values, dim=-1)
        if not torch.isfinite(v).all():
            raise ValueError(f"{', '.join(keys)} hold a NaN or inf: check the joint readings and the URDF")
        rot = se3.axis_angle_to_matrix(v[..., 3:].reshape(-1, 3))
        mat = torch.eye(4, dtype=torch.float64).repeat(len(rot), 1, 1)
        mat[:, :3, :3], mat[:, :3, 3] = rot, v[..., :3].reshape(-1, 3)
        pose = torch.as_tensor(np.stack([se3.matrix_to_pose(m) for m in mat.numpy()]), dtype=torch.float32)
        observation[pose_key(self.frame)] = pose.reshape(*v.shape[:-1], 7)
        if not self.keep_source:
            for k in keys:
                observation.pop(k)
        return observation

    def get_config(self) -> dict[str, Any]:
        return {"frame": self.frame, "prefix": self.prefix, "keep_source": self.keep_source}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        obs = features.get(PipelineFeatureType.OBSERVATION, {})
        if not self.keep_source:
            for k in EE_KEYS:
                obs.pop(f"{self.prefix}.{k}", None)
        obs[pose_key(self.frame)] = PolicyFeature(FeatureType.STATE, (7,))
        return features
