"""Generate expert demonstrations as a LeRobotDataset v3 (only successful episodes are kept).

Episode attempt ``i`` uses env seed ``seed + i``, so a run is reproducible and a resumed run continues
exactly where the interrupted one stopped. Progress is committed in chunks: every ``chunk_size``
episodes the dataset is finalised (parquet footers written) and the attempt counter is saved next to
it, so Ctrl-C or SIGTERM loses at most the episode being recorded and the dataset on disk always loads.
"""

from __future__ import annotations

import json
import shutil
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from tqdm import tqdm

from fm_il.envs import make_env
from fm_il.frames import GOAL_KEY, POINT_CLOUD_KEY, STATE_KEY, pose_key
from fm_il.tasks import GOAL_DIM, task_spec
from fm_il_data_gen.experts import default_expert, make_expert

PROGRESS_FILE = "fm_il_generation.json"
POSE_NAMES = ["x", "y", "z", "qw", "qx", "qy", "qz"]


def dataset_features(task: str, n_points: int) -> dict:
    spec = task_spec(task)
    feats = {
        POINT_CLOUD_KEY: {"dtype": "float32", "shape": (n_points, spec.point_channels), "names": None},
        STATE_KEY: {"dtype": "float32", "shape": (spec.state_dim,), "names": None},
        GOAL_KEY: {"dtype": "float32", "shape": (GOAL_DIM,), "names": ["x", "y", "z"]},
        # "<group>.<k>" names record which dimensions drive which robot part (read by FM-TG).
        "action": {"dtype": "float32", "shape": (spec.action_dim,), "names": spec.action_names},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
    }
    for f in spec.frames:
        feats[pose_key(f)] = {"dtype": "float32", "shape": (7,), "names": POSE_NAMES}
    return feats


@dataclass
class GenerationResult:
    root: Path
    episodes: int
    frames: int
    attempts: int
    seconds: float
    interrupted: bool

    @property
    def success_rate(self) -> float:
        return self.episodes / max(self.attempts, 1)


class _Interrupt:
    """Turn SIGINT/SIGTERM into a flag checked between frames, so the writer is never cut mid-write."""

    def __init__(self):
        self.requested = False

    def __enter__(self):
        self._old = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)}
        return self

    def _handle(self, signum, frame):
        self.requested = True

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


def _record_episode(env, expert, seed: int, task_text: str, action_noise: float = 0.0) -> list[dict] | None:
    """Roll out the expert once; return the frames if it succeeded, else None.

    ``action_noise`` > 0 (DART-style noise injection): the env executes the expert's action plus
    Gaussian noise of that standard deviation (clipped to [-1, 1]), while the dataset records the expert's
    own action as the label. The demos then visit states slightly off the expert's path, labelled with how
    the expert corrects from there, which a policy needs once its own errors push it off that path.
    """
    obs, _ = env.reset(seed=seed)
    expert.reset()
    noise_rng = np.random.default_rng([seed, 1])  # per episode, so a resumed run records the same
    frames = []
    while True:
        action = expert.act()
        frame = {POINT_CLOUD_KEY: obs["point_cloud"], STATE_KEY: obs["agent_pos"], GOAL_KEY: obs["goal_pos"]}
        frame.update({pose_key(k.removeprefix("pose.")): v for k, v in obs.items() if k.startswith("pose.")})
        executed = action
        if action_noise > 0:
            noise = noise_rng.normal(0.0, action_noise, size=action.shape)
            executed = np.clip(action + noise, -1.0, 1.0).astype(action.dtype)
        obs, reward, terminated, truncated, info = env.step(executed)
        frame.update(
            {
                "action": action.astype(np.float32),
                "next.reward": np.array([reward], dtype=np.float32),
                "next.success": np.array([info["is_success"]], dtype=bool),
                "task": task_text,
            }
        )
        frames.append(frame)
        if terminated or truncated:
            return frames if info["is_success"] else None


