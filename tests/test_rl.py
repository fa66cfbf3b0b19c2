"""PPO fine-tuning (fm_il_apps.rl): the actor-critic's heads, the pieces of the loop written here, and short
end-to-end runs of ``fm-il finetune`` whose checkpoints ``lerobot-eval`` loads."""

import json
import math
import os
import subprocess
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from lerobot.envs.utils import env_to_policy_features
from lerobot.policies.factory import get_policy_class, make_policy_config, make_pre_post_processors

from fm_il.envs.lerobot_env import FrameMiningEnvConfig
from fm_il.errors import ConfigError
from fm_il.tasks import task_spec
from fm_il_apps.commands import console_script
from fm_il_apps.rl.actor_critic import INITIAL_LOG_STD, PointCloudActorCritic
from fm_il_apps.rl.finetune import CURVE, PRETRAINED, load_policy_for_rl, main, observation_batcher
from fm_il_apps.rl.ppo import CHECKPOINTS, flatten_observations, success_flags, terminal_observations

TASK = "PickObject-v0"
POLICIES = {  # type -> config kwargs (frames)
    "fm_pointnet": {"frame": "ee"},
    "frameminer_ma": {"frames": ["base", "ee"]},
    "frameminer_fc": {"frames": ["base", "ee"]},
    "frameminer_tg": {"frames": ["base", "ee"]},
}


def write_checkpoint(path: Path, policy_type: str, **overrides) -> Path:
    """An untrained policy of ``policy_type`` for PickObject saved as LeRobot saves one (config, weights,
    processors with unit statistics): what ``fm-il finetune --policy.path`` reads."""
    features = env_to_policy_features(FrameMiningEnvConfig(task=TASK))
    spec = task_spec(TASK)
    extra = (
        {"action_groups": {g: list(i) for g, i in spec.action_groups.items()}}
        if policy_type == "frameminer_tg"
        else {}
    )
    cfg = make_policy_config(
        policy_type, device="cpu", output_features={"action": features.pop("action")}, input_features=features,
        **POLICIES[policy_type], **extra, **overrides,
    )  # fmt: skip
    stats = {
        "observation.state": {"mean": torch.zeros(spec.state_dim), "std": torch.ones(spec.state_dim)},
        "action": {"min": -torch.ones(spec.action_dim), "max": torch.ones(spec.action_dim)},
    }
    torch.manual_seed(0)
    policy = get_policy_class(policy_type)(cfg)
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    for thing in (policy, pre, post):
        thing.save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def pick_obs():
    """Two PickObject observations (batched as a vector env batches them) and the env's spaces."""
    env = gym.make("fm_il/PickObject-v0", render_mode=None, disable_env_checker=True)
    obs = [env.reset(seed=s)[0] for s in (0, 1)]
    batched = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
    spaces = env.observation_space, env.action_space
    env.close()
    return batched, spaces


def actor_critic(tmp_path, pick_obs, policy_type="frameminer_ma", **overrides):
    ckpt = write_checkpoint(tmp_path / "bc", policy_type, **overrides)
    from lerobot.configs.policies import PreTrainedConfig

    cfg = PreTrainedConfig.from_pretrained(ckpt)
    policy, pre, post = load_policy_for_rl(cfg, ckpt, torch.device("cpu"))
    (_, (obs_space, act_space)) = pick_obs
    model = PointCloudActorCritic(policy, observation_batcher(FrameMiningEnvConfig(task=TASK), pre), obs_space,
                                  act_space, "cpu")  # fmt: skip
    return model, policy, pre


def test_heads_have_the_stated_shapes_and_initial_values(tmp_path, pick_obs):
    model, policy, pre = actor_critic(tmp_path, pick_obs)
    obs, (obs_space, _) = pick_obs
    flat = flatten_observations(obs_space, obs, "cpu")
    actions, out = model.act({"observations": flat}, role="policy")
    assert actions.shape == (2, 4) and out["log_prob"].shape == (2, 1)
    assert torch.equal(model.log_std.detach(), torch.full((4,), INITIAL_LOG_STD))
    # The mean is the BC policy's own normalised action for the same observation.
    batch = pre(
        {FrameMiningEnvConfig(task=TASK).features_map[k]: torch.from_numpy(v) for k, v in obs.items()}
    )
    with torch.no_grad():
        expected = policy.predict(batch)[:, 0]
    assert torch.allclose(out["mean_actions"], expected, atol=1e-6)
    # log N(a; mean, e^-1) summed over the action: by hand.
    a = actions.detach()
    by_hand = (
        -((a - expected) ** 2) / (2 * math.exp(-2.0)) - INITIAL_LOG_STD - 0.5 * math.log(2 * math.pi)
    ).sum(1)
    assert torch.allclose(out["log_prob"].squeeze(1), by_hand, atol=1e-5)
    value, _ = model.act({"observations": flat}, role="value")
    assert value.shape == (2, 1)
    last = model.value_head.out
    assert (
        last.in_features == 128 and model.value_head.hidden[0].in_features == 2 * policy.encoder.feature_dim
    )
    assert torch.all(last.bias == 0) and last.weight.abs().max() <= 0.01 / math.sqrt(128) + 1e-9


