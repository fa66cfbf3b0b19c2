"""FrameMiner-TransformerGroup: frame tokens and action-group tokens through a Transformer encoder."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot_policy_fm_il.backbones import MLP
from lerobot_policy_fm_il.common.policy import PointCloudPolicy
from lerobot_policy_fm_il.frameminer_tg.configuration_frameminer_tg import FrameMinerTGConfig


class FrameMinerTGPolicy(PointCloudPolicy):
    config_class = FrameMinerTGConfig
    name = "frameminer_tg"

    def build_head(self) -> None:
        cfg = self.config
        n_frames = len(cfg.frames)
        # Each frame's feature (with its state) gets its own projection, which also tells the tokens apart.
        self.frame_proj = nn.ModuleList(
            nn.Linear(self.encoder.feature_dim, cfg.d_model) for _ in range(n_frames)
        )
        self.group_names = list(cfg.action_groups)
        self.group_tokens = nn.Parameter(torch.randn(len(self.group_names), cfg.d_model) * 0.02)
        layer = nn.TransformerEncoderLayer(cfg.d_model, cfg.n_heads, cfg.dim_feedforward, cfg.dropout,
                                           batch_first=True, norm_first=False)  # fmt: skip
        self.transformer = nn.TransformerEncoder(layer, cfg.n_layers, enable_nested_tensor=False)
        self.group_heads = nn.ModuleList(
            MLP(
                cfg.d_model,
                cfg.action_mlp,
                self.chunk_size * len(cfg.action_groups[g]),
                last_init_scale=cfg.last_layer_init_scale,
            )
            for g in self.group_names
        )
        for g in self.group_names:
            self.register_buffer(f"_idx_{g}", torch.tensor(cfg.action_groups[g]), persistent=False)

    def head_forward(self, features: Tensor) -> Tensor:
        b, n_frames, _ = features.shape
        frame_tokens = torch.stack([proj(features[:, f]) for f, proj in enumerate(self.frame_proj)], dim=1)
        tokens = torch.cat([frame_tokens, self.group_tokens.expand(b, -1, -1)], dim=1)
        out = self.transformer(tokens)[:, n_frames:]
        action = features.new_zeros(b, self.chunk_size, self.action_dim)
        for g, (name, head) in enumerate(zip(self.group_names, self.group_heads, strict=True)):
            idx = getattr(self, f"_idx_{name}")
            action[:, :, idx] = head(out[:, g]).view(b, self.chunk_size, len(idx))
        return action.flatten(1)
