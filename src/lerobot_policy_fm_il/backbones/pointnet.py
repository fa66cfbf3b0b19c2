"""PointNet as in Frame Mining: shared per-point MLP with LayerNorm + ReLU, then max-pool.

No spatial transformer. Linear layers followed by LayerNorm carry no bias (the norm's shift replaces it).
LayerNorm, not BatchNorm, is what lets point-cloud policies train stably.

``MultiFramePointNet`` holds one such PointNet per coordinate frame with the weights stacked along a
frame axis, so all frames run as one batched matmul. Its implementation is one choice, ``impl``
(``--policy.pointnet_impl``, one of ``IMPLS``), resolved per call from the input's device by
``backbone_path``:

* ``reference``: ordinary autograd, one frame after the other (the readable reference, used by the tests);
* ``fast`` (default): the forward pass runs without autograd and keeps only the arg-max point of every
  pooled channel. On the CPU it runs the fused C++ kernel (``fused.py``: all layers block by block in
  cache); on any other device (CUDA, MPS), or where the kernel cannot be built, PyTorch ops. The
  gradient of a max-pool reaches only those points, and the per-point MLP never mixes points, so the
  backward pass recomputes the MLP on the distinct winning points (typically a fifth of the cloud) and
  back-propagates through them alone. This is exact for the weights: duplicated points (clouds are
  padded by repetition) tie, and the plain path's even split of a tie sums to the same weight gradient
  as giving it all to one copy;
* ``fast_bf16``: as ``fast``, with the fused kernel's matmuls after the first layer in bfloat16 (AMX or
  AVX512-BF16, float32 accumulation) on CPUs that have them; float32 everywhere else;
* ``torch_ops``: the fast path with PyTorch ops on every device (the kernel's reference).

Only CPU tensors ever reach the fused kernel: the choice is made from the tensor's device, so a policy
moved to CUDA or MPS runs PyTorch ops with no flag to change.

Why not ``torch.compile``: in a prototype it fused LayerNorm + ReLU but still back-propagated through
every point, and it compiles for 30-50 s per input shape (training, evaluation and the last partial batch
each have their own), which an evaluation run or a test cannot amortise.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

from fm_il.errors import ConfigError

from .fused import bf16_supported, fused_pointnet_max_forward, load_fused_kernel

LN_EPS = 1e-5
IMPLS = ("fast", "fast_bf16", "torch_ops", "reference")


def check_impl(impl: str) -> None:
    if impl not in IMPLS:
        raise ConfigError(f"unknown pointnet_impl {impl!r}; choose one of {list(IMPLS)}")


def backbone_path(impl: str, device: torch.device, dtype: torch.dtype = torch.float32) -> str:
    """What runs for ``impl`` on tensors of this device and dtype: ``fused``, ``fused_bf16`` (the C++
    kernel, CPU float32 only), ``torch_ops`` or ``reference``."""
    check_impl(impl)
    if impl == "reference":
        return "reference"
    if impl == "torch_ops" or device.type != "cpu" or dtype != torch.float32 or not load_fused_kernel():
        return "torch_ops"
    return "fused_bf16" if impl == "fast_bf16" and bf16_supported() else "fused"


class PointNet(nn.Module):
    """Single-frame PointNet with ordinary ``nn`` layers (kept as the readable reference)."""

    def __init__(self, in_channels: int, hidden: tuple[int, ...] | list[int] = (64, 128, 300)):
        super().__init__()
        layers: list[nn.Module] = []
        prev = in_channels
        for width in hidden:
            layers += [nn.Linear(prev, width, bias=False), nn.LayerNorm(width), nn.ReLU(inplace=True)]
            prev = width
        self.point_mlp = nn.Sequential(*layers)
        self.out_dim = prev

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """``(B, N, C)`` -> ``(B, out_dim)``, invariant to the order of the points."""
        return self.point_mlp(points).amax(dim=1)


def _frame_mlp(x: torch.Tensor, params: list[torch.Tensor], f: int) -> torch.Tensor:
    """Frame ``f``'s per-point MLP on ``(R, C)`` rows. LayerNorm takes the affine parameters itself
    (one fused pass; a stacked (F, R, K) layout would need a separate affine pass, measured 1.7x slower)."""
    for i in range(0, len(params), 3):
        w, g, b = params[i : i + 3]
        x = F.layer_norm(x @ w[f], (w.shape[-1],), g[f, 0], b[f, 0], eps=LN_EPS).relu_()
    return x


@torch.no_grad()
def pointnet_max_forward(
    points: torch.Tensor,
    params: list[torch.Tensor],
    path: str = "torch_ops",
    chunk_rows: int = 4800,
    with_indices: bool = True,
    cache: dict | None = None,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Pooled features ``(F, B, out)`` and, if asked, the arg-max point of each channel ``(F, B, out)``.

    ``path`` (from ``backbone_path``): ``fused`` / ``fused_bf16`` run the C++ kernel (CPU tensors only);
    ``torch_ops`` runs PyTorch ops, on the CPU a few clouds at a time so that the (rows x channels)
    activations stay closer to the cache (the whole-batch version is memory-bound on LayerNorm and
    ReLU), elsewhere the whole batch at once.
    """
    if path in ("fused", "fused_bf16"):
        if points.device.type != "cpu":
            raise ValueError(f"the fused PointNet kernel runs on the CPU only, got a {points.device} tensor")
        pooled, idx = fused_pointnet_max_forward(points, params, bf16=path == "fused_bf16", cache=cache)
        return pooled, (idx if with_indices else None)
    if path != "torch_ops":
        raise ValueError(f"pointnet_max_forward runs 'fused', 'fused_bf16' or 'torch_ops', not {path!r}")
    n_frames, batch, n_points, n_ch = points.shape
    per_chunk = max(1, chunk_rows // n_points) if points.device.type == "cpu" else batch
    values, indices = [], []
    for f in range(n_frames):
        for start in range(0, batch, per_chunk):
            x = points[f, start : start + per_chunk]
            b = x.shape[0]
            h = _frame_mlp(x.reshape(b * n_points, n_ch), params, f).view(b, n_points, -1)
            if with_indices:
                v, i = h.max(dim=1)
                indices.append(i)
            else:
                v = h.amax(dim=1)  # 2.5x faster than max-with-indices
            values.append(v)
    pooled = torch.cat(values).view(n_frames, batch, -1).to(points.dtype)
    return pooled, (torch.cat(indices).view(n_frames, batch, -1) if with_indices else None)


class _PointNetMaxPool(torch.autograd.Function):
    """Max-pooled PointNet whose backward pass touches only the winning points (see the module doc)."""

    @staticmethod
    def forward(ctx, points: torch.Tensor, opts: tuple[str, dict], *params: torch.Tensor):
        path, cache = opts
        pooled, idx = pointnet_max_forward(points, list(params), path, cache=cache)
        ctx.save_for_backward(points, idx, *params)
        return pooled

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        points, idx, *params = ctx.saved_tensors
        n_frames, batch, n_points, n_ch = points.shape
        k = idx.shape[-1]
        rows = (idx + torch.arange(batch, device=idx.device).view(1, batch, 1) * n_points).view(n_frames, -1)
        # Distinct winning rows per frame, in increasing order (a mark + prefix sum; torch.unique's sort
        # cost more than the rest of the bookkeeping). Frames are padded to the same number of rows with
        # copies of their first row; those copies get zero gradient.
        mark = torch.zeros(n_frames, batch * n_points, dtype=torch.bool, device=idx.device)
        mark.scatter_(1, rows, True)
        slot = mark.cumsum(1) - 1  # row -> its position among the frame's distinct rows
        n_rows = int(slot[:, -1].max()) + 1
        frame_of, row_of = mark.nonzero(as_tuple=True)
        slot_of = slot[frame_of, row_of]
        uniq_t = row_of[slot_of == 0].view(n_frames, 1).repeat(1, n_rows)  # (F, R)
        uniq_t[frame_of, slot_of] = row_of
        inv_t = slot.gather(1, rows).view(n_frames, batch, k)  # (F, B, K) -> row in uniq_t
        flat_points = points.reshape(n_frames, batch * n_points, n_ch)
        x_rows = flat_points.gather(1, uniq_t.unsqueeze(-1).expand(-1, -1, n_ch))
        grad_rows = grad.new_zeros(n_frames, n_rows * k)
        target = inv_t * k + torch.arange(k, device=grad.device)
        grad_rows.scatter_add_(1, target.reshape(n_frames, -1), grad.reshape(n_frames, -1))
        grad_rows = grad_rows.view(n_frames, n_rows, k)

        need_x = ctx.needs_input_grad[0]
        # Autograd over the distinct rows only. (A hand-written C++ backward with one pass per row for
        # LayerNorm + ReLU was tried and was not faster: the matmuls dominate at this size.)
        with torch.enable_grad():
            x_rows = x_rows.detach().requires_grad_(need_x)
            ps = [p.detach().requires_grad_() for p in params]
            out = torch.stack([_frame_mlp(x_rows[f], ps, f) for f in range(n_frames)])
            inputs = ([x_rows] if need_x else []) + ps
            grads = list(torch.autograd.grad(out, inputs, grad_rows))
        grad_points = None
        if need_x:
            gx = grads.pop(0)
            grad_points = torch.zeros_like(flat_points)
            grad_points.scatter_add_(1, uniq_t.unsqueeze(-1).expand(-1, -1, n_ch), gx)
            grad_points = grad_points.view_as(points)
        return (grad_points, None, *grads)


class MultiFramePointNet(nn.Module):
    """One PointNet per frame, weights stacked ``(F, C_in, C_out)``: ``(F, B, N, C) -> (F, B, out)``."""

    def __init__(
        self,
        n_frames: int,
        in_channels: int,
        hidden: tuple[int, ...] | list[int] = (64, 128, 300),
        impl: str = "fast",
    ):
        super().__init__()
        check_impl(impl)
        self.n_frames, self.impl = n_frames, impl  # impl: one of IMPLS, see the module docstring
        self._kernel_weights: dict = {}  # the fused kernel's centred (and, for bf16, packed) weights
        self.weights = nn.ParameterList()
        self.norm_weights = nn.ParameterList()
        self.norm_biases = nn.ParameterList()
        prev = in_channels
        for width in hidden:
            # Same init as nn.Linear (kaiming-uniform, a=sqrt(5)) / nn.LayerNorm, frame by frame.
            w = torch.stack([nn.Linear(prev, width, bias=False).weight.T for _ in range(n_frames)])
            self.weights.append(nn.Parameter(w.contiguous()))
            self.norm_weights.append(nn.Parameter(torch.ones(n_frames, 1, width)))
            self.norm_biases.append(nn.Parameter(torch.zeros(n_frames, 1, width)))
            prev = width
        self.out_dim = prev

    def params(self) -> list[torch.Tensor]:
        out = []
        for w, g, b in zip(self.weights, self.norm_weights, self.norm_biases, strict=True):
            out += [w, g, b]
        return out

    def forward_plain(self, points: torch.Tensor) -> torch.Tensor:
        """Reference path: ordinary autograd through every point, one frame at a time."""
        feats = []
        for f in range(self.n_frames):
            h = points[f]
            for w, g, b in zip(self.weights, self.norm_weights, self.norm_biases, strict=True):
                h = F.relu(F.layer_norm(h @ w[f], (w.shape[-1],), g[f, 0], b[f, 0], eps=LN_EPS))
            feats.append(h.amax(dim=1))
        return torch.stack(feats)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        if points.dim() != 4 or points.shape[0] != self.n_frames:
            raise ValueError(
                f"expected (n_frames={self.n_frames}, B, N, C) points, got {tuple(points.shape)}"
            )
        path = backbone_path(self.impl, points.device, points.dtype)
        if path == "reference":
            return self.forward_plain(points)
        if not torch.is_grad_enabled():
            return pointnet_max_forward(
                points, self.params(), path, with_indices=False, cache=self._kernel_weights
            )[0]
        return _PointNetMaxPool.apply(points.contiguous(), (path, self._kernel_weights), *self.params())
