"""MoveBucket-v0: the dual-arm mobile robot lifts a bucket holding a ball onto a platform.

As ManiSkill 1 (``../shared/notes/maniskill1-tasks.md``), with its deviations listed here:

* Scene: one procedural bucket (``buckets.py``: an open shell with a hinged handle), a ball (radius 5 cm,
  density 1000) inside it, a static platform (a 0.6 x 0.6 x 0.2 m box) at the origin; the dual-arm
  mobile robot of ``mobile_robot.py`` (Jaco arms; ManiSkill: Pandas).
* Episode: a random bucket of the split, 0.8-1.2 m from the platform's centre on a random bearing, with a
  random yaw, the ball resting on its bottom and the handle upright (so no settle steps: ManiSkill drops
  the ball and lets 25 physics steps settle it). The robot 0.6-0.8 m from the bucket, on the side away
  from the platform (bearing within +-0.25 pi of the platform-to-bucket direction, where ManiSkill's is
  unrestricted: this keeps the robot clear of the platform), facing the bucket with +-0.05 pi yaw noise.
* Success: the ball inside the bucket, the bucket's centre within 0.3 m of the platform's centre (in the
  floor plane) and resting on it, tilted < 0.1 pi, static (<= 0.1 m/s, <= 0.2 rad/s), for 10 steps.
* Dense staged reward in [0, 1]: both hands at the bucket, the bucket lifted (up to 0.25 m), moved
  toward the platform (fraction of the start distance), set down on it upright and static; halved while
  the bucket is tilted past 0.4 pi or the ball is out of it.
* Observation: ``goal_pos`` is the platform's top centre; the state ends with the goal in the base frame
  (forward, left), as the paper's. Target frame: the bucket. Segmentation: bucket (shell and handle),
  ball, platform, robot.
"""

from __future__ import annotations

import mujoco
import numpy as np
from dm_control import mjcf

from fm_il.envs.buckets import BALL_DENSITY, BALL_RADIUS, WALL, BucketSpec, bucket_split, build_bucket
from fm_il.envs.mobile_task import DUAL_ARM_TASK, MobileTaskEnv, mobile_room
from fm_il.pointcloud import REMOVED
from fm_il.se3 import yaw_to_quat
from fm_il.target_estimate import TargetEstimate
from fm_il.tasks import TaskSpec, register_task

PLATFORM_HALF = np.array([0.3, 0.3, 0.1])
GOAL = np.array([0.0, 0.0, 2 * PLATFORM_HALF[2]])  # the platform's top centre
ON_PLATFORM = 0.3  # bucket centre within this of the platform centre
MAX_TILT = 0.1 * np.pi
TIPPED = 0.4 * np.pi
STATIC_LINEAR, STATIC_ANGULAR = 0.1, 0.2
REACH_RADIUS = 0.05
LIFT_HEIGHT = 0.25  # the reward's lift target (bucket bottom above the floor)
BUCKET_DISTANCE = (0.8, 1.2)
ROBOT_DISTANCE = (0.6, 0.8)
ROBOT_BEARING = 0.25 * np.pi
ROBOT_YAW_NOISE = 0.05 * np.pi


MOVE_BUCKET = TaskSpec(
    name="MoveBucket-v0",
    expert="fm_il.experts.move_bucket:MoveBucketExpert",
    description="Lift the bucket with the ball in it onto the platform.",
    seg_classes=("bucket", "ball", "platform", "robot"),
    stages=("reach", "lift", "on_platform", "placed", "hold"),
    objects=(20, 10),
    privileged_extras=(
        ("ball relative to the bucket", 3),
        ("bucket velocity (linear, angular)", 6),
        ("ball in the bucket", 1),
    ),  # fmt: skip
    # the bucket stands between the robot and the platform: the scene point nearest the base is on it
    target_estimate=TargetEstimate(reference="base", radius=0.3, orient="toward", centre="circle"),
    **DUAL_ARM_TASK,
)


