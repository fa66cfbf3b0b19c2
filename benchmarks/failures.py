"""Why a policy fails: step-by-step traces of its episodes beside the expert's action in the same states.

    .venv/bin/python -m benchmarks.failures --task OpenCabinetDoor-v0 --policy-path src/fm_il_apps/pretrained/OpenCabinetDoor-v0 \
        [--episodes 20] [--splits test train] [--videos 4]

Rolls the checkpoint out (as ``fm-il eval`` runs it: EMA weights, chunks and temporal ensembling) on
``--episodes`` episodes per split (held-out objects from ``--seed``, training objects too), and at every step
records the task's stages and measurements (``evaluate()``, ``task_info()``: distances, the opening, the
grasp), how many points of each segmentation class the cloud holds, the policy's action and the action the
task's dataset expert would take in that very state (its own phase machine running alongside, never
executed), with the expert's phase. Per episode: the first missed stage, when each stage was first reached and
how often a reached stage was lost again (a grasp that slips), the policy's distance to the expert's action
per action group and expert phase. Writes benchmarks/results/failures_<task>_<label>.json (the summaries), a PNG
of the failed episodes' measures, and under outputs/failures/<task>/<label>/ the full traces (traces.json) and
videos of the first ``--videos`` failures per split (LeRobot's ``write_video``).
"""

from __future__ import annotations

import argparse
import json
import os
from collections import Counter
from pathlib import Path

import numpy as np

from benchmarks.common import RESULTS, write_result
from fm_il.tasks import TASKS, task_spec

os.environ.setdefault("MUJOCO_GL", "egl")


