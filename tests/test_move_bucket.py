"""MoveBucket-v0 and its procedural buckets: physics, placement, success, the expert."""

import mujoco
import numpy as np
import pytest
from rollouts import expert_episode
from scene_checks import assert_clean_reset

from fm_il.envs import make_env
from fm_il.envs.buckets import BALL_RADIUS, WALL, bucket_split
from fm_il.envs.move_bucket import GOAL, MOVE_BUCKET, MoveBucketEnv
from fm_il.experts import EXPERTS


@pytest.fixture(scope="module")
def env():
    e = MoveBucketEnv(render_mode=None)
    yield e
    e.close()


def _place_bucket(env, xy, z=0.0, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
    """Put the bucket (and the ball on its bottom) at rest at ``xy``, its bottom at height ``z``."""
    d, m = env.data, env.model
    d.qpos[env._bucket_qpos : env._bucket_qpos + 7] = [*xy, z, *quat]
    mujoco.mj_forward(m, d)
    bottom = d.xpos[env._shell] + d.xmat[env._shell].reshape(3, 3) @ [0, 0, WALL + BALL_RADIUS + 1e-4]
    d.qpos[env._ball_qpos : env._ball_qpos + 7] = [*bottom, 1, 0, 0, 0]
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)


def test_split_is_fixed_disjoint_and_matches_the_spec():
    train, test = (
        bucket_split("train", MOVE_BUCKET.split_sizes),
        bucket_split("test", MOVE_BUCKET.split_sizes),
    )
    assert (len(train), len(test)) == MOVE_BUCKET.objects
    assert bucket_split("train", MOVE_BUCKET.split_sizes) == train
    assert not {(b.radius, b.height) for b in train} & {(b.radius, b.height) for b in test}
    assert all(b.radius > 2 * BALL_RADIUS for b in train + test)  # the ball fits
    with pytest.raises(ValueError, match="unknown split"):
        bucket_split("val", MOVE_BUCKET.split_sizes)


def test_reset_and_step_match_the_spec(env):
    obs, info = env.reset(seed=0)
    assert obs["point_cloud"].shape == (env.n_points, MOVE_BUCKET.point_channels)
    assert obs["agent_pos"].shape == (MOVE_BUCKET.state_dim,) == (49,)
    assert set(env.frame_poses()) == set(MOVE_BUCKET.frames)
    np.testing.assert_allclose(obs["goal_pos"], GOAL)
    assert info["ball_in_bucket"] and 0.8 <= info["distance"] <= 1.2
    _, reward, terminated, _, _ = env.step(np.zeros(18))
    assert 0.0 <= reward <= 1.0 and not terminated


def test_the_ball_stays_in_an_upright_still_bucket(env):
    for seed in range(3):
        env.reset(seed=seed)
        for _ in range(40):  # 2 s
            env.step(np.zeros(18))
            assert env.ball_in_bucket()
        assert env.bucket_tilt() < 0.01
        assert max(env.body_speed(env._shell)) < 0.01 and max(env.body_speed(env._ball)) < 0.01


def test_a_tipped_bucket_loses_its_ball(env):
    env.reset(seed=1)
    xy = env.bucket_pos()[:2]
    angle = 0.7 * np.pi  # past lying on its side: the open rim faces down
    _place_bucket(env, xy, z=0.45, quat=(np.cos(angle / 2), np.sin(angle / 2), 0.0, 0.0))
    for _ in range(30):
        env.step(np.zeros(18))
    assert not env.ball_in_bucket()


def test_hundred_random_resets_are_finite_and_free_of_interpenetration(env):
    for seed in range(100):
        assert_clean_reset(env, seed, max_depth=0.002, object_attr="bucket")
        assert np.linalg.norm(env.data.qpos[env.robot.base.qpos[:2]]) > 0.6  # clear of the platform


def test_success_only_after_the_hold(env):
    env.reset(seed=2)
    _place_bucket(env, GOAL[:2] + [0.1, 0.05], z=GOAL[2])
    for step in range(1, MOVE_BUCKET.hold_steps + 1):
        _, reward, terminated, _, info = env.step(np.zeros(18))
        assert info["success_now"], step
        assert terminated == (step == MOVE_BUCKET.hold_steps) == info["is_success"]
    assert reward == 1.0


@pytest.mark.parametrize("case", ["ball_out", "off_platform", "tilted"])
def test_what_is_not_a_success(env, case):
    env.reset(seed=2)
    if case == "off_platform":
        _place_bucket(env, GOAL[:2] + [0.6, 0.0])
    elif case == "tilted":
        tilt = 0.12 * np.pi
        _place_bucket(env, GOAL[:2], z=GOAL[2] + 0.05, quat=(np.cos(tilt / 2), np.sin(tilt / 2), 0.0, 0.0))
    else:
        _place_bucket(env, GOAL[:2], z=GOAL[2])
        d = env.data
        d.qpos[env._ball_qpos : env._ball_qpos + 3] = [0.0, 0.5, 0.5]  # beside the platform, above the floor
        mujoco.mj_forward(env.model, d)
    assert not env.evaluate()["success_now"]


def test_expert_puts_the_bucket_on_the_platform_on_the_registered_env():
    env = make_env("MoveBucket-v0", render_mode=None, n_points=64)
    expert = EXPERTS["MoveBucket-v0"](env.unwrapped)
    try:
        for seed in (0, 1):
            info = expert_episode(env, expert, seed)
            assert info["is_success"], seed
            stages = env.unwrapped.episode_stages()
            assert all(step is not None for step in stages.values()), stages
            assert info["ball_in_bucket"]
    finally:
        env.close()
