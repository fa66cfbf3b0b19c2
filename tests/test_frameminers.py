"""FrameMiners (FM-MA, FM-FC, FM-TG) and their shared machinery."""

import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from policy_data import ACTION, FEATURES, STATS, make_batch

from fm_il.errors import ConfigError
from lerobot_policy_fm_il import (
    POLICIES,
    FMPointNetConfig,
    FMPointNetPolicy,
    FrameMinerMAConfig,
    FrameMinerMAPolicy,
    FrameMinerTGConfig,
    FrameMinerTGPolicy,
)
from lerobot_policy_fm_il.frameminer_ma.modeling_frameminer_ma import mix_actions

GROUPS = {"arm": [0, 1, 2], "gripper": [3]}


def make(policy_type, frames=("base", "ee"), features=None, **kw):
    config_cls, policy_cls, make_processors = POLICIES[policy_type]
    if policy_type == "fm_pointnet":
        kw.setdefault("frame", frames[0])
    else:
        kw.setdefault("frames", list(frames))
    if policy_type == "frameminer_tg":
        kw.setdefault("action_groups", GROUPS)
    cfg = config_cls(
        device="cpu", input_features=dict(features or FEATURES), output_features=dict(ACTION), **kw
    )
    policy = policy_cls(cfg)
    pre, post = make_processors(cfg, dataset_stats=STATS)
    return cfg, policy, pre, post


def perturb(policy, scale=0.05):
    """Move the weights away from the near-zero init, so the heads matter."""
    torch.manual_seed(1)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(scale * torch.randn_like(p))


@pytest.mark.parametrize("policy_type", list(POLICIES))
def test_shapes_and_gradients(policy_type):
    cfg, policy, pre, post = make(policy_type)
    batch = pre(make_batch())
    loss, info = policy.forward(batch)
    loss.backward()
    assert loss.ndim == 0 and info["mse"] > 0
    no_grad = [n for n, p in policy.named_parameters() if p.grad is None]
    assert not no_grad, no_grad
    policy.eval()
    assert post(policy.select_action(batch)).shape == (3, 4)
    assert policy.predict_action_chunk(batch).shape == (3, 1, 4)


def test_policy_classes_resolve_through_lerobot():
    for policy_type, (_, policy_cls, _) in POLICIES.items():
        assert get_policy_class(policy_type) is policy_cls


@pytest.mark.parametrize("policy_type", list(POLICIES))
def test_save_load_round_trip(policy_type, tmp_path):
    cfg, policy, pre, post = make(policy_type, frames=("base", "ee", "target"))
    perturb(policy)
    for obj in (policy, pre, post):
        obj.save_pretrained(tmp_path)
    loaded = type(policy).from_pretrained(tmp_path)
    pre2, post2 = make_pre_post_processors(loaded.config, pretrained_path=str(tmp_path))
    policy.eval()
    loaded.eval()
    a1 = post(policy.select_action(pre(make_batch())))
    a2 = post2(loaded.select_action(pre2(make_batch())))
    torch.testing.assert_close(a1, a2, rtol=0, atol=0)
    assert loaded.config.policy_frames() == cfg.policy_frames()


def test_fm_ma_weights_are_a_softmax_over_frames():
    _, policy, pre, _ = make("frameminer_ma", frames=("base", "ee", "target"))
    perturb(policy, 0.02)
    policy.eval()
    policy.select_action(pre(make_batch()))
    w = policy.last_weights
    assert w.shape == (3, 3, 4)  # (batch, frames, action dims)
    torch.testing.assert_close(w.sum(dim=1), torch.ones(3, 4))
    assert (w > 0).all() and (w < 1).all()
    assert not torch.allclose(w[:, 0], w[:, 1])  # weights differ per frame once trained/perturbed


def test_fm_ma_action_is_the_weighted_sum_of_expert_proposals():
    _, policy, pre, _ = make("frameminer_ma")
    perturb(policy, 0.2)
    policy.eval()
    batch = pre(make_batch())
    action = policy.select_action(batch)
    proposals, logits = policy.proposals_and_logits(policy.encoder(batch))
    torch.testing.assert_close(action, (torch.softmax(logits, 1) * proposals).sum(1))


def test_fm_ma_near_uniform_weights_at_init():
    _, policy, pre, _ = make("frameminer_ma", frames=("base", "ee", "target"))
    policy.eval()
    policy.select_action(pre(make_batch()))
    assert (policy.last_weights - 1 / 3).abs().max() < 0.05


def test_mw_is_the_argmax_of_the_same_weights():
    cfg, policy, pre, _ = make("frameminer_ma", frames=("base", "ee", "target"))
    perturb(policy, 0.2)
    policy.eval()
    batch = pre(make_batch())
    soft = policy.select_action(batch)
    soft_w = policy.last_weights.clone()
    cfg.eval_mixing = "mw"
    hard = policy.select_action(batch)
    pick = soft_w.argmax(dim=1)  # (B, A)
    assert torch.equal(policy.last_weights.argmax(dim=1), pick)
    assert set(policy.last_weights.unique().tolist()) == {0.0, 1.0}
    proposals, _ = policy.proposals_and_logits(policy.encoder(batch))
    torch.testing.assert_close(hard, proposals.gather(1, pick.unsqueeze(1)).squeeze(1))
    assert not torch.allclose(hard, soft)


