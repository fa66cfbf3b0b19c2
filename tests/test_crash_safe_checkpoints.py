"""RL checkpoints survive SIGKILL: a residual fine-tuning killed at a checkpoint write (tests/crash_finetune.py,
inside LeRobot's save_pretrained, torch.save, a rename or a link switch), then resumed, ends bit for bit as the
uninterrupted run; `fm-il expert train` (tests/crash_expert.py) and `fm-il train` resume to whole checkpoints;
`last` and `best/` only ever name whole checkpoints."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from crash_finetune import TOTAL_ENV_STEPS
from lerobot.policies.factory import get_policy_class
from test_rl import write_checkpoint

from fm_il_apps.rl.finetune import BEST, CURVE, PRETRAINED, RUN, TRAINING_STATE
from fm_il_apps.rl.ppo import CHECKPOINTS

HARNESS = Path(__file__).with_name("crash_finetune.py")
ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}


def run_harness(bc: Path, out: Path, kill_at: int) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(HARNESS), str(bc), str(out), str(kill_at)], env=ENV,
                          capture_output=True, text=True, timeout=600)  # fmt: skip


@pytest.fixture(scope="module")
def straight(tmp_path_factory) -> tuple[Path, Path, int]:
    """The BC checkpoint, an uninterrupted run and the number of checkpoint writes it made."""
    tmp = tmp_path_factory.mktemp("ft")
    bc = write_checkpoint(tmp / "bc", "frameminer_ma", chunk_size=4, temporal_ensemble_coeff=0.01)
    run = run_harness(bc, tmp / "straight", 0)
    assert run.returncode == 0, run.stderr[-3000:]
    return bc, tmp / "straight", int(run.stdout.split("WRITES")[-1])


def assert_same_run(out: Path, ref: Path) -> None:
    a, b = (d / CHECKPOINTS / "last" for d in (out, ref))
    assert a.resolve().name == b.resolve().name == f"{TOTAL_ENV_STEPS:09d}"
    wa, wb = (get_policy_class("frameminer_ma").from_pretrained(d / PRETRAINED).state_dict() for d in (a, b))
    assert all(torch.equal(wa[k], wb[k]) for k in wb)
    sa, sb = (torch.load(d / TRAINING_STATE, weights_only=False)["algo"] for d in (a, b))
    assert sa["updates"] == sb["updates"] and all(
        torch.equal(sa["critics"][k], sb["critics"][k]) for k in sb["critics"]
    )
    strip = ("wall_s", "update")
    ca, cb = (
        [{k: v for k, v in p.items() if k not in strip} for p in json.loads((d / CURVE).read_text())]
        for d in (out, ref)
    )
    assert ca == cb
    assert json.loads((out / RUN).read_text())["best"] == json.loads((ref / RUN).read_text())["best"]
    assert (out / BEST).resolve().parent.name == (
        ref / BEST
    ).resolve().parent.name  # best/ names the same checkpoint
    assert (out / BEST / "config.json").exists()
    assert not [
        p for p in (out / CHECKPOINTS).iterdir() if p.name.startswith(".")
    ]  # no half-written folder left


@pytest.mark.parametrize("fraction", [0.6])
def test_a_kill_at_a_checkpoint_write_then_resume_ends_as_the_uninterrupted_run(straight, tmp_path, fraction):
    bc, ref, writes = straight
    out = tmp_path / "run"
    run = run_harness(bc, out, max(1, round(fraction * writes)))
    assert run.returncode == -signal.SIGKILL, run.stderr[-3000:]
    resumed = run_harness(bc, out, 0)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert_same_run(out, ref)


@pytest.mark.slow
@pytest.mark.timeout(3600)  # a kill and a resume per write: 15-30 min on 2 cores
def test_a_kill_at_every_checkpoint_write_then_resume_ends_as_the_uninterrupted_run(straight, tmp_path):
    bc, ref, writes = straight
    for kill_at in range(1, writes + 1):
        out = tmp_path / f"w{kill_at}"
        assert run_harness(bc, out, kill_at).returncode == -signal.SIGKILL
        assert run_harness(bc, out, 0).returncode == 0
        assert_same_run(out, ref)


TRAIN_HARNESS = Path(__file__).with_name("crash_train.py")


def train_harness(dataset: Path, out: Path, kill_at: int) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(TRAIN_HARNESS), str(dataset), str(out), str(kill_at)], env=ENV,
                          capture_output=True, text=True, timeout=600)  # fmt: skip


def test_bc_training_killed_at_a_checkpoint_write_resumes_from_a_whole_checkpoint(tiny_dataset, tmp_path):
    """`fm-il train` killed while writing its second checkpoint (inside LeRobot's save_checkpoint or at the
    switch of `last`): `last` still names the first, whole checkpoint, and --resume=true finishes the run
    with the weights of an uninterrupted one."""
    ref = tmp_path / "straight"
    run = train_harness(tiny_dataset, ref, 0)
    assert run.returncode == 0, run.stderr[-3000:]
    writes = int(run.stdout.split("WRITES")[-1])
    per_checkpoint = writes // 3  # three checkpoints (steps 2, 4, 6), the same writes each
    for k, kill_at in enumerate((per_checkpoint + per_checkpoint // 2,)):
        out = tmp_path / f"k{k}"
        assert train_harness(tiny_dataset, out, kill_at).returncode == -signal.SIGKILL
        assert (out / CHECKPOINTS / "last").resolve().name in ("000002", "000004")
        for step in (
            p for p in (out / CHECKPOINTS).iterdir() if p.name.isdigit()
        ):  # every visible one is whole
            assert (step / "pretrained_model" / "model.safetensors").exists(), step
            assert (step / "training_state" / "training_step.json").exists(), step
        assert train_harness(tiny_dataset, out, 0).returncode == 0
        a, b = (d / CHECKPOINTS / "last" / "pretrained_model" / "model.safetensors" for d in (out, ref))
        assert a.resolve().parent.parent.name == "000006" and a.read_bytes() == b.read_bytes()


EXPERT_HARNESS = Path(__file__).with_name("crash_expert.py")


@pytest.mark.parametrize("fraction", [0.5])
def test_expert_training_killed_at_a_checkpoint_write_resumes_to_whole_checkpoints(tmp_path, fraction):
    """``fm-il expert train`` killed inside a checkpoint write, then resumed: it ends at the same checkpoints as
    the uninterrupted run, ``last`` and ``best/`` name whole ones, no half-written folder is left."""
    from crash_expert import TOTAL_ENV_STEPS as EXPERT_STEPS

    def harness(out: Path, kill_at: int) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, str(EXPERT_HARNESS), str(out), str(kill_at)], env=ENV,
                              capture_output=True, text=True, timeout=600)  # fmt: skip

    ref = harness(tmp_path / "straight", 0)
    assert ref.returncode == 0, ref.stderr[-3000:]
    kill_at = max(1, int(fraction * int(ref.stdout.split("WRITES")[-1])))
    killed = harness(tmp_path / "run", kill_at)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    resumed = harness(tmp_path / "run", 0)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    out, straight = tmp_path / "run", tmp_path / "straight"
    names = [sorted(p.name for p in (d / CHECKPOINTS).iterdir()) for d in (out, straight)]
    assert names[0] == names[1] and f"{EXPERT_STEPS:09d}" in names[0]  # no hidden leftover either
    assert (out / CHECKPOINTS / "last").resolve().name == f"{EXPERT_STEPS:09d}"
    assert (out / "best" / "config.json").exists() and (out / "best" / "model.safetensors").exists()


def test_building_folder_replaces_whole_or_not_at_all(tmp_path: Path) -> None:
    """The one way checkpoints, shipped policies and merged datasets are written (fm_il.atomic.building_folder):
    a leftover of a killed build is not carried into the next, an exception inside leaves the old folder as it
    was, and leaving the block puts the new folder in place with nothing hidden left beside it."""
    from fm_il.atomic import building_folder

    final = tmp_path / "policy"
    final.mkdir()
    (final / "weights").write_text("old")
    leftover = tmp_path / ".policy.building"
    leftover.mkdir()
    (leftover / "stale").write_text("half")
    with pytest.raises(RuntimeError), building_folder(final) as building:
        assert not (building / "stale").exists()
        (building / "weights").write_text("new, half-written")
        raise RuntimeError("killed")
    assert (final / "weights").read_text() == "old"
    with building_folder(final) as building:
        (building / "weights").write_text("new")
    assert (final / "weights").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy"]
    with building_folder(tmp_path / "merged", suffix="merging", create=False) as building:
        assert not building.exists()
        building.mkdir()
    assert (tmp_path / "merged").is_dir()
