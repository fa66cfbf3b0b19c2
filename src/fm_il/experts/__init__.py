"""Privileged-state experts, one per task (each task's spec in ``fm_il.tasks`` names its expert)."""

from collections.abc import Iterator, Mapping

from fm_il.experts.move_bucket import MoveBucketExpert
from fm_il.experts.open_cabinet import OpenCabinetExpert
from fm_il.experts.pick_object import PickObjectExpert
from fm_il.experts.push_chair import PushChairExpert
from fm_il.experts.rl import RLExpert, rl_is_default
from fm_il.tasks import TASKS, task_spec


class _ScriptedExperts(Mapping):
    """Task name -> its scripted expert's class (the spec's ``expert``), for every registered task, those
    registered after this module was imported included."""

    def __getitem__(self, task: str) -> type:
        return task_spec(task).load_expert_class()

    def __contains__(self, task: object) -> bool:
        return task in TASKS

    def __iter__(self) -> Iterator[str]:
        return iter(TASKS)

    def __len__(self) -> int:
        return len(TASKS)


EXPERTS = _ScriptedExperts()
EXPERT_KINDS = ("scripted", "rl")


def default_expert(task: str) -> str:
    """``rl`` where a shipped RL expert is at least as good as the scripted one, else ``scripted``."""
    return "rl" if rl_is_default(task) else "scripted"


def make_expert(task: str, kind: str, env):
    """The ``kind`` expert of ``task`` acting in ``env`` (the unwrapped env)."""
    if kind not in EXPERT_KINDS:
        raise ValueError(f"unknown expert {kind!r}; choose one of {EXPERT_KINDS}")
    return RLExpert(env) if kind == "rl" else EXPERTS[task](env)


__all__ = [
    "EXPERTS",
    "EXPERT_KINDS",
    "RLExpert",
    "default_expert",
    "make_expert",
    "MoveBucketExpert",
    "OpenCabinetExpert",
    "PickObjectExpert",
    "PushChairExpert",
]
