import numpy as np
import pytest

from fm_il.pointcloud import (
    REMOVED,
    UNLABELLED,
    CameraCapture,
    fuse_captures,
    per_class_quota,
    sample_point_cloud,
)


@pytest.mark.parametrize(
    "counts",
    [
        {0: 500, 1: 3000, 2: 40},
        {0: 10, 1: 10},
        {0: 5000, UNLABELLED: 3000},
        {UNLABELLED: 7},
        {0: 1, 1: 2, 2: 3},
    ],
)
def test_quota_sums_to_n_and_gives_each_class_at_least_50(counts):
    quota = per_class_quota(counts, 1200)
    assert sum(quota.values()) == 1200
    for k in counts:
        if k >= 0:
            assert quota[k] >= 50
    if UNLABELLED in counts and any(k >= 0 for k in counts):
        assert quota[UNLABELLED] == 1200 - round(1200 * 2 / 3)


def test_quota_proportional_beyond_minimum():
    quota = per_class_quota({0: 100, 1: 900}, 1200)
    assert quota[1] > quota[0] >= 50


def test_empty_cloud_is_an_error():
    with pytest.raises(ValueError, match="empty"):
        per_class_quota({}, 1200)


def test_sampling_fixed_size_deterministic_and_pads_by_repetition():
    rng = np.random.default_rng(0)
    feats = rng.normal(size=(30, 9)).astype(np.float32)
    classes = np.array([0] * 10 + [1] * 20)
    a = sample_point_cloud(feats, classes, 1200, np.random.default_rng(7))
    b = sample_point_cloud(feats, classes, 1200, np.random.default_rng(7))
    assert a.shape == (1200, 9)
    np.testing.assert_array_equal(a, b)
    # every source point is used (repetition only pads), nothing is invented
    rows = {tuple(r) for r in a}
    assert rows == {tuple(r) for r in feats}


def test_sampling_without_repetition_when_enough_points():
    feats = np.arange(5000 * 3, dtype=np.float32).reshape(5000, 3)
    classes = np.zeros(5000, dtype=int)
    out = sample_point_cloud(feats, classes, 1200, np.random.default_rng(0))
    assert len(np.unique(out[:, 0])) == 1200


def test_fuse_removes_table_and_removed_geoms_and_builds_onehot():
    cap1 = CameraCapture(
        points=np.array([[0, 0, 1.0], [0, 0, 0.2], [1, 1, 1.5]]), geom_ids=np.array([0, 1, 2])
    )
    cap2 = CameraCapture(points=np.array([[0, 1, 2.0]]), geom_ids=np.array([3]))
    geom_class = np.array([0, 1, REMOVED, UNLABELLED])
    rgb = np.eye(4, 3, dtype=np.float32)
    feats, classes = fuse_captures([cap1, cap2], geom_class, rgb, n_classes=2, min_z=0.5)
    assert feats.shape == (2, 8)
    np.testing.assert_array_equal(classes, [0, UNLABELLED])
    np.testing.assert_array_equal(feats[0, 6:], [1, 0])
    np.testing.assert_array_equal(feats[1, 6:], [0, 0])
    np.testing.assert_array_equal(feats[0, 3:6], rgb[0])


def test_ray_camera_skips_only_rays_that_cannot_reach_a_kept_geom():
    """Not casting the rays that miss every kept geom's bounding sphere changes no kept point."""
    from fm_il.envs import make_env
    from fm_il.pointcloud import REMOVED, RayCastCamera

    env = make_env("PickObject-v0", split="test", render_mode=None)
    try:
        for seed in (0, 5):
            env.reset(seed=seed)
            raw = env.unwrapped
            for _ in range(15):  # the arm moves, so the candidate rays change
                raw.step(np.array([0.3, -0.2, -0.5, 0.0]))
            model, data, removed = raw.model, raw.data, raw._geom_class == REMOVED
            every = RayCastCamera(model, "third_view", 64, 80).capture(data)
            culled_cam = RayCastCamera(model, "third_view", 64, 80, skip_geoms=removed)
            culled = culled_cam.capture(data)
            kept = ~removed[every.geom_ids]
            np.testing.assert_array_equal(culled.geom_ids[~removed[culled.geom_ids]], every.geom_ids[kept])
            np.testing.assert_array_equal(culled.points[~removed[culled.geom_ids]], every.points[kept])
            rays = culled_cam.candidate_rays(data, data.cam_xpos[culled_cam.cam_id],
                                             data.cam_xmat[culled_cam.cam_id].reshape(3, 3))  # fmt: skip
            assert 0 < len(rays) < culled_cam.n_rays / 2  # most rays end on the table and are not cast
    finally:
        env.close()


def test_fovea_grid_covers_the_spheres_it_is_given():
    """Every point of the spheres projects inside the fovea's ray grid; spheres behind give no rays."""
    from fm_il.envs import make_env
    from fm_il.pointcloud import RayCastCamera

    env = make_env("PickObject-v0", render_mode=None)
    try:
        env.reset(seed=0)
        raw = env.unwrapped
        cam = RayCastCamera(raw.model, "third_view", 64, 80)
        pos, rot = raw.data.cam_xpos[cam.cam_id], raw.data.cam_xmat[cam.cam_id].reshape(3, 3)
        rng = np.random.default_rng(0)
        # three small spheres 0.5-0.7 m in front of the camera, near its optical axis (camera frame: -z)
        local_centres = np.array([[0.02, 0.01, -0.5], [-0.04, 0.03, -0.6], [0.03, -0.02, -0.7]])
        centres, radii = pos + local_centres @ rot.T, np.array([0.02, 0.05, 0.03])
        grid = cam.fovea_directions(pos, rot, centres, radii, 16) @ rot  # back to the camera frame, z = -1
        assert grid.shape == (256, 3)
        np.testing.assert_allclose(grid[:, 2], -1.0)
        lo, hi = grid[:, :2].min(0), grid[:, :2].max(0)
        half_cell = (hi - lo) / 30  # grid points sit at cell centres
        unit = rng.normal(size=(3, 200, 3))
        unit /= np.linalg.norm(unit, axis=-1, keepdims=True)
        surface = (local_centres[:, None] + radii[:, None, None] * unit).reshape(-1, 3)
        image = surface[:, :2] / -surface[:, 2:3]
        assert np.all(image >= lo - half_cell - 1e-9) and np.all(image <= hi + half_cell + 1e-9)
        behind = pos + np.array([0.0, 0.0, 0.5]) @ rot.T
        assert len(cam.fovea_directions(pos, rot, behind[None], np.array([0.01]), 8)) == 0
    finally:
        env.close()
