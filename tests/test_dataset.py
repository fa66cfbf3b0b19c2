import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from fm_il.errors import ConfigError
from fm_il.generate import PROGRESS_FILE, generate_dataset
from fm_il.pointcloud import N_POINTS


def test_dataset_loads_with_plain_lerobot_dataset(tiny_dataset):
    ds = LeRobotDataset("any/name", root=tiny_dataset)
    assert ds.num_episodes == 2
    item = ds[0]
    assert tuple(item["observation.point_cloud"].shape) == (N_POINTS, 9)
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
    with pytest.raises(ConfigError, match="seed"):
        generate_dataset("PickObject-v0", root, n_episodes=2, seed=4, resume=True, progress=False)
    res = generate_dataset("PickObject-v0", root, n_episodes=2, seed=3, resume=True, progress=False)
    assert res.episodes == 2
    assert LeRobotDataset("x/y", root=root).num_episodes == 2
    with pytest.raises(ConfigError, match="unknown task"):
        generate_dataset("OpenFridge-v0", tmp_path / "other", n_episodes=1, progress=False)


def test_resume_keeps_the_expert_that_began_the_dataset_when_the_default_changes(tmp_path, monkeypatch):
    from fm_il import generate as gen

    root = tmp_path / "ds"
    generate_dataset("PickObject-v0", root, n_episodes=1, seed=3, progress=False, expert="scripted")
    monkeypatch.setattr(gen, "default_expert", lambda task: "rl")  # e.g. an RL expert shipped since
    res = generate_dataset("PickObject-v0", root, n_episodes=2, seed=3, resume=True, progress=False)
    assert (
        res.episodes == 2 and json.loads((root / "meta" / PROGRESS_FILE).read_text())["expert"] == "scripted"
    )
    with pytest.raises(ConfigError, match="expert='scripted', not 'rl'"):  # naming another expert is refused
        generate_dataset(
            "PickObject-v0", root, n_episodes=3, seed=3, resume=True, progress=False, expert="rl"
        )


def test_interrupt_then_resume_gives_a_valid_dataset(tmp_path):
    root = tmp_path / "ds"
    cmd = [
        sys.executable,
        "-m",
        "fm_il_apps.cli",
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
    import fm_il.generate as gen

    monkeypatch.setattr(gen, "_record_episode", lambda *a, **k: None)  # the expert fails every attempt
    root = tmp_path / "ds"
    with pytest.raises(RuntimeError, match="only 0 successful episodes in 3 attempts"):
        gen.generate_dataset("PickObject-v0", root, n_episodes=1, max_attempts=3, progress=False)
    assert not root.exists()  # so the same command can simply be rerun


class _RecordingEnv:
    """A stand-in env that records the actions it executes and ends after five steps with success."""

    def __init__(self):
        self.executed = []

    def reset(self, seed=None):
        self.executed = []
        return self._obs(), {}

    def _obs(self):
        return {"point_cloud": np.zeros((4, 9), np.float32), "agent_pos": np.zeros(3, np.float32),
                "goal_pos": np.zeros(3, np.float32), "pose.world": np.zeros(7, np.float32)}  # fmt: skip

    def step(self, action):
        self.executed.append(action)
        done = len(self.executed) == 5
        return self._obs(), 0.0, done, False, {"is_success": done}


class _ConstantExpert:
    def reset(self):
        pass

    def act(self):
        return np.array([0.5, -0.2, 0.0, 1.0], np.float32)


def test_action_noise_perturbs_what_runs_and_records_the_experts_action():
    from fm_il.generate import _record_episode

    env, expert = _RecordingEnv(), _ConstantExpert()
    frames = _record_episode(env, expert, seed=3, task_text="t", action_noise=0.2)
    executed = np.stack(env.executed)
    for f in frames:  # the label is the expert's action ...
        np.testing.assert_array_equal(f["action"], expert.act())
    assert np.abs(executed - expert.act()).max() > 0.05  # ... what ran was perturbed, within the bounds
    assert executed.min() >= -1.0 and executed.max() <= 1.0 and np.all(executed[:, 3] <= 1.0)
    again = _RecordingEnv()
    _record_episode(again, expert, seed=3, task_text="t", action_noise=0.2)
    np.testing.assert_array_equal(np.stack(again.executed), executed)  # seeded per episode
    clean = _RecordingEnv()
    _record_episode(clean, expert, seed=3, task_text="t")
    np.testing.assert_array_equal(np.stack(clean.executed), np.tile(expert.act(), (5, 1)))


def test_resume_refuses_another_action_noise(tmp_path):
    root = tmp_path / "noisy"
    generate_dataset("PickObject-v0", root, n_episodes=1, seed=0, progress=False, action_noise=0.05)
    with pytest.raises(ConfigError, match="action_noise"):
        generate_dataset("PickObject-v0", root, n_episodes=2, seed=0, progress=False, resume=True)
