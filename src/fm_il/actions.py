"""Action metadata: which action dimensions drive which part of the robot.

Each env declares ``action_groups`` (e.g. PickObject ``{"arm": [0, 1, 2], "gripper": [3]}``; the mobile
robot base / arm or base / left_arm / right_arm). Datasets store the grouping in the action feature's names
(``"arm.0"``, ``"arm.1"``, ..., ``"gripper.0"``) so that a grouped policy (FM-TG) trained from a dataset
alone recovers it, with no hard-coded indices.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence


def check_action_groups(groups: Mapping[str, Sequence[int]], action_dim: int) -> None:
    """Every action dimension in exactly one group."""
    seen = sorted(i for idx in groups.values() for i in idx)
    if seen != list(range(action_dim)):
        raise ValueError(
            f"action groups {dict(groups)} must cover each of the {action_dim} action dimensions exactly once"
        )


def action_names(groups: Mapping[str, Sequence[int]], action_dim: int) -> list[str]:
    """Per-dimension names ``<group>.<k>``: the dataset's record of the grouping."""
    check_action_groups(groups, action_dim)
    names = [""] * action_dim
    for group, idx in groups.items():
        if "." in group:
            raise ValueError(f"action group name {group!r} must not contain '.'")
        for k, i in enumerate(idx):
            names[i] = f"{group}.{k}"
    return names


def groups_from_action_names(names: Sequence[str]) -> dict[str, list[int]]:
    """Inverse of :func:`action_names` (group order = first appearance)."""
    groups: dict[str, list[int]] = {}
    for i, name in enumerate(names):
        if not isinstance(name, str) or "." not in name:
            raise ValueError(
                f"action name {name!r} (dimension {i}) does not say its group; expected '<group>.<k>' "
                "names as written by `fm-il generate`"
            )
        groups.setdefault(name.split(".", 1)[0], []).append(i)
    return groups
