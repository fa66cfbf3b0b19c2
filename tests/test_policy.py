import pytest
import torch
from policy_data import ACTION, FEATURES, STATS, make_batch

from fm_il.errors import ConfigError
from fm_il.frames import FRAME_CLOUDS_KEY
from lerobot_policy_fm_il import FMPointNetConfig, FMPointNetPolicy, make_fm_pointnet_pre_post_processors


def make_policy(frame="ee"):
    cfg = FMPointNetConfig(
        frame=frame, device="cpu", input_features=dict(FEATURES), output_features=dict(ACTION)
    )
    return cfg, FMPointNetPolicy(cfg)


def test_forward_backward_and_action_shapes():
    cfg, policy = make_policy()
    pre, post = make_fm_pointnet_pre_post_processors(cfg, dataset_stats=STATS)
    batch = pre(make_batch())
    loss, info = policy.forward(batch)
    loss.backward()
    assert loss.ndim == 0 and info["mse"] > 0
    assert all(p.grad is not None for p in policy.parameters())
    action = post(policy.select_action(batch))
    assert action.shape == (3, 4)
    assert policy.predict_action_chunk(batch).shape == (3, 1, 4)


def test_near_zero_last_layer_init():
    _, policy = make_policy()
    assert policy.action_head.out.weight.abs().max() < 0.01 and policy.action_head.out.bias.abs().max() == 0


def test_frame_changes_what_the_policy_sees():
    cfg_w, pol_w = make_policy("world")
    cfg_e, _ = make_policy("ee")
    # a real dataset has per-channel stats for the cloud too; they must not be applied to it
    stats = {
        **STATS,
        "observation.point_cloud": {"mean": torch.full((9,), 5.0), "std": torch.full((9,), 2.0)},
    }
    pre_w, _ = make_fm_pointnet_pre_post_processors(cfg_w, dataset_stats=stats)
    pre_e, _ = make_fm_pointnet_pre_post_processors(cfg_e, dataset_stats=STATS)
    bw, be = pre_w(make_batch()), pre_e(make_batch())
    assert bw[FRAME_CLOUDS_KEY].shape[1] == be[FRAME_CLOUDS_KEY].shape[1] == 1  # one frame each
    # no per-channel normalisation touches the cloud: in the world frame it is the raw stored cloud
    torch.testing.assert_close(bw[FRAME_CLOUDS_KEY][:, 0], make_batch()["observation.point_cloud"])
    assert not torch.allclose(bw[FRAME_CLOUDS_KEY], be[FRAME_CLOUDS_KEY])


def test_missing_feature_and_unknown_frame_errors():
    feats = {k: v for k, v in FEATURES.items() if k != "observation.pose.ee"}
    cfg = FMPointNetConfig(frame="ee", device="cpu", input_features=feats, output_features=dict(ACTION))
    with pytest.raises(ConfigError, match=r"observation\.pose\.ee.*choose frames among"):
        FMPointNetPolicy(cfg)
    with pytest.raises(ConfigError, match="unknown frame 'elbow'"):
        FMPointNetConfig(frame="elbow", device="cpu")
    cfg, policy = make_policy()
    with pytest.raises(KeyError, match="preprocessor"):
        policy.select_action(make_batch())


def test_optimizer_preset_matches_lerobot_adam_bit_for_bit():
    from lerobot.optim import AdamConfig

    cfg, policy = make_policy()
    preset = cfg.get_optimizer_preset()
    assert preset.type == "fm_il_adam"
    torch.manual_seed(0)
    params = {
        name: [torch.nn.Parameter(torch.randn(5, 7)), torch.nn.Parameter(torch.randn(3))] for name in "ab"
    }
    fast = preset.build(params["a"])
    ref = AdamConfig(lr=preset.lr, weight_decay=preset.weight_decay).build(params["b"])
    for p, q in zip(params["a"], params["b"], strict=True):
        q.data.copy_(p.data)
    for step in range(5):
        for p, q in zip(params["a"], params["b"], strict=True):
            p.grad = torch.randn_like(p, generator=None) if step % 2 else torch.ones_like(p) * (step + 1)
            q.grad = p.grad.clone()
        fast.step()
        ref.step()
    for p, q in zip(params["a"], params["b"], strict=True):
        assert torch.equal(p, q)
