"""The README's and benchmarks/README.md's results blocks render from the committed JSON."""

import json

from benchmarks import report
from benchmarks.common import cpu_slug


def test_both_blocks_render_from_the_results(tmp_path, monkeypatch):
    readme, details = tmp_path / "README.md", tmp_path / "BENCH.md"
    for path in (readme, details):
        path.write_text(f"before\n{report.START}\nSTALE-BLOCK\n{report.END}\nafter\n")
    monkeypatch.setattr(report, "README", readme)
    monkeypatch.setattr(report, "BENCH_README", details)
    report.main()
    top, rest = readme.read_text(), details.read_text()
    assert top.startswith("before\n") and top.endswith("after\n") and "STALE-BLOCK" not in top
    shipped = json.loads((report.RESULTS / "shipped_policies.json").read_text())["shipped"]["PickObject-v0"]
    fresh = shipped.get("fresh_eval")
    stated = f"{100 * fresh['success_rate']:.0f} % ({fresh['n_episodes']})" if fresh else "not measured yet"
    row = (f"| `PickObject-v0` | FM-MA (base + ee) | {stated} | {100 * shipped['held_out_success']:.0f} % | "
           f"{shipped['n_episodes']} |")  # fmt: skip
    assert row in top
    assert "BC on OpenCabinetDrawer-v0 with the recommended recipe" in top  # the headline tables stay on top
    assert "policy compute (" in rest and "policy compute (" not in top  # the long tables moved
    assert "BC recipe on PickObject-v0" in rest and "BC recipe on PickObject-v0" not in top


def bc_run(variant: str, policy: str, frames: list[str], success: float, seed: int = 1000, **more) -> dict:
    """A ``bench_task_bc`` run record with what the table reads."""
    return {"variant": variant, "seed": seed, "policy": policy, "frames": frames, "success_rate": success,
            "train_seconds": 60.0, "stage_breakdown": {"first_missed_stage": {"reach": 1, "succeeded": 1}},
            **more}  # fmt: skip


def bc_record(runs: list[dict]) -> dict:
    return {
        "runs": runs,
        "recipe": "r",
        "steps": 1,
        "batch_size": 1,
        "dataset": {"episodes": 1, "expert_success": 1.0},
    }


def test_task_bc_rows_put_single_frames_first_and_quote_the_papers_ee_beside_each_hand(monkeypatch):
    run = bc_run
    hands = ["base", "ee_left", "ee_right"]
    runs = [run("fm_tg", "frameminer_tg", hands, 0.5), run("fm_ma_target", "frameminer_ma", [*hands, "target"], 0.6),
            run("ee_right", "fm_pointnet", ["ee_right"], 0.2), run("fm_ma", "frameminer_ma", hands, 0.7),
            run("base", "fm_pointnet", ["base"], 0.4)]  # fmt: skip
    bc = bc_record(runs)
    monkeypatch.setattr(report, "_load", lambda name: bc)
    rows = [line for line in report._task_bc_table("MoveBucket-v0") if line.startswith("| ") and "%" in line]
    labels = [row.split(" | ")[0].removeprefix("| ") for row in rows]
    assert labels == ["single frame: base", "single frame: ee_right", "FM-MA (base + ee_left + ee_right)",
                      "FM-TG (base + ee_left + ee_right)", "FM-MA (base + ee_left + ee_right + target)"]  # fmt: skip
    assert "80 ± 2 %" in rows[1]  # the paper's end-effector row, beside the hand


def test_task_bc_table_shows_the_runs_on_its_datasets_expert_only(monkeypatch):
    def run(seed, success, **expert):
        return bc_run("base", "fm_pointnet", ["base"], success, seed, **expert)

    # A run without "expert" was made before the RL experts: on the scripted expert's demos.
    bc = bc_record([run(1000, 0.4), run(1001, 0.2, expert="scripted"), run(1000, 0.9, expert="rl")])
    monkeypatch.setattr(report, "_load", lambda name: bc)
    lines = report._task_bc_table("PushChair-v0")
    assert (
        "1 scripted expert demos" in lines[0] and "runs on the rl expert's demos are in the JSON" in lines[0]
    )
    assert any(line.startswith("| single frame: base | 30 ± 14 % (40, 20) | 1000, 1001 |") for line in lines)

    bc["dataset"]["expert"] = "rl"
    lines = report._task_bc_table("PushChair-v0")
    assert "1 rl expert demos" in lines[0] and "scripted expert's demos are in the JSON" in lines[0]
    (row,) = [line for line in lines if line.startswith("| single frame: base |")]
    assert "| 90 " in row and "| 1000 |" in row


