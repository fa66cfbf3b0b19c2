"""What both PPO uses in fm-il share (fine-tuning point-cloud policies, training state-based experts):
the settings, the auto-resetting vector envs, skrl's PPO agent, and the collection loop around it.

The loop is ours and not skrl's ``SequentialTrainer`` because the sampled action may first have to pass
a LeRobot postprocessor (unnormalise) before the env, because the terminal observation of an auto-reset
sub-env must reach PPO's time-limit bootstrap, and because evaluation and checkpoints are the callers'.
The algorithm (GAE, clipped surrogate, value clipping, KL early stop, value normalisation,
minibatches) is skrl's, unchanged.
"""

from __future__ import annotations

import math
import shutil
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from lerobot.utils.constants import CHECKPOINTS_DIR, LAST_CHECKPOINT_LINK

from fm_il.atomic import building_folder, replace_symlink
from fm_il.errors import ConfigError


@dataclass
class PPOConfig:
    """PPO's settings: the paper's (gamma 0.95, GAE lambda 0.95, clip 0.2, 2 epochs, minibatch 330, grad-norm
    clip 0.5, max KL 0.2, entropy 0, lr 3e-4 / FM-TG 1e-4, reward scale 0.3, log-std -1, critic warm-up of
    4 epochs) with the sample counts scaled to a 2-core CPU: 2 envs x 500 steps = 1 000 samples per update
    instead of 40 000 over 5 workers."""

    total_env_steps: int = 100_000  # the budget, summed over the envs
    num_envs: int = 2  # async env processes
    rollout_steps: int = 500  # steps per env between updates (num_envs * rollout_steps samples)
    epochs: int = 2
    minibatch_size: int = 330
    gamma: float = 0.95
    gae_lambda: float = 0.95
    clip: float = 0.2
    value_clip: float = 0.2
    max_kl: float = 0.2  # an epoch stops at the first minibatch whose approximate KL exceeds it
    grad_norm_clip: float = 0.5
    lr: float | None = None  # None: 3e-4, or 1e-4 for frameminer_tg (3e-4 was unstable in the paper)
    value_loss_scale: float = 0.5
    entropy_loss_scale: float = 0.0
    reward_scale: float = 0.3
    initial_log_std: float = -1.0
    critic_warmup_updates: int = 2  # updates (of `epochs` epochs each) that train the critic only

    @property
    def samples_per_update(self) -> int:
        return self.num_envs * self.rollout_steps

    @property
    def n_updates(self) -> int:
        return math.ceil(self.total_env_steps / self.samples_per_update)

    def learning_rate(self, policy_type: str = "") -> float:
        if self.lr is not None:
            return self.lr
        return 1e-4 if policy_type == "frameminer_tg" else 3e-4

    def validate(self) -> None:
        for name in ("total_env_steps", "num_envs", "rollout_steps", "epochs", "minibatch_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"ppo.{name} must be >= 1, got {getattr(self, name)}")
        if self.critic_warmup_updates < 0:
            raise ConfigError(f"ppo.critic_warmup_updates must be >= 0, got {self.critic_warmup_updates}")


# LeRobot's names for a run's checkpoint folder and the link to its newest checkpoint, so an fm-il RL run is
# laid out as a lerobot-train run is.
CHECKPOINTS, LAST = CHECKPOINTS_DIR, LAST_CHECKPOINT_LINK


def open_run_dir(out: Path, resume: bool, resume_flag: str) -> Path | None:
    """Create ``out`` for a new run (refusing one that holds a run) or check that a run to resume is there;
    returns ``checkpoints/last`` to resume from, or None for a new run. A run killed before its first
    checkpoint was whole left only hidden half-written folders: resuming it starts it anew (and says so)."""
    last = out / CHECKPOINTS / LAST
    if out.exists() and any(out.iterdir()) and not resume:
        raise FileExistsError(
            f"{out} exists and is not empty: pass {resume_flag} to continue it, or another output dir"
        )
    # Killed after a checkpoint appeared and before `last` moved to it: a visible checkpoint folder is whole
    # (building_checkpoint renames it into place), so `last` goes to the newest.
    whole = sorted(p for p in (out / CHECKPOINTS).glob("[0-9]*") if p.is_dir()) if resume else []
    if resume and not last.exists() and whole:
        link_last(whole[-1])
    if resume and not last.exists():
        leftovers = [p for p in out.rglob("*") if p.is_file()] if out.exists() else []
        if any(not any(part.startswith(".") for part in p.relative_to(out).parts) for p in leftovers):
            raise FileNotFoundError(f"{resume_flag} but {last} does not exist: nothing to resume")
        print(f"{out}: no whole checkpoint yet (killed before the first one?); starting the run anew")
        shutil.rmtree(out, ignore_errors=True)
        resume = False
    out.mkdir(parents=True, exist_ok=True)
    return last if resume else None


def checkpoint_dir(out: Path, env_steps: int) -> Path:
    return out / CHECKPOINTS / f"{env_steps:09d}"


def link_last(ckpt: Path) -> None:
    """Point ``checkpoints/last`` at ``ckpt`` (a relative link, so the run directory can be moved), in one
    rename: a kill leaves it at the old checkpoint or the new one."""
    replace_symlink(ckpt.parent / LAST, ckpt.name)


@contextmanager
def building_checkpoint(out: Path, env_steps: int) -> Iterator[Path]:
    """A hidden folder to write checkpoint ``env_steps`` into; on leaving the block it becomes
    ``checkpoints/<env_steps>`` in one rename and ``last`` points at it. A kill at any moment leaves ``last``
    at a whole checkpoint (what ``--resume`` reads) and at most a hidden half-written folder, rewritten
    next time."""
    ckpt = checkpoint_dir(out, env_steps)
    with building_folder(ckpt, suffix="tmp") as building:
        yield building
    link_last(ckpt)


def link_best(out: Path, best: str, env_steps: int, inner: str) -> None:
    """``out/<best>`` -> ``checkpoints/<env_steps>/<inner>``: the chosen checkpoint's policy folder, no copy. Set
    from the progress record after every checkpoint and on resume, so it can never disagree with it."""
    replace_symlink(out / best, str(Path(CHECKPOINTS) / checkpoint_dir(out, env_steps).name / inner))


def make_vector_env(
    gym_id: str,
    kwargs: dict,
    num_envs: int,
    wrapper: type[gym.Wrapper] | None = None,
    end_on_success: bool = False,
    processes: bool | None = None,
) -> gym.vector.VectorEnv:
    """Auto-resetting vector env for training, one process per env (one: in this process, unless
    ``processes``). Episodes run to their time limit even after success unless ``end_on_success`` (see the
    env). ``SAME_STEP``: the observation returned with a finished episode is the next episode's first, the
    finished one's is in ``info["final_obs"]`` (no step of the vector env is a reset step that ignores the
    action). ``wrapper`` (a class, so it reaches the env processes) wraps each env."""
    from gymnasium.vector import AutoresetMode

    def make_one() -> gym.Env:
        import fm_il.envs  # noqa: F401  (registers the tasks in a fresh env process)

        env = gym.make(gym_id, disable_env_checker=True, end_on_success=end_on_success, **kwargs)
        return wrapper(env) if wrapper is not None else env

    fns = [make_one] * num_envs
    if not (num_envs > 1 if processes is None else processes):
        return gym.vector.SyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)
    return gym.vector.AsyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP, context="forkserver")


