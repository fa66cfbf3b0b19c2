"""Render benchmarks/results/*.json into the README's results block (between the markers).

    .venv/bin/python -m benchmarks.report

Nothing here is typed by hand: every number comes from a JSON file written by a benchmark script.
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path

from benchmarks.common import RESULTS

README = Path(__file__).resolve().parent.parent / "README.md"
START, END = "<!-- results:start -->", "<!-- results:end -->"


def _load(name: str) -> dict | None:
    path = RESULTS / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def _source(name: str, script: str) -> list[str]:
    return ["", f"Source: `benchmarks/results/{name}.json` (`python -m benchmarks.{script}`).", ""]


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(r) + " |" for r in rows]


def render() -> str:
    lines = []
    gen = _load("generate_PickObject-v0")
    if gen:
        h = gen["expert_success_heldout"]
        lines += _table(["dataset generation (PickObject-v0, scripted expert)", "value"], [
            ["demos written / attempts", f"{gen['episodes']} / {gen['attempts']}"],
            [f"time to generate {gen['episodes']} demos", f"{gen['generate_seconds']:.0f} s "
             f"({gen['frames']} frames, {gen['frames_per_second']:.0f} frames/s)"],
            ["expert success, training objects", f"{100 * gen['expert_success_train']:.0f} %"],
            ["expert success, held-out objects", f"{100 * h['success_rate']:.0f} % ({h['episodes']} episodes)"],
        ]) + _source("generate_PickObject-v0", "bench_generate")  # fmt: skip
    demo = _load("demo")
    if demo:
        lines += [
            f"Main job (`make demo` after setup, i.e. `{demo['command']}`): {demo['total_seconds'] / 60:.1f} min; "
            f"its brief policy reached {demo['eval_success_percent']:.0f} % on {demo['eval_episodes']} held-out episodes "
            "(a smoke test, not a result). Source: `benchmarks/results/demo.json` (`python -m benchmarks.bench_demo`).",
            "",
        ]
    env = _load("env_PickObject-v0")
    if env:
        rows = [[f"camera backend `{b['backend']}`", f"{b['steps_per_second_median']:.0f}",
                 f"{b['point_cloud_ms_median']:.2f}"] for b in env["backends"]]  # fmt: skip
        header = ["env speed (PickObject-v0, 1200-point cloud every step)", "steps/s (median)", "cloud ms"]
        lines += _table(header, rows) + _source("env_PickObject-v0", "bench_env")
    pol = _load("policy_fm_pointnet")
    if pol:
        lines += _table(["fm_pointnet compute (1200 points x 9 channels)", "value"], [
            [f"training, policy only (batch {pol['batch_size']})", f"{pol['train_samples_per_second_median']:.0f} samples/s"],
            ["inference at batch 1 (pre + policy + post)", f"{pol['inference_ms_per_step_batch1_median']:.2f} ms/step"],
            ["LeRobotDataset random access", f"{pol['lerobot_dataset_random_access_samples_per_second']:.0f} samples/s"],
        ]) + _source("policy_fm_pointnet", "bench_policy")  # fmt: skip
    bc = _load("bc_PickObject-v0")
    if bc:
        budget = bc["budget"]
        lines += [
            f"BC on 100 demos, single-frame `fm_pointnet`, {budget['steps']} steps x batch {budget['batch_size']}, "
            f"evaluated with `lerobot-eval` on held-out objects:", "",
        ]  # fmt: skip
        by_frame: dict[str, list[dict]] = {}
        for r in bc["runs"]:
            by_frame.setdefault(r["frame"], []).append(r)
        rows = []
        for frame, runs in by_frame.items():
            rates = [100 * r["success_rate"] for r in runs]
            mean = statistics.mean(rates)
            cell = (
                f"{mean:.0f} ± {statistics.stdev(rates):.0f} %"
                if len(rates) > 1
                else f"{mean:.0f} % (one seed)"
            )
            sps = statistics.median(r["train_samples_per_second"] for r in runs)
            rows.append([frame, cell, str(len(runs)), str(runs[0]["n_episodes"]), f"{sps:.0f}"])
        header = [
            "frame",
            "success (mean ± std over seeds)",
            "seeds",
            "episodes per seed",
            "lerobot-train samples/s",
        ]
        lines += _table(header, rows) + _source("bc_PickObject-v0", "bench_bc")
    return "\n".join(lines)


def main() -> None:
    text = README.read_text()
    if START not in text or END not in text:
        raise SystemExit(f"README.md lacks the {START} / {END} markers")
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    README.write_text(f"{head}{START}\n{render()}\n{END}{tail}")
    print("README results block updated")


if __name__ == "__main__":
    main()
