"""An fm-il point-cloud policy as a skrl actor-critic: a Gaussian around its action, a value head on its features.

PPO fine-tuning (``fm_il_apps.rl.finetune``) trains the BC policy itself: the Gaussian's mean is the policy's
own (normalised) action, so the fine-tuned weights stay an ordinary fm-il checkpoint that ``lerobot-eval``
loads and runs deterministically (the mean). Added for RL, and kept in the training state only:

* a learned, state-independent log standard deviation per action dimension (initial -1, the paper's);
* a value MLP ([192, 128] like the action MLP, near-zero last layer) on the concatenation of the
  per-frame features, which it reads but does not train (``detach``): fine-tuning starts from the BC
  features, and the gradients of an untrained critic would only disturb them.

One model plays both of skrl's roles (``policy`` and ``value``), so the point clouds are encoded once
per batch: PPO always asks for the value right after the action on the same observations, and the
features of that call are reused.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import torch
from skrl.models.torch import DeterministicMixin, GaussianMixin, Model
from skrl.utils.spaces.torch import unflatten_tensorized_space
from torch import Tensor, nn

from lerobot_policy_fm_il.backbones import MLP
from lerobot_policy_fm_il.common.policy import PointCloudPolicy

INITIAL_LOG_STD = -1.0


class PointCloudActorCritic(GaussianMixin, DeterministicMixin, Model):
    """``policy`` role: ``N(policy's first action of the chunk, exp(log_std))`` in the policy's normalised
    action space; ``value`` role: the value head. ``to_batch`` turns the env's observations (a dict of
    tensors, batched) into the policy's preprocessed batch (LeRobot keys, normalised, in its frames)."""

    def __init__(
        self,
        policy: PointCloudPolicy,
        to_batch: Callable[[dict[str, Tensor]], dict[str, Tensor]],
        observation_space: gym.Space,
        action_space: gym.Space,
        device: torch.device | str,
        initial_log_std: float = INITIAL_LOG_STD,
    ):
        Model.__init__(self, observation_space=observation_space, action_space=action_space, device=device)
        GaussianMixin.__init__(self, clip_actions=False, clip_log_std=True, role="policy")
        DeterministicMixin.__init__(self, clip_actions=False, role="value")
        self.policy = policy
        self.to_batch = to_batch
        action_dim = policy.action_dim
        if action_space.shape != (action_dim,):
            raise ValueError(
                f"the env's action space {action_space.shape} does not match the policy's ({action_dim},)"
            )
        self.log_std = nn.Parameter(torch.full((action_dim,), float(initial_log_std)))
        n_frames, feature_dim = len(policy.encoder.frames), policy.encoder.feature_dim
        cfg = policy.config
        self.value_head = MLP(
            n_frames * feature_dim, cfg.action_mlp, 1, last_init_scale=cfg.last_layer_init_scale
        )
        # While True (the critic warm-up), the action's mean and log-std are detached: only the critic learns.
        self.actor_frozen = False
        self._cached: tuple[Tensor, Tensor] | None = None  # (observations, features) of the last policy call

    def train(self, mode: bool = True):
        """The wrapped policy always runs in eval mode (no dropout, e.g. FM-TG's): the log-probabilities
        of an action at collection time and in the update must come from the same function."""
        super().train(mode)
        self.policy.eval()
        return self

    def act(self, inputs: dict[str, Any], role: str = "") -> tuple[Tensor, dict[str, Any]]:
        if role == "policy":
            return GaussianMixin.act(self, inputs, role=role)
        if role == "value":
            return DeterministicMixin.act(self, inputs, role=role)
        raise ValueError(f"unknown role {role!r}: PointCloudActorCritic plays 'policy' and 'value'")

    def features(self, observations: Tensor) -> Tensor:
        """Flat observations ``(B, D)`` -> per-frame features ``(B, F, feature_dim)``."""
        obs = unflatten_tensorized_space(self.observation_space, observations)
        return self.policy.encoder(self.to_batch(obs))

    def compute(self, inputs: dict[str, Any], role: str = "") -> tuple[Tensor, dict[str, Any]]:
        observations = inputs["observations"]
        if role == "policy":
            features = self.features(observations)
            self._cached = (observations, features)
            out = self.policy.head_forward(features)
            mean = out.view(out.shape[0], self.policy.chunk_size, self.policy.action_dim)[:, 0]
            log_std = self.log_std.expand_as(mean)
            if self.actor_frozen:
                mean, log_std = mean.detach(), log_std.detach()
            return mean, {"log_std": log_std}
        if self._cached is not None and self._cached[0] is observations:
            features = self._cached[1]
        else:
            features = self.features(observations)
        self._cached = None
        return self.value_head(features.detach().flatten(1)), {}
