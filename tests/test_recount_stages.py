"""benchmarks.recount_stages recounts an old record from its eval folder, and only from the same evaluation."""

import json

from benchmarks import recount_stages
from benchmarks.report import _counted_successes

STAGES = ["reach", "grasp", "open"]
# Episode 0 succeeded without `reach` (counted under `reach` before commit 4a95ee6), 1 failed at grasp.
PER_EPISODE = [
    {"seed": 2000, "success": True, "stages": {"reach": None, "grasp": 30, "open": 60}},
    {"seed": 2001, "success": False, "stages": {"reach": 20, "grasp": None, "open": None}},
]
OLD = {"n_episodes": 2, "first_missed_stage": {"reach": 1, "grasp": 1, "open": 0, "succeeded": 0}}


def old_run(run_dir, episodes=PER_EPISODE) -> dict:
    return {"variant": "base", "seed": 1000, "run_dir": str(run_dir), "stage_breakdown": OLD,
            "episodes": [{"seed": e["seed"], "success": e["success"]} for e in episodes]}  # fmt: skip


def write_eval(run_dir, episodes=PER_EPISODE) -> None:
    (run_dir / "eval").mkdir(parents=True)
    info = {"fm_il_stages": {"stages": STAGES, "per_episode": episodes}}
    (run_dir / "eval" / "eval_info.json").write_text(json.dumps(info))


def test_an_old_record_is_recounted_from_its_eval_folder(tmp_path):
    kept, gone, other = tmp_path / "kept", tmp_path / "gone", tmp_path / "other"
    write_eval(kept)
    # "other" was evaluated again since (another seed range): its episodes are not the record's.
    write_eval(other, [{**e, "seed": e["seed"] + 100} for e in PER_EPISODE])
    results = tmp_path / "bc_T.json"
    header = {"benchmark": "bc_T", "date": "then", "machine": {"cpu": "x"}}
    results.write_text(json.dumps({**header, "runs": [old_run(kept), old_run(gone), old_run(other)]}))
    assert [_counted_successes(r) for r in json.loads(results.read_text())["runs"]] == [1, 1, 1]

    assert recount_stages.recount_file(results) == 1
    after = json.loads(results.read_text())
    assert {k: after[k] for k in header} == header
    new, unchanged, not_ours = after["runs"]
    assert new["stage_breakdown"]["first_missed_stage"] == {"reach": 0, "grasp": 1, "open": 0, "succeeded": 1}
    assert new["stage_breakdown_recounted"].endswith("kept/eval/eval_info.json")
    assert [_counted_successes(r) for r in after["runs"]] == [0, 1, 1]
    assert unchanged == old_run(gone) and not_ours == old_run(other)
    assert recount_stages.recount_file(results) == 0  # a second pass finds nothing to change
