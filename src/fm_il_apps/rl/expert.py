"""``fm-il expert``: state-based RL experts trained on the simulator's privileged state.

    fm-il expert train --task=OpenCabinetDrawer-v0 --output_dir=outputs/experts/OpenCabinetDrawer-v0 \
        [--ppo.total_env_steps=500000 --ppo.lr=3e-5 ...: every ExpertTrainConfig / PPOConfig field]
    fm-il expert eval --task OpenCabinetDrawer-v0 --expert rl --split test --episodes 50
    fm-il expert install --task OpenCabinetDrawer-v0 --run outputs/experts/OpenCabinetDrawer-v0

What fits a 2-core CPU (the paper trained its experts with 10^7 samples per task): the actor starts from
the scripted expert, either cloned from it (``--start clone``: MSE on the successful episodes of
``--demos`` attempts on the training objects, the env in ``observation="state"`` mode so that no camera is
rendered) or as the scripted expert's action plus a correction that starts at zero (``--start residual``,
``fm_il.experts.residual``), then improved with skrl's PPO (``fm_il_apps.rl.ppo``: the paper's settings unless
``--ppo.*`` says otherwise) on the task's dense reward, also on the training objects.
Every ``--eval_freq`` env steps the deterministic policy (the Gaussian's mean) is evaluated on
``--eval_episodes`` episodes of the training objects and as many of the held-out ones, and a checkpoint
is written; ``best/`` keeps the one with the highest training-object success (the held-out objects are
for reporting, never for choosing; a residual expert's start, the scripted expert itself, is not a candidate). ``--resume=true`` continues from ``checkpoints/last``. The result acts on
its own: ``fm_il.experts.rl.RLExpert`` reads only ``env.privileged_state()``.

``install`` copies a run's ``best/`` into the package (``src/fm_il/experts/rl_weights/<task>``) with
the success of both experts on the same training-object episodes; ``fm-il generate`` then defaults to the
RL expert wherever that success is at least the scripted one's.
"""

# No `from __future__ import annotations`: draccus reads ExpertTrainConfig's real annotations.
import argparse
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from fm_il.errors import ConfigError
from fm_il.experts.residual import ScriptedActionObservation
from fm_il.experts.state_policy import StateActor, StateCritic, StatePolicy
from fm_il.tasks import SPLITS, TASKS, task_spec
from fm_il_apps.rl.loop import RunConfig, keep_if_best, run_training
from fm_il_apps.rl.ppo import (
    PPOConfig,
    Rollouts,
    build_agent,
    building_checkpoint,
    checkpoint_dir,
    link_best,
    make_vector_env,
    open_run_dir,
    ppo_unit,
    recent_episodes,
)

BEST, POLICY, TRAINING_STATE = "best", "policy", "training_state.pt"
STARTS = ("clone", "residual")
PROGRESS = "progress.json"
SCRIPTED_SEED = 10_000  # first seed of the scripted demos (the datasets use 0...)
EVAL_SEED = 20_000  # first seed of every periodic evaluation (the same episodes each time)


def state_env(task: str, split: str = "train", residual: bool = False, **kwargs) -> gym.Env:
    """The task in ``observation="state"`` mode; ``residual``: with the scripted action appended."""
    env = gym.make(task_spec(task).gym_id, split=split, observation="state", render_mode=None,
                   disable_env_checker=True, **kwargs)  # fmt: skip
    return ScriptedActionObservation(env) if residual else env


def run_episodes(task: str, act: Callable[[gym.Env, np.ndarray], np.ndarray] | None, split: str, episodes: int,
                 seed: int, record: bool = False, residual: bool = False) -> dict:  # fmt: skip
    """``episodes`` episodes (seeds ``seed``, ``seed + 1``, ...); ``act(env, state)`` gives the action, None:
    the scripted expert. Returns the success rate, mean return and, with ``record``, every successful
    episode's (states, actions)."""
    from fm_il.experts import EXPERTS

    env = state_env(task, split, residual)
    scripted = EXPERTS[task](env.unwrapped) if act is None else None
    successes, returns, states, actions = [], [], [], []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        if scripted is not None:
            scripted.reset()
        ep_s, ep_a, total, success, done = [], [], 0.0, False, False
        while not done:
            action = scripted.act() if scripted is not None else act(env, obs)
            ep_s.append(obs), ep_a.append(np.asarray(action, dtype=np.float32))
            obs, reward, terminated, truncated, info = env.step(action)
            total, success, done = total + reward, bool(info["is_success"]), terminated or truncated
        successes.append(success), returns.append(total)
        if record and success:
            states.append(np.stack(ep_s)), actions.append(np.stack(ep_a))
    env.close()
    out = {
        "success_rate": float(np.mean(successes)),
        "mean_return": float(np.mean(returns)),
        "episodes": episodes,
    }
    if record:
        out["states"], out["actions"] = states, actions
    return out


