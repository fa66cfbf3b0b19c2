"""The BC benchmark's deadline (which runs it still starts), its resumable runs and its results file (shared by
two queues)."""

import argparse
import datetime as dt
import json
import shutil
import subprocess
from pathlib import Path

import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

from benchmarks import common
from benchmarks.bench_bc import ENV, TRAIN_PARTS, expected_seconds, steps_trained, train, train_identity
from benchmarks.bench_recipe import RECIPE, ROWS
from benchmarks.bench_task_bc import demo_set_record, pick_run, run_name, same_run, save_run
from benchmarks.common import bc_datasets, fits, parse_deadline, task_dataset_root
from fm_il_apps.commands import lerobot_train_command

TASK = "MoveBucket-v0"


def record(variant: str, policy: str, frames: list[str], train: float, evaluate: float) -> dict:
    return {
        "variant": variant,
        "policy": policy,
        "frames": frames,
        "train_seconds": train,
        "eval_seconds": evaluate,
    }


RUNS = [
    record("base", "fm_pointnet", ["base"], 1000.0, 100.0),
    record("base", "fm_pointnet", ["base"], 1200.0, 100.0),
    record("fm_ma", "frameminer_ma", ["base", "ee_left", "ee_right"], 4000.0, 300.0),
]


def test_expected_seconds_takes_the_longest_run_of_the_variant_then_of_its_kind_then_scaled_by_frames():
    assert expected_seconds(RUNS, "base", TASK) == 1300.0
    assert expected_seconds(RUNS, "ee_left", TASK) == 1300.0  # same policy type and frame count as base
    assert expected_seconds(RUNS, "fm_fc", TASK) == 4300.0  # no FM-FC yet: the 3-frame FM-MA run
    assert expected_seconds(RUNS, "fm_ma_target", TASK) == 4300.0 * 4 / 3  # FM-MA with one frame more
    assert expected_seconds(RUNS[:2], "fm_tg", TASK) == 1300.0 * 3  # only single frames: 3 backbone passes
    assert expected_seconds([], "base", TASK) is None
    elsewhere = [record("ee_left", "fm_pointnet", ["ee_left"], 1500.0, 50.0)]
    assert expected_seconds(RUNS, "target", TASK, elsewhere) == 1550.0  # the longest of the kind, any task
    assert expected_seconds(RUNS, "base", TASK, elsewhere) == 1300.0  # the variant's own record first
    shorter = [elsewhere[0] | {"steps_ratio": 2.0}]  # trained for half the steps
    assert expected_seconds(RUNS, "target", TASK, shorter) == 3050.0


def test_expected_seconds_scales_a_record_by_its_threads_over_the_queues():
    alone = [
        record("fm_ma", "frameminer_ma", ["base", "ee_left", "ee_right"], 1500.0, 100.0) | {"threads": 2}
    ]
    assert expected_seconds(alone, "fm_ma", TASK, threads=1) == 3200.0  # two threads' time, twice over
    assert expected_seconds(alone, "fm_ma", TASK, threads=2) == 1600.0
    assert expected_seconds(alone, "fm_ma", TASK) == 1600.0  # the queue's threads unknown: as recorded
    assert expected_seconds(RUNS, "fm_ma", TASK, threads=1) == 4300.0  # a record without threads: as recorded


