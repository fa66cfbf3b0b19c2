"""Backbones: the fast PointNet path equals the plain one; sparse conv and learned SE(3) run on CPU."""

import os
import subprocess
import sys

import pytest
import torch

from fm_il.errors import ConfigError
from lerobot_policy_fm_il.backbones import LearnedSE3, MultiFramePointNet, PointNet, SparseResNet10, pointnet
from lerobot_policy_fm_il.backbones.fused import bf16_supported, fused_pointnet_max_forward, load_fused_kernel
from lerobot_policy_fm_il.backbones.pointnet import backbone_path, pointnet_max_forward


def _clouds(f=3, b=4, n=256, c=9, duplicates=True, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(f, b, n, c, generator=g)
    if duplicates:  # real clouds are padded by repeating points
        x[:, :, n - 40 :] = x[:, :, :40]
    return x


def _grads(net, x, g):
    out = net(x)
    return out, torch.autograd.grad(out, net.params(), g)


@pytest.mark.parametrize("impl", ["torch_ops", "fast"])
def test_fast_path_equals_plain_forward_and_weight_gradients(impl):
    torch.manual_seed(0)
    net = MultiFramePointNet(3, 9, impl="reference")
    x = _clouds()
    g = torch.randn(3, 4, net.out_dim)
    ref_out, ref_grads = _grads(net, x, g)
    net.impl = impl
    out, grads = _grads(net, x, g)
    tol = 1e-5 if impl == "fast" else 0  # the PyTorch-only fast path runs the very same ops as the plain one
    torch.testing.assert_close(out, ref_out, rtol=0, atol=tol)
    for a, b in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    with torch.no_grad():  # inference path (no arg-max bookkeeping) gives the same features
        torch.testing.assert_close(net(x), ref_out, rtol=0, atol=tol)


def test_fused_kernel_builds_on_this_machine():
    # gcc is on every machine fm-il targets; a silent fallback here would hide a 2x slowdown.
    assert load_fused_kernel()


def test_fused_kernel_without_avx512_matches_pytorch_ops(tmp_path):
    """The portable (non-AVX-512) LayerNorm path, built for x86-64-v3 in a fresh extension cache."""
    code = (
        "import torch; from lerobot_policy_fm_il.backbones import MultiFramePointNet;"
        "from lerobot_policy_fm_il.backbones.fused import load_fused_kernel, fused_pointnet_max_forward;"
        "from lerobot_policy_fm_il.backbones.pointnet import pointnet_max_forward; assert load_fused_kernel();"
        "torch.manual_seed(0); net = MultiFramePointNet(2, 9, (16, 40, 24)); x = torch.randn(2, 3, 130, 9);"
        "ref, _ = pointnet_max_forward(x, net.params(), 'torch_ops');"
        "got, _ = fused_pointnet_max_forward(x, net.params());"
        "got16, _ = fused_pointnet_max_forward(x, net.params(), bf16=True, cache={});"
        "print(float((got - ref).abs().max()), float((got16 - ref).abs().max() / ref.abs().max()))"
    )
    env = {**os.environ, "FM_IL_FUSED_MARCH": "x86-64-v3", "TORCH_EXTENSIONS_DIR": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    fp32_err, bf16_rel_err = map(float, out.stdout.split())
    assert fp32_err < 1e-5 and bf16_rel_err < 0.05


@pytest.fixture
def kernel_forbidden(monkeypatch):
    """Any call into the fused kernel fails the test."""

    def forbidden(*args, **kwargs):
        raise AssertionError("the fused CPU kernel was called")

    monkeypatch.setattr(pointnet, "fused_pointnet_max_forward", forbidden)


def test_backbone_path_follows_the_device():
    cpu, cuda, mps = torch.device("cpu"), torch.device("cuda"), torch.device("mps")
    assert backbone_path("fast", cpu) == "fused" and backbone_path("torch_ops", cpu) == "torch_ops"
    for device in (cuda, mps, torch.device("meta")):
        for impl in ("fast", "fast_bf16", "torch_ops"):
            assert backbone_path(impl, device) == "torch_ops"
        assert backbone_path("reference", device) == "reference"
    assert backbone_path("fast", cpu, torch.float64) == "torch_ops"  # the kernel is float32 only
    expected_bf16 = "fused_bf16" if bf16_supported() else "fused"
    assert backbone_path("fast_bf16", cpu) == expected_bf16
    with pytest.raises(ConfigError, match="unknown pointnet_impl 'fused'.*reference"):
        backbone_path("fused", cpu)


@pytest.mark.parametrize("impl", ["fast", "fast_bf16"])
def test_non_cpu_tensors_never_reach_the_kernel(impl, kernel_forbidden):
    """On a non-CPU device (meta: shapes only, no data) the fast path runs PyTorch ops, with and
    without autograd; the same net on the CPU with torch_ops does not touch the kernel either."""
    net = MultiFramePointNet(2, 9, impl=impl).to("meta")
    x = torch.empty(2, 3, 50, 9, device="meta")
    with torch.no_grad():
        assert net(x).shape == (2, 3, 300) and net(x).device.type == "meta"
    assert net(x.requires_grad_()).shape == (2, 3, 300)
    with pytest.raises(ValueError, match="CPU only"):
        pointnet.pointnet_max_forward(x, net.params(), "fused")
    cpu_net = MultiFramePointNet(2, 9, impl="torch_ops")
    cpu_net(_clouds(f=2)).sum().backward()


@pytest.mark.parametrize(
    ("f", "b", "n", "hidden"),
    [(3, 1, 1200, (64, 128, 300)), (1, 5, 333, (64, 128, 300)), (2, 3, 130, (16, 40, 24)), (1, 1, 7, (8,))],
)
def test_fused_kernel_matches_pytorch_ops(f, b, n, hidden):
    """Odd sizes: partial row blocks, several segments per cloud (batch 1), widths not multiples of 16."""
    torch.manual_seed(4)
    net = MultiFramePointNet(f, 9, hidden)
    with torch.no_grad():  # non-trivial affine LayerNorm parameters
        for p in net.norm_weights:
            p.uniform_(0.5, 1.5)
        for p in net.norm_biases:
            p.uniform_(-0.2, 0.2)
    x = _clouds(f=f, b=b, n=n, duplicates=False)
    ref, ref_idx = pointnet_max_forward(x, net.params(), "torch_ops")
    got, idx = fused_pointnet_max_forward(x, net.params())
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)
    assert (idx == ref_idx).float().mean() > 0.99  # near-ties may pick another point
    picked = torch.stack([torch.stack([x[i, j, idx[i, j]] for j in range(b)]) for i in range(f)])
    assert picked.shape == (f, b, hidden[-1], 9)
    if bf16_supported():
        got16, _ = fused_pointnet_max_forward(x, net.params(), bf16=True, cache={})
        assert (got16 - ref).abs().max() < 0.05 * ref.abs().max()


@pytest.mark.parametrize("bf16", [False, True])
@pytest.mark.parametrize("update", ["inplace", "data", "fused_adam"])
def test_fused_kernel_sees_every_kind_of_weight_update(bf16, update):
    """The kernel's prepared-weight cache must notice updates that do not bump ``_version``."""
    if bf16 and not bf16_supported():
        pytest.skip("no bf16 brgemm on this CPU")
    torch.manual_seed(5)
    net = MultiFramePointNet(2, 9, impl="fast_bf16" if bf16 else "fast")
    x = _clouds(f=2)
    with torch.no_grad():
        before = net(x)
    if update == "inplace":
        with torch.no_grad():
            net.weights[2].mul_(2.0)
    elif update == "data":
        net.weights[2].data.mul_(2.0)
    else:
        opt = torch.optim.Adam(net.parameters(), lr=0.1, fused=True)
        net(x).sum().backward()
        opt.step()
    with torch.no_grad():
        after = net(x)
        ref, _ = pointnet_max_forward(x, net.params(), "torch_ops")
    assert not torch.allclose(before, after)
    tol = 0.05 * ref.abs().max() if bf16 else 1e-5
    assert (after - ref).abs().max() < tol


def test_fused_kernel_rejects_bad_input():
    load_fused_kernel()
    net = MultiFramePointNet(2, 9)
    with pytest.raises(RuntimeError, match="float32"):
        torch.ops.fm_il.pointnet_max_forward(_clouds(f=2).double(), net.params(), 128, 1, 1e-5, False)
    with pytest.raises(RuntimeError, match="layer 0 weight"):
        torch.ops.fm_il.pointnet_max_forward(_clouds(f=2, c=6), net.params(), 128, 1, 1e-5, False)


def test_fast_path_input_gradient_matches_without_ties():
    torch.manual_seed(1)
    net = MultiFramePointNet(2, 9)
    x = _clouds(f=2, duplicates=False).requires_grad_()
    g = torch.randn(2, 4, net.out_dim)
    (ref,) = torch.autograd.grad(net.forward_plain(x), [x], g)
    (got,) = torch.autograd.grad(net(x), [x], g)
    torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-5)


