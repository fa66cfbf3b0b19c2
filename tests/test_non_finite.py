"""Non-finite values never train silently: `fm-il generate` never writes them, `fm-il train` finds any in
the whole dataset at load and names the feature, episode and frame."""

import os
import shutil
import subprocess

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from fm_il.errors import ConfigError
from fm_il.fast_dataset import InMemoryLeRobotDataset
from fm_il.frames import POINT_CLOUD_KEY
from fm_il.generate import _record_episode
from fm_il_apps.commands import console_script


def with_nan(tiny_dataset, tmp_path, row: int):
    """A copy of the tiny dataset with one NaN in the point cloud of ``row`` (written behind fm-il's back)."""
    root = tmp_path / "nan"
    shutil.copytree(tiny_dataset, root)
    path = sorted((root / "data").rglob("*.parquet"))[0]
    table = pq.read_table(path)
    clouds = table[POINT_CLOUD_KEY].to_pylist()
    clouds[row][5][0] = float("nan")
    column = pa.array(clouds, type=table.schema.field(POINT_CLOUD_KEY).type)
    table = table.set_column(table.schema.get_field_index(POINT_CLOUD_KEY), POINT_CLOUD_KEY, column)
    pq.write_table(table, path)
    frame = table["frame_index"][row].as_py()
    return root, int(table["episode_index"][row].as_py()), frame


def test_train_names_the_first_non_finite_value_at_load(tiny_dataset, tmp_path):
    root, episode, frame = with_nan(tiny_dataset, tmp_path, row=7)
    with pytest.raises(
        ConfigError, match=f"{POINT_CLOUD_KEY} is not finite at episode {episode}, frame {frame}"
    ):
        InMemoryLeRobotDataset("fm_il/PickObject-v0", root=root)
    run = subprocess.run(
        [console_script("fm-il"), "train", "--policy.type=frameminer_ma", "--policy.frames=[base,ee]",
         "--dataset.repo_id=fm_il/PickObject-v0", f"--dataset.root={root}", "--policy.device=cpu",
         "--policy.push_to_hub=false", "--steps=1", "--batch_size=2", f"--output_dir={tmp_path / 'run'}",
         "--wandb.enable=false"],
        env={**os.environ, "HF_HUB_OFFLINE": "1"}, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr[-2000:]
    assert run.stderr.strip().splitlines()[-1].startswith("fm-il train: error: dataset ")
    assert not (tmp_path / "run" / "checkpoints").exists()  # nothing trained


class _DivergingEnv:
    """An env whose observation turns NaN at its third step (a simulation that blew up)."""

    def reset(self, seed):
        self.t = 0
        return self._obs(), {}

    def _obs(self):
        cloud = np.zeros((4, 7), np.float32)
        cloud[0, 0] = np.nan if self.t >= 2 else 0.0
        return {
            "point_cloud": cloud,
            "agent_pos": np.zeros(3, np.float32),
            "goal_pos": np.zeros(3, np.float32),
        }

    def step(self, action):
        self.t += 1
        return self._obs(), 0.0, False, self.t >= 5, {"is_success": self.t >= 5}


class _Expert:
    def reset(self):
        pass

    def act(self):
        return np.zeros(2, np.float32)


def test_generate_drops_an_episode_whose_frames_are_not_finite(capsys):
    assert _record_episode(_DivergingEnv(), _Expert(), seed=3, task_text="t") is None
    assert (
        "seed 3, frame 2: ['observation.point_cloud'] not finite; episode dropped" in capsys.readouterr().out
    )
