"""A URDF robot's end-effector frame through LeRobot's own FK step (placo) and fm-il's ``fm_il_ee_pose``: a
two-link planar arm whose hand pose has a closed form, then the frame transform in that hand's frame."""

import numpy as np
import pytest
import torch

pytest.importorskip("placo", reason="LeRobot's FK step needs placo: pip install 'lerobot[kinematics]'")

from lerobot.model.kinematics import RobotKinematics  # noqa: E402
from lerobot.robots.so_follower.robot_kinematic_processor import ForwardKinematicsJointsToEEObservation  # noqa: E402

from fm_il import se3  # noqa: E402
from fm_il.frames import FRAME_CLOUDS_KEY, POINT_CLOUD_KEY, pose_key  # noqa: E402
from lerobot_policy_fm_il.common.ee_pose_step import EEPoseProcessorStep  # noqa: E402
from lerobot_policy_fm_il.common.frame_transform import FrameTransformProcessorStep  # noqa: E402

L1, L2, BASE_Z = 0.3, 0.2, 0.1
URDF = f"""<?xml version="1.0"?>
<robot name="planar2">
  <link name="base"/>
  <link name="upper"><inertial><mass value="1"/><inertia ixx="1e-3" iyy="1e-3" izz="1e-3" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="fore"><inertial><mass value="1"/><inertia ixx="1e-3" iyy="1e-3" izz="1e-3" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="tip"/>
  <joint name="shoulder" type="revolute"><parent link="base"/><child link="upper"/>
    <origin xyz="0 0 {BASE_Z}"/><axis xyz="0 0 1"/><limit lower="-3.14" upper="3.14" effort="1" velocity="1"/></joint>
  <joint name="elbow" type="revolute"><parent link="upper"/><child link="fore"/>
    <origin xyz="{L1} 0 0"/><axis xyz="0 0 1"/><limit lower="-3.14" upper="3.14" effort="1" velocity="1"/></joint>
  <joint name="tip_joint" type="fixed"><parent link="fore"/><child link="tip"/><origin xyz="{L2} 0 0"/></joint>
</robot>
"""


def closed_form(q1: float, q2: float) -> np.ndarray:
    """The tip's world pose: planar two-link arm, both joints about z."""
    yaw = q1 + q2
    pos = [L1 * np.cos(q1) + L2 * np.cos(yaw), L1 * np.sin(q1) + L2 * np.sin(yaw), BASE_Z]
    return np.r_[pos, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]


def test_lerobots_fk_step_gives_fm_il_the_hand_frame(tmp_path):
    urdf = tmp_path / "planar2.urdf"
    urdf.write_text(URDF)
    fk = ForwardKinematicsJointsToEEObservation(
        kinematics=RobotKinematics(str(urdf), target_frame_name="tip", joint_names=["shoulder", "elbow"]),
        motor_names=["shoulder", "elbow"],
    )
    to_pose = EEPoseProcessorStep(frame="ee")
    transform = FrameTransformProcessorStep(frames=["ee"])
    rng = np.random.default_rng(0)
    for q1, q2 in rng.uniform(-2.5, 2.5, (5, 2)):
        # what a LeRobot robot reports: joint positions in degrees as "<motor>.pos", and its gripper
        robot_obs = {
            "shoulder.pos": float(np.rad2deg(q1)),
            "elbow.pos": float(np.rad2deg(q2)),
            "gripper.pos": 0.0,
        }
        obs = to_pose.observation(fk.observation(dict(robot_obs)))
        pose = obs[pose_key("ee")].numpy()
        want = closed_form(q1, q2)
        np.testing.assert_allclose(pose[:3], want[:3], atol=1e-6)
        assert abs(abs(float(np.dot(pose[3:], want[3:]))) - 1.0) < 1e-6  # the same rotation (q or -q)

        # the frame transform in that hand's frame: a point at the tip reads 0, one 0.1 m ahead of it (+x) 0.1
        points = np.c_[
            se3.transform_points(se3.pose_to_matrix(want), np.array([[0.0, 0, 0], [0.1, 0, 0]])),
            np.zeros((2, 3)),
        ]
        batch = {POINT_CLOUD_KEY: torch.as_tensor(points, dtype=torch.float32)[None],
                 pose_key("ee"): obs[pose_key("ee")][None]}  # fmt: skip
        clouds = transform.observation(batch)[FRAME_CLOUDS_KEY][0, 0, :, :3]
        torch.testing.assert_close(clouds, torch.tensor([[0.0, 0, 0], [0.1, 0, 0]]), atol=1e-5, rtol=0)


def test_missing_or_bad_fk_output_gives_a_named_error():
    step = EEPoseProcessorStep()
    with pytest.raises(KeyError, match="run LeRobot's ForwardKinematicsJointsToEEObservation"):
        step.observation({"ee.x": 0.0})
    bad = dict.fromkeys(["ee.x", "ee.y", "ee.z", "ee.wx", "ee.wy"], 0.0) | {"ee.wz": float("nan")}
    with pytest.raises(ValueError, match="NaN"):
        step.observation(bad)
