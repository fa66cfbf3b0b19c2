"""Procedural buckets for MoveBucket, with a fixed train / held-out split.

A bucket is an open shell built from primitives (ManiSkill 1 drew them from PartNet-Mobility; no wheel
ships those meshes): a disc bottom and a ring of wall staves, optionally flaring outward toward the rim,
with a rim band and a carrying handle (a bar and two side arms on a hinge through two lugs on the rim).
Radius, height, flare, wall count, handle shape, mass and colours come from a seeded generator, so a
split always means the same buckets. The handle's hinge range is narrowed by 10 % at each end, as
ManiSkill's.

Bucket frame: origin on the floor under the bottom's centre, z up, the handle's hinge along y.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from dm_control import mjcf

from fm_il.envs.procedural import random_rgba, seeded_split

_SEEDS = {"train": 51001, "test": 51002}
WALL = 0.008  # wall and bottom thickness
HANDLE_RANGE = 0.5 * np.pi  # the handle turns +-90 degrees from upright, less 10 % at each end
BALL_RADIUS, BALL_DENSITY = 0.05, 1000.0  # ManiSkill's


@dataclass(frozen=True)
class BucketSpec:
    name: str
    radius: float  # inner radius at the bottom
    height: float
    flare: float  # extra radius at the rim
    n_staves: int
    handle_height: float  # the handle's bar above the rim when upright
    handle_radius: float
    mass: float  # shell (the handle adds 10 %)
    rgba: tuple[float, float, float, float]
    handle_rgba: tuple[float, float, float, float]

    @property
    def rim_radius(self) -> float:
        return self.radius + self.flare

    def radius_at(self, z: float) -> float:
        """Inner radius at height ``z`` above the floor."""
        return self.radius + self.flare * float(np.clip(z / self.height, 0.0, 1.0))


def generate_bucket(rng: np.random.Generator, name: str) -> BucketSpec:
    """One random bucket: 20-32 cm across at the bottom, 20-30 cm high, wide enough for the ball."""
    return BucketSpec(
        name=name,
        radius=float(rng.uniform(0.1, 0.16)),
        height=float(rng.uniform(0.2, 0.3)),
        flare=float(rng.uniform(0.0, 0.04)),
        n_staves=int(rng.choice([12, 16, 20])),
        handle_height=float(rng.uniform(0.06, 0.14)),
        handle_radius=float(rng.uniform(0.005, 0.009)),
        mass=float(rng.uniform(0.6, 1.5)),
        rgba=random_rgba(rng, 0.15, 0.95),
        handle_rgba=random_rgba(rng, 0.1, 0.6),
    )  # fmt: skip


def bucket_split(split: str, sizes: dict[str, int]) -> list[BucketSpec]:
    """The fixed training or held-out buckets, ``sizes[split]`` of them (the task's ``split_sizes``)."""
    return seeded_split(split, sizes, _SEEDS.get(split), generate_bucket, "bucket")


# ---- MJCF -------------------------------------------------------------------------------------------
def build_bucket(spec: BucketSpec) -> mjcf.RootElement:
    """The bucket as an MJCF model: a body ``shell`` (bottom ``bottom``, staves ``wall_<k>``, lugs) with a
    child ``handle`` on the hinge ``handle_joint``. Attach it on the floor and give the attachment frame a
    free joint (MuJoCo allows free joints only on top-level bodies)."""
    root = mjcf.RootElement(model="bucket")
    root.compiler.angle = "radian"
    rgba, handle_rgba = list(spec.rgba), list(spec.handle_rgba)
    shell = root.worldbody.add("body", name="shell")
    area_wall = 2 * np.pi * (spec.radius + spec.flare / 2) * spec.height
    area_bottom = np.pi * spec.radius**2
    wall_mass = 0.94 * spec.mass * area_wall / (area_wall + area_bottom)  # the lugs get the other 6 %
    shell.add("geom", name="bottom", type="cylinder", size=[spec.radius + WALL, WALL / 2], pos=[0, 0, WALL / 2],
              rgba=rgba, mass=0.94 * spec.mass - wall_mass)  # fmt: skip
    # Staves: boxes tangent to the wall, tilted outward by the flare; wide enough to overlap at the seams.
    tilt = np.arctan2(spec.flare, spec.height)
    length = np.hypot(spec.height, spec.flare)
    mid_r = spec.radius + spec.flare / 2 + WALL / 2
    half_w = (spec.radius + spec.flare) * np.tan(np.pi / spec.n_staves) + WALL
    for k in range(spec.n_staves):
        a = 2 * np.pi * k / spec.n_staves
        # turn about z to face outward, then tilt the stave's top outward (about its tangent)
        quat = np.zeros(4)
        qz = np.array([np.cos(a / 2), 0, 0, np.sin(a / 2)])
        qy = np.array([np.cos(tilt / 2), 0, np.sin(tilt / 2), 0])
        mujoco.mju_mulQuat(quat, qz, qy)
        shell.add("geom", name=f"wall_{k}", type="box", size=[WALL / 2, half_w, length / 2],
                  pos=[mid_r * np.cos(a), mid_r * np.sin(a), WALL + spec.height / 2], quat=list(quat), rgba=rgba,
                  mass=wall_mass / spec.n_staves)  # fmt: skip
    rim_r = spec.rim_radius + WALL
    for s, side in ((1, "l"), (-1, "r")):  # lugs on the rim carry the handle's hinge
        shell.add("geom", name=f"lug_{side}", type="box", size=[0.012, 0.006, 0.015],
                  pos=[0, s * (rim_r + 0.006), WALL + spec.height - 0.015], rgba=handle_rgba, mass=0.03 * spec.mass)  # fmt: skip
    pivot_z = WALL + spec.height - 0.015
    handle = shell.add("body", name="handle", pos=[0, 0, pivot_z])
    limit = HANDLE_RANGE * 0.9
    handle.add("joint", name="handle_joint", type="hinge", axis=[0, 1, 0], range=[-limit, limit], damping=0.01,
               armature=1e-4)  # fmt: skip
    arm_y, top = rim_r + 0.014, spec.handle_height + 0.015
    handle_mass = 0.1 * spec.mass
    for s, side in ((1, "l"), (-1, "r")):
        handle.add("geom", name=f"handle_arm_{side}", type="capsule", fromto=[0, s * arm_y, 0, 0, s * arm_y, top],
                   size=[spec.handle_radius], rgba=handle_rgba, mass=handle_mass / 4)  # fmt: skip
    handle.add("geom", name="handle_bar", type="capsule", fromto=[0, arm_y, top, 0, -arm_y, top],
               size=[spec.handle_radius * 1.4], rgba=handle_rgba, mass=handle_mass / 2)  # fmt: skip
    return root
