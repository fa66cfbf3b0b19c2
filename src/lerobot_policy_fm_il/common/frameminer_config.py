"""Config fields of the FrameMiners: the list of candidate frames they fuse."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot_policy_fm_il.common.config import PointCloudPolicyConfig


@dataclass
class FrameMinerConfig(PointCloudPolicyConfig):
    """``--policy.frames='[base,ee]'``; dual-arm: ``[base,ee_left,ee_right]``; add ``target`` for the
    target-part frame."""

    frames: list[str] = field(default_factory=lambda: ["base", "ee"])

    def policy_frames(self) -> list[str]:
        return list(self.frames)
