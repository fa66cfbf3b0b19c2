"""Ship the best FM-MA checkpoint of each task with the package (src/fm_il_apps/pretrained/<task>/).

    .venv/bin/python -m benchmarks.ship_policies [--tasks PickObject-v0 ...]

Candidates are the FM-MA runs (frames base + ee[s], with or without target) of the task's BC benchmark
with the BC recipe on any expert's demos (``bench_recipe``'s recipe rows for PickObject: ``chunk_scale`` and
``recipe_row(expert)`` for the others; ``bench_task_bc`` for the mobile tasks). The one with the highest
held-out success (ties: the lower seed) ships, with its provenance; benchmarks/results/shipped_policies.json
lists what shipped. Checkpoints live under outputs/, which a fresh
clone lacks: when the best run is the one already shipped it stays (its record is refreshed), and when the
best run's checkpoint is gone nothing changes for that task and the script says so, so a fresh clone never
replaces a shipped policy by a worse run merely because that run's checkpoint is the only one at hand.
Choosing by held-out success makes the benchmark's number the best of its candidates, so it is not what a
user should expect: every shipped policy is then evaluated on ``--fresh-episodes`` (100) held-out episodes
that chose nothing (seeds from ``FRESH_EVAL_SEED``), and that is its stated success (``fresh_eval`` in its
provenance; the README's shipped table, ``make demo``'s summary). A policy whose weights have not changed
since its fresh evaluation is not evaluated again.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from benchmarks.bench_recipe import bc_results, is_recipe_run
from benchmarks.common import RESULTS, run_expert, run_model, same_run, write_result
from fm_il.tasks import TASKS
from fm_il_apps.shipped import ship_checkpoint, shipped_policy, weights_digest, write_provenance

FM_MA_VARIANTS = ("fm_ma", "fm_ma_target")
# First episode seed of the fresh evaluation: far from every seed that chose a policy (the BC tables' held-out
# episodes start at training seed + 1000, fine-tuning's periodic and final ones at 50 000 and 100 000).
FRESH_EVAL_SEED = 300_000
FRESH_EPISODES = 100


def fresh_evaluation(task: str, episodes: int, record: dict) -> dict:
    """``record["fresh_eval"]`` if it is of the shipped weights with ``episodes`` episodes, else a new one:
    ``fm-il eval`` of the shipped policy on ``episodes`` held-out episodes from ``FRESH_EVAL_SEED``."""
    from benchmarks.bench_bc import evaluate

    digest = weights_digest(shipped_policy(task))
    old = record.get("fresh_eval")
    if old and old.get("weights") == digest and old["n_episodes"] == episodes:
        return old
    args = argparse.Namespace(task=task, eval_episodes=episodes, eval_batch_size=5)
    out = Path("outputs/ship_policies") / task / "fresh_eval"
    result = evaluate(shipped_policy(task), out, args, seed=0, eval_seed=FRESH_EVAL_SEED)
    keep = ("success_rate", "n_episodes", "eval_seed", "eval_split", "stage_breakdown", "eval_seconds")
    return {k: result[k] for k in keep} | {"weights": digest}


def candidates(task: str) -> tuple[str, list[dict]]:
    """(results file, its FM-MA runs with the BC recipe and a held-out success)."""
    path = bc_results(task)
    if not path.exists():
        return path.name, []
    runs = json.loads(path.read_text())["runs"]
    return path.name, [
        r for r in runs if r["variant"] in FM_MA_VARIANTS and is_recipe_run(task, r) and "success_rate" in r
    ]


def decide(runs: list[dict], shipped: dict | None) -> tuple[str, dict]:
    """What to do for a task: (``"keep"``, ``"ship"`` or ``"missing"``, its best run). The best run (highest
    held-out success, ties: the lower seed) is kept when it is the one ``shipped`` (the task's
    shipped_policies.json record) came from, shipped when its checkpoint is at hand, else ``"missing"``."""
    best = max(runs, key=lambda r: (r["success_rate"], -r["seed"]))
    if shipped is not None and same_run(shipped, best["variant"], best["seed"], run_expert(best)):
        return "keep", best
    ready = (run_model(best) / "model.safetensors").exists()
    return ("ship" if ready else "missing"), best


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=sorted(TASKS))
    p.add_argument("--fresh-episodes", type=int, default=FRESH_EPISODES,
                   help="held-out episodes of the fresh evaluation that states each shipped policy's success")  # fmt: skip
    args = p.parse_args()
    if args.fresh_episodes < 1:
        raise SystemExit(f"--fresh-episodes must be >= 1, got {args.fresh_episodes}")
    previous = RESULTS / "shipped_policies.json"
    shipped = json.loads(previous.read_text())["shipped"] if previous.exists() else {}
    for task in args.tasks:
        source, runs = candidates(task)
        if not runs:
            print(f"{task}: no FM-MA run in {source}; nothing shipped")
            continue
        action, best = decide(runs, shipped.get(task))
        chosen_from = [
            {
                "variant": r["variant"],
                "seed": r["seed"],
                "expert": run_expert(r),
                "success": r["success_rate"],
            }
            for r in runs
        ]
        checkpoint = run_model(best)
        if action == "keep":
            shipped[task]["chosen_from"] = chosen_from
            shipped[task]["fresh_eval"] = fresh_evaluation(task, args.fresh_episodes, shipped[task])
            record = {k: v for k, v in shipped[task].items() if k not in ("bytes", "path")}
            write_provenance(shipped_policy(task), record)
            print(f"{task}: {best['variant']} seed {best['seed']} is still the best of {len(runs)}; kept "
                  f"({shipped[task]['fresh_eval']['success_rate']:.0%} on {args.fresh_episodes} fresh episodes)")  # fmt: skip
            continue
        if action == "missing":
            print(f"{task}: the best run, {best['variant']} seed {best['seed']}, has no checkpoint at {checkpoint} "
                  f"(outputs/ of another clone?); rerun it to ship it; nothing changed")  # fmt: skip
            continue
        record = {
            "task": task, "source": f"benchmarks/results/{source}", "variant": best["variant"],
            "policy": best["policy"], "frames": best["frames"], "seed": best["seed"], "expert": run_expert(best),
            "held_out_success": best["success_rate"], "n_episodes": best["n_episodes"],
            "eval_seed": best["eval_seed"], "eval_split": best.get("eval_split", "test"),
            "train_flags": best["train_flags"], "chosen_from": chosen_from,
        }  # fmt: skip
        out = ship_checkpoint(checkpoint, task, record)
        record["fresh_eval"] = fresh_evaluation(task, args.fresh_episodes, record)
        write_provenance(out, record)
        size = sum(f.stat().st_size for f in out.iterdir())
        shipped[task] = {
            **record,
            "bytes": size,
            "path": str(out.resolve().relative_to(RESULTS.resolve().parents[1])),
        }
        print(f"{task}: shipped {best['variant']} seed {best['seed']} ({best['success_rate']:.0%} held out, best "
              f"of {len(runs)}; {record['fresh_eval']['success_rate']:.0%} on {args.fresh_episodes} fresh episodes) "
              f"-> {out} ({size / 1e6:.1f} MB)")  # fmt: skip
    write_result("shipped_policies", {"command": "python -m benchmarks.ship_policies", "shipped": shipped})


if __name__ == "__main__":
    main()
