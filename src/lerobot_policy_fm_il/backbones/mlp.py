"""The action / value MLP with the near-zero last-layer init that stabilises point-cloud policies."""

from __future__ import annotations

import torch
from torch import nn


class MLP(nn.Module):
    def __init__(
        self, in_dim: int, hidden: tuple[int, ...] | list[int], out_dim: int, last_init_scale: float = 0.01
    ):
        super().__init__()
        layers: list[nn.Module] = []
        prev = in_dim
        for width in hidden:
            layers += [nn.Linear(prev, width), nn.ReLU(inplace=True)]
            prev = width
        self.hidden = nn.Sequential(*layers)
        self.out = nn.Linear(prev, out_dim)
        with torch.no_grad():
            self.out.weight.mul_(last_init_scale)
            self.out.bias.zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.hidden(x))
