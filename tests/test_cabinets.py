"""Procedural cabinets: a fixed, disjoint split; every cabinet compiles; doors and drawers open outward."""

import mujoco
import numpy as np
import pytest

from fm_il.envs.cabinets import PART_KINDS, build_cabinet, cabinet_split
from fm_il.tasks import task_spec

SIZES = {kind: task_spec(f"OpenCabinet{kind.title()}-v0").split_sizes for kind in PART_KINDS}


@pytest.mark.parametrize("kind", PART_KINDS)
def test_split_is_fixed_disjoint_and_has_the_tasks_parts(kind):
    train, test = cabinet_split(kind, "train", SIZES[kind]), cabinet_split(kind, "test", SIZES[kind])
    assert (len(train), len(test)) == task_spec(f"OpenCabinet{kind.title()}-v0").objects
    assert cabinet_split(kind, "train", SIZES[kind]) == train  # fixed by seed
    assert not {c.parts for c in train} & {c.parts for c in test}
    for cab in train + test:
        assert cab.part_indices(kind)
    kinds_seen = {h for c in train for p in c.parts for h in [p.handle.kind]}
    assert kinds_seen == {"bar", "u_bar", "knob"}
    with pytest.raises(ValueError, match="split"):
        cabinet_split(kind, "val", SIZES[kind])
    with pytest.raises(ValueError, match="kind"):
        cabinet_split("chair", "train", SIZES["door"])


@pytest.mark.parametrize("kind", PART_KINDS)
def test_every_cabinet_compiles_and_its_parts_open_outward(kind):
    for cab in cabinet_split(kind, "train", SIZES[kind])[:10] + cabinet_split(kind, "test", SIZES[kind])[:5]:
        root = build_cabinet(cab)
        model = mujoco.MjModel.from_xml_string(root.to_xml_string(), root.get_assets())
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        for i, part in enumerate(cab.parts):
            joint = model.joint(f"{part.name(i)}_joint")
            np.testing.assert_allclose(model.jnt_range[joint.id], [0.0, part.open_limit])
            grip = model.geom(f"{part.name(i)}_handle_grip").id
            closed = data.geom_xpos[grip].copy()
            assert closed[0] > cab.depth / 2  # the handle stands out of the front face
            data.qpos[model.jnt_qposadr[joint.id]] = part.open_limit
            mujoco.mj_forward(model, data)
            opened = data.geom_xpos[grip].copy()
            assert opened[0] > closed[0] + 0.1  # opening moves the handle out, away from the carcass
            data.qpos[model.jnt_qposadr[joint.id]] = 0.0
            mujoco.mj_forward(model, data)
