"""Writes that a kill (SIGKILL, an OOM kill, a power cut) cannot leave half-done: a file or a link is either
the old one or the new one, never a mix. Used by generation's journal and by every RL checkpoint."""

from __future__ import annotations

import ctypes
import errno
import json
import os
import shutil
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

_AT_FDCWD, _RENAME_EXCHANGE = -100, 2  # <fcntl.h>, <linux/fs.h>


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


def exchange_paths(a: Path, b: Path) -> bool:
    """Swap two existing paths in one step (Linux ``renameat2(RENAME_EXCHANGE)``); False where the system or
    the filesystem has no such call. The standard library has none: ``os.replace`` cannot replace a folder
    that holds files, so replacing one takes two renames, and a kill between them leaves neither in place."""
    if sys.platform != "linux":
        return False
    renameat2 = getattr(ctypes.CDLL(None, use_errno=True), "renameat2", None)
    if renameat2 is None:  # glibc < 2.28
        return False
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.ENOSYS, errno.EINVAL):  # the kernel or this filesystem cannot exchange
        return False
    raise OSError(code, os.strerror(code), str(b))


def publish_folder(building: Path, final: Path) -> None:
    """``building`` (complete) becomes ``final``: a kill at any moment leaves ``final`` either the old folder
    or the new one, whole (on Linux: one exchange; the old one, then under ``building``'s name, is removed
    after it, and a caller clears a leftover ``building`` before it builds again). Elsewhere the old folder
    is renamed aside first, and a kill between the two renames leaves it there, beside a missing ``final``."""
    if final.exists() and exchange_paths(building, final):
        fsync_dir(final.parent)
        shutil.rmtree(building)
        return
    if final.exists():
        aside = final.with_name(f".{final.name}.old")
        shutil.rmtree(aside, ignore_errors=True)
        os.rename(final, aside)
        os.rename(building, final)
        fsync_dir(final.parent)
        shutil.rmtree(aside)
        return
    os.rename(building, final)
    fsync_dir(final.parent)


@contextmanager
def building_folder(final: Path, suffix: str = "building", create: bool = True) -> Iterator[Path]:
    """A hidden folder beside ``final`` (``.<name>.<suffix>``, a leftover of a killed build cleared first, made
    unless ``create`` is False, for writers that make it themselves) to build ``final`` in; on leaving the block
    it becomes ``final`` (:func:`publish_folder`). An exception leaves ``final`` as it was."""
    building = final.with_name(f".{final.name}.{suffix}")
    shutil.rmtree(building, ignore_errors=True)
    if create:
        building.mkdir(parents=True)
    yield building
    publish_folder(building, final)
