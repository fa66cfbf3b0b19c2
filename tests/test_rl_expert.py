"""State-based RL experts: the privileged state, ``fm-il expert train / install``, and generation with them."""

import json

import draccus
import gymnasium as gym
import numpy as np
import pytest
import torch

from fm_il import se3
from fm_il.errors import ConfigError
from fm_il.experts.state_policy import StatePolicy
from fm_il.tasks import TASKS, task_spec
from fm_il_apps.rl import expert as rl_expert


@pytest.mark.parametrize("task", sorted(TASKS))
def test_privileged_state_follows_the_declared_layout_without_cameras(task):
    spec = task_spec(task)
    env = gym.make(spec.gym_id, observation="state", render_mode=None)
    u = env.unwrapped
    u.capture_point_cloud = lambda: pytest.fail("observation=state must not capture a point cloud")
    obs, _ = env.reset(seed=3)
    obs, *_ = env.step(env.action_space.sample() * 0.3)
    assert env.observation_space.shape == obs.shape == (spec.privileged_dim,) and obs.dtype == np.float32
    assert np.all(np.isfinite(obs))
    np.testing.assert_allclose(obs[: spec.state_dim], u.robot_state(), rtol=1e-5, atol=1e-6)
    # The first non-world, non-base frame's block: its pose in the base frame (position, x axis, y axis).
    poses = u.frame_poses()
    frame = next(f for f in spec.frames if f not in ("world", "base"))
    rel = se3.invert(se3.pose_to_matrix(poses["base"])) @ se3.pose_to_matrix(poses[frame])
    block = obs[spec.state_dim : spec.state_dim + 9]
    np.testing.assert_allclose(block, np.concatenate([rel[:3, 3], rel[:3, 0], rel[:3, 1]]), atol=1e-5)
    env.close()


def test_unknown_observation_is_refused():
    with pytest.raises(ValueError, match="unknown observation 'pixels'"):
        gym.make("fm_il/PickObject-v0", observation="pixels")


def test_behaviour_cloning_fits_a_linear_expert():
    g = torch.Generator().manual_seed(0)
    states = torch.randn(2048, 5, generator=g) * 3 + 1
    weights = torch.randn(5, 2, generator=g) * 0.1
    actions = states @ weights
    policy = StatePolicy(5, 2, hidden=[64])
    before = torch.nn.functional.mse_loss(policy(states), actions).item()
    rl_expert.behaviour_clone(policy, states, actions, epochs=30, lr=3e-3)
    assert torch.allclose(policy.state_mean, states.mean(0)) and torch.allclose(
        policy.state_std, states.std(0)
    )
    assert torch.nn.functional.mse_loss(policy(states), actions).item() < 0.05 * before


def train_args(out, **kw):
    """The config `fm-il expert train --task=PickObject-v0 --output_dir=OUT ...` parses into (draccus)."""
    argv = ["--task=PickObject-v0", f"--output_dir={out}", "--demos=3", "--bc_epochs=2", "--ppo.total_env_steps=80",
            "--ppo.num_envs=1", "--ppo.rollout_steps=40", "--eval_freq=40", "--eval_episodes=1"]  # fmt: skip
    argv += [f"--{k}={v}" for k, v in kw.items()]
    return draccus.parse(rl_expert.ExpertTrainConfig, args=argv)