def test_expected_seconds_scales_another_cpu_models_records_by_the_runs_both_models_made():
    fast, slow = "AMX Xeon", "2.0 GHz Xeon"
    runs = [
        record("base", "fm_pointnet", ["base"], 1000.0, 100.0) | {"cpu": fast, "threads": 1},
        record("base", "fm_pointnet", ["base"], 2100.0, 100.0) | {"cpu": slow, "threads": 1},  # 2x base
        record("target", "fm_pointnet", ["target"], 950.0, 50.0) | {"cpu": fast, "threads": 1},
        record("target", "fm_pointnet", ["target"], 2950.0, 50.0) | {"cpu": slow, "threads": 1},  # 3x target
        record("fm_ma", "frameminer_ma", ["base", "ee_left", "ee_right"], 4000.0, 300.0) | {"cpu": fast},
    ]
    # The slow model takes the median of 2x and 3x as long: the fast model's FM-MA run, 2.5 times over.
    assert expected_seconds(runs, "fm_ma", TASK, cpu=slow) == 4300.0 * 2.5
    assert expected_seconds(runs, "fm_ma", TASK, cpu=fast) == 4300.0
    # A model's own record of the kind comes first: the other model's (scaled) is a guess.
    assert expected_seconds(runs, "base", TASK, cpu=slow) == 2200.0
    assert expected_seconds(runs, "base", TASK, cpu=fast) == 1100.0
    assert expected_seconds(runs, "base", TASK) == 2200.0  # the queue's model unknown: the longest as it is
    # A model never seen (and the queue's model unknown): records as they are.
    assert expected_seconds(runs, "fm_ma", TASK, cpu="EPYC") == 4300.0
    assert expected_seconds(runs, "fm_ma", TASK) == 4300.0


def test_parse_deadline_reads_clock_times_as_the_next_such_utc_time_and_iso_times():
    now = dt.datetime(2026, 12, 15, 3, 0, tzinfo=dt.UTC)
    assert parse_deadline("03:50", now) == dt.datetime(2026, 12, 15, 3, 50, tzinfo=dt.UTC)
    assert parse_deadline("02:00", now) == dt.datetime(2026, 12, 16, 2, 0, tzinfo=dt.UTC)
    assert parse_deadline("2026-12-15T04:10", now) == dt.datetime(2026, 12, 15, 4, 10, tzinfo=dt.UTC)
    with pytest.raises(SystemExit, match="deadline"):
        parse_deadline("soon", now)


def test_fits_starts_a_run_only_when_it_ends_by_the_deadline():
    now = dt.datetime(2026, 12, 15, 3, 0, tzinfo=dt.UTC)
    deadline = dt.datetime(2026, 12, 15, 4, 0, tzinfo=dt.UTC)
    assert fits(deadline, 3600.0, now)
    assert not fits(deadline, 3601.0, now)
    assert fits(None, 1e9, now) and fits(deadline, None, now)


def test_a_run_is_done_only_on_the_same_experts_demos_and_another_experts_run_gets_its_own_folder():
    old = {"variant": "base", "seed": 1000}  # recorded before the RL experts: the scripted expert's demos
    assert same_run(old, "base", 1000, "scripted")
    assert not same_run(old, "base", 1000, "rl") and not same_run(old, "base", 1001, "scripted")
    assert same_run(old | {"expert": "rl"}, "base", 1000, "rl")
    assert run_name("fm_ma", 1001, "scripted") == "fm_ma_seed1001"  # the folders of every earlier run
    assert run_name("fm_ma", 1001, "rl") == "fm_ma_seed1001_rl"


def test_each_expert_has_its_own_dataset_folder_and_the_scripted_one_keeps_its_name():
    assert (
        task_dataset_root(TASK)
        == task_dataset_root(TASK, 100, "scripted")
        == Path("outputs/datasets/MoveBucket-v0_100")
    )
    assert task_dataset_root(TASK, 100, "rl") == Path("outputs/datasets/MoveBucket-v0_100_rl")


