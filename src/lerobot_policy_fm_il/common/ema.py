"""Exponential moving average of a policy's weights, kept as buffers so it is saved in the checkpoint."""

from __future__ import annotations

import torch
from torch import nn


class WeightEMA(nn.Module):
    """``ema <- ema + (1 - decay) * (param - ema)`` after every optimizer step (LeRobot's training loop
    calls ``policy.update()`` there). ``swap`` exchanges the averaged and the trained weights in place,
    so evaluation runs the average through the very same modules (and the fused kernel's weight cache
    sees the change, as it compares values)."""

    def __init__(self, named_params: list[tuple[str, nn.Parameter]], decay: float):
        super().__init__()
        self.decay = decay
        self._params = [p for _, p in named_params]
        for name, p in named_params:
            self.register_buffer(name.replace(".", "__"), p.detach().clone())

    def averages(self) -> list[torch.Tensor]:
        return list(self.buffers())

    @torch.no_grad()
    def update(self) -> None:
        torch._foreach_lerp_(self.averages(), [p.detach() for p in self._params], 1.0 - self.decay)

    @torch.no_grad()
    def swap(self) -> None:
        for avg, p in zip(self.averages(), self._params, strict=True):
            tmp = p.detach().clone()
            p.copy_(avg)
            avg.copy_(tmp)