def test_value_reuses_the_features_of_the_policy_call(tmp_path, pick_obs):
    model, policy, _ = actor_critic(tmp_path, pick_obs)
    obs, (obs_space, _) = pick_obs
    flat = flatten_observations(obs_space, obs, "cpu")
    calls = []
    forward = policy.encoder.forward
    policy.encoder.forward = lambda batch: calls.append(1) or forward(batch)
    inputs = {"observations": flat}
    with torch.no_grad():
        model.act(inputs, role="policy")
        v_shared, _ = model.act(inputs, role="value")
        assert len(calls) == 1
        v_fresh, _ = model.act({"observations": flat.clone()}, role="value")  # other tensor: encoded again
    assert len(calls) == 2 and torch.allclose(v_shared, v_fresh)


def test_critic_warmup_freezes_the_actor_and_the_critic_never_trains_the_encoder(tmp_path, pick_obs):
    model, policy, _ = actor_critic(tmp_path, pick_obs)
    obs, (obs_space, _) = pick_obs
    flat = flatten_observations(obs_space, obs, "cpu")
    model.actor_frozen = True
    _, out = model.act({"observations": flat}, role="policy")
    value, _ = model.act({"observations": flat}, role="value")
    (out["log_prob"].sum() + value.sum()).backward()
    assert all(p.grad is None for p in policy.parameters()) and model.log_std.grad is None
    assert all(p.grad is not None for p in model.value_head.parameters())
    model.zero_grad(set_to_none=True)
    model.actor_frozen = False
    _, out = model.act({"observations": flat}, role="policy")
    out["log_prob"].sum().backward()
    assert model.log_std.grad is not None and any(p.grad is not None for p in policy.encoder.parameters())


def test_load_for_rl_adopts_the_ema_average_and_executes_every_step(tmp_path):
    ckpt = write_checkpoint(tmp_path / "bc", "frameminer_ma", ema_decay=0.9, chunk_size=4, n_action_steps=2)
    from lerobot.configs.policies import PreTrainedConfig

    bc = get_policy_class("frameminer_ma").from_pretrained(ckpt)
    with torch.no_grad():  # make the average differ from the trained weights
        for buf in bc.ema.averages():
            buf.add_(0.5)
    bc.save_pretrained(ckpt)
    policy, _, _ = load_policy_for_rl(PreTrainedConfig.from_pretrained(ckpt), ckpt, torch.device("cpu"))
    assert policy.ema is None and policy.config.n_action_steps == 1 and policy.config.chunk_size == 4
    bc.eval()  # the average swapped in
    for (name, p), (_, q) in zip(policy.named_parameters(), bc.named_parameters(), strict=True):
        assert torch.equal(p, q), name


def test_terminal_observations_replace_only_the_rows_that_reset():
    space = gym.spaces.Dict({"a": gym.spaces.Box(-9, 9, (2,)), "b": gym.spaces.Box(-9, 9, (1,))})
    nxt = {"a": np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]), "b": np.array([[7.0], [8.0], [9.0]])}
    flat = flatten_observations(space, nxt, "cpu")
    assert flat.tolist() == [[1, 2, 7], [3, 4, 8], [5, 6, 9]]
    final = np.array([None, {"a": np.array([-1.0, -2.0]), "b": np.array([-3.0])}, None], dtype=object)
    info = {"final_obs": final, "_final_obs": np.array([False, True, False])}
    assert terminal_observations(space, flat, info, "cpu").tolist() == [[1, 2, 7], [-1, -2, -3], [5, 6, 9]]
    assert terminal_observations(space, flat, {}, "cpu") is flat
    done = np.array([False, True, True])
    info = {
        "is_success": np.array([True, True, False]),
        "final_info": {"is_success": np.array([False, False, True])},
    }
    assert success_flags(info, done).tolist() == [True, False, True]