def test_save_run_adds_to_the_file_on_disk_so_two_queues_keep_each_others_runs(tmp_path, monkeypatch):
    monkeypatch.setattr(common, "RESULTS", tmp_path)
    path = tmp_path / "bc_MoveBucket-v0.json"
    # A file from before the RL experts: one scripted dataset record, runs that name no expert.
    old = {"variant": "base", "seed": 1000, "success_rate": 0.4}
    path.write_text(json.dumps({"dataset": {"episodes": 100, "expert_success": 0.9}, "runs": [old]}))
    demos = {"expert": "rl", "episodes": 100, "expert_success": 0.92}

    def run(variant: str, seed: int, success: float) -> dict:
        return {"variant": variant, "seed": seed, "expert": "rl", "success_rate": success}

    save_run(path, {"task": TASK}, demos, run("base", 1000, 0.5))  # queue A
    save_run(path, {"task": TASK}, demos, run("base", 1001, 0.6))  # queue B, started before A's run ended
    save_run(path, {"task": TASK}, demos, run("base", 1000, 0.7))  # A's run again (--force): replaced
    saved = json.loads(path.read_text())
    rates = sorted((r["seed"], common.run_expert(r), r["success_rate"]) for r in saved["runs"])
    assert rates == [(1000, "rl", 0.7), (1000, "scripted", 0.4), (1001, "rl", 0.6)]
    datasets = bc_datasets(saved)
    assert list(datasets) == ["rl", "scripted"] and datasets["scripted"]["expert_success"] == 0.9


def test_pick_run_takes_the_first_run_that_ends_by_the_deadline_else_fills_the_time_with_a_started_one():
    now = dt.datetime(2026, 12, 15, 3, 0, tzinfo=dt.UTC)
    deadline = now + dt.timedelta(hours=1)
    left = {"a": 7200.0, "b": 3000.0, "c": 5000.0}
    least = {"a": 600.0, "b": 300.0, "c": 500.0}
    fresh = dict.fromkeys(left, False)
    assert pick_run(["a", "b", "c"], left, least, fresh, deadline, now) == ("b", True)
    assert pick_run(["a", "c"], left, least, fresh, deadline, now) == ("a", False)  # none ends: the first
    started = fresh | {"c": True}
    assert pick_run(["a", "c"], left, least, started, deadline, now) == ("c", False)  # the started one first
    assert pick_run(["a"], left, {"a": 3601.0}, fresh, deadline, now) is None  # not one checkpoint's worth
    assert pick_run(["a", "c"], left, least, fresh, None, now) == ("a", True)  # no deadline: in order


def test_expected_seconds_of_a_resumed_run_counts_the_training_left_and_the_whole_evaluation():
    assert expected_seconds(RUNS, "base", TASK, remaining=0.5) == 700.0  # 1200 / 2 + 100
    assert expected_seconds(RUNS, "base", TASK, remaining=0.0) == 100.0  # trained: the evaluation only


def _model(run: Path) -> bytes:
    return (run / "train/checkpoints/last/pretrained_model/model.safetensors").read_bytes()


def test_a_bc_run_stopped_after_a_checkpoint_resumes_to_the_uninterrupted_weights(tiny_dataset, tmp_path):
    args = argparse.Namespace(task="PickObject-v0", dataset=str(tiny_dataset), steps=4, batch_size=4)
    recipe = ROWS[RECIPE].flags  # the benchmark's: EMA weights, a warm-up schedule, augmentation
    whole = train("base", args, 7, recipe, tmp_path / "whole", save_every=2)
    assert "train_parts" not in whole and whole["cpu"] == common.cpu_model() and whole["threads"] >= 1
    assert sorted(p.name for p in (tmp_path / "whole/train/checkpoints").iterdir()) == ["000004", "last"]

    # The folder a part stopped between its checkpoints at steps 2 and 4 leaves: the last checkpoint at 2.
    stopped = tmp_path / "stopped"
    subprocess.run(lerobot_train_command(args.task, args.dataset, whole["train_flags"], 4, 4, num_workers=0,
                                         output_dir=stopped / "train", log_freq=1, extra=("--seed=7",),
                                         fast_data=True, save_freq=2),
                   check=True, env=ENV, capture_output=True)  # fmt: skip
    checkpoints = stopped / "train/checkpoints"
    shutil.rmtree(checkpoints / "000004")
    (checkpoints / "last").unlink()
    (checkpoints / "last").symlink_to("000002")
    earlier = json.loads((tmp_path / "whole" / TRAIN_PARTS).read_text())["run"]
    part = {"from_step": 0, "to_step": 2, "seconds": 5.0, "cpu": "an earlier CPU", "threads": 1}
    (stopped / TRAIN_PARTS).write_text(json.dumps({"run": earlier, "parts": [part]}))
    assert steps_trained(stopped, train_identity("base", args, 7, recipe)) == 2
    assert steps_trained(stopped, train_identity("base", args, 8, recipe)) == 0  # another run's folder

    resumed = train("base", args, 7, recipe, stopped, save_every=2)
    assert [(p["from_step"], p["to_step"]) for p in resumed["train_parts"]] == [(0, 2), (2, 4)]
    assert resumed["train_seconds"] == pytest.approx(5.0 + resumed["train_parts"][1]["seconds"])
    assert resumed["cpu"] == f"an earlier CPU + {common.cpu_model()}"
    assert "Resuming data order at epoch" in (stopped / "train.log").read_text()  # from step 2, not afresh
    assert _model(stopped) == _model(tmp_path / "whole")  # optimizer, RNG and data order restored
    assert sorted(p.name for p in checkpoints.iterdir()) == ["000004", "last"]
    # Another run's arguments (here the seed) do not continue this folder: it is trained afresh.
    assert "train_parts" not in train("base", args, 8, recipe, stopped, save_every=2)


