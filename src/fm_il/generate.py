"""Generate expert demonstrations as a LeRobotDataset v3 (only successful episodes are kept).

Episode ``k`` is recorded from env seed ``seed + k`` (retries after an expert failure from seeds of
their own, ``attempt_seed``), so a run is reproducible, a resumed run continues exactly where the
interrupted one stopped, and shards (``--shard i/n``, a block of episodes each, on as many machines as
you like) merge into the very dataset one process would have written (``merge_shards``).

Crash-safe by design (``fm_il.journal``): each recorded episode is made durable in a journal beside
the dataset before it enters the dataset, and every ``chunk_size`` episodes the dataset is committed
(finalised, its file list and metadata recorded atomically). A run killed at any moment, SIGKILL included,
resumes with ``--resume`` from its last commit plus the journal's episodes, losing at most the episode that
was being recorded; what the kill left half-written is removed and named. Ctrl-C and SIGTERM stop between
frames.
"""

from __future__ import annotations

import json
import shutil
import signal
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from unittest.mock import patch

import lerobot.datasets.aggregate as lerobot_aggregate
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from datasets.features.features import PandasArrayExtensionDtype, numpy_to_pyarrow_listarray
from lerobot.datasets.io_utils import write_table_one_row_group_per_episode
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from tqdm import tqdm

from fm_il.atomic import building_folder, write_json_atomic
from fm_il.envs import make_env
from fm_il.errors import ConfigError
from fm_il.experts import default_expert, make_expert
from fm_il.frames import (
    GOAL_KEY,
    JOINTS_KEY,
    POINT_CLOUD_KEY,
    STATE_KEY,
    camera_key_name,
    depth_key,
    image_key,
    lerobot_observation,
    pose_key,
)
from fm_il.journal import Journal, dataset_files, restore_commit
from fm_il.pointcloud import N_POINTS
from fm_il.rgbd import Intrinsics, optical_pose
from fm_il.tasks import GOAL_DIM, task_spec

PROGRESS_FILE = "fm_il_generation.json"
SEEDING = "per_episode"  # how attempt seeds are chosen (``attempt_seed``); older datasets have none
RETRY_SEED_STRIDE = 1_000_000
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


OBSERVATIONS = ("point_cloud", "rgbd")  # what a dataset records (``--observation``)


def rgbd_dataset_features(task: str, env) -> dict:
    """An RGB-D dataset's features (``--observation rgbd``): per camera its RGB image and depth map
    (LeRobot's image features; the depth map flagged ``is_depth_map``, uint16 millimetres as a RealSense
    records them), the robot state, the
    goal, the robot's joint positions (``fm_il.kinematics``' order; the mobile base's odometry first), action,
    reward and success; no point cloud, segmentation or frame pose. A camera's calibration is in its depth
    map's ``info``, where LeRobot keeps a feature's static metadata: its intrinsics (``[fx, fy, cx, cy, width,
    height]``, OpenCV's convention) and its extrinsics: a fixed world pose of its optical frame for a camera
    that stands in the world, or ``"kinematics"`` for one the robot carries, whose pose changes every step
    and is computed from ``observation.joints`` by the robot's forward kinematics (the joints' ``info`` names
    the robot model), and ``ground_z``, the height of the floor or table top whose points are removed."""
    spec, raw = task_spec(task), env.unwrapped
    kin = raw.kinematics()
    h, w = raw.camera_size
    feats = {}
    for cam in raw.camera_names:
        name = camera_key_name(cam)
        extrinsics = (
            "kinematics" if cam in kin.cameras else optical_pose(raw.data, raw.model.camera(cam).id).tolist()
        )
        intrinsics = Intrinsics.of_mujoco_camera(raw.model, cam, h, w).as_list()
        feats[image_key(name)] = {
            "dtype": "image",
            "shape": (h, w, 3),
            "names": ["height", "width", "channels"],
        }
        feats[depth_key(name)] = {"dtype": "image", "shape": (h, w, 1), "names": ["height", "width", "channels"],
                                  "info": {"is_depth_map": True, "depth_unit": "mm", "intrinsics": intrinsics,
                                           "extrinsics": extrinsics, "ground_z": float(raw.table_height)}}  # fmt: skip
    return feats | {
        STATE_KEY: {"dtype": "float32", "shape": (spec.state_dim,), "names": None},
        GOAL_KEY: {"dtype": "float32", "shape": (GOAL_DIM,), "names": ["x", "y", "z"]},
        # which robot model's forward kinematics turns these joints into frame and camera poses
        JOINTS_KEY: {
            "dtype": "float32",
            "shape": (len(kin.joints),),
            "names": list(kin.joints),
            "info": {"kinematics": {"task": task, "camera_mount": getattr(raw, "camera_mount", None)}},
        },
        "action": {"dtype": "float32", "shape": (spec.action_dim,), "names": spec.action_names},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
    }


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
        frame = lerobot_observation(obs)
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
        bad = [k for k, v in frame.items() if k != "task" and not np.isfinite(v).all()]
        if bad:  # a simulation that diverged: never written; the attempt counts as a failure and is retried
            print(f"fm-il generate: seed {seed}, frame {len(frames)}: {bad} not finite; episode dropped")
            return None
        frames.append(frame)
        if terminated or truncated:
            return frames if info["is_success"] else None


