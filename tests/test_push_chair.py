"""PushChair-v0 and its procedural swivel chairs: physics, placement, success, the expert."""

import mujoco
import numpy as np
import pytest
from rollouts import expert_episode
from scene_checks import assert_clean_reset

from fm_il.envs import make_env
from fm_il.envs.chairs import chair_split
from fm_il.envs.push_chair import GOAL_RADIUS, PUSH_CHAIR, PushChairEnv
from fm_il.experts import EXPERTS


@pytest.fixture(scope="module")
def env():
    e = PushChairEnv(render_mode=None)
    yield e
    e.close()


def test_split_is_fixed_disjoint_and_matches_the_spec():
    train, test = chair_split("train", PUSH_CHAIR.split_sizes), chair_split("test", PUSH_CHAIR.split_sizes)
    assert (len(train), len(test)) == PUSH_CHAIR.objects
    assert chair_split("train", PUSH_CHAIR.split_sizes) == train  # fixed by seed
    assert not {c.name for c in train} & {c.name for c in test}
    assert not {(c.seat_height, c.leg_length) for c in train} & {(c.seat_height, c.leg_length) for c in test}
    assert {c.n_legs for c in train} == {4, 5} and {c.arm_rests for c in train} == {True, False}
    with pytest.raises(ValueError, match="unknown split"):
        chair_split("val", PUSH_CHAIR.split_sizes)


def test_reset_and_step_match_the_spec(env):
    obs, info = env.reset(seed=0)
    assert obs["point_cloud"].shape == (env.n_points, PUSH_CHAIR.point_channels)
    assert obs["agent_pos"].shape == (PUSH_CHAIR.state_dim,) == (49,)
    assert (
        set(env.frame_poses()) == set(PUSH_CHAIR.frames) == {"world", "base", "ee_left", "ee_right", "target"}
    )
    assert PUSH_CHAIR.action_dim == 18 and list(PUSH_CHAIR.action_groups) == ["base", "left_arm", "right_arm"]
    assert info["is_success"] is False and 0.8 <= info["distance"] <= 1.2
    obs, reward, terminated, truncated, info = env.step(np.zeros(18))
    assert np.isfinite(reward) and 0.0 <= reward <= 1.0 and not terminated


def test_goal_in_the_state_is_the_goal_in_the_base_frame(env):
    obs, _ = env.reset(seed=3)
    x, y, yaw = env.data.qpos[env.robot.base.qpos]
    forward, left = obs["agent_pos"][-2:]
    goal = (
        np.array([x, y])
        + forward * np.array([np.cos(yaw), np.sin(yaw)])
        + left * np.array([-np.sin(yaw), np.cos(yaw)])
    )
    np.testing.assert_allclose(goal, obs["goal_pos"][:2], atol=1e-5)


def test_head_cameras_at_two_metres(env):
    env.reset(seed=0)
    for name in env.camera_names:
        assert env.data.cam_xpos[env.model.camera(name).id][2] == pytest.approx(2.0, abs=0.09)


def test_robot_starts_behind_the_chair_facing_it(env):
    for seed in range(10):
        env.reset(seed=seed)
        d = env.data
        seat_forward = d.xmat[env._seat_body].reshape(3, 3)[:2, 0]
        robot = d.qpos[env.robot.base.qpos]
        to_robot = robot[:2] - env.chair_xy()
        assert 1.0 <= np.linalg.norm(to_robot) <= 1.4
        assert to_robot @ seat_forward < -0.9 * np.linalg.norm(to_robot)  # behind the seat
        facing = np.array([np.cos(robot[2]), np.sin(robot[2])])
        assert facing @ (-to_robot) / np.linalg.norm(to_robot) > np.cos(0.06 * np.pi)


def _push(env, force: np.ndarray, torque: np.ndarray, steps: int) -> None:
    for _ in range(steps):
        env.data.xfrc_applied[env._seat_body, :3] = force
        env.data.xfrc_applied[env._seat_body, 3:] = torque
        env.step(np.zeros(18))
    env.data.xfrc_applied[:] = 0.0


