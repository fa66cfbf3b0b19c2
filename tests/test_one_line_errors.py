"""Every bad input a user can give fm-il ends in one line that names it (exit 2, no traceback unless
FM_IL_TRACEBACK=1); for LeRobot's own commands the named error is the last line. The README's limits table
lists these checks."""

import os
import shutil
import subprocess

import pytest

from fm_il_apps.cli import main as fm_il_main
from fm_il_apps.commands import console_script
from fm_il_apps.shipped import shipped_policy

ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}
PICK = "PickObject-v0"


def one_line(capsys, argv: list[str]) -> str:
    try:
        rc = fm_il_main(argv)
    except SystemExit as exc:  # argparse's exit
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    return err


@pytest.mark.parametrize(
    ("argv", "expected"),
    [(["generate", "--task", "Nope-v0", "--root", "{tmp}/x"], "argument --task: invalid choice: 'Nope-v0'"),
     (["generate", "--root", "{tmp}", "--episodes", "1"], "already exists; pass --resume to continue it or --overwrite"),
     (["generate", "--root", "{tmp}/x", "--episodes", "-3"], "--episodes and --chunk-size must be >= 1, got -3"),
     (["generate", "--root", "{tmp}/x", "--action-noise", "-1"], "--action-noise must be >= 0, got -1.0"),
     (["generate", "--root", "{tmp}/x", "--shard", "2/2"], "--shard 2/2: need 0 <= i < n"),
     (["merge-shards", "--root", "{tmp}/none"], "no shards of"),
     (["show-frames", "--task", "Nope"], "argument --task: invalid choice: 'Nope'"),
     (["publish", "dataset", "{tmp}/none", "--repo-id", "me/x", "--dry-run", "{tmp}/d"], "publish datasets written by `fm-il generate`"),
     (["finetune", f"--env.task={PICK}", "--output_dir={tmp}/ft"], "needs a trained policy: --policy.path="),
     (["expert", "train", "--task=Nope-v0"], "unknown or missing --task 'Nope-v0'"),
     (["eval", "--task", PICK, "--eval.n_episodes=0"], "--eval.n_episodes must be a whole number >= 1, got '0'"),
     (["eval", "--task", PICK, "--eval.batch_size=-3"], "--eval.batch_size must be a whole number >= 1, got '-3'"),
     (["eval", "--task", PICK, "--eval.n_episodes", "0"], "--eval.n_episodes must be a whole number >= 1, got '0'")],
)  # fmt: skip
def test_a_bad_value_or_path_ends_in_one_line_naming_it(tmp_path, capsys, argv, expected):
    err = one_line(capsys, [a.replace("{tmp}", str(tmp_path)) for a in argv])
    assert expected in err, err


def run(cmd: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=600)


def eval_cmd(entry: str, policy, task: str, out) -> list[str]:
    return [console_script(entry), *(["eval"] if entry == "fm-il" else []), f"--policy.path={policy}",
            "--env.type=frame_mining", f"--env.task={task}", "--eval.n_episodes=1", "--eval.batch_size=1",
            "--policy.device=cpu", f"--output_dir={out}"]  # fmt: skip


def test_a_policy_evaluated_on_another_task_says_which_task_it_was_trained_for(tmp_path):
    out = run(eval_cmd("fm-il", shipped_policy(PICK), "OpenCabinetDrawer-v0", tmp_path / "e"))
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr[-2000:]
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith("fm-il eval: error: the checkpoint ") and f"was trained for {PICK}" in last


@pytest.mark.parametrize("entry", ["fm-il", "lerobot-eval"])
def test_a_truncated_checkpoint_is_named(tmp_path, entry):
    broken = tmp_path / "broken"
    shutil.copytree(shipped_policy(PICK), broken)
    data = (broken / "model.safetensors").read_bytes()
    (broken / "model.safetensors").write_bytes(data[: len(data) // 3])
    out = run(eval_cmd(entry, broken, PICK, tmp_path / "e"))
    last = out.stderr.strip().splitlines()[-1]
    assert (
        out.returncode != 0 and f"{broken / 'model.safetensors'} is not a readable safetensors file" in last
    )
    if entry == "fm-il":
        assert out.returncode == 2 and "Traceback" not in out.stderr


def test_a_frame_the_dataset_lacks_is_named_with_the_frames_it_has(tiny_dataset, tmp_path):
    out = run([console_script("fm-il"), "train", "--policy.type=frameminer_ma", "--policy.frames=[base,ee_left]",
               f"--dataset.repo_id=fm_il/{PICK}", f"--dataset.root={tiny_dataset}", "--policy.device=cpu",
               "--policy.push_to_hub=false", "--steps=1", "--batch_size=2", f"--output_dir={tmp_path / 'r'}",
               "--wandb.enable=false"])  # fmt: skip
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr[-2000:]
    last = out.stderr.strip().splitlines()[-1]
    assert (
        "needs the features ['observation.pose.ee_left']" in last
        and "choose frames among ['base', 'ee'" in last
    )


def test_a_policy_trained_on_another_tasks_dataset_names_the_task_its_run_learned(tiny_dataset, tmp_path):
    """The door and the drawer have equal shapes; the checkpoint's train_config.json says which it learned."""
    drawer = "OpenCabinetDrawer-v0"
    out = run([console_script("fm-il"), "train", f"--policy.path={shipped_policy(drawer)}",
               f"--dataset.repo_id=fm_il/{PICK}", f"--dataset.root={tiny_dataset}", "--policy.device=cpu",
               "--policy.push_to_hub=false", "--steps=1", "--batch_size=2", f"--output_dir={tmp_path / 'r'}",
               "--wandb.enable=false"])  # fmt: skip
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr[-2000:]
    last = out.stderr.strip().splitlines()[-1]
    assert f"was trained for {drawer} (" in last and f"train it on a dataset of {drawer}" in last, last


def test_the_traceback_is_there_when_asked_for(tmp_path, monkeypatch):
    monkeypatch.setenv("FM_IL_TRACEBACK", "1")
    with pytest.raises(FileNotFoundError, match="no shards of"):
        fm_il_main(["merge-shards", "--root", str(tmp_path / "none")])


def test_a_truncated_dataset_file_is_named(tiny_dataset, tmp_path):
    from fm_il.errors import ConfigError
    from fm_il.fast_dataset import InMemoryLeRobotDataset

    broken = tmp_path / "broken"
    shutil.copytree(tiny_dataset, broken)
    data = sorted((broken / "data").rglob("*.parquet"))[0]
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    with pytest.raises(ConfigError, match=f"{data} is not a readable parquet file"):
        InMemoryLeRobotDataset(f"fm_il/{PICK}", root=broken)


def test_lerobot_train_on_a_truncated_dataset_file_ends_naming_it(tiny_dataset, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(tiny_dataset, broken)
    data = sorted((broken / "data").rglob("*.parquet"))[0]
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    out = run([console_script("lerobot-train"), "--policy.type=frameminer_ma", f"--dataset.repo_id=fm_il/{PICK}",
               f"--dataset.root={broken}", "--policy.device=cpu", "--policy.push_to_hub=false", "--steps=1",
               "--batch_size=2", f"--output_dir={tmp_path / 'r'}", "--wandb.enable=false"])  # fmt: skip
    last = out.stderr.strip().splitlines()[-1]
    assert out.returncode != 0 and last.startswith(
        f"lerobot-train: error: {data} is not a readable parquet file"
    )
