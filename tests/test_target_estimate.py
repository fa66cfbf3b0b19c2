"""The target frame estimated from the points (``fm_il.target_estimate``, ``fm_il_estimated_target``): rigid
motions of the scene move it with the scene, and on held-out scenes of the drawer and MoveBucket, rendered
as RGB-D along the scripted expert's episodes, it lands near the simulator's target pose."""

import numpy as np
import pytest
import torch

from fm_il import se3
from fm_il.envs import make_env
from fm_il.errors import ConfigError
from fm_il.experts import make_expert
from fm_il.frames import lerobot_observation, pose_key
from fm_il.generate import rgbd_dataset_features
from fm_il.rgbd import calibration_from_features
from fm_il.target_estimate import TargetEstimate, circle_fit, estimate_target_pose
from lerobot_policy_fm_il.common.kinematics_step import KinematicsProcessorStep
from lerobot_policy_fm_il.common.target_step import EstimatedTargetProcessorStep


def random_rigid(rng) -> torch.Tensor:
    """A yaw about the world's up and a translation (the estimate keeps z up, so only these move it rigidly)."""
    mat = np.eye(4)
    yaw = rng.uniform(-np.pi, np.pi)
    mat[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
    mat[:3, 3] = rng.uniform(-2, 2, 3)
    return torch.as_tensor(mat)


@pytest.mark.parametrize(
    "how", [TargetEstimate("goal", 0.05, "face"), TargetEstimate("base", 0.3, "toward", centre="circle")]
)
def test_the_estimate_moves_rigidly_with_the_scene(how):
    rng = np.random.default_rng(0)
    # a box front (a plane x = 1) with a handle bar in front of it, and a half cylinder (a bucket's seen side)
    face = np.c_[np.ones(2000), rng.uniform(-0.3, 0.3, 2000), rng.uniform(0.2, 0.8, 2000)]
    handle = np.c_[np.full(40, 0.95), rng.uniform(-0.08, 0.08, 40), np.full(40, 0.5)]
    angle = rng.uniform(np.pi / 2, 3 * np.pi / 2, 300)
    bucket = np.c_[2 + 0.15 * np.cos(angle), 0.15 * np.sin(angle), rng.uniform(0.0, 0.3, 300)]
    xyz = torch.as_tensor(np.r_[face, handle, bucket])
    reference = torch.tensor([0.7, 0.0, 0.5]) if how.reference == "goal" else torch.tensor([1.7, 0.0, 0.3])
    robot = torch.tensor([0.0, 0.0, 0.0]) if how.reference == "goal" else torch.tensor([1.2, 0.0, 0.0])
    pose = se3.pose_to_matrix(estimate_target_pose(xyz, reference, robot, how).double())
    for _ in range(3):
        m = random_rigid(rng)
        moved = estimate_target_pose(se3.transform_points(m, xyz), se3.transform_points(m, reference[None].double())[0],
                                     se3.transform_points(m, robot[None].double())[0], how)  # fmt: skip
        torch.testing.assert_close(se3.pose_to_matrix(moved.double()), m @ pose, atol=1e-4, rtol=0)
    if how.orient == "face":  # the handle's centroid, facing the robot across the box's front
        torch.testing.assert_close(
            pose[:3, 3], torch.tensor([0.95, 0.0, 0.5], dtype=torch.float64), atol=0.02, rtol=0
        )
        torch.testing.assert_close(
            pose[:3, 0], torch.tensor([-1.0, 0, 0], dtype=torch.float64), atol=0.05, rtol=0
        )
    else:  # the bucket's axis at its base, from half of its wall
        torch.testing.assert_close(
            pose[:3, 3], torch.tensor([2.0, 0.0, 0.0], dtype=torch.float64), atol=0.01, rtol=0
        )


def test_a_circle_fit_finds_the_axis_of_half_a_circle():
    angle = torch.linspace(0, np.pi, 50, dtype=torch.float64)
    centre, radius = circle_fit(torch.stack([0.3 + 0.2 * angle.cos(), -1 + 0.2 * angle.sin()], dim=1))
    torch.testing.assert_close(centre, torch.tensor([0.3, -1.0], dtype=torch.float64))
    assert abs(float(radius) - 0.2) < 1e-9


def _batch(obs: dict) -> dict:
    """An env's RGB-D observation as LeRobot hands it to a policy (images CHW in [0, 1], a batch of one)."""
    out = {}
    for key, value in lerobot_observation(obs).items():
        t = torch.as_tensor(np.asarray(value))
        if key.startswith("observation.images.") and not key.endswith("_depth"):
            t = t.permute(2, 0, 1).float() / 255
        out[key] = t[None]
    return out


@pytest.mark.parametrize(("task", "max_median_m"), [("OpenCabinetDrawer-v0", 0.06), ("MoveBucket-v0", 0.03)])
def test_on_held_out_scenes_the_estimate_is_near_the_true_target(task, max_median_m):
    env = make_env(task, render_mode=None, split="test", observation="rgbd")
    raw = env.unwrapped
    try:
        env.reset(seed=0)
        cameras = calibration_from_features(rgbd_dataset_features(task, env))
        kinematics = KinematicsProcessorStep(task=task)
        estimate = EstimatedTargetProcessorStep(task=task, cameras=cameras, min_z=raw.table_height + 1e-3)
        errors, headings = [], []
        for s in range(6):  # episodes stopped early, midway and late: approaching, at the part, manipulating
            obs, _ = env.reset(seed=200 + s)
            expert = make_expert(task, "scripted", raw)
            expert.reset()
            for _ in range(int((s % 3 + 0.5) / 3 * raw.task_spec.episode_steps)):
                obs, _, terminated, truncated, _ = env.step(expert.act())
                if terminated or truncated:
                    break
            est = estimate.observation(kinematics.observation(_batch(obs)))[pose_key("target")][0].double()
            true = torch.as_tensor(raw.frame_poses()["target"])
            errors.append(float((est[:3] - true[:3]).norm()))
            cos = float(se3.pose_to_matrix(est)[:3, 0] @ se3.pose_to_matrix(true)[:3, 0])
            headings.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
        print(task, "position errors (m)", np.round(errors, 3), "x-axis angles (deg)", np.round(headings, 1))
        assert np.median(errors) < max_median_m
        if (
            task == "OpenCabinetDrawer-v0"
        ):  # the drawer's front normal is its link's x axis (a bucket has none)
            assert max(headings) < 15
    finally:
        env.close()


def test_a_task_without_a_rule_or_an_observation_without_the_goal_gives_a_named_error():
    with pytest.raises(ConfigError, match="OpenCabinetDoor-v0 has no rule to estimate its target frame"):
        EstimatedTargetProcessorStep(
            task="OpenCabinetDoor-v0", cameras={"c": {"intrinsics": [1, 1, 0, 0, 1, 1]}}
        )
    step = EstimatedTargetProcessorStep(
        task="OpenCabinetDrawer-v0", cameras={"c": {"intrinsics": [1, 1, 0, 0, 1, 1]}}
    )
    with pytest.raises(KeyError, match="observation.joints"):
        step.observation({})
    with pytest.raises(ValueError, match="unknown orient 'up'"):
        TargetEstimate("goal", 0.05, orient="up")
