"""OpenCabinetDoor / OpenCabinetDrawer: reset, step, success only after the hold, determinism by seed,
placement, the target's classes, the expert."""

import mujoco
import numpy as np
import pytest
from rollouts import expert_episode
from scene_checks import assert_clean_reset

from fm_il.envs.open_cabinet import ROBOT_DISTANCE, OpenCabinetDoorEnv, OpenCabinetDrawerEnv
from fm_il.errors import ConfigError
from fm_il.pointcloud import N_POINTS


@pytest.fixture(scope="module", params=[OpenCabinetDoorEnv, OpenCabinetDrawerEnv], ids=["door", "drawer"])
def env(request):
    e = request.param(split="train", render_mode=None)
    yield e
    e.close()


def test_reset_and_step_match_the_spec(env):
    spec = env.task_spec
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert obs["point_cloud"].shape == (N_POINTS, spec.point_channels) and obs["agent_pos"].shape == (
        spec.state_dim,
    )
    assert env.cabinet.parts[env.target].kind == env.part_kind and info["open_amount"] == 0.0
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs) and 0.0 <= reward <= 1.0 and not terminated
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(4))


def test_robot_starts_in_front_of_the_cabinet_facing_it(env):
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        base = obs["pose.base"]
        distance = np.linalg.norm(base[:2])
        assert ROBOT_DISTANCE[0] - 1e-6 <= distance <= ROBOT_DISTANCE[1] + 1e-6 and base[0] > 0
        yaw = 2 * np.arctan2(base[6], base[3])
        towards_cabinet = np.arctan2(-base[1], -base[0])
        assert abs(np.angle(np.exp(1j * (yaw - towards_cabinet)))) <= 0.05 * np.pi + 1e-6


def test_forcing_the_target_open_succeeds_only_after_the_hold(env):
    env.reset(seed=4)
    env.data.qpos[env._target_qpos] = env.model.jnt_range[env._target_joint, 1]
    steps, terminated = 0, False
    while not terminated and steps < env.task_spec.hold_steps + 3:
        *_, terminated, _, info = env.step(np.zeros(env.task_spec.action_dim))
        steps += 1
    assert terminated and info["is_success"] and steps == env.task_spec.hold_steps
    stages = env.episode_stages()
    assert stages["open"] == 1 and stages["hold"] == env.task_spec.hold_steps


def test_the_target_part_gets_its_own_classes(env):
    env.reset(seed=0, options={"cabinet_index": 0})
    for part in env.cabinet.part_indices(env.part_kind):
        env.reset(seed=0, options={"cabinet_index": 0, "part_index": part})
        classes = env._geom_class
        handle = [env.model.geom(g).name for g in np.flatnonzero(classes == 0)]
        assert handle and all(n.startswith(f"cabinet/{env.part_kind}_{part}_handle") for n in handle)
        target = {env.model.body(env.model.geom_bodyid[g]).name for g in np.flatnonzero(classes == 1)}
        assert target == {f"cabinet/{env.part_kind}_{part}"}


@pytest.mark.parametrize("name", ["OpenCabinetDoor-v0", "OpenCabinetDrawer-v0"])
def test_expert_opens_the_target_on_registered_envs(name):
    from fm_il.envs import make_env
    from fm_il.experts import EXPERTS

    env = make_env(name, split="test", camera_height=8, camera_width=8, render_mode=None)  # few rays: fast
    try:
        expert = EXPERTS[name](env.unwrapped)
        for seed in range(3):
            assert expert_episode(env, expert, seed)["is_success"], seed
            stages = list(env.unwrapped.episode_stages().values())
            assert None not in stages and stages == sorted(stages)
    finally:
        env.close()


def test_hundred_random_resets_are_finite_and_free_of_interpenetration(env):
    for seed in range(100):
        assert_clean_reset(env, seed, max_depth=0.005, object_attr="cabinet")


