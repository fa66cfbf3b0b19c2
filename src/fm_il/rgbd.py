"""RGB-D cameras as a real robot has them: an RGB image, a depth image in metres, pinhole intrinsics and the
camera's pose, and the way from them back to a world-frame point cloud.

Conventions are OpenCV's (RealSense, LeRobot's cameras): pixel ``(u, v)`` with u right and v down, the
centre of pixel ``(i, j)`` at ``u = j, v = i`` (so a principal point ``cx = (W - 1) / 2`` is the image's
centre); the optical frame has x right, y down and z forward (the viewing direction), and a
depth is the distance along z. MuJoCo's cameras look along their -z with +y up, so their optical frame is
MuJoCo's camera frame turned by pi about x (``OPTICAL_FROM_MUJOCO``). A depth of 0 means "no return", as a
RealSense reports it. Back-projection (``depth_to_points``) works on numpy arrays and torch tensors alike
(``fm_il.se3``'s rule), so the simulator and the policy's preprocessor share it.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from fm_il import se3
from fm_il.pointcloud import camera_ray_directions

# Rotation taking optical-frame vectors to MuJoCo camera-frame vectors (and back: it is its own inverse).
OPTICAL_FROM_MUJOCO = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera's intrinsics in pixels (no distortion: the simulator's cameras have none)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def of_mujoco_camera(cls, model: mujoco.MjModel, camera: str, height: int, width: int) -> Intrinsics:
        """A MuJoCo camera's intrinsics at ``height x width`` pixels (square pixels, vertical ``fovy``)."""
        fovy = float(model.cam_fovy[model.camera(camera).id])
        focal = 0.5 * height / np.tan(np.deg2rad(fovy) / 2)
        return cls(width=width, height=height, fx=focal, fy=focal, cx=(width - 1) / 2, cy=(height - 1) / 2)

    def as_list(self) -> list[float]:
        """``[fx, fy, cx, cy, width, height]``, how a dataset's feature info stores it."""
        return [self.fx, self.fy, self.cx, self.cy, self.width, self.height]

    @classmethod
    def from_list(cls, values: list[float]) -> Intrinsics:
        if len(values) != 6:
            raise ValueError(f"intrinsics are [fx, fy, cx, cy, width, height], got {values}")
        fx, fy, cx, cy, width, height = values
        if not (fx > 0 and fy > 0 and width >= 1 and height >= 1):
            raise ValueError(f"intrinsics need fx, fy > 0 and a size of at least 1 x 1, got {values}")
        return cls(
            width=int(width), height=int(height), fx=float(fx), fy=float(fy), cx=float(cx), cy=float(cy)
        )


def depth_to_points(depth, intrinsics: Intrinsics, camera_pose):
    """Depth images ``(..., H, W)`` (metres along the optical axis, 0: no return) and optical-frame poses
    ``(..., 7)`` in the world -> world points ``(..., H*W, 3)`` and a validity mask ``(..., H*W)``."""
    h, w = depth.shape[-2:]
    if (h, w) != (intrinsics.height, intrinsics.width):
        raise ValueError(
            f"a {h} x {w} depth image does not fit intrinsics of {intrinsics.height} x {intrinsics.width}"
        )
    if isinstance(depth, torch.Tensor):
        v, u = torch.meshgrid(torch.arange(h, dtype=depth.dtype, device=depth.device),
                              torch.arange(w, dtype=depth.dtype, device=depth.device), indexing="ij")  # fmt: skip
        stack = torch.stack
    else:
        v, u = np.meshgrid(np.arange(h, dtype=depth.dtype), np.arange(w, dtype=depth.dtype), indexing="ij")
        stack = np.stack
    z = depth.reshape(*depth.shape[:-2], h * w)
    x = (u.reshape(-1) - intrinsics.cx) / intrinsics.fx * z
    y = (v.reshape(-1) - intrinsics.cy) / intrinsics.fy * z
    points = se3.transform_points(se3.pose_to_matrix(camera_pose), stack([x, y, z], -1))
    return points, z > 0


def optical_pose(data: mujoco.MjData, cam_id: int) -> np.ndarray:
    """The world pose ``(7,)`` of a MuJoCo camera's optical frame (OpenCV convention)."""
    rot = data.cam_xmat[cam_id].reshape(3, 3) @ OPTICAL_FROM_MUJOCO
    return np.concatenate([data.cam_xpos[cam_id], se3.matrix_to_quat(rot)])


