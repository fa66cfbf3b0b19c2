"""RGB-D: back-projection, the simulator's depth cameras, and the processor step that builds the cloud."""

import numpy as np
import pytest
import torch

from fm_il import se3
from fm_il.envs import make_env
from fm_il.errors import ConfigError
from fm_il.frames import POINT_CLOUD_KEY, camera_pose_key, depth_key, image_key
from fm_il.rgbd import Intrinsics, RGBDCamera, depth_to_points, optical_pose
from lerobot_policy_fm_il.common.depth_to_cloud import DepthToCloudProcessorStep


def random_pose(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return np.concatenate([rng.uniform(-1, 1, 3), q / np.linalg.norm(q)])


def test_back_projection_inverts_the_pinhole_projection_on_numpy_and_torch():
    rng = np.random.default_rng(0)
    intr = Intrinsics(width=8, height=6, fx=7.0, fy=6.5, cx=4.2, cy=2.9)
    depth = rng.uniform(0.5, 3.0, (2, 6, 8))
    depth[0, 1, 2] = 0.0  # no return
    pose = np.stack([random_pose(rng), random_pose(rng)])
    points, valid = depth_to_points(depth, intr, pose)
    assert points.shape == (2, 48, 3) and not valid[0, 1 * 8 + 2] and valid.sum() == 95
    # project back: into the optical frame, then through the pinhole
    local = se3.points_to_frame(points, pose)[valid]
    grid_v, grid_u = (np.broadcast_to(g.reshape(-1), valid.shape)[valid] for g in np.mgrid[0:6, 0:8])
    np.testing.assert_allclose(intr.fx * local[:, 0] / local[:, 2] + intr.cx, grid_u, atol=1e-9)
    np.testing.assert_allclose(intr.fy * local[:, 1] / local[:, 2] + intr.cy, grid_v, atol=1e-9)
    np.testing.assert_allclose(local[:, 2], depth.reshape(2, -1)[valid], atol=1e-12)
    t_points, t_valid = depth_to_points(torch.as_tensor(depth), intr, torch.as_tensor(pose))
    np.testing.assert_allclose(t_points.numpy(), points, atol=1e-12)
    assert (t_valid.numpy() == valid).all()


def rgbd_observation(raw, size: tuple[int, int]) -> tuple[dict, dict]:
    """The env's cameras as RGB-D images (batch 1) and the step's calibration of them."""
    obs, cameras = {}, {}
    for name in raw.camera_names:
        cam = RGBDCamera(raw.model, name, *size)
        rgb, depth = cam.capture(raw.data, raw._geom_rgb)
        obs[image_key(name)] = torch.as_tensor(rgb).permute(2, 0, 1)[None].float() / 255
        obs[depth_key(name)] = torch.as_tensor(depth)[None, None]
        obs[camera_pose_key(name)] = torch.as_tensor(optical_pose(raw.data, cam.cam_id))[None].float()
        cameras[name] = {"intrinsics": cam.intrinsics.as_list(), "pose": None}
    return obs, cameras


@pytest.mark.parametrize("task", ["PickObject-v0", "OpenCabinetDrawer-v0"])
def test_the_depth_cloud_is_the_simulators_cloud(task):
    env = make_env(task, render_mode=None)
    raw = env.unwrapped
    try:
        env.reset(seed=3)
        raw.fovea_class = None  # a real camera has no fovea: compare with the plain rays
        sim, _ = raw.fused_point_cloud()
        obs, cameras = rgbd_observation(raw, raw.camera_size)
        step = DepthToCloudProcessorStep(
            cameras=cameras, n_points=500, min_z=raw.table_height + 1e-3, depth_unit="m"
        )
        points, keep = step.fused(obs)
        ours = points[0][keep[0]].numpy()
        assert len(ours) == len(sim)  # the same rays hit the same geoms
        d = np.linalg.norm(ours[:, None, :3] - sim[None, :, :3], axis=-1)
        assert d.min(1).max() < 2e-5 and d.min(0).max() < 2e-5  # the same points both ways (float32)
        nearest = d.argmin(1)
        np.testing.assert_allclose(ours[:, 3:6], sim[nearest, 3:6], atol=1 / 255)  # and their colours
        cloud = step.observation(dict(obs))[POINT_CLOUD_KEY]
        assert cloud.shape == (1, 500, 6) and torch.isfinite(cloud).all()
    finally:
        env.close()


def test_bad_calibration_and_depth_give_named_errors():
    good = {"intrinsics": [10.0, 10.0, 4.0, 3.0, 8, 6], "pose": [0, 0, 1, 1, 0, 0, 0]}
    with pytest.raises(ConfigError, match="no intrinsics"):
        DepthToCloudProcessorStep(cameras={"cam": {"pose": None}})
    with pytest.raises(ConfigError, match="fx, fy > 0"):
        DepthToCloudProcessorStep(cameras={"cam": {"intrinsics": [0, 10, 4, 3, 8, 6]}})
    with pytest.raises(ConfigError, match="at least one camera"):
        DepthToCloudProcessorStep(cameras={})
    step = DepthToCloudProcessorStep(cameras={"cam": {**good, "pose": None}}, n_points=4)
    obs = {depth_key("cam"): torch.ones(1, 1, 6, 8), image_key("cam"): torch.zeros(1, 3, 6, 8)}
    with pytest.raises(KeyError, match="no fixed pose .*observation.camera_pose.cam"):
        step.observation(dict(obs))
    step = DepthToCloudProcessorStep(cameras={"cam": good}, n_points=4, depth_unit="m")
    with pytest.raises(ValueError, match="a 5 x 8 depth image does not fit"):
        step.observation({**obs, depth_key("cam"): torch.ones(1, 1, 5, 8)})
    # millimetres given as metres: everything beyond max_depth, nothing left
    with pytest.raises(ValueError, match="check depth_unit"):
        step.observation({**obs, depth_key("cam"): torch.full((1, 1, 6, 8), 800.0)})
    with pytest.raises(KeyError, match="observation.images.cam_depth"):
        step.observation({image_key("cam"): torch.zeros(1, 3, 6, 8)})
    # a camera looking down from 1 m at the floor 1 m away: every point is on the ground and removed
    down = {"intrinsics": good["intrinsics"], "pose": [0, 0, 1, 0, 1, 0, 0]}  # optical z pointing down
    with pytest.raises(ValueError, match="no point above the ground"):
        DepthToCloudProcessorStep(cameras={"cam": down}, n_points=4, depth_unit="m").observation(dict(obs))
    with pytest.raises(ConfigError, match="unknown depth_unit 'cm'"):
        DepthToCloudProcessorStep(cameras={"cam": good}, depth_unit="cm")


@pytest.mark.parametrize("sampling", ["random", "fps", "voxel"])
def test_every_sampler_gives_the_budget_reproducibly_and_pads_a_small_cloud(sampling):
    rng = np.random.default_rng(0)
    xyz = torch.as_tensor(rng.uniform(-1, 1, (5000, 3)), dtype=torch.float32)
    make = lambda n: DepthToCloudProcessorStep(cameras={"c": {"intrinsics": [1, 1, 0, 0, 1, 1]}}, n_points=n,  # noqa: E731
                                               sampling=sampling, voxel_size=0.2, seed=3)  # fmt: skip
    idx = make(300)._sample(xyz)
    assert idx.shape == (300,) and len(idx.unique()) == 300 and int(idx.max()) < 5000
    assert torch.equal(idx, make(300)._sample(xyz))  # the step's own generator: the same points every run
    small = make(300)._sample(xyz[:100])  # fewer points than the budget: all of them, then repeats
    assert small.shape == (300,) and set(small.tolist()) <= set(range(100))
    if (
        sampling != "voxel"
    ):  # (voxel: one point per voxel first, so two points of one voxel may not both be in)
        assert set(small.tolist()) == set(range(100))
    if sampling == "voxel":  # one point per occupied 0.2 m voxel, so no two share a voxel
        cells = torch.floor(xyz[idx] / 0.2).to(torch.int64)
        assert len(cells.unique(dim=0)) == 300
    if sampling == "fps":  # farthest-point: the sample covers the cube better than a random one of its size
        far = torch.cdist(xyz, xyz[idx]).min(1).values.max()
        random = DepthToCloudProcessorStep(cameras={"c": {"intrinsics": [1, 1, 0, 0, 1, 1]}}, n_points=300)
        rand = torch.cdist(xyz, xyz[random._sample(xyz)]).min(1).values.max()
        assert far < 0.75 * rand
    with pytest.raises(ConfigError, match="unknown sampling 'grid'"):
        DepthToCloudProcessorStep(cameras={"c": {"intrinsics": [1, 1, 0, 0, 1, 1]}}, sampling="grid")
