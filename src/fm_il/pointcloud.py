"""Point clouds from MuJoCo cameras: capture, back-projection, fusion, features and sampling.

Two capture backends return the same thing (world-frame points plus the geom id each point hit):
- ``RayCastCamera`` casts one ray per pixel with ``mujoco.mj_multiRay``: no GL, exact geom ids.
- ``GLDepthCamera`` renders depth and segmentation in a single offscreen OpenGL pass (EGL on a
  headless CPU machine) and back-projects the depth image.
MuJoCo cameras look along their -z axis with +y up, which both backends follow.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

N_POINTS = (
    1200  # the paper's point budget: every observation's cloud has this many points unless chosen otherwise
)
UNLABELLED = -1  # a kept point that belongs to no segmentation class
REMOVED = -2  # a point that is always dropped (e.g. the floor)


def camera_ray_directions(height: int, width: int, fovy_deg: float) -> np.ndarray:
    """Per-pixel ray directions ``(H*W, 3)`` in the camera frame, scaled so that z = -1.

    With z = -1 the distance a ray travels is the pixel's depth along the optical axis.
    """
    focal = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2)
    u, v = np.meshgrid(np.arange(width) + 0.5 - width / 2, np.arange(height) + 0.5 - height / 2)
    dirs = np.stack([u / focal, -v / focal, -np.ones_like(u)], axis=-1)
    return dirs.reshape(-1, 3)


def depth_to_points(
    depth: np.ndarray, fovy_deg: float, cam_pos: np.ndarray, cam_mat: np.ndarray
) -> np.ndarray:
    """Back-project a depth image ``(H, W)`` (metres along the optical axis) to world points ``(H*W, 3)``."""
    dirs = camera_ray_directions(depth.shape[0], depth.shape[1], fovy_deg)
    return cam_pos + (dirs * depth.reshape(-1, 1)) @ np.asarray(cam_mat).reshape(3, 3).T


@dataclass
class CameraCapture:
    """What one camera saw: world-frame points and the geom id of each (``-1`` = no hit)."""

    points: np.ndarray
    geom_ids: np.ndarray


class RayCastCamera:
    """Depth camera made of ``mj_multiRay`` rays: needs no OpenGL and gives exact geom ids.

    ``skip_geoms`` (a boolean mask over geoms) names geoms whose points are dropped anyway (the table,
    the floor: class ``REMOVED``). A ray that misses the bounding sphere of every other geom can only hit
    those or nothing, so it is not cast: in a table-top scene most rays end on the table, and casting
    only the rest gives the same points (same rays, same scene, same order) for a fraction of the time.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        camera: str,
        height: int,
        width: int,
        max_depth: float = 5.0,
        skip_geoms: np.ndarray | None = None,
    ):
        self.model = model
        self.cam_id = model.camera(camera).id
        self.n_rays = height * width
        self.max_depth = max_depth
        self._dirs_cam = camera_ray_directions(height, width, float(model.cam_fovy[self.cam_id]))
        self._units_cam = self._dirs_cam / np.linalg.norm(self._dirs_cam, axis=1, keepdims=True)
        self._geom_ids = np.zeros(self.n_rays, dtype=np.int32)
        self._dist = np.zeros(self.n_rays, dtype=np.float64)
        keep = np.ones(model.ngeom, dtype=bool) if skip_geoms is None else ~np.asarray(skip_geoms, dtype=bool)
        # Planes (rbound 0: unbounded) that are kept make every ray a candidate.
        self._culled = np.flatnonzero(keep) if np.all(model.geom_rbound[keep] > 0) else None
        self._radius_sq = (
            (model.geom_rbound[self._culled] * (1 + 1e-6) + 1e-9) ** 2 if self._culled is not None else None
        )

    def candidate_rays(self, data: mujoco.MjData, pos: np.ndarray, rot: np.ndarray) -> np.ndarray | None:
        """Indices of the rays that pass within the bounding sphere of a kept geom (None: all rays)."""
        if self._culled is None:
            return None
        centres = data.geom_xpos[self._culled] - pos  # (K, 3), from the camera
        outside = np.einsum("ij,ij->i", centres, centres) - self._radius_sq  # > 0: camera outside sphere k
        if np.any(outside <= 0):
            return None
        # A unit ray u from the camera meets sphere k iff u . c_k > sqrt(|c_k|^2 - r_k^2) (the sphere's
        # tangent cone); one (N, 3) x (3, K) product tests every ray against every sphere.
        units = self._units_cam @ rot.T
        return np.flatnonzero((units @ centres.T > np.sqrt(outside) * (1 - 1e-9)).any(axis=1))

    def fovea_directions(
        self, pos: np.ndarray, rot: np.ndarray, centres: np.ndarray, radii: np.ndarray, n: int
    ) -> np.ndarray:
        """An ``n x n`` grid of ray directions (world frame) over the image-plane box that holds the spheres
        ``(centres, radii)``, clipped to the camera's field of view; empty when they are behind it."""
        local = (centres - pos) @ rot  # camera frame: looking along -z
        depth = -local[:, 2]
        front = depth > radii
        if not front.any():
            return np.zeros((0, 3))
        local, depth, radii = local[front], depth[front], radii[front]
        # Every point of a sphere has x in [cx - r, cx + r] and depth in [d - r, d + r] (> 0), so its image-plane
        # (z = -1) coordinate x / depth lies between the extremes of those bounds: a conservative box.
        near, far = (depth - radii)[:, None], (depth + radii)[:, None]
        low, high = local[:, :2] - radii[:, None], local[:, :2] + radii[:, None]
        lo = np.minimum(low / near, low / far).min(axis=0)
        hi = np.maximum(high / near, high / far).max(axis=0)
        edge = np.abs(self._dirs_cam[:, :2]).max(axis=0)  # the field of view's half extent at z = -1
        lo, hi = np.maximum(lo, -edge), np.minimum(hi, edge)
        if np.any(hi <= lo):
            return np.zeros((0, 3))
        xs, ys = (lo[k] + (np.arange(n) + 0.5) * (hi[k] - lo[k]) / n for k in (0, 1))
        u, v = np.meshgrid(xs, ys)
        dirs_cam = np.stack([u.ravel(), v.ravel(), -np.ones(n * n)], axis=-1)
        return dirs_cam @ rot.T

    def capture(self, data: mujoco.MjData, fovea: tuple[np.ndarray, np.ndarray] | None = None,
                fovea_rays: int = 32) -> CameraCapture:  # fmt: skip
        """The camera's points; ``fovea`` = (sphere centres, radii): also cast a ``fovea_rays`` squared grid
        over the image region those spheres cover (a small part seen at a higher resolution)."""
        pos = data.cam_xpos[self.cam_id].copy()
        rot = data.cam_xmat[self.cam_id].reshape(3, 3)
        dirs = self._dirs_cam @ rot.T
        rays = self.candidate_rays(data, pos, rot)
        if rays is None:
            mujoco.mj_multiRay(
                self.model, data, pos, dirs.reshape(-1), None, 1, -1,
                self._geom_ids, self._dist, None, self.n_rays, self.max_depth,
            )  # fmt: skip
            geom_ids, dist, ray_dirs = self._geom_ids, self._dist, dirs
        else:
            geom_ids, dist = self._geom_ids[: len(rays)], self._dist[: len(rays)]
            ray_dirs = np.ascontiguousarray(dirs[rays])
            if len(rays):
                mujoco.mj_multiRay(
                    self.model, data, pos, ray_dirs.reshape(-1), None, 1, -1,
                    geom_ids, dist, None, len(rays), self.max_depth,
                )  # fmt: skip
        hit = geom_ids >= 0
        points, ids = pos + ray_dirs[hit] * dist[hit, None], geom_ids[hit].copy()
        if fovea is not None:
            extra = np.ascontiguousarray(self.fovea_directions(pos, rot, *fovea, fovea_rays))
            if len(extra):
                fid, fdist = np.zeros(len(extra), dtype=np.int32), np.zeros(len(extra))
                mujoco.mj_multiRay(self.model, data, pos, extra.reshape(-1), None, 1, -1, fid, fdist, None,
                                   len(extra), self.max_depth)  # fmt: skip
                fhit = fid >= 0
                points = np.concatenate([points, pos + extra[fhit] * fdist[fhit, None]])
                ids = np.concatenate([ids, fid[fhit]])
        return CameraCapture(points=points, geom_ids=ids)


