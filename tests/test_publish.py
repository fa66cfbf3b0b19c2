"""fm-il publish: dry runs write exactly the upload folder with its card; real uploads go through the
real huggingface_hub client to a local stand-in for the Hub, and come back as LeRobot users load them."""

import filecmp
import json
import os
import subprocess
from pathlib import Path

import hub_server
import pytest

from fm_il.tasks import task_spec
from fm_il_apps.cli import main as fm_il_main
from fm_il_apps.commands import console_script
from fm_il_apps.publish import POLICY_FILES, generation_command, publish_dataset, publish_policy

ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}


@pytest.fixture(scope="module")
def trained(tiny_dataset, tmp_path_factory):
    """A real two-step `fm-il train` checkpoint of FM-MA on the tiny dataset, and a one-episode
    held-out evaluation of it (what the model card quotes)."""
    out = tmp_path_factory.mktemp("train")
    subprocess.run(
        [console_script("fm-il"), "train", "--policy.type=frameminer_ma", "--policy.frames=[base,ee]",
         "--dataset.repo_id=fm_il/PickObject-v0", f"--dataset.root={tiny_dataset}", "--policy.device=cpu",
         "--policy.push_to_hub=false", "--steps=2", "--batch_size=4", "--save_freq=2", "--log_freq=1",
         f"--output_dir={out / 'run'}", "--wandb.enable=false"],
        check=True, env=ENV, capture_output=True,
    )  # fmt: skip
    model = out / "run" / "checkpoints" / "last" / "pretrained_model"
    eval_info = out / "eval_info.json"
    eval_info.write_text(json.dumps({"overall": {"pc_success": 25.0, "n_episodes": 4}}))
    return model, eval_info


def test_dataset_dry_run_is_the_dataset_plus_its_card(tiny_dataset, tmp_path):
    out = tmp_path / "upload"
    assert (
        fm_il_main(["publish", "dataset", str(tiny_dataset), "--repo-id", "me/pick", "--dry-run", str(out)])
        == 0
    )
    cmp = filecmp.dircmp(tiny_dataset, out)
    assert cmp.left_only == [] and cmp.right_only == ["README.md"]
    for sub in ("data", "meta"):
        assert not _differences(tiny_dataset / sub, out / sub)
    card = (out / "README.md").read_text()
    expert = json.loads((tiny_dataset / "meta" / "fm_il_generation.json").read_text())[
        "expert"
    ]  # the default's
    for expected in ("**PickObject-v0**", f"**Robot:** `{task_spec('PickObject-v0').robot_type}`", "`ee`: ",
                     "the `train` split", f"the {expert} expert", "2 successes in", "fm-il 0.1.0",
                     "fm-il generate --task PickObject-v0 --episodes 2 --seed 0 --split train --n-points 1200",
                     f"--expert {expert}",
                     'LeRobotDataset("me/pick")', "arxiv.org/abs/2210.07442", "- LeRobot"):  # fmt: skip
        assert expected in card, expected


def test_generation_command_regenerates_the_same_dataset(tiny_dataset):
    progress = json.loads((tiny_dataset / "meta" / "fm_il_generation.json").read_text())
    cmd = generation_command(progress).split()
    assert cmd[:2] == ["fm-il", "generate"] and cmd[cmd.index("--episodes") + 1] == "2"
    assert "--action-noise" not in cmd  # only when the dataset was made with noise


def _differences(a: Path, b: Path) -> list[str]:
    cmp = filecmp.dircmp(a, b)
    diff = cmp.left_only + cmp.right_only + cmp.diff_files
    return diff + [d for sub in cmp.common_dirs for d in _differences(a / sub, b / sub)]


