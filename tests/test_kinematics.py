"""Forward kinematics from the robot's reported joints equals the simulator's frame and camera poses."""

import mujoco
import numpy as np
import pytest

from fm_il import se3
from fm_il.envs import make_env
from fm_il.experts import make_expert
from fm_il.rgbd import optical_pose
from fm_il.tasks import TASKS


def assert_same_pose(a: np.ndarray, b: np.ndarray, name: str) -> None:
    np.testing.assert_allclose(a[:3], b[:3], atol=1e-9, err_msg=name)
    # q and -q are the same rotation
    np.testing.assert_allclose(se3.quat_to_matrix(a[3:]), se3.quat_to_matrix(b[3:]), atol=1e-9, err_msg=name)


@pytest.mark.parametrize("task", sorted(TASKS))
def test_frames_from_the_reported_joints_are_the_simulators(task):
    env = make_env(task, render_mode=None)
    raw = env.unwrapped
    try:
        env.reset(seed=5)
        expert = make_expert(task, "scripted", raw)
        expert.reset()
        kin = raw.kinematics()
        for step in range(40):  # along the expert's episode: the base drives, the lift and the arms move
            if step % 10 == 0:
                # the joints reported with the observation place the hands and cameras where it shows them
                poses, truth = kin.poses(raw.joint_positions()), raw.frame_poses()
                for frame in poses.keys() & truth.keys() - {"base"}:
                    assert_same_pose(poses[frame], truth[frame], f"{task} step {step}: {frame}")
                for cam in kin.cameras:
                    assert_same_pose(poses[cam], optical_pose(raw.data, raw.model.camera(cam).id), cam)
                # (the simulator's base pose reads qpos itself, one substep on: the model matches it at the
                # current joints, once the scene is placed there)
                mujoco.mj_forward(raw.model, raw.data)
                adr = [raw.model.jnt_qposadr[raw.model.joint(j).id] for j in kin.joints]
                poses, truth = kin.poses(raw.data.qpos[adr]), raw.frame_poses()
                assert {f for f in truth if f not in ("world", "target")} <= poses.keys()  # every robot frame
                for frame in poses.keys() & truth.keys():
                    assert_same_pose(poses[frame], truth[frame], f"{task} step {step}, placed: {frame}")
            env.step(expert.act())
        assert len(kin.cameras) == (3 if task_spec_mobile(task) else 0)  # the head rig; PickObject's is fixed
        with pytest.raises(ValueError, match="finite joint positions"):
            kin.poses(np.zeros(len(kin.joints) + 1))
    finally:
        env.close()


def task_spec_mobile(task: str) -> bool:
    return TASKS[task].mobile
