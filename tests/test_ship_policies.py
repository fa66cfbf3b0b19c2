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
                "stage_breakdown": {}, "eval_seconds": 1.0, "episodes": []}  # fmt: skip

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


def outcomes(rate: float, start: int = 0) -> list[dict]:
    """50 episodes, ``rate`` of them succeeded (consecutive, from ``start``)."""
    wins = set(range(start, start + round(50 * rate)))
    return [{"seed": 100_000 + i, "success": i in wins} for i in range(50)]


def finetune_row(
    seed: int, bc: float, final: float, run_dir: Path, trained_on: str = "train", **extra
) -> dict:
    """A residual row whose fine-tuned policy succeeded on every episode its BC policy did, and more (or fewer)."""
    return {"seed": seed, "settings": "residual_td3_crr_online_warmup20k_bounds_dense_state", "settings_flags": ["--algo=residual_td3"], "expert": "rl",
            "variant": "fm_ma", "policy": "frameminer_ma", "frames": ["base", "ee"], "env_steps": 100_000,
            "chosen_env_steps": 60_000, "finetune_wall_s": 3000.0, "cpu": "cpu", "trained_on": trained_on,
            "run_dir": str(run_dir),
            "start": {"success_rate": bc, "n_episodes": 50, "eval_seed": 100_000, "eval_split": "test",
                      "episodes": outcomes(bc)},
            "final": {"success_rate": final, "n_episodes": 50, "eval_seed": 100_000, "eval_split": "test",
                      "episodes": outcomes(final)}, **extra}  # fmt: skip


