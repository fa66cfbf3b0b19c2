"""Env speed with point-cloud observations, per task and camera backend.

    .venv/bin/python -m benchmarks.bench_env --tasks PickObject-v0 OpenCabinetDrawer-v0 --steps 300 --repeats 5

Reports the median over repeats of control steps per second (physics + controller + point cloud, random
actions), and the point-cloud capture alone (ms per observation). Writes
benchmarks/results/env_<task>.json per task.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from benchmarks.common import write_result
from fm_il.envs import make_env
from fm_il.tasks import TASKS


def measure(task: str, backend: str, steps: int, repeats: int) -> dict:
    env = make_env(task, camera_backend=backend, render_mode=None)
    rng = np.random.default_rng(0)
    rates, capture_ms = [], []
    for r in range(repeats):
        env.reset(seed=r)
        actions = rng.uniform(-1, 1, size=(steps, env.action_space.shape[0]))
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
    p.add_argument("--tasks", nargs="+", default=sorted(TASKS), choices=sorted(TASKS))
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    for task in args.tasks:
        results = [measure(task, b, args.steps, args.repeats) for b in ("ray", "gl")]
        env = make_env(task).unwrapped
        cameras = f"{len(env.camera_names)} x {env.camera_size[0]}x{env.camera_size[1]} ({', '.join(env.camera_names)})"
        write_result(f"env_{task}", {"task": task, "camera": cameras, "n_points": env.n_points,
                                     "sim_hz": round(1 / env.sim_timestep), "control_hz": env.control_hz,
                                     "backends": results})  # fmt: skip
        env.close()


if __name__ == "__main__":
    main()
