"""Procedural swivel chairs for PushChair, with a fixed train / held-out split.

A chair is an office swivel chair built from primitives (ManiSkill 1 drew them from PartNet-Mobility; no
wheel ships those meshes): a star base of 4-5 legs, each ending in a caster (a swivel about the vertical
and a free-spinning wheel on a trailing fork), a gas column, and the seat with its back (and sometimes
arm rests) turning on the column about the vertical ("the seat-support joint"). Sizes, leg count, masses,
joint friction / damping and colours come from a seeded generator, so a split always means the same
chairs. The chair is a free body: it rolls on its wheels and may tip over.

Chair frame: origin on the floor under the column, the seat facing +x when its joint is 0, the back
behind the column (-x).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from dm_control import mjcf

from fm_il.envs.procedural import random_rgba, seeded_split

_SEEDS = {"train": 41001, "test": 41002}
FORK_HEIGHT = 0.025  # from the wheel's top to the caster's swivel axis
WHEEL_HALF_WIDTH = 0.012
LEG_THICKNESS = 0.025  # half height of a leg's box at its hub end


@dataclass(frozen=True)
class ChairSpec:
    name: str
    n_legs: int
    leg_length: float  # hub centre to caster axis
    wheel_radius: float
    caster_trail: float  # horizontal offset of the wheel axle behind the swivel axis
    column_radius: float
    seat_height: float  # top of the seat above the floor
    seat_size: tuple[float, float, float]  # half extents (depth, width, thickness)
    seat_offset: float  # seat centre ahead of the column
    back_size: tuple[float, float, float]  # half extents (thickness, width, height)
    back_offset: float  # back centre behind the column
    arm_rests: bool
    base_mass: float  # star base, legs and column sleeve
    seat_mass: float  # seat, back, arm rests
    rgba: tuple[float, float, float, float]  # upholstery
    frame_rgba: tuple[float, float, float, float]  # base, column, arm rests

    @property
    def hub_height(self) -> float:
        """Centre height of the star base's hub, from the wheels up."""
        return 2 * self.wheel_radius + FORK_HEIGHT + LEG_THICKNESS

    @property
    def back_top(self) -> float:
        """Height of the back's top edge above the floor."""
        return self.seat_height + 2 * self.back_size[2]


def generate_chair(rng: np.random.Generator, name: str) -> ChairSpec:
    """One random office chair (dimensions of common office chairs)."""
    seat_depth, seat_width = rng.uniform(0.2, 0.25), rng.uniform(0.225, 0.275)
    back_height = rng.uniform(0.17, 0.3)
    return ChairSpec(
        name=name,
        n_legs=int(rng.integers(4, 6)),
        leg_length=float(rng.uniform(0.26, 0.32)),
        wheel_radius=float(rng.uniform(0.025, 0.035)),
        caster_trail=float(rng.uniform(0.02, 0.03)),
        column_radius=float(rng.uniform(0.022, 0.032)),
        seat_height=float(rng.uniform(0.44, 0.54)),
        seat_size=(float(seat_depth), float(seat_width), float(rng.uniform(0.03, 0.045))),
        seat_offset=float(rng.uniform(0.0, 0.04)),
        back_size=(float(rng.uniform(0.02, 0.03)), float(seat_width * rng.uniform(0.9, 1.0)), float(back_height)),
        back_offset=float(seat_depth + rng.uniform(-0.02, 0.03)),
        arm_rests=bool(rng.random() < 0.5),
        base_mass=float(rng.uniform(3.0, 5.0)),
        seat_mass=float(rng.uniform(5.0, 9.0)),
        rgba=random_rgba(rng, 0.1, 0.9),
        frame_rgba=random_rgba(rng, 0.05, 0.4),
    )  # fmt: skip


def chair_split(split: str, sizes: dict[str, int]) -> list[ChairSpec]:
    """The fixed training or held-out chairs, ``sizes[split]`` of them (the task's ``split_sizes``)."""
    return seeded_split(split, sizes, _SEEDS.get(split), generate_chair, "chair")


