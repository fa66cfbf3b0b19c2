"""Residual TD3 fine-tuning (``fm-il finetune``'s default): it starts exactly where BC ends, its pieces
(n-step returns, demo relabelling, per-env chunk execution) do what they say, it resumes bit for bit, and
its checkpoints are ordinary LeRobot policies."""

import copy
import json
import math
import os
import subprocess

import gymnasium as gym
import numpy as np
import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.factory import make_env, make_env_pre_post_processors
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.scripts.lerobot_eval import eval_policy_all
from test_rl import TASK, write_checkpoint

from fm_il.envs.lerobot_env import FrameMiningEnvConfig
from fm_il.errors import ConfigError
from fm_il.tasks import task_spec
from fm_il_apps.commands import console_script
from fm_il_apps.rl.finetune import (
    BEST,
    CURVE,
    PRETRAINED,
    REPLAY,
    TRAINING_STATE,
    critic_state_of,
    evaluate_episodes,
    load_residual_policy,
    main,
    observation_batcher,
    with_residual,
)
from fm_il_apps.rl.ppo import CHECKPOINTS, make_env_groups
from fm_il_apps.rl.residual_td3 import (
    FrozenBase,
    NStep,
    Replay,
    ResidualTD3,
    ResidualTD3Config,
    Segment,
    relabel_demos,
)
from fm_il_apps.shipped import shipped_policy

ENV_CFG = FrameMiningEnvConfig(task=TASK)


def observations(seeds=(0, 1), steps: int = 0):
    """PickObject observations of ``len(seeds)`` episodes after ``steps`` random actions, batched."""
    env = gym.make("fm_il/PickObject-v0", render_mode=None, disable_env_checker=True)
    out = []
    for s in seeds:
        obs, _ = env.reset(seed=s)
        for _ in range(steps):
            obs, *_ = env.step(env.action_space.sample())
        out.append(obs)
    env.close()
    return {k: torch.as_tensor(np.stack([o[k] for o in out])) for k in out[0]}


def bc_and_residual(tmp_path, **overrides):
    """A BC checkpoint (random weights) and its residual policy as fine-tuning loads it."""
    ckpt = write_checkpoint(tmp_path / "bc", "frameminer_ma", **overrides)
    cfg = PreTrainedConfig.from_pretrained(ckpt)
    cfg.pretrained_path = ckpt
    bc = get_policy_class("frameminer_ma").from_pretrained(ckpt).eval()
    policy, pre, post = load_residual_policy(cfg, ckpt, ResidualTD3Config(), torch.device("cpu"))
    return bc, policy, pre


@pytest.mark.parametrize("execution", [{"temporal_ensemble_coeff": 0.01}, {"n_action_steps": 3}, {}])
def test_a_zero_residual_executes_the_base_policy_bit_for_bit(tmp_path, execution):
    bc, policy, pre = bc_and_residual(tmp_path, chunk_size=4, **execution)
    assert policy.residual is not None and policy.config.residual_mlp == [256, 256]
    batches = [
        pre({ENV_CFG.features_map[k]: v for k, v in observations(steps=s).items()}) for s in (0, 2, 4, 6)
    ]
    bc.reset(), policy.reset()
    for batch in batches:
        assert torch.equal(policy.select_action(dict(batch)), bc.select_action(dict(batch)))
    # A trained residual moves the action by at most residual_scale per dimension.
    with torch.no_grad():
        policy.residual.mlp.out.bias.fill_(10.0)
    bc.reset(), policy.reset()
    for batch in batches:
        delta = policy.select_action(dict(batch)) - bc.select_action(dict(batch))
        assert torch.allclose(delta, torch.full_like(delta, policy.config.residual_scale), atol=1e-6)


def test_the_frozen_base_keeps_one_executor_per_env(tmp_path):
    """Per-env execution equals the policy's own batched execution for episodes that start together, and an
    env whose episode restarts gets a fresh executor without touching the other's."""
    bc, policy, pre = bc_and_residual(tmp_path, chunk_size=4, temporal_ensemble_coeff=0.01)
    base = FrozenBase(policy, observation_batcher(ENV_CFG, pre), 2)
    steps = [observations(steps=s) for s in (0, 1, 2)]
    bc.reset()
    for obs in steps:
        _, base_action = base.observe(obs)
        expected = bc.select_action(pre({ENV_CFG.features_map[k]: v for k, v in obs.items()}))
        assert torch.equal(base_action, expected)
    base.reset([1])  # env 1 starts a new episode: its action is its first chunk's first action
    _, base_action = base.observe(steps[0])
    first = policy.predict(pre({ENV_CFG.features_map[k]: v for k, v in steps[0].items()}))[:, 0]
    assert torch.equal(base_action[1], first[1]) and not torch.equal(base_action[0], first[0])


