"""Settle LeRobot's video decoder once, quietly, where torchcodec cannot load.

LeRobot picks a default video decoder by importing torchcodec (``get_safe_default_video_backend``),
every time a dataset or dataset config is built. torchcodec's wheel links against the system's FFmpeg
shared libraries (``libavutil.so.56`` ... ``.so.60``); where there are none, each attempt raises an
error whose message is the whole loader traceback of five FFmpeg versions, and LeRobot logs it as a
warning before it falls back to PyAV. So every ``lerobot-train`` / ``fm-il`` command starts with about
80 lines of traceback that say nothing about the user's run.

The root cause is a fact about the process, not about the call: the dynamic loader reads its library
search path when the process starts, so if torchcodec cannot load once it cannot load later in the same
process. ``settle_video_backend`` tries it once without printing; if it fails it records that in
``sys.modules`` (an entry of ``None`` is Python's own way to say "this module is unavailable": a later
``import`` raises ``ImportError`` at once and ``importlib.util.find_spec`` returns ``None``), so
LeRobot's probe takes its "torchcodec is not available" branch and uses PyAV, which bundles its own
FFmpeg. That branch logs one line per call; fm-il filters that line out (it is the decision made here,
logged once at debug level), and nothing else. fm-il's datasets store no video (point clouds, state,
poses), so the decoder choice never changes what fm-il reads; a user's own video dataset is decoded by
PyAV, as LeRobot would have done after its traceback. Where torchcodec loads (FFmpeg installed), nothing
changes.
"""

from __future__ import annotations

import importlib
import logging
import sys

_LEROBOT_PROBE_LOGGER = "lerobot.utils.import_utils"
_UNAVAILABLE_MESSAGE = "'torchcodec' is not available"

logger = logging.getLogger(__name__)


class _DropTorchcodecFallbackNotice(logging.Filter):
    """Drops LeRobot's per-call "torchcodec is not available ... falling back to 'pyav'" line."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(_UNAVAILABLE_MESSAGE)


def torchcodec_loads() -> bool:
    """Whether torchcodec imports in this process (it needs FFmpeg's shared libraries)."""
    if "torchcodec" in sys.modules:
        return sys.modules["torchcodec"] is not None
    try:
        importlib.import_module("torchcodec")
    except ImportError:
        return False  # not installed
    except (OSError, RuntimeError) as exc:  # installed, but its FFmpeg libraries are missing
        sys.modules.pop("torchcodec", None)
        logger.debug("torchcodec cannot load: %s", str(exc).splitlines()[0])
        return False
    return True


def settle_video_backend() -> str:
    """Decide once whether LeRobot can use torchcodec; return the backend LeRobot will pick."""
    if torchcodec_loads():
        return "torchcodec"
    if "torchcodec" not in sys.modules:
        sys.modules["torchcodec"] = None  # type: ignore[assignment]  # "unavailable", see the docstring
        probe_logger = logging.getLogger(_LEROBOT_PROBE_LOGGER)
        if not any(isinstance(f, _DropTorchcodecFallbackNotice) for f in probe_logger.filters):
            probe_logger.addFilter(_DropTorchcodecFallbackNotice())
        logger.debug("torchcodec is unavailable in this process: LeRobot decodes video with PyAV")
    return "pyav"
