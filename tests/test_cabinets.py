"""Procedural cabinets: a fixed, disjoint split; every cabinet compiles; doors and drawers open outward."""

import mujoco
import numpy as np
import pytest

from fm_il.envs.cabinets import PART_KINDS, build_cabinet, cabinet_split
from fm_il.envs.procedural import SceneCache, split_sizes
from fm_il.errors import ConfigError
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


@pytest.mark.parametrize("kind", PART_KINDS)
def test_more_training_objects_keep_the_tasks_own_first_and_the_held_out_ones_unchanged(kind):
    """``train_objects``: RL fine-tuning on new cabinets must not change the ones the demos and the
    held-out evaluation use."""
    more = split_sizes(SIZES[kind], 100)
    train, wide = cabinet_split(kind, "train", SIZES[kind]), cabinet_split(kind, "train", more)
    assert len(wide) == 100 and wide[: len(train)] == train
    assert cabinet_split(kind, "test", more) == cabinet_split(kind, "test", SIZES[kind])
    assert not {c.parts for c in wide} & {c.parts for c in cabinet_split(kind, "test", more)}
    assert len({c.parts for c in wide}) == 100  # new cabinets, not repeats
    assert split_sizes(SIZES[kind], None) == SIZES[kind]
    with pytest.raises(ValueError, match="train_objects"):
        split_sizes(SIZES[kind], 0)


def test_the_scene_cache_drops_the_least_recently_used_and_keeps_the_current():
    built: list[str] = []
    cache = SceneCache(max_scenes=2)
    get = lambda key: cache.get_or_build(key, lambda: built.append(key) or key.upper())  # noqa: E731
    assert [get("a"), get("b"), get("a"), get("c")] == ["A", "B", "A", "C"]
    assert list(cache) == ["a", "c"]  # b was the least recently used
    assert get("b") == "B" and built == ["a", "b", "c", "b"]  # compiled again when needed
    with pytest.raises(ValueError, match="max_scenes"):
        SceneCache(max_scenes=1)


def test_the_drawer_env_and_its_config_take_more_training_objects():
    from fm_il.envs.lerobot_env import FrameMiningEnvConfig
    from fm_il.envs.open_cabinet import OpenCabinetDrawerEnv

    cfg = FrameMiningEnvConfig(task="OpenCabinetDrawer-v0", split="train", train_objects=120)
    assert cfg.gym_kwargs["train_objects"] == 120
    env = OpenCabinetDrawerEnv(split="train", render_mode=None, train_objects=120)
    try:
        assert len(env.cabinets) == 120
        env.reset(seed=0, options={"cabinet_index": 110})
        assert env.cabinet.name == "train_drawer_110"
    finally:
        env.close()
    assert len(OpenCabinetDrawerEnv(split="test", render_mode=None, train_objects=120).cabinets) == 15
    with pytest.raises(ConfigError, match="train_objects must be a positive"):
        FrameMiningEnvConfig(task="OpenCabinetDrawer-v0", train_objects=0)