def test_a_state_input_residual_reads_the_state_and_goals_but_no_point_feature(tmp_path):
    ckpt = write_checkpoint(tmp_path / "bc", "frameminer_ma", chunk_size=4)
    cfg = PreTrainedConfig.from_pretrained(ckpt)
    cfg.pretrained_path = ckpt
    td3 = ResidualTD3Config(actor_input="state")
    policy, pre, _ = load_residual_policy(cfg, ckpt, td3, torch.device("cpu"))
    batch = pre({ENV_CFG.features_map[k]: v for k, v in observations(steps=2).items()})
    features = policy.encoder(batch)
    base = torch.randn(2, policy.action_dim)
    obs = policy.residual_observation(features, base)
    enc = policy.encoder
    assert obs.shape == (2, policy.residual_obs_dim)
    assert (
        policy.residual_obs_dim
        == enc.state_dim + (len(enc.frames) - 1) * (enc.state_dim - enc.robot_state_dim) + policy.action_dim
    )
    moved = features.clone()
    moved[..., : enc.backbone.out_dim] += 1.0  # another cloud, the same state and goals
    assert torch.equal(policy.residual_observation(moved, base), obs)
    assert torch.equal(
        obs[:, : enc.robot_state_dim], features[:, 0, enc.backbone.out_dim :][:, : enc.robot_state_dim]
    )
    assert torch.equal(obs[:, -policy.action_dim :], base)
    # every frame's goal is there (each frame sees the goal elsewhere)
    goals = features[:, :, enc.backbone.out_dim + enc.robot_state_dim :].flatten(1)
    assert torch.equal(obs[:, enc.robot_state_dim : -policy.action_dim], goals)
    # critics that read every feature, from the same replay: the actor's input is a part of theirs
    full = policy.residual_observation(features, base, "features")
    assert full.shape == (2, policy.residual_observation_dim("features"))
    assert torch.equal(full[..., policy.residual_input_index("features")], obs)
    assert policy.residual_input_index("state") is None
    with pytest.raises(ConfigError, match="critic_input"):
        ResidualTD3Config(actor_input="features", critic_input="state").validate()
    # a checkpoint whose residual reads the state cannot be continued as one that reads every feature
    policy.save_pretrained(tmp_path / "tuned")
    cfg2 = PreTrainedConfig.from_pretrained(tmp_path / "tuned")
    assert cfg2.residual_input == "state"
    with pytest.raises(ConfigError, match="--td3.actor_input=state"):
        load_residual_policy(cfg2, tmp_path / "tuned", ResidualTD3Config(), torch.device("cpu"))


def test_two_env_groups_collect_what_one_vector_env_collects(tmp_path):
    """Stepping the envs as two groups in turn (one simulates while the other's actions are computed) gives
    the same episodes, actions and transitions, in the same order, as one vector env of both."""
    bc, policy, pre = bc_and_residual(tmp_path, chunk_size=4, temporal_ensemble_coeff=0.01)
    with torch.no_grad():  # a residual that acts, so the actions depend on the observations it is given
        policy.residual.mlp.out.weight.normal_(0.0, 0.1)
    td3 = ResidualTD3Config(learning_starts=10**9, num_envs=2, n_step=2)
    replays, episodes = [], []
    for groups in (1, 2):
        envs = make_env_groups(task_spec(TASK).gym_id, {"render_mode": None}, 2, groups, end_on_success=True)
        algo = ResidualTD3(policy.residual, policy.residual_obs_dim, policy.action_dim, td3, seed=3)
        replay, done = Replay(64, policy.residual_obs_dim, policy.action_dim), []
        Segment(envs, FrozenBase(policy, observation_batcher(ENV_CFG, pre), 2), algo, replay, None,
                lambda a: a.numpy(), done).run(12, seed=5)  # fmt: skip
        for e in envs:
            e.close()
        replays.append(replay.state_dict()), episodes.append(done)
    a, b = replays
    assert a["size"] == b["size"] == 24 and episodes[0] == episodes[1]
    # equal up to float rounding: a batch of one and a batch of two take different matmul kernels (1e-6)
    assert all(torch.allclose(a[k], b[k], atol=1e-5) for k in Replay.FIELDS)
    assert not torch.allclose(a["obs"][:2], a["obs"][2:4], atol=1e-3)  # the steps differ from each other


