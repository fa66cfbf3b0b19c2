"""`fm-il generate` killed with SIGKILL at any moment, inside the writer included, then resumed: the dataset
an uninterrupted run writes, episode for episode, and one LeRobot loads (tests/crash_generate.py kills)."""

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from crash_generate import N_POINTS, TASK
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from fm_il.generate import PROGRESS_FILE, generate_dataset
from fm_il.journal import journal_dir

EPISODES, CHUNK = 5, 2
HARNESS = Path(__file__).with_name("crash_generate.py")
ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}


def run_harness(root: Path, kill_at: int) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(HARNESS), str(root), str(EPISODES), str(CHUNK), str(kill_at)],
                          env=ENV, capture_output=True, text=True, timeout=300)  # fmt: skip


def resume(root: Path):
    return generate_dataset(TASK, root, n_episodes=EPISODES, chunk_size=CHUNK, n_points=N_POINTS,
                            expert="scripted", resume=True, progress=False)  # fmt: skip


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> tuple[Path, int]:
    """An uninterrupted run, and how many writes it made (the kill points)."""
    root = tmp_path_factory.mktemp("ref") / "ds"
    run = run_harness(root, 0)
    assert run.returncode == 0, run.stderr[-2000:]
    return root, int(run.stdout.split("WRITES")[-1])


def assert_same_dataset(root: Path, ref: Path) -> None:
    """Loads with LeRobot and holds the reference's episodes, frame for frame, with its progress record."""
    ours, theirs = (LeRobotDataset(f"fm_il/{TASK}", root=r) for r in (root, ref))
    assert (ours.num_episodes, ours.num_frames) == (theirs.num_episodes, theirs.num_frames) == (
        EPISODES, theirs.num_frames)  # fmt: skip
    a, b = ours.hf_dataset.with_format("numpy"), theirs.hf_dataset.with_format("numpy")
    for column in theirs.hf_dataset.column_names:
        assert np.array_equal(a[column], b[column]), column
    keep = ("episodes", "attempts", "episode_seeds")
    progress = [json.loads((r / "meta" / PROGRESS_FILE).read_text()) for r in (root, ref)]
    assert [{k: p[k] for k in keep} for p in progress[:1]] == [{k: progress[1][k] for k in keep}]
    for key, stats in theirs.meta.stats.items():
        for name, value in stats.items():
            np.testing.assert_allclose(ours.meta.stats[key][name], value, rtol=1e-5, atol=1e-6, err_msg=key)
    assert not journal_dir(root).exists()  # complete: nothing left to recover


def kill_and_resume(root: Path, kill_at: int, ref: Path) -> None:
    run = run_harness(root, kill_at)
    assert run.returncode == -signal.SIGKILL, (kill_at, run.returncode, run.stderr[-2000:])
    result = resume(root)
    assert result.episodes == EPISODES and not result.interrupted
    assert_same_dataset(root, ref)


@pytest.mark.parametrize("fraction", [0.2])
def test_a_kill_inside_the_writer_then_resume_gives_the_uninterrupted_dataset(reference, tmp_path, fraction):
    ref, writes = reference
    kill_and_resume(tmp_path / "ds", max(1, round(fraction * writes)), ref)


def test_resume_says_what_it_repaired_and_recovers_journaled_episodes(reference, tmp_path, capsys):
    """Killed while the second chunk's files were open: its episodes come back from the journal, and the
    files written after the first commit are removed, each named."""
    ref, writes = reference
    root = tmp_path / "ds"
    run = run_harness(root, round(0.5 * writes))
    assert run.returncode == -signal.SIGKILL
    resume(root)
    out = capsys.readouterr().out
    assert "recovered from the journal" in out or "repaired" in out
    assert_same_dataset(root, ref)


def test_a_damaged_committed_file_is_refused_by_name(reference, tmp_path):
    ref, _ = reference
    root = tmp_path / "ds"
    shutil.copytree(ref, root)
    data = sorted((root / "data").rglob("*.parquet"))[0]
    data.write_bytes(data.read_bytes()[:100])
    # a complete dataset asked for more episodes: the damage must be found before anything is added
    with pytest.raises(Exception, match=f"committed file {data.relative_to(root)} is 100 bytes"):
        generate_dataset(TASK, root, n_episodes=EPISODES + 1, chunk_size=CHUNK, n_points=N_POINTS,
                         expert="scripted", resume=True, progress=False)  # fmt: skip


@pytest.mark.slow
@pytest.mark.timeout(3600)  # a kill and a resume per write: 15-30 min on 2 cores
def test_every_write_and_random_moments_then_resume_give_the_uninterrupted_dataset(reference, tmp_path):
    """The exhaustive version: a kill at every write of the run, and at 10 random moments in time."""
    ref, writes = reference
    for kill_at in range(1, writes + 1):
        kill_and_resume(tmp_path / f"w{kill_at}", kill_at, ref)
    rng = random.Random(0)
    for k in range(10):
        root = tmp_path / f"t{k}"
        proc = subprocess.Popen([sys.executable, str(HARNESS), str(root), str(EPISODES), str(CHUNK), "0"], env=ENV,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        time.sleep(rng.uniform(2.0, 12.0))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        resume(root)
        assert_same_dataset(root, ref)


@pytest.mark.parametrize("episodes", ["0", "-3"])
def test_no_episodes_is_a_named_error_not_an_empty_dataset(tmp_path, capsys, episodes):
    from fm_il_apps.cli import main

    assert main(["generate", "--task", TASK, "--episodes", episodes, "--root", str(tmp_path / "ds")]) == 2
    err = capsys.readouterr().err
    assert f"fm-il generate: error: --episodes and --chunk-size must be >= 1, got {episodes}" in err
    assert err.count("\n") == 1 and not (tmp_path / "ds").exists()


def test_merge_shards_killed_at_any_write_leaves_the_old_root_or_none_and_reruns_whole(tmp_path):
    """A kill inside LeRobot's aggregation never leaves a half-merged dataset at --root."""
    from fm_il.generate import Shard, merge_shards

    root = tmp_path / "merged"
    for i in range(2):
        generate_dataset(TASK, root, n_episodes=2, n_points=N_POINTS, expert="scripted", shard=Shard(i, 2),
                         progress=False)  # fmt: skip
    ref = merge_shards(tmp_path / "merged")
    reference = tmp_path / "reference"
    ref.rename(reference)
    run = subprocess.run([sys.executable, str(HARNESS), "merge", str(root), "0"], env=ENV, capture_output=True,
                         text=True, timeout=300)  # fmt: skip
    writes = int(run.stdout.split("WRITES")[-1])
    root.rename(tmp_path / "spare")
    for kill_at in sorted({1, writes // 2, writes - 1}):
        run = subprocess.run([sys.executable, str(HARNESS), "merge", str(root), str(kill_at)], env=ENV,
                             capture_output=True, text=True, timeout=300)  # fmt: skip
        assert run.returncode == -signal.SIGKILL and not root.exists()  # nothing a later command could trust
        merge_shards(root, overwrite=True)
        ours, theirs = (LeRobotDataset(f"fm_il/{TASK}", root=r) for r in (root, reference))
        assert ours.num_frames == theirs.num_frames and ours.num_episodes == 2
        a, b = ours.hf_dataset.with_format("numpy"), theirs.hf_dataset.with_format("numpy")
        assert all(np.array_equal(a[c], b[c]) for c in theirs.hf_dataset.column_names)
        shutil.rmtree(root)
