"""Candidate coordinate frames and how observations name them.

Every fm-il observation carries the pose of each candidate frame in the capture (world) frame as
``observation.pose.<frame>`` = ``[x, y, z, qw, qx, qy, qz]``. Single-arm robots have one hand frame
``ee``; dual-arm robots will have ``ee_left`` and ``ee_right``.
"""

from __future__ import annotations

import numpy as np
import torch

from fm_il import se3
from fm_il.errors import ConfigError

CANDIDATE_FRAMES: tuple[str, ...] = ("world", "base", "ee", "ee_left", "ee_right", "target")
FRAME_DESCRIPTIONS = {
    "world": "fixed frame of the scene (the capture frame of the stored cloud)",
    "base": "robot base: base xy position and yaw, z kept (egocentric)",
    "ee": "end effector (tool centre point) of a single-arm robot",
    "ee_left": "left end effector of a dual-arm robot",
    "ee_right": "right end effector of a dual-arm robot",
    "target": "the target part or object (ground-truth pose from the simulator)",
}

# Datasets and policies name the observation's parts by LeRobot's keys (``observation.*``); the env's own
# observation (a gymnasium Dict) by the ENV_* keys. ``lerobot_keys`` maps one to the other; every other
# module derives its keys from these.
POINT_CLOUD_KEY = "observation.point_cloud"
STATE_KEY = "observation.state"
GOAL_KEY = "observation.goal_pos"
POSE_PREFIX = "observation.pose."
ENV_POINT_CLOUD_KEY, ENV_STATE_KEY, ENV_GOAL_KEY = "point_cloud", "agent_pos", "goal_pos"
ENV_POSE_PREFIX = "pose."


def pose_key(frame: str) -> str:
    return f"{POSE_PREFIX}{frame}"


def env_pose_key(frame: str) -> str:
    """The env observation's key of ``frame``'s pose."""
    return f"{ENV_POSE_PREFIX}{frame}"


def lerobot_keys(frames: list[str] | tuple[str, ...]) -> dict[str, str]:
    """Env observation key -> LeRobot key, for an env whose observation has the poses of ``frames``."""
    return {ENV_STATE_KEY: STATE_KEY, ENV_POINT_CLOUD_KEY: POINT_CLOUD_KEY, ENV_GOAL_KEY: GOAL_KEY,
            **{env_pose_key(f): pose_key(f) for f in frames}}  # fmt: skip


def lerobot_observation(obs: dict) -> dict:
    """An env observation under LeRobot's keys, in its own order (the frames are those it has poses of; an
    RGB-D observation's images, depth maps and joints under LeRobot's camera and fm-il's joint keys)."""
    keys = lerobot_keys([k.removeprefix(ENV_POSE_PREFIX) for k in obs if k.startswith(ENV_POSE_PREFIX)])
    keys[ENV_JOINTS_KEY] = JOINTS_KEY
    out = {}
    for k, v in obs.items():
        if k == ENV_PIXELS_KEY:
            out |= {image_key(cam): img for cam, img in v.items()}
        elif k.startswith("images.") and k.endswith("_depth"):
            out[depth_key(k.removeprefix("images.").removesuffix("_depth"))] = v
        else:
            out[keys[k]] = v
    return out


def posed_frames(keys) -> list[str]:
    """The frames whose poses a collection of LeRobot keys holds, sorted (for error messages)."""
    return sorted(k.removeprefix(POSE_PREFIX) for k in keys if k.startswith(POSE_PREFIX))


def base_frame_state(robot_state: se3.Array, poses: dict[str, se3.Array], goal: se3.Array,
                     frames: tuple[str, ...]) -> se3.Array:  # fmt: skip
    """The robot state, then each frame other than world and base (position, x and y axes), then the goal
    position, all in the robot-base frame, so the numbers do not depend on where the robot stands. numpy or
    torch, any leading batch shape. The first part of the state experts' privileged state
    (``TaskSpec.privileged_layout``) and, computed from an observation's own keys, what the residual RL
    critics read besides the policy's features (``fm_il_apps.rl.residual_td3``)."""
    to_base = se3.invert(se3.pose_to_matrix(poses["base"]))
    parts = [robot_state]
    for name in frames:
        if name not in ("world", "base"):
            rel = se3.compose(to_base, se3.pose_to_matrix(poses[name]))
            parts += [rel[..., :3, 3], rel[..., :3, 0], rel[..., :3, 1]]
    parts.append(se3.transform_points(to_base, goal[..., None, :])[..., 0, :])
    if isinstance(robot_state, torch.Tensor):
        return torch.cat([p.to(robot_state.dtype) for p in parts], dim=-1)
    return np.concatenate([np.asarray(p, dtype=robot_state.dtype) for p in parts], axis=-1)


# What the frame-transform processor step adds for the policy: the cloud re-expressed in each of its frames,
# ``(B, F, N, C)`` in the order of the step's (and the policy's) frames, and the goal in each, ``(B, F, 3)``.
# An RGB-D observation (``fm-il generate --observation rgbd``; LeRobot's camera key names): per camera its
# RGB image, its depth map (``<camera>_depth``, as LeRobot's depth cameras name it) and, for a camera that
# moves with the robot, its optical frame's world pose (computed from the robot's kinematics).
IMAGE_PREFIX = "observation.images."
CAMERA_POSE_PREFIX = "observation.camera_pose."


JOINTS_KEY = "observation.joints"  # the robot's reported joint positions (fm_il.kinematics' order)
# the env's own keys of an RGB-D observation (LeRobot's preprocess_observation maps "pixels" to images and
# passes the others through under "observation.")
ENV_PIXELS_KEY, ENV_JOINTS_KEY = "pixels", "joints"


def env_depth_key(camera: str) -> str:
    return f"images.{camera}_depth"


def camera_key_name(camera: str) -> str:
    """A camera's name in observation keys: the simulator's name without its attachment prefix (feature
    names may not contain "/")."""
    return camera.rsplit("/", 1)[-1]


def image_key(camera: str) -> str:
    return f"{IMAGE_PREFIX}{camera}"


def depth_key(camera: str) -> str:
    return f"{IMAGE_PREFIX}{camera}_depth"


def camera_pose_key(camera: str) -> str:
    return f"{CAMERA_POSE_PREFIX}{camera}"


FRAME_CLOUDS_KEY = f"{POINT_CLOUD_KEY}.frames"
FRAME_GOALS_KEY = f"{GOAL_KEY}.frames"


def check_frames(
    frames: list[str] | tuple[str, ...], available: list[str] | tuple[str, ...] | None = None
) -> None:
    """Raise a ``ConfigError`` naming any frame that is unknown or absent from ``available``."""
    if not frames:
        raise ConfigError("at least one frame is needed")
    for f in frames:
        if f not in CANDIDATE_FRAMES:
            raise ConfigError(f"unknown frame {f!r}; candidate frames are {list(CANDIDATE_FRAMES)}")
        if available is not None and f not in available:
            raise ConfigError(f"frame {f!r} is not provided by this task/dataset; it has {list(available)}")
