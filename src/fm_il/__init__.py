"""fm-il: Frame Mining (CoRL 2022) for LeRobot.

Importing the package registers the gymnasium environments (``fm_il/PickObject-v0``) and the LeRobot
env config (``--env.type=frame_mining``). Rendering is headless: MuJoCo uses EGL unless the user chose
another backend, so nobody has to export ``MUJOCO_GL`` in their shell. It also settles LeRobot's video
decoder once (``fm_il.video_backend``), so a machine without FFmpeg's shared libraries does not print
torchcodec's loader traceback at every command.
"""

import os
from importlib.metadata import version

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

from fm_il.video_backend import settle_video_backend  # noqa: E402

settle_video_backend()

from fm_il.envs import TASKS, make_env  # noqa: E402
from fm_il.envs.lerobot_env import FrameMiningEnvConfig  # noqa: E402
from fm_il.frames import CANDIDATE_FRAMES  # noqa: E402

__version__ = version("lerobot_policy_fm_il")  # the distribution's (pyproject.toml), declared once
__all__ = ["CANDIDATE_FRAMES", "TASKS", "FrameMiningEnvConfig", "make_env", "__version__"]
