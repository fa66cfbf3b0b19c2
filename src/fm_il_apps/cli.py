"""``fm-il`` command line: generate datasets (sharded if you like), look at frames, train from memory, evaluate,
fine-tune with PPO, train state-based experts, publish to the Hub, run the end-to-end demo."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from fm_il.pointcloud import N_POINTS
from fm_il.tasks import task_spec
from fm_il_apps.commands import eval_command, eval_summary, lerobot_train_command, policy_flags


def cmd_generate(args: argparse.Namespace) -> int:
    from fm_il.generate import Shard, generate_dataset

    shard = Shard.parse(args.shard) if args.shard else None
    res = generate_dataset(
        args.task, args.root, n_episodes=args.episodes, seed=args.seed, repo_id=args.repo_id, split=args.split,
        n_points=args.n_points, resume=args.resume, overwrite=args.overwrite, chunk_size=args.chunk_size,
        action_noise=args.action_noise, expert=args.expert, shard=shard, camera_mount=args.camera_mount,
        robot_points=args.robot_points, observation=args.observation,
    )  # fmt: skip
    state = "interrupted" if res.interrupted else "done"
    print(f"{state}: {res.episodes} episodes ({res.attempts} attempts, expert success "
          f"{res.success_rate:.0%}) in {res.root}")  # fmt: skip
    if res.interrupted:
        print("rerun the same command with --resume to continue")
        return 130
    if shard is not None:
        print(f"when every shard is done: fm-il merge-shards --root {args.root}")
    return 0


def cmd_merge_shards(args: argparse.Namespace) -> int:
    from fm_il.generate import merge_shards, shard_roots

    roots = shard_roots(args.root)
    merged = merge_shards(args.root, overwrite=args.overwrite)
    print(f"merged {len(roots)} shards into {merged}")
    return 0


def cmd_show_frames(args: argparse.Namespace) -> int:
    from fm_il.envs import make_env
    from fm_il.frames import ENV_GOAL_KEY, ENV_POINT_CLOUD_KEY, env_pose_key
    from fm_il_apps.viz import plot_frames

    env = make_env(args.task, split=args.split, render_mode=None)
    obs, _ = env.reset(seed=args.seed)
    expert = None
    if args.steps:
        from fm_il.experts import EXPERTS

        expert = EXPERTS[args.task](env.unwrapped)
        for _ in range(args.steps):
            obs, *_ = env.step(expert.act())
    poses = {f: obs[env_pose_key(f)] for f in env.unwrapped.frames}
    out = plot_frames(obs[ENV_POINT_CLOUD_KEY], poses, env.unwrapped.seg_classes, args.out, goal=obs[ENV_GOAL_KEY],
                      title=f"{args.task}, seed {args.seed}, step {args.steps}")  # fmt: skip
    print(f"wrote {out}")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from fm_il_apps.train import main as train_main

    return train_main(list(args.lerobot_args))


def cmd_eval(args: argparse.Namespace) -> int:
    from fm_il_apps.evaluate import main as eval_main

    return eval_main(list(args.lerobot_args))


def cmd_finetune(args: argparse.Namespace) -> int:
    from fm_il_apps.rl.finetune import main as finetune_main

    return finetune_main(list(args.lerobot_args))


def cmd_demo(args: argparse.Namespace) -> int:
    """Small end-to-end run: a few demos, brief lerobot-train, lerobot-eval, then where results are."""
    out = Path(args.output_dir)
    if out.exists() and not args.overwrite:
        print(f"{out} exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    if out.exists():
        import shutil

        shutil.rmtree(out)
    env = {**os.environ, "HF_HUB_OFFLINE": os.environ.get("HF_HUB_OFFLINE", "1")}
    dataset = out / "dataset"
    rc = cmd_generate(argparse.Namespace(task=args.task, root=dataset, episodes=args.episodes, seed=0,
                                         repo_id=task_spec(args.task).repo_id, split="train", n_points=N_POINTS,
                                         resume=False, overwrite=False, chunk_size=10, action_noise=0.0,
                                         expert=None, shard=None, camera_mount=None,
                                         robot_points=True, observation="point_cloud"))  # fmt: skip
    if rc:
        return rc
    train_dir = out / "train"
    subprocess.run(
        lerobot_train_command(args.task, dataset, policy_flags(args.policy, args.frames.split(",")), args.steps,
                              batch_size=32, num_workers=0, output_dir=train_dir, log_freq=50, fast_data=True),
        check=True, env=env,
    )  # fmt: skip
    model = train_dir / "checkpoints" / "last" / "pretrained_model"
    eval_dir = out / "eval"
    subprocess.run(
        eval_command(model, args.task, args.eval_episodes, batch_size=2, output_dir=eval_dir),
        check=True,
        env=env,
    )
    overall = eval_summary(eval_dir)
    shipped = _demo_shipped_policy(args, out, env)
    print("\n=== fm-il demo finished ===")
    print(f"dataset:     {dataset}")
    print(f"checkpoint:  {model}")
    print(f"evaluation:  {eval_dir / 'eval_info.json'} (videos in {eval_dir / 'videos'})")
    print(f"brief run ({args.steps} steps on {args.episodes} demos): {overall.get('pc_success', float('nan')):.1f}% "
          f"success over {overall.get('n_episodes')} held-out episodes (not meant to be high)")  # fmt: skip
    if shipped:
        print(f"shipped policy ({shipped['policy']}, frames {'+'.join(shipped['frames'])}, {shipped['training']}): "
              f"{shipped['pc_success']:.1f}% success over {shipped['n_episodes']} held-out episodes here "
              f"(stated: {shipped['stated_success']:.0%} over {shipped['stated_episodes']} held-out episodes "
              + ("that played no part in choosing it" if shipped["stated_fresh"] else "of the benchmark that chose it")
              + f" from {shipped['chosen_from']} runs)")  # fmt: skip
        print(f"its rollout: {shipped['strip']}")
    (out / "summary.json").write_text(
        json.dumps({"brief_run": overall, "shipped": shipped}, indent=1, default=str)
    )
    return 0


def _demo_shipped_policy(args: argparse.Namespace, out: Path, env: dict) -> dict | None:
    """Evaluate the policy shipped for the demo's task on held-out objects and draw one rollout."""
    from fm_il_apps.shipped import provenance, shipped_policy, shipped_tasks
    from fm_il_apps.viz import video_frame_strip

    if args.task not in shipped_tasks() or not args.shipped_episodes:
        return None
    eval_dir = out / "eval_shipped"
    subprocess.run(eval_command(shipped_policy(args.task), args.task, args.shipped_episodes, batch_size=2,
                                output_dir=eval_dir), check=True, env=env)  # fmt: skip
    overall = eval_summary(eval_dir)
    record = provenance(args.task)
    # The stated success: the fresh evaluation on episodes that chose nothing, where ship_policies made one.
    stated = record.get("fresh_eval") or {
        "success_rate": record["held_out_success"],
        "n_episodes": record["n_episodes"],
    }
    video = sorted((eval_dir / "videos").rglob("*.mp4"))[0]
    strip = video_frame_strip(video, out / "shipped_rollout.png",
                              title=f"{args.task}: shipped {record['policy']} on a held-out object ({video.stem})")  # fmt: skip
    return {"policy": record["policy"], "frames": record["frames"], "pc_success": overall["pc_success"],
            "n_episodes": overall["n_episodes"], "stated_success": stated["success_rate"],
            "stated_episodes": stated["n_episodes"], "stated_fresh": "fresh_eval" in record,
            "chosen_from": len(record["chosen_from"]), "training": _shipped_training(record),
            "strip": str(strip)}  # fmt: skip


