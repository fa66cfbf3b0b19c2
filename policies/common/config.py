"""Config fields shared by every fm-il point-cloud policy (single-frame and FrameMiners)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamConfig, OptimizerConfig
from lerobot.utils.constants import ACTION, OBS_STATE

from fm_il.frames import GOAL_KEY, POINT_CLOUD_KEY, check_frames, pose_key
from lerobot_policy_fm_il.backbones import BACKBONES


@OptimizerConfig.register_subclass("fm_il_adam")
@dataclass
class ForeachAdamConfig(AdamConfig):
    """LeRobot's Adam with PyTorch's multi-tensor (``foreach``) implementation. On the CPU, torch picks
    the per-tensor loop, about a dozen small ops per parameter tensor (~5 % of an FM-MA step); foreach
    gives the same updates bit for bit (tested), faster. (``fused=True`` is faster still but only equal
    to rounding, so checkpoints would no longer match runs made with LeRobot's ``adam``.)"""

    def build(self, params) -> torch.optim.Optimizer:
        kwargs = asdict(self)
        kwargs.pop("grad_clip_norm")
        return torch.optim.Adam(params, foreach=True, **kwargs)


@dataclass
class PointCloudPolicyConfig(PreTrainedConfig):
    """Backbone per frame (``pointnet`` [64, 128, 300] or ``sparse_conv`` SparseResNet10), robot state (and
    the goal, expressed in each frame) concatenated after pooling, MLP heads [192, 128]."""

    backbone: str = "pointnet"
    point_mlp: list[int] = field(default_factory=lambda: [64, 128, 300])
    sparse_channels: list[int] = field(default_factory=lambda: [64, 128, 256, 512])
    voxel_size: float = 0.05
    action_mlp: list[int] = field(default_factory=lambda: [192, 128])
    use_goal: bool = True
    # The paper's ablation: a small network predicts a rigid transform applied before the backbone.
    learned_se3: bool = False
    # PointNet only: the fused C++ forward kernel + backward through the max-pool winners only (exact to
    # float rounding); False runs the plain autograd reference. bf16: the fast forward pass's matmuls
    # after the first layer in bfloat16 on AMX, float32 accumulation (faster, approximate).
    fast_backbone: bool = True
    bf16: bool = False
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

    def policy_frames(self) -> list[str]:
        """The frames whose clouds the policy reads, in order."""
        raise NotImplementedError

    def __post_init__(self):
        super().__post_init__()
        check_frames(self.policy_frames())
        if len(set(self.policy_frames())) != len(self.policy_frames()):
            raise ValueError(f"frames must be distinct, got {self.policy_frames()}")
        if self.backbone not in BACKBONES:
            raise ValueError(f"unknown backbone {self.backbone!r}; choose one of {list(BACKBONES)}")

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
        return ForeachAdamConfig(lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay)

    def get_scheduler_preset(self) -> None:
        return None

    def required_inputs(self) -> list[str]:
        keys = [POINT_CLOUD_KEY, OBS_STATE] + [pose_key(f) for f in self.policy_frames()]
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
                f"{self.type} (frames={self.policy_frames()}) needs the features {missing}, which the "
                f"dataset/env does not provide (it has {sorted(have)}; frames with poses: {frames})"
            )
        if ACTION not in (self.output_features or {}):
            raise ValueError(f"{self.type} needs an {ACTION!r} output feature")
        pc_shape = self.input_features[POINT_CLOUD_KEY].shape
        if len(pc_shape) != 2 or pc_shape[1] < 3:
            raise ValueError(
                f"{POINT_CLOUD_KEY} must have shape (n_points, channels >= 3), got {tuple(pc_shape)}"
            )
