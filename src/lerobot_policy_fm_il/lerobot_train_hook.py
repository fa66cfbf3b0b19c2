"""What the plugin adds to a ``lerobot-train`` process (LeRobot imports the plugin first): one last line
naming a damaged dataset file, which LeRobot's own error does not."""

from __future__ import annotations

import sys
from pathlib import Path


def name_damaged_dataset_in_lerobot_train() -> None:
    """In a ``lerobot-train`` process (LeRobot's top level, which imports fm-il's plugin first): when it ends
    in an exception and a parquet file under ``--dataset.root`` cannot be opened, one more line, the last,
    names the file and what to do. LeRobot's loader ends in ``datasets``' DatasetGenerationError, which names
    none. ``fm-il train`` raises the same message itself (``fm_il.fast_dataset``)."""
    if Path(sys.argv[0]).name not in ("lerobot-train", "lerobot_train.py"):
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