def test_an_episode_held_exploration_offset_is_one_draw_per_episode_and_env(tmp_path):
    """``exploration_episode_std``: each env's episode explores with one offset held for all its steps (no
    step-wise noise here), the envs' offsets differ, and the next episodes draw new ones."""
    bc, policy, pre = bc_and_residual(tmp_path)
    td3 = ResidualTD3Config(learning_starts=10**9, num_envs=2, n_step=1, exploration_std=0.0,
                            exploration_episode_std=0.02)  # fmt: skip
    envs = make_env_groups(task_spec(TASK).gym_id, {"render_mode": None}, 2, 2, end_on_success=True)
    algo = ResidualTD3(policy.residual, policy.residual_obs_dim, policy.action_dim, td3, seed=3)
    replay = Replay(64, policy.residual_obs_dim, policy.action_dim)
    segment = Segment(envs, FrozenBase(policy, observation_batcher(ENV_CFG, pre), 2), algo, replay, None,
                      lambda a: a.numpy(), [])  # fmt: skip
    offsets = []
    for k, seed in enumerate((5, 6)):  # each segment starts new episodes
        segment.run(6, seed=seed)
        actions = replay.state_dict()["action"][k * 12 : (k + 1) * 12]
        rows = [actions[i::2] for i in range(2)]  # the two envs' transitions alternate
        assert all(torch.equal(r, r[:1].expand_as(r)) for r in rows)  # held for the whole episode
        offsets += [r[0] for r in rows]
    for e in envs:
        e.close()
    assert len({tuple(o.tolist()) for o in offsets}) == 4
    assert 0.1 < float(torch.stack(offsets).std()) < 0.3  # 0.02 in normalised units: 0.2 in residual units
    with pytest.raises(ConfigError, match="exploration_episode_std"):
        ResidualTD3Config(exploration_episode_std=-0.1).validate()


class InlineLearner:
    """A stand-in for ``Segment.run``'s learner thread that runs each update where it is submitted."""

    def __init__(self, workers: int):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass

    def submit(self, fn, *args):
        from concurrent.futures import Future

        done = Future()
        done.set_result(fn(*args))
        return done


def test_updates_in_the_learner_thread_give_the_numbers_of_running_them_in_turn(tmp_path, monkeypatch):
    """The learner thread (updates overlapping the envs and the frozen base) changes no number: the
    replay, the updates' statistics and every network equal, bit for bit, those of the updates run inline
    one after the other (its shared state is the replay and the generator, taken only after a join)."""
    import fm_il_apps.rl.residual_td3 as residual_td3

    bc, policy, pre = bc_and_residual(tmp_path, chunk_size=4, temporal_ensemble_coeff=0.01)
    # TD3+BC's actor, which moves from the first update (CRR's filter passes nothing on untrained critics)
    td3 = ResidualTD3Config(learning_starts=4, num_envs=2, n_step=2, batch_size=8, critic_warmup_updates=2,
                            policy_delay=1, updates_per_env_step=1.0, actor_lr=1e-2, actor_loss="td3_bc")  # fmt: skip
    runs = []
    for learner in (InlineLearner, residual_td3.ThreadPoolExecutor):
        monkeypatch.setattr(residual_td3, "ThreadPoolExecutor", learner)
        run_policy = copy.deepcopy(policy)  # each run trains its own copy of the same actor
        actor = run_policy.residual
        envs = make_env_groups(task_spec(TASK).gym_id, {"render_mode": None}, 2, 2, end_on_success=True)
        algo = ResidualTD3(actor, policy.residual_obs_dim, policy.action_dim, td3, seed=3)
        replay = Replay(64, policy.residual_obs_dim, policy.action_dim)
        stats = Segment(envs, FrozenBase(run_policy, observation_batcher(ENV_CFG, pre), 2), algo, replay, None,
                        lambda a: a.numpy(), []).run(12, seed=5)  # fmt: skip
        for e in envs:
            e.close()
        runs.append((replay.state_dict(), stats, algo.state_dict()))
    (ra, sa, aa), (rb, sb, ab) = runs
    assert sa["updates"] == sb["updates"] > 10 and sa == sb
    assert all(torch.equal(ra[k], rb[k]) for k in Replay.FIELDS)
    for net in ("actor", "critics", "critics_target", "actor_target"):
        assert all(torch.equal(aa[net][k], ab[net][k]) for k in aa[net])
    assert any(aa["actor"][k].abs().sum() > 0 for k in aa["actor"] if k.endswith("out.weight"))  # it learned


def test_n_step_returns_by_hand():
    obs = [torch.full((2,), float(t)) for t in range(6)]
    act = torch.zeros(1)
    acc, g = NStep(3, 0.9), 0.9
    assert acc.push(obs[0], act, 0.0, obs[1], False, False) == []
    assert acc.push(obs[1], act, 0.0, obs[2], False, False) == []
    (t0,) = acc.push(obs[2], act, 1.0, obs[3], False, False)  # a full window: bootstrap with gamma^3
    assert (t0.ret, t0.discount, t0.next_obs[0].item()) == (pytest.approx(g**2), pytest.approx(g**3), 3.0)
    done = acc.push(obs[3], act, 1.0, obs[4], True, True)  # success: every pending step, no bootstrap
    assert [round(t.ret, 6) for t in done] == [round(g + g**2, 6), round(1 + g, 6), 1.0]
    assert [t.discount for t in done] == [0.0, 0.0, 0.0] and [t.obs[0].item() for t in done] == [1, 2, 3]
    acc.push(obs[0], act, 0.0, obs[1], False, False)
    (cut,) = acc.push(obs[1], act, 0.0, obs[2], False, True)[1:]  # a time limit: bootstrapped
    assert cut.discount == pytest.approx(g) and cut.next_obs[0].item() == 2.0