def test_expert_trains_resumes_installs_and_generates(tmp_path, monkeypatch):
    out = tmp_path / "run"
    progress = rl_expert.train(train_args(out))
    assert [p["env_steps"] for p in progress["curve"]] == [0, 40, 80]
    assert progress["scripted_demos"]["kept"] >= 1 and np.isfinite(progress["bc_loss"])
    assert all(np.isfinite(v) for v in progress["curve"][-1]["update"].values())
    assert (out / "best" / "config.json").exists() and (
        out / "checkpoints" / "last"
    ).resolve().name == "000000080"
    with pytest.raises(FileExistsError, match="--resume"):
        rl_expert.train(train_args(out))
    progress = rl_expert.train(train_args(out, **{"ppo.total_env_steps": 120, "resume": "true"}))
    assert [p["env_steps"] for p in progress["curve"]] == [0, 40, 80, 120]

    from fm_il.experts import default_expert, make_expert, rl
    from fm_il.generate import generate_dataset

    monkeypatch.setattr(rl, "WEIGHTS", tmp_path / "shipped")
    assert default_expert("PickObject-v0") == "scripted"  # nothing shipped
    dest = rl_expert.install("PickObject-v0", out, episodes=1)
    comparison = json.loads((dest / "comparison.json").read_text())
    assert comparison["run"] == str(out)
    assert (
        "# fm-il RL expert for PickObject-v0" in (dest / "README.md").read_text()
    )  # install's card, not the mixin's
    assert default_expert("PickObject-v0") == (
        "rl" if comparison["rl"]["success_rate"] >= comparison["scripted"]["success_rate"] else "scripted"
    )
    env = gym.make("fm_il/PickObject-v0", render_mode=None)
    env.reset(seed=0)
    expert = make_expert("PickObject-v0", "rl", env.unwrapped)
    action = expert.act()
    assert action.shape == (4,) and np.all(np.abs(action) <= 1.0)
    with pytest.raises(ValueError, match="unknown expert"):
        make_expert("PickObject-v0", "oracle", env.unwrapped)
    # Generation through the RL expert's path: its act() replaced by the scripted expert's (which succeeds)
    # so the episode is kept; the dataset records who demonstrated and refuses to resume with another.
    from fm_il.experts import EXPERTS
    from fm_il.generate import PROGRESS_FILE

    def scripted_act(self):
        if not hasattr(self, "_stand_in"):
            self._stand_in = EXPERTS["PickObject-v0"](self.env)
        return self._stand_in.act()

    monkeypatch.setattr(rl.RLExpert, "act", scripted_act)
    monkeypatch.setattr(
        rl.RLExpert, "reset", lambda self: hasattr(self, "_stand_in") and self._stand_in.reset()
    )
    root = tmp_path / "ds"
    res = generate_dataset("PickObject-v0", root, n_episodes=1, expert="rl", progress=False)
    assert res.episodes == 1
    assert json.loads((root / "meta" / PROGRESS_FILE).read_text())["expert"] == "rl"
    with pytest.raises(ConfigError, match="expert='rl'"):
        generate_dataset("PickObject-v0", root, n_episodes=2, expert="scripted", resume=True, progress=False)


def test_a_residual_expert_starts_as_the_scripted_expert_and_learns_corrections(tmp_path):
    """--start residual: with its correction at zero the expert acts exactly as the scripted one (same
    episodes, same returns), in training rollouts and as RLExpert at generation; a non-zero correction
    changes that (so the comparison can fail)."""
    from fm_il.experts import EXPERTS, rl

    spec = task_spec("PickObject-v0")
    policy = StatePolicy(
        spec.privileged_dim + spec.action_dim, spec.action_dim, [32], task=spec.name, residual=True
    )
    scripted = rl_expert.run_episodes(spec.name, None, "train", 2, seed=5)
    as_rl = rl_expert.run_episodes(
        spec.name, rl_expert.policy_actor(policy), "train", 2, seed=5, residual=True
    )
    assert as_rl == scripted

    policy.save_pretrained(tmp_path / "expert")
    env = gym.make(spec.gym_id, render_mode=None, observation="state", disable_env_checker=True)
    ours, theirs = rl.RLExpert(env.unwrapped, weights=tmp_path / "expert"), EXPERTS[spec.name](env.unwrapped)
    env.reset(seed=9)
    ours.reset(), theirs.reset()
    for _ in range(30):
        a, b = ours.act(), theirs.act()
        np.testing.assert_allclose(a, np.clip(b, -1, 1), atol=1e-6)
        env.step(b)
    with torch.no_grad():
        policy.net[-1].bias.fill_(0.3)
    moved = rl_expert.run_episodes(
        spec.name, rl_expert.policy_actor(policy), "train", 2, seed=5, residual=True
    )
    assert moved["mean_return"] != scripted["mean_return"]

    progress = rl_expert.train(train_args(tmp_path / "run", start="residual"))
    assert progress["start"] == "residual" and progress["bc_loss"] is None
    start = progress["curve"][0]["eval"]["train"]
    assert start == rl_expert.run_episodes(
        spec.name, None, "train", 1, rl_expert.EVAL_SEED
    )  # it starts as the script
    # best/ is a learned checkpoint, never the start (which is the scripted expert itself).
    assert progress["best"]["env_steps"] > 0
    assert StatePolicy.from_pretrained(tmp_path / "run" / "best").residual


