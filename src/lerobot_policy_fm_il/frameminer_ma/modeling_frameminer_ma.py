"""FrameMiner-MixAction: per-frame experts mixed per action dimension by learned weights.

With action chunks, every output (step x action dimension) has its own weights. The weights of the
last call's first action are kept in ``last_weights`` ``(B, n_frames, action_dim)`` (and summarised
in the training log) so that they can be recorded along episodes and plotted
(``python -m benchmarks.plot_fm_weights``).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot_policy_fm_il.backbones import MLP
from lerobot_policy_fm_il.common.policy import PointCloudPolicy
from lerobot_policy_fm_il.frameminer_ma.configuration_frameminer_ma import FrameMinerMAConfig


def mix_actions(proposals: Tensor, logits: Tensor, mixing: str) -> tuple[Tensor, Tensor]:
    """Mix ``(B, F, A)`` proposals with ``(B, F, A)`` logits; returns (action ``(B, A)``, weights).

    ``wlc``: softmax over frames. ``mw``: one-hot of the arg-max of the same softmax weights; its
    gradient is the softmax's (straight-through), so a model trained with ``mw`` still learns weights.
    """
    weights = torch.softmax(logits, dim=1)
    if mixing == "mw":
        hard = torch.nn.functional.one_hot(weights.argmax(dim=1), weights.shape[1]).transpose(1, 2)
        weights = hard.to(weights.dtype) + (weights - weights.detach())  # exactly one-hot forward
    return (weights * proposals).sum(dim=1), weights


class FrameMinerMAPolicy(PointCloudPolicy):
    config_class = FrameMinerMAConfig
    name = "frameminer_ma"

    def build_head(self) -> None:
        cfg, n_frames = self.config, len(self.config.frames)
        self.experts = nn.ModuleList(
            MLP(
                self.encoder.feature_dim,
                cfg.action_mlp,
                self.out_dim,
                last_init_scale=cfg.last_layer_init_scale,
            )
            for _ in range(n_frames)
        )
        # Near-zero last layer: the mixture starts uniform over frames.
        self.weight_net = MLP(n_frames * self.encoder.feature_dim, cfg.weight_mlp, n_frames * self.out_dim,
                              last_init_scale=cfg.last_layer_init_scale)  # fmt: skip
        self.last_weights: Tensor | None = None

    def mixing(self) -> str:
        if not self.training and self.config.eval_mixing is not None:
            return self.config.eval_mixing
        return self.config.mixing

    def proposals_and_logits(self, features: Tensor) -> tuple[Tensor, Tensor]:
        b, n_frames, _ = features.shape
        proposals = torch.stack([expert(features[:, f]) for f, expert in enumerate(self.experts)], dim=1)
        logits = self.weight_net(features.reshape(b, -1)).view(b, n_frames, self.out_dim)
        return proposals, logits

    def head_forward(self, features: Tensor) -> Tensor:
        proposals, logits = self.proposals_and_logits(features)
        action, weights = mix_actions(proposals, logits, self.mixing())
        # The weights of the chunk's first action: the one executed now.
        self.last_weights = weights.detach()[:, :, : self.action_dim]
        return action

    def train_info(self) -> dict[str, float]:
        mean = self.last_weights.mean(dim=(0, 2))
        return {f"w_{frame}": float(w) for frame, w in zip(self.config.frames, mean, strict=True)}
