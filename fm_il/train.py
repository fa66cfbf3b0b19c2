"""``fm-il train``: LeRobot's own training loop (``lerobot-train``, unchanged) fed from memory.

Every argument is ``lerobot-train``'s. The one difference: datasets are opened as
:class:`fm_il.fast_dataset.InMemoryLeRobotDataset` (the same v3 files, the same items, loaded into
tensors once), so the input pipeline delivers >10k samples/s instead of ~150. The checkpoint is written
by LeRobot as usual (``lerobot-eval --policy.path=...`` loads it); with the same seed and arguments it is
the same policy ``lerobot-train`` trains (tested). ``--num_workers`` defaults to 0: in-memory indexing is
faster than shipping batches between processes.
"""

from __future__ import annotations

from fm_il.lerobot_cli import run_lerobot_main


def main(argv: list[str]) -> int:
    import lerobot.datasets.factory as dataset_factory
    from lerobot.scripts import lerobot_train

    from fm_il.fast_dataset import InMemoryLeRobotDataset

    # The one seam LeRobot offers: make_dataset / make_train_eval_datasets construct the dataset
    # through this module-level name.
    dataset_factory.LeRobotDataset = InMemoryLeRobotDataset
    if not any(a.startswith("--num_workers") for a in argv):
        argv = [*argv, "--num_workers=0"]
    return run_lerobot_main("lerobot-train", lerobot_train.main, argv)
