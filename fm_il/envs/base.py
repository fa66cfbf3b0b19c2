"""What every fm-il MuJoCo task shares: point-cloud capture, frame poses, control timing, rendering.

A task subclass builds its scene with ``dm_control.mjcf`` and says which geoms belong to which
segmentation class; this base class turns the simulator state into the fm-il observation dict:
``point_cloud`` (N, 3 + 3 + K) in the world (capture) frame, ``agent_pos``, ``goal_pos`` and one
``pose.<frame>`` per candidate frame.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from fm_il.frames import check_frames
from fm_il.pointcloud import (
    REMOVED,
    UNLABELLED,
    GLDepthCamera,
    RayCastCamera,
    fuse_captures,
    geom_colours,
    sample_point_cloud,
)

CAMERA_BACKENDS = ("ray", "gl")


class PointCloudTaskEnv(gym.Env):
    """Base class: subclasses set the class attributes and implement the scene and task hooks."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}
    frames: tuple[str, ...] = ()
    seg_classes: tuple[str, ...] = ()
    camera_names: tuple[str, ...] = ()
    control_hz = 20
    sim_timestep = 0.002  # 500 Hz physics

    def __init__(
        self,
        n_points: int = 1200,
        camera_backend: str = "ray",
        camera_height: int = 64,
        camera_width: int = 80,
        render_mode: str | None = "rgb_array",
        render_height: int = 240,
        render_width: int = 320,
    ):
        if camera_backend not in CAMERA_BACKENDS:
            raise ValueError(f"unknown camera_backend {camera_backend!r}; use one of {CAMERA_BACKENDS}")
        if n_points < 1:
            raise ValueError(f"n_points must be positive, got {n_points}")
        check_frames(self.frames)
        self.n_points = n_points
        self.camera_backend = camera_backend
        self.camera_size = (camera_height, camera_width)
        self.render_mode = render_mode
        self.render_size = (render_height, render_width)
        self.n_substeps = int(round(1.0 / (self.control_hz * self.sim_timestep)))
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self._cameras: list[Any] = []
        self._renderer: mujoco.Renderer | None = None
        self._np_random_pc = np.random.default_rng(0)
        n_feat = 6 + len(self.seg_classes)
        self.observation_space = gym.spaces.Dict(
            {
                "point_cloud": gym.spaces.Box(-np.inf, np.inf, (n_points, n_feat), np.float32),
                "agent_pos": gym.spaces.Box(-np.inf, np.inf, (self.state_dim,), np.float32),
                "goal_pos": gym.spaces.Box(-np.inf, np.inf, (3,), np.float32),
                **{f"pose.{f}": gym.spaces.Box(-np.inf, np.inf, (7,), np.float32) for f in self.frames},
            }
        )

    # ---- hooks for subclasses -------------------------------------------------------------
    state_dim: int = 0

    def geom_class(self, model: mujoco.MjModel) -> np.ndarray:
        """Class index (or ``UNLABELLED`` / ``REMOVED``) of every geom."""
        raise NotImplementedError

    def frame_poses(self) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def robot_state(self) -> np.ndarray:
        raise NotImplementedError

    def goal_position(self) -> np.ndarray:
        raise NotImplementedError

    robot_type: str | None = None  # LeRobotDataset metadata
    table_height: float = 0.0  # points at or below this z are the ground / table and are removed

    # ---- model switching ---------------------------------------------------------------------
    def _use_model(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Point the cameras, colour and class tables at a (possibly new) compiled model."""
        if model is self.model:
            return
        self._close_cameras()
        self.model, self.data = model, data
        self._geom_class = self.geom_class(model)
        self._geom_rgb = geom_colours(model)
        h, w = self.camera_size
        cam_cls = RayCastCamera if self.camera_backend == "ray" else GLDepthCamera
        self._cameras = [cam_cls(model, name, h, w) for name in self.camera_names]

    def _close_cameras(self) -> None:
        for cam in self._cameras:
            if hasattr(cam, "close"):
                cam.close()
        self._cameras = []
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ---- observation ---------------------------------------------------------------------------
    def capture_point_cloud(self) -> np.ndarray:
        captures = [cam.capture(self.data) for cam in self._cameras]
        feats, classes = fuse_captures(
            captures, self._geom_class, self._geom_rgb, len(self.seg_classes), min_z=self.table_height + 1e-3
        )
        return sample_point_cloud(feats, classes, self.n_points, self._np_random_pc)

    def get_obs(self) -> dict[str, np.ndarray]:
        obs = {
            "point_cloud": self.capture_point_cloud(),
            "agent_pos": self.robot_state().astype(np.float32),
            "goal_pos": self.goal_position().astype(np.float32),
        }
        for name, pose in self.frame_poses().items():
            obs[f"pose.{name}"] = pose.astype(np.float32)
        return obs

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