def test_mw_training_variant_trains_the_weight_net():
    _, policy, pre, _ = make("frameminer_ma", mixing="mw")
    perturb(policy, 0.2)
    loss, _ = policy.forward(pre(make_batch()))
    loss.backward()
    assert policy.weight_net.out.weight.grad.abs().sum() > 0  # straight-through gradient
    w = mix_actions(torch.randn(2, 3, 4), torch.randn(2, 3, 4), "mw")[1]
    assert set(w.unique().tolist()) == {0.0, 1.0}


def test_eval_mixing_override_from_the_command_line(tmp_path):
    cfg, policy, _, _ = make("frameminer_ma")
    policy.save_pretrained(tmp_path)
    loaded = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=["--eval_mixing=mw"])
    assert loaded.eval_mixing == "mw" and loaded.mixing == "wlc"


def test_one_frame_fm_ma_reduces_to_the_single_frame_policy():
    _, single, pre, post = make("fm_pointnet", frames=("ee",))
    perturb(single)
    _, fm_ma, pre_ma, post_ma = make("frameminer_ma", frames=("ee",))
    state = {k: v for k, v in single.state_dict().items() if k.startswith("encoder.")}
    state |= {k.replace("action_head.", "experts.0."): v for k, v in single.state_dict().items()
              if k.startswith("action_head.")}  # fmt: skip
    missing, unexpected = fm_ma.load_state_dict(state, strict=False)
    assert not unexpected and all(k.startswith("weight_net.") for k in missing)
    for p in (single, fm_ma):
        p.eval()
    a1 = post(single.select_action(pre(make_batch())))
    a2 = post_ma(fm_ma.select_action(pre_ma(make_batch())))
    torch.testing.assert_close(a1, a2, rtol=0, atol=0)
    torch.testing.assert_close(fm_ma.last_weights, torch.ones(3, 1, 4))


def test_fm_tg_groups_come_from_dataset_action_names():
    cfg = FrameMinerTGConfig(device="cpu", input_features=dict(FEATURES), output_features=dict(ACTION))
    cfg.set_dataset_feature_metadata({"action": {"names": ["arm.0", "arm.1", "arm.2", "gripper.0"]}})
    assert cfg.action_groups == GROUPS
    policy = FrameMinerTGPolicy(cfg)
    assert policy.group_names == ["arm", "gripper"]


def test_fm_tg_each_group_is_predicted_by_its_own_head():
    _, policy, pre, _ = make("frameminer_tg")
    perturb(policy)
    policy.eval()
    batch = pre(make_batch())
    before = policy.select_action(batch)
    with torch.no_grad():
        policy.group_heads[1].out.bias.add_(1.0)  # the gripper head
    after = policy.select_action(batch)
    torch.testing.assert_close(after[:, :3], before[:, :3])
    torch.testing.assert_close(after[:, 3], before[:, 3] + 1.0)


def test_bad_configs_give_clear_errors():
    with pytest.raises(ConfigError, match="unknown frame 'elbow'"):
        FrameMinerMAConfig(frames=["base", "elbow"], device="cpu")
    with pytest.raises(ConfigError, match="distinct"):
        FrameMinerMAConfig(frames=["ee", "ee"], device="cpu")
    with pytest.raises(ConfigError, match="unknown backbone"):
        FMPointNetConfig(backbone="resnet", device="cpu")
    with pytest.raises(ConfigError, match="unknown mixing"):
        FrameMinerMAConfig(mixing="max", device="cpu")
    no_target = {k: v for k, v in FEATURES.items() if k != "observation.pose.target"}
    with pytest.raises(ConfigError, match=r"observation\.pose\.target.*choose frames among"):
        make("frameminer_ma", frames=("base", "target"), features=no_target)
    with pytest.raises(ValueError, match="action groups"):
        make("frameminer_tg", action_groups={})
    with pytest.raises(ValueError, match="exactly once"):
        make("frameminer_tg", action_groups={"arm": [0, 1], "gripper": [3]})
    _, policy, _, _ = make("frameminer_fc")
    with pytest.raises(KeyError, match="preprocessor"):
        policy.select_action(make_batch())


def test_single_frame_policy_is_still_the_fm_pointnet_plugin():
    cfg, policy, _, _ = make("fm_pointnet", frames=("ee",))
    assert isinstance(policy, FMPointNetPolicy) and cfg.policy_frames() == ["ee"]
    assert isinstance(make("frameminer_ma")[1], FrameMinerMAPolicy)


