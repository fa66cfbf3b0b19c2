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
    assert info["depth_unit"] == "mm" and len(info["intrinsics"]) == 6 and len(info["extrinsics"]) == 7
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
        # within the depth's millimetre rounding (uint16 mm, as a RealSense reports it), far below the rays' spacing
        assert d.min(1).values.max() < 1e-3
        torch.testing.assert_close(ours[nearest, 3:6], sim[:, 3:6], atol=1 / 255 + 1e-6, rtol=0)
        assert to_cloud.observation(obs)[POINT_CLOUD_KEY].shape == (1, 256, 6)


def test_lerobot_train_and_eval_build_the_cloud_from_rgbd(datasets, tmp_path):
    """The user's path: `lerobot-train` on the RGB-D dataset (the policy's preprocessor gets the kinematics
    and depth-to-cloud steps from the dataset's features), then `lerobot-eval` on the env's RGB-D observation."""
    import os
    import subprocess

    from fm_il_apps.commands import console_script

    rgbd, _ = datasets
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    train_dir = tmp_path / "train"
    subprocess.run(
        [console_script("lerobot-train"), "--policy.type=frameminer_ma", "--policy.frames=[base,ee]",
         f"--dataset.repo_id=fm_il/{TASK}", f"--dataset.root={rgbd}", "--policy.device=cpu", "--policy.rgbd_points=128",
         "--policy.push_to_hub=false", "--steps=2", "--batch_size=2", "--num_workers=0", "--save_freq=2",
         f"--output_dir={train_dir}", "--wandb.enable=false"],
        check=True, env=env, capture_output=True,
    )  # fmt: skip
    model = train_dir / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((model / "config.json").read_text())
    assert config["rgbd"]["kinematics"]["task"] == TASK and list(config["rgbd"]["cameras"]) == ["third_view"]
    assert config["input_features"][POINT_CLOUD_KEY]["shape"] == [128, 6]
    steps = [
        s.get("registry_name") for s in json.loads((model / "policy_preprocessor.json").read_text())["steps"]
    ]
    assert (
        steps.index("fm_il_kinematics")
        < steps.index("fm_il_depth_to_cloud")
        < steps.index("fm_il_frame_transform")
    )

    args = [console_script("lerobot-eval"), f"--policy.path={model}", "--env.type=frame_mining", f"--env.task={TASK}",
            "--env.episode_length=4", "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.device=cpu", "--seed=7"]  # fmt: skip
    subprocess.run([*args, "--env.observation=rgbd", f"--output_dir={tmp_path / 'eval'}"], check=True, env=env,
                   capture_output=True)  # fmt: skip
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    wrong = subprocess.run(
        [*args, f"--output_dir={tmp_path / 'eval_pc'}"], env=env, capture_output=True, text=True
    )
    assert wrong.returncode != 0 and "--env.observation=rgbd" in wrong.stderr


def test_a_dataset_without_calibration_or_robot_model_gives_a_named_error(datasets):
    from lerobot_policy_fm_il.frameminer_ma.configuration_frameminer_ma import FrameMinerMAConfig

    rgbd, _ = datasets
    features = json.loads((rgbd / "meta" / "info.json").read_text())["features"]
    no_extrinsics = json.loads(json.dumps(features))
    del no_extrinsics[depth_key("third_view")]["info"]["extrinsics"]
    with pytest.raises(
        ConfigError, match=r"observation.images.third_view_depth has no extrinsics .*optical frame"
    ):
        FrameMinerMAConfig(device="cpu").set_dataset_feature_metadata(no_extrinsics)
    no_model = json.loads(json.dumps(features))
    del no_model[JOINTS_KEY]["info"]
    with pytest.raises(ConfigError, match=r"observation.joints with its robot model"):
        FrameMinerMAConfig(device="cpu").set_dataset_feature_metadata(no_model)
    cfg = FrameMinerMAConfig(device="cpu")
    cfg.set_dataset_feature_metadata(features)
    assert cfg.rgbd["cameras"]["third_view"]["pose"] is not None  # the third-view camera stands in the world