class GLDepthCamera:
    """Depth + segmentation from one offscreen OpenGL pass, back-projected to 3-D.

    ``mujoco.Renderer`` needs two passes (one for depth, one for segmentation); rendering once in
    segmentation mode and reading both the colour and the depth buffer halves the cost.
    """

    def __init__(self, model: mujoco.MjModel, camera: str, height: int, width: int):
        self.model = model
        self.cam_id = model.camera(camera).id
        self.height, self.width = height, width
        self._gl = mujoco.GLContext(width, height)
        self._gl.make_current()
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._scene = mujoco.MjvScene(model, maxgeom=2000)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 1
        self._scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        self._option = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = self.cam_id
        self._viewport = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.zeros((height, width, 3), dtype=np.uint8)
        self._depth = np.zeros((height, width), dtype=np.float32)
        extent = model.stat.extent
        self._near, self._far = model.vis.map.znear * extent, model.vis.map.zfar * extent

    def capture(self, data: mujoco.MjData) -> CameraCapture:
        self._gl.make_current()
        mujoco.mjv_updateScene(
            self.model, data, self._option, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene
        )
        mujoco.mjr_render(self._viewport, self._scene, self._ctx)
        mujoco.mjr_readPixels(self._rgb, self._depth, self._viewport, self._ctx)
        # OpenGL rows start at the bottom; the depth buffer is non-linear in [0, 1].
        raw = np.flipud(self._depth)
        depth = self._near / (1.0 - raw * (1.0 - self._near / self._far))
        rgb = np.flipud(self._rgb).astype(np.int64)
        seg = rgb[..., 0] + (rgb[..., 1] << 8) + (rgb[..., 2] << 16) - 1  # index into scene geoms
        lookup = np.full(self._scene.ngeom + 1, -1, dtype=np.int32)
        for i in range(self._scene.ngeom):
            g = self._scene.geoms[i]
            if g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lookup[i] = g.objid
        geom_ids = lookup[np.clip(seg, -1, self._scene.ngeom).reshape(-1)]
        geom_ids[seg.reshape(-1) < 0] = -1
        points = depth_to_points(depth, float(self.model.cam_fovy[self.cam_id]), data.cam_xpos[self.cam_id],
                                 data.cam_xmat[self.cam_id])  # fmt: skip
        hit = (geom_ids >= 0) & (raw.reshape(-1) < 1.0)
        return CameraCapture(points=points[hit], geom_ids=geom_ids[hit])

    def close(self) -> None:
        self._ctx.free()
        self._gl.free()


