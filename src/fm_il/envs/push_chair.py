"""PushChair-v0: the dual-arm mobile robot pushes a swivel chair onto a marked spot on the floor.

As ManiSkill 1 (``../shared/notes/maniskill1-tasks.md``), with its deviations listed here:

* Scene: one procedural swivel chair (``chairs.py``: seat and back turning on the column, casters with
  free-spinning wheels) on a low-friction floor (0.1; the wheels' rubber 1); the goal is a marked disc of
  the success radius at the origin (seen in videos; below the ground cut of the cloud, like the floor).
  The robot is ``mobile_robot.py``'s with two Jaco arms and the head rig at 2 m, as ManiSkill's.
* Episode: a random chair of the split; the seat-support (swivel) joint's friction ~ U(0.05, 0.15),
  damping ~ U(5, 15); the casters' swivels and the wheels get friction ~ U(0.02, 0.1) N m and damping
  ~ U(0, 0.01) N m s. (ManiSkill's "other joints": friction U(0, 0.1), damping U(0, 0.5). The friction's
  lower end is raised to a caster's rolling resistance on a hard floor, about 3 % of the load: without
  it a pushed chair coasts on for metres and is never static. A wheel damping of 0.5 N m s would brake a
  3 cm wheel with 170 N at walking pace, so the chair would slide instead of roll: 1 / 50 of it.) The chair 0.8-1.2 m from the goal, its seat turned within
  +-0.4 pi of facing the goal, the star base and the casters at random angles. The robot 1.0-1.4 m
  behind the chair's column (ManiSkill: 0.8-1.2 m behind the chair; fm-il's back rest stands up to 0.3 m
  behind the column and the arms' rest pose reaches 0.6 m ahead, so the distance is measured from the
  back rest), on a bearing within +-0.1 pi of the seat's backward direction, facing the chair with
  +-0.05 pi yaw noise.
* Success: the chair's column within 0.15 m of the goal (in the floor plane), the seat tilted < 0.05 pi,
  the seat static (<= 0.1 m/s, <= 0.2 rad/s), for 10 consecutive steps.
* Dense staged reward in [0, 1]: reach the back rest with the hands, push the chair toward the goal
  (fraction of the start distance covered), be there still; halved while the chair is tilted.
* Observation: ``goal_pos`` is the goal spot (on the floor); the state ends with the goal in the base
  frame (forward, left), as the paper's. Target frame: the chair seat. Segmentation: seat (the part that
  swivels: seat, back, arm rests), chair base (star base, legs, casters), robot.
"""

from __future__ import annotations

import mujoco
import numpy as np
from dm_control import mjcf

from fm_il.envs.chairs import ChairSpec, build_chair, chair_split
from fm_il.envs.mobile_task import DUAL_ARM_TASK, MobileTaskEnv, mobile_room
from fm_il.pointcloud import REMOVED
from fm_il.se3 import yaw_to_quat
from fm_il.tasks import TaskSpec, register_task

GOAL = np.zeros(3)
GOAL_RADIUS = 0.15
MAX_TILT = 0.05 * np.pi
STATIC_LINEAR, STATIC_ANGULAR = 0.1, 0.2  # m/s, rad/s
REACH_RADIUS = 0.05  # a hand within this of the back rest: "reach"
FLOOR_FRICTION = 0.1
CHAIR_DISTANCE = (0.8, 1.2)
CHAIR_FACING_NOISE = 0.4 * np.pi
ROBOT_DISTANCE = (1.0, 1.4)
ROBOT_BEARING = 0.1 * np.pi
ROBOT_YAW_NOISE = 0.05 * np.pi
SEAT_FRICTION, SEAT_DAMPING = (0.05, 0.15), (5.0, 15.0)
WHEEL_FRICTION, WHEEL_DAMPING = (0.02, 0.1), (0.0, 0.01)


def point_to_box_distance(point: np.ndarray, centre: np.ndarray, rot: np.ndarray, half: np.ndarray) -> float:
    """Euclidean distance from ``point`` to a box (0 inside it)."""
    local = rot.T @ (point - centre)
    return float(np.linalg.norm(np.maximum(np.abs(local) - half, 0.0)))


PUSH_CHAIR = TaskSpec(
    name="PushChair-v0",
    expert="fm_il.experts.push_chair:PushChairExpert",
    description="Push the swivel chair onto the marked spot on the floor.",
    seg_classes=("seat", "chair_base", "robot"),
    stages=("reach", "halfway", "at_goal", "hold"),
    objects=(20, 10),
    privileged_extras=(("seat velocity (linear, angular)", 6), ("seat tilt", 1)),
    **DUAL_ARM_TASK,
)


