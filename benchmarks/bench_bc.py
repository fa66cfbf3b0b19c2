"""BC success on PickObject of the single-frame policies and the FrameMiners, trained and evaluated
through LeRobot with the same budget for every variant.

    .venv/bin/python -m benchmarks.bench_bc --dataset outputs/datasets/pick_object_100 --steps 2000

Each variant: ``fm-il train`` (LeRobot's training loop, in-memory dataset) with the variant's
``--policy.*`` flags, then ``lerobot-eval`` on the held-out objects (``--env.split=test``). ``fm_ma_mw``
trains nothing: it evaluates each ``fm_ma`` checkpoint with ``--policy.eval_mixing=mw`` (hard arg-max).
``fm_ma_bf16`` trains fm_ma with ``--policy.pointnet_impl=fast_bf16`` (the fused kernel's bfloat16 matmuls);
``fm_ma_bf16_eval`` evaluates the (float32-trained) fm_ma checkpoints with bf16 inference.
Seeds: 3 for base, ee and fm_ma (``--seeds``), ``--extra-seeds`` (1) for the rest. Writes
benchmarks/results/bc_PickObject-v0.json after every run, so partial results survive; runs with the
same budget accumulate across invocations (``--variants fm_tg`` adds or replaces only those runs).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import re
import shutil
import statistics
import subprocess
import time
from pathlib import Path

from benchmarks.common import (
    RECIPE_TASK,
    RESULTS,
    RUN_CHECKPOINT,
    RUN_EVAL,
    RUN_MODEL,
    RUN_TRAIN,
    cpu_model,
    run_model,
    run_until,
    torch_threads,
    write_result,
)
from fm_il.frames import check_frames
from fm_il.tasks import TASKS, task_spec
from fm_il_apps.commands import (
    console_script,
    eval_command,
    eval_summary,
    lerobot_train_command,
    policy_flags,
)

# (policy type, frames); "hands" stands for every end-effector frame of the task (``ee``, or ``ee_left``
# and ``ee_right`` on the dual-arm robot): see ``variant_frames``.
VARIANTS: dict[str, tuple[str, list[str]]] = {
    "base": ("fm_pointnet", ["base"]),
    "ee": ("fm_pointnet", ["ee"]),
    "ee_left": ("fm_pointnet", ["ee_left"]),
    "ee_right": ("fm_pointnet", ["ee_right"]),
    "target": ("fm_pointnet", ["target"]),
    "fm_fc": ("frameminer_fc", ["base", "hands"]),
    "fm_ma": ("frameminer_ma", ["base", "hands"]),
    "fm_ma_target": ("frameminer_ma", ["base", "hands", "target"]),
    "fm_tg": ("frameminer_tg", ["base", "hands"]),
    "fm_ma_mw": ("frameminer_ma", ["base", "hands"]),  # fm_ma's checkpoints, evaluated with arg-max mixing
    "fm_ma_bf16": ("frameminer_ma", ["base", "hands"]),  # fm_ma trained and evaluated with bf16 matmuls
    "fm_ma_bf16_eval": ("frameminer_ma", ["base", "hands"]),  # fm_ma's (fp32) checkpoints, bf16 inference
}


def variant_frames(variant: str, task: str) -> list[str]:
    """A variant's frames on ``task``, "hands" replaced by the task's end-effector frames."""
    hands = [f for f in task_spec(task).frames if f.startswith("ee")]
    frames = [h for f in VARIANTS[variant][1] for h in (hands if f == "hands" else [f])]
    check_frames(frames, task_spec(task).frames)
    return frames


FRAMEMINERS = {policy for policy, _ in VARIANTS.values()} - {"fm_pointnet"}  # one backbone pass per frame


def run_seconds(r: dict, threads: int | None = None, remaining: float = 1.0) -> float:
    """A record's train + eval time at its training steps over this run's (``steps_ratio``), of which the
    ``remaining`` fraction of the training is left, scaled by its ``threads`` over ``threads`` (the run about
    to start) when both are known: a two-thread run alone on the machine took about half as long as the same
    run at one thread beside another."""
    seconds = r["train_seconds"] * r.get("steps_ratio", 1.0) * remaining + r["eval_seconds"]
    return seconds * (r["threads"] / threads if threads and "threads" in r else 1.0)


def median_times(records: list[dict]) -> dict[str | None, dict[tuple, float]]:
    """Per CPU model (``None``: not recorded), the median one-thread time of each kind of run (variant,
    frames, steps ratio) it made."""
    by_model: dict[str | None, dict[tuple, list[float]]] = {}
    for r in records:
        if "train_seconds" in r and "eval_seconds" in r:
            kind = (r["variant"], tuple(r["frames"]), r.get("steps_ratio", 1.0))
            by_model.setdefault(r.get("cpu"), {}).setdefault(kind, []).append(run_seconds(r, threads=1))
    return {m: {kind: statistics.median(ts) for kind, ts in kinds.items()} for m, kinds in by_model.items()}


def cpu_slowdown(times: dict[str | None, dict[tuple, float]], cpu: str | None, other: str | None) -> float:
    """How many times longer a run takes on ``cpu`` than on ``other``: the median, over the kinds of run both
    CPU models made, of their ``median_times``' ratio. 1.0 when either model is unknown or no kind was run on
    both."""
    if cpu is None or other is None or cpu == other:
        return 1.0
    here, there = times.get(cpu, {}), times.get(other, {})
    ratios = [here[kind] / there[kind] for kind in here.keys() & there.keys()]
    return statistics.median(ratios) if ratios else 1.0


def expected_seconds(
    runs: list[dict],
    variant: str,
    task: str,
    other_tasks: list[dict] = (),
    threads: int | None = None,
    cpu: str | None = None,
    remaining: float = 1.0,
) -> float | None:
    """How long a run of ``variant`` takes (train + eval; ``remaining``: the fraction of its training left,
    for a resumed run), conservatively: the longest recorded run of the same
    variant on this task, else the longest of the same policy type and number of frames on any task, else of
    any FrameMiner (one backbone per frame, like any other) with as many frames, else of the same policy type,
    else of any kind, scaled by the number of frames (one backbone pass per frame);
    None without any record. ``other_tasks``' runs carry their ``steps_ratio`` (this run's training steps over
    theirs). Each record is scaled by its threads over ``threads`` (``run_seconds``); among the records of a
    kind, those made on ``cpu`` (the CPU model about to run) are used where there are any, else the others are
    scaled by ``cpu_slowdown``: the machines differ (MoveBucket's single-frame runs took more than twice as
    long on a 2.0 GHz Xeon without AMX as on the AMX Xeon), so without it a queue on the slower one starts
    runs that end past its deadline."""
    policy, n_frames = VARIANTS[variant][0], len(variant_frames(variant, task))
    everywhere = [*runs, *other_tasks]
    times = median_times(everywhere)
    slowdown = {m: cpu_slowdown(times, cpu, m) for m in times}

    def longest(rs: list[dict]) -> float | None:
        rs = [r for r in rs if "train_seconds" in r and "eval_seconds" in r]
        rs = [r for r in rs if r.get("cpu") == cpu] or rs  # this CPU model's own records, where it has some
        times = [run_seconds(r, threads, remaining) * n_frames / len(r["frames"]) * slowdown[r.get("cpu")]
                 for r in rs]  # fmt: skip
        return max(times) if times else None

    for rs in ([r for r in runs if r["variant"] == variant],
               [r for r in everywhere if r["policy"] == policy and len(r["frames"]) == n_frames],
               [r for r in everywhere if {r["policy"], policy} <= FRAMEMINERS and len(r["frames"]) == n_frames],
               [r for r in everywhere if r["policy"] == policy], everywhere):  # fmt: skip
        if (t := longest(rs)) is not None:
            return t
    return None


# Variants that only evaluate another variant's checkpoints: (source variant, extra lerobot-eval flags).
EVAL_ONLY: dict[str, tuple[str, tuple[str, ...]]] = {
    "fm_ma_mw": ("fm_ma", ("--policy.eval_mixing=mw",)),
    "fm_ma_bf16_eval": ("fm_ma", ("--policy.pointnet_impl=fast_bf16",)),
}
EXTRA_FLAGS: dict[str, tuple[str, ...]] = {"fm_ma_bf16": ("--policy.pointnet_impl=fast_bf16",)}
MAIN_VARIANTS = ("base", "ee", "fm_ma", "fm_ma_mw", "fm_ma_bf16", "fm_ma_bf16_eval")
ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}


SAVE_EVERY = 1000  # steps between a resumable run's checkpoints: the most a stopped run trains again
TRAIN_PARTS = "train_parts.json"  # a resumable run's arguments and parts (steps, seconds, CPU model, threads)


def checkpoint_step(run: Path) -> int | None:
    """The training step of ``run``'s last checkpoint; None without one."""
    state = run / RUN_CHECKPOINT / "training_state/training_step.json"
    return json.loads(state.read_text())["step"] if state.exists() else None


