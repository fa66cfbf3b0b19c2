"""What the mobile-manipulation tasks share: the scene's room, the robot, one compiled model per object.

A mobile task (cabinets, chair, bucket) has one procedural object per episode; each object's scene
(room + object + robot) is compiled once and cached (the 32 most recently used), so a reset only switches
models. The robot is the
mobile manipulator of ``mobile_robot.py`` with as many arms as the task's action groups name, and the
frames ``world``, ``base`` and one ``ee`` per arm (``ee`` for one arm, ``ee_left`` / ``ee_right`` for
two); a task adds its ``target`` frame, its object and its success conditions.
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np
from dm_control import mjcf

from fm_il.envs.base import PointCloudTaskEnv
from fm_il.envs.mobile_robot import (
    BASE_JOINTS,
    CAMERA_MOUNTS,
    LIFT_JOINT,
    MobileRobot,
    MobileRobotLayout,
    build_mobile_robot,
    mobile_action_groups,
    mobile_state_layout,
)
from fm_il.envs.procedural import SceneCache, split_sizes
from fm_il.kinematics import RobotKinematics, compile_alone

WORLD_POSE = np.array([0, 0, 0, 1, 0, 0, 0], dtype=np.float64)

# The dual-arm tasks' state ends with the goal relative to the base, as the paper's (MobileTaskEnv reads it).
GOAL_IN_BASE_STATE = ("goal in the base frame (forward, left)", 2)
DUAL_ARM_TASK = dict(  # the TaskSpec fields both dual-arm tasks share
    robot_type="mobile_dual_jaco",
    mobile=True,
    action_groups=mobile_action_groups(2),
    frames=("world", "base", "ee_left", "ee_right", "target"),
    state_layout=mobile_state_layout(2) + (GOAL_IN_BASE_STATE,),
)


def mobile_room(name: str, floor_friction: float = 1.0) -> mjcf.RootElement:
    """The room every mobile task starts from: options, light and floor (the task adds its object and a
    ``viewer`` camera; ``MobileTaskEnv.load_scene`` adds the robot)."""
    root = mjcf.RootElement(model=name)
    root.compiler.angle = "radian"
    root.option.timestep = PointCloudTaskEnv.sim_timestep
    root.option.integrator = "implicitfast"  # stiff velocity actuators on the base
    root.visual.quality.shadowsize = 0
    root.visual.headlight.ambient = [0.4, 0.4, 0.4]
    root.worldbody.add("light", pos=[0, 0, 3.0], dir=[0, 0, -1], castshadow=False)
    root.worldbody.add("geom", name="floor", type="plane", size=[6, 6, 0.1], rgba=[0.35, 0.35, 0.38, 1],
                       friction=[floor_friction, 0.005, 0.0001])  # fmt: skip
    return root


class MobileTaskEnv(PointCloudTaskEnv):
    """Base of the mobile tasks: subclasses build the scene for an object and run the episode."""

    render_camera = "viewer"
    head_height: float = CAMERA_MOUNTS["head"]  # the head rig's height (PushChair: 2 m, as ManiSkill 1)

    def __init__(
        self, split: str = "train", camera_mount: str = "head", train_objects: int | None = None, **kwargs
    ):
        self.camera_mount = (
            camera_mount  # before the base's __init__: an RGB-D space reads the robot's joints
        )
        self.layout = MobileRobotLayout(n_arms=self.n_arms, camera_mount=camera_mount)
        super().__init__(**kwargs)
        self.split = split
        # the object family's split sizes (train_objects: more or fewer training objects, fm_il.envs.procedural)
        self.object_split_sizes = split_sizes(self.task_spec.split_sizes, train_objects)
        self._models: SceneCache[tuple[mujoco.MjModel, mujoco.MjData]] = SceneCache()

    @property
    def n_arms(self) -> int:
        return sum(group.endswith("arm") for group in self.task_spec.action_groups)

    @property
    def camera_names(self) -> tuple[str, ...]:
        return self.layout.camera_names

    def build_robot(self) -> mjcf.RootElement:
        head = self.head_height if self.camera_mount == "head" else None
        return build_mobile_robot(self.n_arms, self.camera_mount, head_height=head)

    def robot_kinematics(self) -> RobotKinematics:
        """Odometry (the base's planar joints), the lift, each arm's joints and fingers -> the base, the
        hands and the head cameras."""
        model = compile_alone(self.build_robot())
        robot, layout = MobileRobot(model, self.layout), self.layout
        joints = (*BASE_JOINTS, LIFT_JOINT, *(j for side in layout.sides for j in layout.arm_joints(side)),
                  *(j for side in layout.sides for j in layout.finger_joints(side)))  # fmt: skip

        def frames(model: mujoco.MjModel, data: mujoco.MjData) -> dict[str, np.ndarray]:
            hands = {
                ("ee" if not side else f"ee_{side.rstrip('_')}"): robot.ee_pose(data, side)
                for side in layout.sides
            }
            return {"base": robot.base_pose(data), **hands}

        return RobotKinematics(model, joints, frames, cameras=self.camera_names)

    def load_scene(self, key: str, build: Callable[[], mjcf.RootElement]) -> bool:
        """Switch to the compiled scene ``key``: on first use ``build()`` gives the room with the task's
        object (``mobile_room`` + object + viewer camera) and the robot is attached to it. Returns whether
        the model changed (the task then re-reads its ids)."""

        def compile_scene() -> tuple[mujoco.MjModel, mujoco.MjData]:
            root = build()
            root.worldbody.attach(self.build_robot())
            model = mujoco.MjModel.from_xml_string(root.to_xml_string(), root.get_assets())
            return model, mujoco.MjData(model)

        model, data = self._models.get_or_build(key, compile_scene)
        if model is self.model:
            return False
        self._use_model(model, data)
        self.robot = MobileRobot(model, self.layout)
        self._finger_geoms = {
            g for g in range(model.ngeom) if "jaco_hand/b_finger" in model.body(model.geom_bodyid[g]).name
        }  # finger and finger-tip links of every hand
        return True

    # ---- control ------------------------------------------------------------------------------------
    def set_action(self, action: np.ndarray) -> None:
        self.robot.set_action(action)

    def update_controls(self) -> None:
        self.robot.update_controls(self.data)

    # ---- quantities tasks read ----------------------------------------------------------------------
    def tcp_pos(self, side: str = "") -> np.ndarray:
        return self.data.site_xpos[self.robot.tcp[side]].copy()

    def fingers_touching(self, geoms: set[int] | np.ndarray) -> int:
        """How many finger links (of any hand) are in contact with one of ``geoms``."""
        geoms = set(np.asarray(list(geoms)).tolist())
        fingers = set()
        for g1, g2 in self.data.contact.geom[: self.data.ncon].tolist():
            if g1 in self._finger_geoms and g2 in geoms:
                fingers.add(self.model.geom_bodyid[g1])
            elif g2 in self._finger_geoms and g1 in geoms:
                fingers.add(self.model.geom_bodyid[g2])
        return len(fingers)

    def body_velocity(self, body: int) -> np.ndarray:
        """(angular xyz, linear xyz) velocity of a body in the world frame (MuJoCo's order)."""
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_BODY, body, vel, 0)
        return vel

    def body_speed(self, body: int) -> tuple[float, float]:
        """(linear, angular) speed of a body in the world."""
        vel = self.body_velocity(body)
        return float(np.linalg.norm(vel[3:])), float(np.linalg.norm(vel[:3]))

    def body_tilt(self, body: int) -> float:
        """Angle between a body's up axis and the world's."""
        return float(np.arccos(np.clip(self.data.xmat[body][8], -1.0, 1.0)))

    # ---- observation hooks --------------------------------------------------------------------------
    def robot_state(self) -> np.ndarray:
        """The robot's state, then the goal in the base frame where the task's state layout has it."""
        state = self.robot.state(self.data)
        if GOAL_IN_BASE_STATE in self.task_spec.state_layout:
            state = np.concatenate([state, self.goal_in_base_frame()])
        return state

    def goal_in_base_frame(self) -> np.ndarray:
        """The goal's (forward, left) offset from the base (``GOAL_IN_BASE_STATE``)."""
        x, y, yaw = self.data.qpos[self.robot.base.qpos]
        c, s = np.cos(yaw), np.sin(yaw)
        dx, dy = self.goal_position()[:2] - (x, y)
        return np.array([c * dx + s * dy, -s * dx + c * dy])

    def target_pose(self) -> np.ndarray:
        """(x, y, z, qw, qx, qy, qz) of the task's target part."""
        raise NotImplementedError

    def frame_poses(self) -> dict[str, np.ndarray]:
        d = self.data
        poses = {"world": WORLD_POSE, "base": self.robot.base_pose(d)}
        for side in self.layout.sides:
            poses["ee" if not side else f"ee_{side.rstrip('_')}"] = self.robot.ee_pose(d, side)
        poses["target"] = self.target_pose()
        return poses
