"""A scripted PickObject expert that reads privileged simulator state.

Phases: move above the object, descend, close the hand, lift to the goal, hold. Each phase is a
proportional controller on the tool position; the expert never sees the point cloud.
"""

from __future__ import annotations

import numpy as np

from fm_il.envs.pick_object import MAX_TCP_DELTA, PickObjectEnv

OPEN, CLOSED = -1.0, 1.0


class PickObjectExpert:
    # Where the tool centre point goes relative to the object centre to grasp it: the Jaco hand's
    # fingers close about 1 cm off the pinch site in y, and a grasp 1-2 cm below the centre is
    # most robust (found by a sweep over offsets on the training objects).
    def __init__(self, env: PickObjectEnv, gain: float = 1.0, grasp_offset=(0.0, 0.012, -0.015)):
        self.env = env
        self.gain = gain
        self.grasp_offset = np.asarray(grasp_offset)
        self.reset()

    def reset(self) -> None:
        self.phase = "approach"
        self._closing_steps = 0

    def _towards(self, target: np.ndarray, gripper: float) -> np.ndarray:
        delta = (target - self.env.tcp_pos) / MAX_TCP_DELTA * self.gain
        return np.concatenate([np.clip(delta, -1.0, 1.0), [gripper]]).astype(np.float32)

    def act(self) -> np.ndarray:
        env = self.env
        obj, tcp = env.object_pos, env.tcp_pos
        obj = obj + self.grasp_offset
        grasp_z = obj[2]
        above = np.array([obj[0], obj[1], max(grasp_z + 0.08, tcp[2])])
        if self.phase == "approach":
            if np.linalg.norm(tcp[:2] - obj[:2]) < 0.01:
                self.phase = "descend"
            return self._towards(above, OPEN)
        if self.phase == "descend":
            target = np.array([obj[0], obj[1], grasp_z])
            if abs(tcp[2] - grasp_z) < 0.01:
                self.phase = "close"
            return self._towards(target, OPEN)
        if self.phase == "close":
            self._closing_steps += 1
            if self._closing_steps >= 15:
                self.phase = "lift"
            return self._towards(np.array([obj[0], obj[1], grasp_z]), CLOSED)
        # lift and hold: carry the object so that its centre reaches the goal
        target = env.goal + (tcp - obj)
        return self._towards(target, CLOSED)