def train_identity(variant: str, args: argparse.Namespace, seed: int, extra: tuple[str, ...] = ()) -> dict:
    """What ``train`` trains (dataset, steps, batch size, seed, lerobot-train flags): a resumable run's earlier
    part is continued only if it trained the same."""
    policy_type, frames = VARIANTS[variant][0], variant_frames(variant, args.task)
    flags = policy_flags(policy_type, frames) + list(EXTRA_FLAGS.get(variant, ())) + list(extra)
    return {"dataset": str(args.dataset), "steps": args.steps, "batch_size": args.batch_size, "seed": seed,
            "flags": flags}  # fmt: skip


def earlier_parts(run: Path, what: dict) -> list[dict]:
    """The parts earlier calls trained of the run ``what`` in the folder ``run``; [] where the folder holds none
    or another run's."""
    parts_file = run / TRAIN_PARTS
    earlier = json.loads(parts_file.read_text()) if parts_file.exists() else {}
    return earlier["parts"] if earlier.get("run") == what else []


def steps_trained(run: Path, what: dict) -> int:
    """How many steps of the run ``what`` a resumable folder ``run`` (``train(save_every=...)``) has trained and
    will not train again."""
    return (checkpoint_step(run) or 0) if earlier_parts(run, what) else 0


def keep_last_checkpoint(run: Path) -> None:
    """Remove every checkpoint of ``run`` but the last: a resumable run saves often and needs only that one."""
    checkpoints = run / RUN_CHECKPOINT
    if checkpoints.is_symlink():
        for old in checkpoints.parent.iterdir():
            if old.name not in ("last", checkpoints.resolve().name):
                shutil.rmtree(old)


