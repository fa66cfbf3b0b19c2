"""fm-il tasks, registered with gymnasium under the ``fm_il/`` namespace.

Each task's module declares its spec and registers its env with ``@register_task`` (``fm_il.tasks``);
importing this package imports every module in it, so a new task's module is found without a list to
edit.
"""

from __future__ import annotations

import importlib
import pkgutil

import gymnasium as gym

from fm_il.tasks import TASKS, check_task, task_spec

for _module in pkgutil.iter_modules(__path__):
    importlib.import_module(f"{__name__}.{_module.name}")


def make_env(task: str, **kwargs) -> gym.Env:
    """``gym.make`` for an fm-il task, with a clear error for an unknown task name."""
    return gym.make(task_spec(task).gym_id, **kwargs)


__all__ = ["TASKS", "check_task", "make_env", "task_spec"]
