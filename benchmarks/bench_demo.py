"""Wall time of the main job (`fm-il demo`, what `make demo` runs after setup), per stage.

    .venv/bin/python -m benchmarks.bench_demo

Writes benchmarks/results/demo.json with the total and the success rate it printed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from benchmarks.common import write_result
from fm_il_apps.commands import eval_summary


def main() -> None:
    out = Path("outputs/bench_demo")
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "fm_il_apps.cli", "demo", "--overwrite", f"--output-dir={out}"],
        check=True, env={**os.environ, "HF_HUB_OFFLINE": "1"}, capture_output=True,
    )  # fmt: skip
    total = time.perf_counter() - t0
    overall = eval_summary(out / "eval")
    shipped = json.loads((out / "summary.json").read_text()).get("shipped") or {}
    write_result("demo", {"command": "fm-il demo (defaults: 10 demos, FM-MA base+ee 300 steps via fm-il train, 4 eval "
                                     "episodes, then the shipped policy on 10 held-out episodes)",
                          "total_seconds": total, "eval_success_percent": overall["pc_success"],
                          "eval_episodes": overall["n_episodes"], "shipped": shipped})  # fmt: skip


if __name__ == "__main__":
    main()
