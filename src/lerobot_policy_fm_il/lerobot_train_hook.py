"""What the plugin adds to a ``lerobot-train`` process (LeRobot imports the plugin first): one last line
naming a damaged dataset file, which LeRobot's own error does not, and a multi-process run that cannot hang
at its exit."""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path

_EXITS_AFTER_END_TRAINING = "_fm_il_exits_after_end_training"


def _is_lerobot_train() -> bool:
    return Path(sys.argv[0]).name in ("lerobot-train", "lerobot_train.py")


def exit_after_distributed_training() -> None:
    """Each process of a multi-process run leaves right after ``Accelerator.end_training()`` (the last call of
    LeRobot's ``train()``), with status 0 and its streams flushed, instead of tearing ``train()``'s locals down.

    Why: with gloo (CPU processes) that teardown can deadlock in torch 2.11 (seen 3 times in CI, 2 runs in 11
    here under load; gdb stacks in benchmarks/NOTEBOOK.md, session 42). Dropping the DDP-wrapped policy
    destroys its reducer's ProcessGroupGloo, whose destructor takes the work mutex while the main thread holds
    the GIL; meanwhile a gloo worker thread that holds that mutex is freeing the last barrier's work, whose
    tensors have Python objects, and waits for the GIL. By then every checkpoint is written and every rank
    has passed LeRobot's final barrier, so nothing is lost by not freeing memory the OS reclaims anyway. One
    process (``num_processes == 1``) returns as usual."""
    from accelerate import Accelerator

    end_training = Accelerator.end_training
    if getattr(end_training, _EXITS_AFTER_END_TRAINING, False):
        return

    def end_training_then_exit(self: Accelerator) -> None:
        end_training(self)
        if self.num_processes > 1:
            logging.shutdown()
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(0)

    setattr(end_training_then_exit, _EXITS_AFTER_END_TRAINING, True)
    Accelerator.end_training = end_training_then_exit


def exit_after_distributed_lerobot_train() -> None:
    """:func:`exit_after_distributed_training` in a ``lerobot-train`` process (``fm-il train`` calls it itself)."""
    if _is_lerobot_train():
        exit_after_distributed_training()


def name_damaged_dataset_in_lerobot_train() -> None:
    """In a ``lerobot-train`` process (LeRobot's top level, which imports fm-il's plugin first): when it ends
    in an exception and a parquet file under ``--dataset.root`` cannot be opened, one more line, the last,
    names the file and what to do. LeRobot's loader ends in ``datasets``' DatasetGenerationError, which names
    none. ``fm-il train`` raises the same message itself (``fm_il.fast_dataset``)."""
    if not _is_lerobot_train():
        return
    previous = sys.excepthook

    def hook(kind, exc, tb) -> None:
        previous(kind, exc, tb)
        root = next((a.split("=", 1)[1] for a in sys.argv[1:] if a.startswith("--dataset.root=")), None)
        from fm_il.fast_dataset import damaged_dataset_message

        message = damaged_dataset_message(root, exc)
        if message is not None:
            print(f"lerobot-train: error: {message}", file=sys.stderr)

    sys.excepthook = hook