def test_replay_samples_what_it_holds_and_restores_its_state():
    replay = Replay(4, 2, 1)
    for t in range(6):  # the ring overwrites the two oldest
        replay.add(
            NStep(1, 0.5).push(
                torch.full((2,), float(t)), torch.zeros(1), float(t), torch.zeros(2), False, False
            )
        )
    assert len(replay) == 4 and sorted(replay.ret.tolist()) == [2.0, 3.0, 4.0, 5.0]
    batch = replay.sample(64, torch.Generator().manual_seed(0))
    assert set(batch["ret"].tolist()) <= {2.0, 3.0, 4.0, 5.0} and torch.equal(
        batch["obs"][:, 0], batch["ret"]
    )
    copy = Replay(4, 2, 1)
    copy.load_state_dict(replay.state_dict())
    assert all(torch.equal(getattr(copy, k), getattr(replay, k)) for k in Replay.FIELDS)


def test_demos_are_relabelled_as_residuals_of_the_base(tmp_path):
    _, policy, pre = bc_and_residual(tmp_path, chunk_size=4, temporal_ensemble_coeff=0.01)
    obs = observations(seeds=(0,), steps=0)
    frames = [observations(seeds=(0,), steps=s) for s in range(3)]
    episode = {ENV_CFG.features_map[k]: torch.cat([f[k] for f in frames]).float() for k in obs}
    # Demo actions: the base's own (unnormalised) actions, plus 0.05 (normalised) on dimension 0 and a big
    # push on dimension 1 (clipped to the largest residual).
    executor = policy.new_executor()
    batch = pre(dict(episode))
    chunks = policy.predict(batch)
    base = torch.cat([executor.next(lambda t=t: chunks[t : t + 1]) for t in range(3)])
    normalised = base + torch.tensor([0.05, 1.0, 0.0, 0.0])
    unnormalise = make_pre_post_processors(policy.config, pretrained_path=str(tmp_path / "bc"))[1]
    episode["action"] = unnormalise(normalised)
    episode["next.success"] = torch.tensor([[False], [False], [True]])
    sparse = ResidualTD3Config(scale=0.1, n_step=2, gamma=0.9, reward="sparse")
    transitions = relabel_demos(policy, pre, [episode], sparse)
    assert len(transitions) == 3
    labels = torch.stack([t.action for t in transitions])
    assert torch.allclose(labels[:, 0], torch.full((3,), 0.5), atol=1e-4) and torch.all(labels[:, 1] == 1.0)
    assert torch.allclose(labels[:, 2:], torch.zeros(3, 2), atol=1e-4)
    assert [round(t.ret, 6) for t in transitions] == [0.0, 0.9, 1.0] and transitions[-1].discount == 0.0
    assert transitions[0].discount == pytest.approx(0.81)
    assert torch.equal(transitions[0].obs[-4:], base[0])  # the observation ends with the base action
    # The dense reward: the env's at every step, and the success step's worth gamma / (1 - gamma) more.
    episode["next.reward"] = torch.tensor([[0.2], [0.5], [1.0]])
    dense = relabel_demos(
        policy, pre, [episode], ResidualTD3Config(scale=0.1, n_step=2, gamma=0.9, reward="dense")
    )
    success_value = 1.0 + 0.9 / 0.1
    assert [round(t.ret, 6) for t in dense] == [round(0.2 + 0.9 * 0.5, 6), round(0.5 + 0.9 * success_value, 6),
                                                round(success_value, 6)]  # fmt: skip
    assert [round(t.discount, 6) for t in dense] == [0.81, 0.0, 0.0]


def test_demos_whose_generation_stopped_early_are_refused_by_name(tiny_dataset, tmp_path):
    """A generation stopped by Ctrl-C / SIGTERM leaves a valid LeRobot dataset of the episodes so far: fine-tuning
    on it would replay part of the demos without a word."""
    import json
    import shutil

    from fm_il.errors import ConfigError
    from fm_il.generate import PROGRESS_FILE
    from fm_il_apps.rl.finetune import demo_episodes

    root = tmp_path / "demos"
    shutil.copytree(tiny_dataset, root)
    assert len(demo_episodes(root, TASK)) == 2  # a finished generation reads as usual
    progress = root / "meta" / PROGRESS_FILE
    progress.write_text(json.dumps(json.loads(progress.read_text()) | {"n_episodes": 5}))
    with pytest.raises(
        ConfigError, match=r"holds 2 of the 5 episodes .* --episodes 5 --seed 0 --expert \w+ --resume"
    ):
        demo_episodes(root, TASK)


