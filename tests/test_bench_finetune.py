"""The fine-tuning benchmark starts from the BC run it names: its run folder, else the package's copy of it, else
the copy it trained itself."""

import argparse
import json

import pytest

from benchmarks import bench_finetune, common
from benchmarks.bench_finetune import bc_run, shipped_copy, starting_point
from benchmarks.common import RUN_MODEL, run_expert
from fm_il_apps.shipped import bc_provenance, shipped_bc_policy, shipped_tasks


@pytest.mark.parametrize("task", shipped_tasks())
def test_the_shipped_policy_stands_in_only_for_the_run_it_was_shipped_from(task):
    prov = bc_provenance(task)  # the shipped BC policy (itself, or the one a shipped fine-tuned policy holds)
    run = bc_run(task, prov["variant"], prov["seed"], run_expert(prov))  # on the shipped run's expert's demos
    assert run is not None, f"{task}: the shipped run is not in its BC results"
    assert shipped_copy(task, run) == shipped_bc_policy(task)
    assert shipped_copy(task, run | {"seed": run["seed"] + 1}) is None
    other_demos = "rl" if run_expert(run) == "scripted" else "scripted"
    assert shipped_copy(task, run | {"expert": other_demos}) is None
    assert shipped_copy(task, run | {"train_flags": run["train_flags"][:-1]}) is None
    other = next(v for v in ("fm_ma", "fm_ma_target") if v != run["variant"])
    assert shipped_copy(task, run | {"variant": other}) is None


def test_the_studys_default_demos_are_the_shipped_policys_and_a_run_is_told_apart_by_them():
    from benchmarks.bench_finetune import budget_suffix, run_key, study_expert

    assert study_expert("PickObject-v0") == run_expert(bc_provenance("PickObject-v0"))
    # a run recorded before the runs named their demos: the scripted expert's
    old = {"seed": 1001, "settings": "gentle"}
    assert run_key(old) == (1001, "gentle", "scripted", 100_000) != run_key(old | {"expert": "rl"})
    # a longer run of the same settings and seed is a row of its own, in a folder of its own
    assert run_key(old | {"env_steps": 300_000}) != run_key(old | {"env_steps": 100_000}) == run_key(old)
    assert budget_suffix(100_000) == "" and budget_suffix(300_000) == "_300k"


@pytest.mark.parametrize("task", shipped_tasks())
def test_a_run_started_from_the_shipped_copy_names_the_bc_run_it_came_from(task):
    prov = bc_provenance(task)
    run = bc_run(task, prov["variant"], prov["seed"], run_expert(prov))
    start = starting_point(shipped_copy(task, run), run)
    # the package folder's contents change when another policy ships; the run folder stays this run's
    assert start["bc_checkpoint"] == str(shipped_bc_policy(task))
    assert start["bc_run_dir"] == run["run_dir"] != start["bc_checkpoint"]
    assert start["bc_success_rate"] == run["success_rate"]


def _bc_args(tmp_path, expert="scripted"):
    # a seed no BC table records, so the starting point is one bench_finetune trains itself
    return argparse.Namespace(task="OpenCabinetDoor-v0", variant="fm_ma_target", expert=expert,
                              output_dir=tmp_path, eval_episodes=2, eval_batch_size=1, deadline=None)  # fmt: skip


def test_a_resumed_fine_tuning_reuses_the_bc_run_it_trained_itself(tmp_path, monkeypatch):
    def must_not_train(*args, **kwargs):
        raise AssertionError("trained the starting point again")

    monkeypatch.setattr(bench_finetune, "train", must_not_train)
    monkeypatch.setattr(bench_finetune, "complete_demos", lambda *a, **k: None)
    run_dir = tmp_path / "bc" / "fm_ma_target_seed4242"
    run_dir.mkdir(parents=True)
    (run_dir / bench_finetune.BC_RESULT).write_text(
        json.dumps({"run_dir": str(run_dir), "success_rate": 0.4})
    )
    model, info = bench_finetune.bc_checkpoint(_bc_args(tmp_path), 4242)
    assert model == run_dir / RUN_MODEL
    assert info == {"run_dir": str(run_dir), "success_rate": 0.4}
    # the same variant and seed on the RL expert's demos is another run: it is trained, not taken from this one
    with pytest.raises(AssertionError, match="trained the starting point again"):
        bench_finetune.bc_checkpoint(_bc_args(tmp_path, expert="rl"), 4242)


