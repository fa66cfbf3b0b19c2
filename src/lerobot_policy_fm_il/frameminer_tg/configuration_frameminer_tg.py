"""Config of FrameMiner-TransformerGroup (FM-TG)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lerobot.configs import PreTrainedConfig
from lerobot.utils.constants import ACTION

from fm_il.actions import check_action_groups, groups_from_action_names
from fm_il.errors import ConfigError
from lerobot_policy_fm_il.common.frameminer_config import FrameMinerConfig


@PreTrainedConfig.register_subclass("frameminer_tg")
@dataclass
class FrameMinerTGConfig(FrameMinerConfig):
    """Per-frame feature tokens plus one learned query token per action group through a post-LN
    Transformer encoder (3 layers, width 300, FFN 1024, dropout 0.1); each group's action dimensions
    come from an MLP on its own token.

    ``action_groups`` (``{"arm": [0, 1, 2], "gripper": [3]}``) is read from the dataset's action names
    (``<group>.<k>``, written by ``fm-il generate``) when left empty. ``n_heads`` is 6, not the paper's 8:
    PyTorch's attention needs the width (300) to be divisible by the number of heads.
    """

    action_groups: dict[str, list[int]] = field(default_factory=dict)
    d_model: int = 300
    n_heads: int = 6
    n_layers: int = 3
    dim_feedforward: int = 1024
    dropout: float = 0.1
    optimizer_lr: float = 1e-4  # the paper: 3e-4 was unstable for FM-TG

    def __post_init__(self):
        super().__post_init__()
        if self.d_model % self.n_heads:
            raise ConfigError(f"d_model={self.d_model} must be divisible by n_heads={self.n_heads}")

    def set_dataset_feature_metadata(self, features: dict[str, Any]) -> None:
        """Called by LeRobot's ``make_policy`` with the dataset's features: take the groups from the
        action names unless they were given explicitly (and, from an RGB-D dataset, what the base needs)."""
        super().set_dataset_feature_metadata(features)
        if not self.action_groups:
            names = (features.get(ACTION) or {}).get("names")
            if names:
                self.action_groups = groups_from_action_names(names)

    def validate_features(self) -> None:
        super().validate_features()
        action_dim = self.output_features[ACTION].shape[0]
        if not self.action_groups:
            raise ValueError(
                "frameminer_tg needs action groups: train from a dataset written by `fm-il generate` (its "
                'action names say the groups) or pass --policy.action_groups=\'{"arm": [0, 1, 2], '
                '"gripper": [3]}\''
            )
        check_action_groups(self.action_groups, action_dim)