@register_task(PUSH_CHAIR)
class PushChairEnv(MobileTaskEnv):
    camera_resolution = (48, 120)
    # Seen from the 2 m head the star base's legs are 1-2 rays thick at 48 x 120: a fovea over them.
    fovea_class = "chair_base"
    head_height = 2.0

    def __init__(self, split: str = "train", camera_mount: str = "head", **kwargs):
        super().__init__(split=split, camera_mount=camera_mount, **kwargs)
        self.chairs = chair_split(split, self.object_split_sizes)
        self.chair: ChairSpec | None = None

    # ---- scene ------------------------------------------------------------------------------------
    def build_scene(self, chair: ChairSpec) -> mjcf.RootElement:
        root = mobile_room("push_chair", floor_friction=FLOOR_FRICTION)
        root.worldbody.add("geom", name="goal", type="cylinder", size=[GOAL_RADIUS, 0.0005], pos=[*GOAL[:2], 0.0005],
                           rgba=[0.2, 0.8, 0.3, 1], contype=0, conaffinity=0)  # fmt: skip
        root.worldbody.attach(build_chair(chair)).add("freejoint")
        root.worldbody.add("camera", name="viewer", pos=[0.0, -2.9, 3.0], fovy=60,
                           xyaxes=[1, 0, 0, 0, 0.7071, 0.7071])  # fmt: skip
        return root

    def geom_class(self, model: mujoco.MjModel) -> np.ndarray:
        """seat, chair base, robot; the floor and the goal marker removed."""
        classes = np.full(model.ngeom, REMOVED, dtype=np.int64)
        for g in range(model.ngeom):
            body = model.body(model.geom_bodyid[g]).name
            if body == "chair/seat":
                classes[g] = self.class_id("seat")
            elif body.startswith("chair/"):
                classes[g] = self.class_id("chair_base")
            elif body.startswith("robot/"):
                classes[g] = self.class_id("robot")
        return classes

    def _load_chair(self, chair: ChairSpec) -> None:
        self.chair = chair
        if not self.load_scene(chair.name, lambda: self.build_scene(chair)):
            return
        m = self.model
        frame = m.body("chair/").id
        self._chair_qpos = m.jnt_qposadr[m.body_jntadr[frame]]
        self._seat_body = m.body("chair/seat").id
        self._seat_joint = m.joint("chair/seat_joint").id
        self._wheel_joints = [
            m.joint(f"chair/{part}_{k}").id for k in range(chair.n_legs) for part in ("caster", "wheel")
        ]
        self._caster_qpos = [m.jnt_qposadr[m.joint(f"chair/caster_{k}").id] for k in range(chair.n_legs)]
        self._back = m.geom("chair/back_rest").id
        self._chair_geoms = np.flatnonzero(
            np.isin(self._geom_class, [self.class_id("seat"), self.class_id("chair_base")])
        )

    # ---- episode ------------------------------------------------------------------------------------
    def initialize_episode(self, rng: np.random.Generator, options: dict) -> None:
        idx = options.get("chair_index")
        idx = int(rng.integers(len(self.chairs))) if idx is None else int(idx)
        self._load_chair(self.chairs[idx])
        self.seed_point_sampling(int(rng.integers(2**31)))
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        seat_dof = m.jnt_dofadr[self._seat_joint]
        m.dof_frictionloss[seat_dof] = rng.uniform(*SEAT_FRICTION)
        m.dof_damping[seat_dof] = rng.uniform(*SEAT_DAMPING)
        for j in self._wheel_joints:
            m.dof_frictionloss[m.jnt_dofadr[j]] = rng.uniform(*WHEEL_FRICTION)
            m.dof_damping[m.jnt_dofadr[j]] = rng.uniform(*WHEEL_DAMPING)
        bearing = rng.uniform(-np.pi, np.pi)
        chair_xy = GOAL[:2] + rng.uniform(*CHAIR_DISTANCE) * np.array([np.cos(bearing), np.sin(bearing)])
        to_goal = np.arctan2(*(GOAL[:2] - chair_xy)[::-1])
        facing = to_goal + rng.uniform(-CHAIR_FACING_NOISE, CHAIR_FACING_NOISE)
        base_yaw = rng.uniform(-np.pi, np.pi)
        d.qpos[self._chair_qpos : self._chair_qpos + 3] = [*chair_xy, 0.0]
        d.qpos[self._chair_qpos + 3 : self._chair_qpos + 7] = yaw_to_quat(base_yaw)
        d.qpos[m.jnt_qposadr[self._seat_joint]] = np.angle(np.exp(1j * (facing - base_yaw)))
        d.qpos[self._caster_qpos] = rng.uniform(-np.pi, np.pi, size=len(self._caster_qpos))
        behind = facing + np.pi + rng.uniform(-ROBOT_BEARING, ROBOT_BEARING)
        robot_xy = chair_xy + rng.uniform(*ROBOT_DISTANCE) * np.array([np.cos(behind), np.sin(behind)])
        yaw = np.arctan2(*(chair_xy - robot_xy)[::-1]) + rng.uniform(-ROBOT_YAW_NOISE, ROBOT_YAW_NOISE)
        self.robot.reset_pose(d, robot_xy, yaw)
        mujoco.mj_forward(m, d)
        self._start_distance = self.chair_distance()

    # ---- task quantities -----------------------------------------------------------------------------
    def chair_xy(self) -> np.ndarray:
        """Where the column stands (the seat body's origin, projected on the floor)."""
        return self.data.xpos[self._seat_body][:2].copy()

    def chair_velocity(self) -> np.ndarray:
        """The column's velocity in the floor plane."""
        return self.body_velocity(self._seat_body)[3:5]

    def chair_distance(self) -> float:
        return float(np.linalg.norm(self.chair_xy() - GOAL[:2]))

    def seat_tilt(self) -> float:
        """Angle between the seat's up axis and the world's."""
        return self.body_tilt(self._seat_body)

    def hands_to_back(self) -> float:
        """The nearer hand's distance to the back rest."""
        d, g = self.data, self._back
        centre, rot, half = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3), self.model.geom_size[g]
        return min(point_to_box_distance(self.tcp_pos(side), centre, rot, half) for side in self.layout.sides)

    # ---- evaluation and reward -----------------------------------------------------------------------
    def evaluate(self) -> dict:
        distance, tilt = self.chair_distance(), self.seat_tilt()
        linear, angular = self.body_speed(self._seat_body)
        at_goal = distance <= GOAL_RADIUS
        upright = tilt < MAX_TILT
        static = linear <= STATIC_LINEAR and angular <= STATIC_ANGULAR
        success_now = bool(at_goal and upright and static)
        hands = self.hands_to_back()
        stages = {
            "reach": hands < REACH_RADIUS,
            "halfway": distance <= self._start_distance / 2,
            "at_goal": success_now,
        }
        return {"success_now": success_now, "stages": stages, "distance": distance, "tilt": tilt,
                "hands_to_back": hands, "at_goal": at_goal, "upright": upright, "linear": linear}  # fmt: skip

    def compute_reward(self, evaluation: dict, success: bool) -> float:
        """Staged, in [0, 1]: reach (0.2), push (0.5 x fraction of the start distance covered), at the goal
        and slow (0.2), at the goal and static (0.1); halved while tilted."""
        if success:
            return 1.0
        reach = 1.0 - np.tanh(5.0 * evaluation["hands_to_back"])
        push = np.clip(1.0 - evaluation["distance"] / max(self._start_distance, 1e-6), 0.0, 1.0)
        settle = float(evaluation["at_goal"]) * (1.0 - np.tanh(5.0 * evaluation["linear"]))
        reward = 0.2 * reach + 0.5 * push + 0.2 * settle + 0.1 * float(evaluation["success_now"])
        return float(reward if evaluation["upright"] else 0.5 * reward)

    def task_info(self, evaluation: dict | None) -> dict:
        return {"chair": self.chair.name, "distance": self.chair_distance(), "tilt": self.seat_tilt()}

    # ---- observation hooks --------------------------------------------------------------------------
    def goal_position(self) -> np.ndarray:
        return GOAL

    def privileged_extras(self, world_to_base: np.ndarray) -> np.ndarray:
        angular, linear = np.split(self.body_velocity(self._seat_body), 2)
        return np.concatenate([world_to_base @ linear, world_to_base @ angular, [self.seat_tilt()]])

    def target_pose(self) -> np.ndarray:
        d = self.data
        return np.concatenate([d.xpos[self._seat_body], d.xquat[self._seat_body]])


__all__ = ["PushChairEnv"]
