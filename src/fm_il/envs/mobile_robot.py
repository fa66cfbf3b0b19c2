"""The mobile manipulator of the cabinet, chair and bucket tasks: one builder for one or two arms.

ManiSkill 1's "mobile Panda" (``../shared/notes/maniskill1-tasks.md``) rebuilt from parts that ship in
wheels. Deviations, and why:

* Arms: the Kinova Jaco arm and 3-finger hand from dm_control (BSD-3, licence in
  ``src/fm_il/assets/LICENSE-kinova.txt``) instead of 7-joint Pandas. It is the arm PickObject already uses
  (one arm model, one licence, controllers and grasp checks shared), the paper's real robot was a Jaco2,
  and no Panda ships in a wheel fm-il depends on. So an arm has 6 joints (Panda: 7) and a hand of 3
  fingers driven by one command; joint speeds are the Jaco's actuator limits (0.63 rad/s; Panda 3.14).
* Base: built from primitives (no wheel ships a mobile base), the common MuJoCo holonomic pattern: slide x,
  slide y, hinge yaw about the world z axis, and a vertical lift for the body, each with a velocity
  actuator. The slides come before the hinge, so they move in world axes; the ego-centric base command
  is rotated by the base yaw (``controllers.BaseVelocityController``). Limits as ManiSkill's: 0.5 m/s,
  3.14 rad/s, lift 0.5 m/s.
* Cameras: three depth cameras 120 degrees apart on a head 1.5 m above the floor (``camera_mount="head"``,
  on the lifting body) or the same rig on the base 0.6 m up (``"base"``, the paper's ablation), tilted
  down, vertical field of view 60 degrees (1.047 rad) as ManiSkill's; resolution is the env's choice.

Action, normalised to [-1, 1] as in ManiSkill 1: base forward, base left, yaw rate, lift, then per arm its
joint velocities and one gripper command (``action_groups``: ``base`` and ``arm`` for one arm, ``base``,
``left_arm`` and ``right_arm`` for two; an arm's group ends with its gripper, as the paper groups them).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from dm_control import mjcf
from dm_control.entities.manipulators.kinova import JacoArm, JacoHand

from fm_il.envs.controllers import (
    BaseVelocityController,
    GripperController,
    JointVelocityController,
    joint_indices,
)

# The mobile robot's action and state layout (the tasks' specs read it; the robot below is built to match): one or
# two Jaco arms of 6 joints and a 3-finger hand each; arm prefixes "" or "left_" / "right_".
MOBILE_ARM_SIDES = {1: ("",), 2: ("left_", "right_")}
MOBILE_ARM_JOINTS, MOBILE_FINGERS = 6, 3


def mobile_action_groups(n_arms: int) -> dict[str, tuple[int, ...]]:
    """base (forward, left, yaw rate, lift), then per arm its joint velocities and, last, its gripper
    command: the paper's groups for FM-TG (base and one group per arm, the gripper with its arm)."""
    groups: dict[str, tuple[int, ...]] = {"base": (0, 1, 2, 3)}
    i = 4
    for side in MOBILE_ARM_SIDES[n_arms]:
        groups[f"{side}arm"] = tuple(range(i, i + MOBILE_ARM_JOINTS + 1))
        i += MOBILE_ARM_JOINTS + 1
    return groups


def mobile_state_layout(n_arms: int) -> tuple[tuple[str, int], ...]:
    """The mobile robot's state (``MobileRobot.state``): what, how many."""
    layout = [("base velocity in the base frame (forward, left, yaw rate)", 3), ("lift height and speed", 2)]
    for side in MOBILE_ARM_SIDES[n_arms]:
        layout += [(f"{side}sin of the arm joints", MOBILE_ARM_JOINTS), (f"{side}cos of the arm joints", MOBILE_ARM_JOINTS),
                   (f"{side}arm joint velocities", MOBILE_ARM_JOINTS), (f"{side}finger positions in [0, 1]", MOBILE_FINGERS)]  # fmt: skip
    return tuple(layout)


