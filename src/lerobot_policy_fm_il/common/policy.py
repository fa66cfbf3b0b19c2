"""Behaviour-cloning skeleton shared by the fm-il policies: encoder -> action head -> MSE."""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION
from torch import Tensor

from fm_il.errors import ConfigError
from lerobot_policy_fm_il.common.augment import augment_batch, augmentation_enabled
from lerobot_policy_fm_il.common.config import PointCloudPolicyConfig
from lerobot_policy_fm_il.common.ema import WeightEMA
from lerobot_policy_fm_il.common.encoder import MultiFrameEncoder
from lerobot_policy_fm_il.common.residual import (
    ChunkExecutor,
    ResidualActor,
    residual_observation,
    residual_observation_dim,
    state_input_index,
)


def _shape_mismatch(model_file: str, config: PointCloudPolicyConfig, error: str) -> str:
    """What a size mismatch at loading means: the checkpoint (its own config.json says for which task) was
    given another task's or dataset's features (``lerobot-eval`` sets them from the env)."""
    import json
    from pathlib import Path

    from fm_il.envs.lerobot_env import policy_shapes, tasks_fitting

    saved = Path(model_file).with_name("config.json")
    trained = json.loads(saved.read_text()) if saved.exists() else {}
    trained_features = {**trained.get("input_features", {}), **trained.get("output_features", {})}
    tasks = tasks_fitting(trained_features) if trained_features else []
    # Tasks of equal shapes (the door and the drawer): the run's own record names the one it learned (a BC
    # run's train_config.json, a fine-tuning's finetune_config.json).
    named = _trained_task(Path(model_file).with_name("train_config.json")) or _trained_task(
        Path(model_file).with_name("finetune_config.json")
    )
    tasks = [named] if named in tasks else tasks
    given = policy_shapes({**(config.input_features or {}), **(config.output_features or {})})
    first = next((line.strip() for line in error.splitlines() if "size mismatch" in line), "")
    task = tasks[0] if tasks else "its own task"
    return (f"the checkpoint {model_file} was trained for {' or '.join(tasks) or 'another task'} (state / point "
            f"cloud / action shapes {policy_shapes(trained_features)}), and this run gives it {given} ({first}): "
            f"evaluate it on {task} (--env.task={task}) or train it on a dataset of {task}")  # fmt: skip


def _trained_task(train_config) -> str | None:
    """The task a training run's ``train_config.json`` (or ``fm-il finetune``'s ``finetune_config.json``) names:
    its env, else its dataset's default repo id."""
    import json

    try:
        run = json.loads(train_config.read_text())
    except (OSError, ValueError):
        return None
    from fm_il.tasks import task_of_repo_id

    env = run.get("env") or {}
    return env.get("task") or task_of_repo_id((run.get("dataset") or {}).get("repo_id") or "")


