"""fm-il tasks, registered with gymnasium under the ``fm_il/`` namespace (one entry per ``fm_il.tasks``
spec)."""

from __future__ import annotations

import gymnasium as gym

from fm_il.tasks import TASKS, check_task, task_spec


def _register() -> None:
    for spec in TASKS.values():
        if spec.gym_id not in gym.registry:
            gym.register(id=spec.gym_id, entry_point=spec.env, max_episode_steps=spec.episode_steps)


def make_env(task: str, **kwargs) -> gym.Env:
    """``gym.make`` for an fm-il task, with a clear error for an unknown task name."""
    return gym.make(task_spec(task).gym_id, **kwargs)


__all__ = ["TASKS", "check_task", "make_env", "task_spec"]

_register()
