"""PickObject-v0: a fixed-base Kinova Jaco arm picks an object from a table and holds it at a goal.

Scene: a table, the Jaco arm and 3-finger hand that ship with dm_control (loaded from the installed
wheel, not copied), one procedurally generated object, a third-view depth camera. Action: a 3-DoF
delta for the tool centre point (the pinch site) plus a 1-DoF gripper command; a damped least-squares
IK controller at 100 Hz turns it into joint-velocity commands for the arm's velocity actuators.
Success: the object within 5 cm of the goal above the table and static, held for 0.5 s.
"""

from __future__ import annotations

import mujoco
import numpy as np
from dm_control import mjcf
from dm_control import mujoco as dm_mujoco
from dm_control.entities.manipulators.kinova import JacoArm, JacoHand
from dm_control.utils import inverse_kinematics

from fm_il import se3
from fm_il.envs.base import PointCloudTaskEnv, classify_geoms_by_body
from fm_il.envs.controllers import EndEffectorIK, GripperController, joint_indices
from fm_il.envs.objects import ObjectSpec, object_split
from fm_il.envs.procedural import SceneCache, split_sizes
from fm_il.kinematics import RobotKinematics, compile_alone
from fm_il.tasks import TaskSpec, register_task

TABLE_Z = 0.4  # height of the table top
ARM_MOUNT = np.array([0.0, 0.4, TABLE_Z])
OBJECT_XY_RANGE = 0.1  # objects spawn in [-r, r]^2 around the table centre
TCP_INIT_Z = (0.2, 0.3)  # initial tool height above the table
GOAL_Z = (0.15, 0.25)  # goal height above the table
MAX_TCP_DELTA = 0.02  # metres per control step at |action| = 1 (0.4 m/s)
TCP_BOUNDS = np.array([[-0.3, -0.3, TABLE_Z + 0.01], [0.3, 0.35, TABLE_Z + 0.5]])
SUCCESS_RADIUS = 0.05
STATIC_SPEED = 0.05  # m/s
DOWN_QUAT = np.array([0.0, 1.0, 0.0, 0.0])  # pinch site z axis (approach direction) pointing down
DOWN_ROT = se3.quat_to_matrix(DOWN_QUAT)
# Evaluation stages (PICK_OBJECT.stages, see ``evaluate``): reach within REACH_RADIUS, grasp, lift by
# LIFT_HEIGHT, at the goal and static, held there for the spec's hold_steps (the success condition).
REACH_RADIUS = 0.05
LIFT_HEIGHT = 0.03

ARM = "jaco_arm/"
HAND = "jaco_arm/jaco_hand/"
ARM_JOINTS = tuple(f"{ARM}joint_{i}" for i in range(1, 7))
FINGER_JOINTS = tuple(f"{HAND}finger_{i}" for i in range(1, 4))
TCP_SITE = f"{HAND}pinchsite"


# Fixed base: xy of the arm mount and its yaw (0); z kept at 0, as in the reference implementation.
BASE_POSE = np.array([ARM_MOUNT[0], ARM_MOUNT[1], 0, 1, 0, 0, 0], dtype=np.float64)


def site_pose(data: mujoco.MjData, site: int) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, data.site_xmat[site])
    return np.concatenate([data.site_xpos[site], quat])


def _look_at_xyaxes(pos: np.ndarray, target: np.ndarray) -> list[float]:
    """MuJoCo camera ``xyaxes`` for a camera at ``pos`` looking at ``target`` (cameras look along -z)."""
    fwd = (target - pos) / np.linalg.norm(target - pos)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    return [*right, *up]


def build_arm() -> mjcf.RootElement:
    """The Jaco arm with its hand (the pinch site as the tool centre point), to attach at ``ARM_MOUNT``."""
    arm, hand = JacoArm(), JacoHand(use_pinch_site_as_tcp=True)
    arm.attach(hand, arm.wrist_site)
    return arm.mjcf_model


