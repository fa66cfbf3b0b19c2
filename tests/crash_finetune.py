"""Fault injection for ``fm-il finetune --algo residual_td3``: a tiny run that SIGKILLs itself at its N-th
checkpoint write (``kill_switch.checkpoint_writes``), with --resume=true if its output dir exists.

    python tests/crash_finetune.py BC_CHECKPOINT OUT N

N = 0 never kills; at the end it prints ``WRITES <count>``.
"""

import os
import sys
from pathlib import Path

import kill_switch

TASK = "PickObject-v0"
TOTAL_ENV_STEPS = 24


def main() -> None:
    bc, out, kill_at = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3])
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from fm_il_apps.rl.finetune import main as finetune_main

    resume = out.exists()  # what a user does after a kill: the same command with --resume=true
    count = kill_switch.install(kill_at, kill_switch.checkpoint_writes())
    finetune_main([f"--policy.path={bc}", f"--env.task={TASK}", "--env.episode_length=8", f"--output_dir={out}",
                   "--td3.num_envs=1", "--td3.learning_starts=4", "--td3.critic_warmup_updates=2",
                   "--td3.batch_size=8", "--td3.updates_per_env_step=1", "--td3.buffer_size=64", "--eval_episodes=1",
                   "--eval_batch_size=1", "--eval_freq=8", "--policy.device=cpu",
                   f"--td3.total_env_steps={TOTAL_ENV_STEPS}", f"--resume={str(resume).lower()}"])  # fmt: skip
    print(f"WRITES {count[0]}")


if __name__ == "__main__":
    main()
