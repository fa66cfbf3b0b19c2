"""What the dual-arm experts share: per-arm differential IK and the base command of the mobile robot."""

from __future__ import annotations

import numpy as np

from fm_il.envs.controllers import EndEffectorIK
from fm_il.envs.mobile_robot import MAX_BASE_SPEED, MAX_LIFT_SPEED, MAX_YAW_RATE
from fm_il.envs.mobile_task import MobileTaskEnv


def wrap_angle(angle: float) -> float:
    """``angle`` in (-pi, pi]."""
    return float(np.angle(np.exp(1j * angle)))


class ArmsIK:
    """Differential IK for each arm on its own joints (the base and lift are driven separately), giving
    the arm's part of the normalised action: joint velocities over their limits, then the gripper."""

    def __init__(self, env: MobileTaskEnv, pos_gain: float = 6.0, rot_gain: float = 2.0):
        self.env = env
        self.limit, self.ik = {}, {}
        for side in env.layout.sides:
            self.limit[side] = env.model.actuator_ctrlrange[env.robot.arm_ctrl[side], 1]
            self.ik[side] = EndEffectorIK(env.model, env.layout.tcp_site(side), env.layout.arm_joints(side),
                                          self.limit[side], pos_gain=pos_gain, rot_gain=rot_gain, damping=0.05,
                                          respect_joint_limits=True)  # fmt: skip
        self.model_id = id(env.model)
        self.error = np.inf  # the farther site's distance to its target at the last call

    def __call__(self, targets: list[np.ndarray], rots: list[np.ndarray], gripper: float) -> list[np.ndarray]:
        """Per arm (``layout.sides`` order): its [-1, 1] joint commands toward the site target, and ``gripper``."""
        env, out, errors = self.env, [], []
        for side, target, rot in zip(env.layout.sides, targets, rots, strict=True):
            qd = self.ik[side](env.data, target, rot)
            out.append(np.concatenate([qd / self.limit[side], [gripper]]))
            errors.append(float(np.linalg.norm(env.tcp_pos(side) - target)))
        self.error = max(errors)
        return out


def base_command(env: MobileTaskEnv, velocity: np.ndarray, yaw_rate: float, lift_rate: float) -> np.ndarray:
    """The normalised base part of the action (forward, left, yaw rate, lift) for a world-frame planar
    ``velocity`` (scaled down to the base's top speed), a yaw rate and a lift speed."""
    yaw = env.data.qpos[env.robot.base.qpos[2]]
    velocity = velocity * min(1.0, MAX_BASE_SPEED / max(np.linalg.norm(velocity), 1e-9))
    c, s = np.cos(yaw), np.sin(yaw)
    forward, left = c * velocity[0] + s * velocity[1], -s * velocity[0] + c * velocity[1]
    return np.array([forward / MAX_BASE_SPEED, left / MAX_BASE_SPEED, yaw_rate / MAX_YAW_RATE,
                     lift_rate / MAX_LIFT_SPEED])  # fmt: skip
