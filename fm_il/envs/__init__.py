"""fm-il tasks, registered with gymnasium under the ``fm_il/`` namespace."""

from __future__ import annotations

import gymnasium as gym

EPISODE_STEPS = 200
TASKS: dict[str, str] = {
    "PickObject-v0": "fm_il.envs.pick_object:PickObjectEnv",
}


def _register() -> None:
    for task, entry_point in TASKS.items():
        gym_id = f"fm_il/{task}"
        if gym_id not in gym.registry:
            gym.register(id=gym_id, entry_point=entry_point, max_episode_steps=EPISODE_STEPS)


def check_task(task: str) -> None:
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; fm-il tasks are {sorted(TASKS)}")


def make_env(task: str, **kwargs) -> gym.Env:
    """``gym.make`` for an fm-il task, with a clear error for an unknown task name."""
    check_task(task)
    return gym.make(f"fm_il/{task}", **kwargs)


_register()
