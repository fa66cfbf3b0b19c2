"""A scripted expert for MoveBucket from privileged state: clamp the bucket between both open hands, lift
it with the robot's lift, carry it over the platform, set it down and let go.

The arms follow targets given in the base frame by differential IK per arm, the hands' approach axes
pointing at each other (as ManiSkill's reward asks: grippers at the bucket, facing each other), at half
the bucket's height (below the handle's lugs whichever way the handle's hinge points). The hands are open
and turned so that their fingers spread vertically: each hand presses on the wall with its thumb tip
above and its two finger tips below (15 cm apart), so the clamp resists the bucket turning about the line
between the hands. Two closed fists touched the round wall at one point each, and the lifted bucket swung
about that line by 0.6-1 rad (MuJoCo's default contacts have no torsional friction), then stuck on the
platform or landed tipped: 14 of 20 training episodes.
Phases:

1. ``descend``: facing the bucket from where the robot starts, back off 15 cm while the lift goes down and
   the hands come down beside the bucket (spread wider than it, at half its height); ``insert``: drive
   forward until the bucket is between the hands;
2. ``clamp``: hands inward, pressing into the wall;
3. ``carry``: lift up until the bucket's bottom clears the platform, then drive the bucket (accelerating
   at most 1 m/s^2: it still swings a little in the clamp) to a point 0.15 m short of the platform's
   centre (the robot's front stays clear of the platform);
4. ``set_down``: lift down until the bucket's bottom is 12 cm above the platform, then ``release``: hands
   outward (the bucket drops level onto the platform), wait.
"""

from __future__ import annotations

import numpy as np

from fm_il.envs.buckets import WALL
from fm_il.envs.mobile_robot import LIFT_RANGE
from fm_il.envs.move_bucket import GOAL, MoveBucketEnv
from fm_il.experts.mobile import ArmsIK, base_command, wrap_angle

OPEN = -1.0
HAND_FORWARD = 0.6  # the bucket's axis this far ahead of the base centre (m)
GRIP_AT = 0.5  # fraction of the bucket's height the hands clamp at
TIP_SETBACK = 0.02  # the open hand's fingertips are this far behind its pinch site
CLEARANCE = 0.07  # fingertips this far off the wall while approaching
SQUEEZE = 0.015  # and pressed this far into it when clamping
CLAMP_STEPS = 10
SHORT_OF_CENTRE = 0.15  # the bucket is set down this far before the platform's centre (m)
CARRY_SPEED, CARRY_GAIN = 0.5, 1.5
LIFT_CARRY = 0.1  # lift height while carrying (the bucket's bottom ~0.4 m up)
CLEAR_PLATFORM = 0.08  # the bucket's bottom this far above the platform's top before it moves
MAX_ACCEL = 1.0  # m/s^2 while carrying
BASE_GAIN, YAW_GAIN, LIFT_GAIN = 3.0, 3.0, 4.0
AT = 0.02
DROP_HEIGHT = 0.12  # the bucket's bottom this far above the platform: open the clamp
AT_PLATFORM = 0.05  # the bucket this close to its set-down point: lower it
HANDS_READY = 0.03  # both hands this close to their open targets before clamping
BACK_OFF = 0.15  # the base waits this far back while the hands come down beside the bucket


