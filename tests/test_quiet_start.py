"""A quiet, helpful start: no torchcodec loader traceback, and config errors that name the bad value."""

import os
import subprocess
import sys

import pytest

from fm_il.video_backend import torchcodec_loads
from fm_il_apps.commands import console_script

ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}
TRACEBACK_MARKERS = ("Traceback", "libtorchcodec", "FFmpeg version")

LOAD_DATASET = """
import lerobot_policy_fm_il  # what LeRobot's plugin discovery imports first
from lerobot.configs.default import DatasetConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.import_utils import get_safe_default_video_backend
DatasetConfig(repo_id="fm_il/PickObject-v0")
ds = LeRobotDataset("fm_il/PickObject-v0", root={root!r})
print(get_safe_default_video_backend(), ds._video_backend, ds.num_episodes)
"""


def test_loading_a_dataset_prints_no_torchcodec_traceback(tiny_dataset):
    """Building a dataset config and a dataset runs LeRobot's video-decoder probe; where torchcodec
    cannot load, fm-il has told Python so once and LeRobot picks PyAV without a word."""
    code = LOAD_DATASET.format(root=str(tiny_dataset))
    out = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    for marker in TRACEBACK_MARKERS:
        assert marker not in out.stderr, out.stderr[-3000:]
    assert "torchcodec" not in out.stderr
    expected = "torchcodec" if torchcodec_loads() else "pyav"
    assert out.stdout.split() == [expected, expected, "2"]


def test_without_fm_il_lerobot_alone_still_probes_loudly_here(tiny_dataset):
    """The reason for fm_il.video_backend, checked on this machine: LeRobot by itself prints the loader
    traceback wherever torchcodec is installed but cannot load."""
    if torchcodec_loads():
        pytest.skip("torchcodec loads on this machine (FFmpeg's shared libraries are installed)")
    code = "from lerobot.utils.import_utils import get_safe_default_video_backend as g; print(g())"
    out = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True)
    assert out.stdout.strip() == "pyav"
    assert "libtorchcodec" in out.stderr


@pytest.mark.parametrize(
    ("command", "args", "expected"),
    [
        ("lerobot-train", ["--policy.type=fm_pointnet", "--policy.frame=hand", "--dataset.repo_id=x"],
         r"unknown frame 'hand'; candidate frames are \['world', 'base', 'ee'"),
        ("lerobot-train", ["--policy.type=frameminer_ma", "--policy.backbone=resnet", "--dataset.repo_id=x"],
         r"unknown backbone 'resnet'; choose one of \['pointnet', 'sparse_conv'\]"),
        ("fm-il train", ["--policy.type=frameminer_ma", "--policy.mixing=max", "--dataset.repo_id=x"],
         r"unknown mixing 'max'; choose one of \["),
        ("lerobot-eval", ["--env.type=frame_mining", "--env.task=PickCube-v0", "--policy.type=fm_pointnet"],
         r"unknown task 'PickCube-v0'; fm-il tasks are \['MoveBucket-v0'"),
        ("fm-il finetune", ["--policy.path=nowhere", "--env.task=PickObject-v0", "--env.split=val"],
         r"unknown split 'val'; choose one of \['train', 'test'\]"),
    ],
)  # fmt: skip
def test_config_errors_reach_the_user_through_the_clis(command, args, expected):
    """draccus wraps a config's ValueError into "Couldn't instantiate class ..."; fm-il's ConfigError
    comes through with the bad value and the valid ones, and no torchcodec traceback comes before it."""
    import re

    program, *sub = command.split()
    out = subprocess.run([console_script(program), *sub, *args], env=ENV, capture_output=True, text=True)
    assert out.returncode != 0
    assert re.search(expected, out.stderr), out.stderr[-3000:]
    assert "Couldn't instantiate" not in out.stderr
    for marker in TRACEBACK_MARKERS[1:]:
        assert marker not in out.stderr, out.stderr[-3000:]
