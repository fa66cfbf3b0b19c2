"""The state-based expert's networks: an MLP from the privileged state to the action, and its skrl roles."""

from __future__ import annotations

import torch
from huggingface_hub import PyTorchModelHubMixin
from skrl.models.torch import DeterministicMixin, GaussianMixin, Model
from torch import Tensor, nn


def _mlp(in_dim: int, hidden: list[int], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.Tanh()]
        in_dim = width
    return nn.Sequential(*layers, nn.Linear(in_dim, out_dim))


class StatePolicy(nn.Module, PyTorchModelHubMixin):
    """Privileged state -> action (the env's [-1, 1] space; the env clips). The state is standardised
    with fixed statistics, those of the scripted demos the policy is first cloned from, kept as buffers so
    the saved folder (``save_pretrained``: config.json + model.safetensors) is all an expert needs.
    ``residual``: the input ends with the scripted expert's action and the output is that action plus the
    MLP's correction (``fm_il.experts.residual``)."""

    def __init__(self, state_dim: int, action_dim: int, hidden: list[int] | None = None, task: str = "",
                 residual: bool = False):  # fmt: skip
        super().__init__()
        self.task, self.residual, self.action_dim = task, residual, action_dim
        self.register_buffer("state_mean", torch.zeros(state_dim))
        self.register_buffer("state_std", torch.ones(state_dim))
        self.net = _mlp(state_dim, list(hidden or [256, 256]), action_dim)
        if residual:  # the input ends with the scripted action; the correction starts at zero
            nn.init.zeros_(self.net[-1].weight)
            nn.init.zeros_(self.net[-1].bias)

    def set_normalisation(self, states: Tensor) -> None:
        self.state_mean.copy_(states.mean(0))
        self.state_std.copy_(states.std(0).clamp_min(1e-3))

    def normalise(self, state: Tensor) -> Tensor:
        return ((state - self.state_mean) / self.state_std).clamp(-10.0, 10.0)

    def forward(self, state: Tensor) -> Tensor:
        out = self.net(self.normalise(state))
        return state[..., -self.action_dim :] + out if self.residual else out


class StateActor(GaussianMixin, Model):
    """skrl's ``policy`` role: ``N(StatePolicy(state), exp(log_std))``, log-std learned, state-independent."""

    def __init__(self, policy: StatePolicy, observation_space, action_space, device, initial_log_std: float):
        Model.__init__(self, observation_space=observation_space, action_space=action_space, device=device)
        GaussianMixin.__init__(self, clip_actions=False, clip_log_std=True, role="policy")
        self.policy = policy
        self.log_std = nn.Parameter(torch.full((action_space.shape[0],), float(initial_log_std)))
        self.frozen = False  # the critic warm-up: the action's mean and log-std are detached

    def compute(self, inputs, role=""):
        mean, log_std = (
            self.policy(inputs["observations"]),
            self.log_std.expand(inputs["observations"].shape[0], -1),
        )
        if self.frozen:
            mean, log_std = mean.detach(), log_std.detach()
        return mean, {"log_std": log_std}


class StateCritic(DeterministicMixin, Model):
    """skrl's ``value`` role: its own MLP on the state, standardised with the policy's statistics."""

    def __init__(self, policy: StatePolicy, observation_space, action_space, device, hidden: list[int]):
        Model.__init__(self, observation_space=observation_space, action_space=action_space, device=device)
        DeterministicMixin.__init__(self, clip_actions=False, role="value")
        self.normalise = policy.normalise
        self.net = _mlp(observation_space.shape[0], hidden, 1)

    def compute(self, inputs, role=""):
        return self.net(self.normalise(inputs["observations"])), {}