def load_policy(path: Path):
    """The checkpoint as ``lerobot-eval`` loads it (the EMA swapped in by ``eval()``), with its processors."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    import lerobot_policy_fm_il  # noqa: F401  (registers fm-il's policy types)

    cfg = PreTrainedConfig.from_pretrained(path)
    cfg.pretrained_path = path
    policy = get_policy_class(cfg.type).from_pretrained(str(path), config=cfg)
    policy.to("cpu").eval()
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(path),
                                         preprocessor_overrides={"device_processor": {"device": "cpu"}})  # fmt: skip
    return policy, pre, post


def scalars(d: dict) -> dict[str, float]:
    return {k: float(v) for k, v in d.items() if isinstance(v, (int, float, bool, np.floating, np.bool_))}


def trace_episode(policy, pre, post, task: str, seed: int, split: str, expert_kind: str, render: bool,
                  max_steps: int | None = None) -> dict:  # fmt: skip
    """One episode of the policy with the expert shadowing it: per-step records and the rendered frames
    (``max_steps``: cut it short, e.g. in a test)."""
    import torch

    from fm_il.envs import make_env
    from fm_il.envs.lerobot_env import FrameMiningEnvConfig
    from fm_il.experts import make_expert
    from fm_il_apps.rl.finetune import observation_batcher

    spec = task_spec(task)
    limit = {} if max_steps is None else {"max_episode_steps": max_steps}
    env = make_env(task, split=split, render_mode="rgb_array" if render else None, **limit)
    raw = env.unwrapped
    to_batch = observation_batcher(FrameMiningEnvConfig(task=task, split=split), pre)
    expert = make_expert(task, expert_kind, raw)
    obs, _ = env.reset(seed=seed)
    expert.reset()
    policy.reset()
    steps, frames, success = [], [], False
    with torch.no_grad():
        while True:
            shadow = np.asarray(expert.act(), dtype=np.float64)
            batch = to_batch({k: torch.as_tensor(np.asarray(v))[None] for k, v in obs.items()})
            action = post(policy.select_action(batch))[0].numpy().astype(np.float64)
            evaluation = raw.evaluate()
            counts = obs["point_cloud"][:, 6:].sum(0)
            steps.append({"stages": {k: bool(v) for k, v in evaluation["stages"].items()},
                          "measures": scalars(evaluation) | scalars(raw.task_info(evaluation)),
                          "points": dict(zip(spec.seg_classes, map(int, counts), strict=True)),
                          "action": action.tolist(), "expert_action": shadow.tolist(),
                          "expert_phase": str(getattr(expert, "phase", ""))})  # fmt: skip
            if render:
                frames.append(raw.render())
            obs, _, terminated, truncated, info = env.step(action.astype(np.float32))
            if terminated or truncated:
                success = bool(info["is_success"])
                break
    stages = raw.episode_stages()
    env.close()
    return {"seed": seed, "split": split, "success": success, "n_steps": len(steps), "stages": stages,
            "steps": steps, "frames": frames}  # fmt: skip


def summarise(episode: dict, task: str) -> dict:
    """The episode's first missed stage, stage timings, lost stages and distance to the expert's actions."""
    from fm_il_apps.evaluate import first_missed_stage

    spec = task_spec(task)
    steps = episode["steps"]
    lost = {}
    for name in steps[0]["stages"]:
        held = [s["stages"][name] for s in steps]
        lost[name] = sum(a and not b for a, b in zip(held, held[1:], strict=False))
    error = np.abs(np.array([s["action"] for s in steps]) - np.array([s["expert_action"] for s in steps]))
    phases = [s["expert_phase"] for s in steps]
    by_phase = {
        phase: {g: float(error[[i for i, p in enumerate(phases) if p == phase]][:, list(idx)].mean())
                for g, idx in spec.action_groups.items()}
        for phase in dict.fromkeys(phases)
    }  # fmt: skip
    measures = {k: [s["measures"][k] for s in steps] for k in steps[0]["measures"]}
    return {"seed": episode["seed"], "split": episode["split"], "success": episode["success"],
            "n_steps": episode["n_steps"], "first_missed_stage": first_missed_stage(episode["stages"]),
            "stage_steps": episode["stages"], "times_lost": lost,
            "action_error": {g: float(error[:, list(idx)].mean()) for g, idx in spec.action_groups.items()},
            "action_error_by_expert_phase": by_phase,
            "measure_min": {k: float(np.min(v)) for k, v in measures.items()},
            "measure_max": {k: float(np.max(v)) for k, v in measures.items()},
            "points_mean": {c: float(np.mean([s["points"][c] for s in steps])) for c in steps[0]["points"]}}  # fmt: skip


def aggregate(summaries: list[dict]) -> dict:
    """Per split: success, first missed stages, how many failures lost a stage they had reached."""
    out = {}
    for split in dict.fromkeys(s["split"] for s in summaries):
        eps = [s for s in summaries if s["split"] == split]
        failed = [s for s in eps if not s["success"]]
        stage_names = list(eps[0]["times_lost"])
        out[split] = {
            "episodes": len(eps),
            "success_rate": sum(s["success"] for s in eps) / len(eps),
            "first_missed_stage": dict(Counter(s["first_missed_stage"] for s in eps)),
            "failures_that_lost": {n: sum(s["times_lost"][n] > 0 for s in failed) for n in stage_names},
            "successes_that_lost": {n: sum(s["times_lost"][n] > 0 for s in eps if s["success"]) for n in stage_names},
            "action_error": {
                kind: {g: float(np.mean([s["action_error"][g] for s in group])) for g in eps[0]["action_error"]}
                for kind, group in (("success", [s for s in eps if s["success"]]), ("failure", failed)) if group
            },
        }  # fmt: skip
    return out


def plot(episodes: list[dict], task: str, path: Path, limit: int = 6) -> None:
    """The failed episodes' measures (one panel each) against the step, stage first reached marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    failed = [e for e in episodes if not e["success"]][:limit]
    if not failed:
        return
    fig, axes = plt.subplots(len(failed), 1, figsize=(10, 2.2 * len(failed)), squeeze=False)
    for ax, ep in zip(axes[:, 0], failed, strict=True):
        for key in ep["steps"][0]["measures"]:
            ax.plot([s["measures"][key] for s in ep["steps"]], label=key)
        for name, step in ep["stages"].items():
            if step is not None:
                ax.axvline(step, color="grey", ls="--", lw=0.8)
                ax.text(step, ax.get_ylim()[1], name, fontsize=7, rotation=90, va="top")
        ax.set_title(f"{ep['split']} seed {ep['seed']}: failed", fontsize=9)
    axes[0, 0].legend(fontsize=7, ncol=4)
    axes[-1, 0].set_xlabel("control step")
    fig.suptitle(f"{task}: failed episodes")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> None:
    from fm_il.experts import EXPERT_KINDS

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, choices=sorted(TASKS))
    p.add_argument("--policy-path", type=Path, required=True)
    p.add_argument("--label", default=None, help="names the results file (default: the policy folder's name)")
    p.add_argument("--episodes", type=int, default=20, help="per split")
    p.add_argument("--splits", nargs="+", default=["test", "train"])
    p.add_argument("--seed", type=int, default=5000, help="the first episode seed (away from the BC tables')")
    p.add_argument(
        "--expert", default="scripted", choices=EXPERT_KINDS, help="whose actions shadow the policy"
    )
    p.add_argument("--videos", type=int, default=4, help="failed episodes per split written as videos")
    p.add_argument("--output-dir", type=Path, default=Path("outputs/failures"))
    args = p.parse_args()
    if args.episodes < 1:
        raise SystemExit(f"--episodes must be >= 1, got {args.episodes}")
    from lerobot.utils.io_utils import write_video

    label = args.label or args.policy_path.name
    out = args.output_dir / args.task / label
    out.mkdir(parents=True, exist_ok=True)
    policy, pre, post = load_policy(args.policy_path)
    episodes, summaries = [], []
    for split in args.splits:
        written = 0
        for k in range(args.episodes):
            ep = trace_episode(
                policy, pre, post, args.task, args.seed + k, split, args.expert, args.videos > 0
            )
            if not ep["success"] and written < args.videos:
                write_video(out / f"{split}_seed{ep['seed']}.mp4", ep["frames"], task_spec(args.task).fps)
                written += 1
            ep.pop("frames")
            episodes.append(ep)
            summaries.append(summarise(ep, args.task))
            print(f"{split} seed {ep['seed']}: {'success' if ep['success'] else 'failed'} "
                  f"({summaries[-1]['first_missed_stage']}, {ep['n_steps']} steps)", flush=True)  # fmt: skip
    name = f"failures_{args.task}_{label}"
    plot(episodes, args.task, RESULTS / f"{name}.png")
    write_result(name, {"task": args.task, "policy_path": str(args.policy_path), "expert": args.expert,
                        "first_seed": args.seed, "videos": str(out), "summary": aggregate(summaries),
                        "episodes": summaries})  # fmt: skip
    # the full traces are large: next to the videos, not in benchmarks/results
    (out / "traces.json").write_text(json.dumps(episodes))


if __name__ == "__main__":
    main()
