"""Helpers of the procedural object families (cabinets, chairs, buckets): colours and fixed splits."""

from __future__ import annotations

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
