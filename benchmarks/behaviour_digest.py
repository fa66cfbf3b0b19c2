"""Digests of what fm-il computes, to show that a refactor changed no behaviour: run it before and after,
and the two JSON files must be equal (``--compare``).

    .venv/bin/python -m benchmarks.behaviour_digest --out outputs/digest_after.json [--compare before.json]

Per task, on fixed seeds: the observations (every key), rewards, stages and privileged state along the
scripted expert's first ``--steps`` steps on a training object; the RL expert's actions from the same
states (where one ships); the shipped policy's actions on those observations, through its own processors,
and its training loss and gradients on them with every point-cloud augmentation on (seeded).
For PickObject also a generated one-episode dataset (every column of its parquet data). Digests are
SHA-256 over the exact bytes (float64 where the env computes float64), so "equal" means bit for bit.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import tempfile
from pathlib import Path

import numpy as np
import torch

SEED = 4242


class Digest:
    def __init__(self) -> None:
        self.h = hashlib.sha256()

    def add(self, value) -> None:
        if isinstance(value, dict):
            for k in sorted(value):
                self.h.update(str(k).encode())
                self.add(value[k])
        elif isinstance(value, (list, tuple)):
            for v in value:
                self.add(v)
        elif isinstance(value, torch.Tensor):
            self.add(value.detach().cpu().numpy())
        elif isinstance(value, np.ndarray):
            self.h.update(str((value.dtype, value.shape)).encode())
            self.h.update(np.ascontiguousarray(value).tobytes())
        else:
            self.h.update(repr(value).encode())

    def hexdigest(self) -> str:
        return self.h.hexdigest()[:16]


def task_digests(task: str, steps: int) -> dict[str, str]:
    from fm_il.envs import make_env
    from fm_il.envs.lerobot_env import FrameMiningEnvConfig
    from fm_il.experts import EXPERTS, RLExpert
    from fm_il.experts.rl import shipped_expert
    from fm_il_apps.rl.finetune import observation_batcher
    from fm_il_apps.shipped import policy_with_ema_adopted, shipped_policy

    env = make_env(task, split="train", render_mode=None)
    obs, info = env.reset(seed=SEED)
    raw = env.unwrapped
    expert = EXPERTS[task](raw)
    expert.reset()
    rl = RLExpert(raw) if shipped_expert(task) is not None else None
    if rl is not None:
        rl.reset()
    observations, actions = [obs], []
    digest = {k: Digest() for k in ("env", "privileged_state", "rl_expert", "policy", "training_step")}
    digest["env"].add(obs)
    for _ in range(steps):
        digest["privileged_state"].add(raw.privileged_state())
        if rl is not None:
            digest["rl_expert"].add(rl.act())
        actions.append(expert.act())
        obs, reward, terminated, truncated, info = env.step(actions[-1])
        digest["env"].add(
            [obs, reward, terminated, truncated, {k: v for k, v in info.items() if k != "episode"}]
        )
        observations.append(obs)
    env.close()

    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    model = shipped_policy(task)
    cfg = PreTrainedConfig.from_pretrained(model)
    policy = policy_with_ema_adopted(cfg, model, device="cpu", pretrained_path=None).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(model))
    to_batch = observation_batcher(FrameMiningEnvConfig(task=task), pre)
    policy.reset()
    with torch.no_grad():
        for o in observations:
            batch = to_batch({k: torch.as_tensor(np.asarray(v))[None] for k, v in o.items()})
            digest["policy"].add(post(policy.select_action(batch)))
    digest["training_step"].add(training_step(cfg, model, to_batch, observations, actions))
    out = {k: d.hexdigest() for k, d in digest.items()}
    if rl is None:
        del out["rl_expert"]
    return out


def training_step(cfg, model: Path, to_batch, observations: list, actions: list) -> list:
    """Loss and gradients of one training step of ``model``'s weights on the first observations (targets:
    the expert's next actions as chunks), jitter, point dropout and frame perturbation all on."""
    import dataclasses

    from lerobot.policies.factory import get_policy_class

    aug = {
        "aug_jitter_std": 0.01,
        "aug_point_dropout": 0.1,
        "aug_frame_rotation_deg": 5.0,
        "aug_frame_translation": 0.02,
    }
    cfg = dataclasses.replace(cfg, **aug)
    policy = get_policy_class(cfg.type).from_pretrained(str(model), config=cfg)
    policy.train()
    n, chunk = 4, cfg.chunk_size
    obs = {
        k: torch.stack([torch.as_tensor(np.asarray(o[k])) for o in observations[:n]]) for k in observations[0]
    }
    target = torch.stack(
        [torch.as_tensor(np.stack(actions[i : i + chunk]), dtype=torch.float32) for i in range(n)]
    )
    batch = to_batch(obs) | {"action": target}  # the loss's target need not be normalised to be compared
    torch.manual_seed(0)
    loss, _ = policy.forward(batch)
    loss.backward()
    return [loss.detach(), *(p.grad for p in policy.parameters() if p.grad is not None)]


def dataset_digest(task: str) -> str:
    import pyarrow.parquet as pq

    from fm_il.generate import generate_dataset

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "ds"
        generate_dataset(task, root, n_episodes=1, seed=SEED, expert="scripted", progress=False)
        d = Digest()
        for f in sorted((root / "data").rglob("*.parquet")):
            table = pq.read_table(f)
            for name in sorted(table.column_names):
                d.add([name, table.column(name).to_pylist()])
        return d.hexdigest()


def main() -> None:
    from fm_il.tasks import TASKS

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--tasks", nargs="+", default=sorted(TASKS))
    p.add_argument("--compare", type=Path, default=None, help="another run's JSON: exit 1 unless equal")
    args = p.parse_args()
    result = {task: task_digests(task, args.steps) for task in args.tasks}
    result["dataset.PickObject-v0"] = dataset_digest("PickObject-v0")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1, sort_keys=True))
    print(json.dumps(result, indent=1, sort_keys=True))
    if args.compare is not None:
        other = json.loads(args.compare.read_text())
        differ = sorted(k for k in set(result) | set(other) if result.get(k) != other.get(k))
        print("identical" if not differ else f"differ: {differ}")
        raise SystemExit(1 if differ else 0)


if __name__ == "__main__":
    main()
