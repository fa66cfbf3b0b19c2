"""Multi-process training: `accelerate launch` of `fm-il train` (the in-memory dataset) and of
`lerobot-train`, with two CPU processes joined in a gloo process group."""

import json
import os
import socket
import subprocess
import sys

import pytest

from fm_il_apps.commands import console_script

ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def accelerate_cpu_launch(n_processes: int) -> list[str]:
    """The documented command: accelerate's torchrun launcher (selected by --multi_gpu whatever the
    device); with --policy.device=cpu LeRobot's Accelerator(cpu=True) then forms a gloo group. On a free
    port: with torchrun's default (29500) a second such job on the machine cannot start its store."""
    return [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", f"--num_processes={n_processes}",
            "--num_machines=1", "--mixed_precision=no", "--dynamo_backend=no", f"--main_process_port={free_port()}"]  # fmt: skip


@pytest.mark.parametrize("entry", ["fm-il train", "lerobot-train"])
def test_two_cpu_processes_train_one_policy(entry, tiny_dataset, tmp_path):
    script = (
        ["-m", "fm_il_apps.cli", "train"] if entry == "fm-il train" else [console_script("lerobot-train")]
    )
    out = tmp_path / "run"
    try:
        run = subprocess.run(
            [*accelerate_cpu_launch(2), *script, "--policy.type=frameminer_ma", "--policy.frames=[base,ee]",
             "--dataset.repo_id=fm_il/PickObject-v0", f"--dataset.root={tiny_dataset}", "--policy.device=cpu",
             "--policy.push_to_hub=false", "--steps=3", "--batch_size=4", "--save_freq=3", "--log_freq=1",
             "--num_workers=0", f"--output_dir={out}", "--wandb.enable=false"],
            env=ENV, capture_output=True, text=True, timeout=300,
        )  # fmt: skip
    except (
        subprocess.TimeoutExpired
    ) as exc:  # say where it stopped (both ranks' last lines), not only that it did
        pytest.fail(f"{entry} with 2 processes hung; its last output:\n{(exc.stderr or b'')[-4000:]!r}")
    log = run.stdout + run.stderr
    assert run.returncode == 0, log[-4000:]
    assert "Effective batch size: 4 x 2 = 8" in log  # two processes, each its own half of every batch
    assert "step:3 smpl:24" in log  # samples counted over both processes
    if entry == "fm-il train":
        assert "held in memory (" in log  # LeRobot logs from the main process only
    model = out / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((model / "config.json").read_text())["frames"] == ["base", "ee"]


class _Run:
    def __init__(self, num_processes: int):
        self.num_processes, self.ended = num_processes, False


def _patched_end_training(monkeypatch) -> list[int]:
    """Accelerator.end_training as exit_after_distributed_training leaves it, over a recording original;
    the exit statuses it asks for."""
    from accelerate import Accelerator

    from lerobot_policy_fm_il import lerobot_train_hook

    def original(self):
        self.ended = True

    exits: list[int] = []
    monkeypatch.setattr(Accelerator, "end_training", original)
    monkeypatch.setattr(lerobot_train_hook.os, "_exit", exits.append)
    lerobot_train_hook.exit_after_distributed_training()
    lerobot_train_hook.exit_after_distributed_training()  # a second call does not wrap it twice
    return exits


def test_each_process_of_a_multi_process_run_exits_after_end_training(monkeypatch):
    """The gloo teardown deadlock (lerobot_train_hook) is avoided by leaving after LeRobot's last call."""
    from accelerate import Accelerator

    exits = _patched_end_training(monkeypatch)
    run = _Run(num_processes=2)
    Accelerator.end_training(run)
    assert run.ended and exits == [0]


def test_a_single_process_run_returns_from_end_training(monkeypatch):
    from accelerate import Accelerator

    exits = _patched_end_training(monkeypatch)
    run = _Run(num_processes=1)
    Accelerator.end_training(run)
    assert run.ended and exits == []


def test_only_a_lerobot_train_process_gets_the_exit(monkeypatch):
    from accelerate import Accelerator

    from lerobot_policy_fm_il import lerobot_train_hook

    def original(self):
        pass

    monkeypatch.setattr(Accelerator, "end_training", original)
    monkeypatch.setattr(sys, "argv", ["lerobot-eval"])
    lerobot_train_hook.exit_after_distributed_lerobot_train()
    assert Accelerator.end_training is original
    monkeypatch.setattr(sys, "argv", ["/venv/bin/lerobot-train", "--steps=3"])
    lerobot_train_hook.exit_after_distributed_lerobot_train()
    assert Accelerator.end_training is not original
