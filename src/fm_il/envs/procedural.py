"""Helpers of the procedural object families (cabinets, chairs, buckets): colours and fixed splits."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable

import numpy as np


def random_rgba(rng: np.random.Generator, lo: float, hi: float) -> tuple[float, float, float, float]:
    """An opaque colour with each channel ~ U(lo, hi)."""
    return (*(float(c) for c in rng.uniform(lo, hi, size=3)), 1.0)


def seeded_split[T](
    split: str,
    sizes: dict[str, int],
    seed: int | None,
    make: Callable[[np.random.Generator, str], T],
    family: str,
) -> list[T]:
    """The ``sizes[split]`` objects of a split, drawn in order from one generator seeded with ``seed``
    (so a split always means the same objects), named ``<split>_<family>_<index>``."""
    if split not in sizes or seed is None:
        raise ValueError(f"unknown split {split!r}; choose one of {sorted(sizes)}")
    rng = np.random.default_rng(seed)
    return [make(rng, f"{split}_{family}_{i:03d}") for i in range(sizes[split])]


def split_sizes(task_sizes: dict[str, int], train_objects: int | None) -> dict[str, int]:
    """A task's split sizes with ``train_objects`` training objects (``None``: the task's own). Because a split
    draws its objects in order from one seed, the first training objects are always the task's own and the
    held-out ones never change: more training objects add new ones of the same family (RL fine-tuning on
    objects a policy never saw, so a correction cannot key on a few training objects)."""
    if train_objects is None:
        return dict(task_sizes)
    if train_objects < 1:
        raise ValueError(f"train_objects must be a positive number of objects, got {train_objects}")
    return {**task_sizes, "train": int(train_objects)}


class SceneCache[T](OrderedDict[str, T]):
    """Compiled scenes by object name, the least recently used dropped beyond ``max_scenes`` (a compiled
    mobile scene holds ~8 MB; with hundreds of training objects an unbounded cache would hold gigabytes per
    env process, while compiling one again takes ~0.1 s, a few per cent of an episode)."""

    def __init__(self, max_scenes: int = 32):
        super().__init__()
        if max_scenes < 2:
            raise ValueError(f"max_scenes must be >= 2 (the current scene is kept), got {max_scenes}")
        self.max_scenes = max_scenes

    def get_or_build(self, key: str, build: Callable[[], T]) -> T:
        if key in self:
            self.move_to_end(key)
            return self[key]
        self[key] = value = build()
        while len(self) > self.max_scenes:
            self.popitem(last=False)
        return value
