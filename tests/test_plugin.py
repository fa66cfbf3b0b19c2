import subprocess
import sys

CHECK = """
from lerobot.utils.import_utils import register_third_party_plugins
register_third_party_plugins()
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import EnvConfig
from lerobot.processor import ProcessorStepRegistry
from lerobot.policies.factory import get_policy_class
assert "fm_pointnet" in PreTrainedConfig.get_known_choices(), PreTrainedConfig.get_known_choices()
assert "frame_mining" in EnvConfig.get_known_choices(), EnvConfig.get_known_choices()
assert "fm_il_frame_transform" in ProcessorStepRegistry.list()
print(get_policy_class("fm_pointnet").__name__)
"""


def test_lerobot_discovers_the_plugin_in_a_fresh_interpreter(tmp_path):
    """Only LeRobot's own discovery runs here: nothing of fm-il is imported by hand."""
    import importlib.metadata as md

    names = [d.metadata["Name"] for d in md.distributions()]
    assert "lerobot_policy_fm_il" in names, "the distribution name must keep its underscores"
    out = subprocess.run([sys.executable, "-c", CHECK], cwd=tmp_path, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().endswith("FMPointNetPolicy")


def test_shipped_train_configs_parse_with_lerobot():
    from pathlib import Path

    import draccus
    from lerobot.configs.train import TrainPipelineConfig

    import lerobot_policy_fm_il  # noqa: F401  (registers the policy types)

    configs = Path(__file__).resolve().parent.parent / "configs"
    expected = {"pick_object_bc_ee.json": "fm_pointnet", "pick_object_bc_fm_ma.json": "frameminer_ma",
                "pick_object_bc_recipe_fm_ma.json": "frameminer_ma", "pick_object_bc_recipe_ee.json": "fm_pointnet",
                "pick_object_bc_recipe_base.json": "fm_pointnet"}  # fmt: skip
    for name, policy_type in expected.items():
        cfg = draccus.parse(TrainPipelineConfig, config_path=str(configs / name), args=[])
        assert cfg.policy.type == policy_type and cfg.dataset.repo_id == "fm_il/PickObject-v0"
    # The shipped recipe is the chosen row of benchmarks/bench_recipe.py, flag for flag, as LeRobot reads it.
    from benchmarks.bench_recipe import RECIPE, ROWS

    path = str(configs / "pick_object_bc_recipe_fm_ma.json")
    recipe, row = draccus.parse(TrainPipelineConfig, config_path=path, args=[]), ROWS[RECIPE]
    assert (recipe.steps, recipe.batch_size) == (row.steps, row.batch_size)
    for flag in row.flags:
        name, value = flag.removeprefix("--policy.").split("=")
        field = getattr(recipe.policy, name)
        assert field == (type(field)(value) if field is not None else value), flag
    assert recipe.policy.action_delta_indices == list(range(recipe.policy.chunk_size))
