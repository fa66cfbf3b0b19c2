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

from fm_il.envs.base import PointCloudTaskEnv
from fm_il.envs.cabinets import CabinetSpec, build_cabinet, cabinet_split
from fm_il.envs.mobile_robot import MobileRobot, MobileRobotLayout, build_mobile_robot
from fm_il.pointcloud import REMOVED
from fm_il.tasks import OPEN_CABINET_DOOR, OPEN_CABINET_DRAWER, TaskSpec

OPEN_FRACTION = 0.9
STATIC_LINEAR, STATIC_ANGULAR = 0.1, 1.0  # m/s, rad/s
REACH_RADIUS = 0.05  # tool within this of the handle: "reach"
ROBOT_DISTANCE = (1.6, 1.8)
ROBOT_BEARING = 0.1 * np.pi
ROBOT_YAW_NOISE = 0.05 * np.pi
TARGET_FRICTION = (0.05, 0.15)
TARGET_DAMPING = (5.0, 20.0)


def build_scene(cabinet: CabinetSpec, camera_mount: str = "head") -> mjcf.RootElement:
    root = mjcf.RootElement(model="open_cabinet")
    root.compiler.angle = "radian"
    root.option.timestep = PointCloudTaskEnv.sim_timestep
    root.option.integrator = "implicitfast"  # stiff velocity actuators on the base
    root.visual.quality.shadowsize = 0
    root.visual.headlight.ambient = [0.4, 0.4, 0.4]
    root.worldbody.add("light", pos=[0, 0, 3.0], dir=[0, 0, -1], castshadow=False)
    root.worldbody.add("geom", name="floor", type="plane", size=[6, 6, 0.1], rgba=[0.35, 0.35, 0.38, 1])
    root.worldbody.add("site", name="cabinet_mount", pos=[0, 0, 0]).attach(build_cabinet(cabinet))
    root.worldbody.attach(build_mobile_robot(n_arms=1, camera_mount=camera_mount))
    root.worldbody.add("camera", name="viewer", pos=[2.6, -2.2, 2.0], fovy=45,
                       xyaxes=[0.646, 0.763, 0.0, -0.33, 0.28, 0.9])  # fmt: skip
    return root


class OpenCabinetEnv(PointCloudTaskEnv):
    """Shared by the door and drawer tasks; ``part_kind`` says which parts are targets."""

    part_kind: str = ""
    camera_resolution = (48, 120)
    # At 48 x 120 rays per camera a handle 1.7 m away is 1-3 rays: the cameras see it through a 32 x 32 fovea.
    fovea_class = "handle"
    render_camera = "viewer"

    def __init__(self, split: str = "train", camera_mount: str = "head", **kwargs):
        super().__init__(**kwargs)
        self.split = split
        self.camera_mount = camera_mount
        self.layout = MobileRobotLayout(n_arms=1, camera_mount=camera_mount)
        self.cabinets = cabinet_split(self.part_kind, split)
        self._models: dict[str, tuple[mujoco.MjModel, mujoco.MjData]] = {}
        self.cabinet: CabinetSpec | None = None
        self.target = 0

    @property
    def camera_names(self) -> tuple[str, ...]:
        return self.layout.camera_names

    # ---- scene ------------------------------------------------------------------------------------
    def _load_cabinet(self, cabinet: CabinetSpec) -> None:
        if cabinet.name not in self._models:
            root = build_scene(cabinet, self.camera_mount)
            model = mujoco.MjModel.from_xml_string(root.to_xml_string(), root.get_assets())
            self._models[cabinet.name] = (model, mujoco.MjData(model))
        model, data = self._models[cabinet.name]
        if model is self.model:
            return
        self.cabinet = cabinet
        self.target = cabinet.part_indices(self.part_kind)[0]  # geom_class reads it; the episode picks one
        self._use_model(model, data)
        self.robot = MobileRobot(model, self.layout)

    def _part_prefix(self, index: int) -> str:
        return f"cabinet/{self.cabinet.parts[index].name(index)}"

    def geom_class(self, model: mujoco.MjModel) -> np.ndarray:
        """handle (0), target link (1), robot (2), other cabinet parts (3); the floor removed."""
        classes = np.full(model.ngeom, 3, dtype=np.int64)
        target = self._part_prefix(self.target)
        for g in range(model.ngeom):
            geom, body = model.geom(g).name, model.body(model.geom_bodyid[g]).name
            if geom == "floor":
                classes[g] = REMOVED
            elif body.startswith("robot/"):
                classes[g] = 2
            elif geom.startswith(f"{target}_handle"):
                classes[g] = 0
            elif body == target:
                classes[g] = 1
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
        self._handle_geoms = np.flatnonzero(self._geom_class == 0)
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
        self._finger_geoms = {
            g for g in range(m.ngeom) if "jaco_hand/b_finger" in m.body(m.geom_bodyid[g]).name
        }  # finger and finger-tip links

    # ---- control ------------------------------------------------------------------------------------
    def set_action(self, action: np.ndarray) -> None:
        self.robot.set_action(action)

    def update_controls(self) -> None:
        self.robot.update_controls(self.data)

    # ---- task quantities -----------------------------------------------------------------------------
    @property
    def open_amount(self) -> float:
        """The target joint's position as a fraction of its range (0 closed, 1 fully open)."""
        return float(self.data.qpos[self._target_qpos] / self.model.jnt_range[self._target_joint, 1])

    def tcp_pos(self) -> np.ndarray:
        return self.data.site_xpos[self.robot.tcp[""]].copy()

    def handle_pos(self) -> np.ndarray:
        return self.data.geom_xpos[self._handle_grip].copy()

    def fingers_on_handle(self) -> int:
        pairs = self.data.contact.geom[: self.data.ncon]
        fingers = set()
        for g1, g2 in pairs.tolist():
            if g1 in self._finger_geoms and g2 in self._handle_geoms:
                fingers.add(self.model.geom_bodyid[g1])
            elif g2 in self._finger_geoms and g1 in self._handle_geoms:
                fingers.add(self.model.geom_bodyid[g2])
        return len(fingers)

    def target_speed(self) -> tuple[float, float]:
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_BODY, self._target_body, vel, 0)
        return float(np.linalg.norm(vel[3:])), float(np.linalg.norm(vel[:3]))

    # ---- evaluation and reward -----------------------------------------------------------------------
    def evaluate(self) -> dict:
        linear, angular = self.target_speed()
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
    def robot_state(self) -> np.ndarray:
        return self.robot.state(self.data)

    def goal_position(self) -> np.ndarray:
        return self.goal

    def frame_poses(self) -> dict[str, np.ndarray]:
        d = self.data
        target_quat = d.xquat[self._target_body]
        return {
            "world": np.array([0, 0, 0, 1, 0, 0, 0], dtype=np.float64),
            "base": self.robot.base_pose(d),
            "ee": self.robot.ee_pose(d, ""),
            "target": np.concatenate([d.geom_xpos[self._handle_grip], target_quat]),
        }


class OpenCabinetDoorEnv(OpenCabinetEnv):
    task_spec: TaskSpec = OPEN_CABINET_DOOR
    part_kind = "door"


class OpenCabinetDrawerEnv(OpenCabinetEnv):
    task_spec: TaskSpec = OPEN_CABINET_DRAWER
    part_kind = "drawer"


__all__ = ["OpenCabinetDoorEnv", "OpenCabinetDrawerEnv"]
