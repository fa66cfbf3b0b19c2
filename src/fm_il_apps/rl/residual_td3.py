"""Residual TD3 on a frozen BC policy (``fm-il finetune --algo residual_td3``, the default).

The BC policy runs exactly as it was trained (its chunks, temporal ensembling, EMA weights), frozen; a small
actor learns a bounded correction of its action (``lerobot_policy_fm_il.common.residual``) with TD3 on the
task's sparse success reward (or its dense reward: ``ResidualTD3Config.reward``), from the frozen per-frame features plus the base action. This is ResFiT's
recipe (residual off-policy RL for BC policies, 2025): zero-initialised residual, residual scale 0.1,
fixed Gaussian exploration, LayerNorm critics, n-step returns, a critic-only warm-up, and the BC demos in
the replay with their actions relabelled as residuals (``(demo - base) / scale``), sampled half and half
with online data.

Each env step runs the frozen backbones once, batched over the envs, without gradients; the replay stores
their features, so an update costs MLPs, not PointNets. The updates of a step run in a learner thread while
the envs (in ``num_envs`` processes, ``step_async`` / ``step_wait``) simulate it and the frozen base reads
their observations (``Segment.run``).

Why TD3 is written here and not taken from skrl / SB3: neither replays n-step returns, samples a fixed
fraction of each batch from a second (demo) buffer, or checkpoints its replay for a bit-exact resume; the
update itself is CleanRL's TD3 (clipped double-Q with target smoothing, delayed actor, Polyak targets).

Training runs in segments of ``eval_freq`` env steps. A segment starts every env with a fresh episode
(seeded from the segment's index) and ends by cutting the episodes in flight (a time-limit truncation,
bootstrapped), then evaluates and checkpoints. So everything a resume needs is in the checkpoint (networks,
optimisers, replay, generator), and a resumed run continues bit for bit as the uninterrupted one would.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from fm_il.errors import ConfigError
from fm_il_apps.rl.loop import collection_threads, intra_op_threads
from lerobot_policy_fm_il.common.residual import RESIDUAL_INPUTS, ChunkExecutor

REWARDS = ("sparse", "dense")
ACTOR_LOSSES = ("td3_bc", "crr")
CRR_FILTERS = ("min", "agree", "bounds")


@dataclass
class ResidualTD3Config:
    """ResFiT's settings (``residual_td3.py`` in amazon-science/residual-offpolicy-rl) sized for a 2-core
    CPU (two critics instead of ten, half an update per env step instead of four). The defaults are the
    setting that raised held-out success where others lost it (since session 46; benchmarks/NOTEBOOK.md):
    CRR's actor loss with the "bounds" filter on the dense reward, state-reading critics, a 20 000-update
    critic-only warm-up. Every drawer run of it beat BC on fresh held-out episodes; on the other tasks it
    kept about BC's success, where the earlier defaults (TD3+BC on the sparse reward) lost some on PickObject
    (the README's residual tables)."""

    total_env_steps: int = 200_000  # summed over the envs
    num_envs: int = 2  # env processes
    # The envs stepped as this many vector envs in turn (``Segment``): one simulates while this process
    # computes the other's actions. At most num_envs (fewer envs: one group each), and it must divide it.
    env_groups: int = 2
    actor_mlp: list[int] = field(default_factory=lambda: [256, 256])
    # What the residual actor and the critics read besides the base action (policy.residual_input,
    # ``lerobot_policy_fm_il.common.residual.RESIDUAL_INPUTS``): "features", every frame's frozen features
    # (ResFiT's choice: the base policy's own encoding); "state", the robot state and the goal only (Policy
    # Decorator's residual reads the state): no point-cloud feature to key a correction on the training
    # objects by, and an update costs a tenth (the first layer reads ~100 numbers instead of ~1000).
    actor_input: str = "features"
    # What the critics read besides the base action (and ``critic_state``): None, what the actor reads;
    # "features" beside ``actor_input=state``: critics that see the objects, for an actor that does not (with
    # the state alone the drawer's critics fit the return three times worse and the policy fell to 45 % on the
    # training objects; benchmarks/NOTEBOOK.md, session 38).
    critic_input: str | None = None
    critic_mlp: list[int] = field(default_factory=lambda: [256, 256])
    n_critics: int = 2
    scale: float = 0.1  # the largest correction per normalised action dimension (policy.residual_scale)
    # Gaussian exploration and TD3's target smoothing, in normalised action units (like the scale).
    exploration_std: float = 0.05
    # A second exploration noise, drawn once per episode and env and held for the whole episode (normalised
    # action units; 0: none). Step-wise noise shows the critics what one step's deviation does, but the
    # actor's correction, a smooth function of the state, is nearly the same deviation step after step: a
    # MoveBucket residual of RMS 0.005 lost 8 of 18 successes where step-wise noise of that size lost 1
    # (benchmarks.residual_sensitivity; benchmarks/NOTEBOOK.md, session 44), a drift the velocity actions
    # integrate and no critic fit to step-wise noise can rank. With a held offset the
    # transitions carry consistent deviations and the returns they lead to (colored / episode-level noise).
    exploration_episode_std: float = 0.0
    target_noise: float = 0.05
    target_noise_clip: float = 0.1
    gamma: float = 0.99
    n_step: int = 3
    tau: float = 0.005  # Polyak averaging of the target networks
    batch_size: int = 256
    updates_per_env_step: float = 0.5  # gradient steps per env step (UTD)
    # CRR's actor regresses onto the few residuals its filter passes: a BC-sized step, 1e-4. TD3+BC's actor,
    # which follows the critics' gradient, wants 1e-5: at 1e-4 a PickObject run's corrections took the policy
    # from 70 % to 25 % held-out success within 20 000 env steps (benchmarks/NOTEBOOK.md, session 31); ResFiT
    # uses 1e-6 with 4 actor updates per env step, and 1e-5 at a quarter of one moves it about as far.
    actor_lr: float = 1e-4
    critic_lr: float = 3e-4
    policy_delay: int = 2  # critic updates per actor update
    learning_starts: int = 2_000  # online transitions before the first update
    # Updates of the critics alone before the actor learns: 20 000 (40k env steps at UTD 0.5), until the
    # drawer's critics fit the return (TD loss 50 at 20k updates, 4 at 40k; session 39): CRR's filter on
    # critics that have not fit passes residuals that are their error.
    critic_warmup_updates: int = 20_000
    # TD3+BC's actor loss (Fujimoto & Gu 2021): -alpha * Q / mean|Q| + mean(r^2), r the residual in [-1, 1]:
    # the residual stays small (the BC action) unless the critic consistently prefers another. Without it
    # (None: plain TD3, -Q) the actor follows the critic's action-gradient noise to saturated, bang-bang
    # corrections: mean |r| 0.84 after 20 000 env steps in the run above.
    bc_alpha: float | None = 2.5
    # "td3_bc": the actor ascends the critic's action gradient (TD3), tethered by ``bc_alpha``. "crr": Critic
    # Regularized Regression's binary filter (Wang et al. 2020): the actor regresses onto the residuals in the
    # batch (explored or the demos') that the critics value above its own, min over critics
    # ``Q(s, a) > Q(s, actor(s))``; it never follows the critic's gradient out of the data, where a
    # PickObject run's plain TD3 fell from 70 % to 5 % in 20 000 env steps (benchmarks/NOTEBOOK.md, session 33).
    actor_loss: str = "crr"
    # CRR's filter. "min": the batch residual ``a`` is preferred where min over critics Q(s, a) > min over
    # critics Q(s, actor(s)). "agree": only where every critic prefers it, Q_i(s, a) > Q_i(s, actor(s)) for
    # each i: where the critics disagree, the difference is their error, and regressing onto it moves the
    # policy without improving it (session 33's run changed 10 of 50 held-out outcomes, 4 won, 6 lost).
    # "bounds": only where the critics' lowest value of ``a`` beats their highest of the actor's own,
    # min_i Q_i(s, a) > max_i Q_i(s, actor(s)): a residual preferred by more than the critics' spread (with
    # critics that fit, "min" still passed 31-39 % of residuals explored at noise 0.05 on the drawer; session 39).
    crr_filter: str = "bounds"
    # Whether CRR's targets include the demos' residuals. They are the BC policy's errors on the training
    # objects' demos, so regressing onto them is more BC on those demos (session 33: training-object success
    # 84 -> 90 %, held-out 78 -> 74 %); false: the actor regresses only onto its own explored residuals (the
    # critics still learn from the demos).
    crr_demos: bool = False
    # Whether the rows CRR's filter passes over still carry a loss: regress the actor there onto the target
    # actor's residual (where the critics prefer nothing, the correction stays where it was). CRR's binary
    # filter passes ~1 % of explored residuals, so without it 99 % of a batch carries no gradient and the
    # actor's correction everywhere follows what it fits on the 1 %: a MoveBucket run fell from 80 % to
    # 20 % training-object success in the 20 000 env steps after the critics' warm-up, at a mean squared
    # residual of 0.03 (benchmarks/NOTEBOOK.md, session 43). A trust region around the target actor, as
    # PPO's is around the old policy.
    crr_anchor: bool = False
    buffer_size: int = 200_000  # online transitions kept (the oldest are overwritten)
    # "sparse": 1 at the step that succeeds (the episode ends there), else 0. "dense": the task's staged
    # reward in [0, 1] at every step, and at the success the value of staying there (reward 1 for ever,
    # gamma / (1 - gamma)), so that ending an episode by succeeding never forfeits reward still to come.
    reward: str = "dense"
    # BC demos (a LeRobotDataset root) replayed as residuals; None: the dataset named in the BC checkpoint's
    # train_config.json if it is on disk, else online data only.
    demos: str | None = None
    demo_fraction: float = 0.5  # of every batch, when demos are loaded
    # An asymmetric critic (Pinto et al. 2018): the critics also read the robot state, every frame's pose and
    # the goal in the robot-base frame (``fm_il.frames.base_frame_state``, from the observation's own keys,
    # standardised with the demos' statistics), numbers the frozen PointNet features hold only implicitly.
    # Only training reads them: the actor, and so the saved policy, reads what the BC policy reads.
    critic_state: bool = True
    # A guard on the running policy: when a periodic evaluation on the training objects falls more than this
    # many points of success below the kept checkpoint's (``best/``, chosen on those objects), the actor (and
    # its target and optimiser) go back to that checkpoint's before training goes on; the critics keep what
    # they learned. The first actor updates after the critics' warm-up cost 10 points at 20k env steps on
    # PickObject and on the drawer (benchmarks/NOTEBOOK.md, sessions 33-36), and the held-out episodes, which
    # must never choose anything, cannot be the ones to catch it. None: never roll back.
    rollback_drop: float | None = None

    def validate(self) -> None:
        for name in ("total_env_steps", "num_envs", "n_critics", "n_step", "batch_size", "policy_delay",
                     "buffer_size"):  # fmt: skip
            if getattr(self, name) < 1:
                raise ConfigError(f"td3.{name} must be >= 1, got {getattr(self, name)}")
        if self.env_groups < 1 or self.num_envs % self.groups:
            raise ConfigError(f"td3.env_groups={self.env_groups} must be >= 1 and split td3.num_envs={self.num_envs} "
                              "into equal groups")  # fmt: skip
        if self.n_critics < 2:
            raise ConfigError(f"td3.n_critics must be >= 2 (clipped double Q), got {self.n_critics}")
        if self.exploration_std < 0 or self.exploration_episode_std < 0:
            raise ConfigError("td3.exploration_std and td3.exploration_episode_std must be >= 0")
        for name in ("scale", "updates_per_env_step"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"td3.{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.gamma < 1 or not 0 <= self.demo_fraction < 1 or not 0 < self.tau <= 1:
            raise ConfigError("need 0 < td3.gamma < 1, 0 <= td3.demo_fraction < 1 and 0 < td3.tau <= 1")
        if self.reward not in REWARDS:
            raise ConfigError(f"unknown td3.reward {self.reward!r}; choose one of {list(REWARDS)}")
        if self.actor_loss not in ACTOR_LOSSES:
            raise ConfigError(
                f"unknown td3.actor_loss {self.actor_loss!r}; choose one of {list(ACTOR_LOSSES)}"
            )
        if self.rollback_drop is not None and not 0 <= self.rollback_drop < 100:
            raise ConfigError(
                f"td3.rollback_drop is in points of success, 0 <= it < 100 (or null), got {self.rollback_drop}"
            )
        if self.actor_input not in RESIDUAL_INPUTS:
            raise ConfigError(
                f"unknown td3.actor_input {self.actor_input!r}; choose one of {list(RESIDUAL_INPUTS)}"
            )
        if self.critic_input is not None and self.critic_input not in RESIDUAL_INPUTS:
            raise ConfigError(
                f"unknown td3.critic_input {self.critic_input!r}; choose one of {list(RESIDUAL_INPUTS)} or null"
            )
        if self.critic_layout == "state" and self.actor_input == "features":
            raise ConfigError("td3.critic_input=state cannot serve td3.actor_input=features (the critics' input "
                              "must hold the actor's): use td3.critic_input=features or null")  # fmt: skip
        if self.crr_anchor and self.actor_loss != "crr":
            raise ConfigError("td3.crr_anchor=true anchors CRR's actor loss: it needs td3.actor_loss=crr")
        if self.crr_filter not in CRR_FILTERS:
            raise ConfigError(
                f"unknown td3.crr_filter {self.crr_filter!r}; choose one of {list(CRR_FILTERS)}"
            )

    @property
    def critic_layout(self) -> str:
        """What the replay's observations hold (the critics' input): ``critic_input``, else ``actor_input``."""
        return self.critic_input or self.actor_input

    @property
    def groups(self) -> int:
        """The env groups a run steps: ``env_groups``, at most one per env."""
        return max(1, min(self.env_groups, self.num_envs))

    def rl_reward(self, env_reward: float, success: bool) -> float:
        """The reward TD3 learns from (``reward``) for one step: the env's, and whether it succeeded."""
        if self.reward == "sparse":
            return float(success)
        return float(env_reward) + (self.gamma / (1.0 - self.gamma) if success else 0.0)


# ---- networks -----------------------------------------------------------------------------------------
class Critics(nn.Module):
    """``n`` independent Q-networks ``Q(obs, r)`` with LayerNorm after every hidden layer (the RLPD / ResFiT
    critic: LayerNorm keeps Q bounded when the actor pushes its input where there is no data).
    ``state_dim``: the observation ends with that many critic-only state numbers, standardised with
    ``set_state_normalisation``'s statistics (kept as buffers, so a checkpoint holds them)."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: list[int], n: int, state_dim: int = 0):
        super().__init__()
        self.state_dim = state_dim
        self.register_buffer("state_mean", torch.zeros(state_dim))
        self.register_buffer("state_std", torch.ones(state_dim))
        self.nets = nn.ModuleList(self._net(obs_dim + action_dim, hidden) for _ in range(n))

    def set_state_normalisation(self, states: Tensor) -> None:
        self.state_mean.copy_(states.mean(0))
        self.state_std.copy_(states.std(0).clamp_min(1e-3))

    @staticmethod
    def _net(in_dim: int, hidden: list[int]) -> nn.Sequential:
        layers: list[nn.Module] = [nn.LayerNorm(in_dim)]
        for width in hidden:
            layers += [nn.Linear(in_dim, width), nn.LayerNorm(width), nn.ReLU()]
            in_dim = width
        return nn.Sequential(*layers, nn.Linear(in_dim, 1))

    def _input(self, obs: Tensor, action: Tensor) -> Tensor:
        if self.state_dim:
            k = obs.shape[-1] - self.state_dim
            obs = torch.cat([obs[..., :k], (obs[..., k:] - self.state_mean) / self.state_std], dim=-1)
        return torch.cat([obs, action], dim=-1)

    def forward(self, obs: Tensor, action: Tensor) -> Tensor:
        """``(n, B)`` Q-values."""
        x = self._input(obs, action)
        return torch.stack([net(x).squeeze(-1) for net in self.nets])

    def first(self, obs: Tensor, action: Tensor) -> Tensor:
        """``(B,)`` Q-values of the first critic alone (TD3's actor loss)."""
        return self.nets[0](self._input(obs, action)).squeeze(-1)


# ---- n-step transitions and the replay ----------------------------------------------------------------------
@dataclass
class Transition:
    """An n-step transition: ``ret`` the discounted reward sum, ``discount`` the factor of ``Q(next_obs)``
    in the target (``gamma ** m``, 0 after a success: the episode ended there)."""

    obs: Tensor
    action: Tensor
    ret: float
    discount: float
    next_obs: Tensor


class NStep:
    """Turns one env's steps into n-step transitions: a step's transition is emitted once ``n`` steps
    follow it, or when the episode ends (``terminated``: no bootstrap; truncated: bootstrap from the last
    observation with ``gamma`` to the number of steps left)."""

    def __init__(self, n: int, gamma: float):
        self.n, self.gamma = n, gamma
        self.pending: list[tuple[Tensor, Tensor, float]] = []

    def push(self, obs: Tensor, action: Tensor, reward: float, next_obs: Tensor, terminated: bool,
             ended: bool) -> list[Transition]:  # fmt: skip
        self.pending.append((obs, action, float(reward)))
        if terminated or ended:
            out = [self._emit(i, next_obs, terminated) for i in range(len(self.pending))]
            self.pending.clear()
            return out
        if len(self.pending) == self.n:
            out = [self._emit(0, next_obs, False)]
            self.pending.pop(0)
            return out
        return []

    def _emit(self, i: int, next_obs: Tensor, terminated: bool) -> Transition:
        rewards = [r for _, _, r in self.pending[i:]]
        ret = sum(self.gamma**k * r for k, r in enumerate(rewards))
        discount = 0.0 if terminated else self.gamma ** len(rewards)
        obs, action, _ = self.pending[i]
        return Transition(obs, action, ret, discount, next_obs)


class Replay:
    """Transitions in preallocated tensors, a ring buffer of ``capacity``."""

    FIELDS = ("obs", "action", "ret", "discount", "next_obs")

    def __init__(self, capacity: int, obs_dim: int, action_dim: int):
        self.capacity, self.size, self.cursor = capacity, 0, 0
        self.obs = torch.zeros(capacity, obs_dim)
        self.action = torch.zeros(capacity, action_dim)
        self.ret = torch.zeros(capacity)
        self.discount = torch.zeros(capacity)
        self.next_obs = torch.zeros(capacity, obs_dim)

    def __len__(self) -> int:
        return self.size

    def add(self, transitions: list[Transition]) -> None:
        for t in transitions:
            i = self.cursor
            self.obs[i], self.action[i], self.next_obs[i] = t.obs, t.action, t.next_obs
            self.ret[i], self.discount[i] = t.ret, t.discount
            self.cursor = (i + 1) % self.capacity
            self.size = min(self.size + 1, self.capacity)

    def sample(self, n: int, generator: torch.Generator) -> dict[str, Tensor]:
        idx = torch.randint(self.size, (n,), generator=generator)
        return {name: getattr(self, name)[idx] for name in self.FIELDS}

    def state_dict(self) -> dict:
        n = self.size
        return {"size": n, "cursor": self.cursor, **{k: getattr(self, k)[:n].clone() for k in self.FIELDS}}

    def load_state_dict(self, state: dict) -> None:
        self.size, self.cursor = state["size"], state["cursor"]
        for k in self.FIELDS:
            getattr(self, k)[: self.size] = state[k]


def concat_batches(a: dict[str, Tensor], b: dict[str, Tensor]) -> dict[str, Tensor]:
    return {k: torch.cat([a[k], b[k]]) for k in a}


# ---- the frozen base -----------------------------------------------------------------------------------
class FrozenBase:
    """The BC policy as it executes, one ``ChunkExecutor`` per env: observations -> (residual observation
    ``(B, O)``, base action ``(B, A)``), the backbones run once per call for the whole batch.
    ``critic_state``: env observations -> the critic-only state appended to the residual observation
    (``ResidualTD3Config.critic_state``), or None."""

    def __init__(self, policy, to_batch: Callable[[dict[str, Tensor]], dict[str, Tensor]], n_envs: int,
                 critic_state: Callable[[dict[str, Tensor]], Tensor] | None = None,
                 layout: str | None = None):  # fmt: skip
        """``layout``: the residual observation's (``ResidualTD3Config.critic_layout``; default the actor's)."""
        self.policy, self.to_batch, self.critic_state, self.layout = policy, to_batch, critic_state, layout
        self.executors = [policy.new_executor() for _ in range(n_envs)]

    def reset(self, rows) -> None:
        for i in rows:
            self.executors[i].reset()

    @torch.no_grad()
    def observe(self, obs: dict[str, Tensor], rows: list[int] | None = None) -> tuple[Tensor, Tensor]:
        """``rows``: which executors the batch's rows belong to (default: all, in order)."""
        rows = list(range(len(self.executors))) if rows is None else rows
        features = self.policy.encoder(self.to_batch(obs))
        chunk = self.policy.chunk_from_features(features)
        base = torch.cat([self.executors[e].next(lambda k=k: chunk[k : k + 1]) for k, e in enumerate(rows)])
        r_obs = self.policy.residual_observation(features, base, self.layout)
        if self.critic_state is not None:
            r_obs = torch.cat([r_obs, self.critic_state(obs).to(r_obs)], dim=-1)
        return r_obs, base


# ---- demos relabelled as residuals --------------------------------------------------------------------------
def relabel_demos(base_policy, preprocessor, episodes: list[dict[str, Tensor]], cfg: ResidualTD3Config,
                  critic_state: Callable[[dict[str, Tensor]], Tensor] | None = None) -> list[Transition]:  # fmt: skip
    """Each demo episode (LeRobot batch keys, frames in order, ``action`` in env units, ``next.reward`` and
    ``next.success``) through the frozen base as it would execute it: residual label
    ``clip((demo action - base action) / scale, -1, 1)`` in the normalised action space, reward
    ``cfg.rl_reward``, the episode's last step a success (terminal) or a time-limit end (bootstrapped).
    ``critic_state``: the episode's batch (LeRobot keys) -> the critic-only state, appended as
    ``FrozenBase`` appends it online."""
    scale = cfg.scale
    transitions: list[Transition] = []
    executor: ChunkExecutor = base_policy.new_executor()
    for ep in episodes:
        executor.reset()
        batch = preprocessor({k: v for k, v in ep.items() if not k.startswith("next.")})
        with torch.no_grad():
            features = base_policy.encoder(batch)
            chunks = base_policy.chunk_from_features(features)
        n = len(chunks)
        bases = torch.cat([executor.next(lambda t=t, c=chunks: c[t : t + 1]) for t in range(n)])
        obs = base_policy.residual_observation(features, bases, cfg.critic_layout)
        if critic_state is not None:
            obs = torch.cat([obs, critic_state(ep).to(obs)], dim=-1)
        labels = ((batch["action"] - bases) / scale).clamp(-1.0, 1.0)
        success = ep["next.success"].reshape(-1).bool()
        env_reward = ep["next.reward"].reshape(-1) if "next.reward" in ep else torch.zeros(n)
        acc = NStep(cfg.n_step, cfg.gamma)
        for t in range(n):
            last = t == n - 1
            # The step after the last frame is not in the dataset: a success ends the episode (no
            # bootstrap needed); otherwise the last frame's own observation stands in for it.
            nxt = obs[t] if last else obs[t + 1]
            reward = cfg.rl_reward(float(env_reward[t]), bool(success[t]))
            transitions += acc.push(obs[t], labels[t], reward, nxt, bool(success[t]) and last, last)
    return transitions


# ---- the algorithm -----------------------------------------------------------------------------------------
class ResidualTD3:
    """TD3 (CleanRL's update) for the residual actor of a frozen policy."""

    def __init__(self, actor: nn.Module, obs_dim: int, action_dim: int, cfg: ResidualTD3Config, seed: int,
                 device: torch.device | str = "cpu", state_dim: int = 0,
                 actor_index: Tensor | None = None):  # fmt: skip
        """``obs_dim``: the replay's residual observations (``cfg.critic_layout``); ``state_dim``: the
        critic-only numbers they carry after it (``ResidualTD3Config.critic_state``); ``actor_index``: where
        the actor's input sits in them (None: their first ``obs_dim`` numbers are all of it)."""
        self.actor, self.cfg, self.device, self.obs_dim = actor, cfg, torch.device(device), obs_dim
        self.actor_index = None if actor_index is None else actor_index.to(self.device)
        torch.manual_seed(seed)  # the critics' initialisation
        self.critics = Critics(obs_dim + state_dim, action_dim, list(cfg.critic_mlp), cfg.n_critics,
                               state_dim).to(self.device)  # fmt: skip
        self.actor_target = copy.deepcopy(actor).requires_grad_(False)
        self.critics_target = copy.deepcopy(self.critics).requires_grad_(False)
        self.actor_opt = torch.optim.Adam(actor.parameters(), lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critics.parameters(), lr=cfg.critic_lr)
        self.generator = torch.Generator().manual_seed(seed)  # exploration, smoothing noise and sampling
        self.updates = 0

    def noise(self, shape: torch.Size, std: float) -> Tensor:
        """Gaussian noise in residual units (``std`` is in normalised action units), drawn on the CPU from
        the run's own generator (the same numbers on every device), then moved to the networks' device."""
        return (torch.randn(shape, generator=self.generator) * (std / self.cfg.scale)).to(self.device)

    def act(self, obs: Tensor, target: bool = False) -> Tensor:
        """The residual for replay observations (the actor reads ``actor_index`` of them, or their first
        ``obs_dim`` numbers)."""
        x = obs[..., : self.obs_dim] if self.actor_index is None else obs[..., self.actor_index]
        return (self.actor_target if target else self.actor)(x)

    @torch.no_grad()
    def explore(self, obs: Tensor, offset: Tensor | None = None) -> Tensor:
        """The actor's residual plus step-wise noise and ``offset`` (the episodes' held noise, residual units)."""
        r = self.act(obs)
        r = r + self.noise(r.shape, self.cfg.exploration_std)
        return (r if offset is None else r + offset).clamp(-1.0, 1.0)

    def episode_offsets(self, n: int, action_dim: int) -> Tensor | None:
        """``n`` episodes' held exploration noise (``exploration_episode_std``), or None when it is off."""
        std = self.cfg.exploration_episode_std
        return self.noise(torch.Size((n, action_dim)), std) if std > 0 else None

    def update(self, batch: dict[str, Tensor]) -> dict[str, float]:
        batch = {k: v.to(self.device) for k, v in batch.items()}
        cfg, obs, action = self.cfg, batch["obs"], batch["action"]
        with torch.no_grad():
            clip = cfg.target_noise_clip / cfg.scale
            smoothing = self.noise(action.shape, cfg.target_noise).clamp(-clip, clip)
            next_action = (self.act(batch["next_obs"], target=True) + smoothing).clamp(-1.0, 1.0)
            q_next = self.critics_target(batch["next_obs"], next_action).min(dim=0).values
            target = batch["ret"] + batch["discount"] * q_next
        q = self.critics(obs, action)
        critic_loss = F.mse_loss(q, target.expand_as(q), reduction="none").mean(1).sum()
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()
        stats = {"critic_loss": float(critic_loss.detach()), "q_mean": float(q.detach().mean())}
        self.updates += 1
        if self.updates > cfg.critic_warmup_updates and self.updates % cfg.policy_delay == 0:
            residual = self.act(obs)
            if cfg.actor_loss == "crr":
                actor_loss = self.crr_loss(obs, action, residual, stats, batch.get("demo"))
            # TD3's losses read the first critic only (the others add compute and no signal of their own).
            elif cfg.bc_alpha is None:
                q = self.critics.first(obs, residual)
                actor_loss = -q.mean()
            else:
                q = self.critics.first(obs, residual)
                lam = cfg.bc_alpha / q.abs().mean().detach().clamp_min(1e-6)
                actor_loss = -lam * q.mean() + residual.pow(2).mean()
                stats["residual_sq"] = float(residual.detach().pow(2).mean())
            self.actor_opt.zero_grad()
            actor_loss.backward()
            self.actor_opt.step()
            stats["actor_loss"] = float(actor_loss.detach())
        # The targets follow at TD3's delayed cadence during the critics' warm-up too (CleanRL moves them only
        # with the actor): with frozen target critics the warm-up fits Q to the n-step return plus the
        # untrained targets' values (the drawer: mean Q 3 against returns of ~100, TD loss 204 after 9 000
        # updates), and the actor then starts on critics that cannot rank its residuals. While the actor
        # does not learn, it equals its target and the lerp leaves the target as it is.
        if self.updates % cfg.policy_delay == 0:
            with torch.no_grad():
                for net, target_net in ((self.actor, self.actor_target), (self.critics, self.critics_target)):
                    torch._foreach_lerp_(list(target_net.parameters()), list(net.parameters()), cfg.tau)
        return stats

    def crr_loss(self, obs: Tensor, action: Tensor, residual: Tensor, stats: dict,
                 demo: Tensor | None = None) -> Tensor:  # fmt: skip
        """Squared distance to the batch's residuals that the critics prefer to the actor's own (CRR, binary
        filter: ``crr_filter``), averaged over the whole batch, so the actor moves only toward actions it has
        data for; with ``crr_anchor``, on the other rows the distance to the target actor's residual.
        ``demo``: 1 where a row is a demo's (none is a target unless ``crr_demos``)."""
        with torch.no_grad():
            q_data, q_actor = self.critics(obs, action), self.critics(obs, residual)
            if self.cfg.crr_filter == "agree":
                better = (q_data > q_actor).all(0).float()
            elif self.cfg.crr_filter == "bounds":
                better = (q_data.min(0).values > q_actor.max(0).values).float()
            else:
                better = (q_data.min(0).values > q_actor.min(0).values).float()
            if demo is not None:
                is_demo = demo.reshape(-1).bool()
                for name, rows in (("crr_better_demo", is_demo), ("crr_better_online", ~is_demo)):
                    if rows.any():
                        stats[name] = float(better[rows].mean())
                if not self.cfg.crr_demos:
                    better = better * (~is_demo).float()
        stats["crr_better"] = float(better.mean())
        stats["residual_sq"] = float(residual.detach().pow(2).mean())
        loss = better * (residual - action).pow(2).sum(-1)
        if self.cfg.crr_anchor:
            with torch.no_grad():
                anchor = self.act(obs, target=True)
            loss = loss + (1.0 - better) * (residual - anchor).pow(2).sum(-1)
        return loss.mean()

    def state_dict(self) -> dict:
        return {"actor": self.actor.state_dict(),
                "critics": self.critics.state_dict(), "critics_target": self.critics_target.state_dict(),
                "actor_target": self.actor_target.state_dict(), "actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict(), "generator": self.generator.get_state(),
                "updates": self.updates}  # fmt: skip

    def load_state_dict(self, state: dict) -> None:
        self.critics.load_state_dict(state["critics"])
        self.critics_target.load_state_dict(state["critics_target"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.generator.set_state(state["generator"])
        self.updates = state["updates"]

    def restore_actor(self, state: dict) -> None:
        """The actor, its target and its optimiser as ``state`` (an earlier ``state_dict()``) holds them; the
        critics, the noise generator and the update count stay as they are (``rollback_drop``)."""
        if "actor" not in state:
            raise ConfigError("this checkpoint's training state predates td3.rollback_drop (it holds no actor); "
                              "start the run again without --resume, or with --td3.rollback_drop=null")  # fmt: skip
        self.actor.load_state_dict(state["actor"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.actor_opt.load_state_dict(state["actor_opt"])


# ---- collection ---------------------------------------------------------------------------------------------
def _rows(d: dict, rows: np.ndarray) -> dict:
    return {k: torch.as_tensor(np.asarray(v)[rows]) for k, v in d.items()}


class Segment:
    """One segment of training: ``steps`` vector-env steps from fresh episodes, the residual exploring,
    transitions into ``replay``, ``updates_per_env_step`` updates per env step once the replay is large
    enough. Finished episodes are appended to ``episodes`` as (return, success).

    ``groups``: the envs as one or more vector envs (``ppo.make_env_groups``), stepped in turn, each while
    this process works on the others: Sample Factory's double-buffered sampling. With one group this process
    waits for the simulation before it can compute the next action; with two, the frozen base's forward pass
    for one group runs while the other's processes simulate (with the shipped policies in the loop, 2 envs on 2
    cores: 8-24 % more env steps/s than one group, e.g. the door 48 -> 60, PickObject 83 -> 93;
    ``benchmarks.bench_finetune --speeds``, benchmarks/NOTEBOOK.md, session 38). Updates
    run in a learner thread while a group simulates and its observations go through the base (``run``). A group's envs are rows ``offset .. offset + n`` of the frozen base's
    executors, and its episodes are seeded as one vector env of all of them would seed them."""

    def __init__(self, groups: list[gym.vector.VectorEnv], base: FrozenBase, algo: ResidualTD3, replay: Replay,
                 demos: Replay | None, to_env_action: Callable[[Tensor], np.ndarray], episodes: list):  # fmt: skip
        self.groups = groups
        self.base, self.algo, self.replay, self.demos = base, algo, replay, demos
        self.to_env_action, self.episodes = to_env_action, episodes
        self.num_envs = sum(g.num_envs for g in self.groups)
        self.update_credit = 0.0

    def sample(self) -> dict[str, Tensor]:
        cfg, g = self.algo.cfg, self.algo.generator
        if self.demos is None or len(self.demos) == 0:
            return self.replay.sample(cfg.batch_size, g)
        n_demo = round(cfg.batch_size * cfg.demo_fraction)
        online, demos = self.replay.sample(cfg.batch_size - n_demo, g), self.demos.sample(n_demo, g)
        online["demo"], demos["demo"] = torch.zeros(cfg.batch_size - n_demo), torch.ones(n_demo)
        return concat_batches(online, demos)

    def _updates(self, n_env_steps: int) -> list[dict[str, float]]:
        cfg = self.algo.cfg
        if len(self.replay) < cfg.learning_starts:
            return []
        self.update_credit += n_env_steps * cfg.updates_per_env_step
        stats = []
        while self.update_credit >= 1.0:
            self.update_credit -= 1.0
            stats.append(self.algo.update(self.sample()))
        return stats

    def run(self, steps: int, seed: int, on_step: Callable[[int], None] = lambda n: None) -> dict:
        # One learner thread: a group's updates run in it while this thread waits for the group's envs and
        # runs their observations through the frozen base (torch releases the GIL inside its ops), so the
        # updates take the time the collection leaves instead of adding to it. Neither touches what the
        # other reads: the base is frozen and reads no RL network; the updates read the replay and the
        # generator, which this thread touches only after it has waited for them (``_receive``). So the
        # numbers are those of running the two one after the other, bit for bit (resume tests).
        with intra_op_threads(collection_threads(self.num_envs)), ThreadPoolExecutor(1) as learner:
            return self._run(steps, seed, on_step, learner)

    def _send(self, group: _Group) -> None:
        """The group's next actions (the residual exploring), to its env processes."""
        group.residual = self.algo.explore(group.r_obs, group.offset)
        action = self.to_env_action(self.base.policy.corrected(group.base_action, group.residual))
        if hasattr(group.envs, "step_async"):
            group.envs.step_async(action)
        else:  # a SyncVectorEnv steps when it is waited for
            group.pending = action

    def _run(
        self, steps: int, seed: int, on_step: Callable[[int], None], learner: ThreadPoolExecutor
    ) -> dict:
        self.update_credit = 0.0  # a segment owes no fraction of an update to the last (a resume starts here)
        groups, offset = [], 0
        for envs in self.groups:
            rows = list(range(offset, offset + envs.num_envs))
            obs, _ = envs.reset(seed=seed + offset)
            self.base.reset(rows)
            r_obs, base_action = self.base.observe(_rows(obs, np.arange(envs.num_envs)), rows=rows)
            offsets = self.algo.episode_offsets(envs.num_envs, base_action.shape[-1])
            groups.append(_Group(envs, rows, r_obs, base_action, self.algo.cfg, offsets))
            offset += envs.num_envs
        for group in groups:
            self._send(group)
        stats: list[dict[str, float]] = []
        for step in range(steps):
            for group in groups:
                updating = learner.submit(self._updates, len(group.rows))  # while the group simulates
                stats += self._receive(group, last_step=step == steps - 1, updating=updating)
                if step < steps - 1:
                    self._send(group)
                on_step(len(group.rows))
        keys = sorted({k for s in stats for k in s})
        return {k: float(np.mean([s[k] for s in stats if k in s])) for k in keys} | {"updates": len(stats)}

    def _receive(self, group: _Group, last_step: bool, updating: Future) -> list[dict[str, float]]:
        """The group's step results into the replay, once ``updating`` (the learner's updates of this step,
        its result returned) is done; its next observations through the frozen base before that."""
        base, cfg, envs, rows = self.base, self.algo.cfg, group.envs, group.rows
        if group.pending is not None:
            next_obs, env_reward, terminated, truncated, info = envs.step(group.pending)
            group.pending = None
        else:
            next_obs, env_reward, terminated, truncated, info = envs.step_wait()
        n = envs.num_envs
        success = terminated  # the training envs end an episode at its success and only then
        last = truncated | last_step  # the segment's end cuts the episodes in flight
        ended = terminated | last
        # Bootstrap observation of the episodes cut short: their own last observation, through their
        # executors before those are reset.
        cut = np.flatnonzero(last & ~terminated)
        final = dict.fromkeys(range(n))
        if len(cut):
            finals = info.get("final_obs")
            cut_obs = {k: torch.stack([torch.as_tensor(np.asarray(
                finals[i][k] if truncated[i] else next_obs[k][i])) for i in cut]) for k in next_obs}  # fmt: skip
            cut_r_obs, _ = base.observe(cut_obs, rows=[rows[i] for i in cut])
            final.update({int(i): cut_r_obs[k] for k, i in enumerate(cut)})
        base.reset([rows[i] for i in np.flatnonzero(ended)])
        next_r_obs, next_base = base.observe(_rows(next_obs, np.arange(n)), rows=rows)
        stats = updating.result()  # the replay is the learner's until its updates are done
        for i in range(n):
            nxt = final[i] if final[i] is not None else next_r_obs[i]
            reward = cfg.rl_reward(float(env_reward[i]), bool(success[i]))
            self.replay.add(group.acc[i].push(group.r_obs[i], group.residual[i], reward, nxt,
                                              bool(terminated[i]), bool(ended[i])))  # fmt: skip
            group.returns[i] += reward
            if ended[i] and (terminated[i] or truncated[i]):
                self.episodes.append((float(group.returns[i]), bool(success[i])))
                group.returns[i] = 0.0
        if group.offset is not None and (new_episodes := np.flatnonzero(ended)).size:
            # drawn after the learner's updates are joined, so the generator's draws keep one order
            group.offset[new_episodes] = self.algo.episode_offsets(new_episodes.size, group.offset.shape[-1])
        group.r_obs, group.base_action = next_r_obs, next_base
        return stats


class _Group:
    """One env group's state inside a segment: its rows of the frozen base, the observation and base action
    its next actions are chosen from, the residual it last sent, its n-step accumulators and returns."""

    def __init__(self, envs: gym.vector.VectorEnv, rows: list[int], r_obs: Tensor, base_action: Tensor,
                 cfg: ResidualTD3Config, offset: Tensor | None = None):  # fmt: skip
        self.envs, self.rows, self.r_obs, self.base_action = envs, rows, r_obs, base_action
        self.residual: Tensor | None = None
        self.offset = offset  # each episode's held exploration noise (residual units), or None
        self.pending: np.ndarray | None = None  # a SyncVectorEnv's action, stepped when waited for
        self.acc = [NStep(cfg.n_step, cfg.gamma) for _ in rows]
        self.returns = np.zeros(len(rows))
