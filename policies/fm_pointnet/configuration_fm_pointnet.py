"""Config of the single-frame PointNet BC policy: which frame it sees is a config field."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamConfig
from lerobot.utils.constants import ACTION, OBS_STATE

from fm_il.frames import GOAL_KEY, POINT_CLOUD_KEY, check_frames, pose_key


@PreTrainedConfig.register_subclass("fm_pointnet")
@dataclass
class FMPointNetConfig(PreTrainedConfig):
    """PointNet [64, 128, 300] (LayerNorm, ReLU, max-pool) on the cloud in ``frame``; robot state
    (and the goal, expressed in the same frame) concatenated after pooling; action MLP [192, 128]."""

    frame: str = "ee"
    point_mlp: list[int] = field(default_factory=lambda: [64, 128, 300])
    action_mlp: list[int] = field(default_factory=lambda: [192, 128])
    use_goal: bool = True
    last_layer_init_scale: float = 0.01
    optimizer_lr: float = 3e-4
    optimizer_weight_decay: float = 0.0
    # Only the frame-independent robot state and the action are normalised. The cloud and the goal
    # are frame-dependent: per-channel stats computed in the capture frame would be wrong after the
    # frame transform, so they are passed through as they are (see the processor).
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )

    def __post_init__(self):
        super().__post_init__()
        check_frames([self.frame])

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamConfig:
        return AdamConfig(lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay)

    def get_scheduler_preset(self) -> None:
        return None

    def required_inputs(self) -> list[str]:
        keys = [POINT_CLOUD_KEY, OBS_STATE, pose_key(self.frame)]
        return keys + ([GOAL_KEY] if self.use_goal else [])

    def validate_features(self) -> None:
        """Every input the policy reads must be in ``input_features``; the action must be there too."""
        have = set(self.input_features or {})
        missing = [k for k in self.required_inputs() if k not in have]
        if missing:
            frames = sorted(
                k.removeprefix("observation.pose.") for k in have if k.startswith("observation.pose.")
            )
            raise ValueError(
                f"{self.type} (frame={self.frame!r}) needs the features {missing}, which the dataset/env "
                f"does not provide (it has {sorted(have)}; frames with poses: {frames})"
            )
        if ACTION not in (self.output_features or {}):
            raise ValueError(f"{self.type} needs an {ACTION!r} output feature")
        pc_shape = self.input_features[POINT_CLOUD_KEY].shape
        if len(pc_shape) != 2 or pc_shape[1] < 3:
            raise ValueError(
                f"{POINT_CLOUD_KEY} must have shape (n_points, channels >= 3), got {tuple(pc_shape)}"
            )
