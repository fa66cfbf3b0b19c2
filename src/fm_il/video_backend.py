"""Settle LeRobot's video decoder once, quietly, where torchcodec cannot load.

LeRobot picks a default video decoder by importing torchcodec (``get_safe_default_video_backend``),
every time a dataset or dataset config is built. torchcodec's wheel links against the system's FFmpeg
shared libraries (``libavutil.so.56`` ... ``.so.60``); where there are none, each attempt raises an
error whose message is the whole loader traceback of five FFmpeg versions, and LeRobot logs it as a
warning before it falls back to PyAV. So every ``lerobot-train`` / ``fm-il`` command starts with about
80 lines of traceback that say nothing about the user's run.

The root cause is a fact about the process, not about the call: the dynamic loader reads its library
search path when the process starts, so if torchcodec cannot load once it cannot load later in the same
process. ``settle_video_backend`` tries it once without printing; if it fails, it puts a finder first on
``sys.meta_path`` whose ``torchcodec`` fails at once with a one-line ``ImportError`` instead of trying five
FFmpeg versions again. LeRobot's probe then takes its own "installed but cannot be loaded" branch and
uses PyAV, which bundles its own FFmpeg; fm-il drops that branch's warning when it carries this module's
message (the decision made here, logged once at debug level), and no other record. fm-il's datasets
store no video (point clouds, state, poses), so the decoder choice never changes what fm-il reads; a
user's own video dataset is decoded by PyAV, as LeRobot would have done after its traceback. Where
torchcodec loads (FFmpeg installed), nothing changes. (An entry of ``None`` in ``sys.modules`` would say
"unavailable" too, but Hugging Face ``datasets`` takes any ``"torchcodec" in sys.modules`` to mean a
usable torchcodec.)
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import logging
import sys

_LEROBOT_PROBE_LOGGER = "lerobot.utils.import_utils"
UNLOADABLE = (
    "torchcodec cannot load in this process (FFmpeg's shared libraries are missing); video decodes with PyAV"
)

logger = logging.getLogger(__name__)


class _UnloadableTorchcodec(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Answers ``import torchcodec`` with a short ImportError once torchcodec has failed to load."""

    def find_spec(self, name, path=None, target=None):
        return importlib.util.spec_from_loader(name, self) if name == "torchcodec" else None

    def create_module(self, spec):
        raise ImportError(UNLOADABLE, name="torchcodec")

    def exec_module(self, module):  # never reached: create_module raises
        raise ImportError(UNLOADABLE, name="torchcodec")


class _DropOurFallbackNotice(logging.Filter):
    """Drops LeRobot's per-call fallback warning when its cause is ``_UnloadableTorchcodec``."""

    def filter(self, record: logging.LogRecord) -> bool:
        return UNLOADABLE not in str(record.msg)


def _blocked() -> bool:
    return any(isinstance(f, _UnloadableTorchcodec) for f in sys.meta_path)


def torchcodec_loads() -> bool:
    """Whether torchcodec imports in this process (it needs FFmpeg's shared libraries)."""
    if _blocked():
        return False
    try:
        importlib.import_module("torchcodec")
    except ImportError:
        return False  # not installed
    except (OSError, RuntimeError) as exc:  # installed, but its FFmpeg libraries are missing
        for name in [m for m in sys.modules if m == "torchcodec" or m.startswith("torchcodec.")]:
            del sys.modules[name]
        logger.debug("torchcodec cannot load: %s", str(exc).splitlines()[0])
        return False
    return True


def settle_video_backend() -> str:
    """Decide once whether LeRobot can use torchcodec; return the backend LeRobot will pick."""
    if torchcodec_loads():
        return "torchcodec"
    if importlib.util.find_spec("torchcodec") is not None and not _blocked():
        sys.meta_path.insert(0, _UnloadableTorchcodec())
        logging.getLogger(_LEROBOT_PROBE_LOGGER).addFilter(_DropOurFallbackNotice())
        logger.debug(UNLOADABLE)
    return "pyav"
