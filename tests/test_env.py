import gymnasium as gym
import numpy as np
import pytest

from fm_il.envs import make_env
from fm_il.envs.objects import FAMILIES, object_split
from fm_il.envs.pick_object import PICK_OBJECT
from fm_il.errors import ConfigError
from fm_il.experts import PickObjectExpert
from fm_il.pointcloud import N_POINTS


@pytest.fixture(scope="module")
def env():
    e = make_env("PickObject-v0", split="train")
    yield e
    e.close()


def test_reset_and_step_match_spaces(env):
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert obs["point_cloud"].shape == (N_POINTS, 9)
    assert set(np.unique(obs["point_cloud"][:, 6:].sum(1))) <= {1.0}  # one class per point
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    assert 0.0 <= reward <= 1.0
    assert "is_success" in info and not terminated


def test_points_above_table_and_each_class_seen(env):
    obs, _ = env.reset(seed=5)
    pc = obs["point_cloud"]
    assert pc[:, 2].min() > env.unwrapped.table_height
    assert (pc[:, 6:].sum(0) >= 50).all()


def test_frame_poses_are_what_they_claim(env):
    obs, _ = env.reset(seed=2)
    u = env.unwrapped
    np.testing.assert_allclose(obs["pose.ee"][:3], u.tcp_pos, atol=1e-6)
    np.testing.assert_allclose(obs["pose.target"][:3], u.object_pos, atol=1e-6)
    np.testing.assert_allclose(obs["pose.world"], [0, 0, 0, 1, 0, 0, 0])


def test_action_moves_the_tool(env):
    env.reset(seed=1)
    start = env.unwrapped.tcp_pos
    for _ in range(5):
        env.step(np.array([0, 0, 1.0, -1.0]))
    assert env.unwrapped.tcp_pos[2] > start[2] + 0.03


def test_expert_succeeds_and_env_reports_it(env):
    expert = PickObjectExpert(env.unwrapped)
    env.reset(seed=0)
    expert.reset()
    for _ in range(200):
        _, reward, terminated, truncated, info = env.step(expert.act())
        if terminated or truncated:
            break
    assert terminated and info["is_success"] and reward == 1.0


def test_without_end_on_success_the_episode_runs_on_and_keeps_paying():
    """RL training's envs (end_on_success=False): success does not end the episode; it goes on to the
    time limit, with the full reward while the object is held at the goal."""
    env = gym.make("fm_il/PickObject-v0", render_mode=None, observation="state", end_on_success=False)
    expert = PickObjectExpert(env.unwrapped)
    env.reset(seed=0)
    expert.reset()
    rewards, successes = [], []
    for _ in range(200):
        _, reward, terminated, truncated, info = env.step(expert.act())
        assert not terminated
        rewards.append(reward), successes.append(info["is_success"])
        if truncated:
            break
    first = successes.index(True)
    assert truncated and len(successes) == 200 and first < 190
    assert rewards[first] == rewards[first + 1] == 1.0 and successes[first + 1]


def test_expert_episode_passes_every_stage_in_order(env):
    expert = PickObjectExpert(env.unwrapped)
    env.reset(seed=4)
    expert.reset()
    assert set(env.unwrapped.episode_stages().values()) == {None}
    for _ in range(200):
        *_, terminated, truncated, info = env.step(expert.act())
        if terminated or truncated:
            break
    stages = env.unwrapped.episode_stages()
    assert list(stages) == ["reach", "grasp", "lift", "at_goal", "hold"]
    steps = list(stages.values())
    assert None not in steps and steps == sorted(steps)
    assert stages["hold"] == env.unwrapped.elapsed_steps and info["is_success"]
    env.reset(seed=4)
    assert set(env.unwrapped.episode_stages().values()) == {None}  # a new episode starts afresh


