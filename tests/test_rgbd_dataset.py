"""An RGB-D dataset (``fm-il generate --observation rgbd``): what it holds, that plain LeRobotDataset loads it,
and that its cloud, built by the kinematics and depth-to-cloud steps, is the point-cloud dataset's."""

import json

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from fm_il.errors import ConfigError
from fm_il.frames import JOINTS_KEY, POINT_CLOUD_KEY, depth_key, image_key, pose_key
from fm_il.generate import PROGRESS_FILE, generate_dataset
from fm_il.rgbd import calibration_from_features
from lerobot_policy_fm_il.common.depth_to_cloud import DepthToCloudProcessorStep
from lerobot_policy_fm_il.common.kinematics_step import KinematicsProcessorStep

TASK = "PickObject-v0"


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("rgbd")
    generate_dataset(TASK, root / "rgbd", n_episodes=1, seed=4, progress=False, observation="rgbd")
    generate_dataset(TASK, root / "cloud", n_episodes=1, seed=4, n_points=256, progress=False)
    return root / "rgbd", root / "cloud"


def test_an_rgbd_dataset_holds_what_a_robot_records(datasets):
    rgbd, _ = datasets
    ds = LeRobotDataset(f"fm_il/{TASK}", root=rgbd)
    features = ds.meta.features
    assert POINT_CLOUD_KEY not in features and not any(k.startswith("observation.pose.") for k in features)
    assert ds.meta.depth_keys == [depth_key("third_view")]
    info = features[depth_key("third_view")]["info"]
    assert info["depth_unit"] == "m" and len(info["intrinsics"]) == 6 and len(info["extrinsics"]) == 7
    assert features[JOINTS_KEY]["names"][0] == "jaco_arm/joint_1"
    item = ds[3]
    assert item[image_key("third_view")].shape == (3, 64, 80) and item[depth_key("third_view")].shape == (
        1,
        64,
        80,
    )
    assert 100 < float(item[depth_key("third_view")].max()) < 5000  # millimetres, LeRobot's default unit
    assert json.loads((rgbd / "meta" / PROGRESS_FILE).read_text())["observation"] == "rgbd"
    with pytest.raises(ConfigError, match="observation='rgbd', not 'point_cloud'"):
        generate_dataset(TASK, rgbd, n_episodes=2, seed=4, progress=False, resume=True)


def test_its_cloud_is_the_point_cloud_datasets(datasets):
    rgbd, cloud = datasets
    ds, pc = LeRobotDataset(f"fm_il/{TASK}", root=rgbd), LeRobotDataset(f"fm_il/{TASK}", root=cloud)
    assert ds.num_frames == pc.num_frames  # the same episode: the observation does not change the simulation
    kinematics = KinematicsProcessorStep(task=TASK)
    to_cloud = DepthToCloudProcessorStep(cameras=calibration_from_features(ds.meta.features), n_points=256,
                                         min_z=0.4 + 1e-3)  # fmt: skip
    for t in (0, ds.num_frames // 2, ds.num_frames - 1):
        item = {k: v[None] if isinstance(v, torch.Tensor) else v for k, v in ds[t].items()}
        obs = kinematics.observation(item)
        ref = pc[t]
        np.testing.assert_allclose(
            obs[pose_key("ee")][0], ref[pose_key("ee")], atol=1e-5
        )  # the hand from the joints
        points, keep = to_cloud.fused(obs)
        ours, sim = points[0][keep[0]], ref[POINT_CLOUD_KEY]
        # every point the simulator sampled is one of ours (the same rays), with its colour
        d = torch.cdist(sim[:, :3].double(), ours[:, :3].double())
        nearest = d.argmin(1)
        assert d.min(1).values.max() < 1e-4
        torch.testing.assert_close(ours[nearest, 3:6], sim[:, 3:6], atol=1 / 255 + 1e-6, rtol=0)
        assert to_cloud.observation(obs)[POINT_CLOUD_KEY].shape == (1, 256, 6)
