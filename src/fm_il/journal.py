"""Crash safety for ``fm-il generate``: a journal of recorded episodes and of the dataset's last commit.

LeRobot writes a dataset in place: parquet files stay open (no footer) until ``finalize()``, and
``meta/info.json`` / ``meta/stats.json`` are rewritten at every ``save_episode``. A SIGKILL (an OOM kill, a
preempted job, a power cut) can therefore leave files without footers and metadata that counts episodes
whose frames were never made durable. Two things make every moment of a run recoverable:

* **Episodes are durable one at a time.** Each recorded episode is written to the journal
  (``.<root>.fm_il_journal/episode_<k>.npz`` beside the dataset) through a temporary name, fsync and an atomic rename, before
  it goes into the dataset. A kill loses at most the episode being recorded.
* **The dataset is only trusted as of its last commit.** A commit (every ``chunk_size`` episodes and at the
  end) finalises the dataset, copies its rewritten metadata files into the journal and records every file of
  the dataset with its size in the progress file (``meta/fm_il_generation.json``, replaced atomically).
  On resume, :func:`restore_commit` deletes what is not in that list, checks the sizes of what is, and puts
  the metadata back as committed; the journal's episodes after the commit are then added again.

LeRobot appends to a dataset by opening new data and episode files (``update_chunk_file_indices``), so a
committed file is never rewritten; the size check says so should that change. The journal is deleted once
the run is complete.
"""

from __future__ import annotations

import io
import json
import os
import shutil
from pathlib import Path

import numpy as np

from fm_il.atomic import fsync_dir, write_atomic, write_json_atomic
from fm_il.errors import ConfigError

# The metadata files LeRobot rewrites in place (everything else is written once, into new files).
REWRITTEN = ("meta/info.json", "meta/stats.json", "meta/tasks.parquet")
COMMIT_DIR = "commit"
TEXT_KEY = "task"  # a frame's one string field


def journal_dir(root: Path) -> Path:
    """Beside the dataset, hidden (no glob of dataset names, e.g. the shards', picks it up)."""
    return root.with_name(f".{root.name}.fm_il_journal")


class Journal:
    """The episodes recorded since the dataset's last commit, and that commit's metadata files."""

    def __init__(self, root: Path):
        self.dir = journal_dir(root)

    def exists(self) -> bool:
        return self.dir.exists()

    @property
    def settings_path(self) -> Path:
        """The run's settings, written when the journal is started: what a resume checks and continues
        when the run was killed before its first commit (so before any progress file existed)."""
        return self.dir / "settings.json"

    def start(self, settings: dict) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        for tmp in self.dir.glob(
            ".*.tmp"
        ):  # an atomic write (a file or a snapshot folder) the kill interrupted
            shutil.rmtree(tmp) if tmp.is_dir() else tmp.unlink()
        if not self.settings_path.exists():
            write_json_atomic(self.settings_path, settings)

    def _episode_path(self, index: int) -> Path:
        return self.dir / f"episode_{index:06d}.npz"

    def add(self, index: int, frames: list[dict], record: dict) -> None:
        """Episode ``index`` (its frames, and ``record``: the generator's state after it) made durable."""
        self.dir.mkdir(parents=True, exist_ok=True)
        arrays = {k: np.stack([f[k] for f in frames]) for k in frames[0] if k != TEXT_KEY}
        buf = io.BytesIO()
        np.savez(buf, **arrays, __record__=np.frombuffer(json.dumps(record).encode(), dtype=np.uint8),
                 __task__=np.frombuffer(frames[0][TEXT_KEY].encode(), dtype=np.uint8))  # fmt: skip
        write_atomic(self._episode_path(index), buf.getvalue())

    def episodes(self, start: int) -> list[tuple[list[dict], dict]]:
        """The journaled episodes from index ``start`` on, in order, as (frames, record); they must be
        consecutive (each is made durable before the next is recorded)."""
        found = sorted(self.dir.glob("episode_*.npz")) if self.exists() else []
        out, expected = [], start
        for path in found:
            index = int(path.stem.removeprefix("episode_"))
            if index < start:
                continue
            if index != expected:
                raise ConfigError(f"the journal {self.dir} skips from episode {expected} to {index}: it was "
                                  "changed by hand; delete it and the dataset, and generate again")  # fmt: skip
            with np.load(path) as z:
                record = json.loads(z["__record__"].tobytes())
                task = z["__task__"].tobytes().decode()
                keys = [k for k in z.files if not k.startswith("__")]
                arrays = {k: z[k] for k in keys}
            n = len(next(iter(arrays.values())))
            out.append(([{**{k: arrays[k][t] for k in keys}, TEXT_KEY: task} for t in range(n)], record))
            expected += 1
        return out

    def drop_before(self, index: int) -> None:
        """Committed episodes leave the journal (the dataset holds them now)."""
        for path in self.dir.glob("episode_*.npz"):
            if int(path.stem.removeprefix("episode_")) < index:
                path.unlink()

    def snapshot(self, root: Path, commit: int) -> str:
        """Copy the dataset's rewritten metadata into ``commit-<commit>/``; returns that folder's name."""
        name = f"{COMMIT_DIR}-{commit:06d}"
        tmp = self.dir / f".{name}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        for rel in REWRITTEN:
            if (root / rel).exists():
                dest = tmp / rel.replace("/", "__")
                shutil.copy2(root / rel, dest)
                with open(dest, "rb") as f:
                    os.fsync(f.fileno())
        shutil.rmtree(self.dir / name, ignore_errors=True)
        tmp.rename(self.dir / name)
        fsync_dir(self.dir)
        return name

    def drop_snapshots_except(self, name: str) -> None:
        for path in self.dir.glob(f"{COMMIT_DIR}-*"):
            if path.name != name:
                shutil.rmtree(path)

    def remove(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)


def dataset_files(root: Path, progress_file: str) -> dict[str, int]:
    """Every file of the dataset (relative path -> size), the progress file itself left out."""
    return {str(p.relative_to(root)): p.stat().st_size for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != progress_file and not p.name.startswith(".")}  # fmt: skip


def restore_commit(root: Path, saved: dict, journal: Journal, progress_file: str) -> list[str]:
    """Put ``root`` back as of the commit ``saved`` (its progress) describes; returns what was repaired, for
    the user. A committed file that is missing or has another size is damage a resume cannot undo: refused,
    naming the file."""
    committed: dict[str, int] = saved["files"]
    repaired = []
    snapshot = journal.dir / saved["commit"] if saved.get("commit") else None
    for rel in REWRITTEN:
        src = snapshot / rel.replace("/", "__") if snapshot else None
        if (
            src is not None
            and src.exists()
            and (not (root / rel).exists() or (root / rel).read_bytes() != src.read_bytes())
        ):
            shutil.copy2(src, root / rel)
            repaired.append(f"{rel} restored as committed")
    for rel in dataset_files(root, progress_file):
        if rel not in committed:
            (root / rel).unlink()
            repaired.append(f"{rel} removed (written after the last commit)")
    for path in sorted(root.rglob(".*")):  # temporary files of an interrupted atomic write
        if path.is_file():
            path.unlink()
    for rel, size in committed.items():
        path = root / rel
        if not path.exists() or path.stat().st_size != size:
            raise ConfigError(
                f"cannot resume {root}: its committed file {rel} is "
                + ("missing" if not path.exists() else f"{path.stat().st_size} bytes, not {size}")
                + "; the dataset was changed outside fm-il generate: regenerate it with --overwrite"
            )
    return repaired