@register_task(MOVE_BUCKET)
class MoveBucketEnv(MobileTaskEnv):
    camera_resolution = (48, 120)
    # A 10 cm ball 1 m from the head is 3-4 rays across at 48 x 120: a fovea over it.
    fovea_class = "ball"

    def __init__(self, split: str = "train", camera_mount: str = "head", **kwargs):
        super().__init__(split=split, camera_mount=camera_mount, **kwargs)
        self.buckets = bucket_split(split, self.object_split_sizes)
        self.bucket: BucketSpec | None = None

    # ---- scene ------------------------------------------------------------------------------------
    def build_scene(self, bucket: BucketSpec) -> mjcf.RootElement:
        root = mobile_room("move_bucket")
        root.worldbody.add("geom", name="platform", type="box", size=list(PLATFORM_HALF), pos=[0, 0, PLATFORM_HALF[2]],
                           rgba=[0.55, 0.45, 0.35, 1])  # fmt: skip
        root.worldbody.attach(build_bucket(bucket)).add("freejoint")
        ball = root.worldbody.add("body", name="ball")
        ball.add("freejoint")
        ball.add(
            "geom",
            name="ball",
            type="sphere",
            size=[BALL_RADIUS],
            density=BALL_DENSITY,
            rgba=[0.85, 0.2, 0.2, 1],
        )
        root.worldbody.add("camera", name="viewer", pos=[0.0, -2.9, 3.0], fovy=60,
                           xyaxes=[1, 0, 0, 0, 0.7071, 0.7071])  # fmt: skip
        return root

    def geom_class(self, model: mujoco.MjModel) -> np.ndarray:
        """bucket, ball, platform, robot; the floor removed."""
        classes = np.full(model.ngeom, REMOVED, dtype=np.int64)
        for g in range(model.ngeom):
            geom, body = model.geom(g).name, model.body(model.geom_bodyid[g]).name
            if body.startswith("bucket/"):
                classes[g] = self.class_id("bucket")
            elif geom == "ball":
                classes[g] = self.class_id("ball")
            elif geom == "platform":
                classes[g] = self.class_id("platform")
            elif body.startswith("robot/"):
                classes[g] = self.class_id("robot")
        return classes

    def _load_bucket(self, bucket: BucketSpec) -> None:
        self.bucket = bucket
        if not self.load_scene(bucket.name, lambda: self.build_scene(bucket)):
            return
        m = self.model
        self._bucket_qpos = m.jnt_qposadr[m.body_jntadr[m.body("bucket/").id]]
        self._ball_qpos = m.jnt_qposadr[m.body_jntadr[m.body("ball").id]]
        self._shell = m.body("bucket/shell").id
        self._ball = m.body("ball").id
        self._bucket_geoms = np.flatnonzero(self._geom_class == self.class_id("bucket"))

    # ---- episode ------------------------------------------------------------------------------------
    def initialize_episode(self, rng: np.random.Generator, options: dict) -> None:
        idx = options.get("bucket_index")
        idx = int(rng.integers(len(self.buckets))) if idx is None else int(idx)
        self._load_bucket(self.buckets[idx])
        self.seed_point_sampling(int(rng.integers(2**31)))
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        bearing = rng.uniform(-np.pi, np.pi)
        out = np.array([np.cos(bearing), np.sin(bearing)])
        bucket_xy = GOAL[:2] + rng.uniform(*BUCKET_DISTANCE) * out
        d.qpos[self._bucket_qpos : self._bucket_qpos + 3] = [*bucket_xy, 0.0]
        d.qpos[self._bucket_qpos + 3 : self._bucket_qpos + 7] = yaw_to_quat(rng.uniform(-np.pi, np.pi))
        d.qpos[self._ball_qpos : self._ball_qpos + 3] = [*bucket_xy, WALL + BALL_RADIUS]
        d.qpos[self._ball_qpos + 3 : self._ball_qpos + 7] = [1.0, 0.0, 0.0, 0.0]
        away = bearing + rng.uniform(-ROBOT_BEARING, ROBOT_BEARING)
        robot_xy = bucket_xy + rng.uniform(*ROBOT_DISTANCE) * np.array([np.cos(away), np.sin(away)])
        yaw = np.arctan2(*(bucket_xy - robot_xy)[::-1]) + rng.uniform(-ROBOT_YAW_NOISE, ROBOT_YAW_NOISE)
        self.robot.reset_pose(d, robot_xy, yaw)
        mujoco.mj_forward(m, d)
        self._start_distance = self.bucket_distance()

    # ---- task quantities -----------------------------------------------------------------------------
    def bucket_pos(self) -> np.ndarray:
        """The bucket's origin: the centre of its bottom's underside."""
        return self.data.xpos[self._shell].copy()

    def bucket_distance(self) -> float:
        return float(np.linalg.norm(self.bucket_pos()[:2] - GOAL[:2]))

    def bucket_tilt(self) -> float:
        return self.body_tilt(self._shell)

    def ball_in_bucket(self) -> bool:
        """The ball's centre inside the bucket's shell (in the bucket's frame)."""
        rot = self.data.xmat[self._shell].reshape(3, 3)
        local = rot.T @ (self.data.xpos[self._ball] - self.bucket_pos())
        inside = 0.0 < local[2] < self.bucket.height + WALL
        return bool(inside and np.hypot(local[0], local[1]) < self.bucket.radius_at(local[2]))

    def hands_to_bucket(self) -> float:
        """The farther hand's distance to the bucket's wall (both hands must be at it)."""
        centre = self.bucket_pos()
        distances = []
        for side in self.layout.sides:
            tcp = self.tcp_pos(side)
            radial = np.hypot(*(tcp[:2] - centre[:2])) - self.bucket.radius_at(tcp[2] - centre[2]) - WALL
            below = max(0.0, centre[2] - tcp[2], tcp[2] - centre[2] - self.bucket.height)
            distances.append(float(np.hypot(max(radial, 0.0), below)))
        return max(distances)

    # ---- evaluation and reward -----------------------------------------------------------------------
    def evaluate(self) -> dict:
        pos, tilt = self.bucket_pos(), self.bucket_tilt()
        distance = self.bucket_distance()
        linear, angular = self.body_speed(self._shell)
        ball_in = self.ball_in_bucket()
        on_platform = distance <= ON_PLATFORM and abs(pos[2] - GOAL[2]) < 0.02
        upright = tilt < MAX_TILT
        static = linear <= STATIC_LINEAR and angular <= STATIC_ANGULAR
        success_now = bool(ball_in and on_platform and upright and static)
        hands = self.hands_to_bucket()
        stages = {
            "reach": hands < REACH_RADIUS,
            "lift": pos[2] > 0.05 and ball_in,
            "on_platform": on_platform and ball_in,
            "placed": success_now,
        }
        return {"success_now": success_now, "stages": stages, "distance": distance, "height": float(pos[2]),
                "hands_to_bucket": hands, "ball_in": ball_in, "on_platform": on_platform, "upright": upright,
                "tipped": tilt > TIPPED}  # fmt: skip

    def compute_reward(self, evaluation: dict, success: bool) -> float:
        """Staged, in [0, 1]: reach (0.15), lift (0.2 x height / 0.25 m), move (0.3 x fraction of the start
        distance covered), on the platform upright (0.2), and static (0.15); halved while tipped or with
        the ball out."""
        if success:
            return 1.0
        reach = 1.0 - np.tanh(5.0 * evaluation["hands_to_bucket"])
        lift = min(max(evaluation["height"], 0.0) / LIFT_HEIGHT, 1.0)
        move = np.clip(1.0 - evaluation["distance"] / max(self._start_distance, 1e-6), 0.0, 1.0)
        placed = float(evaluation["on_platform"] and evaluation["upright"])
        reward = (
            0.15 * reach + 0.2 * lift + 0.3 * move + 0.2 * placed + 0.15 * float(evaluation["success_now"])
        )
        if evaluation["tipped"] or not evaluation["ball_in"]:
            reward *= 0.5
        return float(reward)

    def task_info(self, evaluation: dict | None) -> dict:
        return {"bucket": self.bucket.name, "distance": self.bucket_distance(), "tilt": self.bucket_tilt(),
                "ball_in_bucket": self.ball_in_bucket()}  # fmt: skip

    # ---- observation hooks --------------------------------------------------------------------------
    def goal_position(self) -> np.ndarray:
        return GOAL

    def privileged_extras(self, world_to_base: np.ndarray) -> np.ndarray:
        ball = world_to_base @ (self.data.xpos[self._ball] - self.bucket_pos())
        angular, linear = np.split(self.body_velocity(self._shell), 2)
        velocity = np.concatenate([world_to_base @ linear, world_to_base @ angular])
        return np.concatenate([ball, velocity, [float(self.ball_in_bucket())]])

    def target_pose(self) -> np.ndarray:
        d = self.data
        return np.concatenate([d.xpos[self._shell], d.xquat[self._shell]])


__all__ = ["MoveBucketEnv"]
