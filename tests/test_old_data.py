"""Data written by older fm-il loads as before: ``tests/data/pick_object_written_by_09687c3`` is a one-episode
PickObject dataset (64 points) that fm-il wrote at commit 09687c3, before the src/ layout and the layer split
(``fm_il_data_gen.generate``). LeRobot's loader and fm-il's in-memory one read it alike, and today's policy
trains on it. (The shipped checkpoints and RL experts, all written before that commit too, are loaded by
tests/test_shipped.py and tests/test_rl_expert.py.)"""

from pathlib import Path

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.feature_utils import dataset_to_policy_features

from fm_il.fast_dataset import InMemoryLeRobotDataset
from fm_il.frames import pose_key
from fm_il.tasks import task_spec
from lerobot_policy_fm_il import POLICIES

ROOT = Path(__file__).parent / "data" / "pick_object_written_by_09687c3"
REPO = "fm_il/PickObject-v0"


def test_an_old_dataset_loads_alike_in_both_loaders_and_trains_todays_policy():
    spec = task_spec("PickObject-v0")
    ref, fast = LeRobotDataset(REPO, root=ROOT), InMemoryLeRobotDataset(REPO, root=ROOT)
    assert len(ref) == len(fast) == ref.meta.total_frames > 0 and ref.meta.total_episodes == 1
    features = ref.meta.features
    assert tuple(features["observation.point_cloud"]["shape"]) == (64, spec.point_channels)
    assert features["action"]["names"] == spec.action_names
    assert all(pose_key(f) in features for f in spec.frames)
    for i in (0, len(ref) // 2, len(ref) - 1):
        a, b = ref[i], fast[i]
        for key, value in a.items():
            if isinstance(value, torch.Tensor):
                torch.testing.assert_close(b[key], value, rtol=0, atol=0)

    config_cls, policy_cls, make_processors = POLICIES["frameminer_ma"]
    policy_features = dataset_to_policy_features(features)
    cfg = config_cls(device="cpu", frames=["base", "ee"], chunk_size=1, n_action_steps=1,
                     input_features={k: f for k, f in policy_features.items() if k != "action"},
                     output_features={"action": policy_features["action"]})  # fmt: skip
    policy = policy_cls(cfg)
    pre, _ = make_processors(cfg, dataset_stats=ref.meta.stats)
    batch = torch.utils.data.default_collate([fast[i] for i in range(4)])
    loss, _ = policy.forward(pre(batch))
    loss.backward()
    assert torch.isfinite(loss) and all(p.grad is not None for p in policy.parameters() if p.requires_grad)
