"""``fm-il publish dataset|policy``: share an fm-il dataset or checkpoint on the Hugging Face Hub, with a card.

Datasets go up through LeRobot's own ``LeRobotDataset.push_to_hub`` (which also tags the codebase
version, so ``LeRobotDataset(<repo_id>)`` finds it again), with LeRobot's dataset card filled in with
what an fm-il user needs: task, robot, frames, object split, expert and its success, and the command that
regenerates the data. Policies go up as the ``pretrained_model`` folder LeRobot's training wrote
(``config.json``, ``model.safetensors``, the processor pipelines, ``train_config.json``) plus a model
card, in one commit, so ``--policy.path=<repo_id>`` works in ``lerobot-eval`` and ``fm-il finetune``
exactly as the local folder did. ``--dry-run`` writes the folder that would be uploaded and uploads
nothing.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

from fm_il.errors import ConfigError
from fm_il.frames import FRAME_DESCRIPTIONS
from fm_il.tasks import TASKS, task_spec

PAPER = "https://arxiv.org/abs/2210.07442"
PROJECT_PAGE = "https://colin97.github.io/FrameMining/"  # the paper's
CITATION = """@inproceedings{liu2022frame,
  title={Frame Mining: a Free Lunch for Learning Robotic Manipulation from 3D Point Clouds},
  author={Liu, Minghua and Li, Xuanlin and Ling, Zhan and Li, Yangyan and Su, Hao},
  booktitle={Conference on Robot Learning (CoRL)},
  year={2022}
}"""
DATASET_IGNORE = ("images",)  # what LeRobotDataset.push_to_hub leaves out (it ignores "images/")
POLICY_FILES = ("*.json", "*.safetensors")  # everything LeRobot's save_pretrained writes


def _version() -> str:
    from fm_il import __version__

    return __version__


# ---------------------------------------------------------------------------------------------- datasets


def _generation(root: Path) -> dict[str, Any]:
    from fm_il.generate import PROGRESS_FILE

    path = root / "meta" / PROGRESS_FILE
    if not path.exists():
        raise FileNotFoundError(
            f"{root} has no meta/{PROGRESS_FILE}: publish datasets written by `fm-il generate`"
        )
    return json.loads(path.read_text())


def generation_command(gen: dict[str, Any]) -> str:
    """The ``fm-il generate`` command that writes this dataset again."""
    parts = ["fm-il generate", f"--task {gen['task']}", f"--episodes {gen['episodes']}", f"--seed {gen['seed']}",
             f"--split {gen['split']}", f"--n-points {gen['n_points']}",
             f"--expert {gen.get('expert', 'scripted')}", "--root <dir>"]  # fmt: skip
    if gen.get("action_noise"):
        parts.insert(-1, f"--action-noise {gen['action_noise']}")
    return " ".join(parts)


def dataset_description(root: Path, repo_id: str) -> str:
    """The fm-il part of the dataset card (LeRobot's template puts it under "Dataset Description")."""
    gen = _generation(root)
    spec = task_spec(gen["task"])
    train, held_out = spec.objects
    frames = "\n".join(f"  - `{f}`: {FRAME_DESCRIPTIONS[f]}" for f in spec.frames)
    success = gen["episodes"] / max(gen["attempts"], 1)
    seeding = "episode k from seed + k" if gen.get("seeding") else "attempt i from seed + i, an older fm-il"
    return f"""{gen["episodes"]} successful expert demonstrations of **{spec.name}** ({spec.description}), \
made with fm-il {_version()}, the MuJoCo port of the tasks of Frame Mining (CoRL 2022).

- **Robot:** `{spec.robot_type}`; action: {spec.action_dim} numbers in [-1, 1], groups \
{", ".join(f"`{g}`" for g in spec.action_groups)}.
- **Observation:** a fused point cloud of {gen["n_points"]} points (`observation.point_cloud`: xyz in the world \
frame, rgb, one-hot segmentation over {", ".join(f"`{c}`" for c in spec.seg_classes)}), \
`observation.state` ({spec.state_dim} numbers), the goal, and the pose of every candidate frame \
(`observation.pose.<frame>`: x, y, z, qw, qx, qy, qz):
{frames}
- **Objects:** the `{gen["split"]}` split ({train} procedurally generated training objects; \
{held_out} held-out objects are kept for evaluation).
- **Expert:** the {gen.get("expert", "scripted")} expert, {success:.0%} success while generating \
({gen["episodes"]} successes in {gen["attempts"]} attempts; only successful episodes are kept; env seeds: {seeding}).
- **Regenerate:** `{generation_command(gen)}`
- **Load:** `LeRobotDataset("{repo_id}")`; train: `fm-il train --dataset.repo_id={repo_id} --policy.type=frameminer_ma \
--policy.frames=[base,ee] ...`
"""


def _dataset_card_kwargs(root: Path, repo_id: str) -> dict[str, Any]:
    gen = _generation(root)
    return {"tags": ["fm-il", "frame-mining", "point-cloud", "mujoco", gen["task"]], "license": "apache-2.0",
            "dataset_description": dataset_description(root, repo_id), "url": PROJECT_PAGE, "paper": PAPER,
            "citation_bibtex": CITATION}  # fmt: skip


def publish_dataset(
    root: str | Path, repo_id: str, private: bool = False, dry_run: str | Path | None = None
) -> str:
    """Upload the dataset at ``root`` as ``repo_id`` (or, with ``dry_run``, write what would be uploaded
    there); returns the repo URL or the dry-run folder."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.datasets.utils import create_lerobot_dataset_card

    root = Path(root)
    kwargs = _dataset_card_kwargs(root, repo_id)
    dataset = LeRobotDataset(repo_id, root=root)
    if dry_run is None:
        dataset.push_to_hub(private=private, **kwargs)
        return f"https://huggingface.co/datasets/{repo_id}"
    out = _fresh_dir(dry_run)
    shutil.copytree(root, out, dirs_exist_ok=True, ignore=shutil.ignore_patterns(*DATASET_IGNORE))
    card = create_lerobot_dataset_card(dataset_info=dataset.meta.info, repo_id=repo_id, **kwargs)
    card.save(str(out / "README.md"))
    return str(out)


# ---------------------------------------------------------------------------------------------- policies


def _training_of(model: Path) -> tuple[str, dict[str, Any]]:
    """("bc", LeRobot's train_config) or ("finetune", fm-il finetune's finetune_config, with its
    ``finetune_result.json`` as ``result`` where there is one) of a checkpoint."""
    if (model / "train_config.json").exists():
        return "bc", json.loads((model / "train_config.json").read_text())
    if (model / "finetune_config.json").exists():
        config = json.loads((model / "finetune_config.json").read_text())
        result = model / "finetune_result.json"
        return "finetune", config | ({"result": json.loads(result.read_text())} if result.exists() else {})
    raise FileNotFoundError(
        f"{model} has neither train_config.json nor finetune_config.json: pass a pretrained_model folder written "
        "by `fm-il train` / `lerobot-train` or `fm-il finetune`"
    )


def _bc_source_config(
    model: Path, finetune_config: dict[str, Any]
) -> tuple[dict[str, Any], str | None] | None:
    """The train_config of the BC checkpoint a fine-tuned policy started from, and where the upload holds it:
    its ``bc_base/`` where it ships with one (``fm_il_apps.shipped``; uploaded beside it), else the checkpoint it
    names, where that is on this disk (not uploaded: None)."""
    from fm_il_apps.shipped import BC_BASE

    shipped_with = model / BC_BASE / "train_config.json"
    if shipped_with.exists():
        return json.loads(shipped_with.read_text()), f"{BC_BASE}/train_config.json"
    source = finetune_config.get("policy", {}).get("pretrained_path")
    named = Path(model, source) / "train_config.json" if source else None
    if named is not None and named.exists():
        return json.loads(named.read_text()), None
    return None


def _fresh_before_after(model: Path) -> str | None:
    """A shipped fine-tuned policy's before / after line: it and its BC policy on the same fresh held-out episodes."""
    from fm_il_apps.shipped import PROVENANCE, stated_fresh_eval

    path = model / PROVENANCE
    record = json.loads(path.read_text()) if path.exists() else {}
    after, before = stated_fresh_eval(model), record.get("bc_base", {}).get("fresh_eval")
    if not (
        after
        and before
        and before["eval_seed"] == after["eval_seed"]
        and before["n_episodes"] == after["n_episodes"]
    ):
        return None
    return (
        f"- **Before / after (fresh evaluation, the same {after['n_episodes']} held-out episodes, seeds from "
        f"{after['eval_seed']}, which chose nothing):** BC {100 * before['success_rate']:.0f} % -> "
        f"**{100 * after['success_rate']:.0f} %** fine-tuned."
    )


def _train_command(train_config: dict[str, Any], config_file: str | None = "train_config.json") -> str:
    from fm_il_apps.commands import policy_flags

    policy = train_config["policy"]
    frames = policy.get("frames") or [policy.get("frame")]
    args = [*policy_flags(policy["type"], frames), f"--dataset.repo_id={train_config['dataset']['repo_id']}",
            f"--steps={train_config['steps']}", f"--batch_size={train_config['batch_size']}",
            f"--seed={train_config['seed']}"]  # fmt: skip
    every = (f"every setting: lerobot-train --config_path={config_file}" if config_file
             else "its train_config.json is not in this upload")  # fmt: skip
    return "fm-il train " + " ".join(args) + f"   ({every})"


def _task_of(kind: str, config: dict[str, Any], task: str | None) -> str:
    if task is not None:
        return task_spec(task).name
    if kind == "finetune":
        return task_spec(config["env"]["task"]).name
    repo = config["dataset"]["repo_id"]
    name = repo.split("/")[-1]
    if name not in TASKS:
        raise ConfigError(
            f"cannot tell the task from the training dataset {repo!r}: pass --task (one of {sorted(TASKS)})"
        )
    return name


def _held_out_success(model: Path, task: str, eval_info: str | Path | None, episodes: int) -> dict[str, Any]:
    """``lerobot-eval``'s overall metrics on held-out objects: read from ``eval_info``, else a shipped policy's
    fresh evaluation (the success the README and ``make demo`` state for it), else measured now."""
    from fm_il_apps.shipped import stated_fresh_eval

    fresh = stated_fresh_eval(model) if eval_info is None else None
    if fresh is not None:
        return {"pc_success": 100.0 * fresh["success_rate"], "n_episodes": int(fresh["n_episodes"])}
    if eval_info is None:
        from fm_il_apps.commands import eval_command

        with tempfile.TemporaryDirectory() as tmp:
            cmd = eval_command(model, task, episodes, min(episodes, 10), Path(tmp) / "eval")
            subprocess.run(cmd, check=True)
            info = json.loads((Path(tmp) / "eval" / "eval_info.json").read_text())
    else:
        info = json.loads(Path(eval_info).read_text())
    overall = info.get("overall", info)
    return {"pc_success": float(overall["pc_success"]), "n_episodes": int(overall["n_episodes"])}


def model_card(model: Path, repo_id: str, task: str, success: dict[str, Any], dataset_repo_id: str | None):
    """A Hub model card for an fm-il checkpoint (LeRobot's card metadata: library lerobot, robotics)."""
    from huggingface_hub import ModelCard, ModelCardData

    config = json.loads((model / "config.json").read_text())
    kind, training = _training_of(model)
    train_config, bc_config_file = (
        (training, "train_config.json")
        if kind == "bc"
        else (_bc_source_config(model, training) or (None, None))
    )
    dataset = dataset_repo_id or (
        train_config["dataset"]["repo_id"] if train_config else task_spec(task).repo_id
    )
    frames = config.get("frames") or [config.get("frame")]
    spec = task_spec(task)
    data = ModelCardData(license="apache-2.0", library_name="lerobot", pipeline_tag="robotics", datasets=[dataset],
                         tags=["robotics", "lerobot", "fm-il", "frame-mining", "point-cloud", config["type"], task],
                         model_name=config["type"])  # fmt: skip
    text = f"""---
{data.to_yaml()}
---

# {config["type"]} on {task} ({", ".join(frames)})

A point-cloud policy trained with fm-il {_version()} (Frame Mining, CoRL 2022, on MuJoCo ports of
its tasks): {"behaviour cloning through LeRobot" if kind == "bc" else _finetune_kind(training)}.

- **Policy type:** `{config["type"]}`; frames: {", ".join(f"`{f}`" for f in frames)}; backbone: \
`{config.get("backbone", "pointnet")}`{f"; mixing: `{config['mixing']}`" if config.get("mixing") else ""}.
- **Task:** {task}: {spec.description}
{_training_lines(kind, training, train_config, dataset, _fresh_before_after(model), bc_config_file)}
- **Held-out success:** **{success["pc_success"]:.1f} %** over {success["n_episodes"]} episodes on held-out \
objects (`lerobot-eval`, `--env.split=test`).

## Use

```bash
# with fm-il installed (it registers its policy types and the frame_mining env with LeRobot):
lerobot-eval --policy.path={repo_id} --env.type=frame_mining --env.task={task} --eval.n_episodes=50
fm-il finetune --policy.path={repo_id} --env.task={task} --output_dir=outputs/finetune
```

## Citation

```bibtex
{CITATION}
```
"""
    return ModelCard(text)


def _changed_td3_flags(td3: dict[str, Any]) -> str:
    """`` --td3.x=v`` for each of a run's residual TD3 settings that today's defaults do not give, so that the
    card's command trains what the run trained even after a default changes (the demos' path is the user's)."""
    import dataclasses

    from fm_il_apps.rl.residual_td3 import ResidualTD3Config

    defaults = dataclasses.asdict(ResidualTD3Config())
    changed = {name: value for name, value in td3.items()
               if name in defaults and name not in ("total_env_steps", "demos") and value != defaults[name]}  # fmt: skip
    # draccus reads JSON-like values: true / false / null, [256,256]; strings as they are
    return "".join(f" --td3.{name}={v if isinstance(v, str) else json.dumps(v, separators=(',', ':'))}"
                   for name, v in changed.items())  # fmt: skip


def _finetune_kind(finetune_config: dict[str, Any]) -> str:
    if finetune_config.get("algo", "ppo") == "ppo":
        return "behaviour cloning, then PPO fine-tuning"
    return "behaviour cloning, then residual RL fine-tuning (TD3)"


def _training_lines(
    kind: str,
    training: dict[str, Any],
    train_config: dict[str, Any] | None,
    dataset: str,
    fresh: str | None = None,
    bc_config_file: str | None = "train_config.json",
) -> str:
    link = f"[`{dataset}`](https://huggingface.co/datasets/{dataset})"
    if kind == "bc":
        return (f"- **Training data:** {link}, {training['steps']} steps, batch {training['batch_size']}, seed "
                f"{training['seed']}.\n- **Training command:** `{_train_command(training)}`")  # fmt: skip
    task = training.get("env", {}).get("task", "?")
    if training.get("algo", "ppo") == "ppo":
        ppo = training.get("ppo", {})
        lines = [f"- **Fine-tuning:** PPO (`fm-il finetune --algo ppo`, skrl), {ppo.get('total_env_steps', '?')} env steps "
                 f"on the training objects of {task}, seed {training.get('seed', '?')}; every setting: "
                 "`finetune_config.json`.",
                 f"- **Fine-tuning command:** `fm-il finetune --algo ppo --policy.path=<the BC policy> --env.task={task} "
                 f"--ppo.total_env_steps={ppo.get('total_env_steps', '?')} --output_dir=<dir>`"]  # fmt: skip
    else:
        td3, result = training.get("td3", {}), (training.get("result") or {})
        steps = result.get("env_steps", td3.get("total_env_steps", "?"))
        lines = [f"- **Fine-tuning:** residual TD3 (`fm-il finetune --algo residual_td3`): the BC policy frozen and "
                 f"executing as trained, plus a learned correction of at most {td3.get('scale', '?')} per normalised "
                 f"action dimension; {steps} env steps on the training objects of {task}, seed "
                 f"{training.get('seed', '?')}; every setting: `finetune_config.json`.",
                 f"- **Fine-tuning command:** `fm-il finetune --policy.path=<the BC policy> --env.task={task} "
                 f"--td3.total_env_steps={td3.get('total_env_steps', '?')}{_changed_td3_flags(td3)} --output_dir=<dir>`"]  # fmt: skip
        if fresh:
            lines.append(fresh)
        elif result:
            start, now = result["start"], result["eval"]
            lines.append(f"- **Before / after (the run's periodic evaluation, {result['eval_episodes']} held-out "
                         f"episodes each):** BC {start['pc_success']:.0f} % -> {now['pc_success']:.0f} % after "
                         f"{steps} env steps (checkpoint chosen on the training objects).")  # fmt: skip
    if train_config is not None:
        lines.append(
            f"- **BC before it:** {link}, {train_config['steps']} steps; `{_train_command(train_config, bc_config_file)}`"
            + (
                f"; the BC policy itself: `{Path(bc_config_file).parent}/`"
                if bc_config_file and "/" in bc_config_file
                else ""
            )
        )
    else:
        lines.append(f"- **BC before it:** on {link} (its train_config is not on this machine)")
    return "\n".join(lines)


def stage_policy(
    model: str | Path,
    repo_id: str,
    out: str | Path,
    task: str | None = None,
    eval_info: str | Path | None = None,
    eval_episodes: int = 50,
    dataset_repo_id: str | None = None,
) -> Path:
    """Write the folder that ``publish_policy`` uploads: the checkpoint's files and a README.md card."""
    from lerobot.configs.policies import PreTrainedConfig

    import lerobot_policy_fm_il  # noqa: F401  (registers the fm-il policy types)
    from fm_il_apps.shipped import BC_BASE

    model = Path(model)
    for name in ("config.json", "model.safetensors"):
        if not (model / name).exists():
            raise FileNotFoundError(
                f"{model} has no {name}: pass a pretrained_model folder written by training"
            )
    PreTrainedConfig.from_pretrained(model)  # an fm-il policy LeRobot can load, or a clear error
    kind, training = _training_of(model)
    task = _task_of(kind, training, task)
    success = _held_out_success(model, task, eval_info, eval_episodes)
    out = _fresh_dir(out)
    # a shipped fine-tuned policy: the BC policy it started from (bc_base/) goes with it
    for folder in (Path(), Path(BC_BASE)) if (model / BC_BASE).is_dir() else (Path(),):
        (out / folder).mkdir(exist_ok=True)
        for pattern in POLICY_FILES:
            for f in (model / folder).glob(pattern):
                shutil.copy2(f, out / folder / f.name)
    model_card(model, repo_id, task, success, dataset_repo_id).save(str(out / "README.md"))
    return out


def publish_policy(model: str | Path, repo_id: str, private: bool = False, dry_run: str | Path | None = None,
                   **card_options: Any) -> str:  # fmt: skip
    """Upload the checkpoint in one commit. Why not ``policy.push_to_hub``: LeRobot's ``HubMixin.push_to_hub``
    re-saves only what the object itself saves (a policy: config and weights; the processors and the train
    config are separate pushes, and its card needs a live TrainPipelineConfig). It works by saving into a
    folder and calling ``upload_folder``; this does the same with the whole ``pretrained_model`` folder and
    the fm-il card, so the upload is exactly the ``--dry-run`` folder."""
    from huggingface_hub import HfApi

    if dry_run is not None:
        return str(stage_policy(model, repo_id, dry_run, **card_options))
    with tempfile.TemporaryDirectory() as tmp:
        staged = stage_policy(model, repo_id, Path(tmp) / "upload", **card_options)
        api = HfApi()
        repo = api.create_repo(repo_id=repo_id, private=private, exist_ok=True).repo_id
        api.upload_folder(repo_id=repo, repo_type="model", folder_path=staged,
                          commit_message="Upload fm-il policy (weights, processors, train config, card)")  # fmt: skip
    return f"https://huggingface.co/{repo}"


def _fresh_dir(path: str | Path) -> Path:
    path = Path(path)
    if path.exists() and any(path.iterdir()):
        raise FileExistsError(f"{path} is not empty: a dry run writes a fresh folder")
    path.mkdir(parents=True, exist_ok=True)
    return path


# ---------------------------------------------------------------------------------------------- CLI


def add_arguments(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "publish", help="upload a dataset or a policy checkpoint to the Hugging Face Hub, with a card"
    )
    kinds = p.add_subparsers(dest="kind", required=True)
    d = kinds.add_parser("dataset", help="a dataset written by `fm-il generate` (LeRobot's push_to_hub)")
    d.add_argument("root", help="the dataset folder")
    m = kinds.add_parser("policy", help="a pretrained_model folder written by training or fine-tuning")
    m.add_argument("model", help="the pretrained_model folder")
    m.add_argument("--task", default=None, help="the task (default: from the training dataset's repo id)")
    m.add_argument("--eval-info", default=None,
                   help="lerobot-eval's eval_info.json on held-out objects for the card (default: evaluate now)")  # fmt: skip
    m.add_argument("--eval-episodes", type=int, default=50, help="episodes when evaluating now")
    m.add_argument("--dataset-repo-id", default=None, help="the training dataset on the Hub, for the card")
    for s in (d, m):
        s.add_argument("--repo-id", required=True, help="<user or org>/<name>")
        s.add_argument("--private", action="store_true", help="create the repository as private")
        s.add_argument("--dry-run", default=None, metavar="DIR",
                       help="write exactly the folder that would be uploaded into DIR and upload nothing")  # fmt: skip
    p.set_defaults(fn=run)


def run(args: argparse.Namespace) -> int:
    if args.kind == "dataset":
        where = publish_dataset(args.root, args.repo_id, private=args.private, dry_run=args.dry_run)
    else:
        where = publish_policy(args.model, args.repo_id, private=args.private, dry_run=args.dry_run,
                               task=args.task, eval_info=args.eval_info, eval_episodes=args.eval_episodes,
                               dataset_repo_id=args.dataset_repo_id)  # fmt: skip
    print(f"dry run: the upload would be the folder {where}" if args.dry_run else f"published: {where}")
    return 0
