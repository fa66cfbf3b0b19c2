"""Fault injection for ``fm-il train``: a tiny BC run that SIGKILLs itself at its N-th checkpoint write
(``kill_switch.checkpoint_writes``); resumes from ``checkpoints/last`` if the output dir has one.

    python tests/crash_train.py DATASET OUT N

N = 0 never kills; at the end it prints ``WRITES <count>``.
"""

import os
import sys
from pathlib import Path

import kill_switch

STEPS, SAVE_FREQ = 6, 2


def main() -> None:
    dataset, out, kill_at = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3])
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from fm_il_apps.train import main as train_main

    last = out / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    if last.exists():
        argv = [f"--config_path={last}", "--resume=true"]
    else:
        argv = ["--policy.type=frameminer_ma", "--policy.frames=[base,ee]", "--dataset.repo_id=fm_il/PickObject-v0",
                f"--dataset.root={dataset}", "--policy.device=cpu", "--policy.push_to_hub=false", f"--steps={STEPS}",
                "--batch_size=4", f"--save_freq={SAVE_FREQ}", "--log_freq=1", "--wandb.enable=false", "--seed=7",
                f"--output_dir={out}"]  # fmt: skip
    count = kill_switch.install(kill_at, kill_switch.checkpoint_writes())
    train_main(argv)
    print(f"WRITES {count[0]}")


if __name__ == "__main__":
    main()
