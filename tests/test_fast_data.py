"""The in-memory training data path: same items as LeRobotDataset, same policy as lerobot-train."""

import json
import os
import subprocess

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

from fm_il.actions import action_names, groups_from_action_names
from fm_il.fast_dataset import InMemoryLeRobotDataset
from fm_il_apps.commands import console_script

REPO = "fm_il/PickObject-v0"


@pytest.mark.parametrize("episodes", [None, [1]])
def test_items_equal_lerobot_dataset_items(tiny_dataset, episodes):
    ref = LeRobotDataset(REPO, root=tiny_dataset, episodes=episodes)
    fast = InMemoryLeRobotDataset(REPO, root=tiny_dataset, episodes=episodes)
    assert len(fast) == len(ref) and fast.num_frames == ref.num_frames
    for i in (0, len(ref) // 2, len(ref) - 1):
        a, b = ref[i], fast[i]
        assert a.keys() == b.keys()
        for k in a:
            if k == "task":
                assert a[k] == b[k]
            else:
                assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), k
    batch = next(iter(torch.utils.data.DataLoader(fast, batch_size=4)))
    assert batch["observation.point_cloud"].shape[0] == 4


@pytest.mark.parametrize("episodes", [None, [1]])
def test_action_windows_equal_lerobot_dataset_windows(tiny_dataset, episodes):
    """Action chunks (delta timestamps), padding flags at the episode ends included."""
    deltas = {"action": [i / 20 for i in range(8)], "observation.state": [-0.1, -0.05, 0.0]}
    ref = LeRobotDataset(REPO, root=tiny_dataset, episodes=episodes, delta_timestamps=deltas)
    fast = InMemoryLeRobotDataset(REPO, root=tiny_dataset, episodes=episodes, delta_timestamps=deltas)
    ends = [0, 1, len(ref) - 3, len(ref) - 1]
    if episodes is None:  # the last frame of the first episode and the first of the second
        first_len = int(ref.meta.episodes[0]["length"])
        ends += [first_len - 1, first_len]
    for i in ends:
        a, b = ref[i], fast[i]
        assert a.keys() == b.keys()
        for k in a:
            if k != "task":
                assert torch.equal(a[k], b[k]), (i, k)
    assert fast[len(ref) - 1]["action_is_pad"].sum() == 7 and fast[0]["observation.state_is_pad"].sum() == 2


def test_bad_delta_timestamps_are_refused(tiny_dataset):
    with pytest.raises(ValueError, match="observation.nope"):
        InMemoryLeRobotDataset(REPO, root=tiny_dataset, delta_timestamps={"observation.nope": [0.0]})


def test_dataset_records_action_groups(tiny_dataset):
    names = LeRobotDatasetMetadata(REPO, root=tiny_dataset).features["action"]["names"]
    assert names == ["arm.0", "arm.1", "arm.2", "gripper.0"]
    assert groups_from_action_names(names) == {"arm": [0, 1, 2], "gripper": [3]}
    assert action_names({"a": [1], "b": [0]}, 2) == ["b.0", "a.0"]
    with pytest.raises(ValueError, match="exactly once"):
        action_names({"a": [0]}, 2)
    with pytest.raises(ValueError, match="does not say its group"):
        groups_from_action_names(["x"])


def test_fm_il_train_writes_the_same_policy_as_lerobot_train(tiny_dataset, tmp_path):
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    args = ["--policy.type=frameminer_ma", "--policy.frames=[base,ee]", f"--dataset.repo_id={REPO}",
            f"--dataset.root={tiny_dataset}", "--policy.device=cpu", "--policy.push_to_hub=false", "--steps=3",
            "--batch_size=4", "--num_workers=0", "--save_freq=3", "--log_freq=1", "--wandb.enable=false",
            "--seed=7"]  # fmt: skip
    runs = {
        "lerobot": [console_script("lerobot-train"), *args, f"--output_dir={tmp_path / 'lerobot'}"],
        "fm_il": [console_script("fm-il"), "train", *args, f"--output_dir={tmp_path / 'fm_il'}"],
    }
    files = {}
    for name, cmd in runs.items():
        subprocess.run(cmd, check=True, env=env, capture_output=True)
        model = tmp_path / name / "checkpoints" / "last" / "pretrained_model"
        files[name] = {
            p.name: p.read_bytes() for p in sorted(model.iterdir()) if p.name != "train_config.json"
        }
    assert files["lerobot"].keys() == files["fm_il"].keys()
    for fname in files["lerobot"]:
        assert files["lerobot"][fname] == files["fm_il"][fname], fname
    # The policy's optimizer preset (foreach Adam) is what both runs used, and what a resume reads back.
    saved = json.loads((tmp_path / "fm_il/checkpoints/last/pretrained_model/train_config.json").read_text())
    assert saved["optimizer"]["type"] == "fm_il_adam"
    resumed = subprocess.run(
        [console_script("fm-il"), "train", f"--config_path={tmp_path / 'fm_il/checkpoints/last/pretrained_model/train_config.json'}",
         "--resume=true", "--steps=4"], env=env, capture_output=True, text=True,
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert (tmp_path / "fm_il/checkpoints/000004").is_dir()
