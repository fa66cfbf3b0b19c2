"""The one training loop of fm-il's RL (``fm-il finetune`` with either algorithm, ``fm-il expert train``):
collect and update in units, count env steps and wall time, evaluate and checkpoint on a fixed grid of env
steps, and resume from what the last checkpoint saved.

What a unit is belongs to the algorithm: one PPO rollout and its update, or one residual TD3 segment. So does
what a checkpoint holds (``checkpoint``, called with the last unit's statistics): the loop only says when.
:class:`RunConfig` is the part of the configuration every such run has; each command's draccus config extends it,
so ``--output_dir``, ``--resume``, ``--seed``, ``--eval_freq`` and ``--eval_episodes`` mean the same everywhere.
"""

# No `from __future__ import annotations`: draccus reads the config classes' real annotations.
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from fm_il.errors import ConfigError
from fm_il_apps.rl.ppo import recent_episodes


@dataclass
class RunConfig:
    """The settings of the loop itself, shared by ``fm-il finetune`` and ``fm-il expert train``."""

    output_dir: Path | None = None  # checkpoints, the learning curve and best/ go there
    resume: bool = False  # continue from output_dir/checkpoints/last
    seed: int = 0
    eval_freq: int = (
        20_000  # env steps between evaluations and checkpoints (also one at the start and the end)
    )
    eval_episodes: int = 20  # per split: training objects (they choose best/) and held-out (the curve only)

    def validate(self) -> None:
        for name in ("eval_freq", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name} must be >= 1, got {getattr(self, name)}")


def collection_threads(num_envs: int) -> int:
    """Torch intra-op threads for the learner while ``num_envs`` env processes simulate: the cores they
    leave. On 2 cores with 2 envs a second torch thread only contends with them: the policy in the loop
    ran at 89-124 env steps/s with 2 threads and 148-150 with 1, and with updates 50-52 vs 48-54
    (PickObject-v0, AMD EPYC, session 32; ``benchmarks.bench_finetune`` ``loop_speeds`` measures it)."""
    return max(1, (os.cpu_count() or 1) - num_envs)


@contextmanager
def intra_op_threads(n: int) -> Iterator[None]:
    """``torch.set_num_threads(n)`` inside the block only (evaluation keeps LeRobot's own setting)."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def run_training(
    progress: dict,
    total_env_steps: int,
    eval_freq: int,
    unit: Callable[[Callable[[int], None]], tuple[int, dict]],
    checkpoint: Callable[[dict | None], None],
    desc: str,
) -> dict:
    """Run ``unit`` until ``progress["env_steps"]`` reaches ``total_env_steps``. ``unit(on_step)`` collects (calling
    ``on_step(n)`` as env steps pass) and updates, and returns (env steps it took, statistics). ``checkpoint``
    runs at the start of a new run (the untrained policy is the curve's first point), whenever the env steps
    cross a multiple of ``eval_freq``, and at the end. ``progress`` holds ``env_steps``, ``wall_s``,
    ``curve`` and ``train_episodes`` and is what a checkpoint saves; a resumed run passes it back."""
    if not progress["curve"]:
        checkpoint(None)
    bar = tqdm(total=total_env_steps, initial=progress["env_steps"], desc=desc, unit="step")
    t_start = time.perf_counter() - progress["wall_s"]
    while progress["env_steps"] < total_env_steps:
        before = progress["env_steps"]
        steps, stats = unit(bar.update)
        progress["env_steps"] += steps
        progress["wall_s"] = time.perf_counter() - t_start
        bar.set_postfix(train_success=recent_episodes(progress["train_episodes"])["train_success"])
        if (
            progress["env_steps"] // eval_freq > before // eval_freq
            or progress["env_steps"] >= total_env_steps
        ):
            checkpoint(stats)
    bar.close()
    return progress


def keep_if_best(progress: dict, env_steps: int, train_success: float) -> None:
    """The result a run keeps (``progress["best"]``, ``best/``) is the checkpoint with the highest success on
    the training objects, the first of ties: never chosen on the held-out episodes that report it."""
    best = progress["best"]
    if best is None or train_success > best["train_success"]:
        progress["best"] = {"env_steps": env_steps, "train_success": train_success}
