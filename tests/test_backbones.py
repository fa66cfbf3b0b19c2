"""Backbones: the fast PointNet path equals the plain one; sparse conv and learned SE(3) run on CPU."""

import pytest
import torch

from lerobot_policy_fm_il.backbones import LearnedSE3, MultiFramePointNet, PointNet, SparseResNet10


def _clouds(f=3, b=4, n=256, c=9, duplicates=True, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(f, b, n, c, generator=g)
    if duplicates:  # real clouds are padded by repeating points
        x[:, :, n - 40 :] = x[:, :, :40]
    return x


def _grads(net, x, g):
    out = net(x)
    return out, torch.autograd.grad(out, net.params(), g)


def test_fast_path_equals_plain_forward_and_weight_gradients():
    torch.manual_seed(0)
    net = MultiFramePointNet(3, 9)
    x = _clouds()
    g = torch.randn(3, 4, net.out_dim)
    net.fast = False
    ref_out, ref_grads = _grads(net, x, g)
    net.fast = True
    out, grads = _grads(net, x, g)
    torch.testing.assert_close(out, ref_out, rtol=0, atol=0)
    for a, b in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    with torch.no_grad():  # inference path (no arg-max bookkeeping) gives the same features
        torch.testing.assert_close(net(x), ref_out, rtol=0, atol=0)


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
    net.bf16 = True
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
