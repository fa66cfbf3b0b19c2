"""Shipping a policy into the package survives SIGKILL: killed at any of its writes (tests/crash_ship.py), the
package's policy folder is the old one or the new one, whole, and shipping again ends as an uninterrupted one."""

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from test_rl import TASK, write_checkpoint
from test_shipped import fine_tuned

from fm_il_apps.shipped import BC_BASE, ship_checkpoint

HARNESS = Path(__file__).with_name("crash_ship.py")
ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}


def run_harness(root: Path, finetuned: Path, kill_at: int) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(HARNESS), str(root), str(finetuned), str(kill_at)], env=ENV,
                          capture_output=True, text=True, timeout=300)  # fmt: skip


def tree(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (hidden leftovers beside it are not in it) by relative path."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def shipping(tmp_path_factory) -> tuple[Path, Path, dict[str, bytes], dict[str, bytes], int]:
    """A root with a BC policy shipped, a fine-tuned checkpoint of it, the two folders' contents (before: the
    BC policy; after: an uninterrupted shipping of the fine-tuned one) and the writes shipping makes."""
    tmp = tmp_path_factory.mktemp("ship")
    root = tmp / "pretrained"
    bc = ship_checkpoint(write_checkpoint(tmp / "bc", "frameminer_ma"), TASK, {"which": "old"}, root=root)
    finetuned = fine_tuned(tmp, bc)
    pristine = tmp / "pristine"
    shutil.copytree(root, pristine, symlinks=True)
    run = run_harness(root, finetuned, 0)
    assert run.returncode == 0, run.stderr[-3000:]
    after = tree(root / TASK)
    shutil.rmtree(root)
    shutil.copytree(pristine, root, symlinks=True)
    return pristine, finetuned, tree(pristine / TASK), after, int(run.stdout.split("WRITES")[-1])


@pytest.mark.parametrize("fraction", [0.2, 0.7, 1.0])  # 1.0: after the exchange, removing the old one
def test_a_kill_while_shipping_leaves_the_old_or_the_new_policy_whole(shipping, tmp_path, fraction):
    pristine, finetuned, before, after, writes = shipping
    assert writes > 10 and before != after
    root = tmp_path / "pretrained"
    shutil.copytree(pristine, root, symlinks=True)
    run = run_harness(root, finetuned, max(1, round(fraction * writes)))
    assert run.returncode == -signal.SIGKILL, run.stderr[-3000:]
    assert tree(root / TASK) in (before, after)
    # shipped again (as the harness ships): as if never interrupted, nothing left beside it
    base = root / TASK / BC_BASE if (root / TASK / BC_BASE).is_dir() else root / TASK
    ship_checkpoint(finetuned, TASK, {"which": "new"}, root=root, bc_base=base)
    assert tree(root / TASK) == after and sorted(p.name for p in root.iterdir()) == [TASK]
