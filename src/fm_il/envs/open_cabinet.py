"""OpenCabinetDoor-v0 and OpenCabinetDrawer-v0: the single-arm mobile robot opens one door or drawer.

As ManiSkill 1 (``../shared/notes/maniskill1-tasks.md``), with its deviations listed here:

* Scene: one procedural cabinet (``cabinets.py``) fixed on the floor at the origin, its front facing +x;
  the mobile robot of ``mobile_robot.py`` (one Jaco arm; ManiSkill: a Panda).
* Episode: a random cabinet of the split, a random door (drawer) of it as the target; the target joint's
  friction ~ U(0.05, 0.15) and damping ~ U(5, 20) (the other parts keep their build values); all parts
  closed. The robot starts 1.6-1.8 m from the cabinet centre on a bearing within +-0.1 pi of the front
  normal, facing the cabinet with +-0.05 pi yaw noise, lift at its lowest, the arm in its rest pose.
  (ManiSkill measures the 1.6-1.8 m from a point 0.8 m in front of its cabinets; fm-il's cabinets are
  smaller, so the distance is measured from the cabinet itself.)
* Success: the target joint at >= 90 % of its range and the target link static (<= 0.1 m/s,
  <= 1 rad/s), for 10 consecutive steps.
* Dense staged reward in [0, 1]: reach the handle, grasp it (two fingers touching), open (fraction of
  the range), a bonus while open enough and static.
* Observation: ``goal_pos`` is where the target handle is at 90 % open (the point it must reach; the
  cloud says where it is now); the target frame is the handle's (its grip geom's position, the target
  link's orientation). Segmentation: handle (the target's), target link, robot, other cabinet parts.
"""

from __future__ import annotations

import mujoco
import numpy as np
from dm_control import mjcf

from fm_il.envs.cabinets import CabinetSpec, build_cabinet, cabinet_split
from fm_il.envs.mobile_robot import mobile_action_groups, mobile_state_layout
from fm_il.envs.mobile_task import MobileTaskEnv, mobile_room
from fm_il.pointcloud import REMOVED
from fm_il.target_estimate import TargetEstimate
from fm_il.tasks import TaskSpec, register_task

OPEN_FRACTION = 0.9
STATIC_LINEAR, STATIC_ANGULAR = 0.1, 1.0  # m/s, rad/s
REACH_RADIUS = 0.05  # tool within this of the handle: "reach"
ROBOT_DISTANCE = (1.6, 1.8)
ROBOT_BEARING = 0.1 * np.pi
ROBOT_YAW_NOISE = 0.05 * np.pi
TARGET_FRICTION = (0.05, 0.15)
TARGET_DAMPING = (5.0, 20.0)