# ---- MJCF -------------------------------------------------------------------------------------------
def build_chair(spec: ChairSpec) -> mjcf.RootElement:
    """The chair as an MJCF model: a body ``base`` (star base and column sleeve) with a child
        ``seat`` on the hinge ``seat_joint`` (about +z) and per leg a ``caster_<k>`` (hinge ``caster_<k>``
        about +z) carrying ``wheel_<k>`` (hinge ``wheel_<k>``). Every geom of the seat body is named
        ``seat_*``/``back_*``/``arm_*``. Attach it where the column meets the floor and give the attachment
    frame a free joint (MuJoCo allows free joints only on top-level bodies)."""
    root = mjcf.RootElement(model="chair")
    root.compiler.angle = "radian"
    frame, uph = list(spec.frame_rgba), list(spec.rgba)
    hub_z = spec.hub_height
    base = root.worldbody.add("body", name="base", pos=[0, 0, hub_z])
    leg_mass = spec.base_mass * 0.6 / spec.n_legs
    base.add(
        "geom", name="hub", type="cylinder", size=[0.05, LEG_THICKNESS], rgba=frame, mass=spec.base_mass * 0.2
    )
    column_top = spec.seat_height - 2 * spec.seat_size[2] - hub_z
    base.add("geom", name="sleeve", type="cylinder", size=[spec.column_radius * 1.3, column_top * 0.3],
             pos=[0, 0, LEG_THICKNESS + column_top * 0.3], rgba=frame, mass=spec.base_mass * 0.2)  # fmt: skip
    for k in range(spec.n_legs):
        a = 2 * np.pi * k / spec.n_legs
        u = np.array([np.cos(a), np.sin(a)])
        mid = u * spec.leg_length / 2
        base.add("geom", name=f"leg_{k}", type="box", size=[spec.leg_length / 2, 0.02, LEG_THICKNESS * 0.7],
                 pos=[mid[0], mid[1], 0], euler=[0, 0, a], rgba=frame, mass=leg_mass)  # fmt: skip
        end = u * spec.leg_length
        # the caster's swivel axis at the leg's end; the wheel trails behind it on a fork
        caster = base.add("body", name=f"caster_{k}", pos=[end[0], end[1], -LEG_THICKNESS])
        caster.add("joint", name=f"caster_{k}", type="hinge", axis=[0, 0, 1], armature=1e-4)
        caster.add("geom", name=f"fork_{k}", type="box", size=[spec.caster_trail / 2 + 0.006, 0.016, FORK_HEIGHT / 2],
                   pos=[-spec.caster_trail / 2, 0, -FORK_HEIGHT / 2], rgba=frame, mass=0.05,
                   contype=0, conaffinity=0)  # fmt: skip
        wheel = caster.add(
            "body", name=f"wheel_{k}", pos=[-spec.caster_trail, 0, -FORK_HEIGHT - spec.wheel_radius]
        )
        wheel.add("joint", name=f"wheel_{k}", type="hinge", axis=[0, 1, 0], armature=1e-4)
        wheel.add("geom", name=f"wheel_{k}", type="cylinder", size=[spec.wheel_radius, WHEEL_HALF_WIDTH],
                  euler=[np.pi / 2, 0, 0], rgba=[0.08, 0.08, 0.08, 1], mass=0.1, friction=[1.0, 0.005, 0.0001],
                  condim=3)  # fmt: skip
    seat = base.add("body", name="seat", pos=[0, 0, column_top])
    seat.add("joint", name="seat_joint", type="hinge", axis=[0, 0, 1], armature=0.01)
    sd, sw, st = spec.seat_size
    seat_mass = spec.seat_mass
    seat.add("geom", name="seat_column", type="cylinder", size=[spec.column_radius, column_top * 0.4],
             pos=[0, 0, -column_top * 0.4], rgba=frame, mass=0.05 * seat_mass)  # fmt: skip
    seat.add("geom", name="seat_cushion", type="box", size=[sd, sw, st], pos=[spec.seat_offset, 0, st],
             rgba=uph, mass=0.5 * seat_mass)  # fmt: skip
    bt, bw, bh = spec.back_size
    seat.add("geom", name="back_rest", type="box", size=[bt, bw, bh],
             pos=[-spec.back_offset, 0, 2 * st + bh], rgba=uph, mass=0.3 * seat_mass)  # fmt: skip
    seat.add("geom", name="back_post", type="box", size=[0.02, 0.03, st + 0.04],
             pos=[-spec.back_offset + bt, 0, st + 0.02], rgba=frame, mass=0.05 * seat_mass)  # fmt: skip
    if spec.arm_rests:
        for s in (1, -1):
            seat.add("geom", name=f"arm_rest_{'l' if s > 0 else 'r'}", type="box", size=[sd * 0.6, 0.025, 0.012],
                     pos=[spec.seat_offset - 0.02, s * (sw + 0.02), 2 * st + 0.2], rgba=frame,
                     mass=0.05 * seat_mass)  # fmt: skip
            seat.add("geom", name=f"arm_post_{'l' if s > 0 else 'r'}", type="box", size=[0.015, 0.015, 0.1],
                     pos=[spec.seat_offset - 0.04, s * (sw + 0.02), 2 * st + 0.1], rgba=frame,
                     mass=0.025 * seat_mass)  # fmt: skip
    return root
