"""Procedural cabinets for OpenCabinetDoor and OpenCabinetDrawer, with a fixed train / held-out split.

A cabinet is a carcass (box shell with shelves) on the floor whose front is a grid of cells; each cell
holds a door (hinged on its left or right edge) or a drawer, each with a handle (a bar, a U-shaped bar or,
on drawers, a knob). Sizes, the grid, the part in each cell, handle shapes and placement and the colours are drawn
from a seeded generator, so a split always means the same cabinets. Door cabinets have at least one door,
drawer cabinets at least one drawer (ManiSkill 1 drew them from PartNet-Mobility; fm-il builds them from
primitives because no wheel ships those meshes).

Cabinet frame: origin on the floor under the carcass centre, the front face looking along +x. Every
door and drawer opens along +x; its joint is 0 when closed and ``open_limit`` when fully open (a door
hinged on its +y edge turns about +z, one hinged on its -y edge about -z).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from dm_control import mjcf

from fm_il.envs.procedural import random_rgba, seeded_split

WALL = 0.018  # carcass wall and shelf thickness
FRONT = 0.02  # door / drawer front panel thickness
GAP = 0.004  # clearance between a front panel and its cell
HANDLE_KINDS = ("bar", "u_bar", "knob")
# Doors get bars only: a 4 cm knob gives a three-finger hand nothing to swing a door round its hinge by
# (closed round the ball the fingers slip off it as the door turns; the scripted expert failed on most).
DOOR_HANDLE_KINDS = ("bar", "u_bar")
PART_KINDS = ("door", "drawer")
_SEEDS = {
    ("door", "train"): 31001,
    ("door", "test"): 31002,
    ("drawer", "train"): 32001,
    ("drawer", "test"): 32002,
}


@dataclass(frozen=True)
class HandleSpec:
    kind: str  # one of HANDLE_KINDS
    length: float  # along the handle (vertical on doors, horizontal on drawers); knobs: diameter
    radius: float  # bar thickness
    standoff: float  # how far it stands out of the front panel
    offset: float  # doors: distance of the handle from the free edge; drawers: vertical offset from centre


@dataclass(frozen=True)
class PartSpec:
    kind: str  # "door" or "drawer"
    cell: tuple[float, float, float, float]  # (y_min, y_max, z_min, z_max) of the opening in the front face
    hinge: str  # doors: "left" (+y edge) or "right" (-y edge); drawers: ""
    handle: HandleSpec
    open_limit: float  # joint range: radians for doors, metres for drawers

    def name(self, index: int) -> str:
        return f"{self.kind}_{index}"


@dataclass(frozen=True)
class CabinetSpec:
    name: str
    width: float  # along y
    depth: float  # along x
    height: float
    plinth: float  # height of the base under the lowest cell
    parts: tuple[PartSpec, ...]
    body_rgba: tuple[float, float, float, float]
    front_rgba: tuple[float, float, float, float]
    handle_rgba: tuple[float, float, float, float]

    def part_indices(self, kind: str) -> list[int]:
        return [i for i, p in enumerate(self.parts) if p.kind == kind]


def _handle(rng: np.random.Generator, kind_of_part: str, cell_w: float, cell_h: float) -> HandleSpec:
    kind = str(rng.choice(HANDLE_KINDS if kind_of_part == "drawer" else DOOR_HANDLE_KINDS))
    along = cell_h if kind_of_part == "door" else cell_w
    length = 0.04 if kind == "knob" else float(rng.uniform(0.3, 0.6) * min(along, 0.45))
    if kind_of_part == "door":
        offset = float(rng.uniform(0.03, 0.06))
    else:
        offset = float(rng.uniform(-0.2, 0.2) * max(cell_h - 0.08, 0.0))
    return HandleSpec(kind=kind, length=max(length, 0.04), radius=float(rng.uniform(0.008, 0.014)),
                      standoff=float(rng.uniform(0.035, 0.055)), offset=offset)  # fmt: skip


def _rows(inner_h: float, heights: list[float]) -> list[tuple[float, float]]:
    """Stack rows of the given relative heights into ``inner_h`` (shelves between them)."""
    usable = inner_h - (len(heights) - 1) * WALL
    total, rows, z = sum(heights), [], 0.0
    for hgt in heights:
        rows.append((z, z + usable * hgt / total))
        z += usable * hgt / total + WALL
    return rows


def generate_cabinet(rng: np.random.Generator, kind: str, name: str) -> CabinetSpec:
    """One random cabinet with at least one part of ``kind``.

    Drawer cabinets: a chest of 1-5 rows of drawers 15-32 cm high, in one or two columns. Door cabinets:
    one or two rows of doors (two columns: a double door hinged on its outer edges), sometimes under a
    row of drawers."""
    width, depth = float(rng.uniform(0.5, 1.0)), float(rng.uniform(0.4, 0.6))
    height, plinth = float(rng.uniform(0.55, 1.2)), float(rng.uniform(0.03, 0.1))
    n_cols = int(rng.integers(1, 3)) if width > 0.65 else 1
    inner_w, inner_h = width - 2 * WALL, height - plinth - WALL
    if kind == "drawer":
        n_rows = max(1, min(5, int(round(inner_h / rng.uniform(0.18, 0.32)))))
        rows = [(r, "drawer") for r in _rows(inner_h, [1.0] * n_rows)]
    else:
        n_door_rows = 2 if inner_h > 0.9 and rng.random() < 0.4 else 1
        heights, row_kinds = [1.0] * n_door_rows, ["door"] * n_door_rows
        if inner_h > 0.7 and rng.random() < 0.4:  # a row of drawers on top
            heights.append(float(rng.uniform(0.15, 0.25)) / inner_h * n_door_rows)
            row_kinds.append("drawer")
        rows = list(zip(_rows(inner_h, heights), row_kinds, strict=True))
    col_w = (inner_w - (n_cols - 1) * WALL) / n_cols
    parts = []
    for (z0, z1), row_kind in rows:
        for c in range(n_cols):
            y_min = -width / 2 + WALL + c * (col_w + WALL)
            cell = (y_min, y_min + col_w, plinth + z0, plinth + z1)
            w, h = cell[1] - cell[0], cell[3] - cell[2]
            if row_kind == "door":
                hinge = ("right", "left")[c] if n_cols == 2 else str(rng.choice(["left", "right"]))
                limit = float(rng.uniform(0.45, 0.55) * np.pi)
            else:
                hinge, limit = "", float(rng.uniform(0.6, 0.8) * (depth - WALL - FRONT))
            parts.append(PartSpec(kind=row_kind, cell=cell, hinge=hinge, handle=_handle(rng, row_kind, w, h),
                                  open_limit=limit))  # fmt: skip
    return CabinetSpec(name=name, width=width, depth=depth, height=height, plinth=plinth, parts=tuple(parts),
                       body_rgba=random_rgba(rng, 0.3, 0.9), front_rgba=random_rgba(rng, 0.3, 0.95),
                       handle_rgba=random_rgba(rng, 0.55, 0.8))  # fmt: skip


def cabinet_split(kind: str, split: str, sizes: dict[str, int]) -> list[CabinetSpec]:
    """The fixed training or held-out cabinets of a task kind ("door" or "drawer"), ``sizes[split]`` of
    them (the task's ``split_sizes``)."""
    if kind not in PART_KINDS:
        raise ValueError(f"unknown cabinet kind {kind!r}; choose one of {PART_KINDS}")
    return seeded_split(split, sizes, _SEEDS.get((kind, split)),
                        lambda rng, name: generate_cabinet(rng, kind, name), kind)  # fmt: skip


# ---- MJCF -------------------------------------------------------------------------------------------
def _add_handle(
    body: mjcf.Element, spec: HandleSpec, centre: np.ndarray, vertical: bool, rgba, name: str
) -> None:
    """Handle geoms on a front panel whose outer face is at x = centre[0]."""
    x = centre[0] + spec.standoff
    if spec.kind == "knob":
        body.add("geom", name=f"{name}_stem", type="cylinder", size=[spec.radius * 0.7, spec.standoff / 2],
                 pos=[centre[0] + spec.standoff / 2, centre[1], centre[2]], euler=[0, np.pi / 2, 0], rgba=rgba)  # fmt: skip
        body.add("geom", name=f"{name}_grip", type="sphere", size=[spec.length / 2], pos=[x, centre[1], centre[2]],
                 rgba=rgba)  # fmt: skip
        return
    half = spec.length / 2
    bar_euler = [0, 0, 0] if vertical else [np.pi / 2, 0, 0]
    body.add("geom", name=f"{name}_grip", type="capsule", size=[spec.radius, half], pos=[x, centre[1], centre[2]],
             euler=bar_euler, rgba=rgba)  # fmt: skip
    ends = [(0.0, 0.0, s * half) if vertical else (0.0, s * half, 0.0) for s in (-1, 1)]
    if spec.kind == "u_bar":
        for k, end in enumerate(ends):
            body.add("geom", name=f"{name}_post_{k}", type="box",
                     size=[spec.standoff / 2, spec.radius * 0.8, spec.radius * 0.8],
                     pos=[centre[0] + spec.standoff / 2, centre[1] + end[1], centre[2] + end[2]], rgba=rgba)  # fmt: skip
    else:  # a straight bar on two thin stems
        for k, end in enumerate(ends):
            stem = np.array(end) * 0.8
            body.add("geom", name=f"{name}_post_{k}", type="cylinder", size=[spec.radius * 0.5, spec.standoff / 2],
                     pos=[centre[0] + spec.standoff / 2, centre[1] + stem[1], centre[2] + stem[2]],
                     euler=[0, np.pi / 2, 0], rgba=rgba)  # fmt: skip


def build_cabinet(spec: CabinetSpec) -> mjcf.RootElement:
    """The cabinet as an MJCF model: a fixed carcass body ``carcass`` with one child body per part
    (``door_<i>`` on a hinge, ``drawer_<i>`` on a slide); handle geoms are named ``<part>_handle_*``."""
    root = mjcf.RootElement(model="cabinet")
    root.compiler.angle = "radian"  # MJCF's default is degrees
    carcass = root.worldbody.add("body", name="carcass")
    w, d, h = spec.width, spec.depth, spec.height
    rgba = list(spec.body_rgba)

    def box(name, centre, half):
        carcass.add("geom", name=name, type="box", size=list(half), pos=list(centre), rgba=rgba)

    box("back", (-d / 2 + WALL / 2, 0, h / 2), (WALL / 2, w / 2, h / 2))
    for s, side in ((1, "left"), (-1, "right")):
        box(f"side_{side}", (0, s * (w / 2 - WALL / 2), h / 2), (d / 2, WALL / 2, h / 2))
    box("top", (0, 0, h - WALL / 2), (d / 2, w / 2 - WALL, WALL / 2))
    box("plinth", (0, 0, spec.plinth / 2), (d / 2, w / 2 - WALL, spec.plinth / 2))
    # shelves and dividers between cells
    cells = [p.cell for p in spec.parts]
    for z in sorted({c[2] for c in cells} - {spec.plinth}):
        box(f"shelf_{len(carcass.geom)}", (0, 0, z - WALL / 2), (d / 2 - WALL, w / 2 - WALL, WALL / 2))
    for y in sorted({c[0] for c in cells} - {-w / 2 + WALL}):
        for z0, z1 in sorted({(c[2], c[3]) for c in cells if c[0] == y}):
            box(
                f"divider_{len(carcass.geom)}",
                (0, y - WALL / 2, (z0 + z1) / 2),
                (d / 2 - WALL, WALL / 2, (z1 - z0) / 2),
            )
    front_x = d / 2
    for i, part in enumerate(spec.parts):
        y0, y1, z0, z1 = part.cell
        pw, ph = (y1 - y0) / 2 - GAP, (z1 - z0) / 2 - GAP
        yc, zc = (y0 + y1) / 2, (z0 + z1) / 2
        name = part.name(i)
        if part.kind == "door":
            hinge_y = y1 if part.hinge == "left" else y0
            body = carcass.add("body", name=name, pos=[front_x + FRONT / 2, hinge_y, zc])
            axis = [0, 0, 1] if part.hinge == "left" else [0, 0, -1]
            body.add("joint", name=f"{name}_joint", type="hinge", axis=axis, range=[0, part.open_limit],
                     damping=10.0, frictionloss=0.1, armature=0.01)  # fmt: skip
            toward = -1.0 if part.hinge == "left" else 1.0  # from the hinge to the free edge
            body.add("geom", name=f"{name}_panel", type="box", size=[FRONT / 2, pw, ph],
                     pos=[0, toward * (pw + GAP), 0], rgba=list(spec.front_rgba), mass=2.0)  # fmt: skip
            handle_y = toward * (2 * pw + GAP - part.handle.offset)
            _add_handle(body, part.handle, np.array([FRONT / 2, handle_y, 0.0]), vertical=True,
                        rgba=list(spec.handle_rgba), name=f"{name}_handle")  # fmt: skip
        else:
            body = carcass.add("body", name=name, pos=[front_x + FRONT / 2, yc, zc])
            body.add("joint", name=f"{name}_joint", type="slide", axis=[1, 0, 0], range=[0, part.open_limit],
                     damping=10.0, frictionloss=0.1, armature=0.01)  # fmt: skip
            body.add("geom", name=f"{name}_panel", type="box", size=[FRONT / 2, pw, ph], rgba=list(spec.front_rgba),
                     mass=1.0)  # fmt: skip
            # the tray behind the front: bottom, sides and back (inside the carcass when closed)
            tray_d = (d - WALL - FRONT) * 0.9 / 2
            tray_rgba = list(spec.body_rgba)
            body.add("geom", name=f"{name}_bottom", type="box", size=[tray_d, pw - 0.01, 0.006],
                     pos=[-FRONT / 2 - tray_d, 0, -ph + 0.02], rgba=tray_rgba, mass=0.5)  # fmt: skip
            for s in (1, -1):
                body.add("geom", name=f"{name}_wall_{'l' if s > 0 else 'r'}", type="box",
                         size=[tray_d, 0.006, ph * 0.6], pos=[-FRONT / 2 - tray_d, s * (pw - 0.016), -ph * 0.3],
                         rgba=tray_rgba, mass=0.2)  # fmt: skip
            body.add("geom", name=f"{name}_back", type="box", size=[0.006, pw - 0.01, ph * 0.6],
                     pos=[-FRONT / 2 - 2 * tray_d, 0, -ph * 0.3], rgba=tray_rgba, mass=0.2)  # fmt: skip
            _add_handle(body, part.handle, np.array([FRONT / 2, 0.0, part.handle.offset]), vertical=False,
                        rgba=list(spec.handle_rgba), name=f"{name}_handle")  # fmt: skip
    return root
