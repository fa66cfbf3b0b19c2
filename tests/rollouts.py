"""One expert episode on a registered env, for the tasks' expert tests."""


def expert_episode(env, expert, seed: int) -> dict:
    """Roll ``expert`` (built on ``env.unwrapped``) out from ``seed`` until the episode ends; the last info."""
    env.reset(seed=seed)
    expert.reset()
    for _ in range(env.unwrapped.task_spec.episode_steps):
        *_, terminated, truncated, info = env.step(expert.act())
        if terminated or truncated:
            break
    return info