def test_the_critic_state_is_the_privileged_state_without_extras_online_and_in_the_demos(tmp_path):
    """``--td3.critic_state``: what the critics read besides the features is the state experts' privileged
    state (less the task's extras), computed from the observation's own keys, online and in the demos."""
    env = gym.make("fm_il/PickObject-v0", render_mode=None, disable_env_checker=True)
    obs, _ = env.reset(seed=3)
    for _ in range(5):
        obs, *_ = env.step(env.action_space.sample())
    privileged = env.unwrapped.privileged_state()
    env.close()
    state = critic_state_of(TASK)({ENV_CFG.features_map[k]: torch.as_tensor(v)[None] for k, v in obs.items()})
    n = task_spec(TASK).base_frame_state_dim
    assert state.shape == (1, n) and n < len(privileged)
    assert torch.allclose(state[0], torch.as_tensor(privileged[:n]), atol=1e-5)
    _, policy, pre = bc_and_residual(tmp_path, chunk_size=4)
    batch = {k: torch.as_tensor(v)[None].float() for k, v in obs.items()}
    episode = {ENV_CFG.features_map[k]: v for k, v in batch.items()}
    episode["action"], episode["next.success"] = torch.zeros(1, 4), torch.tensor([[True]])
    (plain,) = relabel_demos(policy, pre, [dict(episode)], ResidualTD3Config())
    (with_state,) = relabel_demos(policy, pre, [dict(episode)], ResidualTD3Config(), critic_state_of(TASK))
    assert torch.equal(with_state.obs[: len(plain.obs)], plain.obs)
    assert torch.allclose(with_state.obs[len(plain.obs) :], state[0])


def test_crr_moves_the_actor_only_toward_residuals_the_critics_prefer():
    """``--td3.actor_loss=crr``: with critics that prefer residuals near ``best``, the actor regresses onto
    the batch's residuals nearer ``best`` than its own, and a batch of worse residuals leaves it as it is."""
    from lerobot_policy_fm_il.common.residual import ResidualActor

    best = torch.tensor([0.5, -0.5])

    class PreferBest(torch.nn.Module):
        def forward(self, obs, action):
            return -(action - best).pow(2).sum(-1).expand(2, -1)

    cfg = ResidualTD3Config(actor_loss="crr", actor_lr=1e-2)
    actor = ResidualActor(3, 2, [16])
    algo = ResidualTD3(actor, 3, 2, cfg, seed=0)
    algo.critics = PreferBest()
    obs = torch.randn(64, 3, generator=torch.Generator().manual_seed(0))
    worse = torch.tensor([-0.5, 0.5]).expand(64, 2)  # farther from best than the actor's zero residual
    stats = {}
    loss = algo.crr_loss(obs, worse, actor(obs), stats)
    assert stats["crr_better"] == 0.0 and loss.item() == 0.0
    for _ in range(200):
        stats = {}
        loss = algo.crr_loss(obs, best.expand(64, 2), actor(obs), stats)
        algo.actor_opt.zero_grad()
        loss.backward()
        algo.actor_opt.step()
    assert stats["crr_better"] == 1.0 and torch.allclose(actor(obs).mean(0), best, atol=0.05)
    with pytest.raises(ConfigError, match="unknown td3.actor_loss 'awr'"):
        ResidualTD3Config(actor_loss="awr").validate()


def test_crr_anchor_holds_the_actor_at_its_target_where_the_critics_prefer_nothing():
    """``--td3.crr_anchor``: rows whose batch residual the critics do not prefer pull the actor back to the
    target actor's residual (without it they carry no loss at all), and preferred rows still pull it to them."""
    from lerobot_policy_fm_il.common.residual import ResidualActor

    class PreferLarger(torch.nn.Module):
        def forward(self, obs, action):
            return action[:, 0].expand(2, -1)

    obs = torch.randn(64, 3, generator=torch.Generator().manual_seed(0))
    worse = torch.tensor([-0.5, 0.0]).expand(64, 2)  # smaller first component than the actor's
    losses = {}
    for anchor in (False, True):
        cfg = ResidualTD3Config(actor_loss="crr", crr_anchor=anchor, actor_lr=1e-2)
        algo = ResidualTD3(ResidualActor(3, 2, [16]), 3, 2, cfg, seed=0)
        algo.critics = PreferLarger()
        with torch.no_grad():  # the actor has moved away from its target (which keeps the zero residual)
            algo.actor.mlp.out.bias.fill_(0.3)
        losses[anchor] = algo.crr_loss(obs, worse, algo.actor(obs), {}).item()
        if anchor:
            for _ in range(200):
                loss = algo.crr_loss(obs, worse, algo.actor(obs), {})
                algo.actor_opt.zero_grad()
                loss.backward()
                algo.actor_opt.step()
            assert torch.allclose(algo.actor(obs), algo.actor_target(obs), atol=0.02)
            better = torch.tensor([0.9, 0.0]).expand(64, 2)
            for _ in range(300):
                loss = algo.crr_loss(obs, better, algo.actor(obs), {})
                algo.actor_opt.zero_grad()
                loss.backward()
                algo.actor_opt.step()
            assert algo.actor(obs)[:, 0].mean() > 0.5  # a preferred residual still moves it
    assert losses[False] == 0.0 and losses[True] == pytest.approx(2 * math.tanh(0.3) ** 2, rel=1e-4)
    with pytest.raises(ConfigError, match="td3.crr_anchor=true .* needs td3.actor_loss=crr"):
        ResidualTD3Config(crr_anchor=True, actor_loss="td3_bc").validate()


