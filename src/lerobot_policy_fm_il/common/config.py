"""Config fields shared by every fm-il point-cloud policy (single-frame and FrameMiners)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.optim import AdamConfig, OptimizerConfig
from lerobot.optim.schedulers import CosineAnnealingWithWarmupSchedulerConfig
from lerobot.utils.constants import ACTION, OBS_STATE

from fm_il.errors import ConfigError
from fm_il.frames import GOAL_KEY, POINT_CLOUD_KEY, check_frames, pose_key, posed_frames
from fm_il.pointcloud import N_POINTS
from lerobot_policy_fm_il.backbones import BACKBONES
from lerobot_policy_fm_il.backbones.pointnet import check_impl

LR_SCHEDULES = ("constant", "warmup_cosine")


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
    # Length unit of the network's geometric inputs: every point's xyz and the goal are multiplied by it
    # before the backbone (10: decimetres). Clouds in metres span ~0.3 per axis in an end-effector frame
    # and the decisions hinge on centimetres, so under Adam (a step of ~lr per weight whatever the input's
    # size) weights on metre-scale inputs need many steps to grow; a fixed scale fixes the conditioning
    # (per-channel dataset statistics cannot: they differ per frame). 1.0: metres, as in the paper.
    geometry_scale: float = 1.0
    # The paper's ablation: a small network predicts a rigid transform applied before the backbone.
    learned_se3: bool = False
    # How the PointNet runs (one of backbones.pointnet.IMPLS), chosen per call from the tensor's device:
    # "fast": forward without autograd + backward through the max-pool winners only (exact to float
    # rounding), with the fused C++ kernel on the CPU and PyTorch ops on CUDA / MPS; "fast_bf16": the same
    # with the CPU kernel's matmuls in bfloat16 (AMX / AVX512-BF16 CPUs only; faster, approximate);
    # "torch_ops": the fast path with PyTorch ops everywhere; "reference": plain autograd.
    pointnet_impl: str = "fast"
    # Legacy (checkpoints written before pointnet_impl existed): read from old config.json files and
    # turned into pointnet_impl by __post_init__; always None afterwards. Do not set them.
    fast_backbone: bool | None = None
    bf16: bool | None = None
    last_layer_init_scale: float = 0.01

    # ---- training recipe (configs/pick_object_bc_*.json; the defaults are the paper's recipe) ----
    optimizer_lr: float = 3e-4
    optimizer_weight_decay: float = 0.0
    # "constant" (the paper's) or "warmup_cosine": linear warm-up over lr_warmup_steps, then cosine
    # annealing to 0 at the last training step (LeRobot's cosine_annealing_with_warmup scheduler).
    lr_schedule: str = "constant"
    lr_warmup_steps: int = 500
    # Exponential moving average of the weights, e.g. 0.999; the average is what evaluation and
    # inference use (policy.eval() swaps it in, policy.train() swaps the trained weights back). None: off.
    ema_decay: float | None = None
    # Point-cloud augmentation while training (off at 0): Gaussian jitter of every point's xyz (metres);
    # the fraction of points replaced by copies of other points of the same cloud (point dropout at a
    # fixed cloud size); a random rigid perturbation of each frame, up to aug_frame_rotation_deg about
    # each axis and aug_frame_translation metres per axis, applied to that frame's cloud and goal alike
    # (as if the frame's pose were estimated with that error; the scene inside the frame stays rigid).
    aug_jitter_std: float = 0.0
    aug_point_dropout: float = 0.0
    aug_frame_rotation_deg: float = 0.0
    aug_frame_translation: float = 0.0
    # Action chunking (LeRobot's conventions): predict chunk_size future actions per observation (the
    # loss skips steps past the episode's end) and execute n_action_steps of them before predicting
    # again (a receding horizon); or, with temporal_ensemble_coeff set (ACT's, e.g. 0.01), predict at
    # every step and execute the exponentially weighted average of all chunks that cover that step
    # (n_action_steps must then be 1). chunk_size=1: one action per step, as in the paper.
    chunk_size: int = 1
    n_action_steps: int = 1
    temporal_ensemble_coeff: float | None = None
    # Set by RL fine-tuning (fm-il finetune --algo residual_td3; common.residual): the hidden layers of the
    # residual actor whose bounded correction, at most residual_scale per normalised action dimension, is
    # added to the BC action. None: a BC policy (no residual).
    residual_mlp: list[int] | None = None
    residual_scale: float = 0.1
    # What the residual actor reads besides the base action (common.residual.RESIDUAL_INPUTS): "features",
    # every frame's frozen features; "state", the robot state and the goal only.
    residual_input: str = "features"
    # Set from an RGB-D dataset (``set_dataset_feature_metadata``; fm-il generate --observation rgbd): the
    # cameras' calibration, the robot model and the ground height; the preprocessor then builds the cloud
    # (kinematics step, depth-to-cloud step) before the frame transform. None: the data has the cloud.
    rgbd: dict | None = None
    rgbd_points: int = N_POINTS  # the cloud's size when the preprocessor builds it from depth
    rgbd_sampling: str = "random"  # how it is cut to that size (fm_il_depth_to_cloud's SAMPLINGS)
    # False: the backbone sees xyz and rgb only, not the cloud's segmentation channels (what losing the
    # segmentation alone costs; an RGB-D cloud has none to lose).
    segmentation: bool = True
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
            raise ConfigError(f"frames must be distinct, got {self.policy_frames()}")
        if self.backbone not in BACKBONES:
            raise ConfigError(f"unknown backbone {self.backbone!r}; choose one of {list(BACKBONES)}")
        self._adopt_legacy_impl_fields()
        check_impl(self.pointnet_impl)
        from lerobot_policy_fm_il.common.depth_to_cloud import SAMPLINGS

        if self.rgbd_sampling not in SAMPLINGS:
            raise ConfigError(
                f"unknown rgbd_sampling {self.rgbd_sampling!r}; choose one of {list(SAMPLINGS)}"
            )
        if self.lr_schedule not in LR_SCHEDULES:
            raise ConfigError(f"unknown lr_schedule {self.lr_schedule!r}; choose one of {list(LR_SCHEDULES)}")
        if self.ema_decay is not None and not 0.0 < self.ema_decay < 1.0:
            raise ConfigError(f"ema_decay must be in (0, 1) or None, got {self.ema_decay}")
        if not 0.0 <= self.aug_point_dropout < 1.0:
            raise ConfigError(f"aug_point_dropout must be in [0, 1), got {self.aug_point_dropout}")
        if not self.geometry_scale > 0:
            raise ConfigError(f"geometry_scale must be > 0, got {self.geometry_scale}")
        for name in ("aug_jitter_std", "aug_frame_rotation_deg", "aug_frame_translation", "lr_warmup_steps"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.chunk_size < 1 or not 1 <= self.n_action_steps <= self.chunk_size:
            raise ConfigError(
                f"need chunk_size >= 1 and 1 <= n_action_steps <= chunk_size, got chunk_size="
                f"{self.chunk_size}, n_action_steps={self.n_action_steps}"
            )
        if not self.residual_scale > 0:
            raise ConfigError(f"residual_scale must be > 0, got {self.residual_scale}")
        from lerobot_policy_fm_il.common.residual import RESIDUAL_INPUTS

        if self.residual_input not in RESIDUAL_INPUTS:
            raise ConfigError(
                f"unknown residual_input {self.residual_input!r}; choose one of {list(RESIDUAL_INPUTS)}"
            )
        if self.temporal_ensemble_coeff is not None and self.n_action_steps != 1:
            raise ConfigError(
                f"temporal ensembling predicts at every step: n_action_steps must be 1, got {self.n_action_steps}"
            )

    def _adopt_legacy_impl_fields(self) -> None:
        """Map an old checkpoint's ``fast_backbone`` / ``bf16`` onto ``pointnet_impl``. An explicit
        non-default ``pointnet_impl`` (e.g. ``--policy.pointnet_impl=fast_bf16`` at evaluation) wins."""
        if self.fast_backbone is None and self.bf16 is None:
            return
        if self.pointnet_impl == "fast":
            if self.fast_backbone is False:
                self.pointnet_impl = "reference"
            elif self.bf16:
                self.pointnet_impl = "fast_bf16"
        self.fast_backbone = self.bf16 = None

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int] | None:
        return list(range(self.chunk_size)) if self.chunk_size > 1 else None

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamConfig:
        return ForeachAdamConfig(lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay)

    def get_scheduler_preset(self) -> CosineAnnealingWithWarmupSchedulerConfig | None:
        if self.lr_schedule == "constant":
            return None
        return CosineAnnealingWithWarmupSchedulerConfig(num_warmup_steps=self.lr_warmup_steps)

    def set_dataset_feature_metadata(self, features: dict) -> None:
        """LeRobot's hook (``make_policy``) with the dataset's features: from an RGB-D dataset, what building
        the cloud needs (``rgbd``), and the inputs the preprocessor derives (the cloud, the robot's frames)."""
        from fm_il.rgbd import rgbd_settings_from_features

        try:
            settings = rgbd_settings_from_features(features)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        if settings is None:
            return
        self.rgbd = settings
        from lerobot_policy_fm_il.common.kinematics_step import KinematicsProcessorStep

        kinematics = KinematicsProcessorStep(**settings["kinematics"])
        derived = {POINT_CLOUD_KEY: PolicyFeature(FeatureType.STATE, (self.rgbd_points, 6))}
        derived |= {k: PolicyFeature(FeatureType.STATE, (7,)) for k in kinematics.pose_keys()}
        if "target" in self.policy_frames():  # estimated from the points (fm_il_estimated_target)
            from fm_il.tasks import task_spec

            task = settings["kinematics"]["task"]
            if task_spec(task).target_estimate is None:
                raise ConfigError(f"an RGB-D dataset has no target pose and {task} has no rule to estimate it "
                                  "(TaskSpec.target_estimate): train with the frames the robot gives (world, base, "
                                  "its hands)")  # fmt: skip
            derived[pose_key("target")] = PolicyFeature(FeatureType.STATE, (7,))
        self.input_features = {**(self.input_features or {}), **derived}

    def required_inputs(self) -> list[str]:
        keys = [POINT_CLOUD_KEY, OBS_STATE] + [pose_key(f) for f in self.policy_frames()]
        return keys + ([GOAL_KEY] if self.use_goal else [])

    def validate_features(self) -> None:
        """Every input the policy reads must be in ``input_features``; the action must be there too."""
        have = set(self.input_features or {})
        missing = [k for k in self.required_inputs() if k not in have]
        if missing:
            frames = posed_frames(have)
            raise ConfigError(
                f"{self.type} (frames={self.policy_frames()}) needs the features {missing}, which the "
                f"dataset/env does not provide (it has {sorted(have)}): choose frames among {frames} "
                "(--policy.frames=[...]) or a dataset of a task that has them"
            )
        if ACTION not in (self.output_features or {}):
            raise ConfigError(f"{self.type} needs an {ACTION!r} output feature: the dataset has no actions")
        pc_shape = self.input_features[POINT_CLOUD_KEY].shape
        if len(pc_shape) != 2 or pc_shape[1] < 3:
            raise ConfigError(
                f"{POINT_CLOUD_KEY} must have shape (n_points, channels >= 3), got {tuple(pc_shape)}"
            )