def geom_colours(model: mujoco.MjModel) -> np.ndarray:
    """Albedo colour (rgb in [0, 1]) of every geom: its material's colour if it has one."""
    rgb = model.geom_rgba[:, :3].copy()
    has_mat = model.geom_matid >= 0
    rgb[has_mat] = model.mat_rgba[model.geom_matid[has_mat], :3]
    return rgb.astype(np.float32)


def fuse_captures(
    captures: list[CameraCapture],
    geom_class: np.ndarray,
    geom_rgb: np.ndarray,
    n_classes: int,
    min_z: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Merge several cameras into one cloud of features ``xyz | rgb | one-hot(class)``.

    ``geom_class`` maps geom id -> class index, ``UNLABELLED`` or ``REMOVED``. Points at or below
    ``min_z`` (the ground or the table top) are dropped. Returns ``(features (M, 6 + K), class_ids (M,))``.
    """
    points = np.concatenate([c.points for c in captures], axis=0)
    geom_ids = np.concatenate([c.geom_ids for c in captures], axis=0)
    classes = geom_class[geom_ids]
    keep = classes != REMOVED
    if min_z is not None:
        keep &= points[:, 2] > min_z
    points, geom_ids, classes = points[keep], geom_ids[keep], classes[keep]
    onehot = np.zeros((len(points), n_classes), dtype=np.float32)
    labelled = classes >= 0
    onehot[np.flatnonzero(labelled), classes[labelled]] = 1.0
    feats = np.concatenate([points.astype(np.float32), geom_rgb[geom_ids], onehot], axis=1)
    return feats, classes


def per_class_quota(
    counts: dict[int, int], n_points: int, mask_fraction: float = 2 / 3, min_per_class: int = 50
) -> dict[int, int]:
    """How many points each class gets (class ``UNLABELLED`` included), summing to ``n_points``.

    About ``mask_fraction`` of the budget goes to the labelled classes, at least ``min_per_class``
    each and the rest in proportion to their counts; unlabelled points get the remainder. A group
    with no points gives its share to the others.
    """
    labelled = {k: c for k, c in counts.items() if k >= 0 and c > 0}
    n_unlabelled = counts.get(UNLABELLED, 0)
    if not labelled and n_unlabelled == 0:
        raise ValueError("the point cloud is empty: no camera saw anything above the table")
    if not labelled:
        return {UNLABELLED: n_points}
    n_mask = n_points if n_unlabelled == 0 else int(round(n_points * mask_fraction))
    base = min(min_per_class, n_mask // len(labelled))
    rest = n_mask - base * len(labelled)
    total = sum(labelled.values())
    quota = {k: base + int(rest * c // total) for k, c in labelled.items()}
    # Integer division leaves a few points over: give them to the largest classes.
    leftover = n_mask - sum(quota.values())
    for k in sorted(labelled, key=lambda k: -labelled[k])[:leftover]:
        quota[k] += 1
    if n_unlabelled:
        quota[UNLABELLED] = n_points - n_mask
    return quota


def sample_point_cloud(
    features: np.ndarray,
    class_ids: np.ndarray,
    n_points: int,
    rng: np.random.Generator,
    mask_fraction: float = 2 / 3,
    min_per_class: int = 50,
) -> np.ndarray:
    """Sample exactly ``n_points`` rows per the class quota; repeat points when a class has too few."""
    counts = {int(k): int(c) for k, c in zip(*np.unique(class_ids, return_counts=True), strict=True)}
    quota = per_class_quota(counts, n_points, mask_fraction, min_per_class)
    chosen = []
    for k, q in sorted(quota.items()):
        idx = np.flatnonzero(class_ids == k)
        if len(idx) >= q:
            chosen.append(rng.choice(idx, size=q, replace=False))
        else:  # too few: take them all, then pad by repetition
            chosen.append(np.concatenate([idx, rng.choice(idx, size=q - len(idx), replace=True)]))
    return features[np.concatenate(chosen)]
