"""The exception fm-il raises for a configuration value it cannot use."""


class ConfigError(Exception):
    """An unknown name (task, frame, backbone, mixing mode, ...) or an out-of-range setting.

    Deliberately not a ``ValueError``: LeRobot parses its command lines with draccus, which turns a
    ``ValueError`` or ``TypeError`` raised while it builds a config into "Couldn't instantiate class X
    using the given arguments" and drops the message (``draccus/parsers/decoding.py``,
    ``decode_dataclass``). Any other exception's message reaches the user's terminal, so an fm-il config
    that raises this one tells ``lerobot-train --policy.frame=hand`` what was wrong and what is valid.
    """


# Every error a command-line user can cause and fix: fm-il's CLI ends each in one line (fm_il_apps.cli.main).
USER_ERRORS = (ConfigError, FileExistsError, FileNotFoundError, NotADirectoryError)