def test_crr_filters_by_agreeing_critics_and_can_leave_the_demos_out():
    """``--td3.crr_filter=agree`` takes a residual as a target only where every critic prefers it;
    ``--td3.crr_demos=false`` takes none of the demo rows (``batch["demo"]``) as targets."""
    from lerobot_policy_fm_il.common.residual import ResidualActor

    class Disagree(torch.nn.Module):  # critic 0 prefers larger first components, critic 1 (a little) smaller
        def forward(self, obs, action):
            return torch.stack([action[:, 0], 1.0 - 0.1 * action[:, 0]])

    class PreferLarger(torch.nn.Module):
        def forward(self, obs, action):
            return action[:, 0].expand(2, -1)

    obs, action = torch.randn(8, 3), torch.tensor([[0.5, 0.0]]).expand(8, 2)
    demo = torch.tensor([0.0] * 4 + [1.0] * 4)
    for crr_filter, critics, crr_demos, expected in [
        ("min", PreferLarger(), True, 1.0),
        ("agree", PreferLarger(), True, 1.0),
        ("min", Disagree(), True, 1.0),  # min over critics: 0.5 at the batch's, 0 at the actor's own
        ("agree", Disagree(), True, 0.0),  # critic 1 prefers the actor's own
        ("bounds", PreferLarger(), True, 1.0),  # 0.5 at the batch's beats 0 at the actor's on both
        ("bounds", Disagree(), True, 0.0),  # lowest at the batch's 0.5 < highest at the actor's own 1.0
        ("min", PreferLarger(), False, 0.5),  # the four demo rows are left out
    ]:
        cfg = ResidualTD3Config(actor_loss="crr", crr_filter=crr_filter, crr_demos=crr_demos)
        algo = ResidualTD3(ResidualActor(3, 2, [16]), 3, 2, cfg, seed=0)
        algo.critics, stats = critics, {}
        loss = algo.crr_loss(obs, action, algo.actor(obs), stats, demo)
        assert stats["crr_better"] == expected, (crr_filter, crr_demos)
        assert stats["crr_better_demo"] == (1.0 if expected else 0.0)  # the filter itself, before leaving out
        assert (loss.item() > 0) == (expected > 0)
    with pytest.raises(ConfigError, match="unknown td3.crr_filter 'max'"):
        ResidualTD3Config(crr_filter="max").validate()


def test_the_critics_warm_up_bootstraps_through_moving_targets_while_the_actor_stays():
    """During ``critic_warmup_updates`` the actor does not learn, but the target critics follow the critics
    (Polyak, every ``policy_delay`` updates): with reward 1 at every step and no terminal, Q climbs past the
    one-step return toward 1 / (1 - gamma), where frozen targets would hold it near 1 plus their initial
    values."""
    from lerobot_policy_fm_il.common.residual import ResidualActor

    cfg = ResidualTD3Config(n_step=1, gamma=0.9, tau=0.05, critic_lr=1e-2, critic_warmup_updates=10_000)
    actor = ResidualActor(3, 2, [16])
    algo = ResidualTD3(actor, 3, 2, cfg, seed=0)
    actor_before = copy.deepcopy(actor.state_dict())
    target_before = copy.deepcopy(algo.critics_target.state_dict())
    g = torch.Generator().manual_seed(0)
    batch = {"obs": torch.randn(64, 3, generator=g), "action": torch.rand(64, 2, generator=g) * 2 - 1,
             "ret": torch.ones(64), "discount": torch.full((64,), 0.9), "next_obs": torch.randn(64, 3, generator=g)}  # fmt: skip
    for _ in range(600):
        stats = algo.update(batch)
    assert "actor_loss" not in stats
    assert all(torch.equal(v, actor_before[k]) for k, v in actor.state_dict().items())
    assert not all(torch.equal(v, target_before[k]) for k, v in algo.critics_target.state_dict().items())
    assert stats["q_mean"] > 5.0  # 10 = 1 / (1 - 0.9); one-step return alone: 1 + 0.9 * Q_target(init)


def finetune(out, ckpt, *extra):
    main([f"--policy.path={ckpt}", f"--env.task={TASK}", "--env.episode_length=8", f"--output_dir={out}",
          "--td3.num_envs=1", "--td3.learning_starts=4", "--td3.critic_warmup_updates=2", "--td3.batch_size=8",
          "--td3.updates_per_env_step=1", "--td3.buffer_size=64", "--eval_episodes=1", "--eval_batch_size=1",
          "--eval_freq=8", "--policy.device=cpu", *extra])  # fmt: skip


