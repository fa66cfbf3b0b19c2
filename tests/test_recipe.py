"""The BC recipe's levers: lr schedule, weight EMA, point-cloud augmentation, action chunking."""

import math

import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from policy_data import ACTION, FEATURES, STATS, make_batch

from fm_il.errors import ConfigError
from fm_il.frames import FRAME_CLOUDS_KEY, FRAME_GOALS_KEY
from fm_il.se3 import axis_angle_to_matrix, quat_to_matrix
from lerobot_policy_fm_il import POLICIES
from lerobot_policy_fm_il.common.augment import augment_batch, drop_points

GROUPS = {"arm": [0, 1, 2], "gripper": [3]}


def make(policy_type="frameminer_ma", **kw):
    config_cls, policy_cls, make_processors = POLICIES[policy_type]
    if policy_type == "fm_pointnet":
        kw.setdefault("frame", "ee")
    else:
        kw.setdefault("frames", ["base", "ee"])
    if policy_type == "frameminer_tg":
        kw.setdefault("action_groups", GROUPS)
    cfg = config_cls(device="cpu", input_features=dict(FEATURES), output_features=dict(ACTION), **kw)
    pre, post = make_processors(cfg, dataset_stats=STATS)
    return cfg, policy_cls(cfg), pre, post


def perturb(policy, scale=0.05, seed=1):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g))


# ---- SE(3): the rotation used by the augmentation -------------------------------------------------
def test_axis_angle_rotations_are_rotations_by_the_vector_norm_about_its_axis():
    g = torch.Generator().manual_seed(0)
    rotvec = torch.randn(64, 3, generator=g, dtype=torch.float64)
    rot = axis_angle_to_matrix(rotvec)
    eye = torch.eye(3, dtype=torch.float64).expand(64, 3, 3)
    torch.testing.assert_close(rot @ rot.mT, eye)
    torch.testing.assert_close(torch.linalg.det(rot), torch.ones(64, dtype=torch.float64))
    torch.testing.assert_close((rot @ rotvec.unsqueeze(-1)).squeeze(-1), rotvec)  # the axis is fixed
    angle = rotvec.norm(dim=-1)
    torch.testing.assert_close(torch.acos(((rot.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)),
                               (torch.remainder(angle + math.pi, 2 * math.pi) - math.pi).abs())  # fmt: skip
    # agrees with the quaternion path of the same rotation
    axis = rotvec / angle.unsqueeze(-1)
    quat = torch.cat([torch.cos(angle / 2).unsqueeze(-1), axis * torch.sin(angle / 2).unsqueeze(-1)], -1)
    torch.testing.assert_close(rot, quat_to_matrix(quat))
    torch.testing.assert_close(axis_angle_to_matrix(torch.zeros(2, 3)), torch.eye(3).expand(2, 3, 3))


# ---- learning-rate schedule -----------------------------------------------------------------------
def test_warmup_cosine_schedule_is_lerobots_and_spans_the_run():
    cfg, *_ = make(lr_schedule="warmup_cosine", lr_warmup_steps=10)
    preset = cfg.get_scheduler_preset()
    assert preset.type == "cosine_annealing_with_warmup"
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=cfg.optimizer_lr)
    sched = preset.build(opt, num_training_steps=110)
    lrs = []
    for _ in range(110):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[0] == 0.0 and lrs[10] == pytest.approx(cfg.optimizer_lr)
    assert lrs[60] == pytest.approx(cfg.optimizer_lr / 2) and lrs[-1] < 1e-3 * cfg.optimizer_lr
    assert make()[0].get_scheduler_preset() is None  # the paper's constant lr
    with pytest.raises(ConfigError, match="unknown lr_schedule 'linear'"):
        make(lr_schedule="linear")


# ---- weight EMA -----------------------------------------------------------------------------------
def test_ema_tracks_the_weights_and_is_what_evaluation_runs(tmp_path):
    _, policy, pre, _ = make(ema_decay=0.9)
    start = [p.detach().clone() for p in policy.parameters()]
    perturb(policy)
    policy.update()  # LeRobot calls this after every optimizer step
    expected = [s + 0.1 * (p.detach() - s) for s, p in zip(start, policy.parameters(), strict=True)]
    for avg, e in zip(policy.ema.averages(), expected, strict=True):
        torch.testing.assert_close(avg, e)

    batch = pre(make_batch())
    trained = [p.detach().clone() for p in policy.parameters()]
    policy.eval()
    policy.eval()  # idempotent: one swap only
    for p, e in zip(policy.parameters(), expected, strict=True):
        torch.testing.assert_close(p.detach(), e)
    ema_action = policy.select_action(batch)
    policy.save_pretrained(tmp_path)  # saved while the average is swapped in
    policy.train()
    for p, t in zip(policy.parameters(), trained, strict=True):
        torch.testing.assert_close(p.detach(), t)

    loaded = type(policy).from_pretrained(tmp_path)  # LeRobot returns it in eval mode: the average
    assert not loaded.training
    loaded.reset()
    torch.testing.assert_close(loaded.select_action(batch), ema_action)
    loaded.train()
    for p, t in zip(loaded.parameters(), trained, strict=True):  # and the trained weights for training
        torch.testing.assert_close(p.detach(), t)