def make_env_groups(gym_id: str, kwargs: dict, num_envs: int, groups: int, end_on_success: bool = False
                    ) -> list[gym.vector.VectorEnv]:  # fmt: skip
    """``num_envs`` envs as ``groups`` vector envs of ``num_envs // groups`` each, every env in its own
    process when there is more than one group (the point of groups: one simulates while this process
    computes the other's actions, see ``residual_td3.Segment``)."""
    if groups < 1 or num_envs % groups:
        raise ConfigError(f"{num_envs} envs do not split into {groups} equal groups")
    return [make_vector_env(gym_id, kwargs, num_envs // groups, end_on_success=end_on_success,
                            processes=groups > 1 or None) for _ in range(groups)]  # fmt: skip


def flatten_observations(space: gym.Space, obs: Any, device) -> torch.Tensor:
    """Batched observations (a dict for a Dict space) -> ``(B, D)``, the layout skrl's memory stores."""
    from skrl.utils.spaces.torch import flatten_tensorized_space, tensorize_space

    return flatten_tensorized_space(tensorize_space(space, obs, device=device))


def terminal_observations(
    space: gym.Space, next_flat: torch.Tensor, info: dict[str, Any], device
) -> torch.Tensor:
    """``next_flat`` with the rows of the sub-envs whose episode just ended replaced by that episode's
    last observation (``info["final_obs"]``), for bootstrapping truncated episodes with their own value."""
    mask = info.get("_final_obs")
    if mask is None or not np.any(mask):
        return next_flat
    out = next_flat.clone()
    for i in np.flatnonzero(mask):
        final = info["final_obs"][i]
        single = (
            {k: np.asarray(v)[None] for k, v in final.items()}
            if isinstance(final, dict)
            else np.asarray(final)[None]
        )
        out[i] = flatten_observations(space, single, device)[0]
    return out


