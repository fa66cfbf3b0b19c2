"""Pre/post-processors of every fm-il policy: frame transform first, then normalise state and action only."""

from __future__ import annotations

import torch
from lerobot.processor import NormalizerProcessorStep
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_policy_fm_il.common.config import PointCloudPolicyConfig
from lerobot_policy_fm_il.common.depth_to_cloud import DepthToCloudProcessorStep
from lerobot_policy_fm_il.common.frame_transform import FrameTransformProcessorStep
from lerobot_policy_fm_il.common.kinematics_step import KinematicsProcessorStep
from lerobot_policy_fm_il.common.target_step import EstimatedTargetProcessorStep

NORMALISED_KEYS = (OBS_STATE, ACTION)


def cloud_from_rgbd_steps(config: PointCloudPolicyConfig) -> list:
    """For a policy trained on RGB-D data (``config.rgbd``): the robot's frames and cameras from its joints,
    the cloud from the depth maps and, for a policy with the target frame, that frame estimated from the
    points; none for point-cloud data."""
    if config.rgbd is None:
        return []
    settings, min_z = config.rgbd, config.rgbd["ground_z"] + 1e-3
    steps = [
        KinematicsProcessorStep(**settings["kinematics"]),
        DepthToCloudProcessorStep(
            cameras=settings["cameras"],
            n_points=config.rgbd_points,
            min_z=min_z,
            sampling=config.rgbd_sampling,
        ),
    ]
    if "target" in config.policy_frames():  # no simulator pose: estimated from the points
        steps.append(
            EstimatedTargetProcessorStep(**settings["kinematics"], cameras=settings["cameras"], min_z=min_z)
        )
    return steps


def make_point_cloud_processors(
    config: PointCloudPolicyConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
):
    steps = make_default_policy_processor_steps(config, dataset_stats)
    features = {**config.input_features, **config.output_features}
    normalize = NormalizerProcessorStep(
        features={k: v for k, v in features.items() if k in NORMALISED_KEYS},
        norm_map=config.normalization_mapping,
        stats=dataset_stats,
    )
    return make_policy_processor_pipelines(
        input_steps=[
            steps.rename_observations,
            steps.add_batch_dim,
            steps.to_device,
            *cloud_from_rgbd_steps(config),
            FrameTransformProcessorStep(frames=list(config.policy_frames())),
            normalize,
        ],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )
