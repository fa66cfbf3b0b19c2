"""The RGB-D path against the point-cloud path: what a user gives up by training from depth images and joints
instead of the simulator's segmented cloud and ground-truth frame poses (issue 48).

    .venv/bin/python -m benchmarks.bench_rgbd [--ablations rgbd no_segmentation rgbd_estimated_target] \
        [--tasks PickObject-v0 OpenCabinetDrawer-v0] [--seeds 1000 1001 1002] [--deadline HH:MM]

Each row changes one thing against the BC table's run of the same variant and seed (same recipe, demos expert,
seeds and 50 held-out evaluation episodes; the point-cloud rows are the BC tables', ``bc_<task>.json``):
``rgbd`` trains on ``fm-il generate --observation rgbd`` demos (the same episodes, recorded as RGB and depth
images and joints; the policy's preprocessor builds the cloud and the frames, ``lerobot-train`` on
LeRobotDataset) and evaluates on the env's RGB-D observation; ``no_segmentation`` trains on the point-cloud
demos without the segmentation channels (what losing segmentation alone costs); ``rgbd_estimated_target`` is
FM-MA + target from RGB-D, its target frame estimated from the points (``fm_il_estimated_target``), beside the
table's FM-MA + true target. The same queue as ``benchmarks.bench_ablations`` (resumable: ``--deadline`` stops
training and the same command continues it); results in benchmarks/results/rgbd.json. The preprocessing cost
per sample of each path is ``benchmarks.bench_sampling``'s and ``python -m benchmarks.bench_rgbd --preprocess``'s.
"""

from __future__ import annotations

import statistics
import sys
import time

from benchmarks import bench_ablations
from benchmarks.bench_ablations import Ablation
from benchmarks.common import write_result

NAME = "rgbd"
RGBD = {"observation": "rgbd"}
ROWS: dict[str, Ablation] = {
    "rgbd": Ablation(
        "trained and evaluated from RGB-D images and joints (the cloud and frames built by the preprocessor)",
        {"PickObject-v0": ("ee", "fm_ma"), "OpenCabinetDrawer-v0": ("ee", "fm_ma")},
        observation=RGBD,
        fast_data=False,
    ),
    "no_segmentation": Ablation(
        "the point-cloud path without the segmentation channels",
        {"PickObject-v0": ("ee", "fm_ma"), "OpenCabinetDrawer-v0": ("ee", "fm_ma")},
        train_flags=("--policy.segmentation=false",),
    ),
    "rgbd_estimated_target": Ablation(
        "FM-MA + target from RGB-D, the target frame estimated from the points",
        {"OpenCabinetDrawer-v0": ("fm_ma_target",), "MoveBucket-v0": ("fm_ma_target",)},
        observation=RGBD,
        fast_data=False,
    ),
}


def preprocess_cost(tasks: list[str], samples: int = 30) -> dict:
    """Median ms per sample of FM-MA's preprocessor (base + hands; also with the estimated target where the task
    has a rule for it) on each path: LeRobotDataset items of a one-episode dataset of each kind through
    ``make_pre_post_processors`` (the RGB-D path's kinematics, depth-to-cloud and estimated-target steps
    included), one sample at a time as a control loop runs it (a batch of one, as ``lerobot-eval``'s env and
    LeRobot's DataLoader hand it over)."""
    import tempfile
    from pathlib import Path

    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from torch.utils.data import default_collate

    from benchmarks.bench_bc import variant_frames
    from fm_il.generate import generate_dataset
    from fm_il.tasks import TASKS
    from lerobot_policy_fm_il.frameminer_ma.configuration_frameminer_ma import FrameMinerMAConfig

    torch.set_num_threads(1)
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for task in tasks:
            # the estimated target's cost (its robot-alone ray cast) where the task has a rule for it
            fm_ma = variant_frames("fm_ma", task)
            rows = [("point_cloud", "point_cloud", fm_ma), ("rgbd", "rgbd", fm_ma)]
            if TASKS[task].target_estimate is not None:
                rows.append(("rgbd_estimated_target", "rgbd", variant_frames("fm_ma_target", task)))
            for label, kind, frames in rows:
                root = Path(tmp) / f"{task}_{kind}"
                if not root.exists():
                    generate_dataset(task, root, n_episodes=1, seed=0, progress=False, observation=kind)
                ds = LeRobotDataset(f"fm_il/{task}", root=root)
                cfg = FrameMinerMAConfig(device="cpu", frames=frames)
                make_policy(cfg, ds_meta=ds.meta)
                pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
                ms = []
                for t in range(min(samples, ds.num_frames)):
                    item = default_collate([ds[t]])
                    t0 = time.perf_counter()
                    pre(item)
                    ms.append((time.perf_counter() - t0) * 1000)
                out.setdefault(task, {})[label] = {
                    "ms_per_sample_median": statistics.median(ms[1:]),
                    "samples": len(ms) - 1,
                }
    return out


def main() -> None:
    if "--preprocess" in sys.argv:
        tasks = [a for a in sys.argv[1:] if not a.startswith("--")] or [
            "PickObject-v0",
            "OpenCabinetDrawer-v0",
            "MoveBucket-v0",
        ]
        write_result("rgbd_preprocess", {"tasks": preprocess_cost(tasks)})
        return
    bench_ablations.main(ROWS, NAME, __doc__)


if __name__ == "__main__":
    main()
