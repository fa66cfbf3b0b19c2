"""The trained policies shipped in the package: they load as LeRobot checkpoints, carry their provenance,
act exactly as the checkpoints they came from, and `fm-il eval --task T` uses them."""

import json
import os
import subprocess

import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class
from test_rl import TASK, write_checkpoint

import fm_il_apps.shipped as shipped
from fm_il.errors import ConfigError
from fm_il.tasks import TASKS
from fm_il_apps.commands import console_script
from fm_il_apps.evaluate import with_task_defaults


def test_every_shipped_policy_loads_and_says_where_it_came_from():
    tasks = shipped.shipped_tasks()
    assert "PickObject-v0" in tasks and set(tasks) <= set(TASKS)
    for task in tasks:
        path = shipped.shipped_policy(task)
        cfg = PreTrainedConfig.from_pretrained(path)
        assert cfg.type == "frameminer_ma" and cfg.ema_decay is None  # the average was adopted
        get_policy_class(cfg.type).from_pretrained(path, config=cfg)
        record = shipped.provenance(task)
        assert record["task"] == task and record["eval_split"] == "test" and record["n_episodes"] >= 50
        assert record["held_out_success"] == max(c["success"] for c in record["chosen_from"])
        assert sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) < 10e6
        if record.get("kind") == "finetuned":  # the BC policy it was fine-tuned from, unchanged inside it
            bc = shipped.shipped_bc_policy(task)
            assert bc == path / shipped.BC_BASE and shipped.holds_base(path, bc)
            # its fine-tuning records name that copy, not a path on the machine that trained it
            for name, keys in shipped.BC_BASE_REFERENCES.items():
                value = json.loads((path / name).read_text())
                for key in keys:
                    value = value[key]
                assert value == shipped.BC_BASE, (name, value)
            assert record["bc_base"]["held_out_success"] == shipped.bc_provenance(task)["held_out_success"]
            assert (
                record["held_out_success"] > record["bc_held_out_success"]
            )  # it beat BC where it was chosen


def test_a_shipped_copy_acts_as_its_checkpoint_evaluated(tmp_path):
    """A checkpoint with a weight EMA that differs from its weights: the shipped copy (no EMA) acts as the
    checkpoint does at evaluation (the average swapped in), not as its raw weights."""
    ckpt = write_checkpoint(tmp_path / "bc", "frameminer_ma", ema_decay=0.9)
    policy_cls = get_policy_class("frameminer_ma")
    trained = policy_cls(PreTrainedConfig.from_pretrained(ckpt))  # training mode: its EMA is the start
    with torch.no_grad():  # training moved the weights away from their average
        for p in trained.parameters():
            p.add_(0.05 * torch.randn_like(p))
    live = {k: v.clone() for k, v in trained.named_parameters()}
    trained.config.pretrained_path = tmp_path / "resumed_from"  # as a resumed run's checkpoint names it
    trained.save_pretrained(ckpt)
    (ckpt / "train_config.json").write_text("{}")
    out = shipped.ship_checkpoint(ckpt, TASK, {"task": TASK}, root=tmp_path / "pretrained")
    assert json.loads((out / "provenance.json").read_text()) == {"task": TASK}
    assert (out / "policy_preprocessor.json").exists() and (out / "train_config.json").exists()
    assert json.loads((out / "config.json").read_text())["pretrained_path"] is None

    evaluated = policy_cls.from_pretrained(ckpt, config=PreTrainedConfig.from_pretrained(ckpt))  # average in
    copy = policy_cls.from_pretrained(out, config=PreTrainedConfig.from_pretrained(out))
    copy_params, eval_params = dict(copy.named_parameters()), dict(evaluated.named_parameters())
    assert copy_params.keys() == live.keys()
    assert any(not torch.equal(live[k], copy_params[k]) for k in live)  # not the raw weights ...
    for k, v in copy_params.items():  # ... the weights its evaluation used
        torch.testing.assert_close(v, eval_params[k], rtol=0, atol=0)


def test_task_flag_fills_in_the_env_and_the_shipped_policy():
    args = with_task_defaults(["--task", "PickObject-v0", "--eval.n_episodes=3"])
    assert args[:2] == ["--env.type=frame_mining", "--env.task=PickObject-v0"]
    assert args[2] == f"--policy.path={shipped.shipped_policy('PickObject-v0')}"
    mine = with_task_defaults(["--task=PickObject-v0", "--policy.path=elsewhere"])
    assert "--policy.path=elsewhere" in mine and not any(str(shipped.shipped_root()) in a for a in mine)
    assert with_task_defaults(["--eval.n_episodes=3"]) == ["--eval.n_episodes=3"]


def test_no_shipped_policy_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setattr(shipped, "shipped_root", lambda: tmp_path)
    with pytest.raises(ConfigError, match=r"no trained policy ships for PushChair-v0; shipped: \[\]"):
        shipped.shipped_policy("PushChair-v0")