def test_policy_dry_run_is_a_loadable_pretrained_model_with_a_card(trained, tmp_path):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    model, eval_info = trained
    out = tmp_path / "upload"
    publish_policy(model, "me/pick-fm-ma", dry_run=out, eval_info=eval_info)
    shipped = sorted(p.name for p in out.iterdir())
    expected = sorted({p.name for pattern in POLICY_FILES for p in model.glob(pattern)} | {"README.md"})
    assert shipped == expected and "train_config.json" in shipped and "policy_preprocessor.json" in shipped
    policy = get_policy_class("frameminer_ma").from_pretrained(
        out, config=PreTrainedConfig.from_pretrained(out)
    )
    assert policy.config.frames == ["base", "ee"]
    card = (out / "README.md").read_text()
    for expected_text in ("library_name: lerobot", "pipeline_tag: robotics", "- fm_il/PickObject-v0",
                          "# frameminer_ma on PickObject-v0 (base, ee)", "backbone: `pointnet`",
                          "**25.0 %** over 4 episodes on held-out", "fm-il train --policy.type=frameminer_ma",
                          "--policy.frames=[base,ee]", "--steps=2", "lerobot-eval --policy.path=me/pick-fm-ma"):  # fmt: skip
        assert expected_text in card, expected_text


def test_policy_card_measures_held_out_success_when_not_given(trained, tmp_path):
    model, _ = trained
    out = tmp_path / "upload"
    publish_policy(model, "me/pick", dry_run=out, eval_episodes=1)
    assert "over 1 episodes on held-out objects" in (out / "README.md").read_text()


def test_publish_errors_name_the_problem(tiny_dataset, trained, tmp_path):
    model, eval_info = trained
    with pytest.raises(FileNotFoundError, match="fm-il generate"):
        publish_dataset(tiny_dataset / "meta", "me/x", dry_run=tmp_path / "a")
    with pytest.raises(FileNotFoundError, match="no config.json"):
        publish_policy(tmp_path, "me/x", dry_run=tmp_path / "b", eval_info=eval_info)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(FileExistsError, match="not empty"):
        publish_policy(model, "me/x", dry_run=tmp_path / "full", eval_info=eval_info)


# ---- through the Hub: a local stand-in (tests/hub_server.py) served on 127.0.0.1, the real client code

fake_hub = hub_server.fake_hub  # bound by assignment: an import would make ruff flag each use (F811)


def _hub_files(hub, repo_type: str, repo_id: str) -> dict[str, bytes]:
    return {k: v for k, v in hub.files(repo_type, repo_id).items() if k != ".gitattributes"}  # the Hub's own


def _local_files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_dataset_goes_up_with_its_card_and_comes_back_as_lerobot_loads_it(tiny_dataset, fake_hub, tmp_path):
    import numpy as np
    from huggingface_hub import HfApi
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    repo = "test-user/pick-tiny"
    assert fm_il_main(["publish", "dataset", str(tiny_dataset), "--repo-id", repo, "--private"]) == 0
    uploaded = _hub_files(fake_hub, "dataset", repo)
    dry = Path(publish_dataset(tiny_dataset, repo, dry_run=tmp_path / "dry"))
    assert uploaded.keys() == _local_files(dry).keys()  # the dry run is the upload
    assert all(uploaded[k] == v for k, v in _local_files(dry).items() if k != "README.md")
    assert "**PickObject-v0**" in uploaded["README.md"].decode()
    assert "v3.0" in fake_hub.refs("dataset", repo)["tags"]  # LeRobot's version tag, what loading asks for
    assert HfApi().repo_info(repo, repo_type="dataset").private

    back = LeRobotDataset(repo)  # downloaded into HF_LEROBOT_HOME, as any LeRobot user would
    local = LeRobotDataset(repo, root=tiny_dataset)
    assert back.num_episodes == local.num_episodes == 2
    a, b = local.hf_dataset.with_format("numpy"), back.hf_dataset.with_format("numpy")
    for k in a.column_names:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)


