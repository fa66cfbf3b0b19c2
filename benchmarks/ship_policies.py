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

Then RL fine-tuning: the rows of ``bench_finetune`` (``finetune_<task>.json``) that fine-tuned the task's
shipped BC policy on the training objects and beat it on their final evaluation (50 held-out episodes, the
same for both; ``beats_bc``: more episodes won than lost, beyond chance) are the candidates; the best of them
(highest fine-tuned success, ties: the lower seed), if it also wins more than it loses against the BC policy on
as many confirmation episodes (seeds from ``CONFIRM_EVAL_SEED``, which then took part in choosing it) ships
in the BC policy's place (and a fine-tuned policy already shipped stays only while it holds there too), the BC policy beside it in ``bc_base/`` (``fm_il_apps.shipped``), and both get the
fresh evaluation on the same ``--fresh-episodes`` episodes: the fine-tuned policy's stated success and its
"before". A row whose ``best/`` is gone, or that fine-tuned other BC weights, ships nothing.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from benchmarks.bench_recipe import bc_results, is_recipe_run
from benchmarks.common import RESULTS, run_expert, run_model, same_run, won_lost_episodes, write_result
from fm_il.errors import ConfigError
from fm_il.tasks import TASKS
from fm_il_apps.shipped import (
    BC_BASE,
    ship_checkpoint,
    shipped_bc_policy,
    shipped_policy,
    weights_digest,
    write_provenance,
)

FM_MA_VARIANTS = ("fm_ma", "fm_ma_target")
# First episode seed of the fresh evaluation: far from every seed that chose a policy (the BC tables' held-out
# episodes start at training seed + 1000, fine-tuning's periodic and final ones at 50 000 and 100 000).
FRESH_EVAL_SEED = 300_000
FRESH_EPISODES = 100
# A fine-tuned candidate must also win more than it loses against its BC policy on these episodes (as many as
# the fresh ones, other seeds) before it ships: a MoveBucket row that beat BC on its final 50 episodes (7 won,
# 2 lost; p = 0.09) was, on the 100 fresh ones, 80 % against BC's 84 % (benchmarks/NOTEBOOK.md, session 44).
# Deciding on the fresh episodes would make them choose; these choose, the fresh ones only state.
CONFIRM_EVAL_SEED = 400_000
# results/<this>.json: the confirmation evaluations, per task and weights
CONFIRMATIONS = "ship_confirmations"


def held_out_evaluation(task: str, policy: Path, episodes: int, eval_seed: int, name: str) -> dict:
    """``fm-il eval`` of ``policy`` on ``episodes`` held-out episodes from ``eval_seed`` (its output under
    outputs/ship_policies/<task>/<name>_<weights digest>)."""
    from benchmarks.bench_bc import evaluate

    args = argparse.Namespace(task=task, eval_episodes=episodes, eval_batch_size=5)
    out = Path("outputs/ship_policies") / task / f"{name}_{weights_digest(policy)}"
    return evaluate(policy, out, args, seed=0, eval_seed=eval_seed)


def fresh_evaluation(task: str, episodes: int, record: dict, policy: Path | None = None) -> dict:
    """``record["fresh_eval"]`` if it is of ``policy``'s weights (default: the task's shipped policy) with
    ``episodes`` episodes, else a new one: ``fm-il eval`` of it on ``episodes`` held-out episodes from
    ``FRESH_EVAL_SEED``."""
    policy = policy or shipped_policy(task)
    digest = weights_digest(policy)
    old = record.get("fresh_eval")
    if old and old.get("weights") == digest and old["n_episodes"] == episodes:
        return old
    result = held_out_evaluation(task, policy, episodes, FRESH_EVAL_SEED, "fresh_eval")
    keep = (
        "success_rate",
        "n_episodes",
        "eval_seed",
        "eval_split",
        "stage_breakdown",
        "eval_seconds",
        "episodes",
    )
    return {k: result[k] for k in keep} | {"weights": digest}


