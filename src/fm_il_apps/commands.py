"""The command lines fm-il runs for its users and its benchmarks (``lerobot-train`` / ``fm-il train``,
``fm-il eval``) and what they leave behind: one module that the CLI, publishing and the benchmarks share."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from fm_il.tasks import task_spec


def console_script(name: str) -> str:
    """The ``lerobot-*`` console script next to this interpreter (the venv's), else from PATH."""
    candidate = Path(sys.executable).parent / name
    return str(candidate) if candidate.exists() else name


def lerobot_train_command(
    task: str, dataset: Path | str, policy: list[str] | tuple[str, ...], steps: int, batch_size: int,
    num_workers: int, output_dir: Path | str, log_freq: int, extra: tuple[str, ...] = (),
    fast_data: bool = False, save_freq: int | None = None,
) -> list[str]:  # fmt: skip
    """Training command on a local fm-il dataset, on the CPU, saving every ``save_freq`` steps (default: at the
    end only). ``policy`` holds the ``--policy.*`` flags. ``fast_data`` runs ``fm-il train`` (LeRobot's loop,
    in-memory dataset) instead of ``lerobot-train``; the arguments are the same."""
    head = [console_script("fm-il"), "train"] if fast_data else [console_script("lerobot-train")]
    return [
        *head, *policy,
        f"--dataset.repo_id={task_spec(task).repo_id}", f"--dataset.root={dataset}", "--policy.device=cpu",
        "--policy.push_to_hub=false", f"--steps={steps}", f"--batch_size={batch_size}",
        f"--num_workers={num_workers}", f"--save_freq={save_freq or steps}", f"--log_freq={log_freq}",
        f"--output_dir={output_dir}", "--wandb.enable=false", *extra,
    ]  # fmt: skip


def policy_flags(policy_type: str, frames: list[str] | tuple[str, ...]) -> list[str]:
    """``--policy.*`` flags for an fm-il policy type on the given frame(s)."""
    if policy_type == "fm_pointnet":
        if len(frames) != 1:
            raise ValueError(f"fm_pointnet reads one frame, got {list(frames)}")
        return ["--policy.type=fm_pointnet", f"--policy.frame={frames[0]}"]
    return [f"--policy.type={policy_type}", f"--policy.frames=[{','.join(frames)}]"]


def eval_command(
    model: Path | str,
    task: str,
    n_episodes: int,
    batch_size: int,
    output_dir: Path | str,
    extra: tuple[str, ...] = (),
) -> list[str]:
    """``fm-il eval`` (``lerobot-eval`` plus the per-episode stage record) of a checkpoint on an fm-il
    task, on the CPU."""
    return [
        console_script("fm-il"), "eval", f"--policy.path={model}", "--env.type=frame_mining",
        f"--env.task={task}", f"--eval.n_episodes={n_episodes}", f"--eval.batch_size={batch_size}",
        "--policy.device=cpu", f"--output_dir={output_dir}", *extra,
    ]  # fmt: skip


def eval_summary(eval_dir: Path | str) -> dict:
    """The overall metrics (``pc_success``, ``n_episodes``, ...) from ``lerobot-eval``'s eval_info.json."""
    info = json.loads((Path(eval_dir) / "eval_info.json").read_text())
    return info.get("overall", info)
