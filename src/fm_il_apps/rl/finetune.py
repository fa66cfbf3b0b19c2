"""``fm-il finetune``: RL fine-tuning of a BC-trained fm-il policy on its task.

    fm-il finetune --policy.path=outputs/.../pretrained_model --env.task=PickObject-v0 \
        --td3.total_env_steps=200000 --output_dir=outputs/finetune/pick_fm_ma

The policy is any fm-il type (``fm_pointnet``, ``frameminer_ma``, ``frameminer_fc``, ``frameminer_tg``).
``--algo`` chooses how:

* ``residual_td3`` (the default, ``fm_il_apps.rl.residual_td3``): the BC policy stays frozen and executes as it
  was trained; a bounded residual correction is learned on top of it with TD3 on the sparse success
  reward. At zero env steps the policy is the BC policy, action for action. Every ``eval_freq`` env steps
  it is evaluated on ``eval_episodes`` episodes of the training objects (which choose ``best/``, the
  result) and as many held-out ones (the learning curve only), and checkpointed.
* ``ppo`` (the comparison row; the paper's PPO settings): the whole network trained by skrl's PPO, one
  action per step, as below.

With ``ppo`` the policy's action becomes the mean of a Gaussian (``fm_il_apps.rl.actor_critic``); skrl's PPO updates it from
rollouts on the task's training objects in ``ppo.num_envs`` gymnasium async envs (one process each, so
both cores simulate while the learner waits). Every ``eval_freq`` env steps the policy is evaluated with
LeRobot's own ``eval_policy_all`` (the code path of ``lerobot-eval``, deterministic: the mean action) on
held-out objects, always the same episode seeds, and a checkpoint is written:
``checkpoints/<env steps>/pretrained_model`` is an ordinary LeRobot policy folder (``lerobot-eval
--policy.path=...`` loads it as it is) and ``training_state.pt`` beside it holds what only RL needs (log-std,
value head, optimiser, value scaler, counters, learning curve, RNG). ``--resume=true`` with the same
output dir continues from ``checkpoints/last`` (episodes in flight when it stopped are started anew).

The PPO settings, the vector envs and the collection loop are ``fm_il_apps.rl.ppo``'s (shared with the
state-based experts): the paper's settings with the sample counts scaled to a 2-core CPU, and a default
budget of 10^5 env steps instead of the paper's 4-20 M.
"""

# No `from __future__ import annotations`: LeRobot's parser.wrap reads the config class from the real annotation.
import dataclasses
import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import numpy as np
import torch
from lerobot.configs import parser
from lerobot.configs.policies import PreTrainedConfig

from fm_il.atomic import write_json_atomic
from fm_il.envs.lerobot_env import FrameMiningEnvConfig, check_policy_fits_task
from fm_il.errors import ConfigError
from fm_il.frames import GOAL_KEY, STATE_KEY, base_frame_state, pose_key
from fm_il.tasks import task_spec
from fm_il_apps.rl.loop import RunConfig, keep_if_best, run_training
from fm_il_apps.rl.ppo import (
    CHECKPOINTS,
    PPOConfig,
    Rollouts,
    build_agent,
    building_checkpoint,
    checkpoint_dir,
    link_best,
    make_env_groups,
    make_vector_env,
    open_run_dir,
    ppo_unit,
    recent_episodes,
)
from fm_il_apps.rl.residual_td3 import ResidualTD3Config
from lerobot_policy_fm_il import POLICIES  # importing it registers the fm-il policy configs with LeRobot

PRETRAINED = "pretrained_model"
TRAINING_STATE = "training_state.pt"
CURVE = "curve.json"
RUN = "run.json"  # residual_td3: the chosen checkpoint, the settings, the demos replayed
BEST = "best"  # residual_td3: the checkpoint with the highest training-object success (a pretrained_model)
REPLAY = "replay.pt"  # residual_td3: the replay, kept in the newest checkpoint only
ALGOS = ("residual_td3", "ppo")