class PointCloudPolicy(PreTrainedPolicy):
    """Subclasses build their head in ``build_head`` and map ``(B, F, D)`` features to ``(B, out_dim)``
    in ``head_forward``: ``out_dim = chunk_size * action_dim``, step-major (the chunk's first action
    first). Normalised action space, no squashing: BC regresses it directly."""

    config_class = PointCloudPolicyConfig
    name = "fm_il_point_cloud"

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        """LeRobot's loader, with a truncated or corrupt weights file named (safetensors' own error names
        no file) and a checkpoint of another shape (another task) said to be one."""
        from safetensors import SafetensorError

        try:
            return super()._load_as_safetensor(model, model_file, map_location, strict)
        except SafetensorError as exc:
            raise ConfigError(
                f"{model_file} is not a readable safetensors file ({exc}): the checkpoint is truncated or "
                "corrupt; copy it again or train it again"
            ) from None
        except RuntimeError as exc:
            if "size mismatch" not in str(exc):
                raise
            raise ConfigError(_shape_mismatch(model_file, model.config, str(exc))) from None

    def __init__(self, config: PointCloudPolicyConfig, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.action_dim = config.output_features[ACTION].shape[0]
        self.chunk_size = config.chunk_size
        self.out_dim = self.chunk_size * self.action_dim
        self.encoder = MultiFrameEncoder(config)
        self.build_head()
        # RL fine-tuning's bounded correction (common.residual); None for a BC policy.
        self.residual = (
            ResidualActor(self.residual_obs_dim, self.action_dim, list(config.residual_mlp))
            if config.residual_mlp
            else None
        )
        # Built last, over every parameter above. While swapped, the modules hold the average.
        self._ema_swapped = False
        self.ema = WeightEMA(list(self.named_parameters()), config.ema_decay) if config.ema_decay else None
        self.executor = self.new_executor()

    def build_head(self) -> None:
        raise NotImplementedError

    @property
    def residual_obs_dim(self) -> int:
        """Size of ``residual_observation`` (what ``config.residual_input`` names, then the base action)."""
        return self.residual_observation_dim(self.config.residual_input)

    def residual_observation(
        self, features: Tensor, base: Tensor, residual_input: str | None = None
    ) -> Tensor:
        """The residual actor's input (``residual_input``: another layout, default the config's) from the
        encoder's ``features`` and the base action (``common.residual``)."""
        return residual_observation(features, base, residual_input or self.config.residual_input,
                                    self.encoder.backbone.out_dim, self.encoder.robot_state_dim)  # fmt: skip

    def residual_input_index(self, layout: str) -> Tensor | None:
        """Where the actor's input sits in a ``layout`` residual observation (None: it is all of it)."""
        if layout == self.config.residual_input:
            return None
        if layout != "features":
            raise ValueError(
                f"a {layout!r} residual observation does not hold a {self.config.residual_input!r} one"
            )
        enc = self.encoder
        return state_input_index(len(enc.frames), enc.backbone.out_dim, enc.state_dim, enc.robot_state_dim,
                                 self.action_dim)  # fmt: skip

    def residual_observation_dim(self, layout: str) -> int:
        enc = self.encoder
        return residual_observation_dim(layout, len(enc.frames), enc.backbone.out_dim, enc.state_dim,
                                        enc.robot_state_dim, self.action_dim)  # fmt: skip

    def new_executor(self) -> ChunkExecutor:
        cfg = self.config
        return ChunkExecutor(self.chunk_size, cfg.n_action_steps, cfg.temporal_ensemble_coeff)

    def head_forward(self, features: Tensor) -> Tensor:
        raise NotImplementedError

    def get_optim_params(self):
        return self.parameters()

    def update(self) -> None:
        """Called by LeRobot's training loop after every optimizer step: advance the weight EMA."""
        if self.ema is not None and not self._ema_swapped:
            self.ema.update()

    def train(self, mode: bool = True):
        """``eval()`` swaps the EMA weights in (if any), ``train()`` swaps the trained weights back."""
        super().train(mode)
        if getattr(self, "ema", None) is not None and self._ema_swapped == mode:
            self.ema.swap()
            self._ema_swapped = not mode
        return self

    def _save_pretrained(self, save_directory, state_dict: dict[str, Tensor] | None = None) -> None:
        """Always save trained weights as the parameters and the average as the EMA buffers."""
        swapped = self._ema_swapped
        if swapped:
            self.ema.swap()
            self._ema_swapped = False
        try:
            super()._save_pretrained(save_directory, state_dict=state_dict)
        finally:
            if swapped:
                self.ema.swap()
                self._ema_swapped = True

    def reset(self) -> None:
        """Clear the queued actions of the current chunk (and the temporal ensemble) between episodes."""
        self.executor.reset()

    def predict(self, batch: dict[str, Tensor]) -> Tensor:
        """Normalised action chunk ``(B, chunk_size, A)`` from a preprocessed batch."""
        return self.chunk_from_features(self.encoder(batch))

    def chunk_from_features(self, features: Tensor) -> Tensor:
        out = self.head_forward(features)
        return out.view(out.shape[0], self.chunk_size, self.action_dim)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        if self.training and augmentation_enabled(self.config):
            batch = augment_batch(batch, self.config.policy_frames(), self.config)
        pred = self.predict(batch)
        target = batch[ACTION]
        if target.ndim == 2:  # one action per sample (chunk_size 1: no delta timestamps)
            target = target.unsqueeze(1)
        if target.shape != pred.shape:
            raise ValueError(
                f"{ACTION} has shape {tuple(target.shape)} but the policy predicts chunks of shape "
                f"{tuple(pred.shape)}: train with the policy's action_delta_indices (chunk_size={self.chunk_size})"
            )
        pad = batch.get(f"{ACTION}_is_pad")
        if pad is None:
            loss = F.mse_loss(pred, target)
        else:  # steps past the episode's end repeat its last action: leave them out
            keep = (~pad).unsqueeze(-1).to(pred.dtype)
            loss = ((pred - target) ** 2 * keep).sum() / (keep.sum() * self.action_dim).clamp_min(1.0)
        return loss, {"mse": loss.item(), **self.train_info()}

    def train_info(self) -> dict[str, float]:
        """Extra scalars for the training log."""
        return {}

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        return self.predict(batch)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """The action ``(B, A)`` to execute now: from the temporal ensemble, or the next of the
        ``n_action_steps`` queued from the last chunk (a new chunk is predicted when they run out); a
        fine-tuned policy adds its residual correction to it."""
        if self.residual is None:
            return self.executor.next(lambda: self.predict(batch))
        features = self.encoder(batch)
        base = self.executor.next(lambda: self.chunk_from_features(features))
        return self.corrected(base, self.residual(self.residual_observation(features, base)))

    def corrected(self, base: Tensor, residual: Tensor) -> Tensor:
        """The executed action: the base action plus the scaled residual ``r`` in ``[-1, 1]``."""
        return base + self.config.residual_scale * residual
