import os

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
# fm_il sets MUJOCO_GL (egl) on import; mujoco picks its GL backend when it is first imported, so a test module
# that imports mujoco before fm_il (test_cabinets) left the GL tests after it in that process on GLFW, without a
# display
import fm_il  # noqa: E402, F401


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """Two expert episodes of PickObject, written once per test session."""
    from fm_il.generate import generate_dataset

    root = tmp_path_factory.mktemp("data") / "pick_tiny"
    generate_dataset("PickObject-v0", root, n_episodes=2, seed=0, progress=False)
    return root
