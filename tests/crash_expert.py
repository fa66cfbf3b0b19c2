"""Fault injection for ``fm-il expert train``: a tiny run that SIGKILLs itself at its N-th checkpoint write
(``kill_switch.checkpoint_writes``), with --resume=true if its output dir exists.

    python tests/crash_expert.py OUT N

N = 0 never kills; at the end it prints ``WRITES <count>``.
"""

import os
import sys
from pathlib import Path

import kill_switch

TOTAL_ENV_STEPS = 80


def main() -> None:
    out, kill_at = Path(sys.argv[1]), int(sys.argv[2])
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from fm_il_apps.rl.expert import train_main

    resume = out.exists()  # what a user does after a kill: the same command with --resume=true
    count = kill_switch.install(kill_at, kill_switch.checkpoint_writes())
    train_main(["--task=PickObject-v0", f"--output_dir={out}", "--demos=3", "--bc_epochs=2", "--ppo.num_envs=1",
                f"--ppo.total_env_steps={TOTAL_ENV_STEPS}", "--ppo.rollout_steps=40", "--eval_freq=40",
                "--eval_episodes=1", f"--resume={str(resume).lower()}"])  # fmt: skip
    print(f"WRITES {count[0]}")


if __name__ == "__main__":
    main()
