"""Config of FrameMiner-FeatureConcat (FM-FC)."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig

from lerobot_policy_fm_il.common.frameminer_config import FrameMinerConfig


@PreTrainedConfig.register_subclass("frameminer_fc")
@dataclass
class FrameMinerFCConfig(FrameMinerConfig):
    """One backbone per frame; all frames' features (each with the state) concatenated; one action MLP."""