@pytest.mark.parametrize(
    "critic",
    [
        [],
        ["--td3.critic_state=true", "--td3.actor_loss=crr"],
        ["--td3.actor_input=state", "--td3.critic_input=features"],
    ],
    ids=["td3_bc", "crr_with_state", "state_actor_feature_critics"],
)
def test_resume_continues_bit_for_bit_and_only_the_newest_checkpoint_keeps_the_replay(tmp_path, critic):
    ckpt = write_checkpoint(tmp_path / "bc", "frameminer_ma", chunk_size=4, temporal_ensemble_coeff=0.01)
    finetune(tmp_path / "straight", ckpt, "--td3.total_env_steps=24", *critic)
    finetune(tmp_path / "resumed", ckpt, "--td3.total_env_steps=8", *critic)
    with pytest.raises(FileExistsError, match="--resume"):
        finetune(tmp_path / "resumed", ckpt, "--td3.total_env_steps=24", *critic)
    finetune(tmp_path / "resumed", ckpt, "--td3.total_env_steps=24", "--resume=true", *critic)
    a, b = (tmp_path / d / CHECKPOINTS / "last" for d in ("straight", "resumed"))
    assert a.resolve().name == b.resolve().name == "000000024"
    wa, wb = (get_policy_class("frameminer_ma").from_pretrained(d / PRETRAINED).state_dict() for d in (a, b))
    assert any(k.startswith("residual.") and wa[k].abs().sum() > 0 for k in wa)  # the residual learned
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    sa, sb = (torch.load(d / TRAINING_STATE, weights_only=False)["algo"] for d in (a, b))
    assert sa["updates"] == sb["updates"] > 0
    assert all(torch.equal(sa["critics"][k], sb["critics"][k]) for k in sa["critics"])
    ca, cb = (json.loads((tmp_path / d / CURVE).read_text()) for d in ("straight", "resumed"))
    strip = ("wall_s", "update")
    assert [{k: v for k, v in p.items() if k not in strip} for p in ca] == [
        {k: v for k, v in p.items() if k not in strip} for p in cb
    ]
    kept = sorted(p.parent.name for p in (tmp_path / "straight" / CHECKPOINTS).glob(f"0*/{REPLAY}"))
    assert kept == ["000000024"]
    assert (tmp_path / "straight" / BEST / "config.json").exists()


def test_a_drop_on_the_training_objects_rolls_the_actor_back_to_the_kept_checkpoint(tmp_path, monkeypatch):
    """Training-object success 50, 80, 0 at 0, 8 and 16 env steps (scripted): at 16 the actor goes back to
    the 8-step checkpoint's, the critics keep learning, and the held-out number of the actor let go is kept."""
    import fm_il_apps.rl.finetune as ft

    real, train_success = ft.evaluate, iter([50.0, 80.0, 0.0])

    def scripted(policy, pre, post, env_cfg, cfg):
        result = real(policy, pre, post, env_cfg, cfg)
        if env_cfg.split == "train" and (nxt := next(train_success, None)) is not None:
            result["pc_success"] = nxt
        return result

    monkeypatch.setattr(ft, "evaluate", scripted)
    ckpt = write_checkpoint(tmp_path / "bc", "frameminer_ma", chunk_size=4)
    out = tmp_path / "ft"
    finetune(
        out,
        ckpt,
        "--td3.total_env_steps=16",
        "--td3.rollback_drop=5",
        "--td3.critic_warmup_updates=0",
        "--td3.policy_delay=1",
        "--td3.actor_loss=td3_bc",
    )  # the actor learns from the first update (CRR's filter passes nothing on untrained critics)
    curve = json.loads((out / CURVE).read_text())
    assert [p.get("rolled_back_to") for p in curve] == [None, None, 8]
    assert curve[2]["eval_train_rolled_back"]["pc_success"] == 0.0 and "eval_rolled_back" in curve[2]
    weights = {
        n: get_policy_class("frameminer_ma")
        .from_pretrained(out / CHECKPOINTS / f"{n:09d}" / PRETRAINED)
        .state_dict()
        for n in (0, 8, 16)
    }
    residual = [k for k in weights[0] if k.startswith("residual.")]
    assert any(not torch.equal(weights[0][k], weights[8][k]) for k in residual)  # the actor learned by 8
    assert all(torch.equal(weights[8][k], weights[16][k]) for k in residual)  # and went back to it at 16
    states = [
        torch.load(out / CHECKPOINTS / f"{n:09d}" / TRAINING_STATE, weights_only=False)["algo"]
        for n in (8, 16)
    ]
    assert states[1]["updates"] > states[0]["updates"]  # the critics went on
    assert any(
        not torch.equal(states[0]["critics"][k], states[1]["critics"][k]) for k in states[0]["critics"]
    )
    assert json.loads((out / "run.json").read_text())["best"]["env_steps"] == 8
    with pytest.raises(ConfigError, match="rollback_drop"):
        ResidualTD3Config(rollback_drop=-1).validate()


