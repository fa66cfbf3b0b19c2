"""The target part's frame estimated from the points alone (no segmentation, no simulator pose).

The paper's target frame is the ground-truth pose of the part to interact with, which a real robot does not
have. Here it comes from the scene's points once the robot's own points are taken out (the robot knows its
body: ``fm_il.kinematics.RobotKinematics.robot_depth``) and from one reference point a task declares
(``TaskSpec.target_estimate``): the part to interact with holds the scene point nearest the reference. The
cabinets' goal is where the target handle will be when open, so the scene point nearest it is on the target
handle (it protrudes toward the goal); MoveBucket's bucket is the object nearest the robot's base. The frame's
origin is the centroid of the scene points within ``radius`` of that point (or a round object's base,
``centre="circle"``); its z axis the world's up; its x
axis either the horizontal normal of the surface there (``orient="face"``: the smallest principal axis of the
points within ``face_radius``, a cabinet part's front, along which a drawer's and a door's link frame have
their x axis), turned toward the robot, or the horizontal direction from the robot to the origin
(``orient="toward"``: a round bucket has no heading of its own).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

ORIENTS = ("face", "toward")
CENTRES = ("mean", "circle")


@dataclass(frozen=True)
class TargetEstimate:
    reference: str  # "goal" (observation.goal_pos) or a frame the robot's kinematics gives (e.g. "base")
    radius: float  # metres around the nearest scene point whose centroid is the origin
    orient: str = "face"
    face_radius: float = 0.12  # metres of surface whose normal is the x axis (orient="face")
    # "mean": the centroid; "circle": a round upright object's base (on the axis of a circle fitted to the
    # points' x, y, since a camera sees half of it and that half's centroid lies off the axis; at its lowest
    # point, where it stands)
    centre: str = "mean"

    def __post_init__(self) -> None:
        if self.orient not in ORIENTS:
            raise ValueError(f"unknown orient {self.orient!r}; choose one of {list(ORIENTS)}")
        if self.centre not in CENTRES:
            raise ValueError(f"unknown centre {self.centre!r}; choose one of {list(CENTRES)}")


def circle_fit(xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Least-squares circle through ``(N, 2)`` points (Kasa's fit: x^2 + y^2 = 2 a x + 2 b y + c) -> (centre
    ``(2,)``, radius)."""
    design = torch.cat([2 * xy, torch.ones_like(xy[:, :1])], dim=1)
    a, b, c = torch.linalg.lstsq(design, (xy**2).sum(1, keepdim=True)).solution[:, 0]
    return torch.stack([a, b]), (c + a**2 + b**2).clamp_min(0).sqrt()


def round_object_base(points: torch.Tensor, band: float = 0.02, rounds: int = 3) -> torch.Tensor:
    """A round upright object's base ``(3,)`` from its points and whatever lies around it (a floor or a
    platform it stands on): the circle is refitted to the points within ``band`` of the last fit's rim, so
    the surroundings drop out, and the base is the lowest of the points on or inside the rim."""
    inliers = points
    for _ in range(rounds):
        centre, radius = circle_fit(inliers[:, :2])
        off_rim = ((points[:, :2] - centre).norm(dim=1) - radius).abs()
        if int((off_rim <= band).sum()) < 3:
            break
        inliers = points[off_rim <= band]
    on = points[(points[:, :2] - centre).norm(dim=1) <= radius + band]
    return torch.cat([centre, (on if len(on) else points)[:, 2].min()[None]])


def estimate_target_pose(xyz: torch.Tensor, reference: torch.Tensor, robot: torch.Tensor,
                         how: TargetEstimate) -> torch.Tensor:  # fmt: skip
    """``xyz`` ``(N, 3)`` world points of the scene (no robot), ``reference`` and ``robot`` (the robot base's
    position) ``(3,)`` -> pose ``(7,)`` ``[x, y, z, qw, qx, qy, qz]`` of the estimated target frame."""
    from fm_il import se3

    if len(xyz) == 0:
        raise ValueError(
            "no scene point is left to estimate the target from (all were the robot's or the ground)"
        )
    device = xyz.device
    xyz, reference, robot = xyz.double().cpu(), reference.double().cpu(), robot.double().cpu()
    seed = xyz[(xyz - reference).norm(dim=-1).argmin()]
    near = (xyz - seed).norm(dim=-1)
    cluster = xyz[near <= how.radius]
    origin = cluster.mean(0)
    if how.centre == "circle" and len(cluster) >= 3:
        origin = round_object_base(cluster)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    toward = robot - origin
    x = toward
    face = xyz[near <= how.face_radius]
    if how.orient == "face" and len(face) >= 3:
        centred = face - face.mean(0)
        x = torch.linalg.eigh(centred.T @ centred)[1][:, 0]  # the least-spread direction: the face's normal
    x = x - (x @ up) * up  # horizontal: the parts stand upright
    if x.norm() < 1e-9:  # a face seen edge-on or the robot right above: face the robot
        x = toward - (toward @ up) * up
    x = x / x.norm().clamp_min(1e-12)
    if x @ toward < 0:
        x = -x
    mat = torch.eye(4, dtype=torch.float64)
    mat[:3, :3] = torch.stack([x, torch.linalg.cross(up, x), up], dim=1)
    mat[:3, 3] = origin
    return torch.as_tensor(se3.matrix_to_pose(mat.numpy()), dtype=torch.float32, device=device)
