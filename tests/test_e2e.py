"""End to end through the real LeRobot CLIs: tiny dataset -> lerobot-train -> lerobot-eval."""

import json
import os
import subprocess
from pathlib import Path

from fm_il.cli import _lerobot_script


def test_train_then_eval_with_lerobot_clis(tiny_dataset, tmp_path):
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    train_dir = tmp_path / "train"
    subprocess.run(
        [_lerobot_script("lerobot-train"), "--policy.type=fm_pointnet", "--policy.frame=ee",
         "--dataset.repo_id=fm_il/PickObject-v0", f"--dataset.root={tiny_dataset}", "--policy.device=cpu",
         "--policy.push_to_hub=false", "--steps=4", "--batch_size=4", "--num_workers=0", "--save_freq=4",
         "--log_freq=2", f"--output_dir={train_dir}", "--wandb.enable=false"],
        check=True, env=env, capture_output=True,
    )  # fmt: skip
    model = train_dir / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((model / "config.json").read_text())
    assert config["type"] == "fm_pointnet" and config["frame"] == "ee"
    pre = json.loads((model / "policy_preprocessor.json").read_text())
    assert "fm_il_frame_transform" in [s.get("registry_name") for s in pre["steps"]]

    eval_dir = tmp_path / "eval"
    subprocess.run(
        [_lerobot_script("lerobot-eval"), f"--policy.path={model}", "--env.type=frame_mining",
         "--env.task=PickObject-v0", "--env.episode_length=30", "--eval.n_episodes=1", "--eval.batch_size=1",
         "--policy.device=cpu", f"--output_dir={eval_dir}"],
        check=True, env=env, capture_output=True,
    )  # fmt: skip
    info = json.loads(Path(eval_dir / "eval_info.json").read_text())
    overall = info.get("overall", info)
    assert overall["n_episodes"] == 1
    assert 0.0 <= overall["pc_success"] <= 100.0
    assert list((eval_dir / "videos").rglob("*.mp4"))
