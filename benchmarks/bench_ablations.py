"""The paper's ablations on our ports, each a row of runs beside the BC table's own (same recipe, demos expert
and seeds), for the findings table (``benchmarks.findings``).

    .venv/bin/python -m benchmarks.bench_ablations --ablations no_robot_points --tasks OpenCabinetDrawer-v0 \
        [--seeds 1000 1001 1002] [--deadline HH:MM]

An ablation changes one thing against the BC table's run of the same variant and seed (``ABLATIONS``): the
observation (the demos regenerated with that env option, and evaluated with it: ``--env.robot_points=false``,
``--env.camera_mount=base``), the policy's training flags (``--policy.learned_se3=true``,
``--policy.backbone=sparse_conv``), or only the evaluation of a freshly trained FM-MA (arg-max mixing), which is
then evaluated both ways on the same episodes, a paired comparison. Every run is ``bench_bc.train`` (resumable:
``--deadline`` stops it and the same command continues it) and one ``fm-il eval`` on 50 held-out episodes (episode
seeds from training seed + 1000, as the BC tables). Results accumulate in benchmarks/results/ablations.json after
every run; a run already there is skipped unless ``--force``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
from dataclasses import dataclass, field
from pathlib import Path

from benchmarks import common
from benchmarks.bench_bc import SAVE_EVERY, VARIANTS, evaluate, train, variant_frames
from benchmarks.bench_recipe import RECIPE, ROWS
from benchmarks.common import (
    RUN_EVAL,
    RUN_MODEL,
    complete_demos,
    cpu_model,
    locked,
    parse_deadline,
    task_dataset_root,
    write_result,
)
from fm_il.experts import default_expert
from fm_il.generate import env_kwargs, observation_options
from fm_il.tasks import TASKS

NAME = "ablations"


@dataclass(frozen=True)
class Ablation:
    """One of the paper's ablations: what it changes and on which (task, variants) the paper shows it."""

    about: str
    runs: dict[str, tuple[str, ...]]  # task -> the bench_bc variants it changes
    observation: dict = field(
        default_factory=dict
    )  # env options (generate_dataset's) of demos and evaluation
    train_flags: tuple[str, ...] = ()  # more lerobot-train flags than the recipe's
    eval_flags: tuple[str, ...] = ()  # an evaluation-only ablation: these flags beside a plain evaluation
    default_seeds: tuple[int, ...] = (1000, 1001, 1002)
    # False: train with lerobot-train on LeRobotDataset (an RGB-D dataset: fm-il train's in-memory loader
    # reads point-cloud datasets only)
    fast_data: bool = True


ABLATIONS: dict[str, Ablation] = {
    "no_robot_points": Ablation(
        "the robot's points removed from the cloud before sampling",
        {"OpenCabinetDrawer-v0": ("base", "ee"), "MoveBucket-v0": ("base", "ee_left")},
        observation={"robot_points": False},
    ),
    "camera_on_base": Ablation(
        "the camera rig on the base instead of the head",
        {"OpenCabinetDrawer-v0": ("fm_ma",), "PushChair-v0": ("fm_ma",)},
        observation={"camera_mount": "base"},
    ),
    "learned_se3": Ablation(
        "a learned SE(3) transform in front of each PointNet",
        {"OpenCabinetDrawer-v0": ("fm_ma",)},
        train_flags=("--policy.learned_se3=true",),
    ),
    "sparse_conv": Ablation(
        "the SparseResNet10 backbone instead of PointNet",
        {"OpenCabinetDrawer-v0": ("base", "ee")},
        train_flags=("--policy.backbone=sparse_conv",),
        default_seeds=(1000,),
    ),
    "argmax_mixing": Ablation(
        "FM-MA evaluated with arg-max (MW) instead of softmax mixing",
        {
            t: ("fm_ma",)
            for t in ("OpenCabinetDoor-v0", "OpenCabinetDrawer-v0", "PushChair-v0", "MoveBucket-v0")
        },
        eval_flags=("--policy.eval_mixing=mw",),
    ),
}


def env_flags(observation: dict) -> tuple[str, ...]:
    """``fm-il eval`` flags that give the env these observation options (and the observation kind)."""
    value = lambda v: str(v).lower() if isinstance(v, bool) else str(v)  # noqa: E731
    scene = {k: v for k, v in observation.items() if k != "observation"}
    kind = (f"--env.observation={observation['observation']}",) if "observation" in observation else ()
    return tuple(f"--env.{k}={value(v)}" for k, v in env_kwargs(scene).items()) + kind


def dataset_root(task: str, ablation: Ablation, demos: int, expert: str) -> Path:
    """The BC table's demos, or for an observation ablation its own, named for its options."""
    root = task_dataset_root(task, demos, expert)
    scene = {k: v for k, v in ablation.observation.items() if k != "observation"}
    options = env_kwargs(observation_options(task, **{"camera_mount": None, "robot_points": True, **scene}))
    suffix = "".join(f"_{k}-{str(v).lower()}" for k, v in sorted(options.items()))
    if ablation.observation.get("observation", "point_cloud") != "point_cloud":
        suffix += f"_{ablation.observation['observation']}"
    return root.with_name(root.name + suffix)


def same(record: dict, name: str, task: str, variant: str, seed: int, expert: str) -> bool:
    key = (record["ablation"], record["task"], record["variant"], record["seed"], record["expert"])
    return key == (name, task, variant, seed, expert)


