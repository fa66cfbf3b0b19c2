"""The LeRobot side of the fm-il envs: ``--env.type=frame_mining --env.task=PickObject-v0``."""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.envs.utils import freeze_after_episode_end
from lerobot.utils.constants import ACTION, OBS_STATE

from fm_il.envs.procedural import split_sizes
from fm_il.errors import ConfigError
from fm_il.frames import (
    ENV_GOAL_KEY,
    ENV_JOINTS_KEY,
    ENV_PIXELS_KEY,
    ENV_POINT_CLOUD_KEY,
    ENV_STATE_KEY,
    JOINTS_KEY,
    POINT_CLOUD_KEY,
    env_pose_key,
    image_key,
    lerobot_keys,
)
from fm_il.pointcloud import N_POINTS
from fm_il.tasks import GOAL_DIM, SPLITS, task_spec


@EnvConfig.register_subclass("frame_mining")
@dataclass
class FrameMiningEnvConfig(EnvConfig):
    """fm-il MuJoCo tasks. ``split=test`` (the default for evaluation) uses the held-out objects."""

    task: str | None = "PickObject-v0"
    fps: int | None = None  # None: the task's (fm_il.tasks)
    episode_length: int | None = None  # None: the task's
    split: str = "test"
    n_points: int = N_POINTS
    camera_backend: str = "ray"
    # Mobile-robot tasks: "head" (default) or "base" (the paper's ablation: the camera rig on the base).
    camera_mount: str | None = None
    # False: the robot's points are left out of the cloud (the paper's ablation; fm_il.envs.base).
    robot_points: bool = True
    # How many training objects the "train" split draws (None: the task's own, e.g. 40 cabinets). The first
    # are always the task's own and the held-out objects never change (fm_il.envs.procedural.split_sizes):
    # RL fine-tuning on more objects than the demos saw, so a correction cannot fit a few of them.
    train_objects: int | None = None
    # "rgbd": what a robot's cameras and encoders give (per camera RGB and depth, joints; no cloud, no
    # frame poses), for a policy trained on an RGB-D dataset (fm-il generate --observation rgbd), whose
    # preprocessor builds the cloud and the frames itself.
    observation: str = "point_cloud"
    render_mode: str = "rgb_array"
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        spec = task_spec(self.task)
        if self.split not in SPLITS:
            raise ConfigError(f"unknown split {self.split!r}; choose one of {list(SPLITS)}")
        if self.camera_mount is not None and not spec.mobile:
            raise ConfigError(f"camera_mount is an option of the mobile-robot tasks, not of {self.task}")
        try:  # the envs' own rule (fm_il.envs.procedural), said as a config error
            split_sizes(spec.split_sizes, self.train_objects)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        if self.observation not in ENV_OBSERVATIONS:
            raise ConfigError(
                f"unknown observation {self.observation!r}; choose one of {list(ENV_OBSERVATIONS)}"
            )
        self.fps = spec.fps if self.fps is None else self.fps
        self.episode_length = spec.episode_steps if self.episode_length is None else self.episode_length
        if self.observation == "rgbd":
            self.features, self.features_map = self._rgbd_features()
            return
        frames = spec.frames
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(spec.action_dim,)),
            ENV_STATE_KEY: PolicyFeature(type=FeatureType.STATE, shape=(spec.state_dim,)),
            ENV_POINT_CLOUD_KEY: PolicyFeature(
                type=FeatureType.STATE, shape=(self.n_points, spec.point_channels)
            ),
            ENV_GOAL_KEY: PolicyFeature(type=FeatureType.STATE, shape=(GOAL_DIM,)),
            **{env_pose_key(f): PolicyFeature(type=FeatureType.STATE, shape=(7,)) for f in frames},
        }
        self.features_map = {ACTION: ACTION, **lerobot_keys(frames)}

    def _rgbd_features(self) -> tuple[dict[str, PolicyFeature], dict[str, str]]:
        """The RGB-D observation's features, read off the env's own observation space (its cameras, image
        size and joints are the env's facts), under LeRobot's keys (``preprocess_observation``: images as
        ``pixels/<camera>``, the rest passed through under ``observation.``)."""
        spec = task_spec(self.task)
        env = spec.load_env_class()(render_mode=None, observation="rgbd", **self._scene_kwargs())
        try:
            space = env.observation_space
        finally:
            env.close()
        features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(spec.action_dim,))}
        features_map = {ACTION: ACTION}
        for cam, box in space[ENV_PIXELS_KEY].items():
            features[f"{ENV_PIXELS_KEY}/{cam}"] = PolicyFeature(type=FeatureType.VISUAL, shape=box.shape)
            features_map[f"{ENV_PIXELS_KEY}/{cam}"] = image_key(cam)
        for key, box in space.items():
            if key == ENV_PIXELS_KEY:
                continue
            features[key] = PolicyFeature(type=FeatureType.STATE, shape=box.shape)
            features_map[key] = {ENV_STATE_KEY: OBS_STATE, ENV_JOINTS_KEY: JOINTS_KEY}.get(
                key, f"observation.{key}"
            )
        return features, features_map

    def _scene_kwargs(self) -> dict:
        kwargs = {} if self.camera_mount is None else {"camera_mount": self.camera_mount}
        kwargs |= {} if self.train_objects is None else {"train_objects": self.train_objects}
        return kwargs | ({} if self.robot_points else {"robot_points": False})

    def create_envs(
        self, n_envs: int, use_async_envs: bool = False
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """LeRobot's default vector env, with each sub-env wrapped in LeRobot's ``FreezeAfterEpisodeEnd``.

        The default (``EnvConfig.create_envs``) auto-resets a finished sub-env in the same step and keeps
        simulating a new episode that the rollout then discards. Frozen, a finished sub-env costs
        nothing until the next rollout, and it keeps its episode's state, so ``fm-il eval`` can read each
        episode's ``episode_stages()`` at the end of the rollout.
        """
        from gymnasium.vector import AutoresetMode

        def make_one() -> gym.Env:
            return gym.make(self.gym_id, disable_env_checker=self.disable_env_checker, **self.gym_kwargs)

        fns = [freeze_after_episode_end(make_one) for _ in range(n_envs)]
        if use_async_envs and n_envs > 1:
            vec = gym.vector.AsyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP, context="forkserver")
        else:
            vec = gym.vector.SyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)
        return {self.type: {0: vec}}

    @property
    def package_name(self) -> str:
        return "fm_il"

    @property
    def gym_id(self) -> str:
        return task_spec(self.task).gym_id

    @property
    def gym_kwargs(self) -> dict:
        kwargs = {
            "split": self.split,
            "n_points": self.n_points,
            "camera_backend": self.camera_backend,
            "render_mode": self.render_mode,
            "max_episode_steps": self.episode_length,
        }
        if self.observation != "point_cloud":
            kwargs["observation"] = self.observation
        return kwargs | self._scene_kwargs()


