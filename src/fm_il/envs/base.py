"""What every fm-il MuJoCo task shares: the episode loop, point-cloud capture, frame poses, rendering.

The base class is a template. It owns ``reset`` and ``step``: validate the action, hand it to the task's
controllers, step the physics (controllers updated at ``controller_hz``), evaluate the success
conditions, count the hold (``TaskSpec.hold_steps``), record the evaluation stages, compute the reward and
build the observation: ``point_cloud`` (N, 3 + 3 + K) in the world (capture) frame, ``agent_pos``,
``goal_pos`` and one ``pose.<frame>`` per candidate frame. A task (one file per task) declares its
``TaskSpec`` and implements its scene and the hooks below: episode initialisation, action -> controller
targets, controls, evaluation, reward, and the observation's parts.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from fm_il import se3
from fm_il.frames import (
    ENV_GOAL_KEY,
    ENV_JOINTS_KEY,
    ENV_PIXELS_KEY,
    ENV_POINT_CLOUD_KEY,
    ENV_STATE_KEY,
    base_frame_state,
    camera_key_name,
    env_depth_key,
    env_pose_key,
)
from fm_il.kinematics import RobotKinematics
from fm_il.pointcloud import (
    N_POINTS,
    REMOVED,
    UNLABELLED,
    GLDepthCamera,
    RayCastCamera,
    fuse_captures,
    geom_colours,
    sample_point_cloud,
)
from fm_il.rgbd import DEPTH_MM_MAX, RGBDCamera, depth_to_millimetres
from fm_il.tasks import GOAL_DIM, TaskSpec

CAMERA_BACKENDS = ("ray", "gl")
# What an observation holds: the point-cloud observation of the policies (point cloud, robot state, goal,
# frame poses), or only the privileged state that state-based RL experts read (no camera is rendered).
OBSERVATIONS = ("point_cloud", "state", "rgbd")


class PointCloudTaskEnv(gym.Env):
    """Base class: subclasses set the class attributes and implement the scene and task hooks."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}
    task_spec: TaskSpec  # set by every task
    camera_names: tuple[str, ...] = ()
    camera_resolution: tuple[int, int] = (64, 80)  # rays per camera (height, width), the task's default
    # A segmentation class too small to get enough points at camera_resolution (the cabinets' handle):
    # the ray cameras also cast a fovea_rays x fovea_rays grid over the image region its geoms cover.
    fovea_class: str | None = None
    fovea_rays: int = 32
    sim_timestep = 0.002  # 500 Hz physics
    controller_hz = 100  # low-level controllers (IK, gripper, base) update rate

    # The spec's facts, under the names the rest of the env code reads.
    @property
    def frames(self) -> tuple[str, ...]:
        return self.task_spec.frames

    @property
    def seg_classes(self) -> tuple[str, ...]:
        return self.task_spec.seg_classes

    def class_id(self, name: str) -> int:
        """The segmentation channel of class ``name`` (its place in the spec's ``seg_classes``): envs name
        their classes, so their ids cannot drift from the spec's order."""
        if name not in self.seg_classes:
            raise ValueError(
                f"{self.task_spec.name} has no segmentation class {name!r}; it has {self.seg_classes}"
            )
        return self.seg_classes.index(name)

    @property
    def state_dim(self) -> int:
        return self.task_spec.state_dim

    @property
    def control_hz(self) -> int:
        return self.task_spec.fps

    @property
    def task(self) -> str:
        """The task's name (LeRobot's rollout reads ``env.task`` and ``env.task_description``)."""
        return self.task_spec.name

    @property
    def robot_type(self) -> str:
        return self.task_spec.robot_type

    @property
    def task_description(self) -> str:
        return self.task_spec.description

    def __init__(
        self,
        n_points: int = N_POINTS,
        camera_backend: str = "ray",
        camera_height: int | None = None,
        camera_width: int | None = None,
        render_mode: str | None = "rgb_array",
        render_height: int = 240,
        render_width: int = 320,
        observation: str = "point_cloud",
        end_on_success: bool = True,
        robot_points: bool = True,
    ):
        if observation not in OBSERVATIONS:
            raise ValueError(f"unknown observation {observation!r}; use one of {OBSERVATIONS}")
        if camera_backend not in CAMERA_BACKENDS:
            raise ValueError(f"unknown camera_backend {camera_backend!r}; use one of {CAMERA_BACKENDS}")
        if n_points < 1:
            raise ValueError(f"n_points must be positive, got {n_points}")
        self.n_points = n_points
        self.observation = observation
        # False: the paper's ablation without robot points. The robot's geoms still occlude what is behind
        # them (a camera cannot see through the arm); the points they return are dropped before sampling,
        # so the other classes share the point budget, and the robot's channels stay (all zero).
        self.robot_points = robot_points
        # False: an episode runs to its time limit even after success, which keeps paying the full reward
        # while it holds. RL training wants that (ManiSkill's "ignore terminations"): ended at success, an
        # episode forfeits the dense reward it would still have earned, so the return would favour never
        # quite succeeding. Evaluation and demos end at success (the default).
        self.end_on_success = end_on_success
        self.camera_backend = camera_backend
        self.camera_size = (
            camera_height or self.camera_resolution[0],
            camera_width or self.camera_resolution[1],
        )
        self.render_mode = render_mode
        self.render_size = (render_height, render_width)
        self.n_substeps = int(round(1.0 / (self.control_hz * self.sim_timestep)))
        self.control_every = int(round(1.0 / (self.controller_hz * self.sim_timestep)))
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self._cameras: list[Any] = []
        self._renderer: mujoco.Renderer | None = None
        self._np_random_pc = np.random.default_rng(0)
        if observation == "state":
            dim = self.task_spec.privileged_dim
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (dim,), np.float32)
        elif observation == "rgbd":
            self.observation_space = self.rgbd_space()
        else:
            n_feat = 6 + len(self.seg_classes)
            self.observation_space = gym.spaces.Dict(
                {
                    ENV_POINT_CLOUD_KEY: gym.spaces.Box(-np.inf, np.inf, (n_points, n_feat), np.float32),
                    ENV_STATE_KEY: gym.spaces.Box(-np.inf, np.inf, (self.state_dim,), np.float32),
                    ENV_GOAL_KEY: gym.spaces.Box(-np.inf, np.inf, (GOAL_DIM,), np.float32),
                    **{
                        env_pose_key(f): gym.spaces.Box(-np.inf, np.inf, (7,), np.float32)
                        for f in self.frames
                    },
                }
            )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.task_spec.action_dim,), np.float32)
        self.elapsed_steps = 0
        self._hold = 0
        self._stages: dict[str, int | None] = dict.fromkeys(self.task_spec.stages)

    # ---- the episode loop (template) -----------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.initialize_episode(self.np_random, options or {})
        self._observed_qpos = None  # the episode's start is placed at its own qpos (mj_forward)
        self.elapsed_steps = 0
        self._hold = 0
        self._stages = dict.fromkeys(self.task_spec.stages)
        return self.get_obs(), self._info(success_now=False, task_info=self.task_info(None))

    def step(self, action: np.ndarray):
        action = self.check_action(action)
        self.set_action(action)
        for k in range(self.n_substeps):
            if k % self.control_every == 0:
                self.update_controls()
            if k == self.n_substeps - 1:
                # mj_step computes the kinematics, then integrates: after it, bodies, sites and cameras (all
                # the observation reads) stand where qpos was here, one 2 ms substep back
                self._observed_qpos = self.data.qpos.copy()
            mujoco.mj_step(self.model, self.data)
        self.elapsed_steps += 1

        evaluation = self.evaluate()
        success_now = bool(evaluation["success_now"])
        self._hold = self._hold + 1 if success_now else 0
        success = self._hold >= self.task_spec.hold_steps
        if evaluation["stages"].keys() != set(self.task_spec.stages[:-1]):
            raise ValueError(
                f"{self.task_spec.name}'s evaluate() reports the stages {sorted(evaluation['stages'])}, its spec "
                f"declares {list(self.task_spec.stages[:-1])} (and the last, {self.task_spec.stages[-1]!r}, is the "
                "success): make them the same"
            )
        self._record_stages({**evaluation["stages"], self.task_spec.stages[-1]: success})
        reward = self.compute_reward(evaluation, success)
        obs = self.get_obs()
        terminated = success and self.end_on_success
        return obs, reward, terminated, False, self._info(success_now, self.task_info(evaluation))

    def check_action(self, action: np.ndarray) -> np.ndarray:
        """The action as float64 of the task's shape, finite, clipped to [-1, 1]; else a clear error."""
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        expected = (self.task_spec.action_dim,)
        if action.shape != expected:
            raise ValueError(
                f"{self.task_spec.name} expects an action of shape {expected}, got {action.shape}"
            )
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action contains NaN or inf: {action}")
        return np.clip(action, -1.0, 1.0)

    def _record_stages(self, reached: dict[str, bool]) -> None:
        """Note the first step at which each of the spec's stages was reached."""
        for stage in self.task_spec.stages:
            if reached[stage] and self._stages[stage] is None:
                self._stages[stage] = self.elapsed_steps

    def episode_stages(self) -> dict[str, int | None]:
        """For each stage of the task's spec, the first step (1-based) at which it was reached in this
        episode, or None. Read by ``fm_il_apps.evaluate`` (``fm-il eval``) to say where failed episodes stopped."""
        return dict(self._stages)

    def _info(self, success_now: bool, task_info: dict) -> dict:
        return {
            "is_success": self._hold >= self.task_spec.hold_steps,
            "success_now": success_now,
            **task_info,
        }

    # ---- hooks for tasks ---------------------------------------------------------------------------
    def initialize_episode(self, rng: np.random.Generator, options: dict) -> None:
        """Choose the episode's object and place everything (``rng`` is the env's seeded generator)."""
        raise NotImplementedError

    def set_action(self, action: np.ndarray) -> None:
        """Turn a validated action into the controllers' targets for this control step."""
        raise NotImplementedError

    def update_controls(self) -> None:
        """Write ``data.ctrl`` from the controllers (called at ``controller_hz`` during the step)."""
        raise NotImplementedError

    def evaluate(self) -> dict:
        """The task's success conditions now: ``{"success_now": bool, "stages": {stage: bool for every
        stage but the last}, ...}`` plus whatever ``compute_reward`` and ``task_info`` read."""
        raise NotImplementedError

    def compute_reward(self, evaluation: dict, success: bool) -> float:
        raise NotImplementedError

    def task_info(self, evaluation: dict | None) -> dict:
        """Task-specific entries of ``info`` (``evaluation`` is None at reset)."""
        return {}

    def geom_class(self, model: mujoco.MjModel) -> np.ndarray:
        """Class index (or ``UNLABELLED`` / ``REMOVED``) of every geom."""
        raise NotImplementedError

    def frame_poses(self) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def robot_state(self) -> np.ndarray:
        raise NotImplementedError

    def robot_kinematics(self) -> RobotKinematics:
        """The robot's forward kinematics from its own MJCF (``fm_il.kinematics``; built once per env)."""
        raise NotImplementedError

    def kinematics(self) -> RobotKinematics:
        if getattr(self, "_kinematics", None) is None:
            self._kinematics = self.robot_kinematics()
        return self._kinematics

    def joint_positions(self) -> np.ndarray:
        """What the robot reports of itself, at the instant the observation shows: the positions of
        ``kinematics().joints`` (the mobile base's planar joints are its odometry). After a step that is
        the qpos before the last physics substep, where the bodies, sites and cameras stand."""
        model = self.model
        qpos = self.data.qpos if getattr(self, "_observed_qpos", None) is None else self._observed_qpos
        return qpos[[model.jnt_qposadr[model.joint(j).id] for j in self.kinematics().joints]].copy()

    def goal_position(self) -> np.ndarray:
        raise NotImplementedError

    table_height: float = 0.0  # points at or below this z are the ground / table and are removed

    # ---- model switching ---------------------------------------------------------------------
    def _use_model(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Point the cameras, colour and class tables at a (possibly new) compiled model."""
        if model is self.model:
            return
        self._close_cameras()
        self.model, self.data = model, data
        self._geom_class = self._observed_classes(model)
        self._geom_rgb = geom_colours(model)
        h, w = self.camera_size
        if self.observation == "rgbd":  # every pixel's depth, as a depth camera gives it (no culling)
            self._cameras = [RGBDCamera(model, name, h, w) for name in self.camera_names]
        elif self.camera_backend == "ray":
            skip = self._geom_class == REMOVED  # rays that can only end on removed geoms are not cast
            self._cameras = [RayCastCamera(model, name, h, w, skip_geoms=skip) for name in self.camera_names]
        else:
            self._cameras = [GLDepthCamera(model, name, h, w) for name in self.camera_names]

    def relabel_geoms(self) -> None:
        """Recompute the geom classes (tasks whose classes change per episode, e.g. which part is the
        target, call it after choosing). The removed geoms must stay the same: the cameras skip them."""
        classes = self._observed_classes(self.model)
        if not np.array_equal(classes == REMOVED, self._geom_class == REMOVED):
            raise ValueError("relabel_geoms may not change which geoms are removed")
        self._geom_class = classes

    def _observed_classes(self, model: mujoco.MjModel) -> np.ndarray:
        """``geom_class``, with the robot's classes ``REMOVED`` when the cloud leaves out robot points."""
        classes = self.geom_class(model)
        if not self.robot_points:
            classes = np.where(np.isin(classes, [self.class_id(c) for c in self.task_spec.robot_classes]),
                               REMOVED, classes)  # fmt: skip
        return classes

    def _close_cameras(self) -> None:
        for cam in self._cameras:
            if hasattr(cam, "close"):
                cam.close()
        self._cameras = []
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ---- observation ---------------------------------------------------------------------------
    def fovea_spheres(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Bounding spheres (centres, radii) of the ``fovea_class`` geoms, or None."""
        if self.fovea_class is None or self.camera_backend != "ray":
            return None
        geoms = np.flatnonzero(self._geom_class == self.class_id(self.fovea_class))
        if not len(geoms):
            return None
        return self.data.geom_xpos[geoms], self.model.geom_rbound[geoms]

    def fused_point_cloud(self) -> tuple[np.ndarray, np.ndarray]:
        """Every camera's points now, fused: ``(features, class ids)`` before sampling."""
        fovea = self.fovea_spheres()
        if fovea is None:
            captures = [cam.capture(self.data) for cam in self._cameras]
        else:
            captures = [cam.capture(self.data, fovea, self.fovea_rays) for cam in self._cameras]
        return fuse_captures(
            captures, self._geom_class, self._geom_rgb, len(self.seg_classes), min_z=self.table_height + 1e-3
        )

    def capture_point_cloud(self) -> np.ndarray:
        return sample_point_cloud(*self.fused_point_cloud(), self.n_points, self._np_random_pc)

    def rgbd_space(self) -> gym.spaces.Dict:
        """An RGB-D observation: per camera its RGB image and depth map, the robot state, the goal and the
        robot's joint positions; nothing only a simulator knows. Depth is what a RealSense gives through
        LeRobot's camera (``read_depth``): uint16 millimetres, 0 where nothing returns."""
        h, w = self.camera_size
        names = [camera_key_name(c) for c in self.camera_names]
        return gym.spaces.Dict({
            ENV_PIXELS_KEY: gym.spaces.Dict({n: gym.spaces.Box(0, 255, (h, w, 3), np.uint8) for n in names}),
            **{env_depth_key(n): gym.spaces.Box(0, DEPTH_MM_MAX, (h, w, 1), np.uint16) for n in names},
            ENV_STATE_KEY: gym.spaces.Box(-np.inf, np.inf, (self.state_dim,), np.float32),
            ENV_GOAL_KEY: gym.spaces.Box(-np.inf, np.inf, (GOAL_DIM,), np.float32),
            ENV_JOINTS_KEY: gym.spaces.Box(-np.inf, np.inf, (len(self.kinematics().joints),), np.float32),
        })  # fmt: skip

    def rgbd_observation(self) -> dict:
        pixels, obs = {}, {}
        for cam in self._cameras:
            rgb, depth = cam.capture(self.data, self._geom_rgb)
            pixels[camera_key_name(cam.camera)] = rgb
            obs[env_depth_key(camera_key_name(cam.camera))] = depth_to_millimetres(depth)[..., None]
        return {ENV_PIXELS_KEY: pixels, **obs, ENV_STATE_KEY: self.robot_state().astype(np.float32),
                ENV_GOAL_KEY: self.goal_position().astype(np.float32),
                ENV_JOINTS_KEY: self.joint_positions().astype(np.float32)}  # fmt: skip

    def get_obs(self) -> dict[str, np.ndarray] | np.ndarray:
        if self.observation == "state":
            return self.privileged_state()
        if self.observation == "rgbd":
            return self.rgbd_observation()
        obs = {
            ENV_POINT_CLOUD_KEY: self.capture_point_cloud(),
            ENV_STATE_KEY: self.robot_state().astype(np.float32),
            ENV_GOAL_KEY: self.goal_position().astype(np.float32),
        }
        for name, pose in self.frame_poses().items():
            obs[env_pose_key(name)] = pose.astype(np.float32)
        return obs

    def privileged_state(self) -> np.ndarray:
        """Simulator truth for state-based RL experts, in the robot-base frame (so it does not depend on
        where the robot stands): ``TaskSpec.privileged_layout``."""
        poses = self.frame_poses()
        state = base_frame_state(self.robot_state(), poses, self.goal_position(), self.frames)
        to_base = se3.invert(se3.pose_to_matrix(poses["base"]))
        extras = np.asarray(self.privileged_extras(to_base[:3, :3]), dtype=np.float64).reshape(-1)
        return np.concatenate([state, extras]).astype(np.float32)

    def privileged_extras(self, world_to_base: np.ndarray) -> np.ndarray:
        """The task's ``TaskSpec.privileged_extras`` (``world_to_base`` rotates world vectors into the base
        frame)."""
        raise NotImplementedError

    def seed_point_sampling(self, seed: int | None) -> None:
        self._np_random_pc = np.random.default_rng(seed)

    # ---- rendering ----------------------------------------------------------------------------------
    render_camera: str = ""

    def render(self) -> np.ndarray:
        if self._renderer is None:
            h, w = self.render_size
            self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, w)
            self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, h)
            self._renderer = mujoco.Renderer(self.model, h, w)
        self._renderer.update_scene(self.data, camera=self.render_camera)
        return self._renderer.render().copy()

    def close(self) -> None:
        self._close_cameras()


def classify_geoms_by_body(
    model: mujoco.MjModel, rules: list[tuple[str, int]], removed: tuple[str, ...]
) -> np.ndarray:
    """Geom classes from body/geom name prefixes: the first rule whose prefix matches the body wins."""
    classes = np.full(model.ngeom, UNLABELLED, dtype=np.int64)
    for g in range(model.ngeom):
        geom_name = model.geom(g).name
        body_name = model.body(model.geom_bodyid[g]).name
        if geom_name in removed or body_name in removed:
            classes[g] = REMOVED
            continue
        for prefix, cls in rules:
            if body_name.startswith(prefix):
                classes[g] = cls
                break
    return classes
