"""What fm-il knows about a task, and the registry of tasks.

A ``TaskSpec`` holds the facts about a task that the rest of fm-il needs without building its scene:
gymnasium registration, the LeRobot env config's task list and features (``fm_il.envs.lerobot_env``),
dataset features and the expert (``fm_il.experts``), FM-TG's action groups, the CLI's choices. Each task
declares its spec in its env module and registers it there with ``@register_task(spec)`` on the env
class (ManiSkill's ``@register_env``), so a task is its env module plus its object family and expert;
the env reads its frames, classes and dimensions from the spec, so they are declared once.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

from fm_il.actions import action_names, check_action_groups
from fm_il.errors import ConfigError
from fm_il.frames import check_frames
from fm_il.target_estimate import TargetEstimate

NAMESPACE = "fm_il"  # the gymnasium namespace of the tasks and the owner of their default dataset repo ids
SPLITS = ("train", "test")  # every task's object split: training objects, held-out objects
GOAL_DIM = 3  # every task's goal is a 3-D position (PickObject: the object's target; cabinets: the handle's)


@dataclass(frozen=True)
class TaskSpec:
    name: str  # gymnasium id without the "fm_il/" namespace, e.g. "PickObject-v0"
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
    # The classes that are the robot's own points (dropped with the env's ``robot_points=False``, the
    # paper's "no robot points" ablation).
    robot_classes: tuple[str, ...] = ("robot",)
    # What a state-based RL expert reads beyond the robot state, frame poses and goal (the env's
    # ``privileged_extras``), all in the robot-base frame: (what, how many numbers).
    privileged_extras: tuple[tuple[str, int], ...] = ()
    mobile: bool = False  # the robot is the mobile manipulator (its camera rig has the camera_mount option)
    episode_steps: int = 200
    fps: int = 20
    hold_steps: int = 10  # consecutive steps the success condition must hold (0.5 s at 20 Hz)
    env: str = ""  # "module:Class" of the env: set by ``register_task`` on the env class
    # How the target frame is estimated from the points where no simulator gives its pose (the RGB-D path,
    # ``fm_il.target_estimate``); None: not estimated for this task.
    target_estimate: TargetEstimate | None = None

    def __post_init__(self):
        check_frames(self.frames)
        if not self.robot_classes or set(self.robot_classes) - set(self.seg_classes):
            raise ConfigError(
                f"{self.name}: robot_classes {self.robot_classes} must name some of seg_classes {self.seg_classes}"
            )
        check_action_groups(self.action_groups, self.action_dim)
        object.__setattr__(self, "action_groups", MappingProxyType(dict(self.action_groups)))

    @property
    def gym_id(self) -> str:
        return f"{NAMESPACE}/{self.name}"

    @property
    def repo_id(self) -> str:
        """The default LeRobotDataset repo id of the task's datasets (``fm-il generate``)."""
        return f"{NAMESPACE}/{self.name}"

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

    @property
    def split_sizes(self) -> dict[str, int]:
        """How many objects each split has (``objects`` by split name), for the object families."""
        return dict(zip(SPLITS, self.objects, strict=True))

    def load_expert_class(self) -> type:
        return _load(self.expert)

    def load_env_class(self) -> type:
        return _load(self.env)


def _load(target: str) -> Any:
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


# Every registered task by name, filled by ``register_task`` as ``fm_il.envs`` imports each task's module.
TASKS: dict[str, TaskSpec] = {}


def register_task(spec: TaskSpec):
    """Class decorator of a task's env (ManiSkill's ``@register_env``): the env's ``task_spec`` is
    ``spec``, and the task is known to fm-il (``TASKS``) and to gymnasium (``fm_il/<name>``)."""
    import gymnasium as gym

    def register(cls: type) -> type:
        entry = f"{cls.__module__}:{cls.__qualname__}"
        if spec.name in TASKS and TASKS[spec.name].env != entry:
            raise ConfigError(
                f"task {spec.name} is registered twice: by {TASKS[spec.name].env} and by {entry}"
            )
        object.__setattr__(spec, "env", entry)  # frozen otherwise: the env class is known only here
        cls.task_spec = spec
        TASKS[spec.name] = spec
        if spec.gym_id not in gym.registry:
            gym.register(id=spec.gym_id, entry_point=entry, max_episode_steps=spec.episode_steps)
        return cls

    return register


def task_of_repo_id(repo_id: str) -> str | None:
    """The task whose default dataset repo id ``repo_id`` is (``TaskSpec.repo_id``), else None."""
    owner, _, name = repo_id.partition("/")
    return name if owner == NAMESPACE and name in TASKS else None


def check_task(task: str) -> None:
    if task not in TASKS:
        raise ConfigError(f"unknown task {task!r}; fm-il tasks are {sorted(TASKS)}")


def task_spec(task: str) -> TaskSpec:
    """The spec of ``task``, with a clear error for an unknown name."""
    check_task(task)
    return TASKS[task]