def test_a_bc_run_stopped_at_the_deadline_before_its_first_checkpoint_starts_afresh(tiny_dataset, tmp_path):
    args = argparse.Namespace(task="PickObject-v0", dataset=str(tiny_dataset), steps=2, batch_size=4)
    run = tmp_path / "run"
    passed = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=1)
    assert train("base", args, 7, run=run, save_every=1, deadline=passed) is None
    what = train_identity("base", args, 7)
    assert steps_trained(run, what) == 0 and "stopped at the deadline" in (run / "train.log").read_text()
    info = train("base", args, 7, run=run, save_every=1)
    assert "train_parts" not in info and steps_trained(run, what) == 2


def test_the_demo_set_record_counts_the_whole_sets_frames_also_when_generation_resumed_a_finished_set(
    tiny_dataset, tmp_path
):
    from fm_il.generate import generate_dataset

    root = tmp_path / "demos"
    shutil.copytree(tiny_dataset, root)
    gen = generate_dataset("PickObject-v0", root, n_episodes=2, seed=0, resume=True, progress=False)
    assert gen.frames == 0  # the resumed call wrote nothing: the count must come from the dataset
    demos = demo_set_record(gen, "scripted")
    total = LeRobotDatasetMetadata("fm_il/PickObject-v0", root=root).total_frames
    assert demos["total_frames"] == total > 0 and demos["episodes"] == 2 and demos["root"] == str(root)


def test_benchmarks_stop_on_demos_whose_generation_was_interrupted(tmp_path, monkeypatch):
    """Ctrl-C / SIGTERM stops a generation early and it returns (episodes kept, ``interrupted`` set): a benchmark
    stops there, naming it, rather than train or fine-tune on the few demos written so far."""
    import fm_il.generate
    from benchmarks.common import complete_demos
    from fm_il.generate import GenerationResult

    calls = []

    def generate(task, root, n_episodes, seed, resume, progress, **kwargs):
        calls.append((task, root, n_episodes, seed, resume, progress, kwargs))
        return GenerationResult(root, episodes=25 if interrupted else 100, frames=0, attempts=25, seconds=1.0,
                                interrupted=interrupted)  # fmt: skip

    monkeypatch.setattr(fm_il.generate, "generate_dataset", generate)
    interrupted = True
    with pytest.raises(SystemExit, match=r"stopped while generating .*demos \(25 of 100 demos kept\); rerun"):
        complete_demos("MoveBucket-v0", tmp_path / "demos", 100, expert="rl")
    interrupted = False
    assert complete_demos("MoveBucket-v0", tmp_path / "demos", 100, expert="rl").episodes == 100
    assert calls[-1] == ("MoveBucket-v0", tmp_path / "demos", 100, 0, False, False, {"expert": "rl"})