@dataclass
class FinetuneConfig(RunConfig):
    # The BC checkpoint: --policy.path=<pretrained_model dir or Hub repo id> (a LeRobot path field).
    policy: PreTrainedConfig | None = None
    env: FrameMiningEnvConfig = field(default_factory=FrameMiningEnvConfig)  # its split: see __post_init__
    algo: str = "residual_td3"  # one of ALGOS
    td3: ResidualTD3Config = field(default_factory=ResidualTD3Config)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    seed: int = 1000
    eval_batch_size: int = 5
    eval_seed: int = 2000  # the first episode seed, the same at every evaluation

    def __post_init__(self) -> None:
        # Fine-tuning trains on the training objects and evaluates on both splits, so the split is set here.
        # A default factory with split="train" is not enough: draccus builds the env config from the class
        # (split="test", evaluation's default) as soon as any --env.* flag is given, and until session 40
        # every fine-tuning run with --env.task trained on the held-out objects.
        if any(a.startswith("--split") for a in parser.get_cli_overrides("env") or []):
            raise ConfigError("fm-il finetune trains on the training objects and evaluates on both splits: "
                              "drop --env.split")  # fmt: skip
        self.env = dataclasses.replace(self.env, split="train")
        policy_path = parser.get_path_arg("policy")
        if policy_path:
            overrides = parser.get_cli_overrides("policy") or []
            self.policy = PreTrainedConfig.from_pretrained(policy_path, cli_overrides=overrides)
            self.policy.pretrained_path = Path(policy_path)

    def validate(self) -> None:
        if self.algo not in ALGOS:
            raise ConfigError(f"unknown --algo {self.algo!r}; choose one of {list(ALGOS)}")
        if self.policy is None or self.policy.pretrained_path is None:
            raise ConfigError("fm-il finetune needs a trained policy: --policy.path=<pretrained_model dir>")
        if self.policy.type not in POLICIES:
            raise ConfigError(
                f"fm-il finetune fine-tunes fm-il policies ({sorted(POLICIES)}), got {self.policy.type!r}"
            )
        if self.output_dir is None:
            raise ConfigError("--output_dir is required (checkpoints and the learning curve go there)")
        check_policy_fits_task(self.policy, self.env.task)
        self.td3.validate() if self.algo == "residual_td3" else self.ppo.validate()
        super().validate()
        if self.eval_batch_size < 1:
            raise ConfigError(f"--eval_batch_size must be >= 1, got {self.eval_batch_size}")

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

    from fm_il_apps.shipped import policy_with_ema_adopted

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


def critic_state_of(task: str) -> Callable[[dict[str, torch.Tensor]], torch.Tensor]:
    """A batch with LeRobot keys -> the residual critics' state (``ResidualTD3Config.critic_state``): the
    robot state, the frames' poses and the goal in the robot-base frame, from the observation's own keys."""
    frames = task_spec(task).frames

    def state(batch: dict[str, torch.Tensor]) -> torch.Tensor:
        poses = {f: batch[pose_key(f)].double() for f in frames}
        return base_frame_state(batch[STATE_KEY].double(), poses, batch[GOAL_KEY].double(), frames).float()

    return state


def env_critic_state(
    env_cfg: FrameMiningEnvConfig, td3: ResidualTD3Config
) -> Callable[[dict[str, torch.Tensor]], torch.Tensor] | None:
    """Env observations (env keys) -> the critics' state (``critic_state_of``); None without ``td3.critic_state``."""
    if not td3.critic_state:
        return None
    keys, state = env_cfg.features_map, critic_state_of(env_cfg.task)
    return lambda obs: state({keys[k]: v for k, v in obs.items()})


def residual_learner(
    policy, task: str, td3: ResidualTD3Config, seed: int, device: torch.device | str = "cpu"
):
    """TD3 for ``policy``'s residual actor as ``td3`` sets it up: critics reading ``td3.critic_layout`` and,
    with ``td3.critic_state``, the task's critic-only state after it (``algo.obs_dim`` +
    ``algo.critics.state_dim``: the replay's observation size)."""
    from fm_il_apps.rl.residual_td3 import ResidualTD3

    state_dim = task_spec(task).base_frame_state_dim if td3.critic_state else 0
    return ResidualTD3(policy.residual, policy.residual_observation_dim(td3.critic_layout), policy.action_dim,
                       td3, seed, device, state_dim, policy.residual_input_index(td3.critic_layout))  # fmt: skip