class OpenCabinetEnv(MobileTaskEnv):
    """Shared by the door and drawer tasks; ``part_kind`` says which parts are targets."""

    part_kind: str = ""
    camera_resolution = (48, 120)
    # At 48 x 120 rays per camera a handle 1.7 m away is 1-3 rays: the cameras see it through a 32 x 32 fovea.
    fovea_class = "handle"

    def __init__(self, split: str = "train", camera_mount: str = "head", **kwargs):
        super().__init__(split=split, camera_mount=camera_mount, **kwargs)
        self.cabinets = cabinet_split(self.part_kind, split, self.object_split_sizes)
        self.cabinet: CabinetSpec | None = None
        self.target = 0

    # ---- scene ------------------------------------------------------------------------------------
    def build_scene(self, cabinet: CabinetSpec) -> mjcf.RootElement:
        root = mobile_room("open_cabinet")
        root.worldbody.add("site", name="cabinet_mount", pos=[0, 0, 0]).attach(build_cabinet(cabinet))
        root.worldbody.add("camera", name="viewer", pos=[2.6, -2.2, 2.0], fovy=45,
                           xyaxes=[0.646, 0.763, 0.0, -0.33, 0.28, 0.9])  # fmt: skip
        return root

    def _load_cabinet(self, cabinet: CabinetSpec) -> None:
        if cabinet is not self.cabinet:
            self.cabinet = cabinet  # geom_class reads it
            self.target = cabinet.part_indices(self.part_kind)[0]  # the episode picks one
        self.load_scene(cabinet.name, lambda: self.build_scene(cabinet))

    def _part_prefix(self, index: int) -> str:
        return f"cabinet/{self.cabinet.parts[index].name(index)}"

    def geom_class(self, model: mujoco.MjModel) -> np.ndarray:
        """handle, target link, robot, the other cabinet parts ("cabinet"); the floor removed."""
        classes = np.full(model.ngeom, self.class_id("cabinet"), dtype=np.int64)
        target = self._part_prefix(self.target)
        for g in range(model.ngeom):
            geom, body = model.geom(g).name, model.body(model.geom_bodyid[g]).name
            if geom == "floor":
                classes[g] = REMOVED
            elif body.startswith("robot/"):
                classes[g] = self.class_id("robot")
            elif geom.startswith(f"{target}_handle"):
                classes[g] = self.class_id("handle")
            elif body == target:
                classes[g] = self.class_id("target_link")
        return classes

    # ---- episode ------------------------------------------------------------------------------------
    def initialize_episode(self, rng: np.random.Generator, options: dict) -> None:
        idx = options.get("cabinet_index")
        idx = int(rng.integers(len(self.cabinets))) if idx is None else int(idx)
        self._load_cabinet(self.cabinets[idx])
        candidates = self.cabinet.part_indices(self.part_kind)
        part = options.get("part_index")
        self.target = int(candidates[int(rng.integers(len(candidates)))]) if part is None else int(part)
        if self.cabinet.parts[self.target].kind != self.part_kind:
            raise ValueError(f"part {self.target} of {self.cabinet.name} is not a {self.part_kind}")
        self.relabel_geoms()
        self.seed_point_sampling(int(rng.integers(2**31)))
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self._target_joint = m.joint(f"{self._part_prefix(self.target)}_joint").id
        self._target_qpos = m.jnt_qposadr[self._target_joint]
        self._target_dof = m.jnt_dofadr[self._target_joint]
        self._target_body = m.body(self._part_prefix(self.target)).id
        self._handle_grip = m.geom(f"{self._part_prefix(self.target)}_handle_grip").id
        self._handle_geoms = np.flatnonzero(self._geom_class == self.class_id("handle"))
        m.dof_frictionloss[self._target_dof] = rng.uniform(*TARGET_FRICTION)
        m.dof_damping[self._target_dof] = rng.uniform(*TARGET_DAMPING)
        self._open_at = OPEN_FRACTION * m.jnt_range[self._target_joint, 1]
        bearing = rng.uniform(-ROBOT_BEARING, ROBOT_BEARING)
        xy = rng.uniform(*ROBOT_DISTANCE) * np.array([np.cos(bearing), np.sin(bearing)])
        yaw = np.arctan2(-xy[1], -xy[0]) + rng.uniform(-ROBOT_YAW_NOISE, ROBOT_YAW_NOISE)
        self.robot.reset_pose(d, xy, yaw)
        # where the handle will be at 90 % open: the goal
        d.qpos[self._target_qpos] = self._open_at
        mujoco.mj_forward(m, d)
        self.goal = d.geom_xpos[self._handle_grip].copy()
        d.qpos[self._target_qpos] = 0.0
        mujoco.mj_forward(m, d)

    # ---- task quantities -----------------------------------------------------------------------------
    @property
    def open_amount(self) -> float:
        """The target joint's position as a fraction of its range (0 closed, 1 fully open)."""
        return float(self.data.qpos[self._target_qpos] / self.model.jnt_range[self._target_joint, 1])

    def handle_pos(self) -> np.ndarray:
        return self.data.geom_xpos[self._handle_grip].copy()

    def fingers_on_handle(self) -> int:
        return self.fingers_touching(self._handle_geoms)

    # ---- evaluation and reward -----------------------------------------------------------------------
    def evaluate(self) -> dict:
        linear, angular = self.body_speed(self._target_body)
        opened = self.data.qpos[self._target_qpos] >= self._open_at
        success_now = bool(opened and linear <= STATIC_LINEAR and angular <= STATIC_ANGULAR)
        tcp_to_handle = float(np.linalg.norm(self.tcp_pos() - self.handle_pos()))
        grasped = self.fingers_on_handle() >= 2
        stages = {
            "reach": tcp_to_handle < REACH_RADIUS,
            "grasp": grasped,
            "open_half": self.open_amount >= OPEN_FRACTION / 2,
            "open": success_now,
        }
        return {
            "success_now": success_now,
            "stages": stages,
            "tcp_to_handle": tcp_to_handle,
            "grasped": grasped,
        }

    def compute_reward(self, evaluation: dict, success: bool) -> float:
        """Staged, in [0, 1]: reach (0.2), grasp (0.2), opening (0.4 x fraction of 90 %), open and static (0.2)."""
        if success:
            return 1.0
        reach = 1.0 - np.tanh(5.0 * evaluation["tcp_to_handle"])
        opening = min(self.open_amount / OPEN_FRACTION, 1.0)
        static = float(evaluation["success_now"])
        return float(0.2 * reach + 0.2 * float(evaluation["grasped"]) + 0.4 * opening + 0.2 * static)

    def task_info(self, evaluation: dict | None) -> dict:
        return {"cabinet": self.cabinet.name, "target": self.cabinet.parts[self.target].name(self.target),
                "open_amount": self.open_amount}  # fmt: skip

    # ---- observation hooks --------------------------------------------------------------------------
    def goal_position(self) -> np.ndarray:
        return self.goal

    def privileged_extras(self, world_to_base: np.ndarray) -> np.ndarray:
        speed = self.data.qvel[self._target_dof] / self.model.jnt_range[self._target_joint, 1]
        return np.array([self.open_amount, speed, self.fingers_on_handle() / 3.0])

    def target_pose(self) -> np.ndarray:
        """The handle's grip position with the target link's orientation."""
        d = self.data
        return np.concatenate([d.geom_xpos[self._handle_grip], d.xquat[self._target_body]])


