"""Pre/post-processors of ``frameminer_fc`` (shared fm-il pipeline: clouds into every frame, then
normalisation of state and action)."""

from __future__ import annotations

from typing import Any

import torch

from lerobot_policy_fm_il.common.processor import make_point_cloud_processors
from lerobot_policy_fm_il.frameminer_fc.configuration_frameminer_fc import FrameMinerFCConfig


def make_frameminer_fc_pre_post_processors(
    config: FrameMinerFCConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None, **kwargs: Any
):
    return make_point_cloud_processors(config, dataset_stats)