def confirmation(task: str, policy: Path, episodes: int) -> dict:
    """``fm-il eval`` of ``policy`` on ``episodes`` held-out episodes from ``CONFIRM_EVAL_SEED`` (kept in
    ``CONFIRMATIONS`` by its weights, so a candidate is confirmed once)."""
    import benchmarks.common as common

    path = common.RESULTS / f"{CONFIRMATIONS}.json"
    saved = json.loads(path.read_text())["confirmations"] if path.exists() else {}
    key = f"{task}/{weights_digest(policy)}/{episodes}"
    if key not in saved:
        result = held_out_evaluation(task, policy, episodes, CONFIRM_EVAL_SEED, "confirm_eval")
        saved[key] = {k: result[k] for k in ("success_rate", "n_episodes", "eval_seed", "episodes")}
        write_result(CONFIRMATIONS, {"command": "python -m benchmarks.ship_policies", "confirmations": saved})
    return saved[key]


def confirmed(task: str, candidate: Path, bc: Path, episodes: int) -> tuple[bool, str]:
    """Whether ``candidate`` wins more of the confirmation episodes than it loses against ``bc``, and a line."""
    tuned, base = confirmation(task, candidate, episodes), confirmation(task, bc, episodes)
    won, lost = won_lost_episodes(base["episodes"], tuned["episodes"])
    return won > lost, (f"BC {base['success_rate']:.0%} -> {tuned['success_rate']:.0%} on {episodes} "
                        f"confirmation episodes, {won} won, {lost} lost")  # fmt: skip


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


def shipped_entry(record: dict, out: Path) -> dict:
    """A task's entry in shipped_policies.json: its provenance ``record``, the size of the shipped folder ``out``
    (with a ``bc_base/`` inside) and where it is, relative to the repository."""
    where, repo = out.resolve(), RESULTS.resolve().parents[1]
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    return record | {
        "bytes": size,
        "path": str(where.relative_to(repo)) if where.is_relative_to(repo) else str(where),
    }


# A fine-tuning beats its BC policy when, on the row's final episodes (the same for both), the episodes it won
# outnumber those it lost by more than chance would give a policy equal to BC: the exact one-sided sign test
# (McNemar's on the discordant episodes) at this level. One episode either way (e.g. 4 won, 3 lost) is not it.
BEATS_BC_P = 0.1


def won_lost(row: dict) -> tuple[int, int]:
    """Episodes of a fine-tuning row's final evaluation that the fine-tuned policy won / lost against BC."""
    try:
        return won_lost_episodes(row["start"]["episodes"], row["final"]["episodes"])
    except ValueError as e:
        raise ValueError(f"seed {row['seed']}: {e}") from None


def beats_bc(row: dict) -> bool:
    won, lost = won_lost(row)
    n = won + lost
    p = sum(math.comb(n, k) for k in range(won, n + 1)) / 2**n if n else 1.0
    return won > lost and p <= BEATS_BC_P


def finetuned_candidates(task: str) -> list[dict]:
    """``bench_finetune``'s residual rows of ``task`` trained on the training objects that beat the BC policy
    on their final evaluation (``beats_bc``)."""
    from benchmarks.bench_finetune import is_residual, saved_runs

    return [
        r for r in saved_runs(task)
        if is_residual(r["settings"]) and r.get("trained_on") == "train" and beats_bc(r)
    ]  # fmt: skip