def success_flags(info: dict[str, Any], done: np.ndarray) -> np.ndarray:
    """Each sub-env's ``is_success`` this step: an ended episode's from ``final_info``, the others' from
    ``info`` (the vector env's batched infos)."""
    n = len(done)
    now = np.asarray(info.get("is_success", np.zeros(n, dtype=bool)), dtype=bool)
    final = np.asarray(info.get("final_info", {}).get("is_success", np.zeros(n, dtype=bool)), dtype=bool)
    return np.where(done, final, now)


def build_agent(policy, value, obs_space, action_space, ppo: PPOConfig, lr: float, directory: str, device):
    """skrl's PPO with ``ppo``'s settings, value targets normalised (running mean / std), in training mode."""
    from skrl.agents.torch.ppo import PPO, PPO_CFG
    from skrl.memories.torch import RandomMemory
    from skrl.resources.preprocessors.torch import RunningStandardScaler

    scale = ppo.reward_scale
    agent_cfg = PPO_CFG(
        rollouts=ppo.rollout_steps,
        learning_epochs=ppo.epochs,
        mini_batches=max(1, math.ceil(ppo.samples_per_update / ppo.minibatch_size)),
        discount_factor=ppo.gamma,
        gae_lambda=ppo.gae_lambda,
        learning_rate=lr,
        value_preprocessor=RunningStandardScaler,
        value_preprocessor_kwargs={"size": 1, "device": device},
        grad_norm_clip=ppo.grad_norm_clip,
        ratio_clip=ppo.clip,
        value_clip=ppo.value_clip,
        entropy_loss_scale=ppo.entropy_loss_scale,
        value_loss_scale=ppo.value_loss_scale,
        kl_threshold=ppo.max_kl,
        time_limit_bootstrap=True,
        rewards_shaper=lambda rewards, *_: rewards * scale,
        experiment={"directory": directory, "write_interval": 0, "checkpoint_interval": 0},
    )
    memory = RandomMemory(memory_size=ppo.rollout_steps, num_envs=ppo.num_envs, device=device)
    agent = PPO(models={"policy": policy, "value": value}, memory=memory, observation_space=obs_space,
                action_space=action_space, device=device, cfg=agent_cfg)  # fmt: skip
    agent.init()
    agent.enable_training_mode(
        True
    )  # what skrl's trainers do: without it act() computes no values, no updates
    return agent


