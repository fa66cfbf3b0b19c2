"""The ablation benchmark: an observation ablation's own demos and evaluation flags; end to end at a toy
budget, the paired evaluation of arg-max mixing, the results file and a rerun that skips what is done."""

import json
import sys

from benchmarks import bench_ablations, common
from benchmarks.bench_ablations import ABLATIONS, dataset_root, env_flags

TASK = "OpenCabinetDrawer-v0"


def test_observation_options_become_eval_flags_and_their_own_dataset():
    assert env_flags({"robot_points": False}) == ("--env.robot_points=false",)
    assert env_flags({"camera_mount": "base"}) == ("--env.camera_mount=base",)
    assert env_flags({}) == ()
    plain = dataset_root(TASK, ABLATIONS["learned_se3"], 100, "rl")
    assert plain == common.task_dataset_root(
        TASK, 100, "rl"
    )  # a policy ablation learns from the table's demos
    assert (
        dataset_root(TASK, ABLATIONS["no_robot_points"], 100, "rl").name == plain.name + "_robot_points-false"
    )


def test_the_rgbd_rows_have_their_own_demos_loader_and_eval_observation():
    from benchmarks.bench_rgbd import ROWS

    plain = common.task_dataset_root(TASK, 100, "rl")
    assert dataset_root(TASK, ROWS["rgbd"], 100, "rl").name == plain.name + "_rgbd"
    assert env_flags(ROWS["rgbd"].observation) == ("--env.observation=rgbd",)
    assert not ROWS["rgbd"].fast_data and ROWS["no_segmentation"].fast_data  # LeRobotDataset reads images
    assert (
        dataset_root(TASK, ROWS["no_segmentation"], 100, "rl") == plain
    )  # the table's demos, fewer channels
    assert "--policy.segmentation=false" in ROWS["no_segmentation"].train_flags


def test_runs_are_recorded_and_not_rerun(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(common, "RESULTS", tmp_path / "results")
    argv = ["bench_ablations", "--ablations", "argmax_mixing", "--tasks", TASK, "--seeds", "1000", "--demos", "1", "--steps", "2",
            "--eval-episodes", "1", "--eval-batch-size", "1", "--output-dir", str(tmp_path / "out")]  # fmt: skip
    monkeypatch.setattr(sys, "argv", argv)
    bench_ablations.main()
    results = json.loads((tmp_path / "results" / "ablations.json").read_text())
    runs = {(r["ablation"], r["variant"]): r for r in results["runs"]}
    assert set(runs) == {("argmax_mixing", "fm_ma")}  # the other tasks' rows are not this queue's
    mw = runs["argmax_mixing", "fm_ma"]
    assert mw["eval_flags"] == ["--policy.eval_mixing=mw"] and mw["plain"]["episodes"][0]["seed"] == 2000
    assert mw["episodes"][0]["seed"] == 2000  # both evaluations on the same episode
    before = (tmp_path / "results" / "ablations.json").read_text()
    bench_ablations.main()  # everything is there: nothing is trained or evaluated again
    assert (
        json.loads((tmp_path / "results" / "ablations.json").read_text())["runs"]
        == json.loads(before)["runs"]
    )
