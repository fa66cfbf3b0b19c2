"""Fault injection for the kill tests: count a process's writes and SIGKILL it at the N-th, before that write
runs, so what it was about to write is left as a kill leaves it (a truncated file, a parquet file without its
footer, a temporary file or folder never renamed, a link never switched)."""

import json
import os
import pathlib
import shutil
import signal

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

GENERATION_WRITES = ((json, "dump"), (pq.ParquetWriter, "write_table"), (pq.ParquetWriter, "close"),
                     (pd.DataFrame, "to_parquet"), (os, "replace"), (shutil, "copy2"), (np, "savez"))  # fmt: skip


def checkpoint_writes() -> tuple:
    """What an RL checkpoint writes with: torch, safetensors (LeRobot's save_pretrained), JSON, renames, links."""
    import safetensors.torch
    import torch

    return ((torch, "save"), (safetensors.torch, "save_file"), (safetensors.torch, "save_model"), (json, "dump"),
            (pathlib.Path, "write_text"), (os, "rename"), (os, "replace"), (pathlib.Path, "symlink_to"),
            (shutil, "rmtree"))  # fmt: skip


def install(kill_at: int, targets) -> list[int]:
    """Wrap each ``(owner, name)``; returns the running count (``count[0]``). ``kill_at`` 0 never kills."""
    count = [0]

    def counted(owner, name):
        real = getattr(owner, name)

        def wrapper(*args, **kwargs):
            count[0] += 1
            if count[0] == kill_at:
                os.kill(os.getpid(), signal.SIGKILL)
            return real(*args, **kwargs)

        setattr(owner, name, wrapper)

    for owner, name in targets:
        counted(owner, name)
    return count