def test_a_bc_run_cut_short_is_trained_on_and_evaluated_only_once_trained(tmp_path, monkeypatch):
    """A BC starting point that the deadline stopped has no result (nothing evaluated a half-trained policy);
    the call that finishes it evaluates its own checkpoint once and keeps the result; later calls reuse it."""
    monkeypatch.setattr(bench_finetune, "complete_demos", lambda *a, **k: None)
    run_dir = tmp_path / "bc" / "fm_ma_target_seed4242"

    def must_not_evaluate(*a, **k):
        raise AssertionError("evaluated a policy that is not (or no longer needs to be) evaluated")

    monkeypatch.setattr(bench_finetune, "evaluate", must_not_evaluate)
    monkeypatch.setattr(bench_finetune, "train", lambda *a, **k: None)  # the deadline stopped it
    assert bench_finetune.bc_checkpoint(_bc_args(tmp_path), 4242) is None
    assert not (run_dir / bench_finetune.BC_RESULT).exists()

    def train(variant, rargs, seed, flags, where, save_every, deadline):  # resumable, bounded by the deadline
        assert where == run_dir and save_every == bench_finetune.SAVE_EVERY and deadline is None
        where.mkdir(parents=True)  # as bench_bc.train's run folder
        return {"run_dir": str(where)}

    evaluated = []
    monkeypatch.setattr(bench_finetune, "train", train)
    monkeypatch.setattr(
        bench_finetune, "evaluate", lambda model, *a, **k: evaluated.append(model) or {"success_rate": 0.5}
    )
    model, info = bench_finetune.bc_checkpoint(_bc_args(tmp_path), 4242)
    assert model == run_dir / RUN_MODEL and evaluated == [model]  # its own checkpoint, once
    assert info == {"run_dir": str(run_dir), "success_rate": 0.5}
    assert json.loads((run_dir / bench_finetune.BC_RESULT).read_text()) == info
    monkeypatch.setattr(bench_finetune, "train", must_not_evaluate)
    monkeypatch.setattr(bench_finetune, "evaluate", must_not_evaluate)
    assert bench_finetune.bc_checkpoint(_bc_args(tmp_path), 4242) == (model, info)  # finished: taken as it is


def test_a_residual_row_evaluates_bc_and_the_chosen_checkpoint_on_the_same_fresh_episodes(
    tmp_path, monkeypatch
):
    """The reported before / after come from one episode set that chose nothing: not the BC table's episodes
    that chose the shipped policy, not the run's periodic ones, and after = the run's best/ (chosen on the
    training objects), not its last checkpoint."""
    from fm_il_apps.rl.finetune import BEST, RUN

    task, out = "PickObject-v0", tmp_path / "PickObject-v0"
    curve = [{"env_steps": 0, "wall_s": 0.0, "update": None},
             {"env_steps": 20000, "wall_s": 600.0, "update": {"env_steps_per_s": 40.0}},
             {"env_steps": 40000, "wall_s": 1300.0, "update": {"env_steps_per_s": 44.0}}]  # fmt: skip
    run_dir = out / f"{bench_finetune.RESIDUAL}_seed7"  # the default setting (fm-il finetune's defaults)
    run_dir.mkdir(parents=True)
    (run_dir / RUN).write_text(
        json.dumps({"best": {"env_steps": 20000}, "td3": {"num_envs": 2}, "demos": None})
    )
    evaluated = []

    def evaluate(model, where, args, seed, eval_seed=None, split="test"):
        evaluated.append((model, eval_seed, split, args.eval_episodes))
        return {
            "success_rate": 0.5 + 0.1 * len(evaluated),
            "n_episodes": args.eval_episodes,
            "eval_seed": eval_seed,
        }

    (run_dir / "curve.json").write_text(json.dumps(curve))  # finished: no demos to make
    (run_dir / BEST).mkdir()  # the chosen checkpoint's config says which split it trained on
    (run_dir / BEST / "finetune_config.json").write_text(json.dumps({"env": {"split": "train"}}))
    completed, fine_tuned_on = [], []
    # without this stub the test generated the 100 real demos into the working tree's outputs/ (minutes)
    monkeypatch.setattr(bench_finetune, "complete_demos", lambda *a, **k: completed.append((a, k)))
    monkeypatch.setattr(bench_finetune, "finetune", lambda *a: fine_tuned_on.append(a[-1]) or curve)
    monkeypatch.setattr(bench_finetune, "evaluate", evaluate)
    monkeypatch.setattr(bench_finetune, "loop_speeds", lambda *a: {"env_only_steps_per_s": 300.0})
    args = argparse.Namespace(
        task=task, output_dir=out, eval_episodes=100, eval_batch_size=5, shared_cpu=None, env_steps=100_000
    )
    row = bench_finetune.residual_run(args, 7)
    assert row["trained_on"] == "train" and "shared_cpu" not in row
    prov = bc_provenance(task)
    # the demos replayed are the shipped policy's own, made complete before fine-tuning starts
    n_demos = bench_finetune.ROWS[bench_finetune.RECIPE].demos
    demos = bench_finetune.bc_dataset(task, run_expert(prov), n_demos)
    assert completed == [((task, demos, n_demos), {"expert": run_expert(prov)})]
    assert fine_tuned_on == [(f"--td3.demos={demos}",)]
    assert evaluated == [(shipped_bc_policy(task), bench_finetune.FINAL_EVAL_SEED, "test", 100),
                         (run_dir / BEST, bench_finetune.FINAL_EVAL_SEED, "test", 100)]  # fmt: skip
    chose_shipped = range(prov["eval_seed"], prov["eval_seed"] + prov["n_episodes"])
    periodic = range(bench_finetune.PERIODIC_EVAL_SEED, bench_finetune.PERIODIC_EVAL_SEED + 1000)
    fresh = range(bench_finetune.FINAL_EVAL_SEED, bench_finetune.FINAL_EVAL_SEED + 100)
    assert not set(fresh) & (set(chose_shipped) | set(periodic))
    assert (row["start"]["success_rate"], row["final"]["success_rate"]) == (0.6, 0.7)
    assert (
        row["chosen_env_steps"] == 20000
        and row["env_steps"] == 40000
        and row["env_steps_per_s_median"] == 42.0
    )
    assert (row["variant"], row["seed"], row["settings"]) == (prov["variant"], 7, bench_finetune.RESIDUAL)


