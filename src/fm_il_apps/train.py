"""``fm-il train``: LeRobot's own training loop (``lerobot-train``, unchanged) fed from memory.

Every argument is ``lerobot-train``'s. The one difference: datasets are opened as
:class:`fm_il.fast_dataset.InMemoryLeRobotDataset` (the same v3 files, the same items, loaded into
tensors once), so the input pipeline delivers >10k samples/s instead of ~150. The checkpoint is written
by LeRobot as usual (``lerobot-eval --policy.path=...`` loads it); with the same seed and arguments it is
the same policy ``lerobot-train`` trains (tested). ``--num_workers`` defaults to 0: in-memory indexing is
faster than shipping batches between processes.
"""

from __future__ import annotations

from pathlib import Path

from fm_il.atomic import building_folder, replace_symlink
from fm_il_apps.lerobot_cli import run_lerobot_main


def whole_checkpoints(lerobot_train) -> None:
    """LeRobot writes a checkpoint in place and then switches ``checkpoints/last`` by unlinking it and linking
    anew: a kill inside leaves a half-written step folder (harmless: ``last`` still names the previous one)
    or no ``last`` at all (nothing to resume from). ``fm-il train`` writes each checkpoint into a hidden
    folder that appears whole in one rename, and switches ``last`` in one rename too (its module-level
    names, the seam ``lerobot_train`` calls them through; ``lerobot-train`` itself stays as LeRobot wrote it)."""
    from lerobot.utils.constants import LAST_CHECKPOINT_LINK

    save = lerobot_train.save_checkpoint

    def save_whole(checkpoint_dir: Path, *args, **kwargs) -> None:
        with building_folder(Path(checkpoint_dir), suffix="tmp", create=False) as building:
            save(building, *args, **kwargs)

    def update_last(checkpoint_dir: Path) -> None:
        replace_symlink(Path(checkpoint_dir).parent / LAST_CHECKPOINT_LINK, Path(checkpoint_dir).name)

    lerobot_train.save_checkpoint, lerobot_train.update_last_checkpoint = save_whole, update_last


def main(argv: list[str]) -> int:
    import lerobot.datasets.factory as dataset_factory
    from lerobot.scripts import lerobot_train

    from fm_il.fast_dataset import InMemoryLeRobotDataset
    from lerobot_policy_fm_il.lerobot_train_hook import exit_after_distributed_training

    # The one seam LeRobot offers: make_dataset / make_train_eval_datasets construct the dataset
    # through this module-level name.
    dataset_factory.LeRobotDataset = InMemoryLeRobotDataset
    whole_checkpoints(lerobot_train)
    exit_after_distributed_training()  # a torch deadlock at a multi-process run's teardown (see there)
    if not any(a.startswith("--num_workers") for a in argv):
        argv = [*argv, "--num_workers=0"]
    return run_lerobot_main("lerobot-train", lerobot_train.main, argv)