def test_the_best_fine_tuning_that_beat_bc_ships_with_its_bc_policy_and_both_get_the_fresh_episodes(
    tmp_path, monkeypatch, capsys
):
    """Candidates: rows on the training objects that beat BC on their final episodes; the best ships in the BC
    policy's place, the BC policy inside it; the stated success and its "before" on the same fresh episodes;
    the next call keeps it; with no row left that beats BC the BC policy ships alone again."""
    from test_rl import TASK, write_checkpoint
    from test_shipped import fine_tuned

    import benchmarks.bench_bc
    import benchmarks.bench_finetune
    import benchmarks.common
    import fm_il_apps.shipped as shipped
    from benchmarks import ship_policies

    monkeypatch.setattr(shipped, "shipped_root", lambda: tmp_path / "pretrained")
    for module in (ship_policies, benchmarks.bench_finetune):
        for name in ("shipped_policy", "shipped_bc_policy"):
            if hasattr(module, name):
                monkeypatch.setattr(module, name, getattr(shipped, name))
    bc_record = {"task": TASK, "variant": "fm_ma", "seed": 1000, "held_out_success": 0.8, "n_episodes": 50,
                 "chosen_from": [{"success": 0.8}], "bytes": 1, "path": "p"}  # fmt: skip
    bc = shipped.ship_checkpoint(write_checkpoint(tmp_path / "bc", "frameminer_ma"), TASK, bc_record)
    best_run = tmp_path / "runs" / "best_row"
    (best_run / "best").parent.mkdir(parents=True)
    fine_tuned(tmp_path, bc).rename(best_run / "best")
    rows = [
        finetune_row(1000, 0.80, 0.90, tmp_path / "gone"),  # 5 won: no checkpoint, but not the best
        finetune_row(1001, 0.86, 0.94, best_run),  # 4 won, 0 lost: p = 1/16
        finetune_row(1002, 0.86, 0.98, tmp_path / "held_out", trained_on="test"),  # on held-out objects
        finetune_row(1003, 0.90, 0.88, tmp_path / "lost"),  # lost to BC
        finetune_row(1004, 0.86, 0.96, tmp_path / "noise"),  # 7 won, 3 lost (below): p = 0.17, chance
    ]  # fmt: skip
    rows[-1]["final"]["episodes"] = outcomes(0.96, start=3)
    monkeypatch.setattr(benchmarks.bench_finetune, "saved_runs", lambda task: rows)
    monkeypatch.setattr(benchmarks.common, "RESULTS", tmp_path / "results")
    evaluated = []

    def evaluate(model, out, args, seed, eval_seed=None, split="test"):
        evaluated.append((Path(model), eval_seed))
        ft = (Path(model) / "finetune_config.json").exists()
        wins = (confirm_wins if ft else 8) if eval_seed == ship_policies.CONFIRM_EVAL_SEED else 0
        return {"success_rate": 0.95 if ft else 0.89, "n_episodes": args.eval_episodes, "eval_seed": eval_seed,
                "eval_split": split, "stage_breakdown": {}, "eval_seconds": 1.0,
                "episodes": [{"seed": eval_seed + i, "success": i < wins} for i in range(10)]}  # fmt: skip

    monkeypatch.setattr(benchmarks.bench_bc, "evaluate", evaluate)
    assert [r["seed"] for r in ship_policies.finetuned_candidates(TASK)] == [1000, 1001]
    assert [ship_policies.won_lost(r) for r in rows] == [(5, 0), (4, 0), (6, 0), (0, 1), (7, 3)]
    record = {TASK: dict(bc_record)}
    confirm_wins = 8  # on the confirmation episodes the candidate wins none more than BC: BC stays
    ship_policies.ship_finetuned(TASK, record, episodes=100)
    assert "kind" not in record[TASK] and shipped.provenance(TASK)["seed"] == 1000
    assert not (shipped.shipped_policy(TASK) / shipped.BC_BASE).exists()
    checkpoint = best_run / "best"
    bc_model = shipped.shipped_policy(TASK)
    assert evaluated == [
        (checkpoint, ship_policies.CONFIRM_EVAL_SEED),
        (bc_model, ship_policies.CONFIRM_EVAL_SEED),
    ]
    ship_policies.ship_finetuned(TASK, record, episodes=100)  # confirmed once: not evaluated again
    assert len(evaluated) == 2 and "kind" not in record[TASK]
    evaluated.clear()
    confirm_wins = 9  # the same weights confirmed anew (the saved confirmations gone) win one more: it ships
    (tmp_path / "results" / f"{ship_policies.CONFIRMATIONS}.json").unlink()
    ship_policies.ship_finetuned(TASK, record, episodes=100)
    out = shipped.shipped_policy(TASK)
    assert record[TASK]["kind"] == "finetuned" and record[TASK]["seed"] == 1001
    assert shipped.shipped_bc_policy(TASK) == out / shipped.BC_BASE and shipped.holds_base(
        out, out / shipped.BC_BASE
    )
    assert evaluated == [
        (checkpoint, ship_policies.CONFIRM_EVAL_SEED),
        (bc_model, ship_policies.CONFIRM_EVAL_SEED),
        (out / shipped.BC_BASE, ship_policies.FRESH_EVAL_SEED),
        (out, ship_policies.FRESH_EVAL_SEED),
    ]
    prov = shipped.provenance(TASK)
    assert (prov["fresh_eval"]["success_rate"], prov["bc_base"]["fresh_eval"]["success_rate"]) == (0.95, 0.89)
    assert (
        prov["held_out_success"] == 0.94
        and prov["bc_held_out_success"] == 0.86
        and len(prov["chosen_from"]) == 2
    )
    assert shipped.bc_provenance(TASK)["fresh_eval"]["success_rate"] == 0.89

    ship_policies.ship_finetuned(TASK, record, episodes=100)  # nothing new: kept, evaluated again never
    assert len(evaluated) == 4 and record[TASK]["kind"] == "finetuned"
    assert "1 won, 0 lost" in prov["confirmation"]  # on the confirmation episodes
    rows[:] = rows[2:]  # the rows that beat BC are gone
    ship_policies.ship_finetuned(TASK, record, episodes=100)
    assert "kind" not in record[TASK] and not (out / shipped.BC_BASE).exists()
    assert shipped.provenance(TASK)["fresh_eval"]["success_rate"] == 0.89

    # a shipped fine-tuned policy that does not hold on the confirmation episodes (confirmed anew: it may have
    # shipped before the rule) gives way to its BC policy
    rows[:] = [finetune_row(1001, 0.86, 0.94, best_run)]
    ship_policies.ship_finetuned(TASK, record, episodes=100)  # confirmed before (cached): it ships again
    assert record[TASK]["kind"] == "finetuned"
    (tmp_path / "results" / f"{ship_policies.CONFIRMATIONS}.json").unlink()
    confirm_wins, evaluated[:] = 8, []
    ship_policies.ship_finetuned(TASK, record, episodes=100)
    assert evaluated == [
        (out, ship_policies.CONFIRM_EVAL_SEED),
        (out / shipped.BC_BASE, ship_policies.CONFIRM_EVAL_SEED),
    ]
    assert "kind" not in record[TASK] and not (out / shipped.BC_BASE).exists()

    # a longer run of the same settings and seed is another row: it ships as itself, not as the one kept
    confirm_wins = 9
    (tmp_path / "results" / f"{ship_policies.CONFIRMATIONS}.json").unlink()
    ship_policies.ship_finetuned(TASK, record, episodes=100)
    assert (record[TASK]["kind"], record[TASK]["env_steps_run"]) == ("finetuned", 100_000)
    rows.append(finetune_row(1001, 0.86, 0.98, best_run) | {"env_steps": 250_000})
    capsys.readouterr()
    ship_policies.ship_finetuned(TASK, record, episodes=100)
    assert "shipped fine-tuned" in capsys.readouterr().out  # not "kept"
    assert record[TASK]["env_steps_run"] == 250_000 and shipped.provenance(TASK)["held_out_success"] == 0.98
