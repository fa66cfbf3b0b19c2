"""The experts benchmark keeps each setting's PPO run apart, so other flags never resume an old run; the RL and
BC benchmarks' runs stop at a deadline or an interrupt with their worker processes."""

import time
from pathlib import Path

from benchmarks.bench_experts import run_dir


def test_run_dir_names_the_start_and_every_flag_in_either_spelling():
    root = Path("outputs/bench_experts/PickObject-v0")
    assert run_dir("PickObject-v0", "clone", []) == root / "clone"
    spaced = ["--ppo.lr", "3e-5", "--ppo.initial_log_std", "-3.5"]
    assert (
        run_dir("PickObject-v0", "residual", spaced) == root / "residual_ppo.lr=3e-5_ppo.initial_log_std=-3.5"
    )
    assert run_dir("PickObject-v0", "residual", ["--ppo.lr=3e-5", "--ppo.initial_log_std=-3.5"]) == run_dir(
        "PickObject-v0", "residual", spaced
    )
    assert run_dir("PickObject-v0", "residual", spaced) != run_dir("PickObject-v0", "residual", spaced[:2])


def _stopped(pid: int) -> bool:
    """Whether process ``pid`` is gone, or a zombie waiting to be reaped, within 5 s (its group got a signal)."""
    stat = Path(f"/proc/{pid}/stat")
    for _ in range(50):
        if not stat.exists() or stat.read_text().rsplit(")", 1)[1].split()[0] == "Z":
            return True
        time.sleep(0.1)
    return False


def _spawn(pid_file: Path) -> str:
    """A command that starts a child process (as the vector envs and trainings do), writes its pid, sleeps."""
    return (
        "import subprocess, sys, time; "
        "c = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)']); "
        f"open({str(pid_file)!r}, 'w').write(str(c.pid)); print('started', flush=True); time.sleep(60)"
    )


def test_run_until_stops_a_command_and_its_children_at_the_deadline(tmp_path):
    """The RL benchmarks' --deadline: a run still going then is stopped with its worker processes (they
    would otherwise keep the CPU busy), and the log says how to resume; a run that ends is not touched."""
    import datetime as dt
    import os
    import subprocess
    import sys

    import pytest

    from benchmarks.common import run_until

    log, pid_file = tmp_path / "run.log", tmp_path / "child.pid"
    spawn = _spawn(pid_file)
    soon = dt.datetime.now(dt.UTC) + dt.timedelta(seconds=2)
    assert not run_until([sys.executable, "-c", spawn], log, dict(os.environ), soon)
    assert _stopped(int(pid_file.read_text())), "the command's child process survived the deadline"
    assert "started" in log.read_text() and "the same command resumes" in log.read_text()

    assert run_until([sys.executable, "-c", "print('done')"], log, dict(os.environ), None)
    with pytest.raises(subprocess.CalledProcessError):
        run_until([sys.executable, "-c", "raise SystemExit(3)"], log, dict(os.environ), None)


def test_run_until_stops_the_command_and_its_children_when_interrupted(tmp_path):
    """The command runs in its own session, which the terminal's Ctrl-C does not reach: run_until stops it."""
    import os
    import signal
    import sys

    import pytest

    from benchmarks.common import run_until

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    pid_file = tmp_path / "child.pid"
    old = signal.signal(signal.SIGALRM, interrupt)
    try:
        signal.alarm(3)
        with pytest.raises(KeyboardInterrupt):
            run_until([sys.executable, "-c", _spawn(pid_file)], tmp_path / "run.log", dict(os.environ), None)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    assert _stopped(int(pid_file.read_text())), "the command's child process survived the interrupt"


def test_can_resume_keeps_a_checkpointed_run_and_clears_one_stopped_before_its_first_checkpoint(tmp_path):
    """Both RL benchmarks resume a run folder with ``checkpoints/last``; a folder without one (stopped at the
    deadline before the first checkpoint) must go, or the fresh start would refuse the non-empty folder."""
    from benchmarks.common import can_resume
    from fm_il_apps.rl.ppo import CHECKPOINTS

    kept, cleared = tmp_path / "kept", tmp_path / "cleared"
    (kept / CHECKPOINTS / "last").mkdir(parents=True)
    (cleared / "train.log").parent.mkdir(parents=True)
    (cleared / "train.log").write_text("stopped")
    assert can_resume(kept) and (kept / CHECKPOINTS / "last").exists()
    assert not can_resume(cleared) and not cleared.exists()
    assert not can_resume(tmp_path / "never_started")
