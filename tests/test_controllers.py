"""The shared low-level controllers on small MuJoCo models."""

import mujoco
import numpy as np
import pytest

from fm_il.envs.controllers import (
    BaseVelocityController,
    EndEffectorIK,
    GripperController,
    JointVelocityController,
)

HOLONOMIC_BASE = """
<mujoco>
  <option timestep="0.002" integrator="implicitfast"/>
  <worldbody>
    <body name="base">
      <joint name="x" type="slide" axis="1 0 0" damping="0"/>
      <joint name="y" type="slide" axis="0 1 0" damping="0"/>
      <joint name="yaw" type="hinge" axis="0 0 1" damping="0"/>
      <geom type="box" size="0.2 0.1 0.05" mass="10"/>
      <site name="front" pos="0.2 0 0"/>
    </body>
  </worldbody>
  <actuator>
    <velocity joint="x" kv="2000"/> <velocity joint="y" kv="2000"/> <velocity joint="yaw" kv="50"/>
  </actuator>
</mujoco>
"""

TOOL = """
<mujoco>
  <worldbody>
    <body name="tool">
      <joint name="tx" type="slide" axis="1 0 0"/> <joint name="ty" type="slide" axis="0 1 0"/>
      <joint name="tz" type="slide" axis="0 0 1"/> <joint name="rz" type="hinge" axis="0 0 1"/>
      <joint name="ry" type="hinge" axis="0 1 0"/> <joint name="rx" type="hinge" axis="1 0 0"/>
      <geom type="sphere" size="0.02"/>
      <site name="tip" pos="0.1 0 0"/>
      <body name="finger" pos="0 0.03 0">
        <joint name="f" type="slide" axis="0 1 0" range="0 0.04"/>
        <geom type="box" size="0.01 0.01 0.01"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.mark.parametrize("yaw", [0.0, np.pi / 2, -2.0])
def test_base_command_is_ego_centric(yaw):
    model = mujoco.MjModel.from_xml_string(HOLONOMIC_BASE)
    data = mujoco.MjData(model)
    data.qpos[2] = yaw
    base = BaseVelocityController(model, ("x", "y", "yaw"), max_linear=0.5, max_angular=1.0)
    forward = np.array([np.cos(yaw), np.sin(yaw)])
    left = np.array([-np.sin(yaw), np.cos(yaw)])
    np.testing.assert_allclose(base(data, np.array([1.0, 0.0, 0.0]))[:2], 0.5 * forward, atol=1e-12)
    np.testing.assert_allclose(base(data, np.array([0.0, -1.0, 0.0]))[:2], -0.5 * left, atol=1e-12)
    assert base(data, np.array([0.0, 0.0, 3.0]))[2] == 1.0  # commands are clipped to [-1, 1]
    # Driven in simulation, "forward" moves the base along its own x axis.
    for _ in range(250):
        data.ctrl[:] = base(data, np.array([1.0, 0.0, 0.0]))
        mujoco.mj_step(model, data)
    moved = data.qpos[:2].copy()
    assert np.linalg.norm(moved) > 0.2
    np.testing.assert_allclose(moved / np.linalg.norm(moved), forward, atol=1e-3)
    assert abs(data.qpos[2] - yaw) < 1e-6


def test_joint_velocity_command_scales_and_clips():
    ctrl = JointVelocityController(np.array([1.0, 2.0]))
    np.testing.assert_allclose(ctrl(np.array([0.5, -3.0])), [0.5, -2.0])


def test_ik_drives_the_site_to_its_target_pose_within_speed_limits():
    model = mujoco.MjModel.from_xml_string(TOOL)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    joints = ("tx", "ty", "tz", "rz", "ry", "rx")
    ik = EndEffectorIK(model, "tip", joints, velocity_limit=np.full(6, 0.5))
    target_pos = data.site_xpos[ik.site] + np.array([-0.05, 0.08, 0.02])
    c, s = np.cos(0.4), np.sin(0.4)
    target_rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # 0.4 rad about z
    for _ in range(300):
        qd = ik(data, target_pos, target_rot)
        assert np.all(np.abs(qd) <= 0.5 + 1e-12)  # the limit scales the whole solution
        data.qpos[:6] += qd * 0.01  # integrate the commanded joint velocities kinematically
        mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.site_xpos[ik.site], target_pos, atol=1e-4)
    np.testing.assert_allclose(data.site_xmat[ik.site].reshape(3, 3), target_rot, atol=1e-4)


def test_gripper_command_maps_to_the_joint_range():
    model = mujoco.MjModel.from_xml_string(TOOL)
    data = mujoco.MjData(model)
    grip = GripperController(model, ("f",))
    grip.set_command(1.0)
    np.testing.assert_allclose(grip.target, [0.04])
    assert grip(data)[0] == pytest.approx(min(10.0 * 0.04, 5.0))
    grip.set_command(-1.0)
    data.qpos[model.jnt_qposadr[model.joint("f").id]] = 0.02
    assert grip(data)[0] < 0 and grip.opening(data)[0] == pytest.approx(0.5)
