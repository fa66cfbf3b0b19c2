"""Rigid-body math shared by the envs, the processors and the policies.

Poses are 7-vectors ``[x, y, z, qw, qx, qy, qz]`` (MuJoCo's quaternion order) or 4x4 homogeneous
matrices. Every function works on numpy arrays and on torch tensors, with any leading batch shape,
so the simulator side (numpy) and the training side (torch, batched) use the same code.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

Array = Any  # np.ndarray | torch.Tensor


def _is_torch(x: Array) -> bool:
    return isinstance(x, torch.Tensor)


def _stack(xs: list[Array], like: Array, axis: int = -1) -> Array:
    return torch.stack(xs, dim=axis) if _is_torch(like) else np.stack(xs, axis=axis)


def _cat(xs: list[Array], like: Array, axis: int = -1) -> Array:
    return torch.cat(xs, dim=axis) if _is_torch(like) else np.concatenate(xs, axis=axis)


def quat_normalize(q: Array) -> Array:
    norm = (q * q).sum(-1, keepdims=True) ** 0.5 if not _is_torch(q) else q.norm(dim=-1, keepdim=True)
    return q / norm


def _quat_outer_to_matrix_coeffs() -> np.ndarray:
    """``R.flatten() = c + M @ (q q^T).flatten()`` for a unit quaternion q = (w, x, y, z)."""
    m = np.zeros((9, 4, 4))
    w, x, y, z = range(4)
    terms = {  # R entry -> [(sign * 2, i, j)] on top of the identity
        0: [(-2, y, y), (-2, z, z)], 1: [(2, x, y), (-2, w, z)], 2: [(2, x, z), (2, w, y)],
        3: [(2, x, y), (2, w, z)], 4: [(-2, x, x), (-2, z, z)], 5: [(2, y, z), (-2, w, x)],
        6: [(2, x, z), (-2, w, y)], 7: [(2, y, z), (2, w, x)], 8: [(-2, x, x), (-2, y, y)],
    }  # fmt: skip
    for entry, ts in terms.items():
        for coef, i, j in ts:
            m[entry, i, j] += coef
    return m.reshape(9, 16)


_QUAT_M = _quat_outer_to_matrix_coeffs()
_QUAT_C = np.eye(3).reshape(9)


_QUAT_TORCH: dict = {}


def _quat_consts(dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    key = (dtype, device)
    if key not in _QUAT_TORCH:
        _QUAT_TORCH[key] = (torch.as_tensor(_QUAT_M.T, dtype=dtype, device=device).contiguous(),
                            torch.as_tensor(_QUAT_C, dtype=dtype, device=device))  # fmt: skip
    return _QUAT_TORCH[key]


def quat_to_matrix(q: Array) -> Array:
    """Unit quaternion(s) ``(..., 4)`` in wxyz order to rotation matrices ``(..., 3, 3)``."""
    q = quat_normalize(q)
    if _is_torch(q):
        # Two ops instead of ~30 small ones: the processor calls this per frame per step.
        outer = (q.unsqueeze(-1) * q.unsqueeze(-2)).flatten(-2)
        m, c = _quat_consts(q.dtype, q.device)
        return torch.addmm(c, outer.reshape(-1, 16), m).reshape(*q.shape[:-1], 3, 3)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        _stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], q),
        _stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], q),
        _stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], q),
    ]
    return _stack(rows, q, axis=-2)


def matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` to unit quaternions (wxyz, w >= 0). numpy only."""
    rot = np.asarray(rot, dtype=np.float64)
    batch = rot.shape[:-2]
    m = rot.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    for i, r in enumerate(m):
        tr = np.trace(r)
        if tr > 0:
            s = np.sqrt(tr + 1.0) * 2
            out[i] = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
        elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
            s = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
            out[i] = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
        elif r[1, 1] > r[2, 2]:
            s = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
            out[i] = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
        else:
            s = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
            out[i] = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    out *= np.where(out[:, :1] < 0, -1.0, 1.0)
    return out.reshape(*batch, 4)


def yaw_to_quat(yaw: Array) -> np.ndarray:
    """Rotation about +z by ``yaw`` radians as a wxyz quaternion."""
    yaw = np.asarray(yaw, dtype=np.float64)
    return np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)], -1)


def pose_to_matrix(pose: Array) -> Array:
    """``(..., 7)`` pose to ``(..., 4, 4)`` homogeneous matrix."""
    rot = quat_to_matrix(pose[..., 3:7])
    top = _cat([rot, pose[..., :3, None]], pose, axis=-1)
    bottom = torch.zeros_like(top[..., :1, :]) if _is_torch(pose) else np.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return _cat([top, bottom], pose, axis=-2)


def matrix_to_pose(mat: np.ndarray) -> np.ndarray:
    """``(..., 4, 4)`` homogeneous matrix to ``(..., 7)`` pose. numpy only."""
    mat = np.asarray(mat)
    return np.concatenate([mat[..., :3, 3], matrix_to_quat(mat[..., :3, :3])], axis=-1)


def compose(a: Array, b: Array) -> Array:
    """Matrix product ``a @ b`` of homogeneous transforms: first ``b``, then ``a``."""
    return a @ b


def invert(mat: Array) -> Array:
    """Inverse of rigid transforms ``(..., 4, 4)`` using R^T, exact up to rounding."""
    rot_t = mat[..., :3, :3].mT if _is_torch(mat) else np.swapaxes(mat[..., :3, :3], -1, -2)
    trans = -(rot_t @ mat[..., :3, 3:4])
    top = _cat([rot_t, trans], mat, axis=-1)
    return _cat([top, mat[..., 3:4, :]], mat, axis=-2)


def transform_points(mat: Array, points: Array) -> Array:
    """Apply transforms ``(..., 4, 4)`` to points ``(..., N, 3)``."""
    rot_t = mat[..., :3, :3].mT if _is_torch(mat) else np.swapaxes(mat[..., :3, :3], -1, -2)
    return points @ rot_t + mat[..., None, :3, 3]


def points_to_frame(points: Array, frame_pose: Array, rot: Array | None = None) -> Array:
    """Express points ``(..., N, 3)`` given in the capture frame in a frame with pose ``(..., 7)``.

    ``p_F = R^T (p - t)``: with row vectors that is ``(p - t) @ R``, one matmul and no inverse. Pass
    ``rot = quat_to_matrix(frame_pose[..., 3:7])`` to reuse it for several point sets.
    """
    if rot is None:
        rot = quat_to_matrix(frame_pose[..., 3:7])
    return (points - frame_pose[..., None, :3]) @ rot


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """``(..., 6)`` -> ``(..., 3, 3)`` rotation via Gram-Schmidt on two vectors (a continuous rotation
    parameterisation, so a network can regress it; Zhou et al., CVPR 2019). Columns are the basis."""
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def axis_angle_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` rotation vectors (axis times angle, radians) -> ``(..., 3, 3)`` rotations (Rodrigues)."""
    angle = rotvec.norm(dim=-1, keepdim=True).unsqueeze(-1)  # (..., 1, 1)
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    skew = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).view(*rotvec.shape[:-1], 3, 3)
    safe = angle.clamp_min(1e-12)
    # sin(a)/a and (1 - cos(a))/a^2, with their limits 1 and 1/2 at a = 0
    a = torch.where(angle < 1e-6, 1.0 - angle**2 / 6.0, torch.sin(safe) / safe)
    b = torch.where(angle < 1e-6, 0.5 - angle**2 / 24.0, (1.0 - torch.cos(safe)) / safe**2)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device)
    return eye + a * skew + b * (skew @ skew)