def _shipped_training(record: dict) -> str:
    """How a shipped policy was trained, from its provenance (a fine-tuned one names its BC policy's success)."""
    if record.get("kind") != "finetuned":
        return "BC on 100 demos"
    bc = record["bc_base"].get("fresh_eval")
    before = f", its BC policy {bc['success_rate']:.0%} on the same fresh episodes" if bc else ""
    return f"BC on 100 demos, then residual TD3 for {record['env_steps']} env steps{before}"


# Subcommands that hand every argument to a LeRobot script: name -> (function, help, description).
PASSTHROUGH = {
    "train": (cmd_train, "lerobot-train (same arguments, same checkpoints) reading the dataset from memory",
              "Runs LeRobot's training loop with the dataset loaded into memory once (>10k samples/s). "
              "Every argument is lerobot-train's, e.g. fm-il train --policy.type=frameminer_ma "
              "--dataset.repo_id=fm_il/PickObject-v0 --dataset.root=DATASET --policy.device=cpu --steps=2000"),
    "eval": (cmd_eval, "lerobot-eval (same arguments, same eval_info.json) plus where each episode stopped",
             "Runs LeRobot's evaluation unchanged and adds an fm_il_stages block to eval_info.json: per "
             "episode the first step of each of the task's stages (its spec's, e.g. reach, grasp, ...) and the "
             "episodes counted by the first stage they missed. Every argument is lerobot-eval's, plus "
             "--task T: --env.type=frame_mining --env.task=T and, without --policy.path, the policy "
             "shipped for T (fm-il eval --task PickObject-v0 --eval.n_episodes=10)."),
    "finetune": (cmd_finetune, "RL fine-tuning of a BC checkpoint (residual TD3 on the frozen policy, or --algo ppo)",
                 "fm-il finetune --policy.path=<pretrained_model> --env.task=PickObject-v0 --output_dir=DIR "
                 "[--algo=residual_td3|ppo --td3.total_env_steps=200000 --eval_freq=20000 --resume=true]: "
                 "see src/fm_il_apps/rl/finetune.py"),
}  # fmt: skip