def test_fm_il_eval_with_only_a_task_evaluates_the_shipped_policy(tmp_path):
    out = tmp_path / "eval"
    run = subprocess.run(
        [console_script("fm-il"), "eval", "--task", TASK, "--eval.n_episodes=1", "--eval.batch_size=1",
         "--env.episode_length=20", "--policy.device=cpu", f"--output_dir={out}"],
        env={**os.environ, "HF_HUB_OFFLINE": "1"}, capture_output=True, text=True,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1 and info["fm_il_stages"]["per_episode"]


def fine_tuned(tmp_path, bc):
    """``bc`` plus a residual whose output is not zero (as after fine-tuning), saved with its fine-tuning record."""
    from fm_il_apps.rl.finetune import load_residual_policy
    from fm_il_apps.rl.residual_td3 import ResidualTD3Config

    policy, pre, post = load_residual_policy(
        PreTrainedConfig.from_pretrained(bc), bc, ResidualTD3Config(), torch.device("cpu")
    )
    with torch.no_grad():
        policy.residual.mlp.out.bias.fill_(0.5)
    out = tmp_path / "finetuned"
    for thing in (policy, pre, post):
        thing.save_pretrained(out)
    (out / "finetune_config.json").write_text(json.dumps({"algo": "residual_td3", "env": {"task": TASK}}))
    # as `fm-il finetune` writes it: the BC policy by the path it was given on the training machine
    point = {"pc_success": 50.0, "avg_sum_reward": 1.0, "successes": [True, False]}
    (out / "finetune_result.json").write_text(json.dumps({
        "algo": "residual_td3", "bc_policy": str(bc), "env_steps": 0, "eval_episodes": 2, "eval_seed": 50_000,
        "start": point, "eval": point, "eval_train": point}))  # fmt: skip
    return out


def test_a_fine_tuned_policy_ships_with_the_bc_policy_it_replaces(tmp_path, monkeypatch):
    root = tmp_path / "pretrained"
    monkeypatch.setattr(shipped, "shipped_root", lambda: root)
    bc = shipped.ship_checkpoint(
        write_checkpoint(tmp_path / "bc", "frameminer_ma"), TASK, {"task": TASK, "kind": "bc"}
    )
    assert shipped.shipped_bc_policy(TASK) == bc == shipped.shipped_policy(TASK)
    bc_weights = (bc / "model.safetensors").read_bytes()
    ft = fine_tuned(tmp_path, bc)
    assert shipped.holds_base(ft, bc)

    out = shipped.ship_checkpoint(
        ft, TASK, {"task": TASK, "kind": "finetuned"}, bc_base=bc
    )  # bc is inside out
    base = shipped.shipped_bc_policy(TASK)
    assert out == shipped.shipped_policy(TASK) and base == out / shipped.BC_BASE
    assert (base / "model.safetensors").read_bytes() == bc_weights and shipped.bc_provenance(TASK)[
        "kind"
    ] == "bc"
    assert shipped.provenance(TASK)["kind"] == "finetuned" and (out / "finetune_config.json").exists()
    # its record names the BC policy beside it, not the training machine's path (the folder it replaced)
    assert (
        json.loads((out / "finetune_config.json").read_text())["policy"]["pretrained_path"] == shipped.BC_BASE
    )
    assert json.loads((out / "finetune_result.json").read_text())["bc_policy"] == shipped.BC_BASE
    cfg = PreTrainedConfig.from_pretrained(out)
    policy = get_policy_class(cfg.type).from_pretrained(out, config=cfg)
    assert policy.residual is not None and policy.residual.mlp.out.bias[0].item() == 0.5
    assert shipped.holds_base(out, base)

    # weights of another BC policy are refused: the shipped pair would not be base and fine-tuned
    other = write_checkpoint(tmp_path / "other", "frameminer_ma")
    with torch.no_grad():
        moved = get_policy_class("frameminer_ma").from_pretrained(other)
        next(moved.parameters()).add_(1.0)
        moved.save_pretrained(other)
    with pytest.raises(ConfigError, match="plus a residual"):
        shipped.ship_checkpoint(ft, TASK, {"task": TASK}, bc_base=other)
    # the BC policy shipped alone again, from the folder it is being copied out of
    again = shipped.ship_checkpoint(base, TASK, {"task": TASK, "kind": "bc"})
    assert (again / "model.safetensors").read_bytes() == bc_weights and not (again / shipped.BC_BASE).exists()


def test_every_shipped_file_is_package_data():
    """A wheel carries only what ``[tool.setuptools.package-data]`` names: every file of every shipped policy
    (a fine-tuned one's ``bc_base/`` too) must match one of its globs."""
    import glob
    import tomllib
    from pathlib import Path

    root = Path(shipped.__file__).parent
    pyproject = tomllib.loads((root.parents[1] / "pyproject.toml").read_text())
    patterns = pyproject["tool"]["setuptools"]["package-data"]["fm_il_apps"]
    covered = {Path(p) for pattern in patterns for p in glob.glob(str(root / pattern)) if Path(p).is_file()}
    files = {p for p in (root / "pretrained").rglob("*") if p.is_file()}
    assert files and files <= covered, sorted(str(f) for f in files - covered)[:5]