_CABINET = dict(
    robot_type="mobile_jaco",
    mobile=True,
    action_groups=mobile_action_groups(1),
    frames=("world", "base", "ee", "target"),
    seg_classes=("handle", "target_link", "robot", "cabinet"),
    state_layout=mobile_state_layout(1),
    stages=("reach", "grasp", "open_half", "open", "hold"),
    objects=(40, 15),
    privileged_extras=(("target joint: opening in [0, 1], velocity", 2), ("fingers on the handle / 3", 1)),
)
OPEN_CABINET_DOOR = TaskSpec(
    name="OpenCabinetDoor-v0",
    expert="fm_il.experts.open_cabinet:OpenCabinetExpert",
    description="Open the cabinet door with the marked handle.",
    **_CABINET,
)
OPEN_CABINET_DRAWER = TaskSpec(
    name="OpenCabinetDrawer-v0",
    expert="fm_il.experts.open_cabinet:OpenCabinetExpert",
    description="Open the cabinet drawer with the marked handle.",
    # the goal is where the target handle will be when open: the scene point nearest it is on that handle
    # (not so for a door: its goal lies on the swing's arc, nearer the hinge edge than the closed handle)
    target_estimate=TargetEstimate(reference="goal", radius=0.05, orient="face"),
    **_CABINET,
)


@register_task(OPEN_CABINET_DOOR)
class OpenCabinetDoorEnv(OpenCabinetEnv):
    part_kind = "door"
    fovea_rays = 40  # a door's handle is a thin vertical bar: 32 x 32 fovea rays leave some under 50 points


@register_task(OPEN_CABINET_DRAWER)
class OpenCabinetDrawerEnv(OpenCabinetEnv):
    part_kind = "drawer"


__all__ = ["OpenCabinetDoorEnv", "OpenCabinetDrawerEnv"]