def test_the_start_is_the_bc_policy_episode_for_episode(tmp_path):
    """The shipped BC policy and the fine-tuning's zero-residual policy, saved and loaded as lerobot-eval
    loads them, on the same held-out episodes: identical outcomes, episode for episode."""
    bc_path = shipped_policy(TASK)
    cfg = PreTrainedConfig.from_pretrained(bc_path)
    cfg.pretrained_path = bc_path
    start, pre, post = load_residual_policy(cfg, bc_path, ResidualTD3Config(), torch.device("cpu"))
    for thing in (start, pre, post):
        thing.save_pretrained(tmp_path / "start")
    env_cfg = FrameMiningEnvConfig(task=TASK, episode_length=60)
    results = []
    for path in (bc_path, tmp_path / "start"):
        pcfg = PreTrainedConfig.from_pretrained(path)
        policy = get_policy_class(pcfg.type).from_pretrained(str(path), config=pcfg).eval()
        p_pre, p_post = make_pre_post_processors(pcfg, pretrained_path=str(path))
        e_pre, e_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=pcfg)
        envs = make_env(env_cfg, n_envs=2)
        with torch.no_grad():
            info = eval_policy_all(envs, policy, e_pre, e_post, p_pre, p_post, n_episodes=4, start_seed=7)
        metrics = info["per_task"][0]["metrics"]
        results.append((metrics["successes"], metrics["sum_rewards"]))
    assert results[0] == results[1] and len(results[0][0]) == 4
    # fine-tuning's own periodic evaluation of its start records the same episodes, one by one
    point = evaluate_episodes(start, pre, post, env_cfg, episodes=4, seed=7, batch=2)
    assert point["successes"] == [bool(x) for x in results[0][0]]
    assert point["pc_success"] == 100.0 * sum(point["successes"]) / 4
    assert json.loads((tmp_path / "start" / "config.json").read_text())["residual_mlp"] == [256, 256]


def test_a_fine_tuned_checkpoint_runs_in_lerobot_eval(tmp_path):
    ckpt = write_checkpoint(tmp_path / "bc", "frameminer_ma", chunk_size=4, n_action_steps=2)
    finetune(tmp_path / "ft", ckpt, "--td3.total_env_steps=8")
    model = tmp_path / "ft" / BEST
    done = subprocess.run(
        [console_script("lerobot-eval"), f"--policy.path={model}", "--env.type=frame_mining", f"--env.task={TASK}",
         "--env.episode_length=6", "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.device=cpu",
         f"--output_dir={tmp_path / 'eval'}"],
        env={**os.environ, "HF_HUB_OFFLINE": "1"}, capture_output=True, text=True,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    assert (tmp_path / "eval" / "eval_info.json").exists()


def test_bad_algo_and_another_tasks_checkpoint_are_named(tmp_path):
    ckpt = write_checkpoint(tmp_path / "bc", "frameminer_ma")
    with pytest.raises(ConfigError, match="unknown --algo 'sac'; choose one of"):
        finetune(tmp_path / "a", ckpt, "--algo=sac")
    with pytest.raises(ConfigError, match="trained for PickObject-v0, not OpenCabinetDoor-v0"):
        main([f"--policy.path={ckpt}", "--env.task=OpenCabinetDoor-v0", f"--output_dir={tmp_path / 'b'}"])


def test_with_residual_keeps_every_bc_weight(tmp_path):
    ckpt = write_checkpoint(tmp_path / "bc", "frameminer_ma")
    bc = get_policy_class("frameminer_ma").from_pretrained(ckpt)
    tuned = with_residual(bc, [32], 0.2)
    assert tuned.config.residual_scale == 0.2 and tuned.residual.mlp.out.weight.abs().sum() == 0
    state = tuned.state_dict()
    assert all(torch.equal(v, state[k]) for k, v in bc.state_dict().items())


@pytest.mark.parametrize(
    ("args", "expected"),
    [(["--env.task=OpenCabinetDoor-v0"], "trained for PickObject-v0, not OpenCabinetDoor-v0"),
     (["--env.task=PickObject-v0", "--algo=sac"], "unknown --algo 'sac'; choose one of")],
)  # fmt: skip
def test_the_cli_ends_a_bad_finetune_in_one_line(tmp_path, args, expected):
    out = subprocess.run(
        [console_script("fm-il"), "finetune", f"--policy.path={shipped_policy(TASK)}", f"--output_dir={tmp_path}/ft", *args],
        env={**os.environ, "HF_HUB_OFFLINE": "1"}, capture_output=True, text=True,
    )  # fmt: skip
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert "fm-il finetune: error: " in out.stderr and expected in out.stderr