class RGBDCamera:
    """A depth camera in a MuJoCo scene, by ray casting (no GL): per pixel the distance along the optical
    axis to the first geom (0 beyond ``max_depth`` or where no geom is hit) and that geom's albedo as the
    colour (what the simulator's point clouds carry; no shading)."""

    def __init__(self, model: mujoco.MjModel, camera: str, height: int, width: int, max_depth: float = 5.0):
        self.model, self.camera, self.cam_id = model, camera, model.camera(camera).id
        self.intrinsics = Intrinsics.of_mujoco_camera(model, camera, height, width)
        # z = -1 in MuJoCo's camera frame: mj_multiRay's distance is then the depth along the optical axis
        self._dirs = camera_ray_directions(height, width, float(model.cam_fovy[self.cam_id]))
        self._geom_ids = np.zeros(height * width, dtype=np.int32)
        self._dist = np.zeros(height * width)
        self.max_depth = max_depth

    def capture(self, data: mujoco.MjData, geom_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(rgb (H, W, 3) uint8, depth (H, W) float32 metres)``."""
        h, w = self.intrinsics.height, self.intrinsics.width
        pos, rot = data.cam_xpos[self.cam_id], data.cam_xmat[self.cam_id].reshape(3, 3)
        dirs = np.ascontiguousarray(self._dirs @ rot.T)
        mujoco.mj_multiRay(self.model, data, pos, dirs.reshape(-1), None, 1, -1, self._geom_ids, self._dist,
                           None, h * w, self.max_depth)  # fmt: skip
        hit = self._geom_ids >= 0
        depth = np.where(hit, self._dist, 0.0).astype(np.float32)
        rgb = np.zeros((h * w, 3), dtype=np.uint8)
        rgb[hit] = np.round(np.clip(geom_rgb[self._geom_ids[hit]], 0, 1) * 255).astype(np.uint8)
        return rgb.reshape(h, w, 3), depth.reshape(h, w)


DEPTH_MM_MAX = 65535  # uint16 millimetres: a depth camera's raw unit (LeRobot's RealSense ``read_depth``)


def depth_to_millimetres(depth_m: np.ndarray) -> np.ndarray:
    """Metres -> uint16 millimetres, as a depth camera reports them (0 stays "no return")."""
    return np.round(np.clip(depth_m, 0.0, DEPTH_MM_MAX / 1000.0) * 1000.0).astype(np.uint16)


def calibration_from_features(features: dict) -> dict[str, dict]:
    """The cameras' calibration an RGB-D dataset records (``fm_il.generate.rgbd_dataset_features``), as the
    depth-to-cloud step takes it: per camera ``{"intrinsics": [...], "pose": [7] or None}`` (None: the pose
    comes per step from the robot's kinematics). A depth map without its calibration is a named error."""
    from fm_il.frames import IMAGE_PREFIX

    cameras = {}
    for key, ft in features.items():
        info = (ft.get("info") if isinstance(ft, dict) else None) or {}
        if not info.get("is_depth_map"):
            continue
        name = key.removeprefix(IMAGE_PREFIX).removesuffix("_depth")
        missing = [k for k in ("intrinsics", "extrinsics") if k not in info]
        if missing:
            raise ValueError(f"the depth map {key} has no {' or '.join(missing)} in its feature info: record the "
                             "camera's calibration (intrinsics [fx, fy, cx, cy, width, height]; extrinsics: its "
                             "optical frame's world pose, or \"kinematics\" for a camera the robot carries)")  # fmt: skip
        pose = None if info["extrinsics"] == "kinematics" else list(info["extrinsics"])
        cameras[name] = {"intrinsics": list(info["intrinsics"]), "pose": pose}
    return cameras


def rgbd_settings_from_features(features: dict) -> dict | None:
    """What a policy needs to build its clouds from an RGB-D dataset's observations (None for a point-cloud
    dataset): the cameras' calibration, the robot model whose kinematics places the frames and the cameras
    (from ``observation.joints``' info), and the ground height."""
    from fm_il.frames import JOINTS_KEY

    cameras = calibration_from_features(features)
    if not cameras:
        return None
    joints = features.get(JOINTS_KEY)
    kinematics = ((joints.get("info") if isinstance(joints, dict) else None) or {}).get("kinematics")
    if kinematics is None:
        raise ValueError(f"an RGB-D dataset needs {JOINTS_KEY} with its robot model in the feature info "
                         "({'kinematics': {'task': ..., 'camera_mount': ...}}): record the joints with `fm-il generate "
                         "--observation rgbd`")  # fmt: skip
    ground = [float(ft["info"].get("ground_z", 0.0)) for ft in features.values()
              if isinstance(ft, dict) and (ft.get("info") or {}).get("is_depth_map")]  # fmt: skip
    return {"cameras": cameras, "kinematics": dict(kinematics), "ground_z": max(ground)}