def policy_actor(policy: StatePolicy) -> Callable[[gym.Env, np.ndarray], np.ndarray]:
    def act(env: gym.Env, state: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return policy(torch.as_tensor(state)[None])[0].numpy()

    return act


def behaviour_clone(policy: StatePolicy, states: torch.Tensor, actions: torch.Tensor, epochs: int,
                    batch_size: int = 256, lr: float = 1e-3, seed: int = 0) -> float:  # fmt: skip
    """Regress the scripted actions (MSE); sets the policy's state normalisation from ``states``."""
    policy.set_normalisation(states)
    opt = torch.optim.Adam(policy.parameters(), lr=lr)
    g = torch.Generator().manual_seed(seed)
    loss = torch.tensor(float("nan"))
    for _ in tqdm(range(epochs), desc="BC from the scripted expert", unit="epoch"):
        for idx in torch.randperm(len(states), generator=g).split(batch_size):
            loss = torch.nn.functional.mse_loss(policy(states[idx]), actions[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
    return float(loss.detach())


def evaluate_policy(task: str, policy: StatePolicy, episodes: int) -> dict:
    policy.eval()
    act = policy_actor(policy)
    return {split: run_episodes(task, act, split, episodes, EVAL_SEED, residual=policy.residual)
            for split in ("train", "test")}  # fmt: skip


def save(out: Path, steps: int, actor: StateActor, critic: StateCritic, agent, progress: dict) -> Path:
    """``checkpoints/<steps>/`` (policy folder with its evaluation, RL training state, progress), appearing
    whole (``building_checkpoint``), ``last`` -> it, and ``best/`` -> its policy when this evaluation's
    training-object success is the highest so far."""
    point = progress["curve"][-1]
    success = point["eval"]["train"]["success_rate"]
    # A residual expert's start is the scripted expert itself (its correction is zero), not a learned
    # policy: it is evaluated as the baseline but never kept as best. A cloned start is kept (it was learned).
    learned = steps > 0 or progress.get("start", "clone") != "residual"
    if learned:
        keep_if_best(progress, steps, success)
    with building_checkpoint(out, steps) as ckpt:
        actor.policy.save_pretrained(ckpt / POLICY)
        (ckpt / POLICY / "evaluation.json").write_text(json.dumps(point, indent=1))
        torch.save({"log_std": actor.log_std.detach().cpu(), "critic": critic.state_dict(),
                    "optimizer": agent.optimizer.state_dict(), "value_preprocessor": agent._value_preprocessor.state_dict(),
                    "torch_rng": torch.get_rng_state()}, ckpt / TRAINING_STATE)  # fmt: skip
        (ckpt / PROGRESS).write_text(json.dumps(progress, indent=1))
    link_best_of(out, progress)
    return checkpoint_dir(out, steps)


def link_best_of(out: Path, progress: dict) -> None:
    if progress["best"] is not None:
        link_best(out, BEST, progress["best"]["env_steps"], POLICY)


@dataclass
class ExpertTrainConfig(RunConfig):
    """``fm-il expert train``: the loop's settings (:class:`RunConfig`: ``--output_dir`` defaults to
    outputs/experts/<task>) plus the expert's."""

    task: str = ""  # required: one of fm_il.tasks.TASKS
    # clone: an MLP cloned from the scripted expert; residual: the scripted expert's action plus a learned
    # correction that starts at zero (fm_il.experts.residual)
    start: str = "clone"
    demos: int = 200  # scripted episodes to clone (the successful ones are kept)
    bc_epochs: int = 30
    hidden: list[int] = field(default_factory=lambda: [256, 256])
    ppo: PPOConfig = field(default_factory=lambda: PPOConfig(total_env_steps=500_000))
    eval_freq: int = 50_000

    def validate(self) -> None:
        if self.task not in TASKS:
            raise ConfigError(f"unknown or missing --task {self.task!r}; choose one of {sorted(TASKS)}")
        if self.start not in STARTS:
            raise ConfigError(f"unknown --start {self.start!r}; choose one of {list(STARTS)}")
        if self.demos < 1 or self.bc_epochs < 0:
            raise ConfigError(
                f"--demos must be >= 1 and --bc_epochs >= 0, got {self.demos}, {self.bc_epochs}"
            )
        super().validate()
        self.ppo.validate()


def train(args: ExpertTrainConfig) -> dict:
    args.validate()
    spec = task_spec(args.task)
    out = Path(args.output_dir or f"outputs/experts/{args.task}")
    last = open_run_dir(out, args.resume, "--resume=true")
    torch.manual_seed(args.seed)
    ppo = args.ppo
    residual = args.start == "residual"
    envs = make_vector_env(spec.gym_id, {"split": "train", "observation": "state", "render_mode": None},
                           ppo.num_envs, ScriptedActionObservation if residual else None)  # fmt: skip
    obs_space, action_space = envs.single_observation_space, envs.single_action_space
    if last:
        policy = StatePolicy.from_pretrained(last / POLICY)
        progress = json.loads((last / PROGRESS).read_text())
        link_best_of(out, progress)  # a kill after `last` moved and before best/ did: set it from the record
    else:
        state_dim = spec.privileged_dim + (spec.action_dim if residual else 0)
        policy = StatePolicy(state_dim, spec.action_dim, args.hidden, task=args.task, residual=residual)
        t0 = time.perf_counter()
        demos = run_episodes(
            args.task, None, "train", args.demos, SCRIPTED_SEED, record=True, residual=residual
        )
        if not demos["states"]:
            raise RuntimeError(
                f"the scripted expert succeeded in none of {args.demos} episodes: nothing to clone"
            )
        states, actions = (
            torch.as_tensor(np.concatenate(demos["states"])),
            torch.as_tensor(np.concatenate(demos["actions"])),
        )
        if residual:  # the scripted expert is the start: its demos only set the input statistics
            policy.set_normalisation(states)
            bc_loss = None
        else:
            bc_loss = behaviour_clone(policy, states, actions, args.bc_epochs, seed=args.seed)
        progress = {"task": args.task, "env_steps": 0, "updates": 0, "wall_s": 0.0, "best": None, "curve": [],
                    "train_episodes": [], "start": args.start, "scripted_demos": {"attempts": args.demos, "kept": len(demos["states"]),
                    "samples": len(states), "success_rate": demos["success_rate"]}, "bc_loss": bc_loss,
                    "bc_seconds": time.perf_counter() - t0}  # fmt: skip
    actor = StateActor(policy, obs_space, action_space, "cpu", ppo.initial_log_std)
    critic = StateCritic(policy, obs_space, action_space, "cpu", args.hidden)
    agent = build_agent(actor, critic, obs_space, action_space, ppo, ppo.learning_rate(), str(out), "cpu")
    if last:
        state = torch.load(last / TRAINING_STATE, weights_only=False)
        with torch.no_grad():
            actor.log_std.copy_(state["log_std"])
        critic.load_state_dict(state["critic"])
        agent.optimizer.load_state_dict(state["optimizer"])
        agent._value_preprocessor.load_state_dict(state["value_preprocessor"])
        torch.set_rng_state(state["torch_rng"])

    def evaluate_and_save(stats: dict | None) -> None:
        point = {"env_steps": progress["env_steps"], "wall_s": progress["wall_s"], **recent_episodes(progress["train_episodes"]),
                 "log_std_mean": float(actor.log_std.detach().mean()), "update": stats,
                 "eval": evaluate_policy(args.task, policy, args.eval_episodes)}  # fmt: skip
        progress["curve"].append(point)
        save(out, progress["env_steps"], actor, critic, agent, progress)

    rollouts = Rollouts(envs, agent, ppo, "cpu", lambda a: a.numpy(), progress["train_episodes"],
                        seed=args.seed + 1_000_003 * progress["updates"])  # fmt: skip
    unit = ppo_unit(rollouts, progress, lambda frozen: setattr(actor, "frozen", frozen))
    # the cloned (or scripted) start is the curve's first point
    run_training(
        progress, ppo.n_updates * ppo.samples_per_update, args.eval_freq, unit, evaluate_and_save, "PPO"
    )
    envs.close()
    return progress


def shipped_dir(task: str) -> Path:
    """Where the package keeps a task's trained RL expert."""
    from fm_il.experts.rl import WEIGHTS

    return WEIGHTS / task


INSTALL_EPISODES = 200  # the comparison that decides the default: 50 episodes cannot tell 90 % from 94 %


def install(task: str, run: Path, episodes: int = INSTALL_EPISODES) -> Path:
    """Copy ``run/best`` into the package with both experts' success on the same training-object episodes and
    the run it came from (so a results table can tell whether the shipped expert is its run's)."""
    policy = StatePolicy.from_pretrained(run / BEST)
    comparison = {"episodes": episodes, "split": "train", "seed": EVAL_SEED, "run": str(run),
                  "rl": run_episodes(task, policy_actor(policy), "train", episodes, EVAL_SEED, residual=policy.residual),
                  "scripted": run_episodes(task, None, "train", episodes, EVAL_SEED)}  # fmt: skip
    dest = shipped_dir(task)
    shutil.rmtree(dest, ignore_errors=True)
    shutil.copytree(run / BEST, dest)
    (dest / "comparison.json").write_text(json.dumps(comparison, indent=1))
    write_card(dest)
    return dest


def expert_card(config: dict, comparison: dict) -> str:
    """The shipped expert's README.md, from its ``config.json`` and install's ``comparison.json`` (in place of
    the empty card ``PyTorchModelHubMixin.save_pretrained`` writes)."""
    from fm_il.experts.rl import rl_wins

    task, rl, scripted = config["task"], comparison["rl"], comparison["scripted"]
    kind = ("the scripted expert's action plus a learned correction (`fm_il.experts.residual`)" if config["residual"]
            else "an MLP cloned from the scripted expert's demos, then trained further")  # fmt: skip
    default = "the task's default expert" if rl_wins(comparison) else "not the task's default expert"
    return f"""---
library_name: fm-il
tags: [robotics, reinforcement-learning, ppo, fm-il, {task}]
---

# fm-il RL expert for {task}

A state-based expert trained with PPO by `fm-il expert train` on the simulator's privileged state: {kind}.
{config["state_dim"]} state numbers in, {config["action_dim"]} actions out, hidden layers {config["hidden"]}. It records
demonstrations for the point-cloud policies (`fm-il generate --task {task} --expert rl`) and is {default}.

`fm-il expert install` ran both experts on the same {comparison["episodes"]} {comparison["split"]}-object episodes
(episode seeds from {comparison["seed"]}): RL {100 * rl["success_rate"]:.1f} %, scripted {100 * scripted["success_rate"]:.1f} %
(`comparison.json`; the default is the RL expert where it succeeds at least as often). Trained in
`{comparison["run"]}`; the periodic evaluation of the checkpoint chosen there is `evaluation.json`.
"""


def write_card(dest: Path) -> None:
    config = json.loads((dest / "config.json").read_text())
    comparison = json.loads((dest / "comparison.json").read_text())
    (dest / "README.md").write_text(expert_card(config, comparison))


def train_main(argv: list[str]) -> int:
    """``fm-il expert train ARGS``: ARGS parsed by draccus into :class:`ExpertTrainConfig`, the same config
    system (and the same ``--ppo.*``, ``--output_dir``, ``--eval_freq`` flags) as ``fm-il finetune``."""
    cfg = draccus.parse(ExpertTrainConfig, args=argv)
    print(json.dumps(train(cfg)["best"]))
    return 0


TRAIN_HELP = ("fm-il expert train --task=T [--start=clone|residual --output_dir=DIR --ppo.total_env_steps=500000 "
              "--eval_freq=50000 --resume=true ...]: every field of fm_il_apps.rl.expert.ExpertTrainConfig, parsed by "
              "draccus as in fm-il finetune")  # fmt: skip


def add_arguments(sub: argparse._SubParsersAction) -> None:
    from fm_il.experts import EXPERT_KINDS

    e = sub.add_parser("expert", help="state-based RL experts: train, evaluate, install into the package")
    esub = e.add_subparsers(dest="expert_command", required=True)
    # `expert train` is parsed by draccus (fm_il_apps.cli passes its arguments through); this entry is its help.
    t = esub.add_parser("train", help="clone the scripted expert, then PPO on the privileged state",
                        description=TRAIN_HELP)  # fmt: skip
    t.add_argument("draccus_args", nargs=argparse.REMAINDER, help="ExpertTrainConfig fields")
    t.set_defaults(fn=lambda a: train_main(a.draccus_args))
    v = esub.add_parser("eval", help="success of an expert on training or held-out objects")
    v.add_argument("--task", required=True, choices=sorted(TASKS))
    v.add_argument("--expert", choices=EXPERT_KINDS, default="rl")
    v.add_argument("--weights", default=None, help="a StatePolicy folder (default: the one shipped)")
    v.add_argument("--split", choices=SPLITS, default="test")
    v.add_argument("--episodes", type=int, default=50)
    v.add_argument("--seed", type=int, default=EVAL_SEED)
    v.set_defaults(fn=cmd_eval)
    i = esub.add_parser("install", help="ship a run's best policy with the package")
    i.add_argument("--task", required=True, choices=sorted(TASKS))
    i.add_argument("--run", type=Path, required=True)
    i.add_argument("--episodes", type=int, default=INSTALL_EPISODES,
                   help="training-object episodes of both experts (the comparison that decides the default)")  # fmt: skip
    i.set_defaults(fn=lambda a: print(f"installed {install(a.task, a.run, a.episodes)}"))


def cmd_eval(args: argparse.Namespace) -> None:
    act = None
    if args.expert == "rl":
        path = Path(args.weights) if args.weights else shipped_dir(args.task)
        if not (path / "config.json").exists():
            raise FileNotFoundError(
                f"no RL expert at {path}: train one (fm-il expert train --task {args.task})"
            )
        policy = StatePolicy.from_pretrained(path)
        act, residual = policy_actor(policy), policy.residual
    else:
        residual = False
    print(json.dumps(run_episodes(args.task, act, args.split, args.episodes, args.seed, residual=residual)))