def train(
    variant: str, args: argparse.Namespace, seed: int, extra: tuple[str, ...] = (), run: Path | None = None,
    save_every: int | None = None, deadline: dt.datetime | None = None, fast_data: bool = True,
) -> dict | None:  # fmt: skip
    """``fm-il train`` of one variant and seed (``extra``: more lerobot-train flags, e.g. a recipe's;
    ``fast_data=False``: ``lerobot-train`` on LeRobotDataset, for a dataset fm-il's loader does not read).

    With ``save_every`` the run is resumable: it checkpoints every ``save_every`` steps, stops at ``deadline``
    (returning None), and the next call on the same run folder continues it from its last checkpoint with
    LeRobot's ``--resume`` (optimizer, scheduler, RNG and data order restored: on the same machine and threads
    the weights are an uninterrupted run's, bit for bit; tested). Its ``train_seconds`` sum the parts' (an
    upper bound: a stopped part's steps after its last checkpoint are trained again) and its ``cpu`` /
    ``threads`` are the parts' (joined when they differ: a run may span two sessions on two machines). Without
    ``save_every`` a run folder left by an interrupted call is trained afresh."""
    run = run or Path(args.output_dir) / f"{variant}_seed{seed}"
    run.mkdir(parents=True, exist_ok=True)
    what = train_identity(variant, args, seed, extra)
    flags, parts_file = what["flags"], run / TRAIN_PARTS
    parts = earlier_parts(run, what) if save_every else []
    step = checkpoint_step(run) if parts else None
    if step is None:  # a fresh start: an earlier attempt without a checkpoint to resume is discarded
        parts = []
        if (run / RUN_TRAIN).exists():  # lerobot-train refuses to overwrite
            shutil.rmtree(run / RUN_TRAIN)
        (run / "train.log").write_text("")
    if step is None or step < args.steps:
        if step is None:
            cmd = lerobot_train_command(args.task, args.dataset, flags, args.steps, args.batch_size, num_workers=0,
                                        output_dir=run / RUN_TRAIN, log_freq=100, extra=(f"--seed={seed}",),
                                        fast_data=fast_data, save_freq=save_every)  # fmt: skip
        else:
            config = run / RUN_MODEL / "train_config.json"
            head = [console_script("fm-il"), "train"] if fast_data else [console_script("lerobot-train")]
            cmd = [*head, "--resume=true", f"--config_path={config}"]
        t0 = time.perf_counter()
        finished = run_until(cmd, run / "train.log", ENV, deadline)
        parts.append({"from_step": step or 0, "to_step": checkpoint_step(run) or 0,
                      "seconds": time.perf_counter() - t0, "cpu": cpu_model(), "threads": torch_threads()})  # fmt: skip
        if save_every:
            parts_file.write_text(json.dumps({"run": what, "parts": parts}, indent=1))
            keep_last_checkpoint(run)
        if not finished:
            return None
    train_s = sum(p["seconds"] for p in parts)
    losses = [float(x) for x in re.findall(r" loss:([0-9.]+)", (run / "train.log").read_text())]
    machine = {"cpu": " + ".join(dict.fromkeys(p["cpu"] for p in parts))}
    if len({p["threads"] for p in parts}) == 1:
        machine["threads"] = parts[0]["threads"]
    return {"run_dir": str(run), "train_seconds": train_s, "final_train_loss": losses[-1] if losses else None,
            "train_samples_per_second": args.steps * args.batch_size / train_s, "train_flags": flags,
            **machine, **({"train_parts": parts} if len(parts) > 1 else {})}  # fmt: skip