def test_no_ema_by_default_and_bad_decay_is_refused():
    _, policy, _, _ = make()
    assert policy.ema is None and not [n for n, _ in policy.named_buffers() if "ema" in n]
    with pytest.raises(ConfigError, match="ema_decay"):
        make(ema_decay=1.5)


# ---- augmentation ---------------------------------------------------------------------------------
def test_frame_perturbation_is_rigid_and_moves_cloud_and_goal_together():
    cfg, policy, pre, _ = make(aug_frame_rotation_deg=10.0, aug_frame_translation=0.05)
    batch = pre(make_batch(b=4))
    torch.manual_seed(0)
    out = augment_batch(batch, ["base", "ee"], cfg)
    for i in range(2):  # base, ee
        c0, c1 = batch[FRAME_CLOUDS_KEY][:, i], out[FRAME_CLOUDS_KEY][:, i]
        g0, g1 = batch[FRAME_GOALS_KEY][:, i], out[FRAME_GOALS_KEY][:, i]
        assert not torch.allclose(c0[..., :3], c1[..., :3])
        torch.testing.assert_close(c1[..., 3:], c0[..., 3:])  # colour and segmentation untouched
        # distances between points and from each point to the goal are preserved
        exact = "donot_use_mm_for_euclid_dist"
        torch.testing.assert_close(torch.cdist(c1[..., :3], c1[..., :3], compute_mode=exact),
                                   torch.cdist(c0[..., :3], c0[..., :3], compute_mode=exact), atol=1e-5, rtol=0)  # fmt: skip
        d0 = (c0[..., :3] - g0.unsqueeze(1)).norm(dim=-1)
        d1 = (c1[..., :3] - g1.unsqueeze(1)).norm(dim=-1)
        torch.testing.assert_close(d1, d0, atol=1e-5, rtol=0)
        # and the move is small: |R p + t - p| <= |angle| |p| + |t|, with |angle| <= sqrt(3) * 10 deg
        bound = math.radians(10.0) * 3**0.5 * c0[..., :3].norm(dim=-1) + 0.05 * 3**0.5
        assert ((c1[..., :3] - c0[..., :3]).norm(dim=-1) <= bound + 1e-6).all()


def test_point_dropout_keeps_the_size_and_only_copies_points():
    torch.manual_seed(1)
    cloud = torch.randn(3, 200, 9)
    out = drop_points(cloud, 0.25)
    assert out.shape == cloud.shape
    for b in range(3):
        as_rows = {tuple(r) for r in cloud[b].tolist()}
        assert all(tuple(r) in as_rows for r in out[b].tolist())
        assert len({tuple(r) for r in out[b].tolist()}) == 150


def test_augmentation_runs_only_while_training():
    _, policy, pre, _ = make(aug_jitter_std=0.01, aug_point_dropout=0.1)
    perturb(policy)
    batch = pre(make_batch())
    policy.eval()
    a = policy.select_action(batch)
    policy.reset()
    torch.testing.assert_close(policy.select_action(batch), a, rtol=0, atol=0)
    policy.train()
    torch.manual_seed(0)
    loss_a, _ = policy.forward(batch)
    torch.manual_seed(1)
    loss_b, _ = policy.forward(batch)
    assert loss_a.item() != loss_b.item()


# ---- geometry scale -------------------------------------------------------------------------------
@pytest.mark.parametrize("backbone", ["pointnet", "sparse_conv"])
def test_geometry_scale_is_a_change_of_length_unit(backbone):
    """A policy with geometry_scale s on clouds in metres acts exactly as the same weights with scale 1 on
    clouds (and goals) whose lengths were multiplied by s, voxels included."""
    extra = {"voxel_size": 0.02} if backbone == "sparse_conv" else {}
    _, scaled, pre, _ = make(geometry_scale=10.0, backbone=backbone, **extra)
    _, plain, _, _ = make(geometry_scale=1.0, backbone=backbone, voxel_size=0.2) if extra else make()
    perturb(scaled)
    plain.load_state_dict(scaled.state_dict())
    batch = pre(make_batch())
    in_decimetres = dict(batch)
    clouds = batch[FRAME_CLOUDS_KEY]
    in_decimetres[FRAME_CLOUDS_KEY] = torch.cat([clouds[..., :3] * 10.0, clouds[..., 3:]], dim=-1)
    in_decimetres[FRAME_GOALS_KEY] = batch[FRAME_GOALS_KEY] * 10.0
    scaled.eval()
    plain.eval()
    a = scaled.select_action(batch)
    torch.testing.assert_close(plain.select_action(in_decimetres), a, rtol=1e-5, atol=1e-6)
    plain.reset()
    assert not torch.allclose(plain.select_action(batch), a)  # the unit matters to the same weights
    with pytest.raises(ConfigError, match="geometry_scale"):
        make(geometry_scale=0.0)


