"""How much a fine-tuned residual changes, and how much it takes to change an outcome.

A periodic evaluation of a residual fine-tuning run can fall 20-40 points while the residual it learned is
small (MoveBucket, session 44: held-out 90 -> 50 % at a mean squared residual of 0.002 in residual units).
Either the correction is wrong where it matters, or the task's outcomes flip under any small change of the
actions (chaos), so that every residual reshuffles the episodes. This script tells the two apart on the same
episodes (LeRobot's ``eval_policy_all``; by default the periodic evaluations' of ``bench_finetune``):

- ``fine_tuned``: the checkpoint as it is, recording ``scale * r`` (normalised action units) at every step;
- ``base``: the same policy with its residual switched off (the BC policy it started from);
- ``base_again``: ``base`` once more, in the same process (evaluation's own reproducibility);
- ``base_noise``: the base plus i.i.d. Gaussian noise with the fine-tuned residual's per-dimension RMS: a
  change of the same size with no direction. If it flips as many outcomes as the residual, outcome changes
  of that size are chaos, not the correction's doing;
- ``reversed``: the base minus the correction. If it wins where the correction loses, the critics'
  preferences (or a sign) point the wrong way.

Writes ``benchmarks/results/residual_sensitivity_<task>.json`` (per variant: success per episode seed, the
episodes won / lost against ``base``; for ``fine_tuned`` the residual's mean, RMS and largest magnitude per dimension).

    .venv/bin/python -m benchmarks.residual_sensitivity --task MoveBucket-v0 \\
        --checkpoint outputs/bench_finetune/MoveBucket-v0/<row>_seed1000/checkpoints/000080000/pretrained_model
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from benchmarks.bench_finetune import PERIODIC_EVAL_SEED
from benchmarks.common import RESULTS, cpu_features, cpu_model, won_lost
from fm_il_apps.rl.finetune import evaluate_episodes


def load(checkpoint: Path):
    """The fine-tuned policy and its processors, as ``lerobot-eval --policy.path`` loads them."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(str(checkpoint))
    cfg.pretrained_path = checkpoint
    policy = get_policy_class(cfg.type).from_pretrained(str(checkpoint), config=cfg).eval()
    if policy.residual is None:
        raise SystemExit(f"{checkpoint} holds no residual (a BC policy): pass a fine-tuned checkpoint")
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    return policy, pre, post


VARIANTS = ("base_again", "base_noise", "reversed")  # besides "fine_tuned" and "base", which always run


def sensitivity(checkpoint: Path, env_cfg, episodes: int, seed: int, batch: int,
                variants: tuple[str, ...] = VARIANTS) -> dict:  # fmt: skip
    """The variants on the same episodes, and the residual the fine-tuned one applied."""
    policy, pre, post = load(checkpoint)
    scale, corrected = policy.config.residual_scale, policy.corrected
    steps: list[torch.Tensor] = []

    def recording(base, residual):
        steps.append((scale * residual).detach().cpu().reshape(-1, residual.shape[-1]))
        return corrected(base, residual)

    def variant(correct) -> list[bool]:
        policy.corrected = correct
        return evaluate_episodes(policy, pre, post, env_cfg, episodes, seed, batch)["successes"]

    outcomes = {"fine_tuned": variant(recording)}
    applied = torch.cat(steps)
    rms = applied.pow(2).mean(0).sqrt()
    outcomes["base"] = variant(lambda base, residual: base)
    generator = torch.Generator().manual_seed(0)
    others = {
        # the same again, in the same process: whether evaluation itself gives the same outcomes twice
        "base_again": lambda base, residual: base,
        "base_noise": lambda base, residual: base + rms.to(base) * torch.randn(base.shape, generator=generator).to(base),
        # the correction reversed: where it wins, the critics' preferences point the wrong way (or a sign does)
        "reversed": lambda base, residual: corrected(base, -residual),
    }  # fmt: skip
    for name in variants:
        outcomes[name] = variant(others[name])
    base = outcomes["base"]
    return {
        "task": env_cfg.task, "checkpoint": str(checkpoint), "split": env_cfg.split,
        "seeds": list(range(seed, seed + episodes)), "cpu": cpu_model(), "cpu_features": cpu_features(), "residual_scale": scale,
        "steps_recorded": len(applied), "residual_rms_per_dim": rms.tolist(),
        "residual_mean_per_dim": applied.mean(0).tolist(),
        "residual_max_abs_per_dim": applied.abs().max(0).values.tolist(),
        "variants": {
            name: {"pc_success": 100.0 * sum(ok) / len(ok), "successes": ok,
                   **dict(zip(("won_vs_base", "lost_vs_base"), won_lost(base, ok), strict=True))}
            for name, ok in outcomes.items()
        },
    }  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    from fm_il.envs.lerobot_env import FrameMiningEnvConfig

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True)
    p.add_argument("--checkpoint", type=Path, required=True, help="a fine-tuned pretrained_model folder")
    p.add_argument("--split", default="test", choices=("test", "train"))
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=PERIODIC_EVAL_SEED,
                   help="first episode seed (default: bench_finetune's periodic)")  # fmt: skip
    p.add_argument("--batch", type=int, default=5)
    p.add_argument("--episode-length", type=int, default=None, help="default: the task's")
    p.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, of {VARIANTS}")
    p.add_argument("--out", type=Path, default=None, help="default: results/residual_sensitivity_<task>.json")
    args = p.parse_args(argv)
    env_cfg = FrameMiningEnvConfig(task=args.task, split=args.split, episode_length=args.episode_length)
    variants = tuple(v for v in args.variants.split(",") if v)
    if unknown := [v for v in variants if v not in VARIANTS]:
        p.error(f"unknown --variants {unknown}; choose from {list(VARIANTS)}")
    result = sensitivity(args.checkpoint, env_cfg, args.episodes, args.seed, args.batch, variants)
    out = args.out or RESULTS / f"residual_sensitivity_{args.task}.json"
    out.write_text(json.dumps(result, indent=1))
    for name, v in result["variants"].items():
        print(f"{name:11s} {v['pc_success']:5.1f} %  won {v['won_vs_base']}  lost {v['lost_vs_base']}")
    for stat in ("mean", "rms"):
        values = [round(x, 4) for x in result[f"residual_{stat}_per_dim"]]
        print(f"residual {stat} per dim (normalised units): {values}")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
