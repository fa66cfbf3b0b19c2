"""The experts benchmark keeps each setting's PPO run apart, so other flags never resume an old run."""

from pathlib import Path

from benchmarks.bench_experts import run_dir


def test_run_dir_names_the_start_and_every_flag_in_either_spelling():
    root = Path("outputs/bench_experts/PickObject-v0")
    assert run_dir("PickObject-v0", "clone", []) == root / "clone"
    spaced = ["--ppo.lr", "3e-5", "--ppo.initial_log_std", "-3.5"]
    assert (
        run_dir("PickObject-v0", "residual", spaced) == root / "residual_ppo.lr=3e-5_ppo.initial_log_std=-3.5"
    )
    assert run_dir("PickObject-v0", "residual", ["--ppo.lr=3e-5", "--ppo.initial_log_std=-3.5"]) == run_dir(
        "PickObject-v0", "residual", spaced
    )
    assert run_dir("PickObject-v0", "residual", spaced) != run_dir("PickObject-v0", "residual", spaced[:2])
