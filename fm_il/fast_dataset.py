"""A LeRobotDataset that serves samples from memory: same files, same items, ~100x the speed.

``LeRobotDataset.__getitem__`` converts one Arrow row to tensors per sample; for a (1200, 9) point cloud
that is ~150 samples/s here, far below what the fast policies consume. This subclass lets LeRobot open
the v3 files exactly as usual (episode filtering, metadata, stats), then converts every column to one
tensor once (~1 s per 10k frames) and indexes those. Items are identical to the parent's (tested), so a
policy trained through it is the policy ``lerobot-train`` would train on the same data order.

Video features and delta timestamps are not supported (fm-il datasets have neither); they raise.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset


class InMemoryLeRobotDataset(LeRobotDataset):
    def __init__(self, repo_id: str, *args: Any, delta_timestamps: dict | None = None, **kwargs: Any):
        if delta_timestamps:
            raise ValueError(
                f"InMemoryLeRobotDataset does not support delta_timestamps (got keys {sorted(delta_timestamps)}); "
                "use LeRobotDataset (plain lerobot-train) for policies that read observation/action windows"
            )
        super().__init__(repo_id, *args, **kwargs)
        if self.meta.video_keys:
            raise ValueError(f"InMemoryLeRobotDataset does not decode videos ({self.meta.video_keys})")
        arrays = self.hf_dataset.with_format("numpy")[:]
        self._columns = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}
        self._tasks = list(self.meta.tasks.index)
        self._len = len(self.hf_dataset)

    def __len__(self) -> int:
        return self._len

    def __getitem__(self, idx: int) -> dict:
        if not isinstance(idx, int | np.integer):
            raise TypeError(f"index must be an int, got {type(idx).__name__}")
        item = {k: v[idx] for k, v in self._columns.items()}
        item["task"] = self._tasks[int(item["task_index"])]
        return item
