"""The reset check every mobile task shares: finite observations, no interpenetration, no robot self-contact."""

import numpy as np


def assert_clean_reset(env, seed: int, max_depth: float, object_attr: str) -> None:
    """Reset ``env`` from ``seed``; ``env.<object_attr>.name`` names the episode's object in a failure."""
    obs, _ = env.reset(seed=seed)
    assert all(np.isfinite(v).all() for v in obs.values()), seed
    contacts = env.data.contact[: env.data.ncon]
    depth = max((-float(c.dist) for c in contacts), default=0.0)
    assert depth < max_depth, (seed, getattr(env, object_attr).name, depth)
    robot = env._geom_class == env.seg_classes.index("robot")
    touching = [c for c in contacts if robot[c.geom1] and robot[c.geom2]]
    assert not touching, seed  # no self-contact at the start: resets are stable
