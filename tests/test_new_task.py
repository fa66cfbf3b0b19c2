"""A task is its env module plus its spec, object family and expert: ``tests/touch_task.py`` declares a small
task of its own and nothing else in fm-il changes, yet generation, training and evaluation run on it as on
a shipped task."""

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest

from fm_il.envs.pick_object import PickObjectEnv
from fm_il.generate import generate_dataset
from fm_il.tasks import TASKS, register_task, task_spec


@pytest.fixture(scope="module")
def touch():
    """The task registered for this module's tests only (registration happens on import), then forgotten,
    so no other test sees an extra task. Imported again where an earlier setup in this worker imported it
    (pytest-xdist's worksteal can set a module fixture up twice in one process): a cached import would not
    register the task again."""
    import importlib
    import sys

    touch_task = (
        importlib.reload(sys.modules["touch_task"])
        if "touch_task" in sys.modules
        else importlib.import_module("touch_task")
    )
    yield touch_task
    TASKS.pop(touch_task.NAME)
    gym.registry.pop(touch_task.SPEC.gym_id)


def test_a_task_declared_in_one_module_is_registered_everywhere(touch):
    spec = touch.SPEC
    assert TASKS[touch.NAME] is spec and touch.TouchObjectEnv.task_spec is spec
    assert task_spec(touch.NAME).gym_id == "fm_il/TouchObject-v0" and spec.env == "touch_task:TouchObjectEnv"
    assert (
        len(touch.TouchObjectEnv(split="train").objects) == 3
        and len(touch.TouchObjectEnv(split="test").objects) == 2
    )
    with pytest.raises(Exception, match="registered twice"):
        register_task(spec)(type("Other", (PickObjectEnv,), {}))


def test_generate_train_and_evaluate_a_new_task(touch, tmp_path: Path):
    name, spec, root = touch.NAME, touch.SPEC, tmp_path / "dataset"
    summary = generate_dataset(name, root, n_episodes=2, seed=0, progress=False)
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["total_episodes"] == summary.episodes == 2 and summary.attempts <= 4  # the expert succeeds
    assert info["features"]["observation.point_cloud"]["shape"][-1] == spec.point_channels
    out = tmp_path / "train"
    # A user's own task module is imported before fm-il's CLI runs; here, tests/touch_task.py.
    script = (
        f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import touch_task; "
        "from fm_il_apps.cli import main; sys.exit(main(sys.argv[1:]))"
    )
    train = ["train", "--policy.type=frameminer_ma", "--policy.frames=[base,ee]", f"--dataset.repo_id=fm_il/{name}",
             f"--dataset.root={root}", "--policy.device=cpu", "--policy.push_to_hub=false", "--steps=2", "--batch_size=4",
             "--save_freq=2", "--log_freq=1", f"--output_dir={out}", "--wandb.enable=false"]  # fmt: skip
    subprocess.run([sys.executable, "-c", script, *train], check=True, capture_output=True, text=True)
    model = out / "checkpoints" / "last" / "pretrained_model"
    evaluate = ["eval", f"--policy.path={model}", "--env.type=frame_mining", f"--env.task={name}", "--eval.n_episodes=1",
                "--eval.batch_size=1", "--policy.device=cpu", f"--output_dir={tmp_path / 'eval'}"]  # fmt: skip
    subprocess.run([sys.executable, "-c", script, *evaluate], check=True, capture_output=True, text=True)
    result = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert result["fm_il_stages"]["stages"] == list(spec.stages) and result["overall"]["n_episodes"] == 1