class PointToGoal(gym.Env):
    """A 1-D point that moves by its action toward a goal it observes: a task PPO must learn in seconds."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.goal, self.t = self.np_random.uniform(-1, 1, 2).tolist() + [0]
        return np.array([self.x, self.goal], dtype=np.float32), {}

    def step(self, action):
        self.x = float(np.clip(self.x + 0.1 * float(np.clip(action[0], -1, 1)), -2, 2))
        self.t += 1
        reward = -abs(self.x - self.goal)
        obs = np.array([self.x, self.goal], dtype=np.float32)
        return obs, reward, False, self.t >= 30, {"is_success": abs(self.x - self.goal) < 0.05}


def test_the_ppo_loop_learns_a_toy_task(tmp_path):
    """fm_il_apps.rl.ppo's loop around skrl's PPO (the pieces written here: vector-env stepping, terminal
    observations for the time-limit bootstrap, episode bookkeeping) improves a random policy's return."""
    from gymnasium.vector import AutoresetMode

    from fm_il.experts.state_policy import StateActor, StateCritic
    from fm_il_apps.rl.ppo import PPOConfig, Rollouts, build_agent

    torch.manual_seed(0)
    envs = gym.vector.SyncVectorEnv([PointToGoal] * 2, autoreset_mode=AutoresetMode.SAME_STEP)
    ppo = PPOConfig(total_env_steps=12_000, rollout_steps=300, minibatch_size=150, epochs=4, critic_warmup_updates=1,
                    reward_scale=1.0, gamma=0.9, initial_log_std=-0.5)  # fmt: skip
    policy = StatePolicy(2, 1, hidden=[32])
    actor = StateActor(
        policy, envs.single_observation_space, envs.single_action_space, "cpu", ppo.initial_log_std
    )
    critic = StateCritic(policy, envs.single_observation_space, envs.single_action_space, "cpu", [32])
    agent = build_agent(
        actor,
        critic,
        envs.single_observation_space,
        envs.single_action_space,
        ppo,
        3e-3,
        str(tmp_path),
        "cpu",
    )
    episodes: list = []
    rollouts = Rollouts(envs, agent, ppo, "cpu", lambda a: a.numpy(), episodes, seed=0)
    first = None
    for update in range(ppo.n_updates):
        actor.frozen = update < ppo.critic_warmup_updates
        stats = rollouts.collect_and_update()
        first = first if first is not None else np.mean([r for r, _ in episodes])
        assert all(np.isfinite(v) for v in stats.values())
    last = np.mean([r for r, _ in episodes[-20:]])
    assert len(episodes) == ppo.n_updates * ppo.samples_per_update // 30
    assert last > first + 0.5 * abs(first), (first, last)  # the mean distance to the goal at least halves


@pytest.mark.parametrize("task", sorted(TASKS))
def test_a_shipped_expert_acts_and_its_comparison_decides_the_default(task):
    """The experts in the package (fm-il expert install): they load with the package, act within the action
    bounds, and the default expert is the RL one exactly where its recorded comparison allows it."""
    from fm_il.experts import default_expert, make_expert
    from fm_il.experts.rl import shipped_expert

    shipped = shipped_expert(task)
    if shipped is None:
        assert default_expert(task) == "scripted"
        return
    comparison = json.loads((shipped / "comparison.json").read_text())
    assert comparison["split"] == "train" and comparison["rl"]["episodes"] == comparison["episodes"]
    better = comparison["rl"]["success_rate"] >= comparison["scripted"]["success_rate"]
    assert default_expert(task) == ("rl" if better else "scripted")
    # its card is install's, from the same files, and says whether it is the default
    from fm_il_apps.rl.expert import expert_card

    card = (shipped / "README.md").read_text()
    assert card == expert_card(json.loads((shipped / "config.json").read_text()), comparison)
    assert ("is the task's default expert" in card) == better and "More Information Needed" not in card
    env = gym.make(task_spec(task).gym_id, observation="state", render_mode=None)
    env.reset(seed=0)
    expert = make_expert(task, "rl", env.unwrapped)
    expert.reset()
    for _ in range(3):
        action = expert.act()
        assert action.shape == env.action_space.shape and np.all(np.abs(action) <= 1.0)
        env.step(action)
    env.close()


@pytest.mark.parametrize(
    ("args", "expected"),
    [(["--task=Nope-v0"], "unknown or missing --task 'Nope-v0'; choose one of"),
     (["--task=PickObject-v0", "--start=scratch"], "unknown --start 'scratch'; choose one of"),
     (["--task=PickObject-v0", "--ppo.num_envs=0"], "ppo.num_envs must be >= 1, got 0")],
)  # fmt: skip
def test_expert_train_takes_draccus_flags_and_ends_bad_ones_in_one_line(tmp_path, capsys, args, expected):
    """`fm-il expert train` parses its flags as `fm-il finetune` does (one config system) and a bad value
    is one line naming it, before anything is written."""
    from fm_il_apps.cli import main

    assert main(["expert", "train", f"--output_dir={tmp_path / 'run'}", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fm-il expert train: error: ") and expected in err and "Traceback" not in err
    assert err.count("\n") == 1 and not (tmp_path / "run").exists()
