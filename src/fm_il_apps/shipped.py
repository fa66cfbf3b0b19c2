"""Trained policies that ship with the package: the best FM-MA checkpoint of each landed task.

``src/fm_il_apps/pretrained/<task>/`` is a LeRobot ``pretrained_model`` folder (``--policy.path`` loads it as it is)
plus ``provenance.json``: which benchmark run it is, its held-out success as that benchmark measured it,
how many runs it was chosen from (so that number is the best of those runs; the stated success is
``fresh_eval``, on held-out episodes that chose nothing). ``benchmarks/ship_policies.py`` writes them;
``fm-il eval --task T`` and ``make demo`` use them.

Where RL fine-tuning beat the task's BC policy, the shipped policy is the fine-tuned one (the BC policy
frozen inside it plus its residual) and the BC policy it started from ships beside it in ``bc_base/``
(``shipped_bc_policy``): fine-tuning benchmarks start from that, and the card's "before" is its evaluation.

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

from fm_il.atomic import building_folder, write_json_atomic
from fm_il.errors import ConfigError
from fm_il.tasks import task_spec

PROVENANCE = "provenance.json"
PROCESSOR_FILES = ("policy_preprocessor*", "policy_postprocessor*", "train_config.json")
# a fine-tuned checkpoint's own record of its training (``fm-il finetune``), which its model card reads
FINETUNE_FILES = ("finetune_config.json", "finetune_result.json")
BC_BASE = "bc_base"  # a shipped fine-tuned policy's BC policy, beside it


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


def shipped_bc_policy(task: str) -> Path:
    """The BC policy of ``task`` that ships: the shipped policy itself, or (where that is fine-tuned) the BC
    policy it was fine-tuned from, in its ``bc_base/``."""
    policy = shipped_policy(task)
    return policy / BC_BASE if (policy / BC_BASE / "config.json").exists() else policy


def bc_provenance(task: str) -> dict[str, Any]:
    return json.loads((shipped_bc_policy(task) / PROVENANCE).read_text())


def holds_base(finetuned: Path, bc: Path) -> bool:
    """Whether the fine-tuned checkpoint ``finetuned`` is ``bc`` plus a residual: every weight of ``bc`` is in
    it, unchanged (fine-tuning freezes them), and it has nothing else but ``residual.*``."""
    import torch
    from safetensors.torch import load_file

    ours, base = load_file(Path(finetuned) / "model.safetensors"), load_file(Path(bc) / "model.safetensors")
    extra = set(ours) - set(base)
    return (set(base) <= set(ours) and all(k.startswith("residual.") for k in extra)
            and all(torch.equal(ours[k], base[k]) for k in base))  # fmt: skip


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
    checkpoint: str | Path,
    task: str,
    record: dict[str, Any],
    root: Path | None = None,
    bc_base: Path | None = None,
) -> Path:
    """Copy ``checkpoint`` (a ``pretrained_model`` folder) into the package as ``task``'s shipped policy,
    the EMA average (if any) adopted as its weights, with ``record`` as its provenance. A fine-tuned
    ``checkpoint`` ships with its BC policy ``bc_base`` (a shipped policy folder, e.g. the one it replaces)
    copied into ``bc_base/``; it must hold that policy's weights unchanged."""
    from lerobot.configs.policies import PreTrainedConfig

    import lerobot_policy_fm_il  # noqa: F401  (registers the fm-il policy types)

    checkpoint = Path(checkpoint)
    out = (root or shipped_root()) / task_spec(task).name
    # a resumed run's config names its checkpoint on the training machine as ``pretrained_path``: cleared, so
    # a shipped policy's config does not depend on how its run was trained (loading sets it to the copy's path)
    shipped = policy_with_ema_adopted(
        PreTrainedConfig.from_pretrained(checkpoint), checkpoint, pretrained_path=None
    )
    if bc_base is not None and not holds_base(checkpoint, bc_base):
        raise ConfigError(
            f"{checkpoint} is not {bc_base} plus a residual: ship it with the BC policy it started from"
        )
    # Built whole beside the shipped folder, then swapped in (fm_il.atomic.building_folder): a kill at any moment
    # leaves the package's policy the old one or the new one, never none or half of each. The sources are read
    # before the swap, so either may be (inside) the folder being replaced, e.g. a BC base shipped again alone.
    with building_folder(out) as building:
        shipped.save_pretrained(building)
        for pattern in PROCESSOR_FILES + (FINETUNE_FILES if bc_base is not None else ()):
            for f in checkpoint.glob(pattern):
                shutil.copy2(f, building / f.name)
        if bc_base is not None:
            shutil.copytree(bc_base, building / BC_BASE, ignore=shutil.ignore_patterns(BC_BASE))
            _name_the_shipped_base(building)
        write_provenance(building, record)
    return out


# Where a fine-tuning's records name the BC policy it started from: file -> key path (fm-il finetune writes both)
BC_BASE_REFERENCES = {
    "finetune_config.json": ("policy", "pretrained_path"),
    "finetune_result.json": ("bc_policy",),
}


def _name_the_shipped_base(policy_dir: Path) -> None:
    """The fine-tuning's records name the BC policy it started from by its path on the training machine (for a
    shipped one: the package folder this policy now replaces); shipped, they name the copy beside it."""
    for name, (*parents, key) in BC_BASE_REFERENCES.items():
        if (path := policy_dir / name).exists():
            record = json.loads(path.read_text())
            inner = record
            for parent in parents:
                inner = inner.setdefault(parent, {})
            inner[key] = BC_BASE  # relative to the policy folder
            write_json_atomic(path, record)


def write_provenance(policy_dir: Path, record: dict[str, Any]) -> None:
    """A shipped policy's provenance file (also rewritten alone when only its list of candidates changes)."""
    write_json_atomic(policy_dir / PROVENANCE, record)
