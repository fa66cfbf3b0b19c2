"""Trained policies that ship with the package: the best FM-MA checkpoint of each landed task.

``src/fm_il_apps/pretrained/<task>/`` is a LeRobot ``pretrained_model`` folder (``--policy.path`` loads it as it is)
plus ``provenance.json``: which benchmark run it is, its held-out success as that benchmark measured it,
and how many runs it was chosen from (chosen by held-out success, so the number is the best of those runs,
not an unbiased estimate: the benchmark tables have the means). ``benchmarks/ship_policies.py`` writes
them; ``fm-il eval --task T`` and ``make demo`` use them.

A shipped copy carries the weights its evaluation used: where the run kept a weight EMA, the average is
written as the weights and the EMA is dropped (``ema_decay=None``), which halves the file and changes no
action.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from importlib.resources import files
from pathlib import Path
from typing import Any

from fm_il.errors import ConfigError
from fm_il.tasks import task_spec

PROVENANCE = "provenance.json"
PROCESSOR_FILES = ("policy_preprocessor*", "policy_postprocessor*", "train_config.json")


def shipped_root() -> Path:
    return Path(str(files("fm_il_apps") / "pretrained"))


def shipped_tasks() -> list[str]:
    root = shipped_root()
    return sorted(p.name for p in root.iterdir() if (p / "config.json").exists()) if root.exists() else []


def shipped_policy(task: str) -> Path:
    """The shipped ``pretrained_model`` folder of ``task``, or a clear error naming those that exist."""
    name = task_spec(task).name
    path = shipped_root() / name
    if not (path / "config.json").exists():
        raise ConfigError(
            f"no trained policy ships for {name}; shipped: {shipped_tasks()} (pass --policy.path)"
        )
    return path


def weights_digest(policy_dir: Path) -> str:
    """Which weights a record is of: a fresh evaluation stays a policy's stated success only while this matches."""
    return hashlib.sha256((Path(policy_dir) / "model.safetensors").read_bytes()).hexdigest()[:16]


def stated_fresh_eval(policy_dir: Path) -> dict[str, Any] | None:
    """A shipped policy folder's fresh evaluation (``provenance.json`` ``fresh_eval``, written by
    ``benchmarks.ship_policies`` on held-out episodes that chose nothing), if it is of these weights."""
    path = Path(policy_dir) / PROVENANCE
    fresh = json.loads(path.read_text()).get("fresh_eval") if path.exists() else None
    return fresh if fresh and fresh.get("weights") == weights_digest(policy_dir) else None


def provenance(task: str) -> dict[str, Any]:
    return json.loads((shipped_policy(task) / PROVENANCE).read_text())


def policy_with_ema_adopted(cfg, checkpoint: str | Path, **overrides: Any):
    """The checkpoint's policy as its evaluation runs it: a weight EMA (if any) swapped in and written as
    the weights, the EMA dropped (``ema_decay=None``); ``overrides`` change other config fields."""
    from lerobot.policies.factory import get_policy_class

    policy_cls = get_policy_class(cfg.type)
    trained = policy_cls.from_pretrained(str(checkpoint), config=cfg)
    trained.eval()  # swaps the EMA average (if any) into the parameters
    state = {k: v for k, v in trained.state_dict().items() if not k.startswith("ema.")}
    policy = policy_cls(dataclasses.replace(cfg, ema_decay=None, **overrides))
    policy.load_state_dict(state, strict=True)
    return policy


def ship_checkpoint(
    checkpoint: str | Path, task: str, record: dict[str, Any], root: Path | None = None
) -> Path:
    """Copy ``checkpoint`` (a ``pretrained_model`` folder) into the package as ``task``'s shipped policy,
    the EMA average (if any) adopted as its weights, with ``record`` as its provenance."""
    from lerobot.configs.policies import PreTrainedConfig

    import lerobot_policy_fm_il  # noqa: F401  (registers the fm-il policy types)

    checkpoint = Path(checkpoint)
    out = (root or shipped_root()) / task_spec(task).name
    # a resumed run's config names its checkpoint on the training machine as ``pretrained_path``: cleared, so
    # a shipped policy's config does not depend on how its run was trained (loading sets it to the copy's path)
    shipped = policy_with_ema_adopted(
        PreTrainedConfig.from_pretrained(checkpoint), checkpoint, pretrained_path=None
    )
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    shipped.save_pretrained(out)
    for pattern in PROCESSOR_FILES:
        for f in checkpoint.glob(pattern):
            shutil.copy2(f, out / f.name)
    write_provenance(out, record)
    return out


def write_provenance(policy_dir: Path, record: dict[str, Any]) -> None:
    """A shipped policy's provenance file (also rewritten alone when only its list of candidates changes)."""
    (policy_dir / PROVENANCE).write_text(json.dumps(record, indent=1) + "\n")