def parse_bool(text: str) -> bool:
    """``true`` / ``false`` (as LeRobot's draccus flags take them) for an argparse option."""
    if text.lower() not in ("true", "false"):
        raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
    return text.lower() == "true"


def build_parser() -> argparse.ArgumentParser:
    from fm_il.envs import TASKS
    from fm_il.tasks import SPLITS

    p = OneLineParser(prog="fm-il", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    g = sub.add_parser("generate", help="write expert demos as a LeRobotDataset v3")
    g.add_argument("--task", default="PickObject-v0", choices=sorted(TASKS))
    g.add_argument("--episodes", type=int, default=100)
    g.add_argument("--root", required=True, help="dataset directory (must not exist unless --resume)")
    g.add_argument("--repo-id", default=None, help="dataset repo id (default fm_il/<task>)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--split", default="train", choices=SPLITS)
    g.add_argument("--n-points", type=int, default=N_POINTS)
    g.add_argument("--chunk-size", type=int, default=10, help="episodes between on-disk commits")
    g.add_argument("--action-noise", type=float, default=0.0,
                   help="std of Gaussian noise added to the executed expert action (DART); the label stays "
                        "the expert's action")  # fmt: skip
    from fm_il.experts import EXPERT_KINDS

    g.add_argument("--expert", default=None, choices=EXPERT_KINDS,
                   help="who demonstrates: the scripted expert or the shipped RL expert (fm-il expert); "
                        "default: rl where its success is at least the scripted one's, else scripted "
                        "(with --resume: the expert that began the dataset)")  # fmt: skip
    g.add_argument("--shard", default=None, metavar="I/N",
                   help="record only shard I of N (a block of the episodes) into <root>-shard-I-of-N; run "
                        "each shard anywhere, then `fm-il merge-shards --root <root>`")  # fmt: skip
    from fm_il.envs.mobile_robot import CAMERA_MOUNTS

    g.add_argument(
        "--camera-mount",
        default=None,
        choices=sorted(CAMERA_MOUNTS),
        help="mobile tasks: where the camera rig sits (default head; base: the paper's ablation)",
    )
    g.add_argument(
        "--robot-points",
        default=True,
        type=parse_bool,
        metavar="{true,false}",
        help="false: leave the robot's points out of the cloud (the paper's ablation)",
    )
    g.add_argument("--observation", default="point_cloud", choices=["point_cloud", "rgbd"],
                   help="rgbd: record what a real robot would (each camera's RGB and depth, the joints), no "
                        "point cloud, segmentation or frame poses")  # fmt: skip
    g.add_argument("--resume", action="store_true", help="continue an interrupted run")
    g.add_argument("--overwrite", action="store_true", help="delete an existing dataset first")
    g.set_defaults(fn=cmd_generate)

    m = sub.add_parser("merge-shards", help="join the shards of `fm-il generate --shard` into one dataset")
    m.add_argument("--root", required=True, help="the dataset to write (its shards are <root>-shard-I-of-N)")
    m.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --root")
    m.set_defaults(fn=cmd_merge_shards)

    s = sub.add_parser("show-frames", help="PNG of one observation's cloud in every candidate frame")
    s.add_argument("--task", default="PickObject-v0", choices=sorted(TASKS))
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--split", default="train", choices=SPLITS)
    s.add_argument("--steps", type=int, default=40, help="expert steps before the snapshot")
    s.add_argument("--out", default="outputs/frames.png")
    s.set_defaults(fn=cmd_show_frames)

    d = sub.add_parser("demo", help="end-to-end: generate a few demos, train briefly, evaluate")
    d.add_argument("--task", default="PickObject-v0", choices=sorted(TASKS))
    d.add_argument("--episodes", type=int, default=10)
    d.add_argument("--steps", type=int, default=300)
    d.add_argument("--policy", default="frameminer_ma", help="policy type (fm_pointnet, frameminer_ma, ...)")
    d.add_argument("--frames", default="base,ee", help="comma-separated frames (one for fm_pointnet)")
    d.add_argument("--eval-episodes", type=int, default=4)
    d.add_argument("--shipped-episodes", type=int, default=10,
                   help="held-out episodes of the policy shipped for the task (0: skip)")  # fmt: skip
    d.add_argument("--output-dir", default="outputs/demo")
    d.add_argument("--overwrite", action="store_true")
    d.set_defaults(fn=cmd_demo)

    from fm_il_apps.publish import add_arguments as add_publish_arguments
    from fm_il_apps.rl.expert import add_arguments as add_expert_arguments

    add_expert_arguments(sub)
    add_publish_arguments(sub)

    for name, (fn, help_text, description) in PASSTHROUGH.items():
        s = sub.add_parser(name, help=help_text, description=description)
        s.add_argument("lerobot_args", nargs=argparse.REMAINDER, help=f"lerobot-{name} arguments")
        s.set_defaults(fn=fn)
    return p


# What a user's input can be wrong with: a value (ConfigError: unknown names, counts out of range, a policy
# for another task, a corrupt file, ...) or a path that exists or does not. Each ends in one line naming it;
# FM_IL_TRACEBACK=1 shows the traceback as well.
TRACEBACK_ENV = "FM_IL_TRACEBACK"


class OneLineParser(argparse.ArgumentParser):
    """argparse's errors as one line (its own prints the whole usage first), pointing at ``-h``."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} -h)\n")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    from fm_il.errors import USER_ERRORS

    asks_help = bool({"-h", "--help"} & set(argv[1:3]))
    if argv[:1] and argv[0] in PASSTHROUGH and not asks_help:
        # Everything after `train` / `eval` is lerobot's; argparse would try to parse its --flags.
        command, run = argv[0], lambda: PASSTHROUGH[argv[0]][0](argparse.Namespace(lerobot_args=argv[1:]))
    elif argv[:2] == ["expert", "train"] and not asks_help:  # draccus's flags, as for finetune
        from fm_il_apps.rl.expert import train_main

        command, run = "expert train", lambda: train_main(argv[2:])
    else:
        args = build_parser().parse_args(argv)
        np.set_printoptions(precision=3, suppress=True)
        command, run = args.command, lambda: args.fn(args)
    try:
        return int(run() or 0)
    except USER_ERRORS as exc:  # a bad value or path on the command line: say which, without a traceback
        if os.environ.get(TRACEBACK_ENV):
            raise
        print(f"fm-il {command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
