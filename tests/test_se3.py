import numpy as np
import pytest
import torch

from fm_il import se3


def random_poses(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.concatenate([rng.uniform(-1, 1, size=(n, 3)), q], axis=1)


@pytest.mark.parametrize("seed", range(5))
def test_pose_matrix_round_trip_and_rotation_properties(seed):
    rng = np.random.default_rng(seed)
    poses = random_poses(rng, 16)
    mats = se3.pose_to_matrix(poses)
    rot = mats[:, :3, :3]
    np.testing.assert_allclose(
        rot @ np.swapaxes(rot, 1, 2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
    back = se3.matrix_to_pose(mats)
    # q and -q are the same rotation: compare matrices, and positions exactly
    np.testing.assert_allclose(se3.pose_to_matrix(back), mats, atol=1e-10)


@pytest.mark.parametrize("seed", range(5))
def test_invert_and_compose(seed):
    rng = np.random.default_rng(seed)
    a, b = se3.pose_to_matrix(random_poses(rng, 8)), se3.pose_to_matrix(random_poses(rng, 8))
    np.testing.assert_allclose(se3.compose(a, se3.invert(a)), np.broadcast_to(np.eye(4), a.shape), atol=1e-12)
    np.testing.assert_allclose(
        se3.invert(se3.compose(a, b)), se3.compose(se3.invert(b), se3.invert(a)), atol=1e-12
    )
    pts = rng.normal(size=(8, 50, 3))
    np.testing.assert_allclose(
        se3.transform_points(se3.compose(a, b), pts),
        se3.transform_points(a, se3.transform_points(b, pts)),
        atol=1e-12,
    )


@pytest.mark.parametrize("seed", range(5))
def test_points_to_frame_is_inverse_transform(seed):
    rng = np.random.default_rng(seed)
    poses = random_poses(rng, 4)
    pts = rng.normal(size=(4, 30, 3))
    expected = se3.transform_points(se3.invert(se3.pose_to_matrix(poses)), pts)
    np.testing.assert_allclose(se3.points_to_frame(pts, poses), expected, atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_frame_cloud_invariant_to_rigid_motion_of_whole_scene(seed):
    """Move the scene and the frame together by any rigid motion: the cloud in that frame is unchanged."""
    rng = np.random.default_rng(seed)
    frame = se3.pose_to_matrix(random_poses(rng, 1))[0]
    motion = se3.pose_to_matrix(random_poses(rng, 1))[0]
    pts = rng.normal(size=(100, 3))
    moved_pts = se3.transform_points(motion, pts)
    moved_frame = se3.matrix_to_pose(se3.compose(motion, frame))
    np.testing.assert_allclose(
        se3.points_to_frame(moved_pts, moved_frame),
        se3.points_to_frame(pts, se3.matrix_to_pose(frame)),
        atol=1e-10,
    )


def test_numpy_and_torch_agree():
    rng = np.random.default_rng(0)
    poses = random_poses(rng, 6)
    pts = rng.normal(size=(6, 20, 3))
    out_np = se3.points_to_frame(pts, poses)
    out_t = se3.points_to_frame(torch.from_numpy(pts), torch.from_numpy(poses))
    np.testing.assert_allclose(out_t.numpy(), out_np, atol=1e-12)
    np.testing.assert_allclose(se3.invert(torch.from_numpy(se3.pose_to_matrix(poses))).numpy(),
                               se3.invert(se3.pose_to_matrix(poses)), atol=1e-12)  # fmt: skip


def test_yaw_quat():
    rot = se3.quat_to_matrix(se3.yaw_to_quat(np.pi / 2))
    np.testing.assert_allclose(rot @ [1, 0, 0], [0, 1, 0], atol=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_base_frame_state_is_invariant_to_rigid_motion_and_agrees_in_numpy_and_torch(seed):
    """Move the robot base, every frame and the goal by one rigid motion: the base-frame state (what the
    state experts and the residual critics read) does not change; numpy and torch (batched) agree."""
    from fm_il.frames import base_frame_state

    rng = np.random.default_rng(seed)
    frames = ("world", "base", "ee", "target")
    poses = dict(zip(frames, random_poses(rng, 4), strict=True))
    robot, goal = rng.normal(size=5), rng.normal(size=3)
    motion = se3.pose_to_matrix(random_poses(rng, 1))[0]
    moved = {f: se3.matrix_to_pose(se3.compose(motion, se3.pose_to_matrix(p))) for f, p in poses.items()}
    moved_goal = se3.transform_points(motion, goal[None])[0]
    state = base_frame_state(robot, poses, goal, frames)
    assert state.shape == (5 + 2 * 9 + 3,)
    np.testing.assert_allclose(base_frame_state(robot, moved, moved_goal, frames), state, atol=1e-10)
    # The robot's own state passes through; the end effector's position is its offset from the base.
    np.testing.assert_allclose(state[:5], robot)
    ee_in_base = se3.transform_points(se3.invert(se3.pose_to_matrix(poses["base"])), poses["ee"][None, :3])[0]
    np.testing.assert_allclose(state[5:8], ee_in_base, atol=1e-12)
    batched = base_frame_state(torch.as_tensor(np.stack([robot, robot])),
                               {f: torch.as_tensor(np.stack([p, moved[f]])) for f, p in poses.items()},
                               torch.as_tensor(np.stack([goal, moved_goal])), frames)  # fmt: skip
    np.testing.assert_allclose(batched.numpy(), np.stack([state, state]), atol=1e-10)