class MoveBucketExpert:
    def __init__(self, env: MoveBucketEnv):
        self.env = env
        self.reset()

    def reset(self) -> None:
        self.phase = "descend"
        self._arms = None
        self._count = 0
        self._heading = None  # fixed at the first step
        self._speed = 0.0

    def _setup(self) -> None:
        env = self.env
        self._arms = ArmsIK(env, rot_gain=2.0)
        b = env.bucket
        self._grip_z = WALL + GRIP_AT * b.height  # above the bucket's bottom
        self._wall = b.radius_at(self._grip_z) + WALL  # outer radius there
        self._lean = float(np.arctan2(b.flare, b.height))
        # the lift low enough that the shoulders are near the clamping height
        self._lift_low = LIFT_RANGE[0]

    # ---- frames -------------------------------------------------------------------------------------
    def _base(self) -> tuple[np.ndarray, float]:
        x, y, yaw = self.env.data.qpos[self.env.robot.base.qpos]
        return np.array([x, y]), float(yaw)

    # ---- arms ----------------------------------------------------------------------------------------
    def _arm_actions(self, spread: float, height: float) -> list[np.ndarray]:
        """Pinch sites ``spread`` left and right of the bucket's axis line (``HAND_FORWARD`` ahead), at
        ``height`` above the floor, pointing at each other, the fingers spread vertically (site x up)."""
        p, yaw = self._base()
        fwd, left = np.array([np.cos(yaw), np.sin(yaw), 0.0]), np.array([-np.sin(yaw), np.cos(yaw), 0.0])
        centre = np.array([p[0], p[1], height]) + HAND_FORWARD * fwd
        signs = (1.0, -1.0)  # left hand, right hand
        up, rots = np.array([0.0, 0.0, 1.0]), []
        for sign in signs:  # the fingers' line along the wall, which leans outward by the flare
            along = np.cos(self._lean) * up + np.sin(self._lean) * sign * left
            into = -np.cos(self._lean) * sign * left + np.sin(self._lean) * up
            rots.append(np.column_stack([along, np.cross(into, along), into]))
        return self._arms([centre + sign * spread * left for sign in signs], rots, OPEN)

    # ---- base ----------------------------------------------------------------------------------------
    def _drive(self, velocity: np.ndarray, heading: float, lift: float) -> np.ndarray:
        env, d = self.env, self.env.data
        _, yaw = self._base()
        yaw_rate = YAW_GAIN * wrap_angle(heading - yaw)
        return base_command(env, velocity, yaw_rate, LIFT_GAIN * (lift - d.qpos[env.robot.lift_qpos]))

    def act(self) -> np.ndarray:
        env, d = self.env, self.env.data
        if self._arms is None or self._arms.model_id != id(env.model):
            self._setup()
        p, yaw = self._base()
        bucket = env.bucket_pos()
        if self._heading is None:  # straight at the bucket from where the robot starts
            to_bucket = bucket[:2] - p
            self._heading = float(np.arctan2(to_bucket[1], to_bucket[0]))
        heading = self._heading
        fwd = np.array([np.cos(heading), np.sin(heading)])
        lift_now = d.qpos[env.robot.lift_qpos]
        # the hands' height follows the lift: they clamp at the bucket's height, then ride up with it
        height = bucket[2] + self._grip_z if self.phase not in ("descend", "insert") else self._grip_z
        open_spread = self._wall - TIP_SETBACK + CLEARANCE
        grip_spread = self._wall - TIP_SETBACK - SQUEEZE
        behind = bucket[:2] - HAND_FORWARD * fwd  # base position with the bucket between the hands
        spread = open_spread
        if self.phase == "descend":  # back off a little while the lift and the hands come down
            waypoint = behind - BACK_OFF * fwd
            ready = np.linalg.norm(waypoint - p) < AT and abs(wrap_angle(heading - yaw)) < 0.03
            if ready and lift_now < self._lift_low + 0.02 and self._arms.error < HANDS_READY:
                self.phase = "insert"
            base = self._drive(BASE_GAIN * (waypoint - p), heading, self._lift_low)
        elif self.phase == "insert":
            if np.linalg.norm(behind - p) < AT:
                self.phase = "clamp"
            base = self._drive(BASE_GAIN * (behind - p), heading, self._lift_low)
        elif self.phase == "clamp":
            self._count += 1
            if self._count >= CLAMP_STEPS:
                self.phase, self._held_height = "carry", height - lift_now
            base = self._drive(BASE_GAIN * (behind - p), heading, self._lift_low)
            spread = grip_spread
        elif self.phase == "carry":
            height = self._held_height + lift_now
            target = GOAL[:2] - SHORT_OF_CENTRE * fwd
            to_target = target - bucket[:2]
            distance = float(np.linalg.norm(to_target))
            speed = min(CARRY_SPEED, CARRY_GAIN * distance)
            lifted = bucket[2] > GOAL[2] + CLEAR_PLATFORM
            # lift first; then accelerate gently (the clamped bucket swings like a pendulum)
            speed = min(speed, self._speed + MAX_ACCEL / env.control_hz) if lifted else 0.0
            self._speed = speed
            velocity = to_target / max(distance, 1e-9) * speed
            if distance < AT_PLATFORM and lifted:
                self.phase = "set_down"
            base = self._drive(velocity, heading, LIFT_CARRY)
            spread = grip_spread
        elif self.phase == "set_down":
            height = self._held_height + lift_now
            target = GOAL[:2] - SHORT_OF_CENTRE * fwd
            if bucket[2] < GOAL[2] + DROP_HEIGHT:  # let go just above the platform: it lands level
                self.phase = "release"
            base = self._drive(BASE_GAIN * (target - bucket[:2]), heading, self._lift_low)
            spread = grip_spread
        else:  # release: open the clamp and stay
            height = self._held_height + lift_now
            base = self._drive(np.zeros(2), heading, lift_now)
            spread = open_spread
        action = np.concatenate([base, *self._arm_actions(spread, height)])
        return np.clip(action, -1.0, 1.0).astype(np.float32)


__all__ = ["MoveBucketExpert"]
