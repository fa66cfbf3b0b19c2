"""A scripted expert for OpenCabinetDoor / OpenCabinetDrawer from privileged state.

Whole-body differential IK (``EndEffectorIK`` over the base x / y / yaw, the lift and the arm joints: the
base joints are ordinary joints of the model, so one Jacobian covers them) drives the tool through four
phases: to a pre-grasp pose 12 cm out from the target handle, onto the handle, close the hand, then pull
the handle along its path (a drawer straight out; a door around its hinge) until the part is open past
the success threshold, and hold. The hand's closing axis is kept across the handle bar and its approach
axis into the front panel. The IK's joint velocities become the env's normalised action (ego-centric base
command, lift, arm joint speeds).

Doors grip differently from drawers (``GRIPS``): a door's resistance acts on the fingertips sideways as it
swings, and a fingertip pinch lost the handle within a few steps of pulling on a third of the double-door
episodes (expert 70 % on training cabinets). What fixed it, measured on 100 training episodes: the bar
deeper in the hand (as deep as the handle's standoff lets the closing fingertips clear the panel), the
fingers half closed on the way in (narrower: they no longer catch the neighbouring handle of a double
door), the single thumb toward the door's free edge, a few steps of squeezing before pulling, and a
slower pull that starts gently. Drawers keep the grip their dataset was made with (100 % already).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from fm_il.envs.controllers import EndEffectorIK
from fm_il.envs.mobile_robot import BASE_JOINTS, LIFT_JOINT, MAX_BASE_SPEED, MAX_LIFT_SPEED, MAX_YAW_RATE
from fm_il.envs.open_cabinet import OPEN_FRACTION, OpenCabinetEnv

OPEN, CLOSED = -1.0, 1.0
PRE_GRASP = 0.12  # metres out from the handle before moving onto it
# Where the Jaco's closed fingertips meet, in the pinch site's frame (x: closing axis, z: approach): 2.3 cm
# short of the site and 1.1 cm off it sideways. The site goes where this point lands on the grip centre.
FINGERS_MEET = np.array([0.005, -0.011, -0.023])
# The closing fingertips reach this far past the fingers' meeting point toward the panel (with a few mm to
# spare): a bar standing out further than this can sit that much deeper in the hand.
TIP_REACH = 0.032


@dataclass(frozen=True)
class Grip:
    """How the hand takes and pulls a handle."""

    deep: bool  # the bar as deep in the hand as its standoff allows (else at the fingertips' meeting point)
    preshape: float  # gripper command while moving onto the handle (-1 open)
    min_close_steps: int  # close at least this long ...
    squeeze_steps: int  # ... and then this many steps with >= 2 fingers on the handle before pulling
    insert_steps: int  # close anyway after this many steps of moving onto the handle (a finger stuck on it)
    pull_step: float  # how far ahead along the handle's path each control step aims (m; doors: as an arc)
    ramp_steps: int  # the pull's aim grows to ``pull_step`` over this many steps
    thumb_to_free_edge: bool  # doors: the single thumb toward the free edge (else a fixed choice)


GRIPS = {
    "drawer": Grip(deep=False, preshape=OPEN, min_close_steps=15, squeeze_steps=0, insert_steps=10**9,
                   pull_step=0.06, ramp_steps=1, thumb_to_free_edge=False),
    "door": Grip(deep=True, preshape=-0.3, min_close_steps=5, squeeze_steps=8, insert_steps=25,
                 pull_step=0.03, ramp_steps=10, thumb_to_free_edge=True),
}  # fmt: skip
MAX_DEPTH = 0.02  # deeper and the palm meets the bar


class OpenCabinetExpert:
    def __init__(self, env: OpenCabinetEnv, gain: float = 1.0):
        self.env = env
        self.gain = gain
        self.reset()

    def reset(self) -> None:
        self._ik = None
        self._start_grasp()

    def _start_grasp(self) -> None:
        self.phase = "pre_grasp"
        self._inserting = self._closing = self._squeezing = self._pulling = self._lost = 0

    def _setup(self) -> None:
        env = self.env
        layout = env.layout
        joints = (*BASE_JOINTS, LIFT_JOINT, *layout.arm_joints(""))
        arm_limit = env.model.actuator_ctrlrange[env.robot.arm_ctrl[""], 1]
        self._limits = np.concatenate(
            [[MAX_BASE_SPEED, MAX_BASE_SPEED, MAX_YAW_RATE, MAX_LIFT_SPEED], arm_limit]
        )
        self._ik = EndEffectorIK(env.model, layout.tcp_site(""), joints, self._limits, pos_gain=8.0, rot_gain=3.0,
                                 damping=0.05, respect_joint_limits=True)  # fmt: skip
        self._model_id = id(env.model)

    # ---- the handle's geometry --------------------------------------------------------------------
    def _part(self):
        return self.env.cabinet.parts[self.env.target]

    def _handle_frame(self, extra_open: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(grip centre, outward normal of the front panel, handle bar direction), with the part opened
        ``extra_open`` further than it is now (metres for drawers, radians for doors)."""
        env, d = self.env, self.env.data
        body_rot = d.xmat[env._target_body].reshape(3, 3)
        grip = d.geom_xpos[env._handle_grip].copy()
        normal = body_rot[:, 0].copy()
        bar = (body_rot[:, 2] if self._part().kind == "door" else body_rot[:, 1]).copy()
        if extra_open:
            if self._part().kind == "drawer":
                grip = grip + extra_open * normal
            else:
                axis = d.xaxis[env._target_joint]
                pivot = d.xanchor[env._target_joint]
                quat, rot = np.zeros(4), np.zeros(9)
                mujoco.mju_axisAngle2Quat(quat, axis, extra_open)
                mujoco.mju_quat2Mat(rot, quat)
                rot = rot.reshape(3, 3)
                grip, normal, bar = pivot + rot @ (grip - pivot), rot @ normal, rot @ bar
        return grip, normal, bar

    @property
    def _grip(self) -> Grip:
        return GRIPS[self._part().kind]

    def _hand_rotation(self, normal: np.ndarray, bar: np.ndarray, grip: np.ndarray) -> np.ndarray:
        """Approach (site z) into the panel, closing axis (site x) across the bar; the thumb is on the +x side."""
        z = -normal
        x = np.cross(bar, z)
        x /= np.linalg.norm(x)
        if self._grip.thumb_to_free_edge:
            hinge = self.env.data.xanchor[self.env._target_joint]
            flip = x @ (grip - hinge) < 0
        else:  # a fixed choice between the two equivalent grasps
            flip = x[2] < 0 or (abs(x[2]) < 1e-6 and x[1] < 0)
        x = -x if flip else x
        return np.column_stack([x, np.cross(z, x), z])

    # ---- action -------------------------------------------------------------------------------------
    def _action(self, target_pos: np.ndarray, target_rot: np.ndarray, gripper: float) -> np.ndarray:
        d = self.env.data
        qd = self._ik(d, target_pos, target_rot) * self.gain
        yaw = d.qpos[self.env.robot.base.qpos[2]]
        c, s = np.cos(yaw), np.sin(yaw)
        forward, left = c * qd[0] + s * qd[1], -s * qd[0] + c * qd[1]
        base = np.array(
            [forward / MAX_BASE_SPEED, left / MAX_BASE_SPEED, qd[2] / MAX_YAW_RATE, qd[3] / MAX_LIFT_SPEED]
        )
        arm = qd[4:] / self._limits[4:]
        return np.clip(np.concatenate([base, arm, [gripper]]), -1.0, 1.0).astype(np.float32)

    def act(self) -> np.ndarray:
        env = self.env
        if self._ik is None or self._model_id != id(env.model):
            self._setup()
        tcp = env.tcp_pos()
        grip, normal, bar = self._handle_frame()
        rot = self._hand_rotation(normal, bar, grip)
        style = self._grip
        if self.phase == "pre_grasp":
            target = grip + PRE_GRASP * normal
            if np.linalg.norm(tcp - target) < 0.02:
                self.phase = "insert"
            return self._action(target, rot, OPEN)
        depth = (
            float(np.clip(self._part().handle.standoff - TIP_REACH, 0.0, MAX_DEPTH)) if style.deep else 0.0
        )
        grasp_at = grip - rot @ FINGERS_MEET + depth * rot[:, 2]
        if self.phase == "insert":
            self._inserting += 1
            if np.linalg.norm(tcp - grasp_at) < 0.01 or self._inserting >= style.insert_steps:
                self.phase = "close"
            return self._action(grasp_at, rot, style.preshape)
        if self.phase == "close":
            self._closing += 1  # the hand takes about 20 steps to close round a bar
            self._squeezing = self._squeezing + 1 if env.fingers_on_handle() >= 2 else 0
            squeezed = self._closing >= style.min_close_steps and self._squeezing > style.squeeze_steps
            if squeezed or self._closing >= 30 + style.squeeze_steps:
                self.phase = "pull"
            return self._action(grasp_at, rot, CLOSED)
        # pull: aim a little further along the handle's path, until past the success threshold
        if env.open_amount >= OPEN_FRACTION + 0.04:
            return self._action(tcp, rot, CLOSED)  # hold still
        self._lost = self._lost + 1 if env.fingers_on_handle() == 0 else 0
        if self._lost >= 3:  # the handle slipped out of the hand: open, back off and grasp it again
            self._start_grasp()
            return self._action(grip + PRE_GRASP * normal, rot, OPEN)
        self._pulling += 1
        step = style.pull_step * min(1.0, self._pulling / style.ramp_steps)
        if self._part().kind == "door":
            step /= max(self._hinge_radius(grip), 0.05)
        ahead, n_ahead, bar_ahead = self._handle_frame(step)
        rot_ahead = self._hand_rotation(n_ahead, bar_ahead, ahead)
        # aimed at the fingers' meeting point (not the deeper grasp): the hand leans out of the door as it pulls
        return self._action(ahead - rot_ahead @ FINGERS_MEET, rot_ahead, CLOSED)

    def _hinge_radius(self, grip: np.ndarray) -> float:
        d = self.env.data
        axis, pivot = d.xaxis[self.env._target_joint], d.xanchor[self.env._target_joint]
        v = grip - pivot
        return float(np.linalg.norm(v - (v @ axis) * axis))


__all__ = ["OpenCabinetExpert"]
