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

import functools
from collections import deque
from collections.abc import Callable

import torch
from lerobot.policies.act.modeling_act import ACTTemporalEnsembler
from torch import Tensor, nn

from lerobot_policy_fm_il.backbones import MLP

RESIDUAL_INPUTS = ("features", "state")


def residual_observation(features: Tensor, base_action: Tensor, residual_input: str = "features",
                         backbone_dim: int = 0, state_dim: int = 0) -> Tensor:  # fmt: skip
    """What the residual actor (and the RL critics) read, then the base action ``(B, A)``. ``features`` are
    the encoder's ``(B, F, backbone_dim + S)``: per frame the backbone's pooled feature, then the low-dim
    inputs (the robot state, ``state_dim`` numbers, then the goal in that frame, if any).

    ``"features"``: every frame's whole feature ``(B, F * (backbone_dim + S))``. ``"state"``: the low-dim
    inputs alone, the state once and every frame's goal (``state_input_index``): no point-cloud feature, so a
    correction learned on the training objects cannot key on what tells those objects apart (Policy
    Decorator's residual reads the state; a drawer run reading every feature raised training-object success
    and not held-out, benchmarks/NOTEBOOK.md, session 37)."""
    full = torch.cat([features.flatten(1), base_action], dim=-1)
    if residual_input == "features":
        return full
    if residual_input == "state":
        n_frames, width = features.shape[1:]
        index = state_input_index(
            n_frames, backbone_dim, width - backbone_dim, state_dim, base_action.shape[-1]
        )
        return full[..., index.to(full.device)]
    raise ValueError(f"unknown residual_input {residual_input!r}; choose one of {list(RESIDUAL_INPUTS)}")


@functools.cache  # the same few shapes on every env step
def state_input_index(
    n_frames: int, backbone_dim: int, low_dim: int, state_dim: int, action_dim: int
) -> Tensor:
    """The ``"state"`` layout, declared here only: where its numbers sit in the ``"features"`` residual
    observation of the same step (``low_dim``: the per-frame low-dim inputs, state and goal). Also what an
    actor that reads the state takes from a replay of critics that read every feature."""
    width = backbone_dim + low_dim
    state = [backbone_dim + i for i in range(state_dim)]
    goals = [f * width + backbone_dim + j for f in range(n_frames) for j in range(state_dim, low_dim)]
    base = [n_frames * width + a for a in range(action_dim)]
    return torch.tensor(state + goals + base)


def residual_observation_dim(residual_input: str, n_frames: int, backbone_dim: int, low_dim: int,
                             state_dim: int, action_dim: int) -> int:  # fmt: skip
    """Size of ``residual_observation``."""
    if residual_input == "features":
        return n_frames * (backbone_dim + low_dim) + action_dim
    return len(state_input_index(n_frames, backbone_dim, low_dim, state_dim, action_dim))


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
