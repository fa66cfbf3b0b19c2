"""A task of the tests' own, declared in this one module as a user would declare theirs: TouchObject-v0,
the Jaco's tool centre point onto the object (PickObject's scene), with its spec, object split and expert.
Importing it registers it (``tests/test_new_task.py``)."""

import dataclasses

import numpy as np

from fm_il.envs.pick_object import PICK_OBJECT, PickObjectEnv
from fm_il.experts.pick_object import PickObjectExpert
from fm_il.tasks import register_task

NAME = "TouchObject-v0"
TOUCH_RADIUS, NEAR_RADIUS = 0.05, 0.1
SPEC = dataclasses.replace(
    PICK_OBJECT,
    name=NAME,
    expert="touch_task:TouchExpert",
    description="Touch the object with the tool.",
    stages=("near", "touch"),
    objects=(3, 2),  # its own split of the procedural objects: three training objects, two held out
    episode_steps=40,
    hold_steps=2,
)


@register_task(SPEC)
class TouchObjectEnv(PickObjectEnv):
    """PickObject's scene; success: the tool centre point within TOUCH_RADIUS of the object's centre."""

    def evaluate(self) -> dict:
        d = float(np.linalg.norm(self.tcp_pos - self.object_pos))
        return {"success_now": d < TOUCH_RADIUS, "stages": {"near": d < NEAR_RADIUS}, "tcp_to_object": d}

    def compute_reward(self, evaluation: dict, success: bool) -> float:
        return 1.0 if success else float(1.0 - np.tanh(5.0 * evaluation["tcp_to_object"]))


class TouchExpert(PickObjectExpert):
    """PickObject's expert up to its grasp point, the hand open: above the object, then down onto it."""

    def act(self) -> np.ndarray:
        if self.phase not in ("approach", "descend"):
            self.phase = "descend"
        action = super().act()
        action[-1] = -1.0  # open
        return action
