"""Time to generate a task's dataset with its expert (the task's default unless ``--expert``), and the
expert's success rate.

    .venv/bin/python -m benchmarks.bench_generate --task OpenCabinetDoor-v0 --episodes 100

Writes benchmarks/results/generate_<task>.json. The default root is PickObject's
``outputs/datasets/pick_object_100`` (bench_recipe's, the scripted expert's) and
``benchmarks.common.task_dataset_root`` (bench_task_bc's) for the other tasks, so the benchmarks train on the
very demos timed here. The expert's success rate on the training
objects is the fraction of attempts kept; on held-out objects it is measured by separate rollouts.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from benchmarks.bench_recipe import bc_dataset
from benchmarks.common import write_result
from fm_il.envs import make_env
from fm_il.experts import EXPERT_KINDS, default_expert, make_expert
from fm_il.generate import generate_dataset
from fm_il.tasks import TASKS


def expert_success(task: str, split: str, episodes: int, seed: int, kind: str = "scripted") -> dict:
    env = make_env(task, split=split, render_mode=None)
    expert = make_expert(task, kind, env.unwrapped)
    successes, lengths = [], []
    for ep in range(episodes):
        env.reset(seed=seed + ep)
        expert.reset()
        while True:
            _, _, terminated, truncated, info = env.step(expert.act())
            if terminated or truncated:
                break
        successes.append(bool(info["is_success"]))
        lengths.append(env.unwrapped.elapsed_steps)
    env.close()
    return {"split": split, "episodes": episodes, "success_rate": float(np.mean(successes)),
            "mean_length": float(np.mean(lengths))}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, choices=sorted(TASKS))
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument(
        "--root", default=None, help="dataset folder (default: the one the BC benchmarks train on)"
    )
    p.add_argument("--heldout-episodes", type=int, default=50)
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--expert", default=None, choices=EXPERT_KINDS, help="default: the task's default expert")
    args = p.parse_args()

    expert = args.expert or default_expert(args.task)
    if args.root is None:
        args.root = str(bc_dataset(args.task, expert, args.episodes))
    t0 = time.perf_counter()
    res = generate_dataset(
        args.task, args.root, n_episodes=args.episodes, overwrite=args.overwrite, expert=expert
    )
    gen_s = time.perf_counter() - t0
    heldout = expert_success(args.task, "test", args.heldout_episodes, seed=10_000, kind=expert)
    write_result(
        f"generate_{args.task}",
        {
            "task": args.task,
            "expert": expert,
            "root": str(args.root),
            "episodes": res.episodes,
            "frames": res.frames,
            "attempts": res.attempts,
            "generate_seconds": gen_s,
            "frames_per_second": res.frames / gen_s,
            "expert_success_train": res.success_rate,
            "expert_success_heldout": heldout,
        },
    )


if __name__ == "__main__":
    main()
