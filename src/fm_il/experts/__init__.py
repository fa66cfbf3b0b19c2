"""Privileged-state experts, one per task (each task's spec in ``fm_il.tasks`` names its expert)."""

from fm_il.experts.move_bucket import MoveBucketExpert
from fm_il.experts.open_cabinet import OpenCabinetExpert
from fm_il.experts.pick_object import PickObjectExpert
from fm_il.experts.push_chair import PushChairExpert
from fm_il.experts.rl import RLExpert, rl_is_default
from fm_il.tasks import TASKS

EXPERTS = {name: spec.load_expert_class() for name, spec in TASKS.items()}  # the scripted ones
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
