"""What RL fine-tuning adds to a BC policy (``fm-il finetune --algo residual_td3``): a small, bounded
correction of its action, learned on top of the frozen policy.

The executed action is ``base + residual_scale * r`` with ``r = tanh(MLP(features, base)) in [-1, 1]`` in
the normalised action space: ``base`` is the BC policy's own action as it executes it (chunks, temporal
ensembling), ``features`` are its frozen per-frame features (state included). The MLP's last layer starts
at zero, so an untrained residual changes no action bit: fine-tuning starts exactly where BC ends. The
correction is at most ``residual_scale`` per dimension (0.1: 5 % of the action's range), so no update can
take the policy far from its BC behaviour (the ResFiT / ResiP / Policy Decorator recipe).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import torch
from lerobot.policies.act.modeling_act import ACTTemporalEnsembler
from torch import Tensor, nn

from lerobot_policy_fm_il.backbones import MLP


def residual_observation(features: Tensor, base_action: Tensor) -> Tensor:
    """What the residual actor (and the RL critics) read: the flat frozen features ``(B, F * D)``, then the
    base action ``(B, A)``."""
    return torch.cat([features.flatten(1), base_action], dim=-1)


class ResidualActor(nn.Module):
    """``residual_observation`` -> ``r`` in ``[-1, 1]^A``; zero for every input until trained. The input is
    layer-normalised: PointNet features, the normalised state and the scaled goal differ in size."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: list[int]):
        super().__init__()
        self.norm = nn.LayerNorm(obs_dim)
        self.mlp = MLP(obs_dim, hidden, action_dim, last_init_scale=0.0)

    def forward(self, obs: Tensor) -> Tensor:
        return torch.tanh(self.mlp(self.norm(obs)))


class ChunkExecutor:
    """How a policy turns its chunks into one action per step, for one batch of episodes that start
    together: ACT's temporal ensemble (LeRobot's ``ACTTemporalEnsembler``), or the next of the
    ``n_action_steps`` queued from the last chunk. The policy's ``select_action`` uses one; RL collection
    keeps one per env (rows of a vector env start their episodes at different steps)."""

    def __init__(self, chunk_size: int, n_action_steps: int, temporal_ensemble_coeff: float | None):
        self.n_action_steps = n_action_steps
        self.queue: deque[Tensor] = deque()
        self.ensembler = (
            ACTTemporalEnsembler(temporal_ensemble_coeff, chunk_size)
            if temporal_ensemble_coeff is not None
            else None
        )

    def reset(self) -> None:
        self.queue.clear()
        if self.ensembler is not None:
            self.ensembler.reset()

    def next(self, chunk: Callable[[], Tensor]) -> Tensor:
        """The action ``(B, A)`` to execute now; ``chunk()`` gives the ``(B, chunk_size, A)`` chunk of the
        current observation and is called only when a new chunk is needed."""
        if self.ensembler is not None:
            return self.ensembler.update(chunk())
        if not self.queue:
            self.queue.extend(chunk()[:, : self.n_action_steps].transpose(0, 1))
        return self.queue.popleft()