# ---- checkpoints -------------------------------------------------------------------------------------------
def save_checkpoint(out: Path, env_steps: int, policy, pre, post, model, agent, progress: dict, cfg) -> Path:
    """``checkpoints/<env_steps>/pretrained_model`` (LeRobot's layout) + ``training_state.pt``; ``last`` -> it
    (the folder appears whole, ``building_checkpoint``)."""
    with building_checkpoint(out, env_steps) as ckpt:
        save_policy_folder(ckpt / PRETRAINED, policy, pre, post, cfg)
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
    return checkpoint_dir(out, env_steps)


def save_policy_folder(model_dir: Path, policy, pre, post, cfg) -> None:
    """A LeRobot ``pretrained_model`` folder (weights, config, processors) with ``finetune_config.json``."""
    for thing in (policy, pre, post):
        thing.save_pretrained(model_dir)
    with open(model_dir / "finetune_config.json", "w") as f, draccus.config_type("json"):
        draccus.dump(cfg, f, indent=2)  # JSON, as LeRobot writes train_config.json (draccus' default is YAML)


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
    """A periodic evaluation: ``evaluate_episodes`` on ``cfg.eval_episodes`` episodes from ``cfg.eval_seed``."""
    return evaluate_episodes(
        policy, pre, post, env_cfg, cfg.eval_episodes, cfg.eval_seed, cfg.eval_batch_size
    )


def evaluate_episodes(policy, pre, post, env_cfg: FrameMiningEnvConfig, episodes: int, seed: int,
                      batch: int) -> dict:  # fmt: skip
    """LeRobot's ``eval_policy_all`` (deterministic: the policy's own action) on episodes with seeds ``seed``
    ...: the success rate, the mean return and each episode's success, so that two evaluations on the same
    seeds compare episode for episode. It closes the envs it is given, so each evaluation makes its own."""
    import lerobot.scripts.lerobot_eval as lerobot_eval
    from lerobot.envs.factory import make_env, make_env_pre_post_processors

    from fm_il_apps.evaluate import with_stage_records

    eval_envs = make_env(env_cfg, n_envs=batch, use_async_envs=batch > 1)
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy.config)
    eval_policy_all = with_stage_records(lerobot_eval.eval_policy_all, lerobot_eval)
    with torch.no_grad():
        info = eval_policy_all(eval_envs, policy, env_pre, env_post, pre, post, n_episodes=episodes,
                               start_seed=seed)  # fmt: skip
    overall = info["overall"]
    return {"pc_success": float(overall["pc_success"]), "avg_sum_reward": float(overall["avg_sum_reward"]),
            "successes": [bool(e["success"]) for e in info["fm_il_stages"]["per_episode"]]}  # fmt: skip


# ---- the loop ------------------------------------------------------------------------------------------------
def finetune(cfg: FinetuneConfig) -> dict:
    """Fine-tune with ``cfg.algo`` and return the learning curve (also in ``<output_dir>/curve.json``)."""
    cfg.validate()
    return finetune_residual(cfg) if cfg.algo == "residual_td3" else finetune_ppo(cfg)


def finetune_ppo(cfg: FinetuneConfig) -> dict:
    """PPO on the whole network (``--algo ppo``)."""
    from lerobot.utils.random_utils import set_seed

    from fm_il_apps.rl.actor_critic import PointCloudActorCritic

    out = Path(cfg.output_dir)
    last = open_run_dir(out, cfg.resume, "--resume=true")
    device = torch.device(cfg.policy.device or "cpu")
    set_seed(cfg.seed)

    weights = (last / PRETRAINED) if last else cfg.policy.pretrained_path
    policy, pre, post = load_policy_for_rl(cfg.policy, weights, device)
    envs = make_vector_env(cfg.env.gym_id, cfg.env.gym_kwargs | {"render_mode": None}, cfg.ppo.num_envs)
    eval_env_cfg = dataclasses.replace(cfg.env, split="test")
    obs_space, action_space = envs.single_observation_space, envs.single_action_space
    model = PointCloudActorCritic(policy, observation_batcher(cfg.env, pre), obs_space, action_space, device,
                                  initial_log_std=cfg.ppo.initial_log_std)  # fmt: skip
    lr = cfg.ppo.learning_rate(cfg.policy.type)
    agent = build_agent(model, model, obs_space, action_space, cfg.ppo, lr, str(out), device)
    progress = {"env_steps": 0, "updates": 0, "wall_s": 0.0, "curve": [], "train_episodes": []}
    if last:
        progress = load_training_state(last, model, agent)

    def log_point(extra: dict) -> None:
        point = {"env_steps": progress["env_steps"], "updates": progress["updates"], "wall_s": progress["wall_s"],
                 **recent_episodes(progress["train_episodes"]), "log_std_mean": float(model.log_std.detach().mean()),
                 **extra}  # fmt: skip
        progress["curve"].append(point)
        write_json_atomic(out / CURVE, progress["curve"])

    def evaluate_and_save(stats: dict | None = None) -> None:
        """One point of the learning curve (the last update's losses and speeds, the evaluation) + a checkpoint."""
        log_point({"eval": evaluate(policy, pre, post, eval_env_cfg, cfg), "update": stats})
        save_checkpoint(out, progress["env_steps"], policy, pre, post, model, agent, progress, cfg)

    ppo = cfg.ppo
    # New episodes after a resume (the ones in flight when it stopped are not restored).
    rollouts = Rollouts(envs, agent, ppo, device, lambda actions: post(actions).numpy(),
                        progress["train_episodes"], seed=cfg.seed + 1_000_003 * progress["updates"])  # fmt: skip
    unit = ppo_unit(rollouts, progress, lambda frozen: setattr(model, "actor_frozen", frozen))
    run_training(
        progress, ppo.n_updates * ppo.samples_per_update, cfg.eval_freq, unit, evaluate_and_save, "PPO"
    )
    envs.close()
    return {"curve": progress["curve"], "env_steps": progress["env_steps"], "wall_s": progress["wall_s"]}


