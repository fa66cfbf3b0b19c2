"""Pre/post-processors of every fm-il policy: frame transform first, then normalise state and action only."""

from __future__ import annotations

import torch
from lerobot.processor import NormalizerProcessorStep
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_policy_fm_il.common.config import PointCloudPolicyConfig
from lerobot_policy_fm_il.common.frame_transform import FrameTransformProcessorStep

NORMALISED_KEYS = (OBS_STATE, ACTION)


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
            FrameTransformProcessorStep(frames=list(config.policy_frames())),
            normalize,
        ],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )
