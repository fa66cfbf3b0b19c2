"""The README renders the RL benchmarks' JSON (shaped as bench_experts / bench_finetune write it)."""

import json

from benchmarks import report


def test_rl_tables_render(tmp_path, monkeypatch):
    from fm_il.experts import rl

    monkeypatch.setattr(report, "RESULTS", tmp_path)
    monkeypatch.setattr(rl, "WEIGHTS", tmp_path / "shipped")  # the package ships no expert here
    split = {"success_rate": 0.9, "mean_return": 10.0, "episodes": 50}
    experts = {"episodes": 50, "seed": 30000, "tasks": {"PickObject-v0": {
        "scripted": {"train": split, "test": split},
        "rl": {"train": {**split, "success_rate": 0.94}, "test": split, "env_steps": 500000,
               "best_at_env_steps": 450000, "ppo_wall_s": 1800.0, "bc_wall_s": 60.0, "run_dir": "outputs/r"}}}}  # fmt: skip
    (tmp_path / "experts.json").write_text(json.dumps(experts))
    point = {"env_steps": 1000, "update": {"collect_steps_per_s": 80.0}}
    run = {"seed": 1000, "settings": "gentle", "settings_flags": ["--ppo.lr=3e-5"], "policy": "frameminer_ma", "frames": ["base", "ee"], "bc_success_rate": 0.82,
           "start": {"success_rate": 0.8}, "final": {"success_rate": 0.86}, "env_steps": 100000,
           "finetune_wall_s": 1500.0, "curve": [{"env_steps": 0, "update": None}, point], "cpu": "Xeon A"}  # fmt: skip
    (tmp_path / "finetune_PickObject-v0.json").write_text(
        json.dumps({"task": "PickObject-v0", "runs": [run]})
    )
    lines = "\n".join(report._experts_table() + report._finetune_table("finetune_PickObject-v0"))
    assert (
        "| PickObject-v0 | 90 % | 90 % | 94 % | 90 % | cloned from the scripted expert; the paper's PPO settings | "
        "500,000 (best at 450,000) | 31 min | no |"
    ) in lines
    assert (
        "| gentle (--ppo.lr=3e-5), 1000 § | scripted expert's | 82 % | 80 % | 86 % | 100,000 | 25 min | 80 |"
        in lines
    )
    assert "finetune_PickObject-v0.png" in lines
    assert "(CPU: Xeon A)." in lines  # one CPU: named once, in the lead
    # a row without "trained_on" predates the split fix: marked, and the lead says what it means
    assert "§ trained on the held-out objects" in lines


def test_finetune_table_names_each_rows_cpu_when_runs_differ(tmp_path, monkeypatch):
    """Fine-tuning times are only comparable on one CPU: rows from two machines each say which."""
    monkeypatch.setattr(report, "RESULTS", tmp_path)
    point = {"env_steps": 1000, "update": {"collect_steps_per_s": 80.0}}
    runs = [{"seed": seed, "settings": "gentle", "settings_flags": [], "policy": "fm_pointnet", "frames": ["ee"],
             "bc_success_rate": 0.5, "start": {"success_rate": 0.4}, "final": {"success_rate": 0.3},
             "env_steps": 100000, "finetune_wall_s": 600.0, "curve": [point], "cpu": cpu}
            for seed, cpu in ((1000, "Xeon A"), (1001, "Xeon B"))]  # fmt: skip
    (tmp_path / "finetune_PickObject-v0.json").write_text(json.dumps({"task": "PickObject-v0", "runs": runs}))
    lines = "\n".join(report._finetune_table("finetune_PickObject-v0"))
    assert "| collection env steps/s (median) | CPU |" in lines
    assert "| 100,000 | 10 min | 80 | Xeon A |" in lines
    assert "| 100,000 | 10 min | 80 | Xeon B |" in lines
    assert "(CPU:" not in lines


def test_residual_rows_render_beside_the_ppo_rows_with_both_speeds_and_the_papers_rl(tmp_path, monkeypatch):
    monkeypatch.setattr(report, "RESULTS", tmp_path)
    split = {"n_episodes": 100, "eval_seed": 100000}

    def stages(*n: int) -> dict:
        return {
            "stage_breakdown": {
                "first_missed_stage": dict(zip(("reach", "grasp", "succeeded"), n, strict=True))
            }
        }

    runs = [{"seed": seed, "settings": "residual_td3", "settings_flags": ["--algo=residual_td3"], "policy": "frameminer_ma",
             "frames": ["base", "ee"], "start": {**split, **stages(5, 15, 80), "success_rate": 0.8},
             "final": {**split, **stages(2, 100 - 2 - round(100 * after), round(100 * after)), "success_rate": after},
             "chosen_env_steps": 40000, "env_steps": 100000, "finetune_wall_s": 2400.0, "env_steps_per_s_median": 45.2,
             "policy_in_loop_steps_per_s": 150.4, "env_only_steps_per_s": 301.0, "demos": {"transitions": 8513}, "cpu": "EPYC", "warmup_targets_follow": True, "trained_on": "train",
             "curve": [{"eval": {"pc_success": 70.0}}, {"eval": {"pc_success": low}}, {"eval": {"pc_success": 80.0}}]}
            for seed, after, low in ((1000, 0.9, 65.0), (1001, 0.96, 75.0))]  # fmt: skip
    ppo = {"seed": 1000, "settings": "paper", "settings_flags": ["--algo=ppo"], "policy": "frameminer_ma",
           "frames": ["base", "ee"], "bc_success_rate": 0.84, "start": {"success_rate": 0.82},
           "final": {"success_rate": 0.0}, "env_steps": 100000, "finetune_wall_s": 1860.0,
           "curve": [{"update": {"collect_steps_per_s": 83.0}}], "cpu": "EPYC", "trained_on": "train"}  # fmt: skip
    (tmp_path / "finetune_PickObject-v0.json").write_text(
        json.dumps({"task": "PickObject-v0", "runs": [*runs, ppo]})
    )
    lines = "\n".join(report._finetune_table("finetune_PickObject-v0"))
    assert (
        "| residual_td3 (the defaults until session 46), 1000 | 80 % | 90 % | 5 / 15 -> 2 / 8 | 40,000 | 70 / 65 % | 100,000 | 40 min | 45 "
        "| 150 | 301 | 8,513 |" in lines
    )
    assert "| failed episodes by first missed stage (reach / grasp): BC -> after |" in lines
    assert "| residual_td3 (the defaults until session 46), mean | 80 % | 93 % |  |  |  | 100,000 |" in lines
    assert "FM-MA, 4-20 M env steps: 94 ± 2 %" in lines and "seeds from 100000" in lines
    assert (
        "| paper (--algo=ppo), 1000 | scripted expert's | 84 % | 82 % | 0 % | 100,000 | 31 min | 83 |"
        in lines
    )
    assert lines.index("Residual RL fine-tuning") < lines.index("PPO fine-tuning (`--algo ppo`)")
    assert "†" not in lines
    # a row that predates the warm-up fix (no "warmup_targets_follow") is marked, and the lead says why
    del runs[1]["warmup_targets_follow"]
    (tmp_path / "finetune_PickObject-v0.json").write_text(json.dumps({"task": "PickObject-v0", "runs": runs}))
    lines = "\n".join(report._finetune_table("finetune_PickObject-v0"))
    assert (
        "| residual_td3 (the defaults until session 46), 1001 † |" in lines
        and "| residual_td3 (the defaults until session 46), 1000 |" in lines
    )
    assert "† ran while the target critics stayed frozen" in lines and "‡" not in lines
    # a row that shared the CPU is marked too, and the lead names what ran beside it
    runs[0]["shared_cpu"] = "beside another fine-tuning row"
    (tmp_path / "finetune_PickObject-v0.json").write_text(json.dumps({"task": "PickObject-v0", "runs": runs}))
    lines = "\n".join(report._finetune_table("finetune_PickObject-v0"))
    assert (
        "| residual_td3 (the defaults until session 46), 1000 ‡ |" in lines
        and "| residual_td3 (the defaults until session 46), 1001 † |" in lines
    )
    assert (
        "‡ shared the CPU (beside another fine-tuning row): its time and speeds are not comparable" in lines
    )
    assert "§" not in lines
    runs[0]["trained_on"] = "test"
    (tmp_path / "finetune_PickObject-v0.json").write_text(json.dumps({"task": "PickObject-v0", "runs": runs}))
    lines = "\n".join(report._finetune_table("finetune_PickObject-v0"))
    assert (
        "| residual_td3 (the defaults until session 46), 1000 ‡ § |" in lines
        and "§ trained on the held-out objects" in lines
    )
    # a curve that records each episode: the lowest point's episodes counted against the start's
    runs[0]["curve"][0]["eval"]["successes"] = [True, True, False, False]
    runs[0]["curve"][1]["eval"]["successes"] = [True, False, True, False]
    (tmp_path / "finetune_PickObject-v0.json").write_text(json.dumps({"task": "PickObject-v0", "runs": runs}))
    lines = "\n".join(report._finetune_table("finetune_PickObject-v0"))
    assert "| 70 / 65 % (1 won, 1 lost) |" in lines and "| 70 / 70 % |" in lines  # the start its lowest


def test_run_cpu_names_the_vector_extension_where_a_run_recorded_it():
    """Two machines both called "AMD EPYC", one with AVX-512: their times must not share a label."""
    no = {"avx2": True, "avx512f": False, "amx_bf16": False}
    assert report.run_cpu({"cpu": "AMD EPYC"}) == "AMD EPYC"
    assert report.run_cpu({"cpu": "AMD EPYC", "cpu_features": no}) == "AMD EPYC (AVX2)"
    assert report.run_cpu({"cpu": "AMD EPYC", "cpu_features": no | {"avx512f": True}}) == "AMD EPYC (AVX-512)"
    assert report.run_cpu(
        {"cpu": "Xeon", "cpu_features": {"avx2": True, "avx512f": True, "amx_bf16": True}}
    ) == ("Xeon (AMX)")


def test_loop_speed_table_shows_each_pieces_cost_and_the_cpu_ceiling(tmp_path, monkeypatch):
    """``bench_finetune --speeds`` rows with the pieces' costs render them with the ceiling and training's
    speed; older rows (no costs) keep the collection-only table."""
    monkeypatch.setattr(report, "RESULTS", tmp_path)
    row = {"task": "PickObject-v0", "env_only_steps_per_s": 200.0, "policy_in_loop_one_group_steps_per_s": 80.0,
           "policy_in_loop_steps_per_s": 90.0, "in_loop_over_env": 0.45, "env_groups": 2}  # fmt: skip
    record = {"rows": [row], "machine": {"cpu_model": "AMD EPYC"}}
    (tmp_path / "finetune_speeds.json").write_text(json.dumps(record))
    old = "\n".join(report._loop_speed_table())
    assert "| `PickObject-v0` | 200 | 80 | 90 | 45 % |" in old and "ceiling" not in old
    row |= {"settings": "residual_td3", "updates_per_env_step": 0.5, "cores_used": 2,
            "policy_in_loop_training_steps_per_s": 40.0, "env_core_ms_per_step": 10.0,
            "frozen_base_core_ms_per_step": 5.0, "update_core_ms": 30.0, "cpu_bound_collection_steps_per_s": 133.3,
            "cpu_bound_training_steps_per_s": 66.7}  # fmt: skip
    (tmp_path / "finetune_speeds.json").write_text(json.dumps(record))
    new = "\n".join(report._loop_speed_table())
    assert "| `PickObject-v0` | 200 | 80 | 90 | 45 % | 133 | 40 | 67 | 10.0 | 5.0 | 30.0 |" in new
    assert "`residual_td3` at 0.5 updates per env step" in new and "on 2 busy cores" in new


def test_the_finetune_summary_takes_each_tasks_largest_gain_and_reaches_a_goal_only_on_two_seeds(
    tmp_path, monkeypatch
):
    monkeypatch.setattr(report, "RESULTS", tmp_path)

    def episodes(successes: int) -> list[dict]:
        return [{"seed": 100_000 + i, "success": i < successes} for i in range(50)]

    def run(settings, seed, bc, after, trained_on="train", env_steps=100_000):
        return {"settings": settings, "seed": seed, "env_steps": env_steps, "trained_on": trained_on,
                "start": {"success_rate": bc / 50, "episodes": episodes(bc)},
                "final": {"success_rate": after / 50, "episodes": episodes(after)}}  # fmt: skip

    drawer = [run("residual_td3_a", 1000, 43, 49), run("residual_td3_a", 1001, 43, 49),
              run("residual_td3_b", 1000, 43, 44),
              run("residual_td3_c", 1000, 10, 50, trained_on="test")]  # fmt: skip
    bucket = [run("residual_td3_a", 1000, 40, 48), run("gentle", 1000, 40, 0)]
    for task, runs in (("OpenCabinetDrawer-v0", drawer), ("MoveBucket-v0", bucket)):
        (tmp_path / f"finetune_{task}.json").write_text(json.dumps({"task": task, "runs": runs}))
    lines = "\n".join(report._finetune_summary())
    # the drawer: setting a (two seeds, 86 -> 98 %) beats b; c trained on the held-out objects, left out
    assert (
        "| OpenCabinetDrawer-v0 | 86 % | 98 % (2 seeds) | 12 / 0 | `residual_td3_a`, 100,000 env steps | 97 % | yes |"
        in lines
    )
    assert "| 2 (3 runs) |" in lines and "| 1 (1 run) |" in lines
    # the bucket: 96 % on one seed is above the goal, but one seed does not reach it
    assert "| MoveBucket-v0 | 80 % | 96 % (1 seed) | 8 / 0 |" in lines and "| 92 % | no (one seed) |" in lines
    assert "| PushChair-v0 | no residual row yet |" in lines
    for path in tmp_path.glob("finetune_*.json"):
        path.unlink()
    assert report._finetune_summary() == []


def test_a_rolled_back_point_is_the_policy_after_the_rollback_and_the_actor_let_go_stays_on_record(
    tmp_path, monkeypatch
):
    """Item 3's column reads the policy a run holds after its guard; the actors the guard replaced are
    counted beside it, with their lowest held-out success, so a dip the guard caught is not hidden."""
    monkeypatch.setattr(report, "RESULTS", tmp_path)
    stages = {"stage_breakdown": {"first_missed_stage": {"grasp": 2, "succeeded": 8}}}
    split = {"n_episodes": 10, "eval_seed": 100000, "success_rate": 0.8, **stages}
    curve = [{"eval": {"pc_success": 90.0}}, {"eval": {"pc_success": 85.0}},
             {"eval": {"pc_success": 85.0}, "rolled_back_to": 20000, "eval_rolled_back": {"pc_success": 40.0}},
             {"eval": {"pc_success": 90.0}, "rolled_back_to": 20000, "eval_rolled_back": {"pc_success": 55.0}}]  # fmt: skip
    run = {"seed": 1000, "settings": "residual_td3_x", "settings_flags": ["--algo=residual_td3", "--td3.rollback_drop=5"],
           "policy": "frameminer_ma", "frames": ["base", "ee"], "start": split, "final": split, "chosen_env_steps": 20000,
           "env_steps": 60000, "finetune_wall_s": 600.0, "env_steps_per_s_median": 40.0, "policy_in_loop_steps_per_s": 50.0,
           "env_only_steps_per_s": 80.0, "cpu": "EPYC", "warmup_targets_follow": True, "trained_on": "train", "curve": curve}  # fmt: skip
    (tmp_path / "finetune_MoveBucket-v0.json").write_text(
        json.dumps({"task": "MoveBucket-v0", "runs": [run]})
    )
    lines = "\n".join(report._finetune_table("finetune_MoveBucket-v0"))
    assert "| 90 / 85 %; 2 rollbacks (the actors let go: 40 % at lowest) |" in lines
    assert "the held-out success of the actors let go is counted beside it" in lines
    for point in curve:  # a run that never rolled back says nothing of rollbacks
        point.pop("rolled_back_to", None)
    (tmp_path / "finetune_MoveBucket-v0.json").write_text(
        json.dumps({"task": "MoveBucket-v0", "runs": [run]})
    )
    lines = "\n".join(report._finetune_table("finetune_MoveBucket-v0"))
    assert "| 90 / 85 % |" in lines and "rollbacks (" not in lines and "Where a run rolled back" not in lines


def test_the_limits_table_reads_each_task_off_its_checkpoint_rule_and_its_training_speed(
    tmp_path, monkeypatch
):
    """Item 2's evidence where a goal is not reached: whether the kept checkpoint ever left the start (the
    training objects rose), whether held-out success followed, and the goal's budget at the measured speed."""
    monkeypatch.setattr(report, "RESULTS", tmp_path)
    stages = {"reach": 0, "grasp": 0, "lift": 0, "at_goal": 0, "hold": 0}

    def evaluation(successes: int, at_goal: int) -> dict:
        return {"success_rate": successes / 50, "episodes": [{"seed": i, "success": i < successes} for i in range(50)],
                "stage_breakdown": {"first_missed_stage": {**stages, "at_goal": at_goal, "succeeded": successes}}}  # fmt: skip

    def run(settings, seed, bc, after, chosen, train, speed=50.0, **extra):
        curve = [
            {"env_steps": s, "eval_train": {"pc_success": t}}
            for s, t in zip((0, 20_000, 40_000), train, strict=True)
        ]
        return {"settings": settings, "seed": seed, "env_steps": 40_000, "trained_on": "train",
                "start": evaluation(bc, 50 - bc), "final": evaluation(after, 50 - after), "chosen_env_steps": chosen,
                "curve": curve, "env_steps_per_s_median": speed, **extra}  # fmt: skip

    tasks = {
        # the training objects never beat the start: best/ stayed BC
        "PushChair-v0": [run("residual_td3_a", 1000, 27, 27, 0, (85, 80, 85))],
        # they rose (best/ moved) but the held-out episodes did not follow; the shared-CPU row's speed is left out
        "PickObject-v0": [run("residual_td3_a", 1000, 40, 39, 40_000, (70, 75, 90), speed=100.0),
                          run("residual_td3_a", 1001, 40, 40, 20_000, (70, 80, 75), speed=5.0, shared_cpu="x")],
        # held-out success rose, one seed: short of the goal
        "MoveBucket-v0": [run("residual_td3_a", 1000, 40, 45, 20_000, (80, 90, 85))],
        # two seeds at the goal
        "OpenCabinetDrawer-v0": [run("residual_td3_a", s, 43, 49, 20_000, (85, 95, 95)) for s in (1000, 1001)],
    }  # fmt: skip
    for task, runs in tasks.items():
        (tmp_path / f"finetune_{task}.json").write_text(json.dumps({"task": task, "runs": runs}))
    rows = {
        line.split(" | ")[0].lstrip("| "): line for line in report._finetune_limits() if line.startswith("| ")
    }
    assert "OpenCabinetDoor-v0" not in rows  # no scored run: no row
    chair, pick, bucket, drawer = (rows[t] for t in ("PushChair-v0", "PickObject-v0", "MoveBucket-v0",
                                                     "OpenCabinetDrawer-v0"))  # fmt: skip
    assert "| 0 of 1 | 85 % -> 85 % | 54 % -> 54 % (0 / 0) |" in chair
    assert "no run found a correction that beat the start on the training objects" in chair
    assert "below the 500,000 allowed" in chair  # 40k tried
    assert (
        "| 2 of 2 | 70 % -> 85 % | 80 % -> 79 % (0 / 1) |" in pick and "they fit the training objects" in pick
    )
    assert "at_goal / hold: 0 / 0 / 0 / 20 / 0 -> 0 / 0 / 0 / 21 / 0 |" in pick  # failures summed over runs
    assert "| 100 (100-100) | 1.4 h |" in pick  # 500k / 100 env steps/s; the shared-CPU row's 5 left out
    assert "held-out success rose, short of the goal" in bucket
    assert "the goal is reached" in drawer