def test_every_camera_back_projects_onto_the_floor_plane(env):
    """Each head camera's rays that end on the floor give points at z = 0 (intrinsics and pose agree)."""
    from fm_il.pointcloud import RayCastCamera

    env.reset(seed=1)
    floor = env.model.geom("floor").id
    for name in env.camera_names:
        capture = RayCastCamera(env.model, name, 24, 60).capture(env.data)
        on_floor = capture.points[capture.geom_ids == floor]
        assert len(on_floor) > 100
        np.testing.assert_allclose(on_floor[:, 2], 0.0, atol=1e-6)


def test_every_class_keeps_50_distinct_points_at_the_start(env):
    """At the start pose (the farthest from the handle) every class has >= 50 distinct points; the handle
    gets them from the cameras' fovea."""
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        cloud = obs["point_cloud"]
        classes = np.argmax(cloud[:, 6:], axis=1)
        for k, name in enumerate(env.task_spec.seg_classes):
            distinct = len(np.unique(cloud[classes == k][:, :3], axis=0))
            assert distinct >= 50, (seed, name, distinct)


def test_cameras_see_the_same_world_points_from_the_same_pose(env):
    """Camera fusion: turn the robot by 120 degrees about its head and camera_1 takes camera_0's place: it
    sees the same world points (same rays; positions within float rounding; a ray grazing an edge may flip)."""
    from fm_il.pointcloud import RayCastCamera

    env.reset(seed=2)
    m, d = env.model, env.data
    first = RayCastCamera(m, env.camera_names[0], 24, 60).capture(d)
    first_pos = d.cam_xpos[m.camera(env.camera_names[0]).id].copy()
    head = d.xpos[m.body("robot/head").id][:2].copy()
    x, y, yaw = d.qpos[env.robot.base.qpos]
    turn = -2 * np.pi / 3
    c, s = np.cos(turn), np.sin(turn)
    offset = np.array([x, y]) - head  # rotate the base's position about the head's vertical axis
    d.qpos[env.robot.base.qpos] = [*(head + np.array([c * offset[0] - s * offset[1], s * offset[0] + c * offset[1]])),
                                   yaw + turn]  # fmt: skip
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.cam_xpos[m.camera(env.camera_names[1]).id], first_pos, atol=1e-9)
    second = RayCastCamera(m, env.camera_names[1], 24, 60).capture(d)
    robot = env._geom_class == env.task_spec.seg_classes.index("robot")  # turns with the cameras: left out
    first, second = (
        type(c)(c.points[~robot[c.geom_ids]], c.geom_ids[~robot[c.geom_ids]]) for c in (first, second)
    )
    assert len(first.points) > 100  # (the arm, turned away, uncovers some floor: the counts differ a little)
    gaps = np.linalg.norm(second.points[:, None] - first.points[None], axis=-1)
    nearest = gaps.argmin(axis=1)
    matched = gaps[np.arange(len(nearest)), nearest] < 1e-6
    assert matched.mean() > 0.95
    np.testing.assert_array_equal(second.geom_ids[matched], first.geom_ids[nearest[matched]])


def test_camera_mount_option_reaches_the_env_through_the_lerobot_config():
    from fm_il.envs import make_env
    from fm_il.envs.lerobot_env import FrameMiningEnvConfig
    from fm_il.envs.mobile_robot import CAMERA_MOUNTS

    cfg = FrameMiningEnvConfig(task="OpenCabinetDrawer-v0", camera_mount="base")
    kwargs = {k: v for k, v in cfg.gym_kwargs.items() if k != "max_episode_steps"}
    env = make_env(cfg.task, **{**kwargs, "render_mode": None})
    try:
        env.reset(seed=0)
        raw = env.unwrapped
        heights = [raw.data.cam_xpos[raw.model.camera(c).id][2] for c in raw.camera_names]
        np.testing.assert_allclose(heights, CAMERA_MOUNTS["base"], atol=1e-6)
    finally:
        env.close()
    with pytest.raises(ConfigError, match="camera_mount"):
        FrameMiningEnvConfig(task="PickObject-v0", camera_mount="base")
