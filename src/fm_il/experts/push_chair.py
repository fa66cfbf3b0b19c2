"""A scripted expert for PushChair from privileged state: push the back rest with both fists.

Both arms hold a pushing pose (differential IK per arm, targets in the base frame: closed hands straight
ahead of the shoulders, a little below the top of the back rest, pointing forward; the lift keeps the
shoulders near the hands' height). The base, driven as a holonomic robot:

1. ``orbit``: circles the chair (facing its column, clear of the legs and arm rests) until it is behind
   the chair as seen from the goal;
2. ``push``: moves along the line from the chair to the goal at a speed that falls with the distance
   left, keeping itself on that line slowly (moving sideways with the hands on the back rest drags the
   chair sideways) and turning slowly (a fast turn swings the arms into the back rest). It does not
   chase a chair that rolls ahead faster than wanted: the casters' rolling resistance stops it. Two
   hands on the back rest also keep the swivelling seat square to the push;
3. ``arrived``: once the chair is within 7 cm of the goal (or past it, inside the goal), the hands back
   off from the back rest and the robot waits.
(Gripping the back rest's top edge was tried too: the folded Jaco arm does not reach over it pointing
down.)
"""

from __future__ import annotations

import numpy as np

from fm_il.envs.mobile_robot import LIFT_RANGE, MAX_YAW_RATE, SHOULDER_HEIGHT
from fm_il.envs.push_chair import GOAL, GOAL_RADIUS, PushChairEnv
from fm_il.experts.mobile import ArmsIK, base_command, wrap_angle

CLOSED = 1.0
HAND_FORWARD = 0.6  # hands ahead of the base centre (m)
HAND_SPREAD = 0.2  # each hand straight ahead of its shoulder (the chairs' back rests are >= 0.4 m wide)
HAND_BELOW_TOP = 0.08  # below the back rest's top edge
HAND_ABOVE_SHOULDER = 0.06  # where the folded arm reaches forward well (its rest pose's hand height)
ORBIT_CLEARANCE = 0.2  # the hands this far from the back rest while circling
ORBIT_TOLERANCE = 0.45  # rad: behind the chair within this, push
PUSH_SPEED = 0.3  # m/s, the top speed the chair is pushed at
APPROACH_GAIN = 1.2  # pushing speed per metre the chair still has to go (1 / s)
ARRIVED = 0.1  # chair this close to the goal: stop pushing
FREEZE_DIR = 0.1  # chair this close to the goal: stop re-aiming the push (the direction is ill-defined)
BACK_OFF = 0.05  # after arriving, the hands this far from the back rest
ORBIT_SPEED = 0.5
BASE_GAIN, YAW_GAIN, LATERAL_GAIN, LIFT_GAIN = 3.0, 3.0, 0.8, 4.0
PUSH_YAW_RATE = 0.6  # rad/s


