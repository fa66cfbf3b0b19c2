"""Recount the stage breakdown of BC results recorded before ``fm-il eval`` counted failed episodes only.

    .venv/bin/python -m benchmarks.recount_stages            # every bc_*.json, then rerun benchmarks.report

Before commit 4a95ee6 an episode that succeeded without ever passing an earlier stage's test (e.g. a drawer
grasped away from its handle's centre, so ``reach`` never held) counted under that stage. A result keeps only
the counts, but its run's ``eval/eval_info.json`` keeps every episode's stages: where that folder is still in
``outputs/`` and holds the same episodes (seeds and successes) as the record, the breakdown is computed again
by ``fm_il_apps.evaluate.stage_breakdown`` and the record says so (``stage_breakdown_recounted``). Records whose
folder is gone stay as they are; ``report`` marks their cells.
"""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks.common import RESULTS, RUN_EVAL, locked
from fm_il_apps.evaluate import stage_breakdown

EVAL_INFO = RUN_EVAL / "eval_info.json"  # under a run's folder, where bench_bc.evaluate writes it


def recounted(run: dict) -> dict | None:
    """``run``'s breakdown computed again from its eval folder, or None when there is none to trust (gone, or
    another evaluation's: its episodes differ from the record's)."""
    info = Path(run.get("run_dir", "")) / EVAL_INFO
    if "stage_breakdown" not in run or not info.is_file():
        return None
    stages = json.loads(info.read_text())["fm_il_stages"]
    episodes = stages["per_episode"]
    if [(e["seed"], e["success"]) for e in episodes] != [(e["seed"], e["success"]) for e in run["episodes"]]:
        return None
    return stage_breakdown(episodes, stages["stages"])


def recount_file(path: Path) -> int:
    """Recount the runs of one results file in place (under the lock the BC queues write it with); returns
    how many changed."""
    with locked(path):
        results = json.loads(path.read_text())
        changed = 0
        for run in results.get("runs", []):
            breakdown = recounted(run)
            if breakdown is not None and breakdown != run["stage_breakdown"]:
                run["stage_breakdown"] = breakdown
                run["stage_breakdown_recounted"] = str(Path(run["run_dir"]) / EVAL_INFO)
                changed += 1
        if changed:  # the file's header (benchmark, date, machine) stays: it is the last BC queue's
            path.write_text(json.dumps(results, indent=2))
    return changed


def main() -> None:
    for path in sorted(RESULTS.glob("bc_*.json")):
        if n := recount_file(path):
            print(f"{path.name}: {n} runs recounted")


if __name__ == "__main__":
    main()
