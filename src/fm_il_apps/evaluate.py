"""``fm-il eval``: LeRobot's evaluation (``lerobot-eval``, unchanged) plus where each episode stopped.

Every argument is ``lerobot-eval``'s, and ``eval_info.json``, the videos and the success rate are
exactly what ``lerobot-eval`` writes. The one addition: after each batched rollout the sub-envs are
asked for their ``episode_stages()`` (the first step at which each of the task's stages, e.g. reach /
grasp / lift / at_goal / hold, was reached; the sub-envs are frozen at their episode's end, see
``FrameMiningEnvConfig.create_envs``), and ``eval_info.json`` gets an ``fm_il_stages`` block: per
episode (seed, success, stages) and a breakdown of the failed episodes by the first stage they missed
(``succeeded`` for those that reached the last stage, the success). That tells a grasp failure from a
drop or a wobbly hold, which a success rate cannot.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

from fm_il.errors import ConfigError
from fm_il_apps.lerobot_cli import run_lerobot_main

SUCCEEDED = "succeeded"


def first_missed_stage(stages: dict[str, int | None]) -> str:
    """The first stage (in the task's order) that a failed episode never reached, or ``SUCCEEDED`` when the
    last stage (the success) was reached: a policy may succeed without ever passing an earlier stage's test
    (the drawer's target-frame policies do, in a few episodes), and such an episode did not fail there."""
    names = list(stages)
    if names and stages[names[-1]] is not None:
        return SUCCEEDED
    return next((name for name, step in stages.items() if step is None), SUCCEEDED)


def stage_breakdown(episodes: list[dict[str, Any]], stage_names: list[str]) -> dict[str, Any]:
    """Counts and fractions of episodes by the first stage they missed, in stage order."""
    counts = Counter(first_missed_stage(e["stages"]) for e in episodes)
    order = [*stage_names, SUCCEEDED]
    n = max(len(episodes), 1)
    return {
        "n_episodes": len(episodes),
        "first_missed_stage": {s: counts.get(s, 0) for s in order},
        "fraction": {s: counts.get(s, 0) / n for s in order},
        # Episodes that reached each stage at all.
        "reached": {s: sum(e["stages"][s] is not None for e in episodes) for s in stage_names},
    }


def with_stage_records(eval_policy_all, rollout_module):
    """Wrap LeRobot's ``eval_policy_all`` so that every ``rollout`` inside it also records the sub-envs'
    ``episode_stages()``, and the returned info carries the ``fm_il_stages`` block."""

    def wrapped(envs, policy, *args, n_episodes: int, **kwargs):
        records: list[tuple[int | None, dict]] = []
        original_rollout = rollout_module.rollout

        def rollout(env, *r_args, seeds=None, **r_kwargs):
            data = original_rollout(env, *r_args, seeds=seeds, **r_kwargs)
            stages = env.call("episode_stages")
            records.extend(zip(seeds or [None] * env.num_envs, stages, strict=True))
            return data

        rollout_module.rollout = rollout
        try:
            info = eval_policy_all(envs, policy, *args, n_episodes=n_episodes, **kwargs)
        finally:
            rollout_module.rollout = original_rollout
        successes = [bool(x) for task in info.get("per_task", []) for x in task["metrics"]["successes"]]
        # eval_policy keeps the first n_episodes of each task's rollouts, in order (fm-il: one task).
        episodes = [
            {"seed": seed, "success": success, "stages": dict(stages)}
            for (seed, stages), success in zip(records[: len(successes)], successes, strict=True)
        ]
        names = list(records[0][1]) if records else []
        info["fm_il_stages"] = {"stages": names, "per_episode": episodes,
                                "breakdown": stage_breakdown(episodes, names)}  # fmt: skip
        return info

    return wrapped


def with_task_defaults(argv: list[str]) -> list[str]:
    """``--task T`` (fm-il's one flag here) stands for ``--env.type=frame_mining --env.task=T`` and, unless
    a policy is given, ``--policy.path=<the policy shipped for T>`` (``fm_il_apps.shipped``)."""
    args, task, i = [], None, 0
    while i < len(argv):
        if argv[i] == "--task" and i + 1 < len(argv):
            task, i = argv[i + 1], i + 2
            continue
        if argv[i].startswith("--task="):
            task = argv[i].split("=", 1)[1]
        else:
            args.append(argv[i])
        i += 1
    if task is None:
        return args

    def given(prefix: str) -> bool:
        return any(a.startswith(prefix) for a in args)

    extra = [] if given("--env.type") else ["--env.type=frame_mining"]
    extra += [] if given("--env.task") else [f"--env.task={task}"]
    if not given("--policy.path") and not given("--policy.type"):
        from fm_il_apps.shipped import shipped_policy

        extra.append(f"--policy.path={shipped_policy(task)}")
    return [*extra, *args]


COUNT_FLAGS = ("--eval.n_episodes", "--eval.batch_size")


def check_counts(argv: list[str]) -> None:
    """Zero or negative episode counts are an error (LeRobot would say only "`n_envs` must be at least 1",
    after loading the policy)."""
    for i, arg in enumerate(argv):
        flag, eq, value = arg.partition("=")
        if flag in COUNT_FLAGS:
            if not eq:  # the flag and its value as two arguments, as argparse also takes them
                value = argv[i + 1] if i + 1 < len(argv) else ""
            try:
                ok = int(value) >= 1
            except ValueError:
                ok = False
            if not ok:
                raise ConfigError(f"{flag} must be a whole number >= 1, got {value!r}")


def main(argv: list[str]) -> int:
    from lerobot.scripts import lerobot_eval

    argv = with_task_defaults(argv)
    check_counts(argv)

    # The seam: eval_main calls these module-level names. Nothing else of lerobot-eval changes.
    lerobot_eval.eval_policy_all = with_stage_records(lerobot_eval.eval_policy_all, lerobot_eval)
    return run_lerobot_main("lerobot-eval", lerobot_eval.main, argv)
