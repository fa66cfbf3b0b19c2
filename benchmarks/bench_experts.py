"""Scripted vs RL experts per task: success on training and held-out objects, RL training steps and time.

    .venv/bin/python -m benchmarks.bench_experts --tasks PickObject-v0 OpenCabinetDrawer-v0
    .venv/bin/python -m benchmarks.bench_experts --tasks PickObject-v0 --install

For every task: ``fm-il expert train`` (``--start residual``: PPO corrects the scripted expert's action;
``clone``: an MLP cloned from it; then PPO for ``--env-steps`` on the privileged state; resumed if an
earlier run stopped, e.g. at ``--deadline``) into outputs/bench_experts/<task>/<start>[_<flags>]
(``run_dir``), then both experts on ``--episodes`` episodes of the training objects and as many of the
held-out ones (the same seeds for both). ``--install`` ships the run's best policy in the package
(``fm-il expert install``, which compares both experts on its own training-object episodes,
``INSTALL_EPISODES``), after which ``fm-il generate`` uses it by default wherever it succeeded at least as
often there as the scripted expert. Results accumulate in benchmarks/results/experts.json, one row per task: the
latest settings run (a task already finished with the same ``--start`` and flags is skipped; ``--force``
evaluates it again).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
from pathlib import Path

from benchmarks.bench_bc import ENV
from benchmarks.common import RESULTS, can_resume, cpu_model, parse_deadline, run_until, write_result
from fm_il.experts.state_policy import StatePolicy
from fm_il.tasks import TASKS
from fm_il_apps.commands import console_script
from fm_il_apps.rl.expert import BEST, PROGRESS, install, policy_actor, run_episodes
from fm_il_apps.rl.ppo import CHECKPOINTS

SEED = 30_000  # the comparison's first episode seed (not the training's periodic-evaluation seeds)


def run_dir(task: str, start: str, expert_args: list[str]) -> Path:
    """One folder per (task, start, flags), so a run with other settings starts afresh instead of resuming
    (or being taken for) an earlier one: outputs/bench_experts/<task>/residual[_ppo.lr=3e-5_...]."""
    parts: list[str] = []
    for token in expert_args:  # "--flag value" and "--flag=value" alike; values may be negative numbers
        if token.startswith("--"):
            parts.append(token[2:])
        elif parts:
            parts[-1] += f"={token}"
    return Path("outputs/bench_experts") / task / "_".join([start, *parts])


def train(
    task: str, out: Path, env_steps: int, start: str, extra: list[str], deadline: dt.datetime | None
) -> dict | None:
    """``fm-il expert train`` to ``env_steps`` (resuming ``out``); None when ``deadline`` stopped it first."""
    last = out / CHECKPOINTS / "last"
    if last.exists() and json.loads((last / PROGRESS).read_text())["env_steps"] >= env_steps:
        return json.loads((last / PROGRESS).read_text())
    resume = can_resume(out)
    cmd = [console_script("fm-il"), "expert", "train", f"--task={task}", f"--output_dir={out}",
           f"--ppo.total_env_steps={env_steps}", f"--start={start}", *extra, f"--resume={str(resume).lower()}"]  # fmt: skip
    out.parent.mkdir(parents=True, exist_ok=True)
    if not run_until(cmd, out.parent / f"{out.name}.log", ENV, deadline):
        return None
    return json.loads((last / PROGRESS).read_text())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=sorted(TASKS), choices=sorted(TASKS))
    p.add_argument("--env-steps", type=int, default=500_000)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument(
        "--start",
        choices=["clone", "residual"],
        default="residual",
        help="fm-il expert train --start (residual: PPO corrects the scripted expert's action)",
    )
    p.add_argument(
        "--expert-args",
        nargs=argparse.REMAINDER,
        default=[],
        help="more `fm-il expert train` flags, e.g. --ppo.lr=3e-5 --ppo.initial_log_std=-2.5 (last)",
    )
    p.add_argument("--install", action="store_true", help="ship each run's best policy in the package")
    p.add_argument("--force", action="store_true")
    p.add_argument(
        "--deadline",
        default=None,
        help="UTC HH:MM or ISO time: stop training then (the same command resumes)",
    )
    args = p.parse_args()
    deadline = None if args.deadline is None else parse_deadline(args.deadline, dt.datetime.now(dt.UTC))
    path = RESULTS / "experts.json"
    rows = json.loads(path.read_text())["tasks"] if path.exists() else {}
    for task in args.tasks:
        done = rows.get(task, {}).get("rl", {})
        same = (done.get("start"), done.get("expert_args")) == (args.start, args.expert_args)
        if same and done["env_steps"] >= args.env_steps and not args.force:
            continue
        out = run_dir(task, args.start, args.expert_args)
        progress = train(task, out, args.env_steps, args.start, args.expert_args, deadline)
        if progress is None:
            print(f"{task}: stopped at the deadline; rerun the same command to resume {out}")
            break
        best = StatePolicy.from_pretrained(out / BEST)
        results = {
            kind: {split: run_episodes(task, act, split, args.episodes, SEED, residual=residual)
                   for split in ("train", "test")}
            for kind, act, residual in (("scripted", None, False), ("rl", policy_actor(best), best.residual))
        }  # fmt: skip
        results["rl"] |= {"env_steps": progress["env_steps"], "best_at_env_steps": progress["best"]["env_steps"],
                          "ppo_wall_s": progress["wall_s"], "bc_wall_s": progress["bc_seconds"],
                          "scripted_demos": progress["scripted_demos"], "run_dir": str(out),
                          "start": progress.get("start", "clone"), "expert_args": args.expert_args}  # fmt: skip
        if args.install:  # install measures its own comparison (the default's rule); the report shows it
            install(task, out)
        rows[task] = results | {"cpu": cpu_model()}
        write_result("experts", {"episodes": args.episodes, "seed": SEED, "tasks": rows})


if __name__ == "__main__":
    main()
