"""A LeRobotDataset that serves samples from memory: same files, same items, ~100x the speed.

``LeRobotDataset.__getitem__`` converts one Arrow row to tensors per sample; for a (1200, 9) point cloud
that is ~150 samples/s here, far below what the fast policies consume. This subclass lets LeRobot open
the v3 files exactly as usual (episode filtering, metadata, stats), then converts every column to one
tensor once (~1 s per 10k frames) and indexes those. Items are identical to the parent's (tested), so a
policy trained through it is the policy ``lerobot-train`` would train on the same data order.

Delta timestamps (observation / action windows, e.g. action chunks) follow LeRobot's rules: indices
outside the episode are clamped to its first / last frame and flagged in ``<key>_is_pad``. Video
features are not supported (fm-il datasets have none); they raise.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.datasets.feature_utils import check_delta_timestamps, get_delta_indices
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from fm_il.errors import ConfigError


def _unreadable_parquet(root) -> Path | None:
    """The first parquet file under a dataset ``root`` that pyarrow cannot open, if any."""
    import pyarrow.parquet as pq

    if root is None or not Path(root).exists():
        return None
    for path in sorted(Path(root).rglob("*.parquet")):
        try:
            pq.ParquetFile(path).metadata  # noqa: B018 (reading the footer is the check)
        except Exception:
            return path
    return None


def damaged_dataset_message(root, exc: BaseException) -> str | None:
    """What a failed dataset load means when a parquet file under ``root`` cannot be opened (the file named,
    what to do); None when every file opens (the failure is something else)."""
    broken = _unreadable_parquet(root)
    if broken is None:
        return None
    return (f"{broken} is not a readable parquet file ({type(exc).__name__}): the dataset is truncated or "
            "corrupt; copy it again or regenerate it")  # fmt: skip


class InMemoryLeRobotDataset(LeRobotDataset):
    def __init__(self, repo_id: str, *args: Any, delta_timestamps: dict | None = None, **kwargs: Any):
        # The parent reads items through its own reader; the windows are served here from memory.
        try:
            super().__init__(repo_id, *args, **kwargs)
        except Exception as exc:  # a damaged file ends in an Arrow error that names none: find and name it
            message = damaged_dataset_message(kwargs.get("root") or (args[0] if args else None), exc)
            if message is None:
                raise
            raise ConfigError(message) from None
        if self.meta.video_keys:
            raise ValueError(f"InMemoryLeRobotDataset does not decode videos ({self.meta.video_keys})")
        arrays = self.hf_dataset.with_format("numpy")[:]
        self._columns = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}
        self._check_finite()
        self._tasks = list(self.meta.tasks.index)
        self._len = len(self.hf_dataset)
        self.delta_timestamps = delta_timestamps
        self._windows: dict[str, torch.Tensor] = {}
        if delta_timestamps:
            self._set_up_windows(delta_timestamps)
        logging.info(
            "fm-il: %s held in memory (%d frames, %d episodes)", repo_id, self._len, self.num_episodes
        )

    def _check_finite(self) -> None:
        """Every float value of the dataset, once at load (LeRobot's per-batch check only sees the frames a
        batch happens to sample): the first non-finite one named by feature, episode and frame."""
        for key, column in self._columns.items():
            if not column.is_floating_point():
                continue
            bad = ~torch.isfinite(column.reshape(len(column), -1)).all(dim=1)
            if bad.any():
                row = int(bad.nonzero()[0, 0])
                episode, frame = (
                    int(self._columns["episode_index"][row]),
                    int(self._columns["frame_index"][row]),
                )
                raise ConfigError(
                    f"dataset {self.root}: {key} is not finite at episode {episode}, frame {frame} ({int(bad.sum())} "
                    "frames in all); regenerate the dataset (fm-il generate never writes such values)"
                )

    def _set_up_windows(self, delta_timestamps: dict[str, list[float]]) -> None:
        unknown = sorted(set(delta_timestamps) - set(self._columns))
        if unknown:
            raise ValueError(f"delta_timestamps name features the dataset does not have: {unknown}")
        check_delta_timestamps(delta_timestamps, self.meta.fps, self.tolerance_s)
        absolute = self._columns["index"].long()
        episode = self._columns["episode_index"].long()
        starts = torch.tensor([int(e["dataset_from_index"]) for e in self.meta.episodes], dtype=torch.long)
        ends = torch.tensor([int(e["dataset_to_index"]) for e in self.meta.episodes], dtype=torch.long)
        self._abs_index, self._ep_start, self._ep_end = absolute, starts[episode], ends[episode]
        # absolute frame index -> row of this (possibly episode-filtered) table
        self._row_of = torch.full((int(absolute.max()) + 1,), -1, dtype=torch.long)
        self._row_of[absolute] = torch.arange(len(absolute))
        self._windows = {k: torch.tensor(v, dtype=torch.long) for k, v in get_delta_indices(
            delta_timestamps, self.meta.fps).items()}  # fmt: skip

    def __len__(self) -> int:
        return self._len

    def __getitem__(self, idx: int) -> dict:
        if not isinstance(idx, int | np.integer):
            raise TypeError(f"index must be an int, got {type(idx).__name__}")
        item = {k: v[idx] for k, v in self._columns.items()}
        if self._windows:
            start, end = self._ep_start[idx], self._ep_end[idx]
            for key, deltas in self._windows.items():
                wanted = self._abs_index[idx] + deltas
                item[key] = self._columns[key][self._row_of[wanted.clamp(start, end - 1)]]
                item[f"{key}_is_pad"] = (wanted < start) | (wanted >= end)
        item["task"] = self._tasks[int(item["task_index"])]
        return item
