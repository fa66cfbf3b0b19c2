"""PointNet as in Frame Mining: shared per-point MLP with LayerNorm + ReLU, then max-pool.

No spatial transformer. Linear layers followed by LayerNorm carry no bias (the norm's shift replaces it).
LayerNorm, not BatchNorm, is what lets point-cloud policies train stably.
"""

from __future__ import annotations

import torch
from torch import nn


class PointNet(nn.Module):
    def __init__(self, in_channels: int, hidden: tuple[int, ...] | list[int] = (64, 128, 300)):
        super().__init__()
        layers: list[nn.Module] = []
        prev = in_channels
        for width in hidden:
            layers += [nn.Linear(prev, width, bias=False), nn.LayerNorm(width), nn.ReLU(inplace=True)]
            prev = width
        self.point_mlp = nn.Sequential(*layers)
        self.out_dim = prev

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """``(B, N, C)`` -> ``(B, out_dim)``, invariant to the order of the points."""
        return self.point_mlp(points).amax(dim=1)
