"""Policies on any device: the backbone implementation follows the tensor's device, old checkpoints load."""

import json

import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from policy_data import ACTION, FEATURES, STATS, make_batch

from fm_il.errors import ConfigError
from lerobot_policy_fm_il import POLICIES, FrameMinerMAConfig, FrameMinerMAPolicy
from lerobot_policy_fm_il.backbones import pointnet


def _fm_ma(**kw):
    cfg = FrameMinerMAConfig(device="cpu", input_features=dict(FEATURES), output_features=dict(ACTION), **kw)
    pre, post = POLICIES["frameminer_ma"][2](cfg, dataset_stats=STATS)
    return cfg, FrameMinerMAPolicy(cfg), pre, post


def test_a_policy_that_sees_a_non_cpu_device_runs_pytorch_ops(monkeypatch):
    """Force the choice (every tensor is treated as a CUDA tensor): the whole FM-MA policy trains and
    acts, and the CPU-only fused kernel is never called."""
    calls = []
    real_path = pointnet.backbone_path

    def as_if_on_cuda(impl, device, dtype=torch.float32):
        calls.append(real_path(impl, torch.device("cuda"), dtype))
        return calls[-1]

    def forbidden(*args, **kwargs):
        raise AssertionError("the fused CPU kernel was called")

    monkeypatch.setattr(pointnet, "backbone_path", as_if_on_cuda)
    monkeypatch.setattr(pointnet, "fused_pointnet_max_forward", forbidden)
    _, policy, pre, post = _fm_ma(pointnet_impl="fast_bf16")
    batch = pre(make_batch())
    loss, _ = policy.forward(batch)
    loss.backward()
    policy.eval()
    assert post(policy.select_action(batch)).shape == (3, 4)
    assert calls and set(calls) == {"torch_ops"}


@pytest.mark.parametrize(
    ("legacy", "impl"),
    [({"fast_backbone": True, "bf16": False}, "fast"), ({"fast_backbone": True, "bf16": True}, "fast_bf16"),
     ({"fast_backbone": False, "bf16": False}, "reference")],
)  # fmt: skip
def test_checkpoints_written_before_pointnet_impl_still_load(legacy, impl, tmp_path):
    """An old config.json has ``fast_backbone`` / ``bf16`` and no ``pointnet_impl``: it loads as the
    equivalent implementation, gives the same actions, and an explicit override still wins."""
    cfg, policy, pre, post = _fm_ma()
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    for obj in (policy, pre, post):
        obj.save_pretrained(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    for key in ("pointnet_impl", "fast_backbone", "bf16"):
        config.pop(key)
    (tmp_path / "config.json").write_text(json.dumps({**config, **legacy}))

    loaded_cfg = PreTrainedConfig.from_pretrained(tmp_path)
    assert loaded_cfg.pointnet_impl == impl and loaded_cfg.fast_backbone is None and loaded_cfg.bf16 is None
    loaded = FrameMinerMAPolicy.from_pretrained(tmp_path)
    policy.eval()
    loaded.eval()
    batch = pre(make_batch())
    tol = 0.05 if impl == "fast_bf16" else 1e-5
    torch.testing.assert_close(loaded.select_action(batch), policy.select_action(batch), rtol=0, atol=tol)
    override = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=["--pointnet_impl=torch_ops"])
    assert override.pointnet_impl == "torch_ops"


def test_new_checkpoints_store_only_pointnet_impl(tmp_path):
    _, policy, _, _ = _fm_ma(pointnet_impl="torch_ops")
    policy.save_pretrained(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["pointnet_impl"] == "torch_ops"
    assert config.get("fast_backbone") is None and config.get("bf16") is None


def test_unknown_pointnet_impl_names_the_choices():
    with pytest.raises(ConfigError, match="unknown pointnet_impl 'gpu'.*fast_bf16"):
        FrameMinerMAConfig(pointnet_impl="gpu")