def run_finetune(out: Path, ckpt: Path, *extra: str) -> None:
    main([f"--policy.path={ckpt}", f"--env.task={TASK}", "--env.episode_length=6", f"--output_dir={out}",
          "--algo=ppo", "--ppo.num_envs=2", "--ppo.rollout_steps=6", "--ppo.minibatch_size=4", "--ppo.critic_warmup_updates=1",
          "--eval_episodes=1", "--eval_batch_size=1", "--eval_freq=12", *extra])  # fmt: skip


@pytest.mark.parametrize("policy_type", sorted(POLICIES))
def test_finetune_runs_end_to_end_and_resumes(tmp_path, policy_type):
    """Every policy type through PPO fine-tuning; the resume, which is the loop's and not the policy's, on
    FM-MA only (the slow half of the test)."""
    ckpt = write_checkpoint(tmp_path / "bc", policy_type)
    out = tmp_path / "ft"
    run_finetune(out, ckpt, "--ppo.total_env_steps=24")
    curve = json.loads((out / CURVE).read_text())
    assert [p["env_steps"] for p in curve] == [0, 12, 24]
    for point in curve[1:]:
        assert {"Loss / Policy loss", "Loss / Value loss", "collect_steps_per_s"} <= set(point["update"])
        assert all(math.isfinite(v) for v in point["update"].values())
    last = out / CHECKPOINTS / "last"
    assert last.resolve().name == "000000024" and (last / PRETRAINED / "config.json").exists()
    # trained on the training objects although --env.task rebuilt the env config (split="test" by default)
    assert json.loads((last / PRETRAINED / "finetune_config.json").read_text())["env"]["split"] == "train"
    bc_weights = get_policy_class(policy_type).from_pretrained(ckpt).state_dict()
    tuned = get_policy_class(policy_type).from_pretrained(last / PRETRAINED).state_dict()
    assert any(not torch.equal(bc_weights[k], tuned[k]) for k in tuned)  # the actor was updated
    if policy_type != "frameminer_ma":
        return
    with pytest.raises(FileExistsError, match="--resume"):
        run_finetune(out, ckpt, "--ppo.total_env_steps=36")
    run_finetune(out, ckpt, "--ppo.total_env_steps=36", "--resume=true")
    curve = json.loads((out / CURVE).read_text())
    assert [p["env_steps"] for p in curve] == [0, 12, 24, 36] and curve[-1]["updates"] == 3
    assert (out / CHECKPOINTS / "last").resolve().name == "000000036"


def test_finetuned_checkpoint_loads_in_lerobot_eval_and_acts_deterministically(tmp_path):
    ckpt = write_checkpoint(tmp_path / "bc", "frameminer_ma", chunk_size=4, n_action_steps=4)
    out = tmp_path / "ft"
    run_finetune(out, ckpt, "--ppo.total_env_steps=12")
    model = out / CHECKPOINTS / "last" / PRETRAINED
    assert json.loads((model / "config.json").read_text())["n_action_steps"] == 1
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    rewards = []
    for run in ("a", "b"):
        subprocess.run(
            [console_script("lerobot-eval"), f"--policy.path={model}", "--env.type=frame_mining",
             f"--env.task={TASK}", "--env.episode_length=8", "--eval.n_episodes=1", "--eval.batch_size=1",
             "--policy.device=cpu", "--seed=5", f"--output_dir={tmp_path / run}"],
            check=True, env=env, capture_output=True,
        )  # fmt: skip
        info = json.loads((tmp_path / run / "eval_info.json").read_text())
        rewards.append(info["per_task"][0]["metrics"]["sum_rewards"])
    assert rewards[0] == rewards[1]


def test_finetune_without_a_policy_says_what_is_missing(tmp_path):
    with pytest.raises(ConfigError, match="needs a trained policy: --policy.path"):
        main([f"--env.task={TASK}", f"--output_dir={tmp_path / 'ft'}"])


def test_finetune_trains_on_the_training_objects_and_refuses_another_split(tmp_path):
    """Any --env.* flag makes draccus build the env config from the class, whose split is evaluation's
    "test": until session 40 every fine-tuning run trained on the held-out objects."""
    import draccus

    from fm_il_apps.rl.finetune import FinetuneConfig

    cfg = draccus.parse(FinetuneConfig, args=[f"--env.task={TASK}", "--env.n_points=600"])
    assert cfg.env.split == "train" and cfg.env.gym_kwargs["split"] == "train"
    with pytest.raises(ConfigError, match="drop --env.split"):
        main([f"--env.task={TASK}", "--env.split=test", f"--output_dir={tmp_path / 'ft'}"])