def test_learned_se3_moves_the_cloud_rigidly_and_learns_from_the_loss():
    """``--policy.learned_se3``: at its start the backbone sees the cloud as given; once its transform is not
    the identity it sees a rigid motion of it (distances kept, colour and segmentation untouched), and the
    policy's loss reaches the SE(3) network's weights."""
    _, policy, pre, _ = make("frameminer_ma", learned_se3=True)
    clouds, _ = policy.encoder.inputs(pre(make_batch()))
    se3 = policy.encoder.se3
    torch.testing.assert_close(se3(clouds), clouds)  # the identity at initialisation
    with torch.no_grad():
        for lin in se3.head:
            lin.bias.add_(torch.tensor([0.0, 0.3, 0.0, -0.3, 0.0, 0.0, 0.1, -0.2, 0.05]))
    moved = se3(clouds)
    assert not torch.allclose(moved[..., :3], clouds[..., :3], atol=1e-3)
    torch.testing.assert_close(moved[..., 3:], clouds[..., 3:])
    exact = "donot_use_mm_for_euclid_dist"
    torch.testing.assert_close(torch.cdist(moved[..., :3], moved[..., :3], compute_mode=exact),
                               torch.cdist(clouds[..., :3], clouds[..., :3], compute_mode=exact), atol=1e-5, rtol=0)  # fmt: skip
    loss, _ = policy.forward(pre(make_batch()))
    loss.backward()
    assert all(lin.weight.grad is not None and lin.weight.grad.abs().sum() > 0 for lin in se3.head)


def test_sparse_conv_backbone_is_its_own_and_ignores_point_order():
    """``--policy.backbone=sparse_conv``: features unlike PointNet's from the same batch, the same features
    whatever the order of the points, and gradients into its convolutions."""
    n = torch.get_num_threads()
    try:
        _, sparse, pre, _ = make("frameminer_ma", backbone="sparse_conv", sparse_channels=[8, 16, 16, 16])
        _, pointnet, _, _ = make("frameminer_ma")
        batch = pre(make_batch())
        clouds, _ = sparse.encoder.inputs(batch)
        features = sparse.encoder.backbone(clouds)
        assert features.shape[:2] == clouds.shape[:2]
        order = torch.randperm(clouds.shape[2], generator=torch.Generator().manual_seed(0))
        torch.testing.assert_close(
            sparse.encoder.backbone(clouds[:, :, order]), features, atol=1e-5, rtol=1e-5
        )
        other = pointnet.encoder.backbone(clouds)
        assert features.shape != other.shape or not torch.allclose(features, other)
        loss, _ = sparse.forward(batch)
        loss.backward()
        grads = [p.grad for p in sparse.encoder.backbone.parameters()]
        assert grads and all(g is not None for g in grads) and any(g.abs().sum() > 0 for g in grads)
    finally:
        torch.set_num_threads(n)


def test_weight_plot_draws_each_groups_mean_weight_per_frame_and_the_stages(tmp_path):
    import matplotlib.pyplot as plt

    from benchmarks.plot_fm_weights import plot

    w = torch.softmax(torch.randn(30, 2, 4), dim=1)
    record = {"frames": ["base", "ee"], "weights": w.tolist(), "success": True, "n_steps": 30, "seed": 3,
              "stages": {"reach": 4, "grasp": 9, "lift": None}}  # fmt: skip
    out = tmp_path / "w.png"
    plot(record, GROUPS, out)
    fig = plt.gcf()
    assert out.exists() and [ax.get_title().split(" ")[0] for ax in fig.axes] == list(GROUPS)
    for ax, idx in zip(fig.axes, GROUPS.values(), strict=True):
        curves = [line for line in ax.get_lines() if line.get_label() in record["frames"]]
        for f, line in enumerate(curves):  # one curve per frame: the group's mean weight at every step
            torch.testing.assert_close(torch.as_tensor(line.get_ydata()).float(), w[:, f, idx].mean(dim=1))
        stage_x = sorted(line.get_xdata()[0] for line in ax.get_lines() if line.get_linestyle() == "--")
        assert len(curves) == 2 and stage_x == [
            3,
            8,
        ]  # reach at step 4, grasp at 9 (x counts from 0); lift never
    plt.close(fig)


def test_without_segmentation_the_backbone_never_sees_the_class_channels():
    from fm_il.frames import FRAME_CLOUDS_KEY

    _, policy, pre, _ = make("frameminer_ma", segmentation=False)
    assert FEATURES["observation.point_cloud"].shape[-1] > 6 and policy.encoder.channels == 6
    perturb(policy)
    policy.eval()
    batch = pre(make_batch())
    changed = dict(batch)
    clouds = batch[FRAME_CLOUDS_KEY].clone()
    clouds[..., 6:] = torch.randn_like(clouds[..., 6:])
    changed[FRAME_CLOUDS_KEY] = clouds
    with torch.no_grad():
        torch.testing.assert_close(policy.predict_action_chunk(batch), policy.predict_action_chunk(changed))
        _, with_seg, _, _ = make("frameminer_ma")  # the same change moves a policy that reads them
        perturb(with_seg)
        with_seg.eval()
        assert with_seg.encoder.channels == FEATURES["observation.point_cloud"].shape[-1]
        assert not torch.allclose(
            with_seg.predict_action_chunk(batch), with_seg.predict_action_chunk(changed)
        )