BASE_JOINTS = ("robot/root_x", "robot/root_y", "robot/root_yaw")
LIFT_JOINT = "robot/lift"
MAX_BASE_SPEED = 0.5  # m/s
MAX_YAW_RATE = np.pi  # rad/s
MAX_LIFT_SPEED = 0.5  # m/s
LIFT_RANGE = (-0.3, 0.3)  # metres the body moves from its start height (lowest: the arms reach low drawers)
BASE_SIZE = (0.3, 0.25, 0.12)  # half extents of the base box
SHOULDER_HEIGHT = 0.69  # the arms' mounts above the floor with the lift at 0
CAMERA_MOUNTS = {"head": 1.5, "base": 0.6}  # camera height above the floor (lift at its lowest)
CAMERA_TILT_DEG = 35.0  # below the horizon
CAMERA_FOVY_DEG = 60.0
ARM_SIDES = MOBILE_ARM_SIDES
JACO_JOINTS = tuple(f"joint_{i}" for i in range(1, MOBILE_ARM_JOINTS + 1))
JACO_FINGERS = tuple(f"jaco_hand/finger_{i}" for i in range(1, MOBILE_FINGERS + 1))
# The hand low in front of the body, the arm below the head cameras' view (found with dm_control's IK
# for the tool 0.55 m ahead of the base centre at 0.75 m height, pointing forward).
ARM_REST_QPOS = (-2.518, 4.886, 0.662, 0.179, -3.007, -1.132)
# The right arm of two: the mirror image of that pose through the robot's vertical centre plane (found by
# least squares on the mirrored hand pose). The two arms are the same Jaco, so without it the right arm
# would reach out the way the left one does and the pair could not do anything symmetric (clamp a bucket).
ARM_REST_QPOS_MIRRORED = (-0.591, 4.98, 0.63, -3.253, 3.028, 1.261)
REST_QPOS = {"": ARM_REST_QPOS, "left_": ARM_REST_QPOS, "right_": ARM_REST_QPOS_MIRRORED}


@dataclass(frozen=True)
class MobileRobotLayout:
    """Names of one built robot's parts (as compiled, with dm_control's attachment prefixes)."""

    n_arms: int
    camera_mount: str

    @property
    def sides(self) -> tuple[str, ...]:
        return ARM_SIDES[self.n_arms]

    def arm_prefix(self, side: str) -> str:
        return f"robot/{side}jaco_arm/"

    def arm_joints(self, side: str) -> tuple[str, ...]:
        return tuple(self.arm_prefix(side) + j for j in JACO_JOINTS)

    def finger_joints(self, side: str) -> tuple[str, ...]:
        return tuple(self.arm_prefix(side) + j for j in JACO_FINGERS)

    def tcp_site(self, side: str) -> str:
        return self.arm_prefix(side) + "jaco_hand/pinchsite"

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(f"robot/camera_{i}" for i in range(3))

    @property
    def action_groups(self) -> dict[str, tuple[int, ...]]:
        return mobile_action_groups(self.n_arms)


def build_mobile_robot(
    n_arms: int = 1, camera_mount: str = "head", head_height: float | None = None
) -> mjcf.RootElement:
    """The robot as an MJCF model (attach it to a scene's worldbody; its names get the prefix ``robot/``).
    ``head_height`` moves the head rig (default ``CAMERA_MOUNTS["head"]``; PushChair's is 2 m)."""
    if n_arms not in ARM_SIDES:
        raise ValueError(f"n_arms must be 1 or 2, got {n_arms}")
    if camera_mount not in CAMERA_MOUNTS:
        raise ValueError(f"unknown camera_mount {camera_mount!r}; choose one of {sorted(CAMERA_MOUNTS)}")
    root = mjcf.RootElement(model="robot")
    root.compiler.angle = "radian"  # MJCF's default is degrees (the attached Jaco uses radians too)
    base = root.worldbody.add("body", name="base", pos=[0, 0, BASE_SIZE[2] + 0.03])
    # Slides first, then the hinge: x and y move in world axes (see the module docstring).
    base.add("joint", name="root_x", type="slide", axis=[1, 0, 0], damping=50.0)
    base.add("joint", name="root_y", type="slide", axis=[0, 1, 0], damping=50.0)
    base.add("joint", name="root_yaw", type="hinge", axis=[0, 0, 1], damping=20.0)
    base.add("geom", name="base_box", type="box", size=list(BASE_SIZE), mass=60.0, rgba=[0.25, 0.27, 0.3, 1])
    for i, (x, y) in enumerate([(0.22, 0.2), (0.22, -0.2), (-0.22, 0.2), (-0.22, -0.2)]):
        base.add("geom", name=f"wheel_{i}", type="cylinder", size=[0.05, 0.02], pos=[x, y, -BASE_SIZE[2]],
                 euler=[np.pi / 2, 0, 0], rgba=[0.1, 0.1, 0.1, 1], mass=1.0, contype=0, conaffinity=0)  # fmt: skip
    body = base.add("body", name="body", pos=[0, 0, BASE_SIZE[2]])
    # Everything the lift carries is gravity compensated, as on real mobile manipulators: velocity
    # actuators alone would let the body and the arms sag at m g / kv.
    body.gravcomp = 1.0
    body.add("joint", name="lift", type="slide", axis=[0, 0, 1], range=list(LIFT_RANGE), damping=100.0)
    # the column telescopes into the base as the lift lowers: it does not collide
    body.add("geom", name="column", type="box", size=[0.08, 0.08, 0.45], pos=[-0.18, 0, 0.45], mass=10.0,
             rgba=[0.3, 0.32, 0.36, 1], contype=0, conaffinity=0)  # fmt: skip
    shoulder_z, shoulder_x = SHOULDER_HEIGHT - 2 * BASE_SIZE[2] - 0.03, 0.26  # in front of the column
    for side, y in zip(ARM_SIDES[n_arms], (0.0,) if n_arms == 1 else (0.2, -0.2), strict=True):
        arm, hand = JacoArm(name=f"{side}jaco_arm"), JacoHand(use_pinch_site_as_tcp=True)
        for part in (arm, hand):  # gravity compensation for everything the lift carries (see below)
            for link in part.mjcf_model.find_all("body", exclude_attachments=True):
                link.gravcomp = 1.0
        arm.attach(hand, arm.wrist_site)
        # Upright, as on PickObject's table, turned so that the arm works in front of the robot (+x).
        mount = body.add(
            "site", name=f"{side}arm_mount", pos=[shoulder_x, y, shoulder_z], euler=[0, 0, np.pi / 2]
        )
        mount.attach(arm.mjcf_model)
    cam_parent = body if camera_mount == "head" else base
    if head_height is not None and camera_mount != "head":
        raise ValueError(f"head_height moves the head rig; camera_mount is {camera_mount!r}")
    height = head_height if head_height is not None else CAMERA_MOUNTS[camera_mount]
    cam_z = height - (BASE_SIZE[2] + 0.03) - (BASE_SIZE[2] if camera_mount == "head" else 0)
    head = cam_parent.add("body", name="head", pos=[-0.18, 0, cam_z])
    head.add("geom", name="head_box", type="box", size=[0.06, 0.06, 0.04], mass=1.0, rgba=[0.2, 0.2, 0.22, 1],
             contype=0, conaffinity=0)  # fmt: skip
    tilt = np.deg2rad(CAMERA_TILT_DEG)
    for i in range(3):
        yaw = 2 * np.pi * i / 3
        fwd = np.array([np.cos(yaw) * np.cos(tilt), np.sin(yaw) * np.cos(tilt), -np.sin(tilt)])
        right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
        up = np.cross(right, fwd)
        # just outside the head's box, so that no ray starts inside a geom
        pos = [0.08 * np.cos(yaw), 0.08 * np.sin(yaw), 0.0]
        head.add("camera", name=f"camera_{i}", pos=pos, fovy=CAMERA_FOVY_DEG, xyaxes=[*right, *up])
    for j in ("root_x", "root_y"):
        root.actuator.add("velocity", name=j, joint=j, kv=3000.0, ctrlrange=[-MAX_BASE_SPEED, MAX_BASE_SPEED])
    root.actuator.add(
        "velocity", name="root_yaw", joint="root_yaw", kv=800.0, ctrlrange=[-MAX_YAW_RATE, MAX_YAW_RATE]
    )
    root.actuator.add(
        "velocity", name="lift", joint="lift", kv=3000.0, ctrlrange=[-MAX_LIFT_SPEED, MAX_LIFT_SPEED]
    )
    return root