def finetuned_record(task: str, row: dict, rows: list[dict], bc_record: dict) -> dict:
    """The provenance of a fine-tuned policy shipped from ``row`` (chosen from ``rows``), on ``bc_record``'s BC."""
    return {
        "task": task, "kind": "finetuned", "source": f"benchmarks/results/finetune_{task}.json",
        "algo": "residual_td3", "settings": row["settings"], "settings_flags": row["settings_flags"],
        "seed": row["seed"], "variant": row["variant"], "policy": row["policy"], "frames": row["frames"],
        "expert": run_expert(row), "env_steps": row["chosen_env_steps"], "env_steps_run": row["env_steps"],
        "finetune_wall_s": row["finetune_wall_s"], "cpu": row["cpu"],
        "held_out_success": row["final"]["success_rate"], "bc_held_out_success": row["start"]["success_rate"],
        "n_episodes": row["final"]["n_episodes"], "eval_seed": row["final"]["eval_seed"],
        "eval_split": row["final"]["eval_split"],
        "chosen_from": [{"settings": r["settings"], "seed": r["seed"], "success": r["final"]["success_rate"],
                         "bc_success": r["start"]["success_rate"]} for r in rows],
        "bc_base": {k: v for k, v in bc_record.items() if k not in ("bytes", "path")},
    }  # fmt: skip


def ship_finetuned(task: str, shipped: dict, episodes: int) -> None:
    """The fine-tuning step for one task (``shipped[task]`` updated): see the module's docstring."""
    from benchmarks.bench_finetune import residual_dir
    from fm_il_apps.rl.finetune import BEST

    rows = finetuned_candidates(task)
    current = shipped[task]
    bc_record = current.get("bc_base", current)
    if not rows:
        if (
            current.get("kind") == "finetuned"
        ):  # its rows are gone or lost to BC: the BC policy ships alone again
            out = ship_checkpoint(shipped_bc_policy(task), task, bc_record)
            shipped[task] = shipped_entry(bc_record, out)
        print(f"{task}: no fine-tuning row beats its BC policy; the BC policy ships")
        return
    best = max(rows, key=lambda r: (r["final"]["success_rate"], -r["seed"]))
    label = f"{best['settings']} seed {best['seed']}"
    # the same row: settings, seed and budget (a longer run of the same settings and seed is another row)
    same_row = ("settings", "seed", "env_steps_run")
    if current.get("kind") == "finetuned" and tuple(current.get(k) for k in same_row) == (
        best["settings"],
        best["seed"],
        best["env_steps"],
    ):
        # the shipped one confirmed too (it may have shipped before the confirmation rule; cached per weights)
        ok, line = confirmed(task, shipped_policy(task), shipped_bc_policy(task), episodes)
        if not ok:
            print(f"{task}: the shipped fine-tuned {label} does not hold on the confirmation episodes ({line}); "
                  "the BC policy ships")  # fmt: skip
            shipped[task] = shipped_entry(
                bc_record, ship_checkpoint(shipped_bc_policy(task), task, bc_record)
            )
            return
        record = finetuned_record(task, best, rows, bc_record) | {"fresh_eval": current.get("fresh_eval")}
        record["confirmation"] = line
        record["fresh_eval"] = fresh_evaluation(task, episodes, record)
        write_provenance(shipped_policy(task), record)
        shipped[task] = record | {k: current[k] for k in ("bytes", "path")}
        print(f"{task}: fine-tuned {label} is still the best of {len(rows)}; kept ({line})")
        return
    checkpoint = residual_dir(task, best) / BEST
    bc = shipped_bc_policy(task)
    if not (checkpoint / "model.safetensors").exists():
        print(
            f"{task}: the best fine-tuning row, {label}, has no checkpoint at {checkpoint}; nothing changed"
        )
        return
    ok, line = confirmed(task, checkpoint, bc, episodes)
    if not ok:
        print(f"{task}: {label} beat its BC policy on its final episodes but not on the confirmation ones "
              f"({line}); the BC policy ships")  # fmt: skip
        if current.get("kind") == "finetuned":
            shipped[task] = shipped_entry(bc_record, ship_checkpoint(bc, task, bc_record))
        return
    record = finetuned_record(task, best, rows, bc_record) | {"confirmation": line}
    try:  # it checks that the checkpoint holds the shipped BC policy's weights before it changes anything
        out = ship_checkpoint(checkpoint, task, record, bc_base=bc)
    except ConfigError as e:
        print(f"{task}: {label}: {e}; nothing changed")
        return
    # its BC policy's fresh evaluation (kept if of its weights): the "before" on the same episodes
    record["bc_base"]["fresh_eval"] = fresh_evaluation(task, episodes, bc_record, out / BC_BASE)
    write_provenance(out / BC_BASE, record["bc_base"])
    record["fresh_eval"] = fresh_evaluation(task, episodes, record)
    write_provenance(out, record)
    shipped[task] = shipped_entry(record, out)
    print(f"{task}: shipped fine-tuned {label} ({best['start']['success_rate']:.0%} -> "
          f"{best['final']['success_rate']:.0%} on its final episodes; fresh: BC "
          f"{record['bc_base']['fresh_eval']['success_rate']:.0%} -> {record['fresh_eval']['success_rate']:.0%} "
          f"on {episodes}; {line}) -> {out}")  # fmt: skip


