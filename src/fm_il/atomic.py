"""Writes that a kill (SIGKILL, an OOM kill, a power cut) cannot leave half-done: a file or a link is either
the old one or the new one, never a mix. Used by generation's journal and by every RL checkpoint."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path


def fsync_dir(path: Path) -> None:
    """Make a rename or a new entry in ``path`` durable (POSIX: the directory itself must be synced)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, data: bytes) -> None:
    """``data`` at ``path`` whole or not at all, durable once this returns (temporary name, fsync, rename)."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


def write_json_atomic(path: Path, value) -> None:
    write_atomic(path, (json.dumps(value, indent=1) + "\n").encode())


def replace_symlink(link: Path, target: str) -> None:
    """Point ``link`` at ``target`` (relative to the link's folder) in one rename. A real folder in its place
    (what older fm-il versions wrote) is removed first."""
    tmp = link.with_name(f".{link.name}.tmp")
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    tmp.symlink_to(target)
    if link.is_dir() and not link.is_symlink():
        shutil.rmtree(link)
    os.replace(tmp, link)
    fsync_dir(link.parent)


def publish_folder(building: Path, final: Path) -> None:
    """``building`` (complete) becomes ``final`` in one rename; an older ``final`` (a checkpoint a resumed run
    is writing again, bit for bit) is removed first."""
    if final.exists():
        shutil.rmtree(final)
    os.rename(building, final)
    fsync_dir(final.parent)
