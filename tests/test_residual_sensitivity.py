"""``benchmarks.residual_sensitivity``: it records the residual a fine-tuned policy applies and compares its
variants on the same episodes."""

import json

import pytest
import torch
from lerobot.policies.factory import get_policy_class
from test_residual_rl import finetune
from test_rl import TASK, write_checkpoint

from benchmarks.residual_sensitivity import main
from fm_il_apps.rl.finetune import BEST


def test_it_records_the_applied_residual_and_the_variants_on_the_same_episodes(tmp_path):
    ckpt = write_checkpoint(tmp_path / "bc", "frameminer_ma", chunk_size=4)
    finetune(tmp_path / "ft", ckpt, "--td3.total_env_steps=8")
    model = tmp_path / "ft" / BEST
    policy = get_policy_class("frameminer_ma").from_pretrained(model)
    with torch.no_grad():  # a residual that acts
        policy.residual.mlp.out.weight.normal_(0.0, 0.1)
    policy.save_pretrained(model)
    out = tmp_path / "sensitivity.json"
    main([f"--task={TASK}", f"--checkpoint={model}", "--episodes=2", "--batch=1", "--episode-length=6",
          "--seed=7", f"--out={out}"])  # fmt: skip
    result = json.loads(out.read_text())
    assert result["seeds"] == [7, 8] and result["steps_recorded"] == 2 * 6
    scale = result["residual_scale"]
    assert all(0 < r <= m <= scale for r, m in zip(result["residual_rms_per_dim"],
                                                   result["residual_max_abs_per_dim"], strict=True))  # fmt: skip
    variants = result["variants"]
    assert list(variants) == ["fine_tuned", "base", "base_again", "base_noise", "reversed"]
    assert variants["base"]["successes"] == variants["base_again"]["successes"]
    for v in variants.values():
        assert len(v["successes"]) == 2 and v["won_vs_base"] + v["lost_vs_base"] <= 2


def test_an_unknown_variant_is_named(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--task=PickObject-v0", f"--checkpoint={tmp_path}", "--variants=base_noise,flipped"])
    assert "unknown --variants ['flipped']" in capsys.readouterr().err