def build_scene(obj: ObjectSpec) -> mjcf.RootElement:
    root = mjcf.RootElement(model="pick_object")
    root.option.timestep = PickObjectEnv.sim_timestep
    root.visual.quality.shadowsize = 0  # shadows make offscreen rendering ~10x slower on CPU
    root.visual.headlight.ambient = [0.4, 0.4, 0.4]
    root.worldbody.add("light", pos=[0, 0, 2.5], dir=[0, 0, -1], castshadow=False)
    root.worldbody.add("geom", name="floor", type="plane", size=[2, 2, 0.1], rgba=[0.35, 0.35, 0.38, 1])
    table = root.worldbody.add("body", name="table", pos=[0, 0.1, TABLE_Z - 0.02])
    table.add("geom", name="table_top", type="box", size=[0.5, 0.45, 0.02], rgba=[0.55, 0.42, 0.3, 1])
    for i, (x, y) in enumerate([(-0.45, -0.4), (0.45, -0.4), (-0.45, 0.4), (0.45, 0.4)]):
        table.add("geom", name=f"table_leg_{i}", type="box", size=[0.03, 0.03, (TABLE_Z - 0.04) / 2],
                  pos=[x, y, -(TABLE_Z - 0.04) / 2 - 0.02], rgba=[0.4, 0.3, 0.2, 1])  # fmt: skip

    root.worldbody.add("site", name="arm_mount", pos=ARM_MOUNT.tolist()).attach(build_arm())

    body = root.worldbody.add("body", name="object", pos=[0, 0, TABLE_Z + obj.half_height])
    body.add("freejoint", name="object_joint")
    volumes = []
    for i, part in enumerate(obj.parts):
        body.add("geom", name=f"object_geom_{i}", type=part.geom_type, size=list(part.size),
                 pos=list(part.pos), rgba=list(obj.rgba), friction=[obj.friction, 0.01, 0.001],
                 condim=4, solimp=[0.95, 0.99, 0.001], solref=[0.01, 1])  # fmt: skip
        volumes.append(float(np.prod(part.size)))
    # Split the object's mass over its parts by (rough) volume.
    for i, v in enumerate(volumes):
        body.find("geom", f"object_geom_{i}").mass = obj.mass * v / sum(volumes)
    body.add("site", name="object_centre", size=[0.005], group=4)

    cam_pos = np.array([0.0, -0.55, TABLE_Z + 0.5])
    root.worldbody.add("camera", name="third_view", pos=cam_pos.tolist(), fovy=45,
                       xyaxes=_look_at_xyaxes(cam_pos, np.array([0.0, 0.1, TABLE_Z + 0.1])))  # fmt: skip
    viewer_pos = np.array([0.9, -0.8, TABLE_Z + 0.8])
    root.worldbody.add("camera", name="viewer", pos=viewer_pos.tolist(), fovy=45,
                       xyaxes=_look_at_xyaxes(viewer_pos, np.array([0.0, 0.15, TABLE_Z + 0.1])))  # fmt: skip
    return root


def compile_scene(obj: ObjectSpec) -> dm_mujoco.Physics:
    root = build_scene(obj)
    return dm_mujoco.Physics.from_xml_string(root.to_xml_string(), root.get_assets())


PICK_OBJECT = TaskSpec(
    name="PickObject-v0",
    expert="fm_il.experts.pick_object:PickObjectExpert",
    description="Pick up the object and hold it at the goal position.",
    robot_type="kinova_jaco",
    action_groups={"arm": (0, 1, 2), "gripper": (3,)},
    frames=("world", "base", "ee", "target"),
    seg_classes=("object", "arm", "gripper"),
    robot_classes=("arm", "gripper"),
    state_layout=(
        ("sin of the 6 arm joints", 6),
        ("cos of the 6 arm joints", 6),
        ("arm joint velocities", 6),
        ("finger positions in [0, 1]", 3),
    ),  # fmt: skip
    stages=("reach", "grasp", "lift", "at_goal", "hold"),
    objects=(50, 20),
    privileged_extras=(("object velocity", 3), ("object grasped (two fingers on it)", 1)),
)