def test_bf16_fast_path_is_close_to_fp32():
    torch.manual_seed(2)
    net = MultiFramePointNet(3, 9)
    x = _clouds()
    ref = net.forward_plain(x)
    net.impl = "fast_bf16"
    out = net(x)
    assert (out - ref).abs().max() < 0.1 * ref.abs().max()


def test_multiframe_pointnet_matches_single_frame_pointnet_weights():
    torch.manual_seed(3)
    single = PointNet(9)
    multi = MultiFramePointNet(1, 9)
    with torch.no_grad():
        lins = [m for m in single.point_mlp if isinstance(m, torch.nn.Linear)]
        norms = [m for m in single.point_mlp if isinstance(m, torch.nn.LayerNorm)]
        for i, (lin, norm) in enumerate(zip(lins, norms, strict=True)):
            multi.weights[i][0].copy_(lin.weight.T)
            multi.norm_weights[i][0, 0].copy_(norm.weight)
            multi.norm_biases[i][0, 0].copy_(norm.bias)
    x = _clouds(f=1)
    torch.testing.assert_close(multi(x)[0], single(x[0]), rtol=1e-5, atol=1e-5)


def test_pointnet_rejects_wrong_frame_count():
    with pytest.raises(ValueError, match="n_frames=3"):
        MultiFramePointNet(3, 9)(_clouds(f=2))


