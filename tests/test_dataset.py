import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from fm_il_data_gen.generate import PROGRESS_FILE, generate_dataset


def test_dataset_loads_with_plain_lerobot_dataset(tiny_dataset):
    ds = LeRobotDataset("any/name", root=tiny_dataset)
    assert ds.num_episodes == 2
    item = ds[0]
    assert tuple(item["observation.point_cloud"].shape) == (1200, 9)
    assert tuple(item["observation.state"].shape) == (21,)
    assert tuple(item["action"].shape) == (4,)
    for f in ("world", "base", "ee", "target"):
        assert tuple(item[f"observation.pose.{f}"].shape) == (7,)
    assert item["task"].startswith("Pick up")
    # only successful episodes are stored: each one ends in success
    success = np.asarray(ds.hf_dataset["next.success"]).reshape(-1)
    ends = np.asarray(ds.hf_dataset["episode_index"])
    for ep in range(2):
        assert success[ends == ep][-1]
    # the stored cloud is in the capture frame and not normalised: points lie above the table
    assert float(item["observation.point_cloud"][:, 2].min()) > 0.4


def test_refuses_to_overwrite(tiny_dataset):
    with pytest.raises(FileExistsError, match="--resume"):
        generate_dataset("PickObject-v0", tiny_dataset, n_episodes=2, progress=False)


def test_resume_appends_and_checks_settings(tmp_path):
    root = tmp_path / "ds"
    generate_dataset("PickObject-v0", root, n_episodes=1, seed=3, progress=False)
    with pytest.raises(ValueError, match="seed"):
        generate_dataset("PickObject-v0", root, n_episodes=2, seed=4, resume=True, progress=False)
    res = generate_dataset("PickObject-v0", root, n_episodes=2, seed=3, resume=True, progress=False)
    assert res.episodes == 2
    assert LeRobotDataset("x/y", root=root).num_episodes == 2
    with pytest.raises(ValueError, match="unknown task"):
        generate_dataset("OpenFridge-v0", tmp_path / "other", n_episodes=1, progress=False)


def test_interrupt_then_resume_gives_a_valid_dataset(tmp_path):
    root = tmp_path / "ds"
    cmd = [
        sys.executable,
        "-m",
        "fm_il.cli",
        "generate",
        "--episodes",
        "4",
        "--root",
        str(root),
        "--chunk-size",
        "1",
    ]
    proc = subprocess.Popen(
        cmd, env={**os.environ, "HF_HUB_OFFLINE": "1"}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    progress = root / "meta" / PROGRESS_FILE
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if progress.exists() and json.loads(progress.read_text())["episodes"] >= 1:
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    out = proc.communicate(timeout=300)[0].decode()
    assert proc.returncode == 130, out[-2000:]
    assert "--resume" in out
    done = json.loads(progress.read_text())["episodes"]
    assert 1 <= done < 4
    assert LeRobotDataset("x/y", root=root).num_episodes == done  # what was written is intact
    subprocess.run(
        cmd + ["--resume"], check=True, env={**os.environ, "HF_HUB_OFFLINE": "1"}, capture_output=True
    )
    ds = LeRobotDataset("x/y", root=root)
    assert ds.num_episodes == 4
    assert sorted(set(np.asarray(ds.hf_dataset["episode_index"]).tolist())) == [0, 1, 2, 3]


def test_a_run_without_any_success_leaves_nothing_behind(tmp_path, monkeypatch):
    import fm_il_data_gen.generate as gen

    monkeypatch.setattr(gen, "_record_episode", lambda *a, **k: None)  # the expert fails every attempt
    root = tmp_path / "ds"
    with pytest.raises(RuntimeError, match="only 0 successful episodes in 3 attempts"):
        gen.generate_dataset("PickObject-v0", root, n_episodes=1, max_attempts=3, progress=False)
    assert not root.exists()  # so the same command can simply be rerun
