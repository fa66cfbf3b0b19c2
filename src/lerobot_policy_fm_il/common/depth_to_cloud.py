"""The LeRobot processor step that builds the fused point cloud from RGB-D images.

A real robot (or an RGB-D dataset, ``fm-il generate --observation rgbd``) gives per camera an RGB image, a
depth map in metres and the camera's calibration: intrinsics, and the optical frame's world pose, fixed for
a camera mounted in the world or read per step (``observation.camera_pose.<camera>``) for a camera that moves
with the robot. ``DepthToCloudProcessorStep`` back-projects every camera's depth (``fm_il.rgbd``), fuses the
cameras, removes the ground (z at or below ``min_z`` in the world) and what lies beyond ``max_depth``, and
samples ``n_points`` points: ``observation.point_cloud`` ``(B, N, 6)``, xyz and rgb, which the frame-transform
step then re-expresses in the candidate frames. It runs in the policy's preprocessor, so training, evaluation
and a robot's control loop build the cloud with the same code.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import ObservationProcessorStep, ProcessorStepRegistry

from fm_il.errors import ConfigError
from fm_il.frames import POINT_CLOUD_KEY, camera_pose_key, depth_key, image_key
from fm_il.pointcloud import N_POINTS
from fm_il.rgbd import Intrinsics, depth_to_points

# How the fused points are cut to the policy's budget (benchmarks/bench_sampling.py measures them): uniformly
# at random (large surfaces get most points), farthest-point sampling (fpsample's bucket FPS: even coverage,
# so small parts such as a handle keep their points, as the simulator's class-balanced sampler does with
# segmentation), or one random point per voxel of ``voxel_size`` metres (then random among voxels).
SAMPLINGS = ("random", "fps", "voxel")
# Depth units and their size in metres. LeRobot's datasets hand depth maps out in millimetres unless told
# otherwise (``depth_output_unit``, default "mm"), as a RealSense reports them.
DEPTH_UNITS = {"m": 1.0, "mm": 1e-3}


def _depth_batch(depth: torch.Tensor, camera: str) -> torch.Tensor:
    """A depth map as LeRobot gives it, ``(B, 1, H, W)``, ``(B, H, W, 1)``, ``(B, H, W)`` or unbatched -> ``(B, H, W)``."""
    if depth.ndim == 4:
        depth = depth[:, 0] if depth.shape[1] == 1 else depth[..., 0]
    elif depth.ndim == 2:
        depth = depth[None]
    if depth.ndim != 3:
        raise ValueError(
            f"{depth_key(camera)} must be a (batch, 1, H, W) depth map, got {tuple(depth.shape)}"
        )
    return depth


def _rgb_batch(rgb: torch.Tensor, camera: str, n: int) -> torch.Tensor:
    """An RGB image ``(B, 3, H, W)`` in [0, 1] (LeRobot's layout) or unbatched -> ``(B, H*W, 3)``."""
    if rgb.ndim == 3:
        rgb = rgb[None]
    if rgb.ndim != 4 or rgb.shape[1] != 3 or rgb.shape[2] * rgb.shape[3] != n:
        raise ValueError(f"{image_key(camera)} must be a (batch, 3, H, W) image the size of its depth map, "
                         f"got {tuple(rgb.shape)}")  # fmt: skip
    return rgb.flatten(2).transpose(1, 2)


@ProcessorStepRegistry.register("fm_il_depth_to_cloud")
@dataclass
class DepthToCloudProcessorStep(ObservationProcessorStep):
    """RGB-D images -> ``observation.point_cloud`` ``(B, n_points, 6)`` (world xyz, rgb in [0, 1]).

    ``cameras``: per camera name, ``{"intrinsics": [fx, fy, cx, cy, width, height], "pose": [x, y, z, qw, qx,
    qy, qz] or None}``; None reads the pose per step from ``observation.camera_pose.<camera>``."""

    cameras: dict[str, dict] = field(default_factory=dict)
    n_points: int = N_POINTS
    min_z: float = 1e-3
    max_depth: float = 5.0
    sampling: str = "random"
    seed: int = 0
    depth_unit: str = "mm"
    voxel_size: float = 0.01

    def __post_init__(self) -> None:
        if not self.cameras:
            raise ConfigError(
                "fm_il_depth_to_cloud needs at least one camera's calibration (cameras={name: ...})"
            )
        if self.sampling not in SAMPLINGS:
            raise ConfigError(f"unknown sampling {self.sampling!r}; choose one of {list(SAMPLINGS)}")
        if self.depth_unit not in DEPTH_UNITS:
            raise ConfigError(f"unknown depth_unit {self.depth_unit!r}; choose one of {list(DEPTH_UNITS)} (the unit the "
                              "depth maps arrive in: LeRobot's datasets give mm unless depth_output_unit says otherwise)")  # fmt: skip
        if self.sampling == "voxel" and not self.voxel_size > 0:
            raise ConfigError(f"voxel_size must be > 0 metres, got {self.voxel_size}")
        if self.n_points < 1:
            raise ConfigError(f"n_points must be >= 1, got {self.n_points}")
        self._intrinsics = {}
        for name, calib in self.cameras.items():
            if "intrinsics" not in calib:
                raise ConfigError(f"camera {name!r} has no intrinsics: give [fx, fy, cx, cy, width, height] "
                                  "from its calibration")  # fmt: skip
            try:
                self._intrinsics[name] = Intrinsics.from_list(list(calib["intrinsics"]))
            except ValueError as e:
                raise ConfigError(f"camera {name!r}: {e}") from None
            pose = calib.get("pose")
            if pose is not None and len(pose) != 7:
                raise ConfigError(f"camera {name!r}: pose must be [x, y, z, qw, qx, qy, qz], got {pose}")
        self._generator = torch.Generator().manual_seed(self.seed)

    def _camera_pose(
        self, observation: dict[str, Any], name: str, batch: int, like: torch.Tensor
    ) -> torch.Tensor:
        pose = self.cameras[name].get("pose")
        if pose is not None:
            return torch.as_tensor(pose, dtype=like.dtype, device=like.device).expand(batch, 7)
        key = camera_pose_key(name)
        if key not in observation:
            raise KeyError(f"camera {name!r} has no fixed pose in its calibration and the observation has no {key!r}: "
                           "give its extrinsics (cameras.<name>.pose) or compute its pose from the robot's kinematics")  # fmt: skip
        pose = observation[key].to(like)
        if pose.shape != (batch, 7):
            raise ValueError(f"{key} must have shape ({batch}, 7), got {tuple(pose.shape)}")
        return pose

    def fused(self, observation: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
        """Every camera's points ``(B, M, 6)`` and which are kept ``(B, M)``, before sampling."""
        points, keep = [], []
        for name, intr in self._intrinsics.items():
            for key in (depth_key(name), image_key(name)):
                if key not in observation:
                    raise KeyError(f"camera {name!r} needs {key!r}, which the observation lacks")
            depth = _depth_batch(observation[depth_key(name)], name).float() * DEPTH_UNITS[self.depth_unit]
            pose = self._camera_pose(observation, name, depth.shape[0], depth)
            xyz, valid = depth_to_points(depth, intr, pose)
            rgb = _rgb_batch(observation[image_key(name)].to(depth), name, xyz.shape[1])
            flat = depth.flatten(1)
            valid = valid & (flat <= self.max_depth) & (xyz[..., 2] > self.min_z) & torch.isfinite(flat)
            points.append(torch.cat([xyz, rgb], dim=-1))
            keep.append(valid)
        return torch.cat(points, dim=1), torch.cat(keep, dim=1)

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        points, keep = self.fused(observation)
        clouds = []
        for b in range(points.shape[0]):
            idx = keep[b].nonzero().flatten()
            if len(idx) == 0:
                raise ValueError("the depth maps hold no point above the ground within max_depth (batch row "
                                 f"{b}): check depth_unit ({self.depth_unit!r}) and the cameras' calibration")  # fmt: skip
            pick = self._sample(points[b, idx, :3])
            clouds.append(points[b, idx[pick.to(idx.device)]])
        observation[POINT_CLOUD_KEY] = torch.stack(clouds)
        return observation

    def _sample(self, xyz: torch.Tensor) -> torch.Tensor:
        """``n_points`` indices into ``xyz`` ``(M, 3)``, on the CPU. Every random draw comes from the step's own
        CPU generator, so a device gives the same points; fpsample is a CPU (numpy) library, so the points go
        to the CPU for it, and only the indices come back."""
        m, n = len(xyz), self.n_points
        if self.sampling == "fps" and m > n:
            import fpsample

            start = int(torch.randint(m, (1,), generator=self._generator))
            cloud = xyz.detach().to("cpu", torch.float32).numpy()
            return torch.from_numpy(
                fpsample.bucket_fps_kdline_sampling(cloud, n, h=7, start_idx=start).astype(np.int64)
            )
        pool = torch.arange(m)
        if self.sampling == "voxel":
            pool = self._voxel_representatives(xyz.detach().to("cpu", torch.float32))
        if len(pool) >= n:
            return pool[torch.randperm(len(pool), generator=self._generator)[:n]]
        # too few: all of them, then repeats of any point (as the simulator's sampler pads a small class)
        return torch.cat([pool, torch.randint(m, (n - len(pool),), generator=self._generator)])

    def _voxel_representatives(self, xyz: torch.Tensor) -> torch.Tensor:
        """One random point per occupied voxel: shuffled first, so the first point seen of a voxel is random."""
        order = torch.randperm(len(xyz), generator=self._generator)
        cells = torch.floor(xyz[order] / self.voxel_size).to(torch.int64)
        _, inverse = torch.unique(cells, dim=0, return_inverse=True)
        first = torch.full((int(inverse.max()) + 1,), len(xyz), dtype=torch.int64)
        first.scatter_reduce_(0, inverse, torch.arange(len(xyz)), reduce="amin")
        return order[first]

    def get_config(self) -> dict[str, Any]:
        return {"cameras": self.cameras, "n_points": self.n_points, "min_z": self.min_z,
                "max_depth": self.max_depth, "sampling": self.sampling, "seed": self.seed,
                "depth_unit": self.depth_unit, "voxel_size": self.voxel_size}  # fmt: skip

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        obs = features.get(PipelineFeatureType.OBSERVATION, {})
        obs[POINT_CLOUD_KEY] = PolicyFeature(FeatureType.STATE, (self.n_points, 6))
        return features
