"""The paper's "no robot points" ablation: ``robot_points=False`` leaves the robot out of the cloud."""

import json

import numpy as np
import pytest
import torch

from fm_il.envs import make_env
from fm_il.errors import ConfigError
from fm_il.frames import FRAME_CLOUDS_KEY, lerobot_observation
from fm_il.generate import PROGRESS_FILE, generate_dataset
from fm_il.tasks import task_spec
from lerobot_policy_fm_il.common.frame_transform import FrameTransformProcessorStep

N = 300


def robot_channels(task: str) -> list[int]:
    spec = task_spec(task)
    return [6 + spec.seg_classes.index(c) for c in spec.robot_classes]


def class_counts(cloud: np.ndarray) -> np.ndarray:
    return cloud[:, 6:].sum(0)


@pytest.mark.parametrize("task", ["PickObject-v0", "OpenCabinetDrawer-v0", "MoveBucket-v0"])
def test_robot_points_are_gone_and_their_budget_goes_to_the_other_classes(task):
    with_robot = make_env(task, n_points=N, render_mode=None).unwrapped
    without = make_env(task, n_points=N, render_mode=None, robot_points=False).unwrapped
    try:
        obs_with, _ = with_robot.reset(seed=7)
        obs, _ = without.reset(seed=7)
        cloud, full = obs["point_cloud"], obs_with["point_cloud"]
        robot = robot_channels(task)
        assert cloud.shape == full.shape == (N, task_spec(task).point_channels)  # the same input channels
        assert full[:, robot].sum() > 0  # the robot is in view, so the switch has something to remove
        assert cloud[:, robot].sum() == 0
        # Every point left is a non-robot point the cameras see with the robot in the scene: same rays,
        # same state, so the robot still hides what is behind it.
        feats, classes = with_robot.fused_point_cloud()
        seen = feats[~np.isin(classes, [c - 6 for c in robot])]
        dist = np.linalg.norm(cloud[:, None, :3] - seen[None, :, :3], axis=-1).min(1)
        assert dist.max() < 1e-5
        # the budget the robot had is shared by the others: none of them gets fewer points
        others = [k for k in range(6, cloud.shape[1]) if k not in robot]
        assert (
            class_counts(cloud)[[k - 6 for k in others]].sum()
            >= class_counts(full)[[k - 6 for k in others]].sum()
        )
        # the world is the same: the frame poses and the goal do not depend on the option
        for key in obs:
            if key != "point_cloud":
                np.testing.assert_array_equal(obs[key], obs_with[key])
        # and no frame's cloud has robot points (the policy's preprocessor re-expresses the same points)
        batch = {k: torch.as_tensor(v)[None] for k, v in lerobot_observation(obs).items()}
        frames = list(task_spec(task).frames)
        clouds = FrameTransformProcessorStep(frames=frames).observation(batch)[FRAME_CLOUDS_KEY]
        assert clouds.shape[1] == len(frames) and clouds[..., robot].abs().sum() == 0
    finally:
        with_robot.close()
        without.close()


def test_a_dataset_records_the_option_and_a_resume_must_keep_it(tmp_path):
    root = tmp_path / "no_robot"
    generate_dataset(
        "PickObject-v0", root, n_episodes=1, seed=0, n_points=64, progress=False, robot_points=False
    )
    progress = json.loads((root / "meta" / PROGRESS_FILE).read_text())
    assert progress["robot_points"] is False and progress["camera_mount"] is None
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("fm_il/PickObject-v0", root=root)
    assert ds[0]["observation.point_cloud"][:, robot_channels("PickObject-v0")].abs().sum() == 0
    with pytest.raises(ConfigError, match="robot_points=False"):
        generate_dataset(
            "PickObject-v0", root, n_episodes=2, seed=0, n_points=64, progress=False, resume=True
        )


def test_the_camera_mount_is_a_mobile_option_of_generation_too(tmp_path):
    with pytest.raises(ConfigError, match="camera-mount is an option of the mobile-robot tasks"):
        generate_dataset("PickObject-v0", tmp_path / "x", n_episodes=1, progress=False, camera_mount="base")
    assert not (tmp_path / "x").exists()


def test_the_option_reaches_the_env_through_the_lerobot_config_and_the_cli():
    from fm_il.envs.lerobot_env import FrameMiningEnvConfig
    from fm_il_apps.cli import build_parser

    cfg = FrameMiningEnvConfig(task="PickObject-v0", robot_points=False, n_points=N)
    envs = cfg.create_envs(1)[cfg.type][0]
    try:
        obs, _ = envs.reset(seed=0)
        assert obs["point_cloud"][..., robot_channels("PickObject-v0")].sum() == 0
    finally:
        envs.close()
    assert "robot_points" not in FrameMiningEnvConfig(task="PickObject-v0").gym_kwargs  # the default
    args = build_parser().parse_args(["generate", "--root", "x", "--robot-points=false"])
    assert args.robot_points is False
    with pytest.raises(SystemExit):
        build_parser().parse_args(["generate", "--root", "x", "--robot-points=maybe"])
