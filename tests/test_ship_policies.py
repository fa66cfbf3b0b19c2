"""Which BC run ships: the best FM-MA run, never a worse one because only its checkpoint is at hand."""

from pathlib import Path

import pytest

from benchmarks.common import RUN_MODEL
from benchmarks.ship_policies import decide


def run(variant: str, seed: int, success: float, run_dir: Path, with_checkpoint: bool) -> dict:
    if with_checkpoint:
        (run_dir / RUN_MODEL).mkdir(parents=True)
        (run_dir / RUN_MODEL / "model.safetensors").write_bytes(b"weights")
    return {"variant": variant, "seed": seed, "success_rate": success, "run_dir": str(run_dir)}


@pytest.mark.parametrize(("new_success", "expected"), [(0.60, "keep"), (0.70, "ship")])
def test_a_new_run_replaces_the_shipped_one_only_when_it_is_better(tmp_path: Path, new_success, expected):
    """The shipped run's checkpoint is gone (a fresh clone); the new run's is at hand."""
    shipped_run = run("fm_ma", 1001, 0.68, tmp_path / "gone", with_checkpoint=False)
    new = run("fm_ma_target", 1001, new_success, tmp_path / "new", with_checkpoint=True)
    action, best = decide([shipped_run, new], {"variant": "fm_ma", "seed": 1001})
    assert (action, best) == (expected, shipped_run if expected == "keep" else new)
    assert decide([new], None) == ("ship", new)  # nothing shipped yet


def test_decide_reports_a_best_run_whose_checkpoint_is_gone(tmp_path: Path):
    shipped_run = run("fm_ma", 1000, 0.50, tmp_path / "a", with_checkpoint=True)
    lost = run("fm_ma", 1001, 0.70, tmp_path / "b", with_checkpoint=False)
    assert decide([shipped_run, lost], {"variant": "fm_ma", "seed": 1000}) == ("missing", lost)


def test_decide_breaks_ties_by_the_lower_seed(tmp_path: Path):
    low = run("fm_ma", 1000, 0.70, tmp_path / "a", with_checkpoint=True)
    high = run("fm_ma", 1002, 0.70, tmp_path / "b", with_checkpoint=True)
    assert decide([high, low], None) == ("ship", low)


def test_the_fresh_evaluation_is_of_the_shipped_weights_and_reused_only_for_them(tmp_path, monkeypatch):
    """The stated success comes from episodes that chose nothing; it is measured again when the weights or the
    episode count change, never carried over to other weights."""
    import benchmarks.bench_bc
    from benchmarks import ship_policies

    policy = tmp_path / "PickObject-v0"
    policy.mkdir()
    (policy / "model.safetensors").write_bytes(b"weights A")
    monkeypatch.setattr(ship_policies, "shipped_policy", lambda task: policy)
    calls = []

    def evaluate(model, out, args, seed, eval_seed=None, split="test"):
        calls.append((model, args.eval_episodes, eval_seed))
        return {"success_rate": 0.8, "n_episodes": args.eval_episodes, "eval_seed": eval_seed, "eval_split": split,
                "stage_breakdown": {}, "eval_seconds": 1.0}  # fmt: skip

    monkeypatch.setattr(benchmarks.bench_bc, "evaluate", evaluate)
    record = {"held_out_success": 0.9, "eval_seed": 2002, "n_episodes": 50}
    record["fresh_eval"] = ship_policies.fresh_evaluation("PickObject-v0", 100, record)
    assert calls == [(policy, 100, ship_policies.FRESH_EVAL_SEED)]
    assert not set(range(2002, 2052)) & set(
        range(ship_policies.FRESH_EVAL_SEED, ship_policies.FRESH_EVAL_SEED + 100)
    )
    assert (
        ship_policies.fresh_evaluation("PickObject-v0", 100, record) is record["fresh_eval"]
        and len(calls) == 1
    )
    ship_policies.fresh_evaluation("PickObject-v0", 200, record)
    (policy / "model.safetensors").write_bytes(b"weights B")
    ship_policies.fresh_evaluation("PickObject-v0", 100, record)
    assert [c[1] for c in calls] == [100, 200, 100]
