"""Pre/post-processors of ``fm_pointnet``: frame transform first, then normalise state and action only."""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import NormalizerProcessorStep
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines
from lerobot.utils.constants import ACTION, OBS_STATE

from fm_il.processors import FrameTransformProcessorStep
from lerobot_policy_fm_il.fm_pointnet.configuration_fm_pointnet import FMPointNetConfig

NORMALISED_KEYS = (OBS_STATE, ACTION)


def make_fm_pointnet_pre_post_processors(
    config: FMPointNetConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    **kwargs: Any,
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
            FrameTransformProcessorStep(frames=[config.frame]),
            normalize,
        ],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )
