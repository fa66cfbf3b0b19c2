"""Render benchmarks/results/*.json into the results blocks (between the markers) of README.md (what users
compare first) and benchmarks/README.md (every other table).

    .venv/bin/python -m benchmarks.report

Nothing here is typed by hand: every number comes from a JSON file written by a benchmark script.
"""

from __future__ import annotations

import json
import statistics
from collections import Counter
from pathlib import Path

from benchmarks.common import (
    FINETUNE_DEFAULT_SETTINGS,
    FINETUNE_GOALS,
    FINETUNE_MAX_ENV_STEPS,
    RESULTS,
    bc_datasets,
    let_go,
    run_expert,
    won_lost,
    won_lost_episodes,
)

README = Path(__file__).resolve().parent.parent / "README.md"
BENCH_README = Path(__file__).resolve().parent / "README.md"
START, END = "<!-- results:start -->", "<!-- results:end -->"


def _load(name: str) -> dict | None:
    path = RESULTS / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def _source(name: str, script: str) -> list[str]:
    return ["", f"Source: `benchmarks/results/{name}.json` (`python -m benchmarks.{script}`).", ""]


def run_cpu(run: dict) -> str:
    """The CPU model a benchmark run record names (its times are only comparable on that model), with its
    widest vector extension where the run recorded them: one model name ("AMD EPYC") covers machines with
    and without AVX-512, and the fused kernel's speed differs between them."""
    features = run.get("cpu_features")
    isa = None if features is None else ("AMX" if features["amx_bf16"] else "AVX-512" if features["avx512f"]
                                         else "AVX2" if features["avx2"] else "no AVX2")  # fmt: skip
    return run.get("cpu", "CPU not recorded") + ("" if isa is None else f" ({isa})")


def run_machine(run: dict) -> str:
    """A training run's CPU model and threads (where recorded): its time compares only with runs on both."""
    threads = run.get("threads")
    return run_cpu(run) + ("" if threads is None else f", {threads} thread{'s' if threads > 1 else ''}")


def _measured_on(records: list[dict]) -> str:
    """Where the benchmarks' times come from: the CPU models their ``machine`` blocks record."""
    cpus = sorted({(r.get("machine") or {}).get("cpu_model", "CPU not recorded") for r in records})
    return f" Times measured on: {', '.join(cpus)}."


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(r) + " |" for r in rows]


def render() -> str:
    """The README's results: what a user compares first (shipped policies, BC per task beside the paper,
    the frame weights, RL, data and env speed). The rest is in benchmarks/README.md (``render_details``)."""
    lines = _shipped_table()
    lines += _recipe_headline()
    for task in BC_TASK_ORDER:
        lines += _task_bc_table(task)
    lines += _findings_table()
    for name in sorted(p.stem for p in RESULTS.glob("fm_ma_weights*.json")):
        lines += _weights_block(name)
    lines += _experts_table()
    lines += _finetune_summary() + _finetune_limits()
    for name in sorted(p.stem for p in RESULTS.glob("finetune_*-v0.json")):
        lines += _finetune_table(name)
    lines += _loop_speed_table()
    lines += _generation_table() + _env_table() + _speed_summary() + _demo_line()
    lines += ["Every other table (the BC recipe's levers, the earlier BC budgets, policy compute, the data "
              "path) and how each run was made: [benchmarks/README.md](benchmarks/README.md)."]  # fmt: skip
    return "\n".join(lines)


def render_details() -> str:
    """benchmarks/README.md's tables: the recipe's rows, the earlier BC budgets, compute and data path."""
    lines = _recipe_tables()
    for name in ("bc_PickObject-v0", "bc_PickObject-v0_steps6000"):
        lines += _bc_table(name)
    lines += _speed_tables() + _sampling_table() + _preprocess_table()
    return "\n".join(lines)


def _sampling_table() -> list[str]:
    """How the RGB-D path's samplers cut the fused depth points to the budget (``bench_sampling``)."""
    res = _load("sampling")
    if res is None:
        return []
    rows = []
    for key, t in res["tasks"].items():
        for name, r in t["samplers"].items():
            small = min(r["class_share"], key=lambda c: t["samplers"]["class_balanced_sim"]["class_share"][c])
            rows.append([f"`{key}`", f"{int(sum(t['fused_points']) / len(t['fused_points']))}", f"`{name}`",
                         f"{r['ms_per_cloud_median']:.2f}", f"{r['coverage_mean_mm']:.1f}", f"{r['coverage_p95_mm']:.1f}",
                         f"{small} {100 * r['class_share'][small]:.1f} %"])  # fmt: skip
    return _table(["task x camera resolution", "fused points (mean)", "sampler", "ms per cloud (median)",
                   "coverage, mean (mm)", "coverage, 95th pct (mm)", "smallest class's share"], rows) + [
        "", f"{res['tasks'][next(iter(res['tasks']))]['n_points']} points per cloud, {res['args']['states']} scenes per "
        "task along the scripted expert's episodes; coverage: how far the cloud's points lie from the nearest sampled "
        "point (lower is better); `class_balanced_sim` is the simulator's sampler, which needs the segmentation. "
        "Below the budget every sampler keeps all points." + _measured_on([res]),
        *_source("sampling", "bench_sampling")]  # fmt: skip


def _preprocess_table() -> list[str]:
    """A FrameMiner's preprocessing per sample on the point-cloud and the RGB-D path (``bench_rgbd --preprocess``)."""
    res = _load("rgbd_preprocess")
    if res is None:
        return []
    kinds = ("point_cloud", "rgbd", "rgbd_estimated_target")
    rows = [[f"`{task}`", *(f"{t[k]['ms_per_sample_median']:.2f}" if k in t else "no rule" for k in kinds)]
            for task, t in res["tasks"].items()]  # fmt: skip
    return _table(["task", "point-cloud path: ms per sample", "RGB-D path", "RGB-D path + estimated target"], rows) + [
        "", "FM-MA's preprocessor (base + hands; + target where the task has an estimation rule), one sample at a "
        "time, one thread (median)." + _measured_on([res]),
        "", "Source: `benchmarks/results/rgbd_preprocess.json` (`python -m benchmarks.bench_rgbd --preprocess`).", ""]  # fmt: skip


BC_TASK_ORDER = ("OpenCabinetDoor-v0", "OpenCabinetDrawer-v0", "PushChair-v0", "MoveBucket-v0")


def _findings_table() -> list[str]:
    findings = _load("findings")
    if not findings:
        return []

    def side(arm: dict | None) -> str:
        if arm is None:
            return "not measured"
        return f"{arm['label']} {100 * arm['mean']:.0f} % ({len(arm['rates'])} × {arm['n']})"

    rows = []
    for f in findings["findings"].values():
        for i, c in enumerate(f["comparisons"]):
            diff = "" if "diff" not in c else f"{100 * c['diff']:+.0f} ± {100 * c['se']:.0f}"
            first = f"{f['claim']}: **{f['verdict']}**" if i == 0 else ""
            ours = c.get("text") or ("not measured" if "a" not in c else f"{side(c['a'])} vs {side(c['b'])}")
            rows.append([first, f"`{c['task']}`", ours, diff, c["verdict"], c["paper"]])
    notes = [f"- {f['claim']}: {f['note']}" for f in findings["findings"].values() if f["note"]]
    missing = sorted({f["measure"] for f in findings["findings"].values() if "not measured" in f["verdict"]
                      or any(c["verdict"] == "not measured" for c in f["comparisons"])})  # fmt: skip
    return (["### Do the paper's findings hold here?", ""]
            + _table(["finding (the paper's)", "task", "ours: success % (seeds × held-out episodes)",
                      "difference ± SE (points)", "on this task", "paper"], rows)
            + ["", "A difference counts when it exceeds twice its standard error (the larger of the seeds' spread "
               "and the episodes' binomial error); \"on par\" holds unless the first is worse by that much. BC on "
               "each task's default expert's demos.", *notes]
            + (["", "Rows not measured yet: " + "; ".join(f"`{m}`" for m in missing) + "."] if missing else [])
            + _source("findings", "findings"))  # fmt: skip


def _shipped_table() -> list[str]:
    shipped = _load("shipped_policies")
    if not shipped or not shipped["shipped"]:
        return []

    def fresh(r: dict) -> str:
        f, bc = r.get("fresh_eval"), r.get("bc_base", {}).get("fresh_eval")
        if not f:
            return "not measured yet"
        return f"{100 * f['success_rate']:.0f} % ({f['n_episodes']})" + (
            f"; its BC {100 * bc['success_rate']:.0f} %" if bc and bc["eval_seed"] == f["eval_seed"] else ""
        )

    def label(r: dict) -> str:
        name = _policy_label(r["policy"], r["frames"])
        return (
            name
            if r.get("kind") != "finetuned"
            else f"{name} + residual TD3 ({r['env_steps'] // 1000}k env steps)"
        )

    def chosen(r: dict) -> str:
        if r.get("kind") == "finetuned":
            return f"fine-tuning runs that beat BC: {len(r['chosen_from'])} ({', '.join(f'{100 * c["bc_success"]:.0f}->{100 * c["success"]:.0f}' for c in r['chosen_from'])})"
        return f"{len(r['chosen_from'])} ({', '.join(f'{100 * c["success"]:.0f}' for c in r['chosen_from'])})"

    rows = [[f"`{task}`", label(r), fresh(r), f"{100 * r['held_out_success']:.0f} %", f"{r['n_episodes']}",
             chosen(r), f"{r['bytes'] / 1e6:.1f} MB"] for task, r in sorted(shipped["shipped"].items())]  # fmt: skip
    tuned = any(r.get("kind") == "finetuned" for r in shipped["shipped"].values())
    return _table(["shipped policy (`fm-il eval --task T`)", "policy", "held-out success (fresh episodes)",
                   "in the benchmark that chose it", "its episodes", "chosen from runs (their success %)", "size"], rows) + [
        "",
        "Each is the best FM-MA run of its task's BC benchmark, so its benchmark number is the best of those runs "
        f"on the episodes that chose it; the stated success is a fresh evaluation on held-out episodes that chose "
        f"nothing (seeds from {_fresh_seed(shipped)}). The tables below have the means."
        + (" Where RL fine-tuning beat that BC policy (the fine-tuning table below), the fine-tuned policy ships "
           "(the BC policy frozen in it, plus its residual; the BC policy itself beside it in `bc_base/`), chosen "
           "among the fine-tuning runs that beat BC on their final 50 held-out episodes; \"its BC\" is the BC "
           "policy's fresh evaluation on the same episodes." if tuned else ""),
    ] + _source("shipped_policies", "ship_policies")  # fmt: skip


def _fresh_seed(shipped: dict) -> str:
    seeds = {r["fresh_eval"]["eval_seed"] for r in shipped["shipped"].values() if r.get("fresh_eval")}
    return ", ".join(str(s) for s in sorted(seeds)) or "-"


def _generation_table() -> list[str]:
    rows, records = [], [_load(name) for name in sorted(p.stem for p in RESULTS.glob("generate_*.json"))]
    for gen in records:
        h = gen["expert_success_heldout"]
        rows.append([f"`{gen['task']}`", run_expert(gen), f"{gen['episodes']} / {gen['attempts']}", f"{gen['generate_seconds']:.0f} s "
                     f"({gen['frames_per_second']:.0f} frames/s)", f"{100 * gen['expert_success_train']:.0f} %",
                     f"{100 * h['success_rate']:.0f} % ({h['episodes']})"])  # fmt: skip
    if not rows:
        return []
    return _table(["100-demo dataset", "expert", "demos / attempts", "generation time",
                   "expert success, training objects", "expert success, held-out objects (episodes)"], rows) + [
        "", "Sources: `benchmarks/results/generate_<task>.json` (`python -m benchmarks.bench_generate`)."
        + _measured_on(records), ""]  # fmt: skip


def _env_table() -> list[str]:
    rows, records = [], [_load(name) for name in sorted(p.stem for p in RESULTS.glob("env_*.json"))]
    for env in records:
        by = {b["backend"]: b for b in env["backends"]}
        rows.append([f"`{env['task']}`", env["camera"], *(f"{by[k]['steps_per_second_median']:.0f}" if k in by else "-"
                     for k in ("ray", "gl"))])  # fmt: skip
    if not rows:
        return []
    return _table(["env speed with the 1200-point cloud every step", "cameras", "steps/s, `ray` (median)",
                   "steps/s, `gl`"], rows) + [
        "", "Sources: `benchmarks/results/env_<task>.json` (`python -m benchmarks.bench_env`)."
        + _measured_on(records), ""]  # fmt: skip


def _speed_results() -> list[str]:
    """The policy-compute results, one file per CPU model (``bench_speed``), in name order."""
    return sorted(p.stem for p in RESULTS.glob("speed_*.json"))


def _speed_summary() -> list[str]:
    """One line per CPU model measured: its times hold on that model only."""
    lines = []
    for name in _speed_results():
        speed = _load(name)
        c, d = speed["configs"], speed["data"]
        fm = c["fast_fm_ma_3frames"]
        lines += [f"Policy compute on {speed['machine'].get('cpu_model', '?')} ({speed['threads']} threads): "
                  f"FM-MA with 3 frames trains at {fm['train_samples_per_second']:.0f} samples/s (batch "
                  f"{speed['batch_size']}, {speed['n_points']} points; plain PyTorch "
                  f"{c['plain_fm_ma_3frames']['train_samples_per_second']:.0f}) and acts in "
                  f"{fm['inference_ms_per_step_batch1']:.1f} ms at batch 1; `fm-il train` feeds "
                  f"{d['in_memory_samples_per_second']:.0f} samples/s from memory "
                  f"(`benchmarks/results/{name}.json`).", ""]  # fmt: skip
    if lines:
        lines += ["The full tables: benchmarks/README.md; `python -m benchmarks.bench_speed` measures the CPU it "
                  "runs on.", ""]  # fmt: skip
    return lines


def _demo_line() -> list[str]:
    demo = _load("demo")
    if not demo:
        return []
    return [f"Main job (`make demo` after setup, i.e. `{demo['command']}`): {demo['total_seconds'] / 60:.1f} min; "
            f"its brief policy reached {demo['eval_success_percent']:.0f} % on {demo['eval_episodes']} held-out episodes "
            "(a smoke test, not a result)" + (f"; the shipped policy {demo['shipped']['pc_success']:.0f} % on "
            f"{demo['shipped']['n_episodes']}" if demo.get("shipped") else "") +
            ". Source: `benchmarks/results/demo.json` (`python -m benchmarks.bench_demo`).", ""]  # fmt: skip


def _ratio_part(ratios: dict, key: str, text: str) -> str:
    """``text`` with the ratio ``key``, or nothing where the run has none (a bf16 ratio on a CPU without bf16)."""
    return text.format(ratios[key]) if ratios.get(key) is not None else ""


def _speed_tables() -> list[str]:
    lines = []
    for name in _speed_results():
        speed = _load(name)
        labels = {
            "plain_1frame": "single frame, plain (reference autograd)",
            "plain_fm_ma_3frames": "FM-MA 3 frames, plain",
            "torchops_1frame": "single frame, fast path with PyTorch ops (no fused kernel)",
            "torchops_fm_ma_3frames": "FM-MA 3 frames, fast path with PyTorch ops",
            "fast_1frame": "single frame, fast (default: fused kernel, fp32)",
            "fast_fm_ma_3frames": "FM-MA 3 frames, fast (default)",
            "bf16_1frame": "single frame, fast + bf16 matmuls (`--policy.pointnet_impl=fast_bf16`)",
            "bf16_fm_ma_3frames": "FM-MA 3 frames, fast + bf16 matmuls",
            "fast_fm_fc_3frames": "FM-FC 3 frames, fast",
            "fast_fm_tg_3frames": "FM-TG 3 frames, fast",
            "sparse_conv_1frame": "single frame, SparseResNet10 (spconv, 1 thread)",
        }

        def gflops(v: dict) -> str:
            if "train_gflops_achieved" not in v:
                return "-"
            return (f"{v['train_gflop_per_sample']:.2f} GFLOP, {v['train_gflops_achieved']:.0f} GFLOP/s "
                    f"({100 * v['fraction_of_large_matmul']:.0f} %)")  # fmt: skip

        rows = [[labels.get(k, k), f"{v['train_samples_per_second']:.0f}", f"{v['inference_ms_per_step_batch1']:.2f}",
                 gflops(v)] for k, v in speed["configs"].items()]  # fmt: skip
        header = [f"policy compute ({speed['n_points']} points, batch {speed['batch_size']}, "
                  f"{speed['threads']} threads)", "training samples/s", "inference ms/step (batch 1)",
                  "training work per sample, achieved rate (% of a large matmul)"]  # fmt: skip
        m = speed.get("machine", {})
        lines += [f"CPU: {m.get('cpu_model', 'not recorded')} (AVX-512: {m.get('avx512f', '?')}, "
                  f"AMX bf16: {m.get('amx_bf16', '?')}).", ""]  # fmt: skip
        lines += _table(header, rows)
        if "matmul_gflops" in speed:
            mm = speed["matmul_gflops"]
            layer = next(k for k in mm if k.startswith("fp32_pointnet_layer"))
            bf16 = f", bf16 {mm['bf16_4096']:.0f} GFLOP/s" if "bf16_4096" in mm else ""
            lines += ["", f"Plain matmuls in the same run: 4096^3 fp32 {mm['fp32_4096']:.0f} GFLOP/s{bf16}; one "
                          f"PointNet layer ({layer.split('_')[-1]}) fp32 {mm[layer]:.0f} GFLOP/s. The percentages "
                          "above are of the 4096^3 matmul of the same precision."]  # fmt: skip
            if not speed.get("bf16_supported", True):
                lines += ["", "No bf16 rows: this CPU has no bf16 matmuls (AMX or AVX512-BF16), so "
                              "`--policy.pointnet_impl=fast_bf16` runs the float32 kernel here."]  # fmt: skip
        r, d = speed["ratios"], speed["data"]
        lines += [
            "",
            f"Ratios in the same run, FM-MA with 3 frames: training fast / plain = "
            f"{r['fm_ma_3frames_train_speedup_fast_vs_plain']:.2f}x ("
            + _ratio_part(r, "fm_ma_3frames_train_speedup_bf16_vs_plain", "bf16 {:.2f}x, ") +
            f"PyTorch-ops fast path {r['fm_ma_3frames_train_speedup_torchops_vs_plain']:.2f}x; fused kernel / "
            f"PyTorch ops {r['fm_ma_3frames_train_speedup_fused_vs_torchops']:.2f}x); cost per sample / single "
            f"frame = {r['fm_ma_3frames_cost_vs_1frame_fast']:.2f}x fast, "
            + _ratio_part(r, "fm_ma_3frames_cost_vs_1frame_bf16", "{:.2f}x bf16, ") +
            f"{r['fm_ma_3frames_cost_vs_1frame_plain']:.2f}x plain; fast FM-MA / plain single frame = "
            f"{r['fm_ma_3frames_fast_cost_vs_1frame_plain']:.2f}x; inference plain / fast = "
            f"{r['fm_ma_3frames_inference_speedup_fast_vs_plain']:.2f}x"
            + _ratio_part(r, "fm_ma_3frames_inference_speedup_bf16_vs_plain", " (bf16 {:.2f}x)") + ".",
            "",
        ]  # fmt: skip
        lines += _table(["training data path (shuffled DataLoader, batch 32, no workers)", "samples/s"], [
            ["`LeRobotDataset`", f"{d['lerobot_dataset_samples_per_second']:.0f}"],
            [f"`InMemoryLeRobotDataset` (`fm-il train`; loads {d['frames']} frames in {d['in_memory_load_seconds']:.1f} s)",
             f"{d['in_memory_samples_per_second']:.0f} ({d['in_memory_speedup']:.0f}x)"],
        ])  # fmt: skip
        if speed.get("fused_kernel_build_seconds"):
            lines += ["", f"Fused kernel: a fresh build (empty extension cache) took "
                          f"{speed['fused_kernel_build_seconds']:.0f} s, once per machine."]  # fmt: skip
        lines += _source(name, "bench_speed")
    return lines


def _experts_table() -> list[str]:
    experts = _load("experts")
    if not experts:
        return []
    rows = []
    for task, r in sorted(experts["tasks"].items()):
        rl = r["rl"]
        start = rl.get("start", "clone")
        flags = " ".join(rl.get("expert_args") or []) or "the paper's PPO settings"
        rows.append([task, *(f"{100 * r[k][s]['success_rate']:.0f} %" for k in ("scripted", "rl") for s in ("train", "test")),
                     f"{START_LABELS[start]}; {flags}", f"{rl['env_steps']:,} (best at {rl['best_at_env_steps']:,})",
                     f"{(rl['bc_wall_s'] + rl['ppo_wall_s']) / 60:.0f} min", _shipped_expert_cell(task, rl)])  # fmt: skip
    header = ["task", "scripted, training objects", "scripted, held-out", "RL, training objects", "RL, held-out",
              "RL start; PPO settings", "RL training env steps", "RL training time (start + PPO)",
              "RL expert shipped (install's own comparison)"]  # fmt: skip
    return (
        [
            f"Experts on {experts['episodes']} episodes per split (the same seeds for both experts; the RL expert "
            "is its run's best checkpoint by training-object success after at least one PPO update: a residual "
            'expert\'s start is the scripted expert itself; "best at 0" rows were recorded before that rule):',
            "",
        ]
        + _table(header, rows)
        + _source("experts", "bench_experts")
    )


def _shipped_expert_cell(task: str, rl: dict) -> str:
    """Whether the package ships this row's RL expert, and whether that makes it the task's default, with the
    comparison ``fm-il expert install`` measured (and the default is decided by)."""
    # Imported here: the experts package loads MuJoCo and the scripted experts, which no other table needs.
    from fm_il.experts.rl import rl_is_default, shipped_expert

    shipped = shipped_expert(task)
    if shipped is None:
        return "no"
    comparison = json.loads((shipped / "comparison.json").read_text())
    if Path(comparison["run"]) != Path(rl["run_dir"]):
        return f"another run's (`{comparison['run']}`)"
    measured = (f"{100 * comparison['rl']['success_rate']:.1f} % vs scripted "
                f"{100 * comparison['scripted']['success_rate']:.1f} % on {comparison['episodes']} training episodes")  # fmt: skip
    return f"yes, {'the default' if rl_is_default(task) else 'not the default'} ({measured})"


START_LABELS = {
    "clone": "cloned from the scripted expert",
    "residual": "scripted expert + learned correction",
}


def _shipped_kind(task: str) -> str:
    """What ships for ``task``: "BC", or the fine-tuned policy with its fresh evaluation beside its BC's."""
    ship = ((_load("shipped_policies") or {}).get("shipped") or {}).get(task)
    if not ship:
        return "-"
    tuned, bc = ship.get("fresh_eval"), ship.get("bc_base", {}).get("fresh_eval")
    if ship.get("kind") != "finetuned" or not tuned or not bc:
        return "BC"
    confirmation = f"; {ship['confirmation']}" if ship.get("confirmation") else ""
    return (f"fine-tuned ({tuned['n_episodes']} fresh held-out episodes: its BC {100 * bc['success_rate']:.0f} % -> "
            f"{100 * tuned['success_rate']:.0f} %{confirmation})")  # fmt: skip


def _finetune_summary() -> list[str]:
    """Per task, where residual fine-tuning stands against its goal: the setting whose seeds' mean gained the
    most over BC on their final held-out episodes (chosen on those episodes, so it flatters), beside the goal,
    the paper's PPO from scratch and what ships."""
    mean = lambda rs, key: statistics.mean(100 * r[key]["success_rate"] for r in rs)  # noqa: E731
    rows, measured = [], False
    for task, goal in FINETUNE_GOALS.items():
        runs = _scored_residual_runs(task)
        groups = _by_setting(runs)
        paper = f"{PAPER_RL_FM_MA[task]} %"
        if not groups:
            rows.append(
                [task, "no residual row yet", "", "", "", f"{goal} %", "no", paper, "0", _shipped_kind(task)]
            )
            continue
        measured = True
        (settings, steps), best = _largest_gain(groups)
        won, lost = (
            sum(x)
            for x in zip(
                *(won_lost_episodes(r["start"]["episodes"], r["final"]["episodes"]) for r in best),
                strict=True,
            )
        )
        after, seeds = mean(best, "final"), len(best)
        reached = "yes" if _goal_reached(best, goal) else "no"
        rows.append([task, f"{mean(best, 'start'):.0f} %", f"{after:.0f} % ({seeds} seed{'s' * (seeds > 1)})",
                     f"{won} / {lost}", f"`{settings}`, {steps:,} env steps", f"{goal} %",
                     reached + (" (one seed)" if seeds == 1 and after >= goal else ""), paper,
                     f"{len(groups)} ({len(runs)} run{'s' * (len(runs) > 1)})", _shipped_kind(task)])  # fmt: skip
    if not measured:
        return []
    header = ["task", "BC (shipped), the rows' final held-out episodes", "after residual fine-tuning (mean over seeds)",
              "episodes won / lost against BC (all seeds)", "the setting (the largest mean gain)", "goal (issue 44)",
              "goal reached (>= 2 seeds)", "the paper's PPO from scratch (FM-MA, 4-20 M env steps)",
              "settings tried (runs)", "shipped policy"]  # fmt: skip
    return [
        "Where RL fine-tuning stands per task: of the residual settings measured (the tables below), the one "
        "whose seeds gained most over BC on their final 50 held-out episodes. It is chosen on those episodes, so "
        "its gain is the best case; `ship_policies` ships a fine-tuned policy only where its gain holds on other "
        "held-out episodes too (where BC ships, no gain did or none was tried). Rows that trained on the held-out "
        "objects (§ below) are left out.",
        "",
        *_table(header, rows),
        "",
    ]


def _scored_residual_runs(task: str) -> list[dict]:
    """A task's residual rows that the summaries count: scored episode by episode, trained on the training
    objects."""
    return [r for r in (_load(f"finetune_{task}") or {}).get("runs", [])
            if r["settings"].startswith("residual_td3") and "episodes" in r["final"] and not _on_held_out(r)]  # fmt: skip


def _by_setting(runs: list[dict]) -> dict[tuple[str, int], list[dict]]:
    """Runs grouped by (setting, budget): a setting's seeds at one budget are what a mean is taken over."""
    groups: dict[tuple[str, int], list[dict]] = {}
    for r in runs:
        groups.setdefault((r["settings"], r["env_steps"]), []).append(r)
    return groups


def _largest_gain(groups: dict[tuple[str, int], list[dict]]) -> tuple[tuple[str, int], list[dict]]:
    """The (setting, budget) whose runs' mean gained most over BC on their final held-out episodes (more
    seeds break a tie)."""
    mean = lambda rs, key: statistics.mean(100 * r[key]["success_rate"] for r in rs)  # noqa: E731
    return max(groups.items(), key=lambda kv: (mean(kv[1], "final") - mean(kv[1], "start"), len(kv[1])))


def _goal_reached(runs: list[dict], goal: int) -> bool:
    """Issue 44's goal: the mean over >= 2 seeds of one setting and budget, within the allowed env steps."""
    after = statistics.mean(100 * r["final"]["success_rate"] for r in runs)
    return len(runs) >= 2 and after >= goal and runs[0]["env_steps"] <= FINETUNE_MAX_ENV_STEPS


def _periodic_train_success(run: dict, env_steps: int) -> float:
    """The training objects' periodic success (%) of a run's policy at ``env_steps`` (after any rollback)."""
    return next(p["eval_train"]["pc_success"] for p in run["curve"] if p["env_steps"] == env_steps)


def _limit_reading(runs: list[dict], goal: int) -> str:
    """What the rows say limits a task's fine-tuning, read off the checkpoint rule itself (``best/`` is the
    start unless a periodic point beat it on the training objects), so no threshold is chosen here."""
    if _goal_reached(_largest_gain(_by_setting(runs))[1], goal):
        return "the goal is reached (the table above)"
    moved = [r for r in runs if r["chosen_env_steps"] > 0]
    gain = statistics.mean(100 * (r["final"]["success_rate"] - r["start"]["success_rate"]) for r in runs)
    budget = max(r["env_steps"] for r in runs)
    short = (
        f"; the largest budget tried, {budget:,} env steps, is below the {FINETUNE_MAX_ENV_STEPS:,} allowed"
    )
    short = short if budget < FINETUNE_MAX_ENV_STEPS else ""
    if not moved:
        return "no run found a correction that beat the start on the training objects" + short
    if gain <= 0:
        return ("corrections chosen on the training objects did not raise held-out success: they fit the "
                "training objects" + short)  # fmt: skip
    return "held-out success rose, short of the goal" + short


def _finetune_limits() -> list[str]:
    """Issue 44 item 2's evidence where a goal is not reached: over every scored residual run of a task, did
    the training objects rise (the checkpoint rule moved off the start), did held-out success follow, where
    do the failures stay, and what the goal's budget costs at the measured training speed."""
    rows = []
    for task, goal in FINETUNE_GOALS.items():
        runs = _scored_residual_runs(task)
        if not runs:
            continue
        moved = [r for r in runs if r["chosen_env_steps"] > 0]
        train_start = statistics.mean(_periodic_train_success(r, 0) for r in runs)
        train_chosen = statistics.mean(_periodic_train_success(r, r["chosen_env_steps"]) for r in runs)
        won, lost = (sum(x) for x in zip(*(won_lost_episodes(r["start"]["episodes"], r["final"]["episodes"])
                                          for r in runs), strict=True))  # fmt: skip
        stages = _failure_stages(runs[0]["start"])
        failed = {k: Counter() for k in ("start", "final")}
        for r in runs:
            for k in failed:
                failed[k].update(r[k]["stage_breakdown"]["first_missed_stage"])
        speeds = [r["env_steps_per_s_median"] for r in runs if not r.get("shared_cpu")]
        speed = statistics.median(speeds) if speeds else None
        bc, after = (
            statistics.mean(100 * r[key]["success_rate"] for r in runs) for key in ("start", "final")
        )
        rows.append([task, f"{goal} %", f"{len(runs)} ({max(r['env_steps'] for r in runs):,})",
                     f"{len(moved)} of {len(runs)}", f"{train_start:.0f} % -> {train_chosen:.0f} %",
                     f"{bc:.0f} % -> {after:.0f} % ({won} / {lost})",
                     f"{' / '.join(stages)}: {' / '.join(str(failed['start'][st]) for st in stages)} -> "
                     f"{' / '.join(str(failed['final'][st]) for st in stages)}",
                     "-" if speed is None else f"{speed:.0f} ({min(speeds):.0f}-{max(speeds):.0f})",
                     "-" if speed is None else f"{FINETUNE_MAX_ENV_STEPS / speed / 3600:.1f} h",
                     _limit_reading(runs, goal)])  # fmt: skip
    if not rows:
        return []
    header = ["task", "goal (issue 44)", "scored residual runs (largest budget, env steps)",
              "runs whose kept checkpoint beat the start on the training objects",
              "training objects, periodic: start -> kept checkpoint (mean over runs)",
              "held-out, final episodes: BC -> kept checkpoint (mean over runs; won / lost, all runs)",
              "failed episodes by first missed stage, all runs: BC -> kept checkpoint",
              "training env steps/s (median over runs, their range; rows that shared the CPU left out)",
              f"{FINETUNE_MAX_ENV_STEPS:,} env steps at that median", "what the runs say limits it"]  # fmt: skip
    return [
        "What limits residual fine-tuning, per task, over every scored run of every setting (the rows of the "
        "tables below that trained on the training objects): the kept checkpoint (`best/`) moves off the "
        "start only where a periodic point beat it on the training objects, so the training-object columns say "
        "whether the runs found a better policy where they trained, the held-out and failure columns whether "
        "it carried to new objects, and the speed columns what the goal's budget costs on the CPUs the runs "
        "used.",
        "",
        *_table(header, rows),
        "",
    ]


def _finetune_table(name: str) -> list[str]:
    ft = _load(name)
    residual = [r for r in ft["runs"] if r["settings"].startswith("residual_td3")]
    ppo = [r for r in ft["runs"] if not r["settings"].startswith("residual_td3")]
    lines = _residual_table(ft["task"], name, residual) if residual else []
    if ppo:
        lines += _ppo_table(ft["task"], ppo)
    return (
        lines
        + ["", f"![fine-tuning curves, {ft['task']}](benchmarks/results/{name}.png)"]
        + _source(name, "bench_finetune")
    )


def _loop_speed_table() -> list[str]:
    """Fine-tuning's collection speed beside the env's own, per task, one run (``bench_finetune --speeds``),
    with what each piece costs and the ceiling those costs allow on the machine's cores."""
    res = _load("finetune_speeds")
    if res is None:
        return []
    first = res["rows"][0]
    groups, costs = first["env_groups"], "update_core_ms" in first
    rows = []
    for r in res["rows"]:
        row = [f"`{r['task']}`", f"{r['env_only_steps_per_s']:.0f}", f"{r['policy_in_loop_one_group_steps_per_s']:.0f}",
               f"{r['policy_in_loop_steps_per_s']:.0f}", f"{100 * r['in_loop_over_env']:.0f} %"]  # fmt: skip
        if costs:
            row += [f"{r['cpu_bound_collection_steps_per_s']:.0f}", f"{r['policy_in_loop_training_steps_per_s']:.0f}",
                    f"{r['cpu_bound_training_steps_per_s']:.0f}", f"{r['env_core_ms_per_step']:.1f}",
                    f"{r['frozen_base_core_ms_per_step']:.1f}", f"{r['update_core_ms']:.1f}"]  # fmt: skip

        rows.append(row)
    head = ["task", "env steps/s, env alone", "policy in the loop, one vector env",
            f"policy in the loop, {groups} groups (training's)", "policy in the loop / env alone"]  # fmt: skip
    lead = ("Collection speed of residual fine-tuning with 2 envs: the env alone (random actions) and with the "
            "shipped policy in the loop (its frozen backbones once per env step, batched, and the residual actor; "
            f"no updates), the envs as one vector env and as {groups} groups stepped in turn (the default: one group "
            "simulates while the policy computes the other's actions), medians of 3.")  # fmt: skip
    if costs:
        head += ["CPU ceiling, collection", "with updates (training)", "CPU ceiling, training",
                 "env core-ms / step", "frozen base core-ms / step", "core-ms / update"]  # fmt: skip
        lead += (f" With updates: the setting `{res['rows'][0]['settings']}` at "
                 f"{first['updates_per_env_step']:g} updates per env step, run in the learner thread. Each piece "
                 "alone in core-milliseconds (an env step; the frozen base's forward pass per env; one update), "
                 f"and the ceiling they allow on {first['cores_used']} busy cores (the envs and the learner "
                 "process): cores x 1000 / (env + base [+ updates per step x update]) env steps/s, at most the "
                 "env's own speed: no scheduling can go past it.")  # fmt: skip
    return [
        lead + _measured_on([res]),
        "",
        *_table(head, rows),
        *_source(
            "finetune_speeds",
            "bench_finetune --speeds" + (f" --settings {first['settings']}" if "settings" in first else ""),
        ),
    ]


HELD_OUT_NOTE = (
    "§ trained on the held-out objects: until session 40 `fm-il finetune --env.task=...` built its "
    "env config with evaluation's split (fixed), so its held-out numbers are on the objects it was "
    'fine-tuned on and its "training objects" are objects it never saw.'
)


def _on_held_out(run: dict) -> bool:
    """Whether a fine-tuning row trained on the held-out objects (every row recorded before the fix: they
    have no ``trained_on``)."""
    return run.get("trained_on", "test") != "train"


def _residual_table(task: str, name: str, runs: list[dict]) -> list[str]:
    """Residual TD3 from the shipped BC policy: BC and the chosen checkpoint on the same fresh held-out episodes,
    one row per run and, for settings with several seeds, their mean."""
    cpus = sorted({run_cpu(r) for r in runs})
    groups: dict[str, list[dict]] = {}
    for r in runs:
        groups.setdefault(f"{r['settings']} {r['env_steps']}", []).append(r)  # a mean over one budget's seeds
    rows = [row for group in groups.values() for row in _residual_rows(group, cpus)]
    policy = _policy_label(runs[0]["policy"], runs[0]["frames"])
    n = runs[0]["final"]["n_episodes"]
    header = [f"residual TD3, {task}, {policy}: settings, fine-tuning seed", f"BC (shipped), {n} held-out episodes",
              "after fine-tuning, same episodes",
              f"failed episodes by first missed stage ({' / '.join(_failure_stages(runs[0]['start']))}): BC -> after",
              "chosen at env steps (training objects)",
              "periodic held-out success: start / lowest (its episodes won, lost against the start's)", "env steps", "time",
              "env steps/s, training (policy + updates, median)", "env steps/s, policy in the loop (no updates)",
              "env steps/s, env alone", "demo transitions replayed"] + (
              ["CPU"] if len(cpus) > 1 else [])  # fmt: skip
    lead = (f"Residual RL fine-tuning (`fm-il finetune`, the default `--algo residual_td3`) of the shipped {task} "
            f"policy ({policy}): success on {n} held-out episodes that chose nothing (seeds from "
            f"{runs[0]['final']['eval_seed']}), of the BC policy and of the checkpoint with the highest success on "
            f"the training objects; fine-tuning on the training objects. The periodic evaluations (other held-out "
            f"episodes: the learning curve) show whether a run ever lost the policy. A setting's flags are its changes "
            f"to the residual defaults until session 46 (TD3+BC's actor loss on the sparse reward); fm-il finetune's "
            f"defaults since are `{FINETUNE_DEFAULT_SETTINGS}`'s. The paper's PPO from scratch, FM-MA, 4-20 M "
            f"env steps: {PAPER_RL_FM_MA[task]} %" + (f" (CPU: {cpus[0]})." if len(cpus) == 1 else "."))  # fmt: skip
    if any(not r.get("warmup_targets_follow") for r in runs):
        lead += (" † ran while the target critics stayed frozen during the critic-only warm-up (fixed since: "
                 "they follow the critics from the first update).")  # fmt: skip
    if any(_on_held_out(r) for r in runs):
        lead += " " + HELD_OUT_NOTE
    if any(let_go(r["curve"]) for r in runs):
        lead += (" Where a run rolled back (`--td3.rollback_drop`: the actor put back to the kept checkpoint when "
                 "the training objects' success fell below it), its periodic point is the policy after the "
                 "rollback, and the held-out success of the actors let go is counted beside it.")  # fmt: skip
    if shared := sorted({r["shared_cpu"] for r in runs if r.get("shared_cpu")}):
        lead += (f" ‡ shared the CPU ({'; '.join(shared)}): its time and speeds are not comparable with the other "
                 "rows' (its success rates are: a run's episodes do not depend on its speed).")  # fmt: skip
    return [lead, ""] + _table(header, rows) + [""]


def _failure_stages(evaluation: dict) -> list[str]:
    """The task's stages in order, as an evaluation's breakdown names them (``succeeded`` is not a failure)."""
    return [st for st in evaluation["stage_breakdown"]["first_missed_stage"] if st != "succeeded"]


def _failures(evaluation: dict) -> str:
    """An evaluation's failed episodes by the first stage they missed, ``0 / 3 / 0 / 4 / 0``: where fine-tuning
    moved the failures (or where the ones it cannot fix stay) is what limits it."""
    counts = evaluation["stage_breakdown"]["first_missed_stage"]
    return " / ".join(str(counts[st]) for st in _failure_stages(evaluation))


def _paired(start: dict, point: dict) -> str:
    """`` (W won, L lost)``: a periodic evaluation's episodes against the start's, the same seeds, where the
    curve records each episode (runs since session 45); 20 episodes swing by chance, the pairs show how far."""
    if "successes" not in start or "successes" not in point or point is start:
        return ""
    won, lost = won_lost(start["successes"], point["successes"])
    return f" ({won} won, {lost} lost)"


def _rollbacks(curve: list[dict]) -> str:
    """``; 2 rollbacks (the actors let go: 40 % at lowest)``: where ``--td3.rollback_drop`` put the actor back
    (decided on the training objects), a periodic point is the policy after it; the actors it let go were
    evaluated on the same held-out episodes first, and their lowest stays on record."""
    held_out = [p["eval_rolled_back"]["pc_success"] for p in let_go(curve)]
    if not held_out:
        return ""
    return f"; {len(held_out)} rollback{'s' * (len(held_out) > 1)} (the actors let go: {min(held_out):.0f} % at lowest)"


def _residual_rows(runs: list[dict], cpus: list[str]) -> list[list[str]]:
    """One settings' runs, then their mean where there are several."""
    label = f"{runs[0]['settings']} ({' '.join(runs[0]['settings_flags'][1:]) or 'the defaults until session 46'})"
    rows = []
    for r in runs:
        speed = r.get("env_steps_per_s_median")
        periodic = [p["eval"]["pc_success"] for p in r["curve"]]
        lowest = min(r["curve"], key=lambda p: p["eval"]["pc_success"])["eval"]
        marks = ("" if r.get("warmup_targets_follow") else " †") + (" ‡" if r.get("shared_cpu") else "")
        marks += " §" if _on_held_out(r) else ""
        rows.append([f"{label}, {r['seed']}{marks}", f"{100 * r['start']['success_rate']:.0f} %",
                     f"{100 * r['final']['success_rate']:.0f} %",
                     f"{_failures(r['start'])} -> {_failures(r['final'])}", f"{r['chosen_env_steps']:,}",
                     f"{periodic[0]:.0f} / {min(periodic):.0f} %{_paired(r['curve'][0]['eval'], lowest)}"
                     f"{_rollbacks(r['curve'])}", f"{r['env_steps']:,}",
                     f"{r['finetune_wall_s'] / 60:.0f} min", f"{speed:.0f}" if speed else "-",
                     f"{r['policy_in_loop_steps_per_s']:.0f}", f"{r['env_only_steps_per_s']:.0f}",
                     f"{r['demos']['transitions']:,}" if r.get("demos") else "none"]
                    + ([run_cpu(r)] if len(cpus) > 1 else []))  # fmt: skip
    if len(runs) > 1:
        mean = lambda key: statistics.mean(100 * r[key]["success_rate"] for r in runs)  # noqa: E731
        # the env steps column names the budget the mean is over (a longer run's seeds have a mean of their own)
        rows.append([f"{label}, mean", f"{mean('start'):.0f} %", f"{mean('final'):.0f} %", "", "", "",
                     f"{runs[0]['env_steps']:,}"] + [""] * (len(rows[0]) - 7))  # fmt: skip
    return rows


def _ppo_table(task: str, runs: list[dict]) -> list[str]:
    cpus = sorted({run_cpu(r) for r in runs})  # times are per CPU
    rows = []
    for r in runs:
        speeds = [p["update"]["collect_steps_per_s"] for p in r["curve"] if p.get("update")]
        rows.append([f"{r['settings']} ({' '.join(r['settings_flags']) or 'defaults'}), {r['seed']}"
                     + (" §" if _on_held_out(r) else ""),
                     f"{run_expert(r)} expert's", f"{100 * r['bc_success_rate']:.0f} %" if r.get("bc_success_rate") is not None else "-",
                     f"{100 * r['start']['success_rate']:.0f} %", f"{100 * r['final']['success_rate']:.0f} %",
                     f"{r['env_steps']:,}", f"{r['finetune_wall_s'] / 60:.0f} min",
                     f"{statistics.median(speeds):.0f}" if speeds else "-"]
                    + ([run_cpu(r)] if len(cpus) > 1 else []))  # fmt: skip
    policy = _policy_label(runs[0]["policy"], runs[0]["frames"])
    header = [f"PPO fine-tuning (the comparison rows), {task}, {policy}: settings, seed", "BC trained on demos", "BC as trained", "start (one action per step)",
              "after fine-tuning", "env steps", "time", "collection env steps/s (median)"] + (["CPU"] if len(cpus) > 1 else [])  # fmt: skip
    lead = (f"PPO fine-tuning (`--algo ppo`) of BC policies on {task} (the BC recipe's {policy}, one run per seed): success on "
            "held-out objects (50 episodes per run) of the BC policy as trained (action chunks), of the fine-tuning's "
            "start (the same weights executing one action per step, as PPO acts) and of its last checkpoint; "
            "fine-tuning on the training objects" + (f" (CPU: {cpus[0]})." if len(cpus) == 1 else "."))  # fmt: skip
    if any(_on_held_out(r) for r in runs):
        lead += " " + HELD_OUT_NOTE
    return [lead, ""] + _table(header, rows)


def _weights_block(name: str) -> list[str]:
    weights = _load(name)
    mean = weights["mean_weight_per_group"]
    parts = "; ".join(f"{g}: " + ", ".join(f"{f} {w:.2f}" for f, w in fw.items()) for g, fw in mean.items())
    return [
        f"FM-MA's frame weights on {weights['task']} along one held-out episode (seed {weights['seed']}, "
        f"success: {weights['success']}, {weights['n_steps']} steps; checkpoint `{weights['policy_path']}`); "
        f"mean weight per joint group: {parts}.",
        "",
        f"![FM-MA weights on {weights['task']}]({weights['png']})",
    ] + _source(name, "plot_fm_weights")  # fmt: skip


BC_LABELS = {
    "base": "single frame: robot base", "ee": "single frame: end effector",
    "target": "single frame: target object", "fm_fc": "FM-FC (base + ee)", "fm_ma": "FM-MA (base + ee)",
    "fm_ma_target": "FM-MA (base + ee + target)", "fm_tg": "FM-TG (base + ee)",
    "fm_ma_mw": "FM-MA (base + ee) evaluated with MW (arg-max)",
    "fm_ma_bf16": "FM-MA (base + ee), trained and evaluated with `--policy.pointnet_impl=fast_bf16`",
    "fm_ma_bf16_eval": "FM-MA (base + ee) float32 checkpoints, evaluated with `--policy.pointnet_impl=fast_bf16`",
}  # fmt: skip


def _bc_table(name: str) -> list[str]:
    bc = _load(name)
    if not bc or "variant" not in bc["runs"][0]:
        return []
    budget = bc["budget"]
    lines = [
        f"BC on 100 demos, every variant {budget['steps']} steps x batch {budget['batch_size']} "
        f"({budget['training']}), evaluated with `lerobot-eval` on held-out objects:", "",
    ]  # fmt: skip
    by_variant: dict[str, list[dict]] = {}
    for r in bc["runs"]:
        by_variant.setdefault(r["variant"], []).append(r)
    rows = []
    for variant, label in BC_LABELS.items():
        runs = sorted(by_variant.get(variant, []), key=lambda r: r["seed"])
        if not runs:
            continue
        rates = [100 * r["success_rate"] for r in runs]
        cell = _mean_std(rates)
        sps = [r["train_samples_per_second"] for r in runs if "train_samples_per_second" in r]
        losses = [r["final_train_loss"] for r in runs if r.get("final_train_loss") is not None]
        rows.append([label, cell, ", ".join(f"{x:.0f}" for x in rates), str(runs[0]["n_episodes"]),
                     ", ".join(f"{x:.3f}" for x in losses) if losses else "-",
                     f"{statistics.median(sps):.0f}" if sps else "(no training)"])  # fmt: skip
    header = ["variant", "success (mean ± std over seeds)", "per seed %", "episodes per seed",
              "final training loss per seed", "training samples/s (wall clock, shared CPU)"]  # fmt: skip
    return lines + _table(header, rows) + _source(name, "bench_bc")


# The paper's numbers, stored once as data (benchmarks/paper_results.json): quoted, not fm-il measurements.
PAPER = json.loads((Path(__file__).resolve().parent / "paper_results.json").read_text())
PAPER_BC = {task: row for task, row in PAPER["bc"].items() if task != "about"}
PAPER_RL_FM_MA = {task: row["fm_ma"] for task, row in PAPER["rl"].items() if task != "about"}


POLICY_NAMES = {"frameminer_ma": "FM-MA", "frameminer_fc": "FM-FC", "frameminer_tg": "FM-TG"}


def _policy_label(policy: str, frames: list[str]) -> str:
    """E.g. "single frame: ee_left", "FM-MA (base + ee_left + ee_right)"."""
    if policy == "fm_pointnet":
        return f"single frame: {frames[0]}"
    return f"{POLICY_NAMES[policy]} ({' + '.join(frames)})"


def _row_order(run: dict) -> tuple:
    """Single frames first (base, the hands, target), then the FrameMiners by frame count: FM-MA, FM-FC, FM-TG."""
    fusion = list(POLICY_NAMES).index(run["policy"]) if run["policy"] in POLICY_NAMES else -1
    return (fusion >= 0, len(run["frames"]), fusion, run["frames"])


def _task_bc_table(task: str) -> list[str]:
    """``bench_task_bc``'s frame comparison on one task, the paper's numbers beside it: one table per expert
    whose demos the runs were trained on, the expert the benchmark last ran on first."""
    bc = _load(f"bc_{task}")
    if not bc or not bc.get("runs"):
        return []
    datasets = bc_datasets(bc)
    lines = []
    for expert, ds in datasets.items():
        lines += _expert_bc_table(task, bc, expert, ds, later=expert != next(iter(datasets)))
    others = sorted({run_expert(r) for r in bc["runs"]} - set(datasets))
    if others:
        lines[0] = (
            lines[0].removesuffix(":") + f" (runs on the {', '.join(others)} expert's demos are in the JSON):"
        )
    return lines


def _expert_bc_table(task: str, bc: dict, expert: str, ds: dict, later: bool) -> list[str]:
    """The table of the runs on ``expert``'s demos (``later``: the task's default expert has changed since)."""
    by_variant: dict[str, list[dict]] = {}
    for r in bc["runs"]:
        if run_expert(r) == expert:
            by_variant.setdefault(r["variant"], []).append(r)

    # Training times differ between CPU models (two Xeons, one twice as fast, and an EPYC) and thread counts:
    # one longest time per model and threads, in the header's order.
    table_runs = [r for rs in by_variant.values() for r in rs]
    cpus = sorted({run_machine(r) for r in table_runs})
    rows = []
    for variant, runs in sorted(by_variant.items(), key=lambda item: _row_order(item[1][0])):
        runs = sorted(runs, key=lambda r: r["seed"])
        rates = [100 * r["success_rate"] for r in runs]
        label = _policy_label(runs[0]["policy"], runs[0]["frames"])
        # The paper has one end-effector row on the dual-arm tasks too: it stands beside each hand's row.
        paper = PAPER_BC[task].get("ee" if variant.startswith("ee_") else variant, "-")
        minutes = [[r["train_seconds"] / 60 for r in runs if run_machine(r) == c] for c in cpus]
        rows.append([label, _with_seeds(rates), ", ".join(str(r["seed"]) for r in runs), f"{paper} %" if paper != "-"
                     else "-", _stage_cell(runs), " / ".join(f"{max(m):.0f}" if m else "-" for m in minutes)])  # fmt: skip
    stages = " / ".join(next(iter(bc["runs"]))["stage_breakdown"]["first_missed_stage"])
    stages = stages.removesuffix(" / succeeded")
    header = ["policy", "success (per seed)", "training seeds", "paper (BC, 5 seeds)",
              f"failed episodes by first missed stage, all seeds: {stages}",
              "longest training run, minutes" + (f" ({' / '.join(cpus)})" if len(cpus) > 1 else "")]  # fmt: skip
    # The set's size only where every run says it learned from that set (older runs did not record it).
    same_set = "total_frames" in ds and all(
        r.get("demo_total_frames") == ds["total_frames"] for r in table_runs
    )
    lines = [f"BC on {task} with the recommended recipe (`{bc['recipe']}`, {bc['steps']} x {bc['batch_size']}) from "
             f"{ds['episodes']} {expert} expert demos (" + (f"{ds['total_frames']} frames, " if same_set
             else "") + f"expert success {100 * ds['expert_success']:.0f} % while "
             "generating" + ("; the runs from before the task's default expert changed" if later else "")
             + "); held-out objects, 50 episodes per training seed" + (" (the paper has one end-effector row on the "
             "dual-arm tasks: it stands beside each hand's)" if any(v.startswith("ee_") for v in by_variant) else "")
             + ":", ""]  # fmt: skip
    if not rows:
        return lines[:1] + ["", "No run has finished on these demos yet.", ""]
    marked = any(_counted_successes(r) for r in table_runs)
    return (
        lines
        + _table(header, rows)
        + (["", COUNTED_SUCCESSES] if marked else [])
        + _demo_sets_note(table_runs)
        + _source(f"bc_{task}", "bench_task_bc")
    )


# Said under a table with a cell that ``_stage_cell`` marks.
COUNTED_SUCCESSES = (
    'A stage cell\'s "(incl. N successful)": its runs were evaluated before `fm-il eval` counted only failed '
    "episodes (commit 4a95ee6, December 2026), when an episode that succeeded without ever passing an earlier "
    "stage's test counted under that stage; N such episodes are in the counts, and the records cannot tell "
    "them apart (`python -m benchmarks.recount_stages` recounts a record whose run's eval folder is kept)."
)


def _demo_sets_note(runs: list[dict]) -> list[str]:
    """Said under a table whose runs learned from demo sets of different sizes (the same expert and seeds, the set
    regenerated on another CPU model: its rollouts round differently there). Runs recorded before runs kept
    their demo set's ``demo_total_frames`` are left out: nothing tells which set they learned from."""
    counts = Counter(r["demo_total_frames"] for r in runs if "demo_total_frames" in r)
    if len(counts) < 2:
        return []
    sets = "; ".join(f"{frames} frames: {n} run{'s' * (n > 1)}" for frames, n in sorted(counts.items()))
    return ["", f"The runs learned from {len(counts)} versions of this demo set ({sets}): the same expert and "
            "seeds, regenerated on another CPU model, where its rollouts round differently."]  # fmt: skip


def _counted_successes(run: dict) -> int:
    """Successful episodes that ``run``'s stage counts hold (records from before the breakdown counted failed
    episodes only): its successes beyond the breakdown's ``succeeded``."""
    successes = sum(bool(e["success"]) for e in run.get("episodes", []))
    return max(0, successes - run["stage_breakdown"]["first_missed_stage"].get("succeeded", 0))


def _stage_cell(runs: list[dict]) -> str:
    """Failed episodes by the first stage they missed, summed over the runs: reach / grasp / lift / at goal /
    hold, marked with the successful episodes that old records count too (``COUNTED_SUCCESSES``)."""
    total: dict[str, int] = {}
    for r in runs:
        for stage, n in r["stage_breakdown"]["first_missed_stage"].items():
            total[stage] = total.get(stage, 0) + n
    counted = sum(_counted_successes(r) for r in runs)
    cell = " / ".join(str(n) for stage, n in total.items() if stage != "succeeded")
    return cell + (f" (incl. {counted} successful)" if counted else "")


