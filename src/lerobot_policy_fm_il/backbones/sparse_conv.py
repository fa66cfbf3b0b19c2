"""Sparse-convolution backbone like the paper's SparseResNet10, on spconv 2.3.8 (CPU build).

Voxelise each cloud at ``voxel_size`` (features = mean of the points' channels in the voxel), a stem
submanifold conv, then 4 stages (channels 64/128/256/512, kernel 3) of one residual block each; stages 2-4
start with a stride-2 sparse conv. Max-pooled over each cloud's remaining voxels. Normalisation is
LayerNorm on voxel features, for the same reason as in the PointNet.

spconv on CPU: its forward pass runs, but its backward pass asks ``torch.cuda.current_stream()`` for a
stream and fails without an NVIDIA driver. The stream is only used to launch CUDA kernels, which never
happens for CPU tensors, so :func:`patch_spconv_for_cpu` makes spconv's stream lookup return 0 (the
null stream). ``tests/test_backbones.py`` runs a backward pass to check the patch.

spconv's CPU kernels are not thread-safe under torch's intra-op parallelism: with 2 threads, strided
and submanifold convs gave outputs that differed from run to run and from a dense ``conv3d`` reference
(by up to 10 % of the output scale); with 1 thread they match exactly. The backward pass runs inside
LeRobot's training loop, out of reach of a context manager, so building a sparse backbone sets torch to
one intra-op thread for the whole process (logged). Slower, but correct; the test checks both.
"""

from __future__ import annotations

import logging

import torch
from torch import nn

_PATCHED = False


def patch_spconv_for_cpu() -> None:
    """Let spconv's backward run on a machine without CUDA (see the module doc)."""
    global _PATCHED
    if _PATCHED:
        return
    import spconv.pytorch.ops as spconv_ops

    if not torch.cuda.is_available():
        spconv_ops.get_current_stream = lambda: 0
    _PATCHED = True


def use_one_thread() -> None:
    """spconv's CPU kernels race with more than one intra-op thread (see the module doc)."""
    if torch.get_num_threads() > 1:
        logging.getLogger(__name__).warning(
            "sparse_conv backbone: setting torch to 1 intra-op thread (spconv's CPU kernels race with more)"
        )
        torch.set_num_threads(1)


def _spconv():
    patch_spconv_for_cpu()
    import spconv.pytorch as spconv

    return spconv


class _Norm(nn.Module):
    """LayerNorm + ReLU on the features of a sparse tensor."""

    def __init__(self, channels: int, relu: bool = True):
        super().__init__()
        self.norm = nn.LayerNorm(channels)
        self.relu = relu

    def forward(self, x):
        f = self.norm(x.features)
        return x.replace_feature(torch.relu(f) if self.relu else f)


class _BasicBlock(nn.Module):
    def __init__(self, channels: int, key: str):
        super().__init__()
        spconv = _spconv()
        self.conv1 = spconv.SubMConv3d(channels, channels, 3, bias=False, indice_key=key)
        self.norm1 = _Norm(channels)
        self.conv2 = spconv.SubMConv3d(channels, channels, 3, bias=False, indice_key=key)
        self.norm2 = _Norm(channels, relu=False)

    def forward(self, x):
        out = self.norm2(self.conv2(self.norm1(self.conv1(x))))
        return out.replace_feature(torch.relu(out.features + x.features))


def voxelize(cloud: torch.Tensor, voxel_size: float):
    """``(B, N, C)`` -> (voxel features ``(V, C)``, int32 indices ``(V, 4)`` = [b, z, y, x]-style grid
    coordinates, spatial shape). Voxel features are the mean of their points' channels."""
    b, n, c = cloud.shape
    grid = torch.floor(cloud[..., :3].detach() / voxel_size).long()
    grid = grid - grid.amin(dim=1, keepdim=True)  # non-negative per cloud
    batch_idx = torch.arange(b, device=cloud.device).view(b, 1, 1).expand(b, n, 1)
    keys = torch.cat([batch_idx, grid], dim=-1).reshape(-1, 4)
    uniq, inverse = torch.unique(keys, dim=0, return_inverse=True)
    sums = cloud.new_zeros(len(uniq), c).index_add_(0, inverse, cloud.reshape(-1, c))
    counts = cloud.new_zeros(len(uniq)).index_add_(0, inverse, cloud.new_ones(b * n))
    spatial_shape = (uniq[:, 1:].amax(dim=0) + 1).tolist()
    return sums / counts.unsqueeze(-1), uniq.int(), spatial_shape


class _Stage(nn.Module):
    """Optional stride-2 sparse conv (+ norm) then one residual block."""

    def __init__(self, in_ch: int, out_ch: int, index: int, downsample: bool):
        super().__init__()
        spconv = _spconv()
        self.down = (
            spconv.SparseConv3d(in_ch, out_ch, 3, stride=2, padding=1, bias=False) if downsample else None
        )
        self.down_norm = _Norm(out_ch) if downsample else None
        self.block = _BasicBlock(out_ch, key=f"s{index}")

    def forward(self, x):
        if self.down is not None:
            x = self.down_norm(self.down(x))
        return self.block(x)


class SparseResNet10(nn.Module):
    def __init__(self, in_channels: int, channels: tuple[int, ...] | list[int] = (64, 128, 256, 512),
                 voxel_size: float = 0.05):  # fmt: skip
        super().__init__()
        spconv = _spconv()
        use_one_thread()
        self.voxel_size = voxel_size
        self.stem = spconv.SubMConv3d(in_channels, channels[0], 3, bias=False, indice_key="s0")
        self.stem_norm = _Norm(channels[0])
        widths = [channels[0], *channels]
        self.stages = nn.ModuleList(
            _Stage(widths[i], widths[i + 1], i, downsample=i > 0) for i in range(len(channels))
        )
        self.out_dim = channels[-1]

    def forward(self, cloud: torch.Tensor) -> torch.Tensor:
        """``(B, N, C)`` -> ``(B, out_dim)``."""
        spconv = _spconv()
        use_one_thread()
        feats, indices, shape = voxelize(cloud, self.voxel_size)
        x = spconv.SparseConvTensor(feats, indices, shape, cloud.shape[0])
        x = self.stem_norm(self.stem(x))
        for stage in self.stages:
            x = stage(x)
        batch_idx = x.indices[:, 0].long()
        out = x.features.new_full((cloud.shape[0], x.features.shape[1]), float("-inf"))
        index = batch_idx.unsqueeze(-1).expand_as(x.features)
        return out.scatter_reduce(0, index, x.features, reduce="amax", include_self=True)


class MultiFrameSparseResNet(nn.Module):
    """One SparseResNet10 per frame: ``(F, B, N, C) -> (F, B, out)``. (Frames voxelise differently, so
    there is no batched path as for the PointNet.)"""

    def __init__(self, n_frames: int, in_channels: int, channels=(64, 128, 256, 512), voxel_size=0.05):
        super().__init__()
        self.nets = nn.ModuleList(SparseResNet10(in_channels, channels, voxel_size) for _ in range(n_frames))
        self.out_dim = self.nets[0].out_dim

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return torch.stack([net(points[f]) for f, net in enumerate(self.nets)])
