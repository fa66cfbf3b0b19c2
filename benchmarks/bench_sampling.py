"""How the RGB-D path cuts the fused depth points to the policy's budget: speed and quality per sampler.

    .venv/bin/python -m benchmarks.bench_sampling --tasks PickObject-v0 OpenCabinetDrawer-v0 MoveBucket-v0

Per task, on ``--states`` scenes (the scripted expert's episode from a reset, stopped at an even spread of
its steps: approaching, at the object, manipulating), the cameras' fused points (the
depth cloud, which equals the simulator's rays point for point, ``tests/test_rgbd.py``) are sampled to the
budget by each of ``fm_il_depth_to_cloud``'s samplers (``random``, ``voxel``, ``fps``: fpsample's bucket FPS)
and by a plain numpy farthest-point sampler (the reference fpsample has to beat to be worth a dependency).
Speed: median ms per cloud. Quality: how far the cloud's points lie from the nearest sampled point (mean and
95th percentile, mm: lower covers the scene better) and each segmentation class's share of the sample, beside
the simulator's class-balanced sampler, which uses the segmentation the RGB-D path does not have. Writes
benchmarks/results/sampling.json.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from benchmarks.common import write_result
from fm_il.envs import make_env
from fm_il.pointcloud import N_POINTS, sample_point_cloud
from lerobot_policy_fm_il.common.depth_to_cloud import SAMPLINGS, DepthToCloudProcessorStep


def numpy_fps(xyz: np.ndarray, n: int, start: int) -> np.ndarray:
    """Textbook farthest-point sampling in numpy: O(M n), one vectorised distance update per sample."""
    picked = np.empty(n, dtype=np.int64)
    picked[0] = start
    dist = np.linalg.norm(xyz - xyz[start], axis=1)
    for i in range(1, n):
        picked[i] = int(dist.argmax())
        dist = np.minimum(dist, np.linalg.norm(xyz - xyz[picked[i]], axis=1))
    return picked


def coverage_mm(xyz: np.ndarray, sample: np.ndarray) -> tuple[float, float]:
    """Each cloud point's distance to the nearest sampled point: mean and 95th percentile, in mm."""
    ref = torch.from_numpy(sample).double()
    chunks = torch.from_numpy(xyz).double().split(8192)  # a chunk's distances at a time (memory)
    d = torch.cat([torch.cdist(c, ref).min(1).values for c in chunks]).numpy()
    return float(d.mean() * 1000), float(np.percentile(d, 95) * 1000)


def scenes(task: str, states: int, scale: int) -> list[tuple[np.ndarray, np.ndarray, tuple[str, ...]]]:
    """``(features, class ids, class names)`` of the fused cloud of ``states`` scenes, one per episode (seed
    s) at step ``(s + 0.5) / states`` of the task's episode length (no fovea rays: a real camera has none,
    and the RGB-D camera casts the plain grid), the cameras at ``scale`` times the task's resolution."""
    from fm_il.experts import make_expert
    from fm_il.tasks import task_spec

    h, w = task_spec(task).load_env_class().camera_resolution
    env = make_env(task, render_mode=None, camera_height=h * scale, camera_width=w * scale)
    raw, out = env.unwrapped, []
    try:
        for s in range(states):
            env.reset(seed=s)
            expert = make_expert(task, "scripted", raw)
            expert.reset()
            for _ in range(int((s + 0.5) / states * raw.task_spec.episode_steps)):
                _, _, terminated, truncated, _ = env.step(expert.act())
                if terminated or truncated:
                    break
            fovea, raw.fovea_class = raw.fovea_class, None
            feats, classes = raw.fused_point_cloud()
            raw.fovea_class = fovea
            out.append((feats, classes, raw.seg_classes))
    finally:
        env.close()
    return out


def measure(task: str, states: int, n_points: int, repeats: int, scale: int) -> dict:
    clouds = scenes(task, states, scale)
    names = clouds[0][2]
    samplers = {name: DepthToCloudProcessorStep(cameras={"c": {"intrinsics": [1, 1, 0, 0, 1, 1]}}, n_points=n_points,
                                                sampling=name)._sample for name in SAMPLINGS}  # fmt: skip
    pad = samplers["random"]  # below the budget every sampler keeps all points and repeats some
    samplers["fps_numpy"] = lambda xyz: (
        torch.from_numpy(numpy_fps(xyz.numpy(), n_points, 0)) if len(xyz) > n_points else pad(xyz)
    )
    rng = np.random.default_rng(0)
    # the simulator's class-balanced sampler, the reference for class shares (it needs the segmentation)
    samplers["class_balanced_sim"] = None
    rows = {}
    for name, sample in samplers.items():
        ms, mean_mm, p95_mm, shares = [], [], [], []
        for feats, classes, _ in clouds:
            xyz = torch.from_numpy(np.ascontiguousarray(feats[:, :3], dtype=np.float32))
            for _ in range(repeats):
                t0 = time.perf_counter()
                if sample is None:
                    picked = sample_point_cloud(np.c_[feats[:, :3], classes], classes, n_points, rng)
                    pts, cls = picked[:, :3], picked[:, 3].astype(np.int64)
                else:
                    idx = sample(xyz).numpy()
                    pts, cls = feats[idx, :3], classes[idx]
                ms.append((time.perf_counter() - t0) * 1000)
            m, p = coverage_mm(feats[:, :3].astype(np.float64), pts.astype(np.float64))
            mean_mm.append(m)
            p95_mm.append(p)
            shares.append([float(np.mean(cls == k)) for k in range(len(names))])
        rows[name] = {
            "ms_per_cloud_median": statistics.median(ms),
            "coverage_mean_mm": float(np.mean(mean_mm)),
            "coverage_p95_mm": float(np.mean(p95_mm)),
            "class_share": dict(zip(names, np.mean(shares, axis=0).round(4).tolist(), strict=True)),
        }
    fused = [len(c[0]) for c in clouds]
    return {"n_points": n_points, "states": states, "scale": scale, "fused_points": fused, "samplers": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", nargs="+", default=["PickObject-v0", "OpenCabinetDrawer-v0", "MoveBucket-v0"])
    ap.add_argument("--states", type=int, default=10)
    ap.add_argument("--n-points", type=int, default=N_POINTS)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scales", type=int, nargs="+", default=[1, 4],
                    help="camera resolution / the task's: 1 as the tasks render, 4 about a RealSense's pixel count")  # fmt: skip
    ap.add_argument("--out", default="sampling")
    args = ap.parse_args()
    torch.set_num_threads(1)  # one sample at a time, as a preprocessor in a control loop runs it
    results = {}
    for task in args.tasks:
        for scale in args.scales:
            key = f"{task} x{scale}"
            results[key] = measure(task, args.states, args.n_points, args.repeats, scale)
            for name, row in results[key]["samplers"].items():
                print(f"{key:25s} {name:20s} {row['ms_per_cloud_median']:8.2f} ms  coverage {row['coverage_mean_mm']:.1f} / "
                      f"{row['coverage_p95_mm']:.1f} mm  {row['class_share']}")  # fmt: skip
    write_result(args.out, {"tasks": results, "args": vars(args)})


if __name__ == "__main__":
    main()