def test_policy_goes_up_and_lerobot_eval_and_finetune_load_it_by_repo_id(trained, fake_hub, tmp_path):
    from fm_il_apps.rl.finetune import main as finetune_main

    model, eval_info = trained
    repo = "test-user/pick-fm-ma"
    publish_policy(model, repo, eval_info=eval_info)
    dry = Path(publish_policy(model, repo, dry_run=tmp_path / "dry", eval_info=eval_info))
    assert _hub_files(fake_hub, "model", repo) == _local_files(dry)  # one commit: exactly the dry run

    env = {**os.environ}  # the fixture points HF_ENDPOINT / HF_HOME at the stand-in and its cache
    eval_args = [f"--policy.path={repo}", "--env.type=frame_mining", "--env.task=PickObject-v0",
                 "--env.episode_length=10", "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.device=cpu"]  # fmt: skip
    online = subprocess.run([console_script("lerobot-eval"), *eval_args, f"--output_dir={tmp_path / 'e1'}"],
                            env=env, capture_output=True, text=True)  # fmt: skip
    assert online.returncode == 0, online.stderr[-3000:]

    finetune_main([f"--policy.path={repo}", "--env.task=PickObject-v0", "--env.episode_length=6",
                   f"--output_dir={tmp_path / 'ft'}", "--td3.num_envs=1", "--td3.learning_starts=2",
                   "--td3.batch_size=4", "--td3.total_env_steps=12", "--eval_episodes=1",
                   "--eval_batch_size=1", "--eval_freq=12"])  # fmt: skip
    assert (tmp_path / "ft" / "checkpoints" / "last" / "pretrained_model" / "config.json").exists()

    fake_hub.stop()  # the Hub is gone: the same command runs from the Hub cache, offline
    offline = subprocess.run([console_script("lerobot-eval"), *eval_args, f"--output_dir={tmp_path / 'e2'}"],
                             env={**env, "HF_HUB_OFFLINE": "1"}, capture_output=True, text=True)  # fmt: skip
    assert offline.returncode == 0, offline.stderr[-3000:]
    first, again = (json.loads((tmp_path / d / "eval_info.json").read_text()) for d in ("e1", "e2"))
    for key in ("successes", "sum_rewards", "max_rewards"):
        assert first["per_task"][0]["metrics"][key] == again["per_task"][0]["metrics"][key]


def test_a_fine_tuned_policy_publishes_with_its_fine_tuning_on_the_card(trained, tmp_path):
    from fm_il_apps.rl.finetune import main as finetune_main

    model, eval_info = trained
    finetune_main([f"--policy.path={model}", "--env.task=PickObject-v0", "--env.episode_length=6",
                   f"--output_dir={tmp_path / 'ft'}", "--algo=ppo", "--ppo.num_envs=2", "--ppo.rollout_steps=6",
                   "--ppo.minibatch_size=4", "--ppo.total_env_steps=12", "--eval_episodes=1",
                   "--eval_batch_size=1", "--eval_freq=12"])  # fmt: skip
    tuned = tmp_path / "ft" / "checkpoints" / "last" / "pretrained_model"
    out = Path(publish_policy(tuned, "me/pick-ppo", dry_run=tmp_path / "dry", eval_info=eval_info))
    assert (out / "finetune_config.json").exists() and not (out / "train_config.json").exists()
    card = (out / "README.md").read_text()
    for expected in ("behaviour cloning, then PPO fine-tuning", "PPO (`fm-il finetune --algo ppo`, skrl), 12 env steps",
                     "--env.task=PickObject-v0", "**BC before it:**", "2 steps", "- fm_il/PickObject-v0",
                     "its train_config.json is not in this upload"):  # fmt: skip
        assert expected in card, expected


def test_a_residual_fine_tuned_policy_publishes_with_its_base_method_and_numbers(trained, tmp_path):
    from fm_il_apps.rl.finetune import BEST
    from fm_il_apps.rl.finetune import main as finetune_main

    model, eval_info = trained
    finetune_main([f"--policy.path={model}", "--env.task=PickObject-v0", "--env.episode_length=6",
                   f"--output_dir={tmp_path / 'ft'}", "--td3.num_envs=1", "--td3.learning_starts=2",
                   "--td3.batch_size=4", "--td3.total_env_steps=12", "--eval_episodes=1",
                   "--eval_batch_size=1", "--eval_freq=12"])  # fmt: skip
    out = Path(
        publish_policy(tmp_path / "ft" / BEST, "me/pick-res", dry_run=tmp_path / "dry", eval_info=eval_info)
    )
    card = (out / "README.md").read_text()
    result = json.loads((out / "finetune_result.json").read_text())
    for expected in ("then residual RL fine-tuning (TD3)", "residual TD3 (`fm-il finetune --algo residual_td3`)",
                     f"{result['env_steps']} env steps on the training objects of PickObject-v0",
                     f"BC {result['start']['pc_success']:.0f} % -> {result['eval']['pc_success']:.0f} %",
                     "**BC before it:**",
                     # the command names the settings the defaults do not give, and only those
                     "--td3.total_env_steps=12 --td3.num_envs=1 --td3.batch_size=4 --td3.learning_starts=2 --output_dir"):  # fmt: skip
        assert expected in card, expected