@register_task(PICK_OBJECT)
class PickObjectEnv(PointCloudTaskEnv):
    """Fixed-base arm, third-view camera; frames world, base, ee and target (the object)."""

    camera_names = ("third_view",)
    render_camera = "viewer"
    table_height = TABLE_Z

    def __init__(self, split: str = "train", train_objects: int | None = None, **kwargs):
        super().__init__(**kwargs)
        self.split = split
        self.objects = object_split(split, split_sizes(self.task_spec.split_sizes, train_objects))
        self._physics: dm_mujoco.Physics | None = None
        # One compiled model per object, per env instance (vector envs must not share MjData).
        self._physics_cache: SceneCache[dm_mujoco.Physics] = SceneCache()
        self.object_spec: ObjectSpec | None = None
        self._object_start_z = 0.0

    # ---- scene bookkeeping ------------------------------------------------------------------------
    def _load_object(self, spec: ObjectSpec) -> None:
        physics = self._physics_cache.get_or_build(spec.name, lambda: compile_scene(spec))
        if physics is self._physics:
            return
        self._physics = physics
        model, data = physics.model.ptr, physics.data.ptr
        self._use_model(model, data)
        self.object_spec = spec
        self._arm_qpos, self._arm_dof = joint_indices(model, ARM_JOINTS)
        self._tcp = model.site(TCP_SITE).id
        self._ik = EndEffectorIK(model, TCP_SITE, ARM_JOINTS, model.actuator_ctrlrange[: len(ARM_JOINTS), 1])
        self._gripper = GripperController(model, FINGER_JOINTS)
        self._tcp_target = self.tcp_pos
        self._obj_body = model.body("object").id
        self._obj_qpos = model.jnt_qposadr[model.joint("object_joint").id]
        self._obj_dof = model.jnt_dofadr[model.joint("object_joint").id]
        # Per geom: part of the object? which finger (1-3, 0: none)? (lookup tables for is_grasped)
        self._is_object_geom = model.geom_bodyid == self._obj_body
        self._finger_of_geom = np.zeros(model.ngeom, dtype=np.int64)
        for g in range(model.ngeom):
            name = model.body(model.geom_bodyid[g]).name
            for i in (1, 2, 3):
                if name in (f"{HAND}b_finger_{i}", f"{HAND}b_finger_tip_{i}"):
                    self._finger_of_geom[g] = i

    def geom_class(self, model: mujoco.MjModel) -> np.ndarray:
        rules = [
            ("object", self.class_id("object")),
            (HAND, self.class_id("gripper")),
            (ARM, self.class_id("arm")),
        ]
        return classify_geoms_by_body(model, rules, removed=("floor", "table"))

    # ---- episode ------------------------------------------------------------------------------------
    def initialize_episode(self, rng: np.random.Generator, options: dict) -> None:
        """A random object (or ``options["object_index"]``) at a random place and yaw on the table, a goal
        above it, the hand open and pointing down at a random height above the workspace."""
        idx = options.get("object_index")
        idx = int(rng.integers(len(self.objects))) if idx is None else int(idx)
        self._load_object(self.objects[idx])
        self.seed_point_sampling(int(rng.integers(2**31)))
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        xy = rng.uniform(-OBJECT_XY_RANGE, OBJECT_XY_RANGE, size=2)
        d.qpos[self._obj_qpos : self._obj_qpos + 3] = [
            xy[0],
            xy[1],
            TABLE_Z + self.object_spec.half_height + 1e-3,
        ]
        d.qpos[self._obj_qpos + 3 : self._obj_qpos + 7] = se3.yaw_to_quat(rng.uniform(-np.pi, np.pi))
        self.goal = np.array([xy[0], xy[1], TABLE_Z + rng.uniform(*GOAL_Z)])
        tcp_target = np.array([*rng.uniform(-0.1, 0.1, size=2), TABLE_Z + rng.uniform(*TCP_INIT_Z)])
        d.qpos[self._arm_qpos] = [-1.72, 3.5, 1.38, -0.33, 1.2, -0.48]  # a pose above the table
        d.qpos[self._gripper.qpos] = self._gripper.range[:, 0]
        mujoco.mj_forward(m, d)
        ik = inverse_kinematics.qpos_from_site_pose(
            self._physics, TCP_SITE, target_pos=tcp_target, target_quat=DOWN_QUAT, joint_names=ARM_JOINTS,
            max_steps=100, inplace=False,
        )  # fmt: skip
        d.qpos[self._arm_qpos] = ik.qpos[self._arm_qpos]
        d.qvel[:] = 0
        mujoco.mj_forward(m, d)
        self._object_start_z = float(self.object_pos[2])

    # ---- control ------------------------------------------------------------------------------------
    def set_action(self, action: np.ndarray) -> None:
        """Tool-centre-point delta (2 cm per step at 1, kept in the workspace) and the gripper command."""
        self._tcp_target = np.clip(self.tcp_pos + action[:3] * MAX_TCP_DELTA, TCP_BOUNDS[0], TCP_BOUNDS[1])
        self._gripper.set_command(action[3])

    def update_controls(self) -> None:
        """Damped least-squares IK to the arm's velocity actuators (hand pointing down); P control of the
        fingers."""
        n_arm = len(ARM_JOINTS)
        self.data.ctrl[:n_arm] = self._ik(self.data, self._tcp_target, DOWN_ROT)
        self.data.ctrl[n_arm:] = self._gripper(self.data)

    # ---- task quantities -----------------------------------------------------------------------------
    @property
    def tcp_pos(self) -> np.ndarray:
        return self.data.site_xpos[self._tcp].copy()

    @property
    def object_pos(self) -> np.ndarray:
        return self.data.xpos[self._obj_body].copy()

    @property
    def object_speed(self) -> float:
        return float(np.linalg.norm(self.data.qvel[self._obj_dof : self._obj_dof + 3]))

    def is_grasped(self) -> bool:
        """At least two different fingers touch the object."""
        pairs = self.data.contact.geom[: self.data.ncon]  # (ncon, 2) geom ids
        finger_a, finger_b = self._finger_of_geom[pairs[:, 1]], self._finger_of_geom[pairs[:, 0]]
        touching = np.concatenate([finger_a[self._is_object_geom[pairs[:, 0]]],
                                   finger_b[self._is_object_geom[pairs[:, 1]]]])  # fmt: skip
        return len(set(touching[touching > 0].tolist())) >= 2

    def _success_now(self) -> bool:
        near = np.linalg.norm(self.object_pos - self.goal) < SUCCESS_RADIUS
        return bool(near and self.object_speed < STATIC_SPEED)

    # ---- evaluation and reward -----------------------------------------------------------------------
    def evaluate(self) -> dict:
        """Success now: the object within SUCCESS_RADIUS of the goal and static. Stages: the tool came
        within REACH_RADIUS of the object centre; two fingers touch it; it rose LIFT_HEIGHT off its start
        while grasped; it is at the goal and static."""
        success_now = self._success_now()
        grasped = self.is_grasped()
        tcp_to_object = float(np.linalg.norm(self.tcp_pos - self.object_pos))
        stages = {
            "reach": tcp_to_object < REACH_RADIUS,
            "grasp": grasped,
            "lift": grasped and self.object_pos[2] > self._object_start_z + LIFT_HEIGHT,
            "at_goal": success_now,
        }
        return {
            "success_now": success_now,
            "stages": stages,
            "grasped": grasped,
            "tcp_to_object": tcp_to_object,
        }

    def compute_reward(self, evaluation: dict, success: bool) -> float:
        """Staged dense reward in [0, 1]: reach, grasp, bring to the goal, hold."""
        if success:
            return 1.0
        reach = 1.0 - np.tanh(5.0 * evaluation["tcp_to_object"])
        grasped = float(evaluation["grasped"])
        place = grasped * (1.0 - np.tanh(5.0 * np.linalg.norm(self.object_pos - self.goal)))
        return float((reach + grasped + 2.0 * place) / 5.0)

    def task_info(self, evaluation: dict | None) -> dict:
        return {
            "object": self.object_spec.name,
            "object_to_goal": float(np.linalg.norm(self.object_pos - self.goal)),
        }

    # ---- observation hooks --------------------------------------------------------------------------
    def robot_state(self) -> np.ndarray:
        q = self.data.qpos[self._arm_qpos]
        qd = self.data.qvel[self._arm_dof]
        return np.concatenate([np.sin(q), np.cos(q), qd, self._gripper.opening(self.data)])

    def goal_position(self) -> np.ndarray:
        return self.goal

    def privileged_extras(self, world_to_base: np.ndarray) -> np.ndarray:
        velocity = world_to_base @ self.data.qvel[self._obj_dof : self._obj_dof + 3]
        return np.concatenate([velocity, [float(self.is_grasped())]])

    def robot_kinematics(self) -> RobotKinematics:
        """The arm's joints and fingers -> the base (fixed) and the hand; the third-view camera stands in the
        world, so its pose is a fixed calibration, not kinematics."""
        model = compile_alone(build_arm(), tuple(ARM_MOUNT))
        tcp = model.site(TCP_SITE).id

        def frames(model: mujoco.MjModel, data: mujoco.MjData) -> dict[str, np.ndarray]:
            return {"base": BASE_POSE.copy(), "ee": site_pose(data, tcp)}

        return RobotKinematics(model, ARM_JOINTS + FINGER_JOINTS, frames)

    def frame_poses(self) -> dict[str, np.ndarray]:
        d = self.data
        return {
            "world": np.array([0, 0, 0, 1, 0, 0, 0], dtype=np.float64),
            "base": BASE_POSE.copy(),
            "ee": site_pose(d, self._tcp),
            "target": np.concatenate([d.xpos[self._obj_body], d.xquat[self._obj_body]]),
        }
