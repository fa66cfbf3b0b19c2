"""Which BC run ships: the best FM-MA run, never a worse one because only its checkpoint is at hand."""

from pathlib import Path

from benchmarks.ship_policies import CHECKPOINT, decide


def run(variant: str, seed: int, success: float, run_dir: Path, with_checkpoint: bool) -> dict:
    if with_checkpoint:
        (run_dir / CHECKPOINT).mkdir(parents=True)
        (run_dir / CHECKPOINT / "model.safetensors").write_bytes(b"weights")
    return {"variant": variant, "seed": seed, "success_rate": success, "run_dir": str(run_dir)}


def test_decide_keeps_the_shipped_best_run_even_without_its_checkpoint(tmp_path: Path):
    shipped_run = run("fm_ma", 1001, 0.68, tmp_path / "gone", with_checkpoint=False)
    newer = run("fm_ma_target", 1001, 0.60, tmp_path / "new", with_checkpoint=True)
    assert decide([shipped_run, newer], {"variant": "fm_ma", "seed": 1001}) == ("keep", shipped_run)


def test_decide_ships_a_better_run_whose_checkpoint_exists(tmp_path: Path):
    shipped_run = run("fm_ma", 1001, 0.68, tmp_path / "gone", with_checkpoint=False)
    better = run("fm_ma_target", 1001, 0.70, tmp_path / "new", with_checkpoint=True)
    assert decide([shipped_run, better], {"variant": "fm_ma", "seed": 1001}) == ("ship", better)
    assert decide([better], None) == ("ship", better)  # nothing shipped yet


def test_decide_reports_a_best_run_whose_checkpoint_is_gone(tmp_path: Path):
    shipped_run = run("fm_ma", 1000, 0.50, tmp_path / "a", with_checkpoint=True)
    lost = run("fm_ma", 1001, 0.70, tmp_path / "b", with_checkpoint=False)
    assert decide([shipped_run, lost], {"variant": "fm_ma", "seed": 1000}) == ("missing", lost)


def test_decide_breaks_ties_by_the_lower_seed(tmp_path: Path):
    low = run("fm_ma", 1000, 0.70, tmp_path / "a", with_checkpoint=True)
    high = run("fm_ma", 1002, 0.70, tmp_path / "b", with_checkpoint=True)
    assert decide([high, low], None) == ("ship", low)