class PushChairExpert:
    def __init__(self, env: PushChairEnv):
        self.env = env
        self.reset()

    def reset(self) -> None:
        self.phase = "orbit"
        self._arms = None
        self._push_dir = None

    def _setup(self) -> None:
        env = self.env
        self._arms = ArmsIK(env, rot_gain=1.0)
        chair = env.chair
        # base centre to column when the hands touch the back rest (its rear face) head on
        self.contact = HAND_FORWARD + chair.back_offset + chair.back_size[0]
        self._hand_height = chair.back_top - HAND_BELOW_TOP
        lift = self._hand_height - SHOULDER_HEIGHT - HAND_ABOVE_SHOULDER
        self._lift_target = float(np.clip(lift, *LIFT_RANGE))

    # ---- arms ----------------------------------------------------------------------------------------
    def _arm_actions(self) -> list[np.ndarray]:
        env, d = self.env, self.env.data
        x, y, yaw = d.qpos[env.robot.base.qpos]
        fwd, left = np.array([np.cos(yaw), np.sin(yaw), 0.0]), np.array([-np.sin(yaw), np.cos(yaw), 0.0])
        rot = np.column_stack([left, np.cross(fwd, left), fwd])  # approach forward, closing axis sideways
        centre = np.array([x, y, self._hand_height]) + HAND_FORWARD * fwd
        targets = [centre + sign * HAND_SPREAD * left for sign in (1.0, -1.0)]
        return self._arms(targets, [rot, rot], CLOSED)

    # ---- base ----------------------------------------------------------------------------------------
    def _base_velocity(self) -> tuple[np.ndarray, float, float]:
        """(world-frame velocity, heading to turn to, yaw-rate limit) for this phase."""
        env, d = self.env, self.env.data
        p = d.qpos[env.robot.base.qpos[:2]].copy()
        c = env.chair_xy()
        to_goal = GOAL[:2] - c
        distance = float(np.linalg.norm(to_goal))
        if self._push_dir is None or (distance > FREEZE_DIR and self.phase != "arrived"):
            self._push_dir = to_goal / max(distance, 1e-6)
        u = self._push_dir
        rel = p - c
        r = float(np.linalg.norm(rel))
        angle_error = wrap_angle(np.arctan2(-u[1], -u[0]) - np.arctan2(rel[1], rel[0]))
        if self.phase == "orbit" and abs(angle_error) < ORBIT_TOLERANCE:
            self.phase = "push"
        elif self.phase == "push" and abs(angle_error) > 2 * ORBIT_TOLERANCE and distance > 2 * GOAL_RADIUS:
            self.phase = "orbit"  # the chair got away sideways: go round it again
        passed = to_goal @ u <= 0.0 and distance < GOAL_RADIUS - 0.04
        if self.phase == "push" and (distance <= ARRIVED or passed):
            self.phase = "arrived"
        if self.phase == "orbit":
            radial, tangent = rel / r, np.array([-rel[1], rel[0]]) / r
            radius = self.contact + ORBIT_CLEARANCE
            velocity = BASE_GAIN * (radius - r) * radial + np.sign(angle_error) * ORBIT_SPEED * tangent
            return velocity, float(np.arctan2(-rel[1], -rel[0])), MAX_YAW_RATE  # face the column
        lateral = np.array([-u[1], u[0]])
        gap = env.hands_to_back()  # measured: the back rest may have swivelled
        if self.phase == "push":
            wanted = min(PUSH_SPEED, APPROACH_GAIN * distance)
            running_ahead = env.chair_velocity() @ u > wanted
            along = min(PUSH_SPEED, wanted + (0.0 if running_ahead else BASE_GAIN * gap))
            velocity = along * u + LATERAL_GAIN * ((c - p) @ lateral) * lateral
            return velocity, float(np.arctan2(u[1], u[0])), PUSH_YAW_RATE
        # arrived: let go, without turning (that swings the arms into the back rest), and wait
        velocity = float(np.clip(BASE_GAIN * (gap - BACK_OFF), -0.2, 0.0)) * u
        return velocity, float(d.qpos[env.robot.base.qpos[2]]), PUSH_YAW_RATE

    def _base_action(self) -> np.ndarray:
        env, d = self.env, self.env.data
        velocity, heading, max_yaw_rate = self._base_velocity()
        yaw = d.qpos[env.robot.base.qpos[2]]
        yaw_rate = float(np.clip(YAW_GAIN * wrap_angle(heading - yaw), -max_yaw_rate, max_yaw_rate))
        return base_command(
            env, velocity, yaw_rate, LIFT_GAIN * (self._lift_target - d.qpos[env.robot.lift_qpos])
        )

    def act(self) -> np.ndarray:
        if self._arms is None or self._arms.model_id != id(self.env.model):
            self._setup()
        action = np.concatenate([self._base_action(), *self._arm_actions()])
        return np.clip(action, -1.0, 1.0).astype(np.float32)


__all__ = ["PushChairExpert"]
