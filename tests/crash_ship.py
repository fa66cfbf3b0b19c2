"""Fault injection for shipping a policy into the package (``fm_il_apps.shipped.ship_checkpoint``): ship a
fine-tuned checkpoint with its BC base over the BC policy shipped in ROOT (or again over itself), SIGKILLed at the N-th write
(copies, renames, the folder exchange, removals, LeRobot's save_pretrained).

    python tests/crash_ship.py ROOT FINETUNED N

N = 0 never kills; at the end it prints ``WRITES <count>``.
"""

import shutil
import sys
from pathlib import Path

import kill_switch

TASK = "PickObject-v0"


def main() -> None:
    root, finetuned, kill_at = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
    import fm_il.atomic
    from fm_il_apps.shipped import BC_BASE, ship_checkpoint

    shipped = root / TASK  # its BC policy, as benchmarks.ship_policies finds it (shipped_bc_policy)
    bc_base = shipped / BC_BASE if (shipped / BC_BASE).is_dir() else shipped
    writes = (*kill_switch.checkpoint_writes(), (shutil, "copy2"), (fm_il.atomic, "exchange_paths"))
    count = kill_switch.install(kill_at, writes)
    ship_checkpoint(finetuned, TASK, {"which": "new"}, root=root, bc_base=bc_base)
    print(f"WRITES {count[0]}")


if __name__ == "__main__":
    main()
