"""State-based RL experts: the privileged state, ``fm-il expert train / install``, and generation with them."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from fm_il import se3
from fm_il.rl import expert as rl_expert
from fm_il.rl.state_policy import StatePolicy
from fm_il.tasks import TASKS, task_spec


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
    parser = __import__("argparse").ArgumentParser()
    rl_expert.add_arguments(parser.add_subparsers(dest="cmd"))
    argv = ["expert", "train", "--task", "PickObject-v0", "--output-dir", str(out), "--demos", "3", "--bc-epochs",
            "2", "--ppo.total_env_steps", "80", "--ppo.num_envs", "1", "--ppo.rollout_steps", "40", "--eval-freq", "40",
            "--eval-episodes", "1"]  # fmt: skip
    for k, v in kw.items():
        argv += [f"--{k}", str(v)] if v is not True else [f"--{k}"]
    return parser.parse_args(argv)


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
    progress = rl_expert.train(train_args(out, **{"ppo.total_env_steps": 120, "resume": True}))
    assert [p["env_steps"] for p in progress["curve"]] == [0, 40, 80, 120]

    from fm_il_data_gen.experts import default_expert, make_expert, rl
    from fm_il_data_gen.generate import generate_dataset

    monkeypatch.setattr(rl, "WEIGHTS", tmp_path / "shipped")
    assert default_expert("PickObject-v0") == "scripted"  # nothing shipped
    dest = rl_expert.install("PickObject-v0", out, episodes=1)
    comparison = json.loads((dest / "comparison.json").read_text())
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
    from fm_il_data_gen.experts import EXPERTS
    from fm_il_data_gen.generate import PROGRESS_FILE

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
    with pytest.raises(ValueError, match="expert='rl'"):
        generate_dataset("PickObject-v0", root, n_episodes=2, expert="scripted", resume=True, progress=False)