def _mean_std(rates: list[float]) -> str:
    mean = statistics.mean(rates)
    return f"{mean:.0f} ± {statistics.stdev(rates):.0f} %" if len(rates) > 1 else f"{mean:.0f} % (one seed)"


def _with_seeds(rates: list[float]) -> str:
    """``mean ± std % (per seed)``, or ``x % (one seed)``."""
    per_seed = " (" + ", ".join(f"{x:.0f}" for x in rates) + ")" if len(rates) > 1 else ""
    return _mean_std(rates) + per_seed


def _recipe_rows_by_expert(rec: dict) -> dict[str, str]:
    """The rows of ``bench_recipe`` that train the chosen recipe, by the expert whose demos they train on
    (the chosen row first: the scripted expert's): rows whose budget, flags and demo count are the recipe's."""
    chosen, meta = rec["recipe"], rec["rows"][rec["recipe"]]
    same = ("steps", "batch_size", "flags", "demos")
    rows = {run_expert(meta): chosen}
    for name, m in rec["rows"].items():
        if all(m[k] == meta[k] for k in same) and m.get("action_noise", 0) == meta.get("action_noise", 0):
            rows.setdefault(run_expert(m), name)
    return rows


def _recipe_headline() -> list[str]:
    """The chosen recipe on every single-frame / FM-MA variant beside the paper's recipe (6000-step table), one
    column per expert whose demos it was trained on."""
    rec, paper = _load("bc_recipe_PickObject-v0"), _load("bc_PickObject-v0_steps6000")
    if not rec or "recipe" not in rec:
        return []
    chosen = rec["recipe"]
    by_expert = _recipe_rows_by_expert(rec)

    def runs_of(row: str, variant: str) -> list[dict]:
        return sorted(
            (r for r in rec["runs"] if (r["row"], r["variant"]) == (row, variant)), key=lambda r: r["seed"]
        )

    rows = []
    for variant in ("fm_ma", "ee", "base"):
        runs = runs_of(chosen, variant)
        if not runs:
            continue
        before = [100 * r["success_rate"] for r in (paper or {}).get("runs", []) if r["variant"] == variant]
        rates = [100 * r["success_rate"] for r in runs]
        others = []
        for row in list(by_expert.values())[1:]:
            theirs = runs_of(row, variant)
            others.append(_with_seeds([100 * r["success_rate"] for r in theirs]) if theirs else "not run yet")
        rows.append([BC_LABELS.get(variant, variant), _with_seeds(before) if before else "-", _with_seeds(rates),
                     *others, ", ".join(str(r["seed"]) for r in runs), _stage_cell(runs),
                     f"{max(r['train_seconds'] for r in runs) / 60:.0f}"])  # fmt: skip
    meta = rec["rows"][chosen]
    header = ["policy", "paper recipe, 6000 x 32: success (per seed)", f"recipe `{chosen}`, {meta['steps']} x "
              f"{meta['batch_size']}: success (per seed)",
              *(f"the same recipe on the {expert} expert's demos (`{row}`): success (per seed)"
                for expert, row in list(by_expert.items())[1:]),
              "training seeds", "recipe: failed episodes by first missed "
              "stage, all seeds: reach / grasp / lift / at goal / hold", "recipe: longest training run, minutes"]  # fmt: skip
    flags = " ".join(f"`{f.removeprefix('--policy.')}`" for f in meta["flags"])
    lines = [f"BC on PickObject-v0 with the recommended recipe (row `{chosen}`: {flags}) beside the paper's recipe "
             "(single-step MSE, constant lr); held-out objects, 50 episodes per training seed, episode seeds from "
             f"training seed + 1000; {meta['demos']} demos of the {run_expert(meta)} expert unless a column names "
             "another:", ""]  # fmt: skip
    return (
        lines
        + _table(header, rows)
        + _source("bc_recipe_PickObject-v0", "bench_recipe")
        + [
            "Paper-recipe column: `benchmarks/results/bc_PickObject-v0_steps6000.json` (`python -m benchmarks.bench_bc`).",
            "",
        ]
    )


def _recipe_tables() -> list[str]:
    rec = _load("bc_recipe_PickObject-v0")
    if not rec:
        return []
    rows_meta = rec["rows"]
    by_key: dict[tuple[str, str], list[dict]] = {}
    for r in rec["runs"]:
        by_key.setdefault((r["row"], r["variant"]), []).append(r)
    rows = []
    for (row, variant), runs in by_key.items():
        runs = sorted(runs, key=lambda r: r["seed"])
        meta = rows_meta[row]
        rates = [100 * r["success_rate"] for r in runs]
        on_train = [f"{100 * r['train_objects']['success_rate']:.0f}" for r in runs if "train_objects" in r]
        rows.append([f"`{row}`", meta["description"], BC_LABELS.get(variant, variant),
                     f"{meta['steps']} x {meta['batch_size']}, {meta['demos']} demos", _mean_std(rates),
                     ", ".join(f"{x:.0f}" for x in rates), ", ".join(on_train) or "-", _stage_cell(runs),
                     ", ".join(f"{r['final_train_loss']:.3f}" for r in runs),
                     ", ".join(f"{r['train_seconds'] / 60:.0f}" for r in runs)])  # fmt: skip
    header = ["row", "recipe", "policy", "steps x batch", "success (mean ± std over seeds)", "per seed %",
              "training objects: success %", "failed episodes by first missed stage: reach / grasp / lift / at goal / hold",
              "final training loss", "training minutes per run"]  # fmt: skip
    cpus = sorted({r.get("cpu", "?") for r in rec["runs"]})
    lines = [f"BC recipe on PickObject-v0 (held-out objects, {rec['runs'][0]['n_episodes']} episodes per run, "
             f"`fm-il eval`; CPU: {', '.join(cpus)}; training wall clock on a 2-core machine):", ""]  # fmt: skip
    lines += _table(header, rows)
    reevals = [(r, e) for r in rec["runs"] for e in r.get("reevaluations", [])]
    if reevals:
        lines += [
            "",
            "The same checkpoints evaluated on other episode seeds (evaluation sampling spread):",
            "",
        ]
        spread_rows = []
        for r in rec["runs"]:
            if not r.get("reevaluations"):
                continue
            others = [e for e in r["reevaluations"] if e["eval_seed"] != r["eval_seed"]]
            rates = [100 * r["success_rate"]] + [100 * e["success_rate"] for e in others]
            starts = [r["eval_seed"]] + [e["eval_seed"] for e in others]
            repeat = [e for e in r["reevaluations"] if e["eval_seed"] == r["eval_seed"]]
            same = (
                "-"
                if not repeat
                else ("yes" if all(e["same_outcomes_as_first_eval"] for e in repeat) else "no")
            )
            spread_rows.append([f"`{r['row']}`", BC_LABELS.get(r["variant"], r["variant"]), str(r["seed"]),
                                ", ".join(f"{s}: {x:.0f}" for s, x in zip(starts, rates, strict=True)),
                                _mean_std(rates).replace(" (one seed)", ""), same])  # fmt: skip
        lines += _table(["row", "policy", "training seed", "50 episodes from seed: success %", "mean ± std",
                         "same episodes evaluated again: identical outcomes"], spread_rows)  # fmt: skip
    return lines + _source("bc_recipe_PickObject-v0", "bench_recipe")


def _write_block(path: Path, body: str) -> None:
    text = path.read_text()
    if START not in text or END not in text:
        raise SystemExit(f"{path} lacks the {START} / {END} markers")
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    path.write_text(f"{head}{START}\n{body}\n{END}{tail}")
    print(f"{path.name}: results block updated")


def main() -> None:
    _write_block(README, render())
    _write_block(BENCH_README, render_details())


if __name__ == "__main__":
    main()
