"""Low-level controllers shared by the tasks: each turns a target into ``data.ctrl`` values for velocity or
position actuators, called by the env at the controller rate (``PointCloudTaskEnv.controller_hz``).

* ``EndEffectorIK``: damped least-squares differential IK, site pose -> arm joint velocities;
* ``GripperController``: proportional control of finger joints toward a target opening;
* ``JointVelocityController``: normalised joint-velocity commands -> joint velocities;
* ``BaseVelocityController``: ego-centric (forward, left, yaw-rate) commands for a holonomic base
  driven by x / y slide joints and a yaw hinge, turned into world-frame joint velocities.

Why ``EndEffectorIK`` is written here rather than taken from mink: it runs five times per control step
(100 Hz under a 20 Hz policy) and is on the env's hot path; it is one unconstrained 6x6 damped
least-squares solve, where mink sets up and solves a QP (tasks, limits, solver) per call. The joint-velocity
limits are met by scaling the solution as a whole, which keeps its direction.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np


def joint_indices(model: mujoco.MjModel, joints: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """(qpos addresses, dof addresses) of single-dof joints, by name."""
    ids = [model.joint(j).id for j in joints]
    return np.array([model.jnt_qposadr[i] for i in ids]), np.array([model.jnt_dofadr[i] for i in ids])


class EndEffectorIK:
    """Joint velocities that drive a site toward a target position and orientation:
    ``qd = J^T (J J^T + damping^2 I)^-1 [pos_gain * dp; rot_gain * dr]``, scaled down as a whole when a
    joint would exceed its velocity limit. ``respect_joint_limits``: a joint at a position limit that the
    solution would push further is left out and the rest solved again (whole-body IK with a lift or
    limited arm joints)."""

    def __init__(
        self,
        model: mujoco.MjModel,
        site: str,
        joints: Sequence[str],
        velocity_limit: np.ndarray,
        pos_gain: float = 20.0,
        rot_gain: float = 5.0,
        damping: float = 0.05,
        respect_joint_limits: bool = False,
    ):
        self.model = model
        self.site = model.site(site).id
        self.qpos, self.dof = joint_indices(model, joints)
        ids = [model.joint(j).id for j in joints]
        limited = model.jnt_limited[ids].astype(bool)
        self.joint_range = np.where(limited[:, None], model.jnt_range[ids], [-np.inf, np.inf])
        self.respect_joint_limits = respect_joint_limits
        self.velocity_limit = np.asarray(velocity_limit, dtype=np.float64)
        self.pos_gain, self.rot_gain = pos_gain, rot_gain
        self.damping_eye = damping**2 * np.eye(6)
        self._jac = np.zeros((6, model.nv))  # rows 0-2 translational, 3-5 rotational Jacobian
        self._twist = np.zeros(6)

    def __call__(self, data: mujoco.MjData, target_pos: np.ndarray, target_rot: np.ndarray) -> np.ndarray:
        mujoco.mj_jacSite(self.model, data, self._jac[:3], self._jac[3:], self.site)
        jac = self._jac[:, self.dof]
        rot = data.site_xmat[self.site].reshape(3, 3)
        # Orientation error 0.5 * sum_i r_i x t_i over the columns of the current and target rotations,
        # written out (np.cross on 3-vectors costs more in argument handling than in arithmetic).
        twist = self._twist
        twist[:3] = self.pos_gain * (target_pos - data.site_xpos[self.site])
        twist[3] = self.rot_gain * (0.5 * (rot[1] * target_rot[2] - rot[2] * target_rot[1]).sum())
        twist[4] = self.rot_gain * (0.5 * (rot[2] * target_rot[0] - rot[0] * target_rot[2]).sum())
        twist[5] = self.rot_gain * (0.5 * (rot[0] * target_rot[1] - rot[1] * target_rot[0]).sum())
        qd = jac.T @ np.linalg.solve(jac @ jac.T + self.damping_eye, twist)
        if self.respect_joint_limits:
            # A joint at a limit that the solution pushes further cannot move: solve again without it.
            q = data.qpos[self.qpos]
            blocked = ((q <= self.joint_range[:, 0] + 1e-4) & (qd < 0)) | (
                (q >= self.joint_range[:, 1] - 1e-4) & (qd > 0)
            )
            if blocked.any():
                jac = jac * ~blocked
                qd = jac.T @ np.linalg.solve(jac @ jac.T + self.damping_eye, twist)
        scale = np.max(np.abs(qd) / self.velocity_limit)
        return qd / scale if scale > 1.0 else qd  # keep the direction, respect the speed limits


class GripperController:
    """Finger joint velocities ``clip(gain * (target - q), -limit, limit)`` toward a target opening given in
    [-1, 1] (-1: each joint's lower limit, open; +1: its upper limit, closed)."""

    def __init__(self, model: mujoco.MjModel, joints: Sequence[str], gain: float = 10.0, limit: float = 5.0):
        self.qpos, _ = joint_indices(model, joints)
        self.range = model.jnt_range[[model.joint(j).id for j in joints]].copy()
        self.gain, self.limit = gain, limit
        self.target = self.range[:, 0].copy()

    def set_command(self, command: float) -> None:
        lo, hi = self.range[:, 0], self.range[:, 1]
        self.target = lo + (command + 1.0) / 2.0 * (hi - lo)

    def __call__(self, data: mujoco.MjData) -> np.ndarray:
        return np.clip(self.gain * (self.target - data.qpos[self.qpos]), -self.limit, self.limit)

    def opening(self, data: mujoco.MjData) -> np.ndarray:
        """Finger positions normalised to [0, 1] (0: open)."""
        lo, hi = self.range[:, 0], self.range[:, 1]
        return (data.qpos[self.qpos] - lo) / (hi - lo)


class JointVelocityController:
    """Normalised commands in [-1, 1] -> joint velocities up to each joint's ``max_velocity``."""

    def __init__(self, max_velocity: np.ndarray):
        self.max_velocity = np.asarray(max_velocity, dtype=np.float64)

    def __call__(self, command: np.ndarray) -> np.ndarray:
        return np.clip(command, -1.0, 1.0) * self.max_velocity


class BaseVelocityController:
    """Ego-centric base commands -> world-frame velocities of a holonomic base's x, y and yaw joints.

    The command (forward, left, yaw rate), each in [-1, 1], is scaled by ``max_linear`` (m/s) and
    ``max_angular`` (rad/s) and rotated by the base's current yaw, so "forward" always means along the
    base's own x axis."""

    def __init__(
        self, model: mujoco.MjModel, joints: tuple[str, str, str], max_linear: float, max_angular: float
    ):
        self.qpos, self.dof = joint_indices(model, joints)
        self.max_linear, self.max_angular = max_linear, max_angular

    def yaw(self, data: mujoco.MjData) -> float:
        return float(data.qpos[self.qpos[2]])

    def __call__(self, data: mujoco.MjData, command: np.ndarray) -> np.ndarray:
        command = np.clip(command, -1.0, 1.0)
        c, s = np.cos(self.yaw(data)), np.sin(self.yaw(data))
        vx, vy = self.max_linear * command[0], self.max_linear * command[1]
        return np.array([c * vx - s * vy, s * vx + c * vy, self.max_angular * command[2]])
