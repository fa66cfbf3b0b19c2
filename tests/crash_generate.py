"""Fault injection for ``fm-il generate``: run a generation that SIGKILLs itself at its N-th write.

    python tests/crash_generate.py ROOT EPISODES CHUNK_SIZE N
    python tests/crash_generate.py merge ROOT N          # fm-il merge-shards --root ROOT --overwrite

Every call that writes to the dataset or the journal (LeRobot's JSON metadata, the parquet writers' tables
and footers, the tasks parquet, the journal's episode files, copies and atomic renames) is counted; the N-th
kills the process with SIGKILL *before* it runs, so the file it was about to write is left as the kill
leaves it (an opened-and-truncated JSON, a parquet file without its footer, a temporary file never renamed).
N = 0 never kills; at the end the script prints ``WRITES <count>``, the number of such calls in a whole run.
"""

import os
import sys
from pathlib import Path

import kill_switch

TASK = "PickObject-v0"
N_POINTS = 64


def main() -> None:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    if sys.argv[1] == "merge":
        root, kill_at = Path(sys.argv[2]), int(sys.argv[3])
        count = kill_switch.install(kill_at, kill_switch.GENERATION_WRITES)
        from fm_il.generate import merge_shards

        merge_shards(root, overwrite=True)
        print(f"WRITES {count[0]}")
        return
    root, episodes, chunk, kill_at = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    count = kill_switch.install(kill_at, kill_switch.GENERATION_WRITES)
    from fm_il.generate import generate_dataset
    from fm_il.journal import journal_dir

    generate_dataset(TASK, root, n_episodes=episodes, chunk_size=chunk, n_points=N_POINTS, expert="scripted",
                     resume=root.exists() or journal_dir(root).exists(), progress=False)  # fmt: skip
    print(f"WRITES {count[0]}")


if __name__ == "__main__":
    main()
