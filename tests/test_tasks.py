"""Each task is declared once (fm_il.tasks); registration, the LeRobot env config, dataset features, the
experts and the env itself derive from its spec and agree with what the env produces."""

import gymnasium as gym
import numpy as np
import pytest

from fm_il.envs import make_env
from fm_il.envs.lerobot_env import FrameMiningEnvConfig
from fm_il.errors import ConfigError
from fm_il.experts import EXPERTS
from fm_il.generate import dataset_features
from fm_il.tasks import TASKS, TaskSpec, task_spec


@pytest.mark.parametrize("name", sorted(TASKS))
def test_everything_derives_from_the_spec(name):
    spec = task_spec(name)
    assert gym.registry[spec.gym_id].max_episode_steps == spec.episode_steps
    env = make_env(name)
    try:
        obs, info = env.reset(seed=0)
        raw = env.unwrapped
        assert raw.task_spec is spec and env.action_space.shape == (spec.action_dim,)
        cfg = FrameMiningEnvConfig(task=name)
        assert (cfg.fps, cfg.episode_length) == (spec.fps, spec.episode_steps)
        features = dataset_features(name, raw.n_points)
        for key, value in obs.items():
            # the env's observation, the LeRobot env features and the dataset features: same shapes
            assert cfg.features[key].shape == value.shape, key
            dataset_key = cfg.features_map[key]
            assert tuple(features[dataset_key]["shape"]) == value.shape, key
        assert features["action"]["shape"] == (spec.action_dim,)
        assert features["action"]["names"] == spec.action_names
        assert set(raw.episode_stages()) == set(spec.stages) and list(raw.episode_stages()) == list(
            spec.stages
        )
        assert EXPERTS[name] is spec.load_expert_class()
        _, _, _, _, info = env.step(np.zeros(spec.action_dim))
        assert {"is_success", "success_now"} <= set(info)
    finally:
        env.close()


@pytest.mark.parametrize("name", sorted(TASKS))
def test_reset_is_deterministic_given_seed(name):
    env = make_env(name, render_mode=None)
    try:
        a, _ = env.reset(seed=11)
        b, _ = env.reset(seed=11)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
        c, _ = env.reset(seed=12)
        assert not np.array_equal(a["point_cloud"], c["point_cloud"])
    finally:
        env.close()


def test_specs_check_themselves():
    spec = TASKS["PickObject-v0"]
    assert spec.state_dim == 21 and spec.action_dim == 4 and spec.point_channels == 9
    assert spec.action_names == ["arm.0", "arm.1", "arm.2", "gripper.0"]
    fields = {k: getattr(spec, k) for k in spec.__dataclass_fields__}
    with pytest.raises(ValueError, match="exactly once"):
        TaskSpec(**{**fields, "action_groups": {"arm": (0, 1, 2), "gripper": (2,)}})
    with pytest.raises(ConfigError, match="frame"):
        TaskSpec(**{**fields, "frames": ("world", "hand")})
    with pytest.raises(ConfigError, match="robot_classes"):
        TaskSpec(**{**fields, "robot_classes": ("robot",)})  # PickObject's robot is "arm" and "gripper"
    with pytest.raises(TypeError):
        spec.action_groups["base"] = (4,)  # read-only
    with pytest.raises(ConfigError, match="unknown task .*PickObject-v0"):
        task_spec("PickCube-v9")


@pytest.mark.parametrize("name", sorted(TASKS))
def test_the_dense_reward_rises_stage_by_stage_along_the_experts_episode(name):
    """The scripted expert succeeds on a training episode; the reward's mean over each stretch between
    stages (start -> first stage -> ... -> success) rises from stretch to stretch, and it is 1 at success."""
    env = make_env(name, render_mode=None)
    try:
        env.reset(seed=3)
        raw = env.unwrapped
        expert = EXPERTS[name](raw)
        expert.reset()
        rewards, terminated = [], False
        while not terminated and len(rewards) < raw.task_spec.episode_steps:
            _, reward, terminated, _, _ = env.step(expert.act())
            rewards.append(reward)
        stages = raw.episode_stages()
        assert terminated and all(step is not None for step in stages.values()), stages
        bounds = [0, *stages.values()]
        means = [np.mean(rewards[a:b]) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]
        assert len(means) >= 3 and all(a < b for a, b in zip(means[:-1], means[1:], strict=False)), means
        assert rewards[-1] == 1.0
    finally:
        env.close()


def test_a_dataset_repo_id_names_its_task_only_in_fm_ils_namespace():
    from fm_il.tasks import task_of_repo_id

    for name, spec in TASKS.items():
        assert task_of_repo_id(spec.repo_id) == name and spec.repo_id.endswith(f"/{name}")
    assert task_of_repo_id("someone/PickObject-v0") is None and task_of_repo_id("fm_il/PickCube-v0") is None
    assert task_of_repo_id("") is None
