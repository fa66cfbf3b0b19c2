"""Pre/post-processors of ``fm_pointnet`` (shared fm-il pipeline: frame transform, then normalisation)."""

from __future__ import annotations

from typing import Any

import torch

from lerobot_policy_fm_il.common.processor import make_point_cloud_processors
from lerobot_policy_fm_il.fm_pointnet.configuration_fm_pointnet import FMPointNetConfig


def make_fm_pointnet_pre_post_processors(
    config: FMPointNetConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None, **kwargs: Any
):
    return make_point_cloud_processors(config, dataset_stats)