class Rollouts:
    """Steps the vector env with the agent's sampled actions and feeds the transitions to PPO.
    ``to_env_action`` maps the sampled actions to what the env takes (e.g. a LeRobot postprocessor).
    Finished training episodes are appended to ``episodes`` as (return, succeeded at some step)."""

    def __init__(self, envs: gym.vector.VectorEnv, agent, ppo: PPOConfig, device,
                 to_env_action: Callable[[torch.Tensor], np.ndarray], episodes: list, seed: int):  # fmt: skip
        self.envs, self.agent, self.ppo, self.device = envs, agent, ppo, device
        self.to_env_action = to_env_action
        self.episodes = episodes
        self.space = envs.single_observation_space
        obs, _ = envs.reset(seed=seed)
        self.flat = flatten_observations(self.space, obs, device)
        self.returns = np.zeros(envs.num_envs)
        self.succeeded = np.zeros(envs.num_envs, dtype=bool)  # at any step of the running episode

    def _column(self, x: np.ndarray, dtype: torch.dtype) -> torch.Tensor:
        return torch.as_tensor(x, device=self.device, dtype=dtype).view(-1, 1)

    def collect_and_update(self, on_step: Callable[[int], None] = lambda n: None) -> dict[str, float]:
        """``rollout_steps`` steps of every env into PPO's memory; skrl updates after the last one.
        Returns the update's mean losses and the collection speed / update time."""
        agent, ppo = self.agent, self.ppo
        collect_s = update_s = 0.0
        for step in range(ppo.rollout_steps):
            t0 = time.perf_counter()
            with torch.no_grad():
                actions, _ = agent.act(self.flat, None, timestep=step, timesteps=ppo.rollout_steps)
            next_obs, rewards, terminated, truncated, info = self.envs.step(self.to_env_action(actions))
            next_flat = flatten_observations(self.space, next_obs, self.device)
            self.returns += rewards
            done = np.logical_or(terminated, truncated)
            self.succeeded |= success_flags(info, done)
            for i in np.flatnonzero(done):
                self.episodes.append((float(self.returns[i]), bool(self.succeeded[i])))
                self.returns[i], self.succeeded[i] = 0.0, False
            agent.record_transition(
                observations=self.flat, states=None, actions=actions, rewards=self._column(rewards, torch.float32),
                next_observations=terminal_observations(self.space, next_flat, info, self.device), next_states=None,
                terminated=self._column(terminated, torch.bool), truncated=self._column(truncated, torch.bool),
                infos=info, timestep=step, timesteps=ppo.rollout_steps,
            )  # fmt: skip
            t1 = time.perf_counter()
            agent.post_interaction(timestep=step, timesteps=ppo.rollout_steps)
            collect_s, update_s = collect_s + t1 - t0, update_s + time.perf_counter() - t1
            self.flat = next_flat
            on_step(self.envs.num_envs)
        stats = {k: float(np.mean(v)) for k, v in agent.tracking_data.items() if k.startswith("Loss")}
        agent.tracking_data.clear()
        return stats | {"collect_steps_per_s": ppo.samples_per_update / collect_s, "update_s": update_s}


def ppo_unit(rollouts: Rollouts, progress: dict, freeze_actor: Callable[[bool], None]):
    """``fm_il_apps.rl.loop.run_training``'s unit for PPO: one rollout and its update; the actor is frozen during
    the critic warm-up (the first ``critic_warmup_updates`` updates)."""

    def unit(on_step: Callable[[int], None]) -> tuple[int, dict]:
        freeze_actor(progress["updates"] < rollouts.ppo.critic_warmup_updates)
        stats = rollouts.collect_and_update(on_step)
        progress["updates"] += 1
        return rollouts.ppo.samples_per_update, stats

    return unit


def recent_episodes(episodes: list, n: int = 20) -> dict[str, float | None]:
    """Mean return and success of the last ``n`` finished training episodes."""
    recent = episodes[-n:]
    if not recent:
        return {"train_return_mean": None, "train_success": None}
    return {"train_return_mean": float(np.mean([r for r, _ in recent])),
            "train_success": float(np.mean([s for _, s in recent]))}  # fmt: skip
