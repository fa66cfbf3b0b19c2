"""Pre/post-processors of ``frameminer_ma`` (shared fm-il pipeline: clouds into every frame, then
normalisation of state and action)."""

from __future__ import annotations

from typing import Any

import torch

from lerobot_policy_fm_il.common.processor import make_point_cloud_processors
from lerobot_policy_fm_il.frameminer_ma.configuration_frameminer_ma import FrameMinerMAConfig


def make_frameminer_ma_pre_post_processors(
    config: FrameMinerMAConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None, **kwargs: Any
):
    return make_point_cloud_processors(config, dataset_stats)