def ship_bc(task: str, shipped: dict, episodes: int) -> bool:
    """The BC step for one task (``shipped[task]`` updated); whether a BC policy ships for it."""
    source, runs = candidates(task)
    if not runs:
        print(f"{task}: no FM-MA run in {source}; nothing shipped")
        return False
    current = shipped.get(task)
    bc_record = current.get("bc_base", current) if current else None
    action, best = decide(runs, bc_record)
    chosen_from = [
        {"variant": r["variant"], "seed": r["seed"], "expert": run_expert(r), "success": r["success_rate"]}
        for r in runs
    ]
    checkpoint = run_model(best)
    if action == "keep":
        bc_record["chosen_from"] = chosen_from
        bc_record["fresh_eval"] = fresh_evaluation(task, episodes, bc_record, shipped_bc_policy(task))
        record = {k: v for k, v in bc_record.items() if k not in ("bytes", "path")}
        write_provenance(shipped_bc_policy(task), record)
        print(f"{task}: {best['variant']} seed {best['seed']} is still the best of {len(runs)} BC runs; kept "
              f"({bc_record['fresh_eval']['success_rate']:.0%} on {episodes} fresh episodes)")  # fmt: skip
        return True
    if action == "missing":
        print(f"{task}: the best run, {best['variant']} seed {best['seed']}, has no checkpoint at {checkpoint} "
              f"(outputs/ of another clone?); rerun it to ship it; nothing changed")  # fmt: skip
        return current is not None
    record = {
        "task": task, "source": f"benchmarks/results/{source}", "variant": best["variant"],
        "policy": best["policy"], "frames": best["frames"], "seed": best["seed"], "expert": run_expert(best),
        "held_out_success": best["success_rate"], "n_episodes": best["n_episodes"],
        "eval_seed": best["eval_seed"], "eval_split": best.get("eval_split", "test"),
        "train_flags": best["train_flags"], "chosen_from": chosen_from,
    }  # fmt: skip
    out = ship_checkpoint(checkpoint, task, record)  # replaces a fine-tuned policy of another BC base too
    record["fresh_eval"] = fresh_evaluation(task, episodes, record)
    write_provenance(out, record)
    shipped[task] = shipped_entry(record, out)
    print(f"{task}: shipped {best['variant']} seed {best['seed']} ({best['success_rate']:.0%} held out, best "
          f"of {len(runs)}; {record['fresh_eval']['success_rate']:.0%} on {episodes} fresh episodes) "
          f"-> {out} ({shipped[task]['bytes'] / 1e6:.1f} MB)")  # fmt: skip
    return True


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
        if ship_bc(task, shipped, args.fresh_episodes):
            ship_finetuned(task, shipped, args.fresh_episodes)
    write_result("shipped_policies", {"command": "python -m benchmarks.ship_policies", "shipped": shipped})


if __name__ == "__main__":
    main()