def save(run: dict, table: dict[str, Ablation] = ABLATIONS, name: str = NAME) -> None:
    """Add ``run`` to the results as they are on disk (another queue may have added runs meanwhile)."""
    path = common.RESULTS / f"{name}.json"
    with locked(path):
        runs = json.loads(path.read_text())["runs"] if path.exists() else []
        key = (run["ablation"], run["task"], run["variant"], run["seed"], run["expert"])
        runs = [r for r in runs if not same(r, *key)] + [run]
        runs.sort(key=lambda r: (r["ablation"], r["task"], r["variant"], r["seed"]))
        about = {row: a.about for row, a in table.items()}
        write_result(name, {"recipe": RECIPE, "eval_split": "test", "ablations": about, "runs": runs})


def run_one(name: str, task: str, variant: str, seed: int, args: argparse.Namespace,
            table: dict[str, Ablation] = ABLATIONS) -> dict | None:  # fmt: skip
    """Train (resumable) and evaluate one ablation run; None when ``--deadline`` stopped its training."""
    ablation, recipe, expert = table[name], ROWS[RECIPE], args.expert or default_expert(task)
    dataset = dataset_root(task, ablation, args.demos, expert)
    with locked(dataset):
        complete_demos(task, dataset, args.demos, expert=expert, **ablation.observation)
    rargs = argparse.Namespace(task=task, dataset=str(dataset), steps=args.steps or recipe.steps,
                               batch_size=recipe.batch_size, eval_episodes=args.eval_episodes,
                               eval_batch_size=args.eval_batch_size, output_dir=str(args.output_dir))  # fmt: skip
    run_dir = args.output_dir / task / f"{name}_{variant}_seed{seed}_{expert}"
    info = train(variant, rargs, seed, (*recipe.flags, *ablation.train_flags), run_dir, save_every=SAVE_EVERY,
                 deadline=args.deadline, fast_data=ablation.fast_data)  # fmt: skip
    if info is None:
        return None
    observed = env_flags(ablation.observation)
    result = evaluate(run_dir / RUN_MODEL, run_dir / RUN_EVAL, rargs, seed, extra=observed)
    record = {"ablation": name, "task": task, "variant": variant, "seed": seed, "expert": expert,
              "policy": VARIANTS[variant][0], "frames": variant_frames(variant, task), "dataset": str(dataset),
              "observation": ablation.observation, "eval_flags": [*observed, *ablation.eval_flags], **info}  # fmt: skip
    if ablation.eval_flags:  # paired: this checkpoint as trained, then with the ablation's evaluation
        record["plain"] = result
        result = evaluate(run_dir / RUN_MODEL, run_dir / f"eval_{name}", rargs, seed,
                          extra=(*observed, *ablation.eval_flags))  # fmt: skip
    return record | result | {"cpu": cpu_model()}


def main(table: dict[str, Ablation] = ABLATIONS, name: str = NAME, doc: str = __doc__) -> None:
    """The queue of ``table``'s rows (``bench_rgbd`` runs its own table through it), results in ``<name>.json``."""
    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ablations", nargs="+", default=list(table), choices=list(table))
    p.add_argument("--tasks", nargs="+", default=None, choices=sorted(TASKS), help="default: each ablation's")
    p.add_argument(
        "--variants", nargs="+", default=None, choices=sorted(VARIANTS), help="default: each ablation's"
    )
    p.add_argument("--seeds", nargs="+", type=int, default=None, help="default: each ablation's (three)")
    p.add_argument("--demos", type=int, default=ROWS[RECIPE].demos)
    p.add_argument("--expert", default=None, help="whose demos (default: each task's default expert)")
    p.add_argument("--steps", type=int, default=None, help="training steps (default: the recipe's)")
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--eval-batch-size", type=int, default=5)
    p.add_argument("--output-dir", type=Path, default=Path(f"outputs/bench_{name}"))
    p.add_argument("--force", action="store_true", help="rerun runs that are already in the results")
    p.add_argument("--deadline", default=None, help="UTC HH:MM or ISO time: stop training then (resumable)")
    args = p.parse_args()
    args.deadline = None if args.deadline is None else parse_deadline(args.deadline, dt.datetime.now(dt.UTC))
    path = common.RESULTS / f"{name}.json"
    # one seed of every row first, so a queue cut short still fills each row
    order = [(seed, row, task, variant) for row in args.ablations
             for seed in (args.seeds or table[row].default_seeds)
             for task, variants in table[row].runs.items() if args.tasks is None or task in args.tasks
             for variant in variants if args.variants is None or variant in args.variants]  # fmt: skip
    order.sort(key=lambda k: (k[0], args.ablations.index(k[1])))
    for seed, row, task, variant in order:
        expert = args.expert or default_expert(task)
        done = json.loads(path.read_text())["runs"] if path.exists() else []
        if not args.force and any(same(r, row, task, variant, seed, expert) for r in done):
            continue
        record = run_one(row, task, variant, seed, args, table)
        if record is None:
            print(
                f"{row} {task} {variant} seed {seed}: stopped at the deadline; the same command continues it"
            )
            return
        save(record, table, name)
        print(
            json.dumps({k: record[k] for k in ("ablation", "task", "variant", "seed", "success_rate")}),
            flush=True,
        )


if __name__ == "__main__":
    main()