ENV_OBSERVATIONS = ("point_cloud", "rgbd")  # what an evaluation env observes (--env.observation)

# The shapes that tell one task's policy from another's (the frame poses differ only in which frames).
SHAPE_KEYS = (OBS_STATE, POINT_CLOUD_KEY, ACTION)


# An RGB-D policy's cloud is its own (built from depth): its joints tell the robot instead.
RGBD_SHAPE_KEYS = (OBS_STATE, JOINTS_KEY, ACTION)


def shape_keys(features: dict) -> tuple[str, ...]:
    return RGBD_SHAPE_KEYS if JOINTS_KEY in features else SHAPE_KEYS


def policy_shapes(features: dict) -> list[tuple[int, ...] | None]:
    """A policy config's state, point-cloud (an RGB-D policy's: joint) and action shapes (``features``: its
    input and output features, as ``PolicyFeature`` objects or as config.json writes them)."""
    shape = lambda f: tuple(f["shape"] if isinstance(f, dict) else f.shape)  # noqa: E731
    return [shape(features[k]) if k in features else None for k in shape_keys(features)]


def tasks_fitting(features: dict) -> list[str]:
    """The tasks whose envs give a policy with these features the shapes it was trained on."""
    from fm_il.tasks import TASKS

    ours, keys = policy_shapes(features), shape_keys(features)
    observation = "rgbd" if keys == RGBD_SHAPE_KEYS else "point_cloud"

    def fits(name: str) -> bool:
        env = FrameMiningEnvConfig(task=name, observation=observation)
        shapes = {env.features_map[k]: tuple(f.shape) for k, f in env.features.items()}
        return ours == [shapes.get(k) for k in keys]

    return [t for t in TASKS if fits(t)]


def check_policy_fits_task(policy_cfg, task: str) -> None:
    """The policy's state, point cloud and action have the task's shapes; else an error naming the tasks
    that the checkpoint does fit."""
    features = {**(policy_cfg.input_features or {}), **(policy_cfg.output_features or {})}
    tasks = tasks_fitting(features)
    if task in tasks:
        return
    raise ConfigError(
        f"the policy at {policy_cfg.pretrained_path} was trained for {' or '.join(tasks) or 'another task'}, not "
        f"{task} (state / point cloud / action shapes {policy_shapes(features)}): pass --env.task="
        f"{tasks[0] if tasks else '<its task>'} or a checkpoint trained on {task}"
    )
