"""End to end through the real LeRobot CLIs: tiny dataset -> lerobot-train -> lerobot-eval."""

import json
import os
import subprocess
from pathlib import Path

import pytest

from fm_il.tasks import TASKS
from fm_il_apps.commands import console_script


def test_train_then_eval_with_lerobot_clis(tiny_dataset, tmp_path):
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    train_dir = tmp_path / "train"
    trained = subprocess.run(
        [console_script("lerobot-train"), "--policy.type=fm_pointnet", "--policy.frame=ee",
         "--dataset.repo_id=fm_il/PickObject-v0", f"--dataset.root={tiny_dataset}", "--policy.device=cpu",
         "--policy.push_to_hub=false", "--steps=4", "--batch_size=4", "--num_workers=0", "--save_freq=4",
         "--log_freq=2", f"--output_dir={train_dir}", "--wandb.enable=false"],
        check=True, env=env, capture_output=True,
    )  # fmt: skip
    assert b"libtorchcodec" not in trained.stderr  # a quiet start (fm_il.video_backend)
    model = train_dir / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((model / "config.json").read_text())
    assert config["type"] == "fm_pointnet" and config["frame"] == "ee"
    pre = json.loads((model / "policy_preprocessor.json").read_text())
    assert "fm_il_frame_transform" in [s.get("registry_name") for s in pre["steps"]]

    eval_args = [f"--policy.path={model}", "--env.type=frame_mining", "--env.task=PickObject-v0",
                 "--env.episode_length=30", "--eval.n_episodes=3", "--eval.batch_size=2", "--policy.device=cpu",
                 "--seed=7"]  # fmt: skip
    eval_dir = tmp_path / "eval"
    evaluated = subprocess.run([console_script("lerobot-eval"), *eval_args, f"--output_dir={eval_dir}"],
                               check=True, env=env, capture_output=True)  # fmt: skip
    assert b"Traceback" not in evaluated.stderr
    info = json.loads(Path(eval_dir / "eval_info.json").read_text())
    overall = info.get("overall", info)
    assert overall["n_episodes"] == 3
    successes = info["per_task"][0]["metrics"]["successes"]
    assert len(successes) == 3 and overall["pc_success"] == 100.0 * sum(successes) / 3  # the episodes' own
    assert list((eval_dir / "videos").rglob("*.mp4"))

    # fm-il eval: the same evaluation (same episodes, same outcome), plus where each episode stopped.
    stages_dir = tmp_path / "eval_stages"
    subprocess.run([console_script("fm-il"), "eval", *eval_args, f"--output_dir={stages_dir}"],
                   check=True, env=env, capture_output=True)  # fmt: skip
    staged = json.loads(Path(stages_dir / "eval_info.json").read_text())
    assert staged["per_task"][0]["metrics"]["successes"] == info["per_task"][0]["metrics"]["successes"]
    assert staged["per_task"][0]["metrics"]["sum_rewards"] == info["per_task"][0]["metrics"]["sum_rewards"]
    block = staged["fm_il_stages"]
    assert block["stages"] == list(TASKS["PickObject-v0"].stages)
    assert [e["seed"] for e in block["per_episode"]] == [7, 8, 9]  # the second rollout batch is cut to 1
    for e in block["per_episode"]:
        assert e["success"] == (e["stages"]["hold"] is not None)
        assert all(1 <= step <= 30 for step in e["stages"].values() if step is not None)
    assert sum(block["breakdown"]["first_missed_stage"].values()) == 3


@pytest.mark.parametrize(
    ("task", "policy", "frames"),
    [("OpenCabinetDrawer-v0", "frameminer_ma", "[base,ee,target]"),
     ("PushChair-v0", "frameminer_tg", "[base,ee_left,ee_right]")],
)  # fmt: skip
def test_mobile_task_through_generate_train_and_eval(tmp_path, task, policy, frames):
    """A mobile task: fm-il generate (2 demos) -> fm-il train (3 steps; FM-TG reads the dual-arm robot's
    action groups from the dataset) -> fm-il eval through LeRobot's env factory, with a video and the
    task's stages."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    fm_il = console_script("fm-il")
    data = tmp_path / "tiny"
    subprocess.run([fm_il, "generate", "--task", task, "--episodes", "2", "--root", str(data)],
                   check=True, env=env, capture_output=True)  # fmt: skip
    train_dir = tmp_path / "train"
    subprocess.run(
        [fm_il, "train", f"--policy.type={policy}", f"--policy.frames={frames}",
         f"--dataset.repo_id=fm_il/{task}", f"--dataset.root={data}", "--policy.device=cpu",
         "--policy.push_to_hub=false", "--steps=3", "--batch_size=4", "--save_freq=3", "--log_freq=1",
         f"--output_dir={train_dir}", "--wandb.enable=false"],
        check=True, env=env, capture_output=True,
    )  # fmt: skip
    model = train_dir / "checkpoints" / "last" / "pretrained_model"
    eval_dir = tmp_path / "eval"
    subprocess.run(
        [fm_il, "eval", f"--policy.path={model}", "--env.type=frame_mining", f"--env.task={task}",
         "--env.episode_length=10", "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.device=cpu",
         "--seed=3", f"--output_dir={eval_dir}"],
        check=True, env=env, capture_output=True,
    )  # fmt: skip
    info = json.loads(Path(eval_dir / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    assert info["fm_il_stages"]["stages"] == list(TASKS[task].stages)
    config = json.loads((model / "config.json").read_text())
    if policy == "frameminer_tg":
        assert config["action_groups"] == {g: list(i) for g, i in TASKS[task].action_groups.items()}
    assert list((eval_dir / "videos").rglob("*.mp4"))