def test_stage_breakdown_counts_the_first_missed_stage():
    from fm_il_apps.evaluate import first_missed_stage, stage_breakdown

    names = ["reach", "grasp", "hold"]
    # The fifth episode succeeded without ever passing the reach test: it counts as succeeded, not as a reach
    # failure (the breakdown is of the failed episodes), and still not as having reached `reach`.
    episodes = [{"stages": {"reach": 3, "grasp": None, "hold": None}}, {"stages": {"reach": 2, "grasp": 5, "hold": 9}},
                {"stages": {"reach": None, "grasp": None, "hold": None}}, {"stages": {"reach": 1, "grasp": 4, "hold": 8}},
                {"stages": {"reach": None, "grasp": 6, "hold": 10}}]  # fmt: skip
    assert (
        first_missed_stage(episodes[0]["stages"]) == "grasp"
        and first_missed_stage(episodes[1]["stages"]) == "succeeded"
        and first_missed_stage(episodes[4]["stages"]) == "succeeded"
    )
    b = stage_breakdown(episodes, names)
    assert b["first_missed_stage"] == {"reach": 1, "grasp": 1, "hold": 0, "succeeded": 3}
    assert b["reached"] == {"reach": 3, "grasp": 3, "hold": 3} and b["fraction"]["succeeded"] == 0.6


def test_render_returns_rgb(env):
    env.reset(seed=0)
    img = env.render()
    assert img.dtype == np.uint8 and img.shape == (240, 320, 3) and img.std() > 5


def test_bad_action_and_unknown_task():
    e = make_env("PickObject-v0")
    e.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        e.step(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        e.step(np.array([0, np.nan, 0, 0]))
    with pytest.raises(ConfigError, match="unknown task"):
        make_env("PickCube-v9")


def test_object_split_is_fixed_and_disjoint():
    train, test = (
        object_split("train", PICK_OBJECT.split_sizes),
        object_split("test", PICK_OBJECT.split_sizes),
    )
    assert {o.family for o in train} == set(FAMILIES) == {o.family for o in test}
    assert not {o.parts for o in train} & {o.parts for o in test}
    assert object_split("train", PICK_OBJECT.split_sizes) == train
    with pytest.raises(ValueError, match="split"):
        object_split("val", PICK_OBJECT.split_sizes)


def test_gl_and_ray_backends_see_the_same_cloud():
    """The OpenGL depth + segmentation path back-projects to the same points as ray casting."""
    from fm_il.pointcloud import GLDepthCamera, RayCastCamera

    e = make_env("PickObject-v0", render_mode=None)
    e.reset(seed=0)
    u = e.unwrapped
    ray = RayCastCamera(u.model, "third_view", 48, 64).capture(u.data)
    gl = GLDepthCamera(u.model, "third_view", 48, 64)
    try:
        cap = gl.capture(u.data)
    finally:
        gl.close()
    assert len(cap.points) == len(ray.points)
    assert (cap.geom_ids == ray.geom_ids).mean() > 0.98
    same = cap.geom_ids == ray.geom_ids
    np.testing.assert_allclose(cap.points[same], ray.points[same], atol=2e-3)


def test_lerobot_vector_env_keeps_a_finished_episode_frozen():
    """fm-il's LeRobot env config freezes a sub-env at its episode's end (no same-step auto-reset into a
    discarded episode), so the stage record read after the rollout is that episode's."""
    from lerobot.envs.utils import NEW_ROLLOUT_OPTION, FreezeAfterEpisodeEnd

    from fm_il.envs.lerobot_env import FrameMiningEnvConfig

    vec = FrameMiningEnvConfig(split="train").create_envs(n_envs=2)["frame_mining"][0]
    try:
        assert all(isinstance(e, FreezeAfterEpisodeEnd) for e in vec.envs)
        vec.reset(seed=[0, 1], options={NEW_ROLLOUT_OPTION: True})
        expert = PickObjectExpert(vec.envs[0].unwrapped)
        done_at = None
        for t in range(200):
            action = np.stack([expert.act(), np.zeros(4, np.float32)])
            _, _, terminated, _, _ = vec.step(action)
            if terminated[0]:
                done_at = t
                break
        assert done_at is not None
        for _ in range(5):  # a terminated sub-env is auto-reset by the vector env: frozen, it is not
            vec.step(np.zeros((2, 4), np.float32))
        stages = vec.call("episode_stages")[0]
        assert stages["hold"] == done_at + 1 and vec.envs[0].unwrapped.elapsed_steps == done_at + 1
    finally:
        vec.close()
