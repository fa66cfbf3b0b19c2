"""Procedurally generated objects with a fixed train / held-out split.

Objects come from five shape families (box, cylinder, sphere, capsule and composite shapes made of two
primitives) with random size, colour, mass and friction. The split is fixed by seeds, so "held-out"
always means the same objects, never seen in any training dataset.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FAMILIES = ("box", "cylinder", "sphere", "capsule", "composite")
_TRAIN_SEED, _TEST_SEED = 20221, 20222


@dataclass(frozen=True)
class Part:
    """One MuJoCo primitive of an object, in the object's body frame."""

    geom_type: str  # box | cylinder | sphere | capsule (MuJoCo names)
    size: tuple[float, ...]  # MuJoCo size parameters (half-extents / radius, half-length)
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ObjectSpec:
    name: str
    family: str
    parts: tuple[Part, ...]
    rgba: tuple[float, float, float, float]
    mass: float
    friction: float

    @property
    def half_height(self) -> float:
        """Distance from the body origin to the lowest point: where it rests on the table."""
        return max(_part_half_height(p) - p.pos[2] for p in self.parts)

    @property
    def top_height(self) -> float:
        return max(_part_half_height(p) + p.pos[2] for p in self.parts)


def _part_half_height(p: Part) -> float:
    if p.geom_type == "box":
        return p.size[2]
    if p.geom_type == "sphere":
        return p.size[0]
    if p.geom_type == "cylinder":
        return p.size[1]
    return p.size[0] + p.size[1]  # capsule: radius + half-length (axis along z)


def _sample_parts(family: str, rng: np.random.Generator) -> tuple[Part, ...]:
    u = rng.uniform
    if family == "box":
        return (Part("box", (u(0.015, 0.028), u(0.015, 0.028), u(0.02, 0.04))),)
    if family == "cylinder":
        return (Part("cylinder", (u(0.015, 0.026), u(0.02, 0.04))),)
    if family == "sphere":
        return (Part("sphere", (u(0.022, 0.03),)),)
    if family == "capsule":
        return (Part("capsule", (u(0.015, 0.022), u(0.01, 0.025))),)
    # composite: a box or cylinder stem with a second primitive on top (a "bottle" or "mushroom")
    stem_h = u(0.015, 0.03)
    if rng.random() < 0.5:
        stem = Part("box", (u(0.015, 0.024), u(0.015, 0.024), stem_h))
    else:
        stem = Part("cylinder", (u(0.015, 0.024), stem_h))
    cap_r = u(0.012, 0.024)
    cap = (
        Part("sphere", (cap_r,), (0.0, 0.0, stem_h + 0.5 * cap_r))
        if rng.random() < 0.5
        else Part("box", (cap_r, u(0.01, 0.02), 0.5 * cap_r), (0.0, 0.0, stem_h + 0.5 * cap_r))
    )
    return (stem, cap)


def generate_objects(n: int, seed: int, prefix: str) -> list[ObjectSpec]:
    rng = np.random.default_rng(seed)
    objects = []
    for i in range(n):
        family = FAMILIES[i % len(FAMILIES)]
        parts = _sample_parts(family, rng)
        rgb = rng.uniform(0.1, 1.0, size=3)
        objects.append(
            ObjectSpec(
                name=f"{prefix}_{i:03d}_{family}",
                family=family,
                parts=parts,
                rgba=(*map(float, rgb), 1.0),
                mass=float(rng.uniform(0.05, 0.25)),
                friction=float(rng.uniform(0.8, 1.5)),
            )
        )
    return objects


def object_split(split: str, sizes: dict[str, int]) -> list[ObjectSpec]:
    """The fixed object set for ``split`` (``train`` or ``test``, the held-out objects), ``sizes[split]``
    objects (the task's ``TaskSpec.split_sizes``)."""
    if split == "train":
        return generate_objects(sizes["train"], _TRAIN_SEED, "train")
    if split == "test":
        return generate_objects(sizes["test"], _TEST_SEED, "test")
    raise ValueError(f"unknown object split {split!r}; use 'train' or 'test'")
