"""Helpers for the benchmark scripts: every number in the README is written by one of them as JSON."""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import json
import os
import platform
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

from fm_il.atomic import write_atomic

RESULTS = Path(__file__).resolve().parent / "results"
# The task the BC recipe was chosen on (the paper's recipe study, bench_bc, and the recipe's lever rows,
# bench_recipe, are its); every other benchmark takes the task from the command line.
RECIPE_TASK = "PickObject-v0"
# bench_finetune's residual setting that fm-il finetune's defaults train (since session 46; the test of
# bench_finetune.command_flags checks that they are the same)
FINETUNE_DEFAULT_SETTINGS = "residual_td3_crr_online_warmup20k_bounds_dense_state"
# Issue 44's goals for RL fine-tuning (held-out success, %, mean over >= 2 seeds, <= 500k env steps per run)
FINETUNE_GOALS = {"PickObject-v0": 95, "OpenCabinetDrawer-v0": 97, "OpenCabinetDoor-v0": 75, "PushChair-v0": 85,
                  "MoveBucket-v0": 92}  # fmt: skip
FINETUNE_MAX_ENV_STEPS = 500_000
# A benchmark run's folder (bench_bc.train / evaluate): lerobot-train's output, its last checkpoint and the
# held-out evaluation; every benchmark that reads a run folder takes these.
RUN_TRAIN = Path("train")
RUN_CHECKPOINT = RUN_TRAIN / "checkpoints" / "last"
RUN_MODEL = RUN_CHECKPOINT / "pretrained_model"
RUN_EVAL = Path("eval")


def run_model(record: dict) -> Path:
    """The trained policy of a benchmark run record (its ``run_dir``'s last checkpoint)."""
    return Path(record["run_dir"]) / RUN_MODEL


def task_dataset_root(task: str, demos: int = 100, expert: str = "scripted") -> Path:
    """Where a task benchmark keeps its ``expert``'s demos (seed 0): shared by bench_generate, bench_task_bc and
    bench_finetune. Another expert's demos get another folder (``<task>_<demos>_<expert>``; the scripted ones
    keep the plain name they always had), so when a task's default expert changes the benchmarks generate its
    demos afresh instead of resuming the other expert's (which ``generate_dataset`` refuses)."""
    return Path("outputs/datasets") / f"{task}_{demos}{expert_suffix(expert)}"


def expert_suffix(expert: str) -> str:
    """What a dataset or run folder adds for its expert: nothing for the scripted one (every folder made before
    the RL experts keeps its name), ``_<expert>`` for another."""
    return "" if expert == "scripted" else f"_{expert}"


def run_expert(record: dict) -> str:
    """The expert whose demos a BC run (or a dataset record) was trained on: records made before the RL experts
    existed do not say, and were all the scripted expert's."""
    return record.get("expert", "scripted")


def same_run(record: dict, variant: str, seed: int, expert: str) -> bool:
    """Whether ``record`` is the run of ``variant`` and ``seed`` trained on ``expert``'s demos."""
    return (record["variant"], record["seed"], run_expert(record)) == (variant, seed, expert)


def bc_datasets(results: dict) -> dict[str, dict]:
    """A ``bench_task_bc`` results file's demo records by expert, the expert it last ran on first: a task's
    runs on an earlier default expert's demos keep their table while the new default's runs accumulate.
    Files written before the RL experts hold one ``dataset`` record, the scripted expert's."""
    if "datasets" not in results:
        return {run_expert(results["dataset"]): results["dataset"]} if "dataset" in results else {}
    current = results["expert"]
    return {current: results["datasets"][current]} | results["datasets"]


def parse_deadline(text: str, now: dt.datetime) -> dt.datetime:
    """``HH:MM`` (the next such time, UTC) or an ISO date-time (UTC unless it names a zone)."""
    try:
        if len(text) <= 5:
            h, m = (int(x) for x in text.split(":"))
            at = now.replace(hour=h, minute=m, second=0, microsecond=0)
            return at if at > now else at + dt.timedelta(days=1)
        at = dt.datetime.fromisoformat(text)
    except ValueError as e:
        raise SystemExit(f"--deadline {text!r}: expected HH:MM or an ISO date-time ({e})") from None
    return at if at.tzinfo else at.replace(tzinfo=dt.UTC)


def fits(deadline: dt.datetime | None, expected: float | None, now: dt.datetime) -> bool:
    """Whether a run expected to take ``expected`` seconds, started ``now``, ends by ``deadline`` (without a
    deadline or an estimate it is started)."""
    return deadline is None or expected is None or now + dt.timedelta(seconds=expected) <= deadline


def run_until(cmd: list[str], log: Path, env: dict, deadline: dt.datetime | None) -> bool:
    """Run ``cmd`` (output appended to ``log``) to its end, or stop it at ``deadline``: for the resumable
    runs (RL, BC with checkpoints), which checkpoint as they go and are continued by the next call. Returns
    whether it finished. The command runs in its own process group, so stopping it also stops its vector-env
    worker processes; the group is stopped too when this process is interrupted (Ctrl-C)."""
    with open(log, "a") as out:
        proc = subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        timeout = None if deadline is None else max(0.0, (deadline - dt.datetime.now(dt.UTC)).total_seconds())
        try:
            code = proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait()
            out.write(f"\n[stopped at the deadline {deadline:%H:%M} UTC: the same command resumes]\n")
            return False
        except BaseException:  # KeyboardInterrupt: its own session does not see the terminal's Ctrl-C
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait()
            raise
    if code:
        raise subprocess.CalledProcessError(code, cmd)
    return True


