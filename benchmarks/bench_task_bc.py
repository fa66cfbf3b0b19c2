"""BC on any task with the recommended recipe: the paper's frame comparison on a new task.

    .venv/bin/python -m benchmarks.bench_task_bc --task OpenCabinetDrawer-v0 \
        --variants base ee target fm_ma fm_ma_target --seeds 1000 1001 1002

Generates the task's 100 expert demos on first use (seed 0, ``benchmarks.common.task_dataset_root``: the
task's default expert's unless ``--expert`` names one), then for every (variant, seed) one ``fm-il train``
with the flags of ``bench_recipe.ROWS[RECIPE]`` and one ``fm-il eval`` on 50 held-out episodes (episode seeds
from training seed + 1000; success and the stage breakdown). Results accumulate in
benchmarks/results/bc_<task>.json after every run (a run already there on the same expert's demos is skipped
unless ``--force``; when a task's default expert changes, every row is rerun on the new expert's demos beside
the old rows), so a long table can be built over several sessions. Every run is resumable: it checkpoints
every ``SAVE_EVERY`` steps and a later call continues it (``bench_bc.train``; on the same machine and threads
the weights are an uninterrupted run's). ``--deadline`` (UTC) stops training then: the queue takes the first
run it expects to end by the deadline, judged from the longest recorded run of its kind, scaled to this
queue's threads, to this CPU model and to the training left (``expected_seconds``); when no run left would end
by then, it trains the first started run (else the first of all) until the deadline, so a run longer than a
session (a FrameMiner at one thread on a slow CPU) is built over several; it never starts an evaluation that
would end after the deadline. Each run records its ``cpu`` and ``threads`` (``OMP_NUM_THREADS``, else every
core). Two queues may share a task (disjoint ``--seeds`` or ``--variants``, e.g. one thread each): the second
waits while the first generates the demos, and each adds its runs to the results file as it is on disk
(``save_run``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import functools
import json
import shutil
from pathlib import Path

from lerobot.datasets.io_utils import load_info

from benchmarks.bench_bc import (
    SAVE_EVERY,
    VARIANTS,
    evaluate,
    expected_seconds,
    steps_trained,
    train,
    train_identity,
    variant_frames,
)
from benchmarks.bench_recipe import RECIPE, ROWS
from benchmarks.common import (
    RESULTS,
    RUN_EVAL,
    RUN_MODEL,
    bc_datasets,
    complete_demos,
    cpu_model,
    expert_suffix,
    fits,
    locked,
    parse_deadline,
    same_run,
    task_dataset_root,
    torch_threads,
    write_result,
)
from fm_il.experts import EXPERT_KINDS, default_expert
from fm_il.generate import GenerationResult
from fm_il.tasks import TASKS, task_spec


def task_variants(task: str) -> list[str]:
    """The paper's comparison on a task: every single frame, FM-MA with and without the target frame, and on
    the dual-arm tasks FM-FC and FM-TG too."""
    hands = [f for f in task_spec(task).frames if f.startswith("ee")]
    fusions = ["fm_ma", "fm_ma_target"] + (["fm_fc", "fm_tg"] if len(hands) > 1 else [])
    return ["base", *hands, "target", *fusions]


def other_task_runs(task: str, steps: int) -> list[dict]:
    """Every other task's runs recorded by this benchmark (their durations estimate a kind of run not yet seen
    here), each with its ``steps_ratio``: ``steps`` over the training steps it ran."""
    out = []
    for t in sorted(TASKS):
        path = RESULTS / f"bc_{t}.json"
        record = json.loads(path.read_text()) if t != task and path.exists() else {}
        if "recipe" in record:  # bc_PickObject-v0.json is bench_bc's (another layout)
            out += [r | {"steps_ratio": steps / record["steps"]} for r in record.get("runs", [])]
    return out


def pick_run[K](
    pending: list[K], left: dict[K, float | None], least: dict[K, float | None], started: dict[K, bool],
    deadline: dt.datetime | None, now: dt.datetime,
) -> tuple[K, bool] | None:  # fmt: skip
    """The next of ``pending`` to train and whether it is expected to end by ``deadline``: the first whose
    ``left`` (expected seconds to its end) fits, else, to fill the time left, the first already ``started``
    (else the first of all) whose ``least`` (one checkpoint's training and an evaluation) fits, trained until
    the deadline and continued by the next call; None when not even that fits."""
    if fitting := [k for k in pending if fits(deadline, left[k], now)]:
        return fitting[0], True
    partial = [k for k in sorted(pending, key=lambda k: not started[k]) if fits(deadline, least[k], now)]
    return (partial[0], False) if partial else None


def run_name(variant: str, seed: int, expert: str) -> str:
    """A run's folder: another expert's run must not replace the scripted run's checkpoint (``train`` starts
    a run folder afresh), so it names its expert."""
    return f"{variant}_seed{seed}{expert_suffix(expert)}"


def demo_set_record(gen: GenerationResult, expert: str) -> dict:
    """The results file's record of the demos the runs learn from. Its frame count goes into every run too
    (``demo_total_frames``): a set regenerated on another CPU model is other trajectories (the expert's
    rollouts round differently there), and a run must say which set it learned from. Read from the dataset's
    metadata: ``gen.frames`` counts only the frames the last (resumed) generation call wrote."""
    return {"root": str(gen.root), "expert": expert, "episodes": gen.episodes, "attempts": gen.attempts,
            "expert_success": gen.success_rate, "total_frames": load_info(Path(gen.root)).total_frames}  # fmt: skip


def load_results(path: Path) -> dict:
    return json.loads(path.read_text()) if path.exists() else {}


def save_run(path: Path, header: dict, demos: dict, run: dict) -> None:
    """Add ``run`` (trained on ``demos``, its dataset record) to the results file as it is on disk now: another
    queue on the same task (other seeds or variants) writes the same file, and neither may drop the other's
    runs. A run of the same variant, seed and expert is replaced."""
    with locked(path):
        now = load_results(path)
        expert = demos["expert"]
        runs = [r for r in now.get("runs", []) if not same_run(r, run["variant"], run["seed"], expert)]
        write_result(path.stem, {**header, "expert": expert, "datasets": bc_datasets(now) | {expert: demos},
                                 "runs": [*runs, run]})  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, choices=sorted(TASKS))
    p.add_argument(
        "--variants", nargs="+", default=None, choices=sorted(VARIANTS), help="default: task_variants"
    )
    p.add_argument("--seeds", nargs="+", type=int, default=[1000, 1001, 1002])
    p.add_argument("--demos", type=int, default=100)
    p.add_argument("--expert", default=None, choices=EXPERT_KINDS, help="whose demos (default: the task's)")
    p.add_argument("--steps", type=int, default=None, help="training steps (default: the recipe's)")
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--eval-batch-size", type=int, default=5)
    p.add_argument("--output-dir", default=None, help="default outputs/bench_task_bc/<task>")
    p.add_argument("--force", action="store_true", help="rerun runs that are already in the results")
    p.add_argument(
        "--deadline", default=None, help="UTC HH:MM or ISO time: start no run that would end later"
    )
    args = p.parse_args()
    deadline = None if args.deadline is None else parse_deadline(args.deadline, dt.datetime.now(dt.UTC))
    args.variants = args.variants or task_variants(args.task)
    recipe = ROWS[RECIPE]
    name = f"bc_{args.task}" + ("" if args.steps is None else f"_steps{args.steps}")
    expert = args.expert or default_expert(args.task)
    dataset = task_dataset_root(args.task, args.demos, expert)
    out = Path(args.output_dir or f"outputs/bench_task_bc/{args.task}")
    path = RESULTS / f"{name}.json"
    with locked(dataset):  # a second queue on this task waits here, then resumes the finished dataset
        gen = complete_demos(args.task, dataset, args.demos, expert=expert)
    steps = args.steps or recipe.steps
    rargs = argparse.Namespace(task=args.task, dataset=str(dataset), steps=steps, batch_size=recipe.batch_size,
                               eval_episodes=args.eval_episodes, eval_batch_size=args.eval_batch_size,
                               output_dir=str(out))  # fmt: skip

    demos = demo_set_record(gen, expert)
    header = {"task": args.task, "recipe": RECIPE, "recipe_flags": list(recipe.flags), "steps": steps,
              "batch_size": recipe.batch_size, "eval_split": "test"}  # fmt: skip

    cpu, threads = cpu_model(), torch_threads()
    pending = [(seed, variant) for seed in args.seeds for variant in args.variants]
    while pending:
        runs = load_results(path).get("runs", [])  # with another queue's runs finished meanwhile
        if not args.force:
            pending = [(s, v) for s, v in pending if not any(same_run(r, v, s, expert) for r in runs)]
        folders = {(s, v): out / run_name(v, s, expert) for s, v in pending}
        others = other_task_runs(args.task, steps)
        estimate = functools.partial(expected_seconds, runs, task=args.task, other_tasks=others, threads=threads,
                                     cpu=cpu)  # fmt: skip
        what = {(s, v): train_identity(v, rargs, s, recipe.flags) for s, v in pending}
        trained = {key: steps_trained(folder, what[key]) for key, folder in folders.items()}
        left = {(s, v): estimate(v, remaining=1 - trained[s, v] / steps) for s, v in pending}
        # one checkpoint interval's training and an evaluation: the least worth starting before the deadline
        least = {(s, v): estimate(v, remaining=SAVE_EVERY / steps) for s, v in pending}
        if deadline is not None and not any(r.get("cpu") == cpu for r in [*runs, *others]):
            print(f"no run recorded on this CPU ({cpu}) yet: the deadline judges from other CPUs' runs, as "
                  "they took there")  # fmt: skip
        choice = pick_run(pending, left, least, {k: n > 0 for k, n in trained.items()}, deadline,
                          dt.datetime.now(dt.UTC))  # fmt: skip
        if choice is None:
            for seed, variant in pending:
                print(f"skipping {variant} seed {seed}: about {left[seed, variant] / 60:.0f} min would end after "
                      "the deadline")  # fmt: skip
            break
        (seed, variant), ends = choice
        run = folders[seed, variant]
        if not ends:
            print(f"{variant} seed {seed}: about {left[seed, variant] / 60:.0f} min would end after the deadline "
                  "(as would every run left): trained until then; the same command continues it", flush=True)  # fmt: skip
        if any(same_run(r, variant, seed, expert) for r in runs) and trained[seed, variant] >= steps:
            shutil.rmtree(run)  # --force on a recorded run: its finished training is trained afresh
        info = train(variant, rargs, seed, recipe.flags, run, save_every=SAVE_EVERY, deadline=deadline)
        if info is None:
            done = steps_trained(run, what[seed, variant])
            print(f"{variant} seed {seed}: stopped at the deadline after {done} of {steps} steps: the same command "
                  "continues it")  # fmt: skip
            break
        if not fits(deadline, estimate(variant, remaining=0.0), dt.datetime.now(dt.UTC)):
            print(f"{variant} seed {seed}: trained; its evaluation would end after the deadline: the same command "
                  "evaluates it")  # fmt: skip
            break
        info |= evaluate(run / RUN_MODEL, run / RUN_EVAL, rargs, seed)
        # info names the CPU model and threads its training ran on
        record = {"variant": variant, "seed": seed, "expert": expert, "policy": VARIANTS[variant][0],
                  "frames": variant_frames(variant, args.task), "demo_total_frames": demos["total_frames"], **info}  # fmt: skip
        save_run(path, header, demos, record)
        print(json.dumps({"task": args.task, "variant": variant, "seed": seed,
                          "success_rate": info["success_rate"]}), flush=True)  # fmt: skip
        pending.remove((seed, variant))


if __name__ == "__main__":
    main()
