"""The mobile robot builder: one and two arms, the ego-centric base, the lift, the camera rig."""

import mujoco
import numpy as np
import pytest
from dm_control import mjcf

from fm_il.envs.mobile_robot import (
    CAMERA_MOUNTS,
    LIFT_RANGE,
    MAX_BASE_SPEED,
    MobileRobot,
    MobileRobotLayout,
    build_mobile_robot,
    mobile_state_layout,
)


def compile_robot(n_arms: int, camera_mount: str = "head"):
    scene = mjcf.RootElement(model="scene")
    scene.option.timestep, scene.option.integrator = 0.002, "implicitfast"
    scene.worldbody.add("geom", name="floor", type="plane", size=[5, 5, 0.1])
    scene.worldbody.attach(build_mobile_robot(n_arms, camera_mount))
    model = mujoco.MjModel.from_xml_string(scene.to_xml_string(), scene.get_assets())
    data = mujoco.MjData(model)
    robot = MobileRobot(model, MobileRobotLayout(n_arms, camera_mount))
    return model, data, robot


def drive(model, data, robot, action, seconds):
    robot.set_action(action)
    for k in range(int(seconds / model.opt.timestep)):
        if k % 5 == 0:
            robot.update_controls(data)
        mujoco.mj_step(model, data)


@pytest.mark.parametrize("n_arms", [1, 2])
def test_action_layout_state_and_poses(n_arms):
    model, data, robot = compile_robot(n_arms)
    groups = robot.layout.action_groups
    action_dim = sum(len(i) for i in groups.values())
    assert action_dim == 4 + 7 * n_arms and model.nu == action_dim + 2 * n_arms  # 3 finger actuators per hand
    assert sorted(i for idx in groups.values() for i in idx) == list(range(action_dim))
    robot.reset_pose(data, np.array([0.3, -0.2]), 0.7)
    mujoco.mj_forward(model, data)
    assert robot.state(data).shape == (sum(n for _, n in mobile_state_layout(n_arms)),)
    base = robot.base_pose(data)
    np.testing.assert_allclose(base[:3], [0.3, -0.2, 0.0])
    np.testing.assert_allclose(base[3:], [np.cos(0.35), 0, 0, np.sin(0.35)])
    for side in robot.layout.sides:
        ee = robot.ee_pose(data, side)[:3]
        forward = np.array([np.cos(0.7), np.sin(0.7)])
        assert (ee[:2] - base[:2]) @ forward > 0.2  # the hands start in front of the robot


def test_base_drives_ego_centric_and_lifts():
    model, data, robot = compile_robot(1)
    yaw = np.pi / 2
    robot.reset_pose(data, np.zeros(2), yaw)
    action = np.zeros(11)
    action[0] = 1.0  # forward
    action[3] = -1.0  # lift down, to its lowest
    drive(model, data, robot, action, 1.0)
    assert data.qpos[robot.lift_qpos] == pytest.approx(
        LIFT_RANGE[0], abs=0.01
    )  # gravity compensated, limited
    x, y, z = robot.base_pose(data)[:3]
    assert abs(x) < 0.01 and 0.9 * MAX_BASE_SPEED < y <= MAX_BASE_SPEED  # forward = +y at yaw pi/2
    action[:4] = [0.0, 1.0, 0.0, 1.0]  # left, and lift up
    drive(model, data, robot, action, 0.5)
    x2, y2, _ = robot.base_pose(data)[:3]
    assert x2 < -0.2 and abs(y2 - y) < 0.05  # left of a robot facing +y is -x
    assert data.qpos[robot.lift_qpos] > LIFT_RANGE[0] + 0.2
    action[:4] = [0.0, 0.0, 0.5, 0.0]  # turn
    drive(model, data, robot, action, 0.5)
    assert data.qpos[robot.base.qpos[2]] > yaw + 0.5


@pytest.mark.parametrize("mount", sorted(CAMERA_MOUNTS))
def test_three_cameras_120_degrees_apart_tilted_down(mount):
    model, data, robot = compile_robot(2, mount)
    robot.reset_pose(data, np.zeros(2), 0.0)
    mujoco.mj_forward(model, data)
    axes = []
    for name in robot.layout.camera_names:
        cam = model.camera(name).id
        assert data.cam_xpos[cam][2] == pytest.approx(CAMERA_MOUNTS[mount], abs=1e-6)
        axes.append(-data.cam_xmat[cam].reshape(3, 3)[:, 2])  # cameras look along their -z
    for a in axes:
        assert a[2] < -0.3  # tilted down
    headings = sorted(np.rad2deg(np.arctan2(a[1], a[0])) % 360 for a in axes)
    np.testing.assert_allclose(np.diff(headings), [120, 120], atol=1e-6)


def test_the_two_arms_rest_as_mirror_images():
    """The right arm's rest pose mirrors the left's through the robot's vertical centre plane, so the pair
    can reach symmetric targets (the two arms are the same Jaco)."""
    model, data, robot = compile_robot(2)
    robot.reset_pose(data, np.zeros(2), 0.0)
    mujoco.mj_forward(model, data)
    left, right = robot.ee_pose(data, "left_")[:3], robot.ee_pose(data, "right_")[:3]
    np.testing.assert_allclose(right, left * [1, -1, 1], atol=1e-3)
    robot_geoms = {
        g for g in range(model.ngeom) if model.body(model.geom_bodyid[g]).name.startswith("robot/")
    }
    assert not [c for c in data.contact[: data.ncon] if c.geom1 in robot_geoms and c.geom2 in robot_geoms]
