"""Sharded generation: disjoint blocks of episodes, merged by LeRobot's aggregation into the very
dataset one process writes."""

import json

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

import fm_il.generate as gen
from fm_il.errors import ConfigError
from fm_il.generate import PROGRESS_FILE, RETRY_SEED_STRIDE, Shard, attempt_seed, generate_dataset
from fm_il_apps.cli import main as fm_il_main

TASK = "PickObject-v0"


@pytest.mark.parametrize("n_episodes", [1, 3, 7, 100])
@pytest.mark.parametrize("count", [1, 2, 3, 8])
def test_shards_partition_the_episodes_in_order(n_episodes, count):
    blocks = [Shard(i, count).episodes(n_episodes) for i in range(count)]
    assert [k for b in blocks for k in b] == list(range(n_episodes))


def test_attempt_seeds_are_distinct_and_first_tries_keep_seed_plus_k():
    seeds = {attempt_seed(5, k, r) for k in range(200) for r in range(20)}
    assert len(seeds) == 200 * 20
    assert [attempt_seed(5, k, 0) for k in range(3)] == [5, 6, 7]
    assert attempt_seed(5, 2, 1) == 5 + RETRY_SEED_STRIDE + 2


def test_shard_parse_names_the_problem():
    assert Shard.parse("1/4") == Shard(1, 4)
    for bad in ("4/4", "-1/2", "1", "a/b"):
        with pytest.raises(ConfigError, match="--shard"):
            Shard.parse(bad)


@pytest.fixture
def expert_fails_first_try_of_episode_1(monkeypatch):
    """The expert fails once, at episode 1's first seed, so episode 1 comes from its retry seed."""
    record = gen._record_episode

    def flaky(env, expert, seed, *args, **kwargs):
        return None if seed == attempt_seed(0, 1, 0) else record(env, expert, seed, *args, **kwargs)

    monkeypatch.setattr(gen, "_record_episode", flaky)


def _columns(root):
    ds = LeRobotDataset("fm_il/PickObject-v0", root=root)
    data = ds.hf_dataset.with_format("numpy")
    return ds, {k: np.asarray(data[k]) for k in data.column_names}


def test_merged_shards_equal_the_single_process_dataset(tmp_path, expert_fails_first_try_of_episode_1):
    single = generate_dataset(TASK, tmp_path / "single", n_episodes=3, progress=False)
    assert single.attempts == 4
    root = tmp_path / "sharded"
    for i in range(2):  # shard 0: episode 0; shard 1: episodes 1 and 2 (with the retry)
        # chunk-size 1: shard 1 is written as two data files, which the merge must map episode by episode
        assert fm_il_main(["generate", "--task", TASK, "--episodes", "3", "--root", str(root),
                           "--shard", f"{i}/2", "--chunk-size", "1"]) == 0  # fmt: skip
    assert fm_il_main(["merge-shards", "--root", str(root)]) == 0

    assert len(list((root.with_name("sharded-shard-1-of-2") / "data").rglob("*.parquet"))) == 2
    ds_a, a = _columns(tmp_path / "single")
    ds_b, b = _columns(root)
    assert ds_a.num_episodes == ds_b.num_episodes == 3
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # LeRobot aggregates each shard's statistics (mean / std pooled exactly); the bookkeeping columns
    # episode_index and index are renumbered by the merge, their per-shard statistics are not.
    for k, stats in ds_a.meta.stats.items():
        if k in ("episode_index", "index"):
            continue
        for name, value in stats.items():
            np.testing.assert_allclose(np.asarray(value), np.asarray(ds_b.meta.stats[k][name]), rtol=1e-5,
                                       atol=1e-6, err_msg=f"{k}.{name}")  # fmt: skip
    progress_a = json.loads((tmp_path / "single" / "meta" / PROGRESS_FILE).read_text())
    progress_b = json.loads((root / "meta" / PROGRESS_FILE).read_text())
    assert progress_a["episode_seeds"] == progress_b["episode_seeds"] == [0, RETRY_SEED_STRIDE + 1, 2]
    assert progress_b["attempts"] == 4 and progress_b["shard"] is None

    # The merged dataset resumes like a single-process one: one more episode, from seed 3.
    more = generate_dataset(TASK, root, n_episodes=4, resume=True, progress=False)
    assert more.episodes == 4
    assert json.loads((root / "meta" / PROGRESS_FILE).read_text())["episode_seeds"][-1] == 3


def test_merge_refuses_missing_or_unfinished_shards(tmp_path, monkeypatch):
    root = tmp_path / "ds"
    generate_dataset(TASK, root, n_episodes=4, shard=Shard(0, 2), progress=False)
    with pytest.raises(FileNotFoundError, match=r"missing shards .*ds-shard-1-of-2"):
        gen.merge_shards(root)
    with pytest.raises(RuntimeError, match="only 1 successful episodes"):  # stopped short of its 2
        generate_dataset(TASK, root, n_episodes=4, shard=Shard(1, 2), max_attempts=1, progress=False)
    with pytest.raises(ConfigError, match=r"1 of its 2 episodes.*--shard 1/2 --resume"):
        gen.merge_shards(root)
    with pytest.raises(ConfigError, match="shard of 4 episodes, not 6"):
        generate_dataset(TASK, root, n_episodes=6, shard=Shard(1, 2), resume=True, progress=False)
    assert not root.exists()  # nothing was merged


def test_an_older_dataset_loads_and_resumes_when_complete_but_is_not_extended(tmp_path):
    root = tmp_path / "old"
    generate_dataset(TASK, root, n_episodes=1, progress=False)
    progress = root / "meta" / PROGRESS_FILE
    legacy = {k: v for k, v in json.loads(progress.read_text()).items()
              if k in ("task", "seed", "split", "n_points", "action_noise", "attempts", "episodes")}  # fmt: skip
    progress.write_text(json.dumps(legacy))
    assert generate_dataset(TASK, root, n_episodes=1, resume=True, progress=False).episodes == 1
    with pytest.raises(ConfigError, match="older fm-il"):
        generate_dataset(TASK, root, n_episodes=2, resume=True, progress=False)