# ---- residual TD3 (--algo residual_td3) ------------------------------------------------------------------
def with_residual(policy, hidden: list[int], scale: float, residual_input: str = "features"):
    """The same policy with an (untrained, zero) residual actor: every BC weight copied, the new config
    naming the residual so the saved checkpoint rebuilds it."""
    new = type(policy)(dataclasses.replace(policy.config, residual_mlp=list(hidden), residual_scale=scale,
                                           residual_input=residual_input))  # fmt: skip
    result = new.load_state_dict(policy.state_dict(), strict=False)
    foreign = [k for k in result.missing_keys if not k.startswith("residual.")] + list(result.unexpected_keys)
    if foreign:
        raise RuntimeError(f"the BC weights do not fit the residual policy: {foreign}")
    return new


def load_residual_policy(policy_cfg: PreTrainedConfig, weights: Path | str, td3: ResidualTD3Config,
                         device: torch.device):  # fmt: skip
    """The checkpoint's policy as its evaluation runs it (EMA adopted, chunks and ensembling kept), with a
    residual actor (a new zero one for a BC checkpoint), frozen but for the residual; its processors."""
    from lerobot.policies.factory import make_pre_post_processors

    from fm_il_apps.shipped import policy_with_ema_adopted

    policy = policy_with_ema_adopted(policy_cfg, weights, device=str(device), pretrained_path=None)
    if policy.residual is None:
        policy = with_residual(policy, td3.actor_mlp, td3.scale, td3.actor_input)
    elif policy.config.residual_input != td3.actor_input:
        raise ConfigError(
            f"{weights} holds a residual that reads {policy.config.residual_input!r}, not --td3.actor_input="
            f"{td3.actor_input}: pass --td3.actor_input={policy.config.residual_input} to go on with it"
        )
    policy.to(device).eval().requires_grad_(False)
    policy.residual.requires_grad_(True)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(weights),
                                         preprocessor_overrides={"device_processor": {"device": str(device)}})  # fmt: skip
    return policy, pre, post


def demo_episodes(root: str | Path, task: str) -> list[dict[str, torch.Tensor]]:
    """A demo dataset's episodes (LeRobot keys; ``action`` in env units), read with LeRobot's dataset."""
    from fm_il.fast_dataset import InMemoryLeRobotDataset
    from fm_il.generate import unfinished_generation

    if (missing := unfinished_generation(root)) is not None:
        raise ConfigError(f"--td3.demos: {missing}")
    ds = InMemoryLeRobotDataset(task_spec(task).repo_id, root=root)
    cols, episodes = ds._columns, []
    keys = [k for k in cols if k.startswith("observation.")] + ["action", "next.reward", "next.success"]
    for ep in ds.meta.episodes:
        rows = (cols["episode_index"] == int(ep["episode_index"])).nonzero().squeeze(1)
        episodes.append({k: cols[k][rows].float() for k in keys})
    return episodes