def test_the_chair_rolls_on_its_wheels_under_a_push(env):
    env.reset(seed=1)
    start = env.chair_xy()
    wheel_dofs = [
        env.model.jnt_dofadr[env.model.joint(f"chair/wheel_{k}").id] for k in range(env.chair.n_legs)
    ]
    pushed = 0.0
    for _ in range(20):
        _push(env, np.array([40.0, 0.0, 0.0]), np.zeros(3), 1)
        pushed = max(pushed, np.abs(env.data.qvel[wheel_dofs]).max())
    moved = env.chair_xy() - start
    assert moved[0] > 0.1 and abs(moved[1]) < 0.5 * moved[0]  # it rolled along the push
    assert pushed > 1.0  # the wheels spun (rad/s)
    assert env.seat_tilt() < 0.05 * np.pi
    for _ in range(40):  # let go: rolling resistance stops it
        env.step(np.zeros(18))
    assert np.linalg.norm(env.chair_velocity()) < 0.02


def test_the_seat_swivels_on_its_column(env):
    env.reset(seed=2)
    seat_qpos = env.model.jnt_qposadr[env._seat_joint]
    base_quat = env.data.xquat[env.model.body("chair/base").id].copy()
    before = env.data.qpos[seat_qpos]
    _push(env, np.zeros(3), np.array([0.0, 0.0, 8.0]), 20)
    turned = np.angle(np.exp(1j * (env.data.qpos[seat_qpos] - before)))
    assert turned > 0.2
    base_turn = 2 * np.arccos(min(1.0, abs(base_quat @ env.data.xquat[env.model.body("chair/base").id])))
    assert base_turn < 0.5 * turned  # the seat turned on the column, not the chair on its casters


def test_hundred_random_resets_are_finite_and_free_of_interpenetration(env):
    for seed in range(100):
        assert_clean_reset(env, seed, max_depth=0.002, object_attr="chair")


def test_every_class_keeps_50_distinct_points_at_the_start(env):
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        cloud = obs["point_cloud"]
        classes = np.argmax(cloud[:, 6:], axis=1)
        for k, name in enumerate(PUSH_CHAIR.seg_classes):
            distinct = len(np.unique(cloud[classes == k][:, :3], axis=0))
            assert distinct >= 50, (seed, name, distinct)


def test_success_only_after_the_hold(env):
    env.reset(seed=4)
    d, m = env.data, env.model
    qpos = m.jnt_qposadr[m.body_jntadr[m.body("chair/").id]]
    d.qpos[qpos : qpos + 2] = [0.05, -0.03]  # the chair onto the goal, at rest
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)
    assert env.chair_distance() < GOAL_RADIUS
    for step in range(1, PUSH_CHAIR.hold_steps + 1):
        _, reward, terminated, _, info = env.step(np.zeros(18))
        assert info["success_now"], step
        assert terminated == (step == PUSH_CHAIR.hold_steps) == info["is_success"]
    assert reward == 1.0


def test_tilted_chair_is_not_a_success(env):
    env.reset(seed=4)
    d, m = env.data, env.model
    qpos = m.jnt_qposadr[m.body_jntadr[m.body("chair/").id]]
    d.qpos[qpos : qpos + 3] = [0.0, 0.0, 0.3]
    d.qpos[qpos + 3 : qpos + 7] = [np.cos(0.6), np.sin(0.6), 0.0, 0.0]  # on its side, over the goal
    mujoco.mj_forward(m, d)
    assert not env.evaluate()["success_now"]


def test_expert_pushes_the_chair_onto_the_goal_on_the_registered_env():
    env = make_env("PushChair-v0", render_mode=None, n_points=64)
    expert = EXPERTS["PushChair-v0"](env.unwrapped)
    try:
        for seed in (0, 1):
            assert expert_episode(env, expert, seed)["is_success"], seed
            stages = list(env.unwrapped.episode_stages().values())
            assert stages[0] is not None  # the hands reached the back rest
    finally:
        env.close()
