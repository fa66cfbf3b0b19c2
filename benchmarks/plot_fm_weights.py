"""Plot FM-MA's per-frame mixing weights along one evaluation episode, grouped by joint group.

    .venv/bin/python -m benchmarks.plot_fm_weights \
        --policy-path outputs/bench_bc/fm_ma_seed1000/train/checkpoints/last/pretrained_model
    .venv/bin/python -m benchmarks.plot_fm_weights --task MoveBucket-v0 \
        --policy-path outputs/bench_task_bc/MoveBucket-v0/fm_ma_seed1000/train/checkpoints/last/pretrained_model

Rolls the checkpoint out with LeRobot's own ``rollout`` (the code path of ``lerobot-eval``) on held-out
episodes from ``--seed`` on until one succeeds (at most ``--tries``; the paper shows a successful one),
records ``policy.last_weights`` after every action, averages them over each action group's dimensions
(PickObject: arm = end-effector xyz, gripper; MoveBucket: base, left arm, right arm) and plots one panel
per group with one line per frame, the task's stages (grasp, lift, ...) marked where the episode reached
them. Writes benchmarks/results/fm_ma_weights.png / .json (PickObject) or fm_ma_weights_<task>.png / .json.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from benchmarks.common import RECIPE_TASK, RESULTS, write_result  # noqa: E402
from fm_il.tasks import TASKS  # noqa: E402


def record_episode(policy_path: str, task: str, seed: int, split: str) -> dict:
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.scripts.lerobot_eval import rollout

    from fm_il.envs.lerobot_env import FrameMiningEnvConfig
    from lerobot_policy_fm_il import FrameMinerMAPolicy

    policy = FrameMinerMAPolicy.from_pretrained(policy_path)
    policy.eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=policy_path,
                                         preprocessor_overrides={"device_processor": {"device": "cpu"}})  # fmt: skip
    env_cfg = FrameMiningEnvConfig(task=task, split=split)
    envs = make_env(env_cfg, n_envs=1)
    env = next(iter(next(iter(envs.values())).values()))
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy.config)
    weights: list[torch.Tensor] = []
    select = policy.select_action

    def select_and_record(batch, **kw):
        action = select(batch, **kw)
        weights.append(policy.last_weights[0].clone())
        return action

    policy.select_action = select_and_record
    with torch.no_grad():
        out = rollout(env, policy, env_pre, env_post, pre, post, seeds=[seed])
    stages = env.call("episode_stages")[0]
    env.close()
    done = out["done"][0]
    n_steps = int(done.float().argmax()) + 1 if done.any() else len(done)
    return {
        "frames": list(policy.config.frames),
        "weights": torch.stack(weights)[:n_steps].tolist(),  # (T, n_frames, action_dim)
        "success": bool(out["success"][0, :n_steps].any()),
        "n_steps": n_steps,
        "seed": seed,
        "stages": dict(stages),
    }


def plot(record: dict, groups: dict[str, list[int]], out: Path) -> None:
    w = torch.tensor(record["weights"])  # (T, F, A)
    fig, axes = plt.subplots(1, len(groups), figsize=(5 * len(groups), 3.2), sharey=True, squeeze=False)
    for ax, (group, idx) in zip(axes[0], groups.items(), strict=True):
        gw = w[:, :, idx].mean(dim=2)
        for f, frame in enumerate(record["frames"]):
            ax.plot(gw[:, f].numpy(), label=frame)
        ax.set_title(f"{group} (action dims {idx})")
        ax.set_xlabel("control step")
        ax.axhline(1 / len(record["frames"]), color="grey", lw=0.5, ls=":")
        for stage, step in record["stages"].items():
            if step is not None:  # steps count from 1; the plot's x from 0
                ax.axvline(step - 1, color="black", lw=0.6, ls="--")
                ax.text(
                    step - 1,
                    1.0,
                    f" {stage}",
                    rotation=90,
                    va="top",
                    fontsize=7,
                    transform=ax.get_xaxis_transform(),
                )
    axes[0][0].set_ylabel("FM-MA weight")
    axes[0][-1].legend()
    fig.suptitle(
        f"FM-MA frame weights along one held-out episode (seed {record['seed']}, success: {record['success']})"
    )
    fig.tight_layout()
    fig.savefig(out, dpi=120)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy-path", required=True)
    p.add_argument("--task", required=True, choices=sorted(TASKS))
    p.add_argument("--seed", type=int, default=1000, help="the first episode seed to try")
    p.add_argument("--tries", type=int, default=10, help="episodes to try until one succeeds")
    p.add_argument("--split", default="test")
    p.add_argument("--out", default=None, help="default benchmarks/results/fm_ma_weights[_<task>].png")
    args = p.parse_args()
    from fm_il.tasks import task_spec

    if args.out is None:
        name = "fm_ma_weights" if args.task == RECIPE_TASK else f"fm_ma_weights_{args.task}"
        args.out = str(RESULTS / f"{name}.png")
    for seed in range(args.seed, args.seed + args.tries):
        record = record_episode(args.policy_path, args.task, seed, args.split)
        if record["success"]:
            break
    groups = {g: list(idx) for g, idx in task_spec(args.task).action_groups.items()}
    plot(record, groups, Path(args.out))
    w = torch.tensor(record["weights"])
    summary = {
        group: {frame: float(w[:, f][:, idx].mean()) for f, frame in enumerate(record["frames"])}
        for group, idx in groups.items()
    }
    write_result(Path(args.out).stem, {"policy_path": args.policy_path, "task": args.task,
                                   "split": args.split, "png": os.path.relpath(args.out, RESULTS.parent.parent), "mean_weight_per_group": summary,
                                   **record})  # fmt: skip
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