def test_a_finished_run_is_saved_beside_the_rows_written_while_it_ran(tmp_path, monkeypatch):
    """``save_run`` reads the results file again: a row another process wrote during the hour a run takes
    stays, the run's own earlier row is replaced."""
    monkeypatch.setattr(bench_finetune, "RESULTS", tmp_path)
    monkeypatch.setattr(common, "RESULTS", tmp_path)  # where write_result writes
    monkeypatch.setattr(bench_finetune, "plot", lambda *a: None)
    row = lambda seed, settings, after: {"seed": seed, "settings": settings, "expert": "rl", "final": after}  # noqa: E731
    path = tmp_path / "finetune_PickObject-v0.json"
    # row 2 written by another process while this run trained (its own row 1 from an earlier try)
    path.write_text(json.dumps({"runs": [row(1, "a", 0.5), row(2, "b", 0.7)]}))
    runs = bench_finetune.save_run("PickObject-v0", (1, "a", "rl", 100_000), row(1, "a", 0.9))
    saved = json.loads(path.read_text())["runs"]
    assert saved == runs == [row(1, "a", 0.9), row(2, "b", 0.7)]


def test_the_default_setting_is_fm_il_finetunes_defaults_and_old_rows_keep_their_settings():
    """Every residual setting is a change on top of the defaults until session 46 (pinned in its command):
    the default setting trains what ``fm-il finetune`` does with no ``--td3.*`` flag, and ``residual_td3``
    (a row's "defaults" then) still trains TD3+BC on the sparse reward."""
    from fm_il_apps.rl.residual_td3 import ResidualTD3Config

    flags = bench_finetune.command_flags
    assert bench_finetune.td3_config(flags(bench_finetune.RESIDUAL)) == ResidualTD3Config()
    old = bench_finetune.td3_config(flags("residual_td3"))
    assert (old.actor_loss, old.reward, old.critic_state, old.actor_lr) == ("td3_bc", "sparse", False, 1e-5)
    assert (old.critic_warmup_updates, old.crr_filter, old.crr_demos) == (5000, "min", True)
    assert bench_finetune.td3_config(flags("residual_td3_dense")).reward == "dense"  # the change wins
    assert flags("gentle") == bench_finetune.SETTINGS["gentle"]  # PPO settings pin nothing


def test_the_curve_plot_marks_each_actor_a_rollback_let_go(tmp_path):
    """The periodic line is the policy after a rollback; the actor it replaced is an x at its own held-out
    success, so the plot shows the dip the guard caught."""
    evals = {"eval": {"pc_success": 90.0}, "eval_train": {"pc_success": 80.0}}
    curve = [{"env_steps": 0, "train_return_mean": None, **evals},
             {"env_steps": 20000, "train_return_mean": 5.0, "train_success": 0.6, **evals,
              "rolled_back_to": 0, "eval_rolled_back": {"pc_success": 40.0}}]  # fmt: skip
    run = {"settings": "residual_td3_x", "seed": 1000, "curve": curve}
    fig = bench_finetune.plot("MoveBucket-v0", [run], tmp_path / "curve.png")
    assert (tmp_path / "curve.png").exists()
    marks = [c.get_offsets().tolist() for c in fig.axes[0].collections]
    assert marks == [[[20000.0, 40.0]]]
    # the legend sits below the panels, not over the curves
    assert fig.axes[0].get_legend() is None
    assert [t.get_text() for t in fig.legends[0].get_texts()] == ["residual_td3_x, seed 1000"]


def test_replot_redraws_the_png_from_the_json_alone(tmp_path, monkeypatch):
    evals = {"eval": {"pc_success": 90.0}, "eval_train": {"pc_success": 80.0}}
    run = {
        "settings": "residual_td3_x",
        "seed": 1000,
        "curve": [{"env_steps": 0, "train_return_mean": None, **evals}],
    }
    (tmp_path / "finetune_MoveBucket-v0.json").write_text(json.dumps({"runs": [run]}))
    monkeypatch.setattr(bench_finetune, "RESULTS", tmp_path)
    monkeypatch.setattr("sys.argv", ["bench_finetune", "--task", "MoveBucket-v0", "--replot"])
    bench_finetune.main()
    assert (tmp_path / "finetune_MoveBucket-v0.png").stat().st_size > 0
