import numpy as np
import pytest
import torch

from fm_il import se3
from fm_il.errors import ConfigError
from fm_il.frames import FRAME_CLOUDS_KEY, FRAME_GOALS_KEY
from lerobot_policy_fm_il.common.frame_transform import FrameTransformProcessorStep


def make_obs(rng, b=3, n=50, c=9):
    q = rng.normal(size=(b, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    pose = np.concatenate([rng.uniform(-1, 1, (b, 3)), q], 1)
    return {
        "observation.point_cloud": torch.tensor(rng.normal(size=(b, n, c)), dtype=torch.float32),
        "observation.goal_pos": torch.tensor(rng.normal(size=(b, 3)), dtype=torch.float32),
        "observation.pose.ee": torch.tensor(pose, dtype=torch.float32),
        "observation.pose.world": torch.tensor([[0, 0, 0, 1, 0, 0, 0]] * b, dtype=torch.float32),
    }


def test_only_xyz_moves_and_goal_follows_the_frame():
    rng = np.random.default_rng(0)
    obs = make_obs(rng)
    out = FrameTransformProcessorStep(frames=["ee", "world"]).observation(dict(obs))
    pc, pc_ee = obs["observation.point_cloud"], out[FRAME_CLOUDS_KEY][:, 0]  # frames in the step's order
    torch.testing.assert_close(pc_ee[..., 3:], pc[..., 3:])
    expected = se3.points_to_frame(pc[..., :3].double().numpy(), obs["observation.pose.ee"].double().numpy())
    np.testing.assert_allclose(pc_ee[..., :3].numpy(), expected, atol=1e-5)
    torch.testing.assert_close(out[FRAME_CLOUDS_KEY][:, 1], pc)
    goal_ee = se3.points_to_frame(obs["observation.goal_pos"][:, None].double().numpy(),
                                  obs["observation.pose.ee"].double().numpy())[:, 0]  # fmt: skip
    np.testing.assert_allclose(out[FRAME_GOALS_KEY][:, 0].numpy(), goal_ee, atol=1e-5)

    # distances between points are preserved by a rigid change of frame
    def pairwise(x):
        x = x[..., :3].double()
        return (x[:, :, None] - x[:, None]).norm(dim=-1)

    torch.testing.assert_close(pairwise(pc), pairwise(pc_ee), atol=1e-5, rtol=1e-5)


def test_rigid_motion_of_scene_and_frame_leaves_frame_cloud_unchanged():
    rng = np.random.default_rng(1)
    obs = make_obs(rng, b=1)
    step = FrameTransformProcessorStep(frames=["ee"])
    before = step.observation(dict(obs))[FRAME_CLOUDS_KEY]
    motion = se3.pose_to_matrix(np.array([0.3, -0.2, 0.5, 0.9, 0.1, 0.3, -0.2]) / [1, 1, 1, 1, 1, 1, 1])
    motion[:3, :3] = se3.quat_to_matrix(se3.matrix_to_pose(motion)[3:])
    moved = dict(obs)
    pts = obs["observation.point_cloud"].double().numpy()
    moved_xyz = se3.transform_points(motion, pts[..., :3])
    moved["observation.point_cloud"] = torch.tensor(
        np.concatenate([moved_xyz, pts[..., 3:]], -1), dtype=torch.float32
    )
    frame = se3.pose_to_matrix(obs["observation.pose.ee"].double().numpy()[0])
    moved["observation.pose.ee"] = torch.tensor(se3.matrix_to_pose(motion @ frame)[None], dtype=torch.float32)
    after = step.observation(moved)[FRAME_CLOUDS_KEY]
    torch.testing.assert_close(after, before, atol=1e-4, rtol=1e-4)


def test_bad_inputs_get_clear_errors():
    rng = np.random.default_rng(2)
    step = FrameTransformProcessorStep(frames=["ee"])
    obs = make_obs(rng)
    obs["observation.point_cloud"][1, 4, 0] = float("nan")
    with pytest.raises(ValueError, match=r"NaN or inf values \(batch rows \[1\]\)"):
        step.observation(obs)
    obs = make_obs(rng)
    obs["observation.point_cloud"][2, 0, 5] = float("-inf")
    with pytest.raises(ValueError, match=r"NaN or inf values \(batch rows \[2\]\)"):
        step.observation(obs)
    obs = make_obs(rng)
    obs["observation.point_cloud"][0, :2, 4] = 3e38  # finite, but their sum overflows: still accepted
    step.observation(obs)
    obs = make_obs(rng)
    obs["observation.point_cloud"] = torch.zeros(3, 50, 2)
    with pytest.raises(ValueError, match="shape"):
        step.observation(obs)
    obs = make_obs(rng)
    obs["observation.pose.ee"] = torch.zeros(3, 4)
    with pytest.raises(ValueError, match=r"pose\.ee must have shape"):
        step.observation(obs)
    obs = make_obs(rng)
    del obs["observation.pose.ee"]
    with pytest.raises(KeyError, match="'ee'"):
        step.observation(obs)
    obs = make_obs(rng)
    del obs["observation.point_cloud"]
    with pytest.raises(KeyError, match="point_cloud"):
        step.observation(obs)
    with pytest.raises(ConfigError, match="unknown frame 'hand'"):
        FrameTransformProcessorStep(frames=["hand"])


def test_registered_and_serialisable():
    from lerobot.processor import ProcessorStepRegistry

    cls = ProcessorStepRegistry.get("fm_il_frame_transform")
    step = cls(**FrameTransformProcessorStep(frames=["base", "ee"]).get_config())
    assert step.frames == ["base", "ee"]
