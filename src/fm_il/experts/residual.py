"""Residual RL over the scripted expert (``fm-il expert train --start residual``).

The state-based expert's observation is the privileged state followed by the scripted expert's action
for it, and its policy outputs that action plus a learned correction whose last layer starts at zero: at
the start of PPO the expert *is* the scripted one (its success included), and PPO only has to improve on
it. A memoryless MLP cloned from the scripted expert cannot do that: the scripted experts are phase
machines with timers, and their clone loses about a third of PickObject's successes. At generation time
``RLExpert`` runs the same composition (the scripted expert's action, then the learned correction).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np


def scripted_expert(env):
    """The task's scripted expert acting in ``env`` (unwrapped)."""
    from fm_il.experts import EXPERTS

    return EXPERTS[env.task](env)


def with_scripted_action(state: np.ndarray, scripted_action: np.ndarray) -> np.ndarray:
    """The residual expert's observation: the privileged state, then the scripted action (clipped)."""
    return np.concatenate([state, np.clip(scripted_action, -1.0, 1.0)]).astype(np.float32)


class ScriptedActionObservation(gym.Wrapper):
    """Appends the scripted expert's action to every privileged-state observation. The scripted expert is
    asked once per observation, as ``fm-il generate`` asks it once per step, so its phases run as there."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.scripted = scripted_expert(env.unwrapped)
        n = env.action_space.shape[0]
        low = np.concatenate([env.observation_space.low, -np.ones(n)]).astype(np.float32)
        high = np.concatenate([env.observation_space.high, np.ones(n)]).astype(np.float32)
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float32)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.scripted.reset()
        return with_scripted_action(obs, self.scripted.act()), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return with_scripted_action(obs, self.scripted.act()), reward, terminated, truncated, info
