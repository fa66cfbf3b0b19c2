"""``fm-il finetune``: PPO fine-tuning of a BC-trained fm-il policy on its task (skrl's PPO).

    fm-il finetune --policy.path=outputs/.../pretrained_model --env.task=PickObject-v0 \
        --ppo.total_env_steps=100000 --output_dir=outputs/finetune/pick_fm_ma

The policy is any fm-il type (``fm_pointnet``, ``frameminer_ma``, ``frameminer_fc``, ``frameminer_tg``).
Its action becomes the mean of a Gaussian (``fm_il.rl.actor_critic``); skrl's PPO updates it from
rollouts on the task's training objects in ``ppo.num_envs`` gymnasium async envs (one process each, so
both cores simulate while the learner waits). Every ``eval_freq`` env steps the policy is evaluated with
LeRobot's own ``eval_policy_all`` (the code path of ``lerobot-eval``, deterministic: the mean action) on
held-out objects, always the same episode seeds, and a checkpoint is written:
``checkpoints/<env steps>/pretrained_model`` is an ordinary LeRobot policy folder (``lerobot-eval
--policy.path=...`` loads it as it is) and ``training_state.pt`` beside it holds what only RL needs (log-std,
value head, optimiser, value scaler, counters, learning curve, RNG). ``--resume=true`` with the same
output dir continues from ``checkpoints/last`` (episodes in flight when it stopped are started anew).

The PPO settings, the vector envs and the collection loop are ``fm_il.rl.ppo``'s (shared with the
state-based experts): the paper's settings with the sample counts scaled to a 2-core CPU, and a default
budget of 10^5 env steps instead of the paper's 4-20 M.
"""

# No `from __future__ import annotations`: LeRobot's parser.wrap reads the config class from the real annotation.
import dataclasses
import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import numpy as np
import torch
from lerobot.configs import parser
from lerobot.configs.policies import PreTrainedConfig
from tqdm import tqdm

from fm_il.envs.lerobot_env import FrameMiningEnvConfig
from fm_il.rl.ppo import (
    PPOConfig,
    Rollouts,
    build_agent,
    checkpoint_dir,
    link_last,
    make_vector_env,
    open_run_dir,
    recent_episodes,
)
from lerobot_policy_fm_il import POLICIES  # importing it registers the fm-il policy configs with LeRobot

PRETRAINED = "pretrained_model"
TRAINING_STATE = "training_state.pt"
CURVE = "curve.json"


def _default_env() -> FrameMiningEnvConfig:
    return FrameMiningEnvConfig(split="train")  # fine-tune on the training objects, evaluate on held-out