def test_a_shipped_policy_card_states_its_fresh_evaluation_and_only_for_its_own_weights(tmp_path):
    """The card of a shipped policy says what the README and `make demo` say (its fresh evaluation on held-out
    episodes that chose nothing); a copy whose weights changed is measured again instead."""
    import shutil

    from fm_il_apps.shipped import provenance, shipped_policy

    fresh = provenance("PickObject-v0")["fresh_eval"]
    out = Path(
        publish_policy(shipped_policy("PickObject-v0"), "me/pick", dry_run=tmp_path / "dry", eval_episodes=1)
    )
    assert (
        f"**{100 * fresh['success_rate']:.1f} %** over {fresh['n_episodes']} episodes"
        in (out / "README.md").read_text()
    )
    changed = tmp_path / "changed"
    shutil.copytree(shipped_policy("PickObject-v0"), changed)
    with open(changed / "model.safetensors", "ab") as f:
        f.write(b" ")  # other bytes, other weights digest
    from fm_il_apps.shipped import stated_fresh_eval

    assert stated_fresh_eval(shipped_policy("PickObject-v0")) == fresh and stated_fresh_eval(changed) is None


def test_a_shipped_fine_tuned_policy_card_gives_before_and_after_on_the_same_fresh_episodes(
    tmp_path, monkeypatch
):
    from test_rl import TASK, write_checkpoint
    from test_shipped import fine_tuned

    import fm_il_apps.shipped as shipped

    monkeypatch.setattr(shipped, "shipped_root", lambda: tmp_path / "pretrained")
    bc = shipped.ship_checkpoint(write_checkpoint(tmp_path / "bc", "frameminer_ma"), TASK, {"task": TASK})
    (bc / "train_config.json").write_text(json.dumps(
        {"policy": {"type": "frameminer_ma", "frames": ["base", "ee"]}, "dataset": {"repo_id": "fm_il/PickObject-v0"},
         "steps": 123, "batch_size": 32, "seed": 1000}))  # fmt: skip
    out = shipped.ship_checkpoint(fine_tuned(tmp_path, bc), TASK, {}, bc_base=bc)

    def fresh(policy, rate):
        return {
            "success_rate": rate,
            "n_episodes": 100,
            "eval_seed": 300_000,
            "weights": shipped.weights_digest(policy),
        }

    record = {"task": TASK, "kind": "finetuned", "bc_base": {"fresh_eval": fresh(out / shipped.BC_BASE, 0.89)},
              "fresh_eval": fresh(out, 0.95)}  # fmt: skip
    shipped.write_provenance(out, record)
    staged = Path(publish_policy(out, "me/pick-ft", dry_run=tmp_path / "dry"))
    card = (staged / "README.md").read_text()
    for expected in ("then residual RL fine-tuning (TD3)", "**95.0 %** over 100 episodes",
                     "Before / after (fresh evaluation, the same 100 held-out episodes, seeds from 300000",
                     "BC 89 % -> **95 %** fine-tuned", "**BC before it:**", "123 steps",
                     "--config_path=bc_base/train_config.json", "the BC policy itself: `bc_base/`"):  # fmt: skip
        assert expected in card, expected
    # the BC policy the card names goes up with it, as it ships
    for name in ("model.safetensors", "config.json", "train_config.json"):
        assert (staged / shipped.BC_BASE / name).read_bytes() == (out / shipped.BC_BASE / name).read_bytes()
    record["bc_base"]["fresh_eval"]["eval_seed"] = 0  # other episodes: no before / after claimed on them
    shipped.write_provenance(out, record)
    card = (Path(publish_policy(out, "me/pick-ft", dry_run=tmp_path / "dry2")) / "README.md").read_text()
    assert "Before / after (fresh" not in card and "**95.0 %** over 100 episodes" in card