class MobileRobot:
    """The compiled robot's controllers, state and frame poses (one instance per compiled model)."""

    def __init__(self, model: mujoco.MjModel, layout: MobileRobotLayout):
        self.model, self.layout = model, layout
        self.base = BaseVelocityController(model, BASE_JOINTS, MAX_BASE_SPEED, MAX_YAW_RATE)
        self.lift_qpos, self.lift_dof = (a[0] for a in joint_indices(model, (LIFT_JOINT,)))
        self.arm_qpos, self.arm_dof, self.arm_ctrl, self.arm_speed = {}, {}, {}, {}
        self.grippers, self.gripper_ctrl, self.tcp = {}, {}, {}
        actuator_of = {model.actuator(a).trnid[0]: a for a in range(model.nu)}
        for side in layout.sides:
            self.arm_qpos[side], self.arm_dof[side] = joint_indices(model, layout.arm_joints(side))
            ids = [model.joint(j).id for j in layout.arm_joints(side)]
            self.arm_ctrl[side] = np.array([actuator_of[i] for i in ids])
            self.arm_speed[side] = JointVelocityController(model.actuator_ctrlrange[self.arm_ctrl[side], 1])
            self.grippers[side] = GripperController(model, layout.finger_joints(side))
            finger_ids = [model.joint(j).id for j in layout.finger_joints(side)]
            self.gripper_ctrl[side] = np.array([actuator_of[i] for i in finger_ids])
            self.tcp[side] = model.site(layout.tcp_site(side)).id
        base_ids = [model.joint(j).id for j in BASE_JOINTS]
        self.base_ctrl = np.array([actuator_of[i] for i in base_ids])
        self.lift_ctrl = actuator_of[model.joint(LIFT_JOINT).id]
        self._command = np.zeros(4)
        self._arm_command = {side: np.zeros(len(JACO_JOINTS)) for side in layout.sides}

    def set_action(self, action: np.ndarray) -> None:
        """Store a validated [-1, 1] action's parts as the controllers' commands."""
        groups = self.layout.action_groups
        self._command = action[list(groups["base"])]
        for side in self.layout.sides:
            arm = groups[f"{side}arm"]  # the joints, then the gripper
            self._arm_command[side] = action[list(arm[:-1])]
            self.grippers[side].set_command(float(action[arm[-1]]))

    def update_controls(self, data: mujoco.MjData) -> None:
        data.ctrl[self.base_ctrl] = self.base(data, self._command[:3])
        data.ctrl[self.lift_ctrl] = np.clip(self._command[3], -1.0, 1.0) * MAX_LIFT_SPEED
        for side in self.layout.sides:
            data.ctrl[self.arm_ctrl[side]] = self.arm_speed[side](self._arm_command[side])
            data.ctrl[self.gripper_ctrl[side]] = self.grippers[side](data)

    def reset_pose(self, data: mujoco.MjData, xy: np.ndarray, yaw: float, lift: float = 0.0) -> None:
        data.qpos[self.base.qpos] = [xy[0], xy[1], yaw]
        data.qpos[self.lift_qpos] = lift
        for side in self.layout.sides:
            data.qpos[self.arm_qpos[side]] = REST_QPOS[side]
            data.qpos[self.grippers[side].qpos] = self.grippers[side].range[:, 0]

    def base_pose(self, data: mujoco.MjData) -> np.ndarray:
        """(x, y, z, qw, qx, qy, qz) of the base frame: on the floor under the base centre, yawed with it."""
        x, y, yaw = data.qpos[self.base.qpos]
        return np.array([x, y, 0.0, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])

    def ee_pose(self, data: mujoco.MjData, side: str) -> np.ndarray:
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, data.site_xmat[self.tcp[side]])
        return np.concatenate([data.site_xpos[self.tcp[side]], quat])

    def state(self, data: mujoco.MjData) -> np.ndarray:
        """Base velocity in its own frame (forward, left, yaw rate), lift height and speed, then per arm
        sin / cos of the joints, joint velocities and the finger opening."""
        yaw = data.qpos[self.base.qpos[2]]
        vx, vy, wz = data.qvel[self.base.dof]
        c, s = np.cos(yaw), np.sin(yaw)
        parts = [
            np.array(
                [c * vx + s * vy, -s * vx + c * vy, wz, data.qpos[self.lift_qpos], data.qvel[self.lift_dof]]
            )
        ]
        for side in self.layout.sides:
            q = data.qpos[self.arm_qpos[side]]
            parts += [np.sin(q), np.cos(q), data.qvel[self.arm_dof[side]], self.grippers[side].opening(data)]
        return np.concatenate(parts)

    @property
    def state_layout(self) -> tuple[tuple[str, int], ...]:
        return mobile_state_layout(self.layout.n_arms)