def demo_root(cfg: FinetuneConfig) -> Path | None:
    """``--td3.demos``, else the dataset the BC checkpoint was trained on (its train_config.json) if it is
    on disk; None: online data only."""
    if cfg.td3.demos:
        root = Path(cfg.td3.demos)
        if not (root / "meta" / "info.json").exists():
            raise ConfigError(f"--td3.demos={root} is not a LeRobot dataset (no meta/info.json)")
        return root
    train_config = Path(cfg.policy.pretrained_path) / "train_config.json"
    if train_config.exists():
        root = (json.loads(train_config.read_text()).get("dataset") or {}).get("root")
        if root and (Path(root) / "meta" / "info.json").exists():
            return Path(root)
    logging.warning("fm-il finetune: no demo dataset found (--td3.demos): the replay holds online data only")
    return None


def finetune_residual(cfg: FinetuneConfig) -> dict:
    """Residual TD3 on the frozen BC policy; see ``fm_il_apps.rl.residual_td3``."""
    from lerobot.utils.random_utils import set_seed

    from fm_il_apps.rl.residual_td3 import FrozenBase, Replay, Segment, relabel_demos

    td3, out = cfg.td3, Path(cfg.output_dir)
    last = open_run_dir(out, cfg.resume, "--resume=true")
    device = torch.device(cfg.policy.device or "cpu")
    set_seed(cfg.seed)
    weights, policy_cfg = cfg.policy.pretrained_path, cfg.policy
    if last:  # the checkpoint's own config: it names the residual actor
        weights = last / PRETRAINED
        policy_cfg = dataclasses.replace(PreTrainedConfig.from_pretrained(weights), device=cfg.policy.device)
    policy, pre, post = load_residual_policy(policy_cfg, weights, td3, device)
    algo = residual_learner(policy, cfg.env.task, td3, cfg.seed, device)
    obs_dim, state_dim, action_dim = algo.obs_dim, algo.critics.state_dim, policy.action_dim
    critic_state = critic_state_of(cfg.env.task) if td3.critic_state else None
    replay = Replay(td3.buffer_size, obs_dim + state_dim, action_dim)
    demos, root = None, demo_root(cfg)
    if root is not None:
        transitions = relabel_demos(policy, pre, demo_episodes(root, cfg.env.task), td3, critic_state)
        demos = Replay(len(transitions), obs_dim + state_dim, action_dim)
        demos.add(transitions)
        if state_dim:
            algo.critics.set_state_normalisation(demos.obs[:, obs_dim:])
    elif state_dim:
        logging.warning("fm-il finetune: no demos, so the critics read their state unstandardised")
    progress = {"env_steps": 0, "segments": 0, "wall_s": 0.0, "curve": [], "train_episodes": [], "best": None,
                "demos": None if root is None else {"root": str(root), "transitions": len(demos)}}  # fmt: skip
    if last:
        state = torch.load(last / TRAINING_STATE, map_location="cpu", weights_only=False)
        algo.load_state_dict(state["algo"])
        replay.load_state_dict(torch.load(last / REPLAY, map_location="cpu", weights_only=False))
        progress = state["progress"]
        torch.set_rng_state(state["torch_rng"])
        np.random.set_state(state["numpy_rng"])
    splits = {
        "eval": dataclasses.replace(cfg.env, split="test"),
        "eval_train": dataclasses.replace(cfg.env, split="train"),
    }

    def evaluate_and_save(stats: dict | None = None) -> None:
        """A point of the learning curve, a checkpoint (``last`` -> it), ``best/`` if it is the best on the
        training objects so far (the start, the BC policy itself, included)."""
        point = {"env_steps": progress["env_steps"], "wall_s": progress["wall_s"], "updates": algo.updates,
                 **recent_episodes(progress["train_episodes"]), "update": stats,
                 **{k: evaluate(policy, pre, post, env_cfg, cfg) for k, env_cfg in splits.items()}}  # fmt: skip
        kept = progress["best"]
        if (
            kept is not None
            and td3.rollback_drop is not None
            and (point["eval_train"]["pc_success"] < kept["train_success"] - td3.rollback_drop)
        ):
            # decided on the training objects alone; the held-out number of the actor let go stays on record
            state = torch.load(checkpoint_dir(out, kept["env_steps"]) / TRAINING_STATE, map_location="cpu",
                               weights_only=False)  # fmt: skip
            algo.restore_actor(state["algo"])
            point |= {"rolled_back_to": kept["env_steps"], "eval_rolled_back": point["eval"],
                      "eval_train_rolled_back": point["eval_train"],
                      **{k: evaluate(policy, pre, post, env_cfg, cfg) for k, env_cfg in splits.items()}}  # fmt: skip
        progress["curve"].append(point)
        keep_if_best(progress, progress["env_steps"], point["eval_train"]["pc_success"])
        with building_checkpoint(out, progress["env_steps"]) as ckpt:
            model_dir = ckpt / PRETRAINED
            save_policy_folder(model_dir, policy, pre, post, cfg)
            # What a model card says of the fine-tuning: the BC start and this checkpoint, the same episodes.
            result = {"algo": cfg.algo, "bc_policy": str(cfg.policy.pretrained_path), "env_steps": progress["env_steps"],
                      "eval_episodes": cfg.eval_episodes, "eval_seed": cfg.eval_seed, "start": progress["curve"][0]["eval"],
                      "eval": point["eval"], "eval_train": point["eval_train"]}  # fmt: skip
            (model_dir / "finetune_result.json").write_text(json.dumps(result, indent=1))
            torch.save(replay.state_dict(), ckpt / REPLAY)
            torch.save({"algo": algo.state_dict(), "progress": progress, "torch_rng": torch.get_rng_state(),
                        "numpy_rng": np.random.get_state()}, ckpt / TRAINING_STATE)  # fmt: skip
        write_run_files()
        for older in (out / CHECKPOINTS).glob(f"*/{REPLAY}"):  # only the newest checkpoint resumes
            if older.parent.resolve() != checkpoint_dir(out, progress["env_steps"]).resolve():
                older.unlink()

    def write_run_files() -> None:
        """``best/`` (a link to the chosen checkpoint's policy), ``curve.json`` and ``run.json``, from the
        progress record, each replaced atomically: after a kill, a resume writes them again from it."""
        link_best(out, BEST, progress["best"]["env_steps"], PRETRAINED)
        write_json_atomic(out / CURVE, progress["curve"])
        write_json_atomic(
            out / RUN, {"best": progress["best"], "td3": dataclasses.asdict(td3), "demos": progress["demos"]}
        )

    if last:
        write_run_files()

    groups = make_env_groups(cfg.env.gym_id, cfg.env.gym_kwargs | {"render_mode": None}, td3.num_envs,
                             td3.groups, end_on_success=True)  # fmt: skip
    base = FrozenBase(
        policy,
        observation_batcher(cfg.env, pre),
        td3.num_envs,
        env_critic_state(cfg.env, td3),
        td3.critic_layout,
    )
    segment = Segment(
        groups, base, algo, replay, demos, lambda a: post(a).cpu().numpy(), progress["train_episodes"]
    )

    def unit(on_step) -> tuple[int, dict]:
        """One segment: up to the next evaluation, from fresh episodes (seeded by the segment's index)."""
        steps = max(1, min(cfg.eval_freq, td3.total_env_steps - progress["env_steps"]) // td3.num_envs)
        t0 = time.perf_counter()
        stats = segment.run(steps, seed=cfg.seed + 7919 * (progress["segments"] + 1), on_step=on_step)
        stats["env_steps_per_s"] = steps * td3.num_envs / (time.perf_counter() - t0)
        progress["segments"] += 1
        return steps * td3.num_envs, stats

    run_training(progress, td3.total_env_steps, cfg.eval_freq, unit, evaluate_and_save, "residual TD3")
    for envs in groups:
        envs.close()
    return {"curve": progress["curve"], "env_steps": progress["env_steps"], "wall_s": progress["wall_s"],
            "best": progress["best"]}  # fmt: skip


def run_summary(out: Path) -> dict:
    """A residual run's ``run.json``: ``best`` (env steps, training-object success), ``td3``, ``demos``."""
    return json.loads((Path(out) / RUN).read_text())


@parser.wrap()
def finetune_main(cfg: FinetuneConfig) -> dict:
    logging.basicConfig(level=logging.INFO)
    return finetune(cfg)


def main(argv: list[str]) -> int:
    from fm_il_apps.lerobot_cli import run_lerobot_main

    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    return run_lerobot_main("fm-il finetune", finetune_main, argv)
