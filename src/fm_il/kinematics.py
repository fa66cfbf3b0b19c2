"""Forward kinematics of fm-il's robots from what a real robot reports: its joint positions (and, for the
mobile base, its odometry: the planar joints ``root_x``, ``root_y``, ``root_yaw``).

The model is the robot's own MJCF compiled alone (nothing of the scene, so nothing a real robot could not
know); MuJoCo's ``mj_kinematics`` places every body, site and camera, and the robot's own pose functions
(the same ones the simulator's observations use) read the frames off it. A task's env builds its robot's
``RobotKinematics`` (``PointCloudTaskEnv.kinematics``) and reports the joint positions in its order
(``PointCloudTaskEnv.joint_positions``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np
from dm_control import mjcf

from fm_il import se3
from fm_il.rgbd import Intrinsics, optical_pose


def compile_alone(
    robot: mjcf.RootElement, mount_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> mujoco.MjModel:
    """The robot's MJCF attached to an empty world at ``mount_pos`` (as the task's scene attaches it, so the
    compiled names match the scene's), compiled."""
    world = mjcf.RootElement(model="robot_alone")
    world.compiler.angle = "radian"
    world.worldbody.add("site", name="mount", pos=list(mount_pos)).attach(robot)
    return mujoco.MjModel.from_xml_string(world.to_xml_string(), world.get_assets())


@dataclass
class RobotKinematics:
    """``joints``: the reported joint positions' names, in order (one number each: slides and hinges);
    ``frames(model, data)``: the robot's frame poses ``(7,)`` by name once the model is placed; ``cameras``:
    the cameras the robot carries (their optical frames' poses are returned too)."""

    model: mujoco.MjModel
    joints: tuple[str, ...]
    frames: Callable[[mujoco.MjModel, mujoco.MjData], dict[str, np.ndarray]]
    cameras: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        self.data = mujoco.MjData(self.model)
        ids = [self.model.joint(j).id for j in self.joints]
        one_number = (int(mujoco.mjtJoint.mjJNT_SLIDE), int(mujoco.mjtJoint.mjJNT_HINGE))
        if any(int(self.model.jnt_type[i]) not in one_number for i in ids):
            raise ValueError("RobotKinematics reads one number per joint: slides and hinges only")
        self._qpos = self.model.jnt_qposadr[ids]
        self._cam_ids = [self.model.camera(c).id for c in self.cameras]

    def poses(self, joint_positions: np.ndarray) -> dict[str, np.ndarray]:
        """The world poses of the robot's frames and of its cameras' optical frames."""
        q = np.asarray(joint_positions, dtype=np.float64)
        if q.shape != (len(self.joints),) or not np.isfinite(q).all():
            raise ValueError(f"expected {len(self.joints)} finite joint positions ({', '.join(self.joints)}), "
                             f"got shape {q.shape}")  # fmt: skip
        self.data.qpos[self._qpos] = q
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)  # the cameras' poses
        poses = {
            name: np.asarray(p, dtype=np.float64) for name, p in self.frames(self.model, self.data).items()
        }
        return poses | {
            c: optical_pose(self.data, i) for c, i in zip(self.cameras, self._cam_ids, strict=True)
        }

    def robot_depth(self, joint_positions: np.ndarray, camera_pose: np.ndarray, intrinsics: Intrinsics,
                    max_depth: float = 5.0) -> np.ndarray:  # fmt: skip
        """What a depth camera at ``camera_pose`` (its optical frame, ``(7,)``) would see of the robot alone at
        these joints: depth ``(H*W,)`` along the optical axis, 0 where no ray meets the robot. A pixel whose
        observed depth is this one's is on the robot (a self-filter, as ROS's robot_self_filter does with
        the URDF): what a real robot knows of its own body, no segmentation needed."""
        self.poses(joint_positions)
        h, w = intrinsics.height, intrinsics.width
        v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
        # unit depth along the optical axis: mj_multiRay's distance is then the depth itself
        dirs = np.stack([(u.ravel() - intrinsics.cx) / intrinsics.fx, (v.ravel() - intrinsics.cy) / intrinsics.fy,
                         np.ones(h * w)], axis=-1)  # fmt: skip
        mat = se3.pose_to_matrix(np.asarray(camera_pose, dtype=np.float64))
        world = np.ascontiguousarray(dirs @ mat[:3, :3].T)
        geom, dist = np.zeros(h * w, dtype=np.int32), np.zeros(h * w)
        mujoco.mj_multiRay(self.model, self.data, mat[:3, 3].copy(), world.reshape(-1), None, 1, -1, geom, dist,
                           None, h * w, max_depth)  # fmt: skip
        return np.where(geom >= 0, dist, 0.0)


def task_kinematics(task: str, camera_mount: str | None = None) -> RobotKinematics:
    """The forward kinematics of ``task``'s robot (its env class builds it; nothing of a scene is compiled)."""
    from fm_il.tasks import task_spec

    spec = task_spec(task)
    env_cls = spec.load_env_class()
    env = env_cls(render_mode=None, **({} if camera_mount is None else {"camera_mount": camera_mount}))
    try:
        return env.kinematics()
    finally:
        env.close()
