"""Features, stats and random batches for the policy tests (a 21-dim state, 4-dim action, 64-point cloud)."""

import torch
from lerobot.configs.types import FeatureType, PolicyFeature

FRAMES = ["world", "base", "ee", "target"]
FEATURES = {
    "observation.point_cloud": PolicyFeature(FeatureType.STATE, (64, 9)),
    "observation.state": PolicyFeature(FeatureType.STATE, (21,)),
    "observation.goal_pos": PolicyFeature(FeatureType.STATE, (3,)),
    **{f"observation.pose.{f}": PolicyFeature(FeatureType.STATE, (7,)) for f in FRAMES},
}
ACTION = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
STATS = {
    "observation.state": {"mean": torch.zeros(21), "std": torch.ones(21)},
    "action": {"min": -torch.ones(4), "max": torch.ones(4)},
}


def make_batch(b: int = 3, n: int = 64, seed: int = 0) -> dict[str, torch.Tensor]:
    """A raw (pre-processor) batch: the world frame's pose is the identity, the others are random."""
    g = torch.Generator().manual_seed(seed)
    batch = {
        "observation.point_cloud": torch.randn(b, n, 9, generator=g) * 0.3,
        "observation.state": torch.randn(b, 21, generator=g),
        "observation.goal_pos": torch.randn(b, 3, generator=g),
        "action": torch.rand(b, 4, generator=g) * 2 - 1,
    }
    for f in FRAMES:
        if f == "world":
            batch[f"observation.pose.{f}"] = torch.tensor([[0, 0, 0, 1.0, 0, 0, 0]]).repeat(b, 1)
            continue
        quat = torch.nn.functional.normalize(torch.randn(b, 4, generator=g), dim=1)
        batch[f"observation.pose.{f}"] = torch.cat([torch.rand(b, 3, generator=g), quat], 1)
    return batch
