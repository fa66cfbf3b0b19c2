"""A learned state-based expert (``fm-il expert train``): acts from the env's privileged state (a residual
expert also asks the scripted expert for its action, then corrects it)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from fm_il.experts.residual import scripted_expert, with_scripted_action

WEIGHTS = Path(__file__).parent / "rl_weights"  # <task>/: config.json, model.safetensors, comparison.json


def shipped_expert(task: str) -> Path | None:
    """The package's trained RL expert of ``task``, if one is shipped."""
    path = WEIGHTS / task
    return path if (path / "config.json").exists() else None


def rl_is_default(task: str) -> bool:
    """The shipped RL expert succeeds at least as often as the scripted one on the same training-object
    episodes (measured by ``fm-il expert install``, kept in its ``comparison.json``)."""
    path = shipped_expert(task)
    if path is None:
        return False
    return rl_wins(json.loads((path / "comparison.json").read_text()))


def rl_wins(comparison: dict) -> bool:
    """The rule that makes an RL expert the default: at least the scripted expert's success on install's episodes."""
    return comparison["rl"]["success_rate"] >= comparison["scripted"]["success_rate"]


class RLExpert:
    """The same interface as the scripted experts (``reset()``, ``act()``) over a ``StatePolicy``."""

    def __init__(self, env, weights: str | Path | None = None):
        from fm_il.experts.state_policy import StatePolicy

        path = Path(weights) if weights is not None else shipped_expert(env.task)
        if path is None:
            raise FileNotFoundError(
                f"no RL expert is shipped for {env.task}: train one (fm-il expert train --task {env.task}) "
                "and install it, or use the scripted expert"
            )
        self.env = env
        self.policy = StatePolicy.from_pretrained(path).eval()
        if self.policy.task and self.policy.task != env.task:
            raise ValueError(f"the RL expert at {path} was trained on {self.policy.task}, not {env.task}")
        # A residual expert corrects the scripted expert's action (fm_il.experts.residual).
        self.scripted = scripted_expert(env) if self.policy.residual else None

    def reset(self) -> None:
        if self.scripted is not None:
            self.scripted.reset()

    @torch.no_grad()
    def act(self) -> np.ndarray:
        state = self.env.privileged_state()
        if self.scripted is not None:
            state = with_scripted_action(state, self.scripted.act())
        return np.clip(self.policy(torch.as_tensor(state)[None])[0].numpy(), -1.0, 1.0)
