"""Point-cloud augmentation for training (``aug_*`` config fields), on the preprocessed batch.

It runs inside the policy's ``forward`` while training, after the frame transform: LeRobot's processor
pipelines run identically at training and evaluation time, and an augmentation must not run at
evaluation. Every random draw comes from torch's global generator, which ``lerobot-train --seed`` seeds.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from fm_il.frames import FRAME_CLOUDS_KEY, FRAME_GOALS_KEY
from fm_il.se3 import axis_angle_to_matrix


def drop_points(cloud: Tensor, fraction: float) -> Tensor:
    """Replace ``fraction`` of each cloud's points by copies of other points of the same cloud (the
    cloud keeps its size, as the env's sampler pads a small cloud by repetition)."""
    b, n, _ = cloud.shape
    n_drop = int(round(fraction * n))
    if n_drop == 0:
        return cloud
    order = torch.rand(b, n, device=cloud.device).argsort(dim=1)
    dropped, kept = order[:, :n_drop], order[:, n_drop:]
    donors = kept.gather(1, torch.randint(0, n - n_drop, (b, n_drop), device=cloud.device))
    index = torch.arange(n, device=cloud.device).expand(b, n).scatter(1, dropped, donors)
    return cloud.gather(1, index.unsqueeze(-1).expand_as(cloud))


def random_rigid(b: int, max_deg: float, max_translation: float, like: Tensor) -> tuple[Tensor, Tensor]:
    """``b`` rotations (rotation vectors uniform in [-max_deg, max_deg]^3) and translations (uniform in
    [-max_translation, max_translation]^3)."""
    rotvec = (torch.rand(b, 3, device=like.device, dtype=like.dtype) * 2 - 1) * math.radians(max_deg)
    shift = (torch.rand(b, 3, device=like.device, dtype=like.dtype) * 2 - 1) * max_translation
    return axis_angle_to_matrix(rotvec), shift


def augment_batch(batch: dict[str, Tensor], frames: list[str], config) -> dict[str, Tensor]:
    """A copy of ``batch`` with each frame's cloud (and goal) augmented as ``config.aug_*`` say, frame by
    frame (each its own draws, in the frames' order)."""
    out = dict(batch)
    rigid = config.aug_frame_rotation_deg > 0 or config.aug_frame_translation > 0
    clouds, goals = batch[FRAME_CLOUDS_KEY], batch.get(FRAME_GOALS_KEY)
    new_clouds, new_goals = [], []
    for i in range(len(frames)):
        cloud = clouds[:, i]
        goal = None if goals is None else goals[:, i]
        xyz, rest = cloud[..., :3], cloud[..., 3:]
        if rigid:
            rot, shift = random_rigid(cloud.shape[0], config.aug_frame_rotation_deg,
                                      config.aug_frame_translation, cloud)  # fmt: skip
            xyz = xyz @ rot.mT + shift.unsqueeze(1)
            if goal is not None:
                goal = (goal.unsqueeze(1) @ rot.mT).squeeze(1) + shift
        if config.aug_jitter_std > 0:
            xyz = xyz + config.aug_jitter_std * torch.randn_like(xyz)
        cloud = torch.cat([xyz, rest], dim=-1)
        if config.aug_point_dropout > 0:
            cloud = drop_points(cloud, config.aug_point_dropout)
        new_clouds.append(cloud)
        new_goals.append(goal)
    # (F, B, ...) in memory, seen batch first, as the processor lays it out
    out[FRAME_CLOUDS_KEY] = torch.stack(new_clouds).transpose(0, 1)
    if goals is not None:
        out[FRAME_GOALS_KEY] = torch.stack(new_goals).transpose(0, 1)
    return out


def augmentation_enabled(config) -> bool:
    return any(
        getattr(config, name) > 0
        for name in ("aug_jitter_std", "aug_point_dropout", "aug_frame_rotation_deg", "aug_frame_translation")
    )
