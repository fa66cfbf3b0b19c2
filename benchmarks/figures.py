"""The README's pictures: each task's observation in every candidate frame, and one held-out rollout of
each shipped policy as a frame strip.

    .venv/bin/python -m benchmarks.figures [--tasks PickObject-v0 ...] [--episode-seed 1000]

Writes benchmarks/results/frames_<task>.png, rollout_<task>.png and figures.json (which episode each
strip shows and whether it succeeded: the strips are illustrations, the success rates are in the tables).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import tempfile
from pathlib import Path

from benchmarks.common import RESULTS, write_result
from fm_il.tasks import TASKS
from fm_il_apps.commands import console_script, eval_command
from fm_il_apps.shipped import shipped_policy, shipped_tasks


def frames_figure(task: str, steps: int) -> Path:
    out = RESULTS / f"frames_{task}.png"
    subprocess.run(
        [console_script("fm-il"), "show-frames", "--task", task, "--seed", "0",
         "--steps", str(steps), "--out", str(out)],
        check=True, capture_output=True,
    )  # fmt: skip
    return out


def rollout_strip(task: str, seed: int) -> dict:
    """One held-out episode of the shipped policy (``fm-il eval``, episode seed ``seed``) as a strip."""
    from fm_il_apps.viz import video_frame_strip

    with tempfile.TemporaryDirectory() as tmp:
        cmd = eval_command(shipped_policy(task), task, 1, 1, Path(tmp) / "eval", extra=(f"--seed={seed}",))
        subprocess.run(cmd, check=True, capture_output=True, env={**os.environ, "HF_HUB_OFFLINE": "1"})
        info = json.loads((Path(tmp) / "eval" / "eval_info.json").read_text())
        success = bool(info["per_task"][0]["metrics"]["successes"][0])
        video = next((Path(tmp) / "eval" / "videos").rglob("*.mp4"))
        out = video_frame_strip(video, RESULTS / f"rollout_{task}.png",
                                title=f"{task}: the shipped policy on held-out episode seed {seed} "
                                      f"({'success' if success else 'failure'})")  # fmt: skip
    return {"png": str(out.relative_to(RESULTS.parent.parent)), "episode_seed": seed, "success": success}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=sorted(TASKS))
    p.add_argument("--episode-seed", type=int, default=1000)
    p.add_argument("--frames-steps", type=int, default=40, help="expert steps before the frames snapshot")
    args = p.parse_args()
    previous = RESULTS / "figures.json"
    record = json.loads(previous.read_text()) if previous.exists() else {}
    frames, rollouts = record.get("frames", {}), record.get("rollouts", {})
    for task in args.tasks:
        frames[task] = str(frames_figure(task, args.frames_steps).relative_to(RESULTS.parent.parent))
        if task in shipped_tasks():
            rollouts[task] = rollout_strip(task, args.episode_seed)
        print(task, rollouts.get(task))
    write_result(
        "figures", {"command": "python -m benchmarks.figures", "frames": frames, "rollouts": rollouts}
    )


if __name__ == "__main__":
    main()