# ---- action chunking ------------------------------------------------------------------------------
def chunk_batch(pre, k, b=3, pad_from=None):
    batch = pre(make_batch(b=b))
    g = torch.Generator().manual_seed(3)
    batch["action"] = torch.rand(b, k, 4, generator=g) * 2 - 1
    pad = torch.zeros(b, k, dtype=torch.bool)
    if pad_from is not None:
        pad[:, pad_from:] = True
    batch["action_is_pad"] = pad
    return batch


@pytest.mark.parametrize("policy_type", list(POLICIES))
def test_chunked_policies_predict_chunks_and_ignore_padded_steps(policy_type):
    cfg, policy, pre, _ = make(policy_type, chunk_size=5, n_action_steps=2)
    assert cfg.action_delta_indices == [0, 1, 2, 3, 4]
    perturb(policy)
    batch = chunk_batch(pre, 5, pad_from=3)
    assert policy.predict_action_chunk(batch).shape == (3, 5, 4)
    policy.eval()  # no dropout (FM-TG), so that the three forward passes below are the same function
    loss, _ = policy.forward(batch)
    loss.backward()
    changed = dict(batch, action=batch["action"].clone())
    changed["action"][:, 3:] += 10.0  # padded steps: no effect on the loss
    assert policy.forward(changed)[0].item() == pytest.approx(loss.item())
    pred = policy.predict(batch)
    assert loss.item() == pytest.approx(((pred - batch["action"])[:, :3] ** 2).mean().item(), rel=1e-5)


def test_receding_horizon_executes_n_action_steps_then_replans():
    _, policy, pre, _ = make("fm_pointnet", chunk_size=4, n_action_steps=3)
    perturb(policy)
    policy.eval()
    batch = pre(make_batch())
    chunk = policy.predict_action_chunk(batch)
    policy.reset()
    first = [policy.select_action(batch) for _ in range(3)]
    for t in range(3):
        torch.testing.assert_close(first[t], chunk[:, t])
    calls = []
    original = policy.predict
    policy.predict = lambda b: calls.append(1) or original(b)
    policy.select_action(batch)  # the queue ran out: a new chunk
    assert len(calls) == 1


def test_temporal_ensemble_averages_overlapping_chunks():
    _, policy, pre, _ = make("fm_pointnet", chunk_size=3, temporal_ensemble_coeff=0.0)
    perturb(policy)
    policy.eval()
    b1, b2 = pre(make_batch(seed=0)), pre(make_batch(seed=1))
    c1, c2 = policy.predict_action_chunk(b1), policy.predict_action_chunk(b2)
    policy.reset()
    torch.testing.assert_close(policy.select_action(b1), c1[:, 0])
    torch.testing.assert_close(policy.select_action(b2), (c1[:, 1] + c2[:, 0]) / 2)  # coeff 0: plain mean


def test_chunk_settings_are_checked_and_a_missing_window_is_named():
    with pytest.raises(ConfigError, match="n_action_steps"):
        make(chunk_size=2, n_action_steps=3)
    with pytest.raises(ConfigError, match="temporal ensembling"):
        make(chunk_size=4, n_action_steps=2, temporal_ensemble_coeff=0.01)
    _, policy, pre, _ = make(chunk_size=4)
    with pytest.raises(ValueError, match="action_delta_indices"):
        policy.forward(pre(make_batch()))  # single actions, but the policy predicts chunks of 4


def test_recipe_fields_survive_a_checkpoint(tmp_path):
    cfg, policy, _, _ = make(lr_schedule="warmup_cosine", ema_decay=0.99, chunk_size=4, n_action_steps=2,
                             aug_jitter_std=0.002, geometry_scale=10.0)  # fmt: skip
    policy.save_pretrained(tmp_path)
    loaded = PreTrainedConfig.from_pretrained(tmp_path)
    names = ("lr_schedule", "ema_decay", "chunk_size", "n_action_steps", "aug_jitter_std", "geometry_scale")
    for name in names:
        assert getattr(loaded, name) == getattr(cfg, name)