def can_resume(out: Path) -> bool:
    """Whether the RL run folder ``out`` has a checkpoint to resume from (``checkpoints/last``). A folder
    without one is from a run stopped before its first checkpoint: it is removed, so the run starts afresh
    (the training commands refuse a fresh start into a folder that exists)."""
    # imported here, not at the top: fm_il_apps.rl.ppo loads torch, which most benchmarks (report.py) never need
    from fm_il_apps.rl.ppo import CHECKPOINTS

    if (out / CHECKPOINTS / "last").exists():
        return True
    if out.exists():
        shutil.rmtree(out)
    return False


def torch_threads() -> int:
    """The intra-op threads a benchmark's subprocesses run with: ``OMP_NUM_THREADS`` if set, else every core
    (torch's default on these machines). Recorded with each timed run so estimates can compare like with like."""
    return int(os.environ.get("OMP_NUM_THREADS") or os.cpu_count() or 1)


def complete_demos(task: str, root: Path, n_episodes: int, seed: int = 0, progress: bool = False, **options):
    """``fm_il.generate.generate_dataset`` (resumed where ``root`` exists), its result only once the dataset is
    complete: a generation stopped by Ctrl-C or SIGTERM returns early with ``interrupted`` set (committed
    episodes kept), and a benchmark that went on would train or fine-tune on the few demos written so far."""
    from fm_il.generate import generate_dataset

    gen = generate_dataset(task, root, n_episodes=n_episodes, seed=seed, resume=Path(root).exists(), progress=progress,
                           **options)  # fmt: skip
    if gen.interrupted:
        raise SystemExit(f"stopped while generating {root} ({gen.episodes} of {n_episodes} demos kept); "
                         "rerun the same command to finish it")  # fmt: skip
    return gen


def cpu_model() -> str:
    """The CPU's model name as ``lscpu`` shows it (from /proc/cpuinfo), else what platform knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_slug(model: str) -> str:
    """A CPU model as a file-name part (``Intel(R) Xeon(R) Processor @ 2.00GHz`` -> ``intel-xeon-processor-2-00ghz``):
    results that only mean something on one CPU model (``bench_speed``) keep one file per model."""
    bare = re.sub(r"\((r|tm)\)", "", model.lower())
    return re.sub(r"[^a-z0-9]+", "-", bare).strip("-") or "unknown-cpu"


def cpu_features() -> dict[str, bool]:
    """The vector extensions that decide the fused kernel's speed (AVX2, AVX-512, AMX bf16)."""
    try:
        flags = next(
            (line.split(":", 1)[1].split() for line in Path("/proc/cpuinfo").read_text().splitlines()
             if line.startswith("flags")), [],
        )  # fmt: skip
    except OSError:
        flags = []
    return {"avx2": "avx2" in flags, "avx512f": "avx512f" in flags, "amx_bf16": "amx_bf16" in flags}


def machine() -> dict:
    # (Thread counts belong to each benchmark's own fields: a process may change them while it runs.)
    return {
        "cpu_model": cpu_model(),
        **cpu_features(),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
    }


@contextlib.contextmanager
def locked(path: Path):
    """Hold an exclusive lock named after ``path`` (``.<name>.lock`` beside it) for the block: two benchmark
    queues on one task share its dataset and results file, and each must see the other's finished work."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.parent / f".{path.name}.lock", "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        yield


def write_result(name: str, payload: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    payload = {"benchmark": name, "date": time.strftime("%Y-%m-%dT%H:%M:%S"), "machine": machine(), **payload}
    path = RESULTS / f"{name}.json"
    write_atomic(path, json.dumps(payload, indent=2).encode())  # a kill mid-write keeps the old rows whole
    print(f"wrote {path}")
    return path


def let_go(curve: list[dict]) -> list[dict]:
    """A residual run's periodic points where ``--td3.rollback_drop`` put the actor back (``fm-il finetune``
    records the replaced actor's evaluations under ``eval_rolled_back`` / ``eval_train_rolled_back``)."""
    return [p for p in curve if "rolled_back_to" in p]


def won_lost(base: list[bool], other: list[bool]) -> tuple[int, int]:
    """Episodes ``other`` won / lost against ``base``: both the outcomes of the same episodes, in one order."""
    pairs = list(zip(base, other, strict=True))
    return sum(o and not b for b, o in pairs), sum(b and not o for b, o in pairs)


def won_lost_episodes(bc_episodes: list[dict], tuned_episodes: list[dict]) -> tuple[int, int]:
    """Episodes (seed, success) the fine-tuned policy won / lost against BC; both must be of the same seeds."""
    bc = {e["seed"]: e["success"] for e in bc_episodes}
    tuned = {e["seed"]: e["success"] for e in tuned_episodes}
    if bc.keys() != tuned.keys():
        raise ValueError("BC and the fine-tuned policy were evaluated on other episodes")
    return won_lost([bc[s] for s in bc], [tuned[s] for s in bc])
