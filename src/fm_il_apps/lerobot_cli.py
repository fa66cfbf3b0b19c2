"""Run a LeRobot console script's ``main()`` in this process with given arguments (``fm-il train`` and
``fm-il eval`` are LeRobot's own scripts with one seam patched; everything else is theirs)."""

from __future__ import annotations

import sys
from collections.abc import Callable


def run_lerobot_main(script: str, main: Callable[[], object], argv: list[str]) -> int:
    """``main()`` sees ``sys.argv = [script, *argv]``, as if started as ``script argv...``."""
    old_argv = sys.argv
    sys.argv = [script, *argv]
    try:
        main()
    finally:
        sys.argv = old_argv
    return 0