def evaluate(
    model: Path, out: Path, args: argparse.Namespace, seed: int, extra: tuple[str, ...] = (),
    eval_seed: int | None = None, split: str = "test",
) -> dict:  # fmt: skip
    """``fm-il eval`` on the held-out objects (``split="train"``: the training objects); episode seeds
    start at ``eval_seed`` (default seed + 1000)."""
    t0 = time.perf_counter()
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    eval_seed = seed + 1000 if eval_seed is None else eval_seed
    with open(out.parent / f"{out.name}.log", "w") as log_file:
        subprocess.run(
            eval_command(model, args.task, args.eval_episodes, args.eval_batch_size, output_dir=out,
                         extra=(f"--env.split={split}", f"--seed={eval_seed}", *extra)),
            check=True, env=ENV, stdout=log_file, stderr=subprocess.STDOUT,
        )  # fmt: skip
    overall = eval_summary(out)
    stages = json.loads((out / "eval_info.json").read_text())["fm_il_stages"]
    return {"success_rate": overall["pc_success"] / 100.0, "n_episodes": overall["n_episodes"],
            "avg_max_reward": overall.get("avg_max_reward"), "eval_seconds": time.perf_counter() - t0,
            "eval_seed": eval_seed, "eval_split": split,
            "stage_breakdown": stages["breakdown"],
            "episodes": [{"seed": e["seed"], "success": e["success"]} for e in stages["per_episode"]]}  # fmt: skip


def run_variant(variant: str, args: argparse.Namespace, seed: int, runs: list[dict]) -> dict:
    policy_type, frames = VARIANTS[variant][0], variant_frames(variant, args.task)
    if variant in EVAL_ONLY:
        source, flags = EVAL_ONLY[variant]
        src = next((r for r in runs if (r["variant"], r["seed"]) == (source, seed)), None)
        if src is None:
            raise RuntimeError(
                f"{variant} evaluates the {source} checkpoint of seed {seed}: run {source} first"
            )
        run = Path(src["run_dir"])
        info = {"run_dir": str(run), "trained_as": source, "eval_flags": list(flags)}
        info |= evaluate(run / RUN_MODEL, run / f"eval_{variant}", args, seed,
                         extra=flags)  # fmt: skip
    else:
        info = train(variant, args, seed)
        info |= evaluate(run_model(info), Path(info["run_dir"]) / RUN_EVAL, args, seed)
    return {"variant": variant, "policy": policy_type, "frames": frames, "seed": seed, **info}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default=RECIPE_TASK, choices=sorted(TASKS))
    p.add_argument("--dataset", default="outputs/datasets/pick_object_100")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--seeds", nargs="+", type=int, default=[1000, 1001, 1002], help="for base, ee, fm_ma")
    p.add_argument("--extra-seeds", nargs="+", type=int, default=[1000], help="for the other variants")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--eval-batch-size", type=int, default=5)
    p.add_argument("--output-dir", default="outputs/bench_bc")
    p.add_argument("--tag", default="", help="suffix of the results file, e.g. for a second budget")
    args = p.parse_args()
    name = f"bc_{args.task}" + (f"_{args.tag}" if args.tag else "")
    budget = {"steps": args.steps, "batch_size": args.batch_size, "training": "fm-il train (LeRobot loop)"}
    previous = RESULTS / f"{name}.json"
    runs = []
    if previous.exists() and json.loads(previous.read_text()).get("budget") == budget:
        runs = json.loads(previous.read_text())["runs"]
    # Order: one seed of everything first, so a cut-short run still fills every row of the table.
    order = []
    for i in range(max(len(args.seeds), len(args.extra_seeds))):
        for variant in args.variants:
            seeds = args.seeds if variant in MAIN_VARIANTS else args.extra_seeds
            if i < len(seeds):
                order.append((variant, seeds[i]))
    for variant, seed in order:
        result = run_variant(variant, args, seed, runs)
        runs = [r for r in runs if (r["variant"], r["seed"]) != (variant, seed)] + [result]
        write_result(name, {"task": args.task, "dataset": args.dataset, "budget": budget,
                            "eval_split": "test (held-out objects)", "runs": runs})  # fmt: skip
        print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
