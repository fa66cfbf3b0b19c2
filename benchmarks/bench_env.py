"""PickObject env speed with point-cloud observations, per camera backend.

    .venv/bin/python -m benchmarks.bench_env --steps 300 --repeats 5

Reports the median over repeats of control steps per second (physics + controller + point cloud),
and the point-cloud capture alone (ms per observation). Writes benchmarks/results/env_PickObject-v0.json.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from benchmarks.common import write_result
from fm_il.envs import make_env


def measure(backend: str, steps: int, repeats: int) -> dict:
    env = make_env("PickObject-v0", camera_backend=backend, render_mode=None)
    rng = np.random.default_rng(0)
    rates, capture_ms = [], []
    for r in range(repeats):
        env.reset(seed=r)
        actions = rng.uniform(-1, 1, size=(steps, 4))
        t0 = time.perf_counter()
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
        rates.append(steps / (time.perf_counter() - t0))
        u = env.unwrapped
        t0 = time.perf_counter()
        for _ in range(100):
            u.capture_point_cloud()
        capture_ms.append((time.perf_counter() - t0) * 10)
    env.close()
    return {"backend": backend, "steps_per_second_median": statistics.median(rates), "steps_per_second_all": rates,
            "point_cloud_ms_median": statistics.median(capture_ms)}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    results = [measure(b, args.steps, args.repeats) for b in ("ray", "gl")]
    write_result("env_PickObject-v0", {"task": "PickObject-v0", "camera": "64x80 third view", "n_points": 1200,
                                       "sim_hz": 500, "control_hz": 20, "backends": results})  # fmt: skip


if __name__ == "__main__":
    main()
