"""BC success of the single-frame PointNet policy per frame, trained and evaluated through LeRobot.

    .venv/bin/python -m benchmarks.bench_bc --dataset outputs/datasets/pick_object_100 \
        --frames world ee --steps 2500 --batch-size 32 --eval-episodes 50

For each frame: ``lerobot-train --policy.type=fm_pointnet --policy.frame=F`` on the dataset, then
``lerobot-eval`` on the held-out objects (``--env.split=test``). Writes
benchmarks/results/bc_PickObject-v0.json (updated after every frame, so partial results survive).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import time
from pathlib import Path

from benchmarks.common import RESULTS, write_result
from fm_il.cli import eval_summary, lerobot_eval_command, lerobot_train_command


def train_and_eval(frame: str, args: argparse.Namespace, seed: int) -> dict:
    run = Path(args.output_dir) / f"{frame}_seed{seed}"
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    run.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(run / "train.log", "w") as log_file:
        subprocess.run(
            lerobot_train_command(args.task, args.dataset, frame, args.steps, args.batch_size, args.num_workers,
                                  output_dir=run / "train", log_freq=100, extra=(f"--seed={seed}",)),
            check=True, env=env, stdout=log_file, stderr=subprocess.STDOUT,
        )  # fmt: skip
    train_s = time.perf_counter() - t0
    losses = [float(x) for x in re.findall(r" loss:([0-9.]+)", (run / "train.log").read_text())]
    t0 = time.perf_counter()
    with open(run / "eval.log", "w") as log_file:
        subprocess.run(
            lerobot_eval_command(run / "train/checkpoints/last/pretrained_model", args.task, args.eval_episodes,
                                 args.eval_batch_size, output_dir=run / "eval",
                                 extra=("--env.split=test", f"--seed={seed + 1000}")),
            check=True, env=env, stdout=log_file, stderr=subprocess.STDOUT,
        )  # fmt: skip
    eval_s = time.perf_counter() - t0
    overall = eval_summary(run / "eval")
    return {
        "frame": frame,
        "seed": seed,
        "success_rate": overall["pc_success"] / 100.0,
        "n_episodes": overall["n_episodes"],
        "avg_max_reward": overall.get("avg_max_reward"),
        "final_train_loss": losses[-1] if losses else None,
        "train_seconds": train_s,
        "train_samples_per_second": args.steps * args.batch_size / train_s,
        "eval_seconds": eval_s,
        "run_dir": str(run),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="PickObject-v0")
    p.add_argument("--dataset", default="outputs/datasets/pick_object_100")
    p.add_argument("--frames", nargs="+", default=["world", "ee"])
    p.add_argument("--seeds", nargs="+", type=int, default=[1000])
    p.add_argument("--steps", type=int, default=2500)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--num-workers", type=int, default=1)
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--eval-batch-size", type=int, default=5)
    p.add_argument("--output-dir", default="outputs/bench_bc")
    args = p.parse_args()
    name = f"bc_{args.task}"
    budget = {"steps": args.steps, "batch_size": args.batch_size}
    # Runs with the same budget accumulate across invocations (more seeds later); a new budget starts over.
    previous = RESULTS / f"{name}.json"
    runs = []
    if previous.exists() and json.loads(previous.read_text()).get("budget") == budget:
        runs = json.loads(previous.read_text())["runs"]
    for frame in args.frames:
        for seed in args.seeds:
            runs = [r for r in runs if (r["frame"], r["seed"]) != (frame, seed)]
            runs.append(train_and_eval(frame, args, seed))
            write_result(name, {"task": args.task, "dataset": args.dataset, "policy": "fm_pointnet",
                                "budget": budget,
                                "eval_split": "test (held-out objects)", "runs": runs})  # fmt: skip
    print(json.dumps(json.loads((RESULTS / f"{name}.json").read_text())["runs"], indent=1))


if __name__ == "__main__":
    main()
