"""Single-frame PointNet compute speed and LeRobotDataset read speed.

    .venv/bin/python -m benchmarks.bench_policy --dataset outputs/datasets/pick_object_100

Training: forward + backward + Adam step on batches of 32 clouds of 1200 points (the preprocessed
batch is built once, so this is the policy's own cost). Inference: preprocessor + select_action +
postprocessor at batch 1, ms per step. Medians over repeats. Writes benchmarks/results/policy_fm_pointnet.json.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from benchmarks.common import write_result
from lerobot_policy_fm_il import FMPointNetConfig, FMPointNetPolicy, make_fm_pointnet_pre_post_processors

N_POINTS, N_CH, STATE = 1200, 9, 21


def _features():
    feats = {
        "observation.point_cloud": PolicyFeature(FeatureType.STATE, (N_POINTS, N_CH)),
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE,)),
        "observation.goal_pos": PolicyFeature(FeatureType.STATE, (3,)),
        "observation.pose.ee": PolicyFeature(FeatureType.STATE, (7,)),
    }
    return feats, {"action": PolicyFeature(FeatureType.ACTION, (4,))}


def _batch(b: int) -> dict:
    quat = torch.nn.functional.normalize(torch.randn(b, 4), dim=1)
    return {
        "observation.point_cloud": torch.randn(b, N_POINTS, N_CH),
        "observation.state": torch.randn(b, STATE),
        "observation.goal_pos": torch.randn(b, 3),
        "observation.pose.ee": torch.cat([torch.randn(b, 3), quat], 1),
        "action": torch.rand(b, 4) * 2 - 1,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--iters", type=int, default=30)
    p.add_argument("--dataset", default="outputs/datasets/pick_object_100")
    args = p.parse_args()
    torch.manual_seed(0)
    feats, act = _features()
    cfg = FMPointNetConfig(frame="ee", device="cpu", input_features=feats, output_features=act)
    policy = FMPointNetPolicy(cfg)
    stats = {"observation.state": {"mean": torch.zeros(STATE), "std": torch.ones(STATE)},
             "action": {"min": -torch.ones(4), "max": torch.ones(4)}}  # fmt: skip
    pre, post = make_fm_pointnet_pre_post_processors(cfg, dataset_stats=stats)
    opt = torch.optim.Adam(policy.parameters(), lr=3e-4)

    batch = pre(_batch(args.batch_size))
    times = []
    for i in range(args.iters + 3):
        t0 = time.perf_counter()
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i >= 3:
            times.append(time.perf_counter() - t0)
    train_sps = args.batch_size / statistics.median(times)

    policy.eval()
    obs = _batch(1)
    obs.pop("action")
    times = []
    for i in range(100 + 5):
        t0 = time.perf_counter()
        post(policy.select_action(pre(dict(obs))))
        if i >= 5:
            times.append(time.perf_counter() - t0)
    infer_ms = 1000 * statistics.median(times)

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("fm_il/PickObject-v0", root=args.dataset)
    idx = torch.randperm(len(ds))[:300].tolist()
    t0 = time.perf_counter()
    for i in idx:
        ds[i]
    read_sps = len(idx) / (time.perf_counter() - t0)

    write_result("policy_fm_pointnet", {
        "n_points": N_POINTS, "channels": N_CH, "batch_size": args.batch_size, "threads": torch.get_num_threads(),
        "train_samples_per_second_median": train_sps, "inference_ms_per_step_batch1_median": infer_ms,
        "lerobot_dataset_random_access_samples_per_second": read_sps,
    })  # fmt: skip


if __name__ == "__main__":
    main()