def test_task_bc_keeps_a_table_per_expert_the_latest_first(monkeypatch):
    def run(seed, success, expert):
        return bc_run("base", "fm_pointnet", ["base"], success, seed, expert=expert)

    demos = {
        e: {"episodes": 1, "expert": e, "expert_success": s} for e, s in (("scripted", 0.9), ("rl", 0.95))
    }
    bc = bc_record([run(1000, 0.4, "scripted"), run(1001, 0.2, "scripted")])
    bc |= {"expert": "rl", "datasets": demos}
    del bc["dataset"]
    monkeypatch.setattr(report, "_load", lambda name: bc)
    lines = report._task_bc_table("PushChair-v0")
    # The new default's demos have no finished run yet: said, and the earlier expert's table stays below it.
    assert (
        "1 rl expert demos (expert success 95 %" in lines[0]
        and lines[2] == "No run has finished on these demos yet."
    )
    (later,) = [line for line in lines if "1 scripted expert demos" in line]
    assert "before the task's default expert changed" in later and "before" not in lines[0]
    assert any(line.startswith("| single frame: base | 30 ± 14 % (40, 20) | 1000, 1001 |") for line in lines)

    bc["runs"].append(run(1000, 0.9, "rl"))
    lines = report._task_bc_table("PushChair-v0")
    first = lines.index(next(line for line in lines if line.startswith("| single frame: base")))
    assert lines[first].startswith("| single frame: base | 90 % (one seed) | 1000 |")


def test_experts_table_says_whether_the_package_ships_the_rows_expert_and_if_it_is_the_default(
    tmp_path, monkeypatch
):
    from fm_il.experts import rl

    monkeypatch.setattr(rl, "WEIGHTS", tmp_path)
    row = {"run_dir": "outputs/bench_experts/PushChair-v0/residual"}
    assert report._shipped_expert_cell("PushChair-v0", row) == "no"
    shipped = tmp_path / "PushChair-v0"
    shipped.mkdir()
    (shipped / "config.json").write_text("{}")

    def install(run: str, rl_success: float) -> str:
        comparison = {"episodes": 200, "run": run, "rl": {"success_rate": rl_success},
                      "scripted": {"success_rate": 0.905}}  # fmt: skip
        (shipped / "comparison.json").write_text(json.dumps(comparison))
        return report._shipped_expert_cell("PushChair-v0", row)

    measured = "92.5 % vs scripted 90.5 % on 200 training episodes"
    assert install(row["run_dir"], 0.925) == f"yes, the default ({measured})"
    assert install(row["run_dir"] + "/", 0.9).startswith("yes, not the default (90.0 % vs")
    assert install("outputs/elsewhere", 0.925) == "another run's (`outputs/elsewhere`)"


def test_pickobject_headline_gives_the_recipe_on_each_experts_demos_its_own_column(monkeypatch):
    """The recipe row on the RL expert's demos (same budget and flags, another expert) is a column beside the
    scripted demos' column; a lever row with other flags is not; a variant it has not run says so."""

    def row(expert="scripted", flags=("--a",)):
        return {
            "description": "d",
            "steps": 10,
            "batch_size": 2,
            "flags": list(flags),
            "demos": 100,
            "expert": expert,
        }

    def run(row_name, variant, success, seed=1000):
        return {"row": row_name, "variant": variant, "seed": seed, "success_rate": success, "train_seconds": 60.0,
                "stage_breakdown": {"first_missed_stage": {"reach": 1, "succeeded": 1}}}  # fmt: skip

    rec = {"recipe": "chosen", "rows": {"chosen": row(), "lever": row(flags=("--b",)), "chosen_rl": row("rl")},
           "runs": [run("chosen", "fm_ma", 0.8), run("chosen", "ee", 0.7), run("chosen_rl", "fm_ma", 0.9),
                    run("lever", "fm_ma", 0.1)]}  # fmt: skip
    monkeypatch.setattr(report, "_load", lambda name: rec if name.startswith("bc_recipe") else None)
    assert report._recipe_rows_by_expert(rec) == {"scripted": "chosen", "rl": "chosen_rl"}
    lines = report._recipe_headline()
    header = next(line for line in lines if line.startswith("| policy"))
    assert "the same recipe on the rl expert's demos (`chosen_rl`)" in header
    fm_ma = next(line for line in lines if line.startswith("| FM-MA"))
    assert "| 80 % (one seed) | 90 % (one seed) |" in fm_ma and "10 %" not in fm_ma
    ee = next(line for line in lines if line.startswith("| single frame: end effector"))
    assert "| 70 % (one seed) | not run yet |" in ee


def test_task_bc_gives_the_longest_training_time_per_cpu_model(monkeypatch):
    def run(seed, minutes, **cpu):
        return bc_run("base", "fm_pointnet", ["base"], 0.5, seed, **cpu) | {"train_seconds": 60.0 * minutes}

    bc = bc_record([run(1000, 20, cpu="Xeon A"), run(1001, 22, cpu="Xeon A")])
    monkeypatch.setattr(report, "_load", lambda name: bc)
    header, row = [line for line in report._task_bc_table("PushChair-v0") if line.startswith("| ")][:2]
    assert header.endswith("| longest training run, minutes |") and row.endswith("| 22 |")

    bc["runs"] += [run(1002, 47, cpu="Xeon B"), run(1003, 9)]  # the last from before runs recorded a CPU
    monkeypatch.setattr(report, "_load", lambda name: bc)
    header, row = [line for line in report._task_bc_table("PushChair-v0") if line.startswith("| ")][:2]
    assert header.endswith("| longest training run, minutes (CPU not recorded / Xeon A / Xeon B) |")
    assert row.endswith("| 9 / 22 / 47 |")

    bc["runs"] += [run(1004, 30, cpu="Xeon B", threads=2)]  # two threads: not comparable with one thread
    header, row = [line for line in report._task_bc_table("PushChair-v0") if line.startswith("| ")][:2]
    assert header.endswith("(CPU not recorded / Xeon A / Xeon B / Xeon B, 2 threads) |")
    assert row.endswith("| 9 / 22 / 47 / 30 |")


def test_task_bc_marks_stage_counts_that_hold_successful_episodes(monkeypatch):
    def run(seed, successes, succeeded):
        episodes = [{"seed": i, "success": i < successes} for i in range(2)]
        breakdown = {"first_missed_stage": {"reach": 2 - succeeded, "succeeded": succeeded}}
        return bc_run("base", "fm_pointnet", ["base"], successes / 2, seed, episodes=episodes) | {
            "stage_breakdown": breakdown
        }

    bc = bc_record([run(1000, 1, 1), run(1001, 2, 2)])  # failed episodes only: no mark
    monkeypatch.setattr(report, "_load", lambda name: bc)
    lines = report._task_bc_table("PushChair-v0")
    assert any(line.endswith("| 1 | 1 |") for line in lines) and report.COUNTED_SUCCESSES not in lines

    bc["runs"].append(run(1002, 2, 1))  # an old record: one successful episode counted under `reach`
    lines = report._task_bc_table("PushChair-v0")
    assert any(line.endswith("| 2 (incl. 1 successful) | 1 |") for line in lines)
    assert report.COUNTED_SUCCESSES in lines


def test_task_bc_says_when_its_runs_learned_from_different_versions_of_the_demo_set(monkeypatch):
    def run(seed, **frames):
        return bc_run("base", "fm_pointnet", ["base"], 0.5, seed, **frames)

    bc = bc_record([run(1000), run(1001, demo_total_frames=8513)])  # one from before runs recorded the count
    bc["dataset"]["total_frames"] = 8513
    monkeypatch.setattr(report, "_load", lambda name: bc)
    lines = report._task_bc_table("PushChair-v0")
    assert "(expert success 100 %" in lines[0]  # the first run may have learned from another set
    assert not any(line.startswith("The runs learned from") for line in lines)
    bc["runs"][0]["demo_total_frames"] = 8513
    assert "(8513 frames, expert success 100 %" in report._task_bc_table("PushChair-v0")[0]

    bc["runs"] += [
        run(1002, demo_total_frames=8511),
        run(1003, demo_total_frames=8513),
    ]  # regenerated elsewhere
    note = [
        line for line in report._task_bc_table("PushChair-v0") if line.startswith("The runs learned from")
    ]
    assert note == ["The runs learned from 2 versions of this demo set (8511 frames: 1 run; 8513 frames: 3 runs): the "
                    "same expert and seeds, regenerated on another CPU model, where its rollouts round differently."]  # fmt: skip


def test_env_and_generation_tables_name_the_cpus_their_times_come_from(tmp_path, monkeypatch):
    monkeypatch.setattr(report, "RESULTS", tmp_path)
    for task, cpu in (("PickObject-v0", "Xeon A"), ("MoveBucket-v0", "Xeon B")):
        env = {"task": task, "camera": "head", "machine": {"cpu_model": cpu},
               "backends": [{"backend": "ray", "steps_per_second_median": 100.0}]}  # fmt: skip
        (tmp_path / f"env_{task}.json").write_text(json.dumps(env))
    gen = {"task": "PickObject-v0", "episodes": 100, "attempts": 100, "generate_seconds": 60.0, "frames_per_second": 50.0,
           "expert_success_train": 1.0, "expert_success_heldout": {"success_rate": 1.0, "episodes": 50}}  # fmt: skip
    # an old record, written before ``machine`` was recorded
    (tmp_path / "generate_PickObject-v0.json").write_text(json.dumps(gen))
    env_lines, gen_lines = "\n".join(report._env_table()), "\n".join(report._generation_table())
    assert "Times measured on: Xeon A, Xeon B." in env_lines
    assert "Times measured on: CPU not recorded." in gen_lines


def speed_record(cpu: str, bf16: bool) -> dict:
    """A ``bench_speed`` record with what the report reads; without bf16 matmuls its bf16 rows are absent."""
    row = {"train_samples_per_second": 100.0, "inference_ms_per_step_batch1": 3.0}
    names = [
        "plain_1frame",
        "plain_fm_ma_3frames",
        "torchops_fm_ma_3frames",
        "fast_1frame",
        "fast_fm_ma_3frames",
    ]
    names += ["bf16_1frame", "bf16_fm_ma_3frames"] if bf16 else []
    ratios = {"fm_ma_3frames_train_speedup_fast_vs_plain": 4.0, "fm_ma_3frames_train_speedup_torchops_vs_plain": 3.0,
              "fm_ma_3frames_train_speedup_fused_vs_torchops": 1.3, "fm_ma_3frames_cost_vs_1frame_fast": 2.9,
              "fm_ma_3frames_cost_vs_1frame_plain": 3.4, "fm_ma_3frames_fast_cost_vs_1frame_plain": 0.6,
              "fm_ma_3frames_inference_speedup_fast_vs_plain": 1.2, "fm_ma_3frames_train_speedup_bf16_vs_plain": None,
              "fm_ma_3frames_cost_vs_1frame_bf16": None, "fm_ma_3frames_inference_speedup_bf16_vs_plain": None}  # fmt: skip
    if bf16:
        ratios |= {"fm_ma_3frames_train_speedup_bf16_vs_plain": 7.0, "fm_ma_3frames_cost_vs_1frame_bf16": 3.0,
                   "fm_ma_3frames_inference_speedup_bf16_vs_plain": 2.0}  # fmt: skip
    return {"machine": {"cpu_model": cpu}, "n_points": 1200, "batch_size": 32, "threads": 2, "bf16_supported": bf16,
            "configs": {n: dict(row) for n in names}, "ratios": ratios,
            "matmul_gflops": {"fp32_4096": 80.0, "fp32_pointnet_layer_38400x128x300": 60.0,
                              **({"bf16_4096": 500.0} if bf16 else {})},
            "data": {"lerobot_dataset_samples_per_second": 300.0, "in_memory_samples_per_second": 3e4,
                     "in_memory_load_seconds": 1.0, "frames": 10, "in_memory_speedup": 100.0}}  # fmt: skip


def test_speed_renders_one_block_per_cpu_and_leaves_bf16_out_where_the_cpu_has_none(tmp_path, monkeypatch):
    monkeypatch.setattr(report, "RESULTS", tmp_path)
    for cpu, bf16 in (("AMD EPYC", False), ("Intel(R) Xeon(R) Processor", True)):
        (tmp_path / f"speed_{cpu_slug(cpu)}.json").write_text(json.dumps(speed_record(cpu, bf16)))
    summary, tables = "\n".join(report._speed_summary()), "\n".join(report._speed_tables())
    assert (
        "Policy compute on AMD EPYC (2 threads)" in summary
        and "Policy compute on Intel(R) Xeon(R)" in summary
    )
    epyc, xeon = tables.split("CPU: Intel(R) Xeon(R) Processor")
    assert "CPU: AMD EPYC" in epyc and "fast + bf16 matmuls" not in epyc and "fast + bf16 matmuls" in xeon
    assert "No bf16 rows" in epyc and "bf16 7.00x" not in epyc and "None" not in tables
    assert "bf16 7.00x" in xeon and "bf16 500 GFLOP/s" in xeon and "No bf16 rows" not in xeon
    assert "`benchmarks/results/speed_amd-epyc.json`" in epyc


def test_cpu_slug_names_a_file_per_cpu_model():
    assert cpu_slug("Intel(R) Xeon(R) Processor @ 2.00GHz") == "intel-xeon-processor-2-00ghz"
    assert cpu_slug("AMD EPYC") == "amd-epyc" and cpu_slug("") == "unknown-cpu"


def test_a_shipped_fine_tuned_policy_says_so_with_its_bc_policy_on_the_same_fresh_episodes(monkeypatch):
    from fm_il_apps.cli import _shipped_training

    fresh = {"success_rate": 0.95, "n_episodes": 100, "eval_seed": 300_000}
    bc = {"policy": "frameminer_ma", "frames": ["base", "ee"], "held_out_success": 0.96, "n_episodes": 50,
          "chosen_from": [{"success": 0.96}], "fresh_eval": dict(fresh, success_rate=0.89)}  # fmt: skip
    tuned = {"kind": "finetuned", "policy": "frameminer_ma", "frames": ["base", "ee"], "env_steps": 60_000,
             "held_out_success": 0.94, "n_episodes": 50, "fresh_eval": fresh, "bc_base": bc, "bytes": 4e6,
             "chosen_from": [{"success": 0.94, "bc_success": 0.86}, {"success": 0.90, "bc_success": 0.86}]}  # fmt: skip
    monkeypatch.setattr(
        report,
        "_load",
        lambda name: {"shipped": {"OpenCabinetDrawer-v0": tuned, "PickObject-v0": bc | {"bytes": 3e6}}},
    )
    text = "\n".join(report._shipped_table())
    assert ("| `OpenCabinetDrawer-v0` | FM-MA (base + ee) + residual TD3 (60k env steps) | 95 % (100); its BC 89 % | "
            "94 % | 50 | fine-tuning runs that beat BC: 2 (86->94, 86->90) |") in text  # fmt: skip
    assert "| `PickObject-v0` | FM-MA (base + ee) | 89 % (100) | 96 % |" in text and "`bc_base/`" in text
    assert _shipped_training(tuned) == ("BC on 100 demos, then residual TD3 for 60000 env steps, its BC policy 89% "
                                        "on the same fresh episodes")  # fmt: skip
    assert _shipped_training(bc) == "BC on 100 demos"