@dataclass
class FinetuneConfig:
    # The BC checkpoint: --policy.path=<pretrained_model dir or Hub repo id> (a LeRobot path field).
    policy: PreTrainedConfig | None = None
    env: FrameMiningEnvConfig = field(default_factory=_default_env)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    output_dir: Path | None = None
    resume: bool = False
    seed: int = 1000
    # Env steps between evaluations and checkpoints (there is also one at the start and one at the end).
    eval_freq: int = 20_000
    eval_episodes: int = 10
    eval_batch_size: int = 5
    eval_seed: int = 2000  # the held-out episodes' first seed, the same at every evaluation

    def __post_init__(self) -> None:
        policy_path = parser.get_path_arg("policy")
        if policy_path:
            overrides = parser.get_cli_overrides("policy") or []
            self.policy = PreTrainedConfig.from_pretrained(policy_path, cli_overrides=overrides)
            self.policy.pretrained_path = Path(policy_path)

    def validate(self) -> None:
        if self.policy is None or self.policy.pretrained_path is None:
            raise ValueError("fm-il finetune needs a trained policy: --policy.path=<pretrained_model dir>")
        if self.policy.type not in POLICIES:
            raise ValueError(
                f"fm-il finetune fine-tunes fm-il policies ({sorted(POLICIES)}), got {self.policy.type!r}"
            )
        if self.output_dir is None:
            raise ValueError("--output_dir is required (checkpoints and the learning curve go there)")
        self.ppo.validate()
        for name in ("eval_freq", "eval_episodes", "eval_batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]


# ---- the policy ---------------------------------------------------------------------------------------
def load_policy_for_rl(policy_cfg: PreTrainedConfig, weights: Path | str, device: torch.device):
    """The checkpoint's policy, ready for PPO, and its LeRobot pre/post-processors.

    A BC policy may carry a weight EMA (its evaluation used the average, so RL starts from the average and
    trains without one) and action chunks executed ``n_action_steps`` at a time or temporally ensembled.
    PPO's Gaussian is over the chunk's first action at every step, so the fine-tuned policy executes
    exactly that: ``n_action_steps=1``, no ensembling. The chunk head itself is kept (its weights).
    """
    from lerobot.policies.factory import make_pre_post_processors

    from fm_il.shipped import policy_with_ema_adopted

    policy = policy_with_ema_adopted(policy_cfg, weights, n_action_steps=1, temporal_ensemble_coeff=None,
                                     device=str(device))  # fmt: skip
    rl_cfg = policy.config
    policy.to(device).eval()
    pre, post = make_pre_post_processors(
        rl_cfg,
        pretrained_path=str(weights),
        preprocessor_overrides={"device_processor": {"device": str(device)}},
    )
    return policy, pre, post


def observation_batcher(env_cfg: FrameMiningEnvConfig, preprocessor):
    """Env observations (dict of batched tensors, env keys) -> the policy's preprocessed batch."""
    keys = env_cfg.features_map

    def to_batch(obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        unknown = sorted(set(obs) - set(keys))
        if unknown:
            raise KeyError(f"observation keys {unknown} are not features of {env_cfg.task}")
        return preprocessor({keys[k]: v.float() for k, v in obs.items()})

    return to_batch


# ---- checkpoints -------------------------------------------------------------------------------------------
def save_checkpoint(out: Path, env_steps: int, policy, pre, post, model, agent, progress: dict, cfg) -> Path:
    """``checkpoints/<env_steps>/pretrained_model`` (LeRobot's layout) + ``training_state.pt``; ``last`` -> it."""
    ckpt = checkpoint_dir(out, env_steps)
    model_dir = ckpt / PRETRAINED
    policy.save_pretrained(model_dir)
    pre.save_pretrained(model_dir)
    post.save_pretrained(model_dir)
    with open(model_dir / "finetune_config.json", "w") as f, draccus.config_type("json"):
        draccus.dump(cfg, f, indent=2)  # JSON, as LeRobot writes train_config.json (draccus' default is YAML)
    torch.save(
        {
            "log_std": model.log_std.detach().cpu(),
            "value_head": model.value_head.state_dict(),
            "optimizer": agent.optimizer.state_dict(),
            "value_preprocessor": agent._value_preprocessor.state_dict(),
            "progress": progress,
            "torch_rng": torch.get_rng_state(),
            "numpy_rng": np.random.get_state(),
        },
        ckpt / TRAINING_STATE,
    )
    link_last(ckpt)
    return ckpt


def load_training_state(ckpt: Path, model, agent) -> dict:
    state = torch.load(ckpt / TRAINING_STATE, map_location=model.device, weights_only=False)
    with torch.no_grad():
        model.log_std.copy_(state["log_std"])
    model.value_head.load_state_dict(state["value_head"])
    agent.optimizer.load_state_dict(state["optimizer"])
    agent._value_preprocessor.load_state_dict(state["value_preprocessor"])
    torch.set_rng_state(state["torch_rng"])
    np.random.set_state(state["numpy_rng"])
    return state["progress"]


# ---- evaluation ------------------------------------------------------------------------------------------
def evaluate(policy, pre, post, env_cfg: FrameMiningEnvConfig, cfg: FinetuneConfig) -> dict:
    """LeRobot's ``eval_policy_all`` on the held-out objects (deterministic: the policy's own action). It
    closes the envs it is given, so each evaluation makes its own."""
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.scripts.lerobot_eval import eval_policy_all

    eval_envs = make_env(env_cfg, n_envs=cfg.eval_batch_size, use_async_envs=cfg.eval_batch_size > 1)
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy.config)
    with torch.no_grad():
        info = eval_policy_all(eval_envs, policy, env_pre, env_post, pre, post,
                               n_episodes=cfg.eval_episodes, start_seed=cfg.eval_seed)  # fmt: skip
    overall = info["overall"]
    return {"pc_success": float(overall["pc_success"]), "avg_sum_reward": float(overall["avg_sum_reward"])}


# ---- the loop ------------------------------------------------------------------------------------------------
def finetune(cfg: FinetuneConfig) -> dict:
    """Fine-tune and return the learning curve (also written to ``<output_dir>/curve.json``)."""
    from lerobot.utils.random_utils import set_seed

    from fm_il.rl.actor_critic import PointCloudActorCritic

    cfg.validate()
    out = Path(cfg.output_dir)
    last = open_run_dir(out, cfg.resume, "--resume=true")
    device = torch.device(cfg.policy.device or "cpu")
    set_seed(cfg.seed)

    weights = (last / PRETRAINED) if cfg.resume else cfg.policy.pretrained_path
    policy, pre, post = load_policy_for_rl(cfg.policy, weights, device)
    envs = make_vector_env(cfg.env.gym_id, cfg.env.gym_kwargs | {"render_mode": None}, cfg.ppo.num_envs)
    eval_env_cfg = dataclasses.replace(cfg.env, split="test")
    obs_space, action_space = envs.single_observation_space, envs.single_action_space
    model = PointCloudActorCritic(policy, observation_batcher(cfg.env, pre), obs_space, action_space, device,
                                  initial_log_std=cfg.ppo.initial_log_std)  # fmt: skip
    lr = cfg.ppo.learning_rate(cfg.policy.type)
    agent = build_agent(model, model, obs_space, action_space, cfg.ppo, lr, str(out), device)
    progress = {"env_steps": 0, "updates": 0, "wall_s": 0.0, "curve": [], "train_episodes": []}
    if cfg.resume:
        progress = load_training_state(last, model, agent)

    def log_point(extra: dict) -> None:
        point = {"env_steps": progress["env_steps"], "updates": progress["updates"], "wall_s": progress["wall_s"],
                 **recent_episodes(progress["train_episodes"]), "log_std_mean": float(model.log_std.detach().mean()),
                 **extra}  # fmt: skip
        progress["curve"].append(point)
        (out / CURVE).write_text(json.dumps(progress["curve"], indent=1))

    def evaluate_and_save(stats: dict | None = None) -> None:
        """One point of the learning curve (the last update's losses and speeds, the evaluation) + a checkpoint."""
        log_point({"eval": evaluate(policy, pre, post, eval_env_cfg, cfg), "update": stats})
        save_checkpoint(out, progress["env_steps"], policy, pre, post, model, agent, progress, cfg)

    if not progress["curve"]:
        evaluate_and_save()  # the BC policy itself: the curve's first point

    ppo = cfg.ppo
    bar = tqdm(
        total=ppo.n_updates * ppo.samples_per_update, initial=progress["env_steps"], desc="PPO", unit="step"
    )
    # New episodes after a resume (the ones in flight when it stopped are not restored).
    rollouts = Rollouts(envs, agent, ppo, device, lambda actions: post(actions).numpy(),
                        progress["train_episodes"], seed=cfg.seed + 1_000_003 * progress["updates"])  # fmt: skip
    t_start = time.perf_counter() - progress["wall_s"]
    while progress["updates"] < ppo.n_updates:
        model.actor_frozen = progress["updates"] < ppo.critic_warmup_updates
        stats = rollouts.collect_and_update(bar.update)
        progress["updates"] += 1
        progress["env_steps"] += ppo.samples_per_update
        progress["wall_s"] = time.perf_counter() - t_start
        recent = recent_episodes(progress["train_episodes"])
        bar.set_postfix(
            train_success=recent["train_success"], log_std=f"{float(model.log_std.detach().mean()):.2f}"
        )
        steps, per_update = progress["env_steps"], ppo.samples_per_update
        if (
            steps // cfg.eval_freq > (steps - per_update) // cfg.eval_freq
            or progress["updates"] == ppo.n_updates
        ):
            evaluate_and_save(stats)
    bar.close()
    envs.close()
    return {"curve": progress["curve"], "env_steps": progress["env_steps"], "wall_s": progress["wall_s"]}


@parser.wrap()
def finetune_main(cfg: FinetuneConfig) -> dict:
    logging.basicConfig(level=logging.INFO)
    return finetune(cfg)


def main(argv: list[str]) -> int:
    from fm_il.lerobot_cli import run_lerobot_main

    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    return run_lerobot_main("fm-il finetune", finetune_main, argv)