@pytest.fixture
def restore_threads():
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


def test_spconv_matches_dense_conv3d_and_is_deterministic(restore_threads):
    from lerobot_policy_fm_il.backbones.sparse_conv import _spconv, use_one_thread, voxelize

    spconv = _spconv()
    use_one_thread()
    torch.manual_seed(6)
    feats, idx, shape = voxelize(torch.rand(2, 300, 9) * 0.6, 0.05)
    for conv in (spconv.SparseConv3d(9, 8, 3, stride=2, padding=1, bias=False),
                 spconv.SubMConv3d(9, 8, 3, padding=1, bias=False)):  # fmt: skip
        for _ in range(3):
            x = spconv.SparseConvTensor(feats, idx, shape, 2)
            with torch.no_grad():
                y = conv(x)
                ref = torch.nn.functional.conv3d(x.dense(), conv.weight.permute(0, 4, 1, 2, 3),
                                                 stride=conv.stride, padding=conv.padding)  # fmt: skip
            i = y.indices.long()
            torch.testing.assert_close(
                y.features, ref[i[:, 0], :, i[:, 1], i[:, 2], i[:, 3]], rtol=1e-4, atol=1e-4
            )


def test_sparse_resnet_forward_backward_on_cpu_and_point_order_invariance(restore_threads):
    torch.manual_seed(4)
    net = SparseResNet10(9, channels=(8, 16, 16, 32))
    cloud = torch.rand(2, 300, 9) * 0.6
    out = net(cloud)
    assert out.shape == (2, 32) and torch.isfinite(out).all()
    out.sum().backward()  # spconv's backward needs the CPU stream patch
    assert net.stem.weight.grad is not None and net.stem.weight.grad.abs().sum() > 0
    perm = torch.randperm(300)
    torch.testing.assert_close(net(cloud[:, perm]), out.detach(), rtol=1e-4, atol=1e-5)


def test_learned_se3_starts_at_identity_and_learns():
    torch.manual_seed(5)
    se3 = LearnedSE3(2, 9)
    x = _clouds(f=2, b=3, n=64)
    y = se3(x)
    torch.testing.assert_close(y, x, rtol=1e-5, atol=1e-5)
    rot, _ = se3.transforms(x)
    torch.testing.assert_close(rot, torch.eye(3).expand(2, 3, 3, 3), rtol=1e-5, atol=1e-5)
    net = MultiFramePointNet(2, 9)
    net(se3(x)).sum().backward()  # gradient reaches the transform through the fast path's input grad
    assert se3.head[0].weight.grad.abs().sum() > 0