@dataclass(frozen=True)
class Shard:
    """Shard ``index`` of ``count`` (``--shard 1/4``): a contiguous block of the episode indices, so the
    shards' datasets, concatenated in shard order, are the single-process dataset episode for episode."""

    index: int
    count: int

    @classmethod
    def parse(cls, text: str) -> Shard:
        try:
            index, count = (int(x) for x in text.split("/"))
        except ValueError:
            raise ConfigError(f"--shard takes i/n (e.g. 0/4), got {text!r}") from None
        if not 0 <= index < count:
            raise ConfigError(f"--shard {text}: need 0 <= i < n")
        return cls(index, count)

    def episodes(self, n_episodes: int) -> range:
        return range(n_episodes * self.index // self.count, n_episodes * (self.index + 1) // self.count)

    def root(self, root: Path) -> Path:
        return root.with_name(f"{root.name}-shard-{self.index}-of-{self.count}")


def attempt_seed(seed: int, episode: int, retry: int) -> int:
    """The env seed of try ``retry`` at episode ``episode``. Episode ``k`` first tries ``seed + k``; its
    retries (after an expert failure) come from a range of their own, so every episode's seeds are fixed
    whichever process records it, and no two tries share a seed for ``k < RETRY_SEED_STRIDE``."""
    return seed + retry * RETRY_SEED_STRIDE + episode


# What datasets written before these options existed had: no noise, the scripted expert, no shards, the
# head cameras and the robot's points.
LEGACY_PROGRESS = {"action_noise": 0.0, "expert": "scripted", "shard": None, "first_episode": 0,
                   "camera_mount": None, "robot_points": True, "observation": "point_cloud"}  # fmt: skip


def observation_options(task: str, camera_mount: str | None, robot_points: bool) -> dict:
    """The env's observation options a dataset records (``camera_mount`` None: the task's own rig)."""
    if camera_mount is not None and not task_spec(task).mobile:
        raise ConfigError(f"--camera-mount is an option of the mobile-robot tasks, not of {task}")
    return {"camera_mount": camera_mount, "robot_points": bool(robot_points)}


def env_kwargs(options: dict) -> dict:
    """``observation_options`` as env constructor keywords (the defaults left out)."""
    kwargs = {} if options.get("camera_mount") is None else {"camera_mount": options["camera_mount"]}
    return kwargs | ({} if options.get("robot_points", True) else {"robot_points": False})


def _check_resumable(root: Path, saved: dict, state: dict, n_episodes: int) -> dict:
    """The saved progress (``LEGACY_PROGRESS`` filled in) to continue from, or a clear error where the
    settings differ."""
    for k in ("task", "seed", "split", "n_points", "action_noise", "expert", "shard", "camera_mount",
              "robot_points", "observation"):  # fmt: skip
        if saved[k] != state[k]:
            raise ConfigError(
                f"cannot resume {root}: it was generated with {k}={saved[k]!r}, not {state[k]!r}"
            )
    if state["shard"] is not None and saved["n_episodes"] != n_episodes:
        raise ConfigError(f"cannot resume shard {root}: it is a shard of {saved['n_episodes']} episodes, "
                         f"not {n_episodes}")  # fmt: skip
    if saved.get("seeding") != SEEDING and saved["episodes"] < n_episodes:
        raise ConfigError(
            f"cannot resume {root}: an older fm-il wrote it (attempt i used seed + i); it loads as it is, "
            "but to add episodes regenerate it with --overwrite"
        )
    if state["shard"] is None:
        saved["n_episodes"] = n_episodes  # an unsharded dataset may be extended
    return saved


def generate_dataset(
    task: str,
    root: str | Path,
    n_episodes: int = 100,
    seed: int = 0,
    repo_id: str | None = None,
    split: str = "train",
    n_points: int = N_POINTS,
    resume: bool = False,
    overwrite: bool = False,
    chunk_size: int = 10,
    max_attempts: int | None = None,
    progress: bool = True,
    action_noise: float = 0.0,
    expert: str | None = None,
    shard: Shard | None = None,
    camera_mount: str | None = None,
    robot_points: bool = True,
    observation: str = "point_cloud",
) -> GenerationResult:
    """``expert``: ``scripted`` or ``rl`` (None: the task's default, ``default_expert``, or when resuming the
    expert that began the dataset). ``shard``: record only that shard's block of the ``n_episodes`` episodes,
    into ``shard.root(root)`` (``merge_shards`` joins the shards into ``root``). Crash-safe at every moment
    (``fm_il.journal``): ``resume`` continues a run killed even by SIGKILL, losing at most the
    episode that was being recorded. ``camera_mount`` (mobile tasks; None: the head) and ``robot_points``
    are the env's observation options (the paper's ablations); a dataset records them, and a resume must
    use the same. ``observation``: ``point_cloud`` (the fused, segmented cloud and every frame's pose) or
    ``rgbd`` (what a real robot records: ``rgbd_dataset_features``)."""
    spec = task_spec(task)
    env_options = observation_options(task, camera_mount, robot_points)
    if observation not in OBSERVATIONS:
        raise ConfigError(f"unknown --observation {observation!r}; choose one of {list(OBSERVATIONS)}")
    root = Path(root) if shard is None else shard.root(Path(root))
    repo_id = repo_id or task_spec(task).repo_id
    progress_path = root / "meta" / PROGRESS_FILE
    journal = Journal(root)
    if n_episodes < 1 or chunk_size < 1:
        raise ConfigError(f"--episodes and --chunk-size must be >= 1, got {n_episodes} and {chunk_size}")
    if overwrite:
        shutil.rmtree(root, ignore_errors=True)
        journal.remove()
    if (root.exists() or journal.exists()) and not resume:
        raise FileExistsError(
            f"{root} already exists; pass --resume to continue it or --overwrite to replace it"
        )
    if progress_path.exists():
        saved = {**LEGACY_PROGRESS, **json.loads(progress_path.read_text())}
    elif journal.settings_path.exists():  # killed before its first commit: the journal is all there is
        saved = {**json.loads(journal.settings_path.read_text()), "attempts": 0, "episodes": 0, "retry": 0,
                 "episode_seeds": []}  # fmt: skip
    elif root.exists():
        raise ConfigError(f"{root} exists but has neither {PROGRESS_FILE} nor a journal: it was not made by "
                          "`fm-il generate` (pass --overwrite to replace it)")  # fmt: skip
    else:
        saved = None
    if expert is None and saved is not None:
        # Resuming continues with the expert that began the dataset, even if the task's default has changed.
        expert = saved["expert"]
    expert = expert or default_expert(task)
    if action_noise < 0:
        raise ConfigError(f"--action-noise must be >= 0, got {action_noise}")
    block = range(n_episodes) if shard is None else shard.episodes(n_episodes)
    state = {"task": task, "seed": seed, "split": split, "n_points": n_points, "action_noise": action_noise,
             "expert": expert, **env_options, "observation": observation, "seeding": SEEDING, "shard": None if shard is None else [shard.index, shard.count],
             "n_episodes": n_episodes, "first_episode": block.start, "attempts": 0, "episodes": 0, "retry": 0,
             "episode_seeds": [], "repo_id": repo_id}  # fmt: skip
    if saved is not None:
        committed = progress_path.exists()
        state = _check_resumable(root, saved, state, n_episodes)
        if not committed:  # killed before its first commit: whatever the kill left of the dataset goes
            shutil.rmtree(root, ignore_errors=True)
        elif saved.get("files") is not None:
            for note in restore_commit(root, saved, journal, PROGRESS_FILE):
                print(f"fm-il generate: repaired {root}: {note}")
        # else: a dataset committed before fm-il kept file lists (it was finalised at each commit): as it is
    settings = {k: v for k, v in state.items() if k not in COUNTERS}
    journal.start(settings)
    # Episodes made durable after the last commit go into the dataset first, exactly as recorded.
    pending = journal.episodes(state["first_episode"] + state["episodes"])
    if pending:
        print(f"fm-il generate: {len(pending)} episode(s) recovered from the journal {journal.dir}")
    target = len(block) if shard is not None else n_episodes

    kinds = {} if observation == "point_cloud" else {"observation": observation}
    env = make_env(task, split=split, n_points=n_points, render_mode=None, **env_kwargs(env_options), **kinds)
    if observation == "rgbd":
        env.reset(seed=seed)  # the cameras' calibration is read off the compiled scene
        features = rgbd_dataset_features(task, env)
    else:
        features = dataset_features(task, n_points)
    actor = make_expert(task, expert, env.unwrapped)
    task_text = spec.description
    max_attempts = max_attempts or 5 * target
    start, frames_written = time.perf_counter(), 0
    bar = tqdm(total=target, initial=state["episodes"], desc=f"{task} demos", disable=not progress)
    interrupted = False
    with _Interrupt() as stop:
        while state["episodes"] < target and state["attempts"] < max_attempts and not stop.requested:
            if root.exists():
                ds = LeRobotDataset.resume(repo_id, root=root)
            else:
                ds = LeRobotDataset.create(repo_id, fps=spec.fps, root=root, robot_type=spec.robot_type,
                                           features=features, use_videos=False)  # fmt: skip
            try:
                in_chunk = 0
                while (
                    in_chunk < chunk_size and state["episodes"] < target and state["attempts"] < max_attempts
                ):
                    if stop.requested:
                        break
                    episode = state["first_episode"] + state["episodes"]
                    if pending:
                        frames, record = pending.pop(0)
                        state["attempts"], env_seed = record["attempts"], record["seed"]
                    else:
                        env_seed = attempt_seed(seed, episode, state["retry"])
                        frames = _record_episode(env, actor, env_seed, task_text, action_noise)
                        if stop.requested:  # interrupted mid-episode: drop it, it is re-recorded on resume
                            break
                        state["attempts"] += 1
                        if frames is None:
                            state["retry"] += 1
                            continue
                        journal.add(episode, frames, {"attempts": state["attempts"], "seed": env_seed})
                    for f in frames:
                        ds.add_frame(f)
                    ds.save_episode()
                    frames_written += len(frames)
                    state["episodes"] += 1
                    state["retry"] = 0
                    state["episode_seeds"].append(env_seed)
                    in_chunk += 1
                    bar.update(1)
                    bar.set_postfix(success=f"{state['episodes'] / state['attempts']:.0%}")
            finally:
                ds.finalize()
                _commit(root, progress_path, journal, state)
        interrupted = stop.requested
    bar.close()
    env.close()
    if state["episodes"] >= target:
        journal.remove()  # the dataset is complete and committed: the journal has nothing left to recover
    elif state["episodes"] == 0 and not pending:
        shutil.rmtree(root, ignore_errors=True)  # nothing worth keeping: a rerun starts clean
        journal.remove()
    if state["episodes"] < target and not interrupted:
        raise RuntimeError(
            f"the expert produced only {state['episodes']} successful episodes in {state['attempts']} attempts"
        )
    return GenerationResult(root, state["episodes"], frames_written, state["attempts"],
                            time.perf_counter() - start, interrupted)  # fmt: skip


COUNTERS = ("attempts", "episodes", "retry", "episode_seeds", "files", "commit")


def unfinished_generation(root: str | Path) -> str | None:
    """What is missing from a dataset that ``fm-il generate`` stopped before its target (Ctrl-C, SIGTERM, a
    kill: the episodes committed so far are a valid LeRobot dataset, so nothing else notices), or None."""
    path = Path(root) / "meta" / PROGRESS_FILE
    if not path.exists():
        return None
    state = json.loads(path.read_text())
    if state.get("shard") is not None or state.get("episodes", 0) >= state.get("n_episodes", 0):
        return None
    return (f"{root} holds {state['episodes']} of the {state['n_episodes']} episodes its generation was asked for "
            f"(stopped before the end): finish it with fm-il generate --task {state['task']} --root {root} "
            f"--episodes {state['n_episodes']} --seed {state['seed']} --expert {state['expert']} --resume "
            "(and the other options it was started with)")  # fmt: skip


def _commit(root: Path, progress_path: Path, journal: Journal, state: dict) -> None:
    """The dataset as it is now (finalised) becomes what a resume trusts: its rewritten metadata copied into
    the journal, every file and its size in the progress file (replaced atomically), then the committed
    episodes dropped from the journal."""
    if state["episodes"] == 0:
        return
    state["commit"] = journal.snapshot(root, state["episodes"])
    state["files"] = dataset_files(root, PROGRESS_FILE)
    write_json_atomic(progress_path, state)
    journal.drop_before(state["first_episode"] + state["episodes"])
    journal.drop_snapshots_except(state["commit"])


def shard_roots(root: str | Path) -> list[Path]:
    """The shard folders of ``root`` (``<root>-shard-<i>-of-<n>``), in shard order; every shard of one
    count must be there."""
    root = Path(root)
    found = sorted(root.parent.glob(f"{root.name}-shard-*-of-*"))
    if not found:
        raise FileNotFoundError(
            f"no shards of {root} (looked for {root.name}-shard-<i>-of-<n> in {root.parent})"
        )
    counts = {int(p.name.rsplit("-of-", 1)[1]) for p in found}
    if len(counts) != 1:
        raise ConfigError(f"shards of {root} with different counts: {[p.name for p in found]}")
    count = counts.pop()
    roots = [Shard(i, count).root(root) for i in range(count)]
    missing = [p.name for p in roots if not p.exists()]
    if missing:
        raise FileNotFoundError(f"missing shards of {root}: {missing}")
    return roots


@contextmanager
def _multidim_features_survive_aggregation():
    """Works around huggingface/lerobot#2445 (open for LeRobot 0.4-0.6): ``aggregate_datasets`` reads each
    data file with pandas and writes it back with ``pa.Table.from_pandas``, which fails on a column of
    Hugging Face ``Array2D`` values (our ``(n_points, channels)`` point clouds: "Did not pass numpy.dtype
    object"). For the duration of the merge, LeRobot's writer converts such a column with ``datasets``' own
    ``numpy_to_pyarrow_listarray`` (the nested-list layout the dataset was written with), every other
    column as pyarrow does, and still writes LeRobot's one-row-group-per-episode layout."""

    def column(series):
        if isinstance(series.dtype, PandasArrayExtensionDtype):
            return numpy_to_pyarrow_listarray(np.asarray(series.array))
        return pa.array(series)

    def to_parquet(df, path):
        table = pa.Table.from_arrays([column(df[c]) for c in df.columns], names=[str(c) for c in df.columns])
        if "episode_index" in table.column_names:
            write_table_one_row_group_per_episode(table, path)
        else:
            pq.write_table(table, str(path))

    with patch.object(lerobot_aggregate, "to_parquet_one_row_group_per_episode", to_parquet):
        yield


def merge_shards(root: str | Path, overwrite: bool = False) -> Path:
    """Join the complete shards of ``root`` into one dataset at ``root`` with LeRobot's own
    ``aggregate_datasets`` (episodes, parquet files, statistics); its progress file lists every
    episode's seed, so the result is the single-process dataset and resumes like one."""
    root = Path(root)
    roots = shard_roots(root)
    states = [json.loads((r / "meta" / PROGRESS_FILE).read_text()) for r in roots]
    for r, s in zip(roots, states, strict=True):
        expected = len(Shard(*s["shard"]).episodes(s["n_episodes"]))
        if s["episodes"] < expected:
            raise ConfigError(f"shard {r.name} has {s['episodes']} of its {expected} episodes: finish it with "
                             f"`fm-il generate ... --shard {s['shard'][0]}/{s['shard'][1]} --resume`")  # fmt: skip
    settings = ("task", "seed", "split", "n_points", "action_noise", "expert", "seeding", "n_episodes")
    for r, s in zip(roots[1:], states[1:], strict=True):
        for k in settings:
            if s[k] != states[0][k]:
                raise ConfigError(f"shard {r.name} has {k}={s[k]!r}, shard {roots[0].name} {states[0][k]!r}")
    if root.exists() and not overwrite:
        raise FileExistsError(f"{root} already exists; pass --overwrite to replace it")
    repo_id = states[0].get("repo_id") or task_spec(states[0]["task"]).repo_id
    # Merged into a hidden folder that becomes `root` in one rename: a kill leaves no half-merged dataset
    # where a later command would take it for a whole one (the next merge starts the hidden folder anew).
    with building_folder(root, suffix="merging", create=False) as building:
        with _multidim_features_survive_aggregation():
            # concatenate_data=False: one data file per shard file (pandas cannot concatenate the
            # Array2D columns either, the same upstream issue).
            lerobot_aggregate.aggregate_datasets(
                [repo_id] * len(roots), repo_id, roots=roots, aggr_root=building, concatenate_data=False
            )
        merged = {**{k: states[0][k] for k in settings}, "shard": None, "first_episode": 0,
                  "attempts": sum(s["attempts"] for s in states), "episodes": sum(s["episodes"] for s in states),
                  "retry": 0, "episode_seeds": [x for s in states for x in s["episode_seeds"]],
                  "repo_id": repo_id, "merged_from": [r.name for r in roots]}  # fmt: skip
        merged["files"] = dataset_files(building, PROGRESS_FILE)  # what a later --resume checks
        write_json_atomic(building / "meta" / PROGRESS_FILE, merged)
    return root
