"""The paper's learned-SE(3) ablation: a small network predicts a rigid transform per cloud, applied to
the xyz channels before the backbone (like a spatial transformer, but constrained to be rigid).

Starts at the identity (last layer zero, bias = identity rotation), so training begins from the
frame the cloud was given in.
"""

from __future__ import annotations

import torch
from torch import nn

from fm_il.se3 import rotation_6d_to_matrix
from lerobot_policy_fm_il.backbones.pointnet import MultiFramePointNet

_IDENTITY_6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)


class LearnedSE3(nn.Module):
    def __init__(
        self, n_frames: int, in_channels: int, hidden: tuple[int, ...] = (64, 128), impl: str = "fast"
    ):
        super().__init__()
        self.encoder = MultiFramePointNet(n_frames, in_channels, hidden, impl=impl)
        self.head = nn.ModuleList(nn.Linear(self.encoder.out_dim, 9) for _ in range(n_frames))
        for lin in self.head:
            nn.init.zeros_(lin.weight)
            with torch.no_grad():
                lin.bias.copy_(torch.tensor([*_IDENTITY_6D, 0.0, 0.0, 0.0]))

    def transforms(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rotation ``(F, B, 3, 3)`` and translation ``(F, B, 3)`` for ``(F, B, N, C)`` clouds."""
        feats = self.encoder(points)
        out = torch.stack([lin(feats[f]) for f, lin in enumerate(self.head)])
        return rotation_6d_to_matrix(out[..., :6]), out[..., 6:]

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        rot, trans = self.transforms(points)
        xyz = torch.einsum("fbij,fbnj->fbni", rot, points[..., :3]) + trans.unsqueeze(2)
        return torch.cat([xyz, points[..., 3:]], dim=-1)