def generate_dataset(
    task: str,
    root: str | Path,
    n_episodes: int = 100,
    seed: int = 0,
    repo_id: str | None = None,
    split: str = "train",
    n_points: int = 1200,
    resume: bool = False,
    overwrite: bool = False,
    chunk_size: int = 10,
    max_attempts: int | None = None,
    progress: bool = True,
    action_noise: float = 0.0,
    expert: str | None = None,
) -> GenerationResult:
    """``expert``: ``scripted`` or ``rl`` (None: the task's default, ``default_expert``)."""
    spec = task_spec(task)
    expert = expert or default_expert(task)
    root = Path(root)
    repo_id = repo_id or f"fm_il/{task}"
    progress_path = root / "meta" / PROGRESS_FILE
    if root.exists() and overwrite:
        shutil.rmtree(root)
    if root.exists() and not resume:
        raise FileExistsError(
            f"{root} already exists; pass --resume to continue it or --overwrite to replace it"
        )
    if resume and root.exists() and not progress_path.exists():
        raise FileNotFoundError(
            f"{root} exists but has no {PROGRESS_FILE}: it was not made by `fm-il generate`"
        )

    if action_noise < 0:
        raise ValueError(f"action_noise must be >= 0, got {action_noise}")
    state = {"task": task, "seed": seed, "split": split, "n_points": n_points, "action_noise": action_noise,
             "expert": expert, "attempts": 0, "episodes": 0}  # fmt: skip
    if resume and progress_path.exists():
        # Datasets written before these options existed had no noise and the scripted expert.
        saved = {"action_noise": 0.0, "expert": "scripted", **json.loads(progress_path.read_text())}
        for k in ("task", "seed", "split", "n_points", "action_noise", "expert"):
            if saved[k] != state[k]:
                raise ValueError(
                    f"cannot resume {root}: it was generated with {k}={saved[k]!r}, not {state[k]!r}"
                )
        state = saved

    env = make_env(task, split=split, n_points=n_points, render_mode=None)
    actor = make_expert(task, expert, env.unwrapped)
    task_text = spec.description
    max_attempts = max_attempts or 5 * n_episodes
    start, frames_written = time.perf_counter(), 0
    bar = tqdm(total=n_episodes, initial=state["episodes"], desc=f"{task} demos", disable=not progress)
    interrupted = False
    with _Interrupt() as stop:
        while state["episodes"] < n_episodes and state["attempts"] < max_attempts and not stop.requested:
            if root.exists():
                ds = LeRobotDataset.resume(repo_id, root=root)
            else:
                ds = LeRobotDataset.create(repo_id, fps=spec.fps, root=root, robot_type=spec.robot_type,
                                           features=dataset_features(task, n_points), use_videos=False)  # fmt: skip
            try:
                in_chunk = 0
                while (
                    in_chunk < chunk_size
                    and state["episodes"] < n_episodes
                    and state["attempts"] < max_attempts
                ):
                    if stop.requested:
                        break
                    frames = _record_episode(env, actor, seed + state["attempts"], task_text, action_noise)
                    if stop.requested:  # interrupted mid-episode: drop it, it is re-recorded on resume
                        break
                    state["attempts"] += 1
                    if frames is None:
                        continue
                    for f in frames:
                        ds.add_frame(f)
                    ds.save_episode()
                    frames_written += len(frames)
                    state["episodes"] += 1
                    in_chunk += 1
                    bar.update(1)
                    bar.set_postfix(success=f"{state['episodes'] / state['attempts']:.0%}")
            finally:
                ds.finalize()
                if state["episodes"] == 0:  # nothing worth keeping: a rerun starts clean
                    shutil.rmtree(root)
                else:
                    progress_path.write_text(json.dumps(state, indent=1))
        interrupted = stop.requested
    bar.close()
    env.close()
    if state["episodes"] < n_episodes and not interrupted:
        raise RuntimeError(
            f"the expert produced only {state['episodes']} successful episodes in {state['attempts']} attempts"
        )
    return GenerationResult(root, state["episodes"], frames_written, state["attempts"],
                            time.perf_counter() - start, interrupted)  # fmt: skip
