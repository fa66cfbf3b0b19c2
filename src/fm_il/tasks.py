"""Every fm-il task, declared once.

A ``TaskSpec`` holds the facts about a task that the rest of fm-il needs without building its scene:
gymnasium registration (``fm_il.envs``), the LeRobot env config's task list and features
(``fm_il.envs.lerobot_env``), dataset features and the expert (``fm_il.experts``), FM-TG's action
groups, the CLI's choices. The env class reads its frames, classes and dimensions from its spec too, so a
task's dimensions live here and nowhere else. This module imports no simulator: configs and dataset
writers can use it cheaply.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

from fm_il.actions import action_names, check_action_groups
from fm_il.errors import ConfigError
from fm_il.frames import check_frames

SPLITS = ("train", "test")  # every task's object split: training objects, held-out objects
GOAL_DIM = 3  # every task's goal is a 3-D position (PickObject: the object's target; cabinets: the handle's)


@dataclass(frozen=True)
class TaskSpec:
    name: str  # gymnasium id without the "fm_il/" namespace, e.g. "PickObject-v0"
    env: str  # "module:Class" of the env (imported only when the env is made)
    expert: str  # "module:Class" of the privileged-state expert (fm_il.experts)
    description: str  # the LeRobot task string
    robot_type: str  # LeRobotDataset metadata
    # Which action dimensions drive which part of the robot, in action order (FM-TG reads the groups;
    # datasets name their action dimensions "<group>.<k>" from them).
    action_groups: dict[str, tuple[int, ...]]
    frames: tuple[str, ...]  # candidate frames whose poses every observation carries
    seg_classes: tuple[str, ...]  # one-hot segmentation channels of the cloud, in order
    # observation.state, in order: (what, how many numbers)
    state_layout: tuple[tuple[str, int], ...]
    # Evaluation stages in order (``fm-il eval`` reports the first missed one); the last is the success.
    stages: tuple[str, ...]
    objects: tuple[int, int]  # procedurally generated (training, held-out) objects, fixed by seed
    # What a state-based RL expert reads beyond the robot state, frame poses and goal (the env's
    # ``privileged_extras``), all in the robot-base frame: (what, how many numbers).
    privileged_extras: tuple[tuple[str, int], ...] = ()
    mobile: bool = False  # the robot is the mobile manipulator (its camera rig has the camera_mount option)
    episode_steps: int = 200
    fps: int = 20
    hold_steps: int = 10  # consecutive steps the success condition must hold (0.5 s at 20 Hz)

    def __post_init__(self):
        check_frames(self.frames)
        check_action_groups(self.action_groups, self.action_dim)
        object.__setattr__(self, "action_groups", MappingProxyType(dict(self.action_groups)))

    @property
    def gym_id(self) -> str:
        return f"fm_il/{self.name}"

    @property
    def action_dim(self) -> int:
        return sum(len(idx) for idx in self.action_groups.values())

    @property
    def state_dim(self) -> int:
        return sum(n for _, n in self.state_layout)

    @property
    def privileged_layout(self) -> tuple[tuple[str, int], ...]:
        """The env's ``privileged_state()`` (``observation="state"``), in order: the robot state, each
        candidate frame but world and base as its position and rotation's x and y axes, the goal, the
        task's extras; everything in the robot-base frame."""
        poses = tuple((f"{f} in the base frame (position, rotation x axis, y axis)", 9) for f in self.frames
                      if f not in ("world", "base"))  # fmt: skip
        return self.state_layout + poses + (("goal in the base frame", GOAL_DIM),) + self.privileged_extras

    @property
    def privileged_dim(self) -> int:
        return sum(n for _, n in self.privileged_layout)

    @property
    def base_frame_state_dim(self) -> int:
        """``fm_il.frames.base_frame_state``'s length: the privileged state without the task's extras."""
        return self.privileged_dim - sum(n for _, n in self.privileged_extras)

    @property
    def point_channels(self) -> int:
        """xyz, rgb and one channel per segmentation class."""
        return 6 + len(self.seg_classes)

    @property
    def action_names(self) -> list[str]:
        return action_names({g: list(i) for g, i in self.action_groups.items()}, self.action_dim)

    def load_env_class(self) -> type:
        return _load(self.env)

    @property
    def split_sizes(self) -> dict[str, int]:
        """How many objects each split has (``objects`` by split name), for the object families."""
        return dict(zip(SPLITS, self.objects, strict=True))

    def load_expert_class(self) -> type:
        return _load(self.expert)


def _load(target: str) -> Any:
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


PICK_OBJECT = TaskSpec(
    name="PickObject-v0",
    env="fm_il.envs.pick_object:PickObjectEnv",
    expert="fm_il.experts.pick_object:PickObjectExpert",
    description="Pick up the object and hold it at the goal position.",
    robot_type="kinova_jaco",
    action_groups={"arm": (0, 1, 2), "gripper": (3,)},
    frames=("world", "base", "ee", "target"),
    seg_classes=("object", "arm", "gripper"),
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

# The mobile robot's action and state layout (fm_il.envs.mobile_robot builds the robot to match): one or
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
    env="fm_il.envs.open_cabinet:OpenCabinetDoorEnv",
    expert="fm_il.experts.open_cabinet:OpenCabinetExpert",
    description="Open the cabinet door with the marked handle.",
    **_CABINET,
)
OPEN_CABINET_DRAWER = TaskSpec(
    name="OpenCabinetDrawer-v0",
    env="fm_il.envs.open_cabinet:OpenCabinetDrawerEnv",
    expert="fm_il.experts.open_cabinet:OpenCabinetExpert",
    description="Open the cabinet drawer with the marked handle.",
    **_CABINET,
)

# The dual-arm tasks' state ends with the goal relative to the base, as the paper's (MobileTaskEnv reads it).
GOAL_IN_BASE_STATE = ("goal in the base frame (forward, left)", 2)
_DUAL_ARM = dict(
    robot_type="mobile_dual_jaco",
    mobile=True,
    action_groups=mobile_action_groups(2),
    frames=("world", "base", "ee_left", "ee_right", "target"),
    state_layout=mobile_state_layout(2) + (GOAL_IN_BASE_STATE,),
)
PUSH_CHAIR = TaskSpec(
    name="PushChair-v0",
    env="fm_il.envs.push_chair:PushChairEnv",
    expert="fm_il.experts.push_chair:PushChairExpert",
    description="Push the swivel chair onto the marked spot on the floor.",
    seg_classes=("seat", "chair_base", "robot"),
    stages=("reach", "halfway", "at_goal", "hold"),
    objects=(20, 10),
    privileged_extras=(("seat velocity (linear, angular)", 6), ("seat tilt", 1)),
    **_DUAL_ARM,
)
MOVE_BUCKET = TaskSpec(
    name="MoveBucket-v0",
    env="fm_il.envs.move_bucket:MoveBucketEnv",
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
    **_DUAL_ARM,
)

TASKS: dict[str, TaskSpec] = {
    spec.name: spec for spec in (PICK_OBJECT, OPEN_CABINET_DOOR, OPEN_CABINET_DRAWER, PUSH_CHAIR, MOVE_BUCKET)
}


def check_task(task: str) -> None:
    if task not in TASKS:
        raise ConfigError(f"unknown task {task!r}; fm-il tasks are {sorted(TASKS)}")


def task_spec(task: str) -> TaskSpec:
    """The spec of ``task``, with a clear error for an unknown name."""
    check_task(task)
    return TASKS[task]
