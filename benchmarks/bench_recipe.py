"""The BC recipe for PickObject: each lever as its own row, then the chosen recipe on every frame.

    .venv/bin/python -m benchmarks.bench_recipe --rows paper_6k paper cosine cosine_ema ... --seeds 1000

A row is a named training recipe (``ROWS``: budget, dataset and ``--policy.*`` flags); each (row,
variant, seed) is one ``fm-il train`` + ``fm-il eval`` run on 50 held-out episodes (lerobot-eval's
success and the stage breakdown). Rows build on each other in the order listed (keep what helps);
``paper`` rows are the paper's recipe (single-step MSE, constant lr) at growing budgets.
``--eval-seeds`` re-evaluates finished checkpoints with other episode seeds, which separates the
evaluation's sampling spread from the training seed's; ``--train-objects`` evaluates them on the
training objects too (a policy that fits its demos but fails on new objects overfits). ``--deadline`` (UTC)
starts no training that would end later (``bench_bc.expected_seconds`` over the recorded runs with the
row's budget), so a queue never leaves a half-trained run behind; each run records its ``threads``.

Each row's demos are generated on first use (seed 0;
``outputs/datasets/pick_object_<demos>[_noise<std>][_<expert>]``), by the scripted expert except where a row
names another: the study compares recipes on fixed demos, whatever the task's default expert, and the
recipe's row on another expert's demos (``recipe_row``: ``chunk_scale_rl``) is PickObject's BC table for
that expert, as ``bench_task_bc``'s are the other tasks'.
Results accumulate in benchmarks/results/bc_recipe_PickObject-v0.json (written after every run; a run
already there is skipped unless ``--force``), so the benchmark can be stopped and continued.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import os
from dataclasses import dataclass
from pathlib import Path

from benchmarks.bench_bc import VARIANTS, evaluate, expected_seconds, train, variant_frames
from benchmarks.common import (
    RECIPE_TASK,
    RESULTS,
    RUN_EVAL,
    RUN_MODEL,
    complete_demos,
    cpu_model,
    expert_suffix,
    fits,
    parse_deadline,
    run_expert,
    task_dataset_root,
    torch_threads,
    write_result,
)
from fm_il.experts import EXPERT_KINDS

COSINE = ("--policy.lr_schedule=warmup_cosine", "--policy.lr_warmup_steps=500")
EMA = ("--policy.ema_decay=0.999",)
CHUNK = ("--policy.chunk_size=8", "--policy.temporal_ensemble_coeff=0.01")
SCALE = ("--policy.geometry_scale=10",)
AUG = ("--policy.aug_jitter_std=0.003", "--policy.aug_point_dropout=0.1",
       "--policy.aug_frame_rotation_deg=2", "--policy.aug_frame_translation=0.01")  # fmt: skip


@dataclass(frozen=True)
class Row:
    description: str
    steps: int
    batch_size: int = 32
    flags: tuple[str, ...] = ()
    demos: int = 100
    action_noise: float = 0.0  # DART noise of the expert's executed actions while generating the demos
    builds_on: str | None = None
    expert: str = "scripted"  # whose demos

    @property
    def dataset(self) -> str:
        """The demos (generated with seed 0 if missing: the 200-demo set starts with the 100-demo one)."""
        noise = f"_noise{self.action_noise:g}" if self.action_noise else ""
        return f"outputs/datasets/pick_object_{self.demos}{noise}{expert_suffix(self.expert)}"


def recipe_row(expert: str) -> str:
    """The row that trains the recommended recipe (``RECIPE``, on the scripted expert's demos) on ``expert``'s
    demos: ``RECIPE`` plus the expert's folder suffix."""
    name = RECIPE + expert_suffix(expert)
    if name not in ROWS:
        raise ValueError(f"no bench_recipe row trains the recipe on the {expert!r} expert's demos")
    return name


def bc_dataset(task: str, expert: str, demos: int = 100) -> Path:
    """The demos the BC tables train on: PickObject's are its recipe row's for that expert (``recipe_row``),
    every other task's ``task_dataset_root``."""
    if task == RECIPE_TASK and demos == ROWS[RECIPE].demos:
        return Path(ROWS[recipe_row(expert)].dataset)
    return task_dataset_root(task, demos, expert)


def bc_results(task: str) -> Path:
    """The results file of the task's BC table: the recipe task's (PickObject's) are this benchmark's recipe
    runs (row ``RECIPE``), every other task's ``bench_task_bc``'s (which runs the recipe only)."""
    return RESULTS / (f"{NAME}.json" if task == RECIPE_TASK else f"bc_{task}.json")


def is_recipe_run(task: str, run: dict, expert: str | None = None) -> bool:
    """Whether a run of ``bc_results(task)`` trained the recipe (on ``expert``'s demos, if given): in the recipe
    task's file only the recipe rows did; every run of the other tasks' files did."""
    if task != RECIPE_TASK:
        return expert is None or run_expert(run) == expert
    experts = EXPERT_KINDS if expert is None else (expert,)
    return run.get("row") in {recipe_row(e) for e in experts}


LEVER_STEPS = 15_000
ROWS: dict[str, Row] = {
    "paper_6k": Row("paper recipe (single-step MSE, constant lr), 6k steps: the starting point", 6000),
    "paper": Row("paper recipe, lever budget", LEVER_STEPS),
    "cosine": Row("+ warm-up (500 steps) and cosine decay", LEVER_STEPS, flags=COSINE, builds_on="paper"),
    "cosine_ema": Row("+ EMA of the weights (0.999)", LEVER_STEPS, flags=COSINE + EMA, builds_on="cosine"),
    "cosine_ema_chunk": Row(
        "+ action chunks of 8 with temporal ensembling (0.01)",
        LEVER_STEPS,
        flags=COSINE + EMA + CHUNK,
        builds_on="cosine_ema",
    ),
    "cosine_ema_aug": Row(
        "+ point-cloud augmentation (jitter 3 mm, 10 % point dropout, frame noise 2 deg / 1 cm)",
        LEVER_STEPS,
        flags=COSINE + EMA + AUG,
        builds_on="cosine_ema",
    ),
    "chunk_dart": Row(
        "chunks, demos recorded with DART noise (std 0.05 on the executed action; the label is the expert's)",
        LEVER_STEPS,
        flags=COSINE + EMA + CHUNK,
        action_noise=0.05,
        builds_on="cosine_ema_chunk",
    ),
    "chunk_scale": Row(
        "chunks, xyz and goal in decimetres (geometry_scale 10) instead of metres: the chosen recipe",
        LEVER_STEPS,
        flags=COSINE + EMA + CHUNK + SCALE,
        builds_on="cosine_ema_chunk",
    ),
    # Later levers build on the best row so far (chunk_scale): keep what helps.
    "scale_aug": Row(
        "chosen recipe + point-cloud augmentation",
        LEVER_STEPS,
        flags=COSINE + EMA + CHUNK + SCALE + AUG,
        builds_on="chunk_scale",
    ),
    "scale_batch64": Row(
        "chosen recipe at batch 64 (the same number of samples)",
        LEVER_STEPS // 2,
        batch_size=64,
        flags=COSINE + EMA + CHUNK + SCALE,
        builds_on="chunk_scale",
    ),
    "scale_demos200": Row(
        "chosen recipe on 200 demos instead of 100",
        LEVER_STEPS,
        flags=COSINE + EMA + CHUNK + SCALE,
        demos=200,
        builds_on="chunk_scale",
    ),
}
NAME = f"bc_recipe_{RECIPE_TASK}"
RECIPE = (
    "chunk_scale"  # the row whose flags are the recommended recipe (configs/pick_object_bc_recipe_*.json)
)
CONFIGS = RESULTS.parent.parent / "configs"
# PickObject's default expert became the RL one (session 14): its BC table on that expert's demos is the
# recipe's row with only the demos changed.
ROWS[RECIPE + expert_suffix("rl")] = dataclasses.replace(
    ROWS[RECIPE],
    description="chosen recipe on the RL expert's demos (PickObject's default expert) instead of the scripted one's",
    expert="rl",
    builds_on=RECIPE,
)


def export_train_config(run: Path, dest: Path) -> None:
    """A finished run's ``train_config.json`` (LeRobot's own) as a shipped config: the dataset features and
    the run's paths left for LeRobot to fill in, so ``fm-il train --config_path=...`` reruns it."""
    cfg = json.loads((run / RUN_MODEL / "train_config.json").read_text())
    cfg["policy"]["input_features"], cfg["policy"]["output_features"] = {}, {}
    cfg["output_dir"] = cfg["job_name"] = cfg["checkpoint_path"] = None
    dest.write_text(json.dumps(cfg, indent=2) + "\n")


def row_args(row: Row, args: argparse.Namespace) -> argparse.Namespace:
    return argparse.Namespace(task=args.task, dataset=row.dataset, steps=row.steps, batch_size=row.batch_size,
                              eval_episodes=args.eval_episodes, eval_batch_size=args.eval_batch_size,
                              output_dir=args.output_dir)  # fmt: skip


def same_budget(runs: list[dict], row: Row) -> list[dict]:
    """The recorded runs with ``row``'s training budget, which estimate its runs' durations. A run recorded
    before runs said their ``threads`` is taken to have used every core (torch's default): the conservative
    reading, which makes a one-thread queue expect it to take longer."""
    return [r | {"threads": r.get("threads", os.cpu_count())} for r in runs
            if (r["steps"], r["batch_size"]) == (row.steps, row.batch_size)]  # fmt: skip


def run_dir(args: argparse.Namespace, row: str, variant: str, seed: int) -> Path:
    return Path(args.output_dir) / row / f"{variant}_seed{seed}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default=RECIPE_TASK)
    p.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    p.add_argument("--variants", nargs="+", default=["fm_ma"], choices=["base", "ee", "fm_ma"])
    p.add_argument("--seeds", nargs="+", type=int, default=[1000])
    p.add_argument("--eval-seeds", nargs="*", type=int, default=[],
                   help="extra episode-seed starts to re-evaluate each finished checkpoint with")  # fmt: skip
    p.add_argument("--train-objects", action="store_true",
                   help="also evaluate each finished checkpoint on the training objects (over- or under-fitting?)")  # fmt: skip
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--eval-batch-size", type=int, default=5)
    p.add_argument("--output-dir", default="outputs/bench_recipe")
    p.add_argument("--force", action="store_true", help="rerun runs that are already in the results")
    p.add_argument("--export-configs", action="store_true",
                   help=f"write the {RECIPE} row's train config (first seed's run) to "
                        "configs/pick_object_bc_recipe_<variant>.json")  # fmt: skip
    p.add_argument(
        "--deadline", default=None, help="UTC HH:MM or ISO time: start no training that would end later"
    )
    args = p.parse_args()
    deadline = None if args.deadline is None else parse_deadline(args.deadline, dt.datetime.now(dt.UTC))
    path = RESULTS / f"{NAME}.json"
    previous = json.loads(path.read_text()) if path.exists() else {}
    runs, datasets = previous.get("runs", []), previous.get("datasets", {})

    def save() -> None:
        write_result(NAME, {
            "task": args.task, "eval_split": "test (held-out objects)", "training": "fm-il train (LeRobot loop)",
            "recipe": RECIPE,
            "rows": {k: {"description": r.description, "steps": r.steps, "batch_size": r.batch_size,
                         "flags": list(r.flags), "demos": r.demos, "builds_on": r.builds_on, "expert": r.expert}
                     for k, r in ROWS.items()},
            "datasets": datasets, "runs": runs,
        })  # fmt: skip

    for row_name in args.rows:
        row = ROWS[row_name]
        rargs = row_args(row, args)
        # Generate (or finish) the row's demos; a complete dataset made with the same settings is kept.
        gen = complete_demos(
            args.task, Path(row.dataset), row.demos, action_noise=row.action_noise, expert=row.expert
        )
        datasets[row.dataset] = {"episodes": gen.episodes, "attempts": gen.attempts, "expert": row.expert,
                                 "expert_success": gen.success_rate, "action_noise": row.action_noise}  # fmt: skip
        for seed in args.seeds:
            for variant in args.variants:
                key = (row_name, variant, seed)
                done = next((r for r in runs if (r["row"], r["variant"], r["seed"]) == key), None)
                run = run_dir(args, row_name, variant, seed)
                if done is None or args.force:
                    expected = expected_seconds(
                        same_budget(runs, row), variant, args.task, threads=torch_threads(), cpu=cpu_model()
                    )
                    if not fits(deadline, expected, dt.datetime.now(dt.UTC)):
                        print(f"skipping {row_name} {variant} seed {seed}: about {expected / 60:.0f} min would end "
                              "after the deadline")  # fmt: skip
                        continue
                    info = train(variant, rargs, seed, extra=row.flags, run=run)
                    info |= evaluate(run / RUN_MODEL, run / RUN_EVAL, rargs, seed)
                    done = {"row": row_name, "variant": variant, "seed": seed, "policy": VARIANTS[variant][0],
                            "frames": variant_frames(variant, args.task), "steps": row.steps, "batch_size": row.batch_size,
                            "demos": row.demos, "expert": row.expert, "cpu": cpu_model(), "threads": torch_threads(), **info,
                            "reevaluations": []}  # fmt: skip
                    runs = [r for r in runs if (r["row"], r["variant"], r["seed"]) != key] + [done]
                    save()
                    print(
                        json.dumps({k: done[k] for k in ("row", "variant", "seed", "success_rate")}),
                        flush=True,
                    )
                if args.train_objects and "train_objects" not in done:
                    done["train_objects"] = evaluate(run / RUN_MODEL,
                                                     run / "eval_train_objects", rargs, seed, split="train")  # fmt: skip
                    save()
                    print(json.dumps({"row": row_name, "variant": variant, "seed": seed, "train_objects":
                                      done["train_objects"]["success_rate"]}), flush=True)  # fmt: skip
                if args.export_configs and row_name == RECIPE and seed == args.seeds[0]:
                    export_train_config(run, CONFIGS / f"pick_object_bc_recipe_{variant}.json")
                for eval_seed in args.eval_seeds:
                    if any(e["eval_seed"] == eval_seed for e in done["reevaluations"]):
                        continue
                    res = evaluate(run / RUN_MODEL, run / f"eval_{eval_seed}",
                                   rargs, seed, eval_seed=eval_seed)  # fmt: skip
                    if (
                        eval_seed == done["eval_seed"]
                    ):  # the same episodes again: is evaluation deterministic?
                        res["same_outcomes_as_first_eval"] = res["episodes"] == done["episodes"]
                    done["reevaluations"].append(res)
                    save()
                    print(json.dumps({"row": row_name, "variant": variant, "seed": seed, "eval_seed": eval_seed,
                                      "success_rate": res["success_rate"]}), flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
