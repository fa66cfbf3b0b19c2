"""RL fine-tuning of BC policies: held-out success before and after a fixed budget, and learning curves.

    .venv/bin/python -m benchmarks.bench_finetune --task PickObject-v0 --seeds 1000 1001
    .venv/bin/python -m benchmarks.bench_finetune --task OpenCabinetDoor-v0 --seeds 1000 1001 --env-steps 200000
    .venv/bin/python -m benchmarks.bench_finetune --task PickObject-v0 --settings gentle paper   # PPO rows
    .venv/bin/python -m benchmarks.bench_finetune --speeds   # env steps/s alone and with the policy in the loop
    .venv/bin/python -m benchmarks.bench_finetune --speeds --settings residual_td3_crr_online_warmup20k_bounds_dense_state

``--settings residual_td3_crr_online_warmup20k_bounds_dense_state`` (the default, ``fm-il finetune``'s
defaults; every residual setting, as ``residual_td3``, the defaults until session 46): every seed fine-tunes the
package's shipped BC policy of the task (the seed is the fine-tuning's), ``--env-steps`` env steps; then
``fm-il eval`` on ``--eval-episodes`` held-out episodes with seeds from ``FINAL_EVAL_SEED`` (episodes that
chose nothing: not the BC tables' that chose the shipped policy, not the run's periodic ones) of the BC
policy and of the run's ``best/`` (the checkpoint with the highest training-object success). Beside it the
same invocation measures the env's own speed (random actions, the same vector env) so the record has both
env steps/s.

PPO settings (``paper``, ``gentle``): for every seed, the BC checkpoint of ``--variant``
(default FM-MA) trained with the recommended recipe and that seed on ``--expert``'s demos (default: those
the package's shipped policy of the task was trained on, so one seed's starting point is that policy; taken
from ``bench_recipe`` (PickObject) or ``bench_task_bc`` (other tasks) when it exists, trained the same way
otherwise; ``--deadline`` stops that training and the next call continues it), then
``fm-il finetune`` for ``--env-steps`` on the training objects (resumed if an earlier run stopped, e.g. at
``--deadline``), then ``fm-il eval`` on 50 held-out
episodes (seeds from training seed + 1000, as the BC tables) of (a) the fine-tuning's starting point (the
BC weights executing one action per step, as PPO acts) and (b) the fine-tuned checkpoint. The BC
checkpoint's own success (chunks executed ``n_action_steps`` at a time) is copied from its BC results for
reference. Results accumulate in benchmarks/results/finetune_<task>.json (a finished seed is skipped
unless ``--force``; a run of another ``--env-steps`` than 100 000 is a row of its own, in a folder named
``..._seed<N>_<budget>k``); the learning curves (periodic 10-episode held-out evaluations and the training
episodes' returns against env steps) go to benchmarks/results/finetune_<task>.png.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402

from benchmarks.bench_bc import ENV, SAVE_EVERY, VARIANTS, evaluate, train, variant_frames  # noqa: E402
from benchmarks.bench_recipe import RECIPE, ROWS, bc_dataset, bc_results, is_recipe_run  # noqa: E402
from benchmarks.common import (  # noqa: E402
    FINETUNE_DEFAULT_SETTINGS,
    RESULTS,
    RUN_EVAL,
    RUN_MODEL,
    can_resume,
    complete_demos,
    cpu_features,
    cpu_model,
    expert_suffix,
    let_go,
    parse_deadline,
    run_expert,
    run_model,
    run_until,
    write_result,
)
from fm_il.errors import ConfigError  # noqa: E402
from fm_il.experts import EXPERT_KINDS, default_expert  # noqa: E402
from fm_il.tasks import TASKS  # noqa: E402
from fm_il_apps.commands import console_script  # noqa: E402
from fm_il_apps.rl.finetune import CURVE, PRETRAINED  # noqa: E402
from fm_il_apps.rl.ppo import CHECKPOINTS  # noqa: E402
from fm_il_apps.shipped import bc_provenance, shipped_bc_policy  # noqa: E402

if TYPE_CHECKING:
    from fm_il_apps.rl.residual_td3 import ResidualTD3Config

BC_RESULT = "bc_result.json"  # written once a BC run trained here is trained and evaluated
# Every residual setting below is the change it makes to fm-il finetune's residual defaults as they were
# until session 46 (TD3+BC's actor loss on the sparse reward), so each command pins those first: the defaults
# have since become the setting that raised the drawer's success (residual_td3_crr_online_warmup20k_bounds_
# dense_state), and a rerun of any row must train what its row trained.
TD3_BC_SPARSE = ("--td3.actor_loss=td3_bc", "--td3.reward=sparse", "--td3.critic_state=false",
                 "--td3.actor_lr=1e-5", "--td3.crr_demos=true", "--td3.critic_warmup_updates=5000",
                 "--td3.crr_filter=min")  # fmt: skip
# CRR online with the dense reward and state-reading critics, the actor held for 20 000 critic-only updates
# (~42k env steps): the base of the drawer's session 39-40 rows
WARMUP20K = ("--algo=residual_td3", "--td3.actor_loss=crr", "--td3.reward=dense", "--td3.critic_state=true",
             "--td3.actor_lr=1e-4", "--td3.crr_demos=false", "--td3.critic_warmup_updates=20000")  # fmt: skip
# WARMUP20K with the bounds filter, CRR's anchor and an exploration offset held for each episode (MoveBucket's rows)
ANCHOR_EPISODENOISE = (*WARMUP20K, "--td3.crr_filter=bounds", "--td3.crr_anchor=true",
                       "--td3.exploration_episode_std=0.005")  # fmt: skip
# ANCHOR_EPISODENOISE guarded: the actor rolled back when the training objects' success falls > 5 points
ANCHOR_EPISODENOISE_ROLLBACK = (*ANCHOR_EPISODENOISE, "--td3.rollback_drop=5")
# PPO settings compared (extra fm-il finetune flags). "paper": fm-il finetune's defaults, the paper's PPO
# settings, made for training from scratch. "gentle": a smaller learning rate and exploration noise, for a
# BC policy that already succeeds: with the paper's log-std of -1 (a standard deviation of 0.37 in the
# normalised action space) a diagnostic run's PickObject training episodes never succeeded (the object is
# never static at the goal while the hand jitters) and its first update wrecked the policy.
SETTINGS = {"paper": ("--algo=ppo",), "gentle": ("--algo=ppo", "--ppo.lr=3e-5", "--ppo.initial_log_std=-2.5"),
            "residual_td3": ("--algo=residual_td3",),
            # the same on the task's dense reward (fm_il_apps.rl.residual_td3.ResidualTD3Config.reward)
            "residual_td3_dense": ("--algo=residual_td3", "--td3.reward=dense"),
            # a 4x looser tether to the BC action (TD3+BC's alpha), and none (plain TD3 at the default actor lr)
            "residual_td3_bc10": ("--algo=residual_td3", "--td3.bc_alpha=10"),
            "residual_td3_plain": ("--algo=residual_td3", "--td3.bc_alpha=null"),
            # critics that also read the robot state, frame poses and goal (an asymmetric critic)
            "residual_td3_dense_state": ("--algo=residual_td3", "--td3.reward=dense", "--td3.critic_state=true"),
            # the same with a 10x larger actor step (the tether, TD3+BC's alpha 2.5, kept)
            "residual_td3_dense_state_lr1e-4": ("--algo=residual_td3", "--td3.reward=dense", "--td3.critic_state=true",
                                                "--td3.actor_lr=1e-4"),
            # no tether (plain TD3, the actor follows the critic alone) with those critics
            "residual_td3_plain_dense_state": ("--algo=residual_td3", "--td3.bc_alpha=null", "--td3.reward=dense",
                                               "--td3.critic_state=true"),
            # the actor regresses onto the residuals those critics prefer (CRR's binary filter), a BC-sized step
            "residual_td3_crr_dense_state": ("--algo=residual_td3", "--td3.actor_loss=crr", "--td3.reward=dense",
                                             "--td3.critic_state=true", "--td3.actor_lr=1e-4"),
            # the same, regressing only onto its own explored residuals (not the demos': more BC on them)
            "residual_td3_crr_online_dense_state": ("--algo=residual_td3", "--td3.actor_loss=crr",
                                                    "--td3.reward=dense", "--td3.critic_state=true",
                                                    "--td3.actor_lr=1e-4", "--td3.crr_demos=false"),
            # the same, the actor rolled back to the kept checkpoint when the training objects' success falls
            # more than 5 points below it (the first actor updates' dip)
            "residual_td3_crr_online_rollback_dense_state": ("--algo=residual_td3", "--td3.actor_loss=crr",
                                                             "--td3.reward=dense", "--td3.critic_state=true",
                                                             "--td3.actor_lr=1e-4", "--td3.crr_demos=false",
                                                             "--td3.rollback_drop=5"),
            # and only onto those that every critic prefers (where they disagree, it is their error)
            "residual_td3_crr_online_agree_dense_state": ("--algo=residual_td3", "--td3.actor_loss=crr",
                                                          "--td3.reward=dense", "--td3.critic_state=true",
                                                          "--td3.actor_lr=1e-4", "--td3.crr_demos=false",
                                                          "--td3.crr_filter=agree"),
            # CRR online as above, the actor and critics reading the robot state and goals instead of every
            # frame's point features (the held-out/training gap of the row above)
            "residual_td3_crr_online_stateinput_dense_state": ("--algo=residual_td3", "--td3.actor_loss=crr",
                                                               "--td3.reward=dense", "--td3.critic_state=true",
                                                               "--td3.actor_lr=1e-4", "--td3.crr_demos=false",
                                                               "--td3.actor_input=state"),
            # the actor reading the state as above, the critics every frame's features (as the first CRR online row)
            "residual_td3_crr_online_stateactor_dense_state": (
                "--algo=residual_td3", "--td3.actor_loss=crr", "--td3.reward=dense", "--td3.critic_state=true",
                "--td3.actor_lr=1e-4", "--td3.crr_demos=false", "--td3.actor_input=state",
                "--td3.critic_input=features"),
            # the first CRR online row with the actor held until the critics have fit the return (20 000 critic
            # updates, 40k env steps; run after the fix that moves the target critics during the warm-up: TD loss
            # 50 at 20k, 4 at 40k)
            "residual_td3_crr_online_warmup20k_dense_state": WARMUP20K,
            # the same long warm-up (its critics, with targets that move during it, fit the return: TD loss 4 at
            # 40k), the actor reading the state: the row above rose on the training objects (85 -> 95 %) and
            # fell on fresh held-out ones (86 -> 70 %), an actor that keys its correction on the objects' features
            # (both rows trained on the held-out objects, before session 40's split fix)
            "residual_td3_crr_online_warmup20k_stateactor_dense_state": (
                *WARMUP20K, "--td3.actor_input=state", "--td3.critic_input=features"),
            # the long warm-up row, CRR's targets only residuals whose lowest critic value beats the highest of
            # the actor's own (a third of the explored residuals passed the "min" filter in that row)
            "residual_td3_crr_online_warmup20k_bounds_dense_state": (*WARMUP20K, "--td3.crr_filter=bounds"),
            # the same, the actor rolled back to the kept checkpoint when the training objects' success falls more
            # than 5 points below it: the door's row fell to 20 % on them (30 % held-out) at 60k, the first actor
            # updates, where the drawer's small held-out dips showed on the training objects as 85 -> 80 %
            "residual_td3_crr_online_warmup20k_bounds_rollback_dense_state": (
                *WARMUP20K, "--td3.crr_filter=bounds", "--td3.rollback_drop=5"),
            # the same, the rows the filter passes over regressed onto the target actor's residual (a trust
            # region: MoveBucket's row above fell from 80 to 20 % on the training objects after the warm-up)
            "residual_td3_crr_online_warmup20k_bounds_anchor_dense_state": (
                *WARMUP20K, "--td3.crr_filter=bounds", "--td3.crr_anchor=true"),
            # the same, exploring also with an offset held for each episode (0.005 normalised: a residual of
            # that RMS lost 8 of 18 held-out successes to a drift step-wise noise never shows the critics)
            "residual_td3_crr_online_warmup20k_bounds_anchor_episodenoise_dense_state": ANCHOR_EPISODENOISE,
            # the same, the actor rolled back to the kept checkpoint when the training objects' success falls more
            # than 5 points below it: a MoveBucket run of the setting above fell from 85 to 55 % on them (90 -> 40 %
            # held-out) between 50k and 100k env steps at a mean squared residual of 0.003 (session 47)
            "residual_td3_crr_online_warmup20k_bounds_anchor_episodenoise_rollback_dense_state": (
                ANCHOR_EPISODENOISE_ROLLBACK),
            # the long warm-up row, fine-tuned on 1 000 training cabinets (the first 40 the demos' own, the rest
            # new; the held-out ones unchanged), against a correction that fits the 40
            "residual_td3_crr_online_warmup20k_objects1000_dense_state": (*WARMUP20K, "--env.train_objects=1000"),
            # the same with the bounds filter
            "residual_td3_crr_online_warmup20k_bounds_objects1000_dense_state": (
                *WARMUP20K, "--td3.crr_filter=bounds", "--env.train_objects=1000"),
            # the guarded setting on 1 000 training objects: the door's guarded run held 65-70 % on its 40 training
            # cabinets while its held-out success fell from 55 to 45 % (session 48), a correction that fits them
            "residual_td3_crr_online_warmup20k_bounds_anchor_episodenoise_rollback_objects1000_dense_state": (
                *ANCHOR_EPISODENOISE_ROLLBACK, "--env.train_objects=1000")}  # fmt: skip
RESIDUAL = FINETUNE_DEFAULT_SETTINGS  # fm-il finetune's defaults since session 46


def is_residual(settings: str) -> bool:
    return SETTINGS[settings][0] == "--algo=residual_td3"


def command_flags(settings: str) -> tuple[str, ...]:
    """The fm-il finetune flags that train ``settings``: a residual setting's changes on top of the pinned
    ``TD3_BC_SPARSE`` (draccus takes the last of a repeated flag)."""
    flags = SETTINGS[settings]
    return (flags[0], *TD3_BC_SPARSE, *flags[1:]) if is_residual(settings) else flags


FINAL_EVAL_SEED = 100_000  # first episode seed of the final held-out evaluation of residual rows
PERIODIC_EVAL_SEED = 50_000  # the residual runs' periodic evaluations (the learning curve)


def bc_run(task: str, variant: str, seed: int, expert: str | None = None) -> dict | None:
    """The recipe's BC run of (variant, seed) on ``expert``'s demos (by default the task's default expert's)
    from its results JSON, if there is one."""
    path = bc_results(task)
    if not path.exists():
        return None
    runs, expert = json.loads(path.read_text())["runs"], expert or default_expert(task)
    match = (
        r for r in runs if (r["variant"], r["seed"]) == (variant, seed) and is_recipe_run(task, r, expert)
    )
    return next(match, None)


def shipped_copy(task: str, run: dict) -> Path | None:
    """The package's policy of ``task`` when it was shipped from ``run`` (same results file, variant, seed,
    training flags and expert's demos): the weights that run's evaluation used, its EMA adopted as ``fm-il finetune`` adopts
    it, so a fresh checkout (no ``outputs/``) fine-tunes that run without training it again."""
    try:
        prov = bc_provenance(task)
    except ConfigError:
        return None
    source = bc_results(task).name
    same = (Path(prov["source"]).name, prov["variant"], prov["seed"], prov["train_flags"], run_expert(prov))
    ours = (source, run["variant"], run["seed"], run.get("train_flags"), run_expert(run))
    return shipped_bc_policy(task) if same == ours else None


def bc_checkpoint(args: argparse.Namespace, seed: int) -> tuple[Path, dict] | None:
    """(pretrained_model dir, BC result) of the recipe's BC run (its run folder, else the shipped copy of it,
    else the copy an earlier call trained under ``--output-dir``); trains it when none exists, so a resumed
    fine-tuning does not train its starting point again. That training is resumable too: None when
    ``--deadline`` stopped it (the next call continues it from its last checkpoint)."""
    run = bc_run(args.task, args.variant, seed, args.expert)
    if run is not None and run_model(run).exists():
        return run_model(run), run
    if run is not None and (shipped := shipped_copy(args.task, run)) is not None:
        return shipped, run
    # named for the expert whose demos it learns from, so a run on another expert's demos is never taken for it
    run_dir = args.output_dir / "bc" / f"{args.variant}_seed{seed}{expert_suffix(args.expert)}"
    if (finished := run_dir / BC_RESULT).exists():  # trained here before a deadline stopped the fine-tuning
        return run_dir / RUN_MODEL, json.loads(finished.read_text())
    recipe = ROWS[RECIPE]
    dataset = bc_dataset(args.task, args.expert, recipe.demos)
    rargs = argparse.Namespace(task=args.task, dataset=str(dataset), steps=recipe.steps, batch_size=recipe.batch_size,
                               eval_episodes=args.eval_episodes, eval_batch_size=args.eval_batch_size,
                               output_dir=str(args.output_dir / "bc"))  # fmt: skip
    complete_demos(args.task, dataset, recipe.demos, expert=args.expert)
    info = train(
        args.variant, rargs, seed, recipe.flags, run_dir, save_every=SAVE_EVERY, deadline=args.deadline
    )
    if info is None:
        return None
    info |= evaluate(run_dir / RUN_MODEL, run_dir / RUN_EVAL, rargs, seed)
    finished.write_text(json.dumps(info, indent=1))
    return run_dir / RUN_MODEL, info


def starting_point(model: Path, bc: dict) -> dict:
    """The run record's fields naming the BC starting point: the weights loaded (a run folder, or the
    package's shipped copy, whose contents change when another policy ships) and the BC run they come from
    (its own folder, which stays that run's), with that run's success."""
    return {
        "bc_checkpoint": str(model),
        "bc_run_dir": bc.get("run_dir"),
        "bc_success_rate": bc.get("success_rate"),
    }


def study_expert(task: str) -> str:
    """``--expert``'s default: the expert whose demos the package's shipped policy of ``task`` was trained on
    (the task's default expert where none ships), so the table's starting points are that policy and its
    sibling seeds, and stay so when the task's default expert changes."""
    try:
        return run_expert(bc_provenance(task))
    except ConfigError:
        return default_expert(task)


def finetune(args: argparse.Namespace, model: Path, seed: int, out: Path, settings: str,
             extra: tuple[str, ...] = ()) -> list[dict] | None:  # fmt: skip
    """``fm-il finetune`` to ``--env-steps`` (continuing an interrupted run); returns its learning curve, or
    None when ``--deadline`` stopped it first."""
    done = out / CURVE
    if done.exists() and json.loads(done.read_text())[-1]["env_steps"] >= args.env_steps:
        return json.loads(done.read_text())
    resume = can_resume(out)
    if is_residual(settings):
        budget = [f"--td3.total_env_steps={args.env_steps}", f"--eval_seed={PERIODIC_EVAL_SEED}",
                  f"--eval_episodes={args.periodic_episodes}"]  # fmt: skip
    else:
        budget = [f"--ppo.total_env_steps={args.env_steps}", f"--eval_seed={seed + 1000}"]
    cmd = [console_script("fm-il"), "finetune", f"--policy.path={model}", f"--env.task={args.task}",
           f"--output_dir={out}", f"--seed={seed}", *budget, f"--eval_freq={args.eval_freq}", "--policy.device=cpu",
           f"--resume={str(resume).lower()}", *command_flags(settings), *extra]  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    if not run_until(cmd, out.parent / f"{out.name}.log", ENV, args.deadline):
        return None
    return json.loads(done.read_text())


def trained_split(model: Path) -> str:
    """The split a fine-tuned checkpoint trained on, from the config it saved (before session 40 a run with
    any --env.* flag trained on the held-out objects: ``fm_il_apps.rl.finetune.FinetuneConfig``)."""
    return json.loads((model / "finetune_config.json").read_text())["env"]["split"]


def residual_dir(task: str, run: dict) -> Path:
    """A residual row's run folder (rows before session 41 do not say: the default ``--output-dir``'s)."""
    return Path(run.get("run_dir") or f"outputs/bench_finetune/{task}/{run['settings']}_seed{run['seed']}")


DEFAULT_ENV_STEPS = 100_000  # the fine-tuning budget per seed unless --env-steps says otherwise


def run_key(run: dict) -> tuple[int, str, str, int]:
    """A fine-tuning run's identity: (seed, settings, expert of its BC starting point's demos, env steps), so
    that a longer run of the same settings and seed is a row of its own beside the 100k one."""
    return run["seed"], run["settings"], run_expert(run), run.get("env_steps", DEFAULT_ENV_STEPS)


def budget_suffix(env_steps: int) -> str:
    """A run folder's suffix for a budget other than the default (``_300k``): the rows keep their own folders."""
    return "" if env_steps == DEFAULT_ENV_STEPS else f"_{env_steps // 1000}k"


def plot(task: str, runs: list[dict], path: Path) -> matplotlib.figure.Figure:
    """Per run: periodic held-out success (residual rows also the training objects, dotted), the training
    episodes' success and their return (the learning signal: PPO's dense reward, residual TD3's own reward),
    against env steps."""
    fig, (ax_s, ax_t, ax_r) = plt.subplots(1, 3, figsize=(15, 3.8))
    for run in runs:
        curve = run["curve"]
        steps = [p["env_steps"] for p in curve]
        demos = run_expert(run)
        label = f"{run['settings']}, seed {run['seed']}" + (
            "" if demos == "scripted" else f", {demos} expert's demos"
        )
        line = ax_s.plot(steps, [p["eval"]["pc_success"] for p in curve], marker="o", label=label)[0]
        if "eval_train" in curve[0]:  # residual rows: the training objects, which choose the result
            ax_s.plot(steps, [p["eval_train"]["pc_success"] for p in curve], ls=":", color=line.get_color())
        if replaced := let_go(curve):  # the actors a rollback replaced, held-out
            ax_s.scatter([p["env_steps"] for p in replaced], [p["eval_rolled_back"]["pc_success"] for p in replaced],
                         marker="x", color=line.get_color())  # fmt: skip
        trained = [p for p in curve if p["train_return_mean"] is not None]
        ax_t.plot([p["env_steps"] for p in trained], [100 * p["train_success"] for p in trained], marker=".")
        ax_r.plot([p["env_steps"] for p in trained], [p["train_return_mean"] for p in trained], marker=".")
    ax_s.set(xlabel="env steps", ylabel="success (%)", title=f"{task}: periodic evaluation")
    ax_t.set(xlabel="env steps", ylabel="success (%)", title="training episodes (last 20): success")
    ax_r.set(xlabel="env steps", ylabel="return", title="training episodes (last 20): return")
    for ax in (ax_s, ax_t, ax_r):
        ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda x, _: f"{x / 1000:.0f}k"))
    # the legend below the panels, two runs per line (inside the first panel it hid the curves it names)
    handles, labels = ax_s.get_legend_handles_labels()
    below = 0.35 + 0.17 * -(-len(labels) // 2)  # inches: the caption, then the legend's lines
    height = 3.8 + below
    fig.set_size_inches(15, height)
    fig.legend(handles, labels, loc="lower center", bbox_to_anchor=(0.5, 0.3 / height), ncol=2, fontsize=7,
               frameon=False)  # fmt: skip
    fig.text(0.01, 0.01, "dotted: the same policy on training objects (residual rows; they choose the result); "
             "x: an actor a rollback replaced (held-out); the line there is the policy after the rollback",
             fontsize=7)  # fmt: skip
    fig.tight_layout(rect=(0, below / height, 1, 1))
    fig.savefig(path, dpi=120)
    return fig


def td3_config(flags: tuple[str, ...], **overrides) -> ResidualTD3Config:
    """The ``ResidualTD3Config`` a setting's ``--td3.*`` flags give ``fm-il finetune`` (parsed by draccus, as
    there), with ``overrides``."""
    import dataclasses

    import draccus

    from fm_il_apps.rl.residual_td3 import ResidualTD3Config

    args = ["--" + f.removeprefix("--td3.") for f in flags if f.startswith("--td3.")]
    return dataclasses.replace(draccus.parse(ResidualTD3Config, args=args), **overrides)


def loop_speeds(task: str, model: Path, num_envs: int, td3_flags: tuple[str, ...] = (), steps: int = 300,
                repeats: int = 3) -> dict[str, float]:  # fmt: skip
    """Env steps/s of the training vector env alone (random actions) and with the policy in the loop (the
    frozen base + the residual actor choosing every action, as fine-tuning collects), the envs in one vector
    env and in ``ResidualTD3Config.env_groups`` groups stepped in turn (what training uses), without updates
    and with the updates of the setting ``td3_flags`` at its rate (training's speed); and what each piece
    costs alone, in core-milliseconds per env step (the env, the frozen base's forward pass, the updates), and
    the most env steps/s those costs allow on this machine's cores if nothing waited. Medians of ``repeats``,
    measured back to back in this process."""
    import dataclasses
    import os
    import statistics
    import time

    import numpy as np
    import torch
    from lerobot.configs.policies import PreTrainedConfig

    from fm_il.envs.lerobot_env import FrameMiningEnvConfig
    from fm_il.tasks import task_spec
    from fm_il_apps.rl.finetune import (
        env_critic_state,
        load_residual_policy,
        observation_batcher,
        residual_learner,
    )
    from fm_il_apps.rl.loop import collection_threads, intra_op_threads
    from fm_il_apps.rl.ppo import make_env_groups
    from fm_il_apps.rl.residual_td3 import FrozenBase, Replay, Segment

    gym_id, kwargs = task_spec(task).gym_id, {"split": "train", "render_mode": None}
    (envs,) = make_env_groups(gym_id, kwargs, num_envs, 1, end_on_success=True)
    envs.reset(seed=0)
    rng, alone = np.random.default_rng(0), []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            envs.step(rng.uniform(-1, 1, size=envs.action_space.shape))
        alone.append(steps * num_envs / (time.perf_counter() - t0))
    cfg = PreTrainedConfig.from_pretrained(model)
    cfg.pretrained_path = model
    td3 = td3_config(td3_flags, num_envs=num_envs)
    policy, pre, post = load_residual_policy(cfg, model, td3, torch.device("cpu"))
    algo = residual_learner(policy, task, td3, 0)
    env_cfg = FrameMiningEnvConfig(task=task)
    critic_state = env_critic_state(env_cfg, td3)
    batcher = observation_batcher(env_cfg, pre)
    replay = Replay(steps * num_envs * repeats * 3, algo.obs_dim + algo.critics.state_dim, policy.action_dim)
    speeds = {}
    runs = (("one_group", [envs], False), ("groups", None, False), ("training", None, True))
    for name, groups, updates in runs:
        groups = groups or make_env_groups(gym_id, kwargs, num_envs, td3.groups, end_on_success=True)
        # no updates: a replay they never start on; with them: from the first step, at the setting's rate
        algo.cfg = dataclasses.replace(td3, learning_starts=1 if updates else 10**12)
        segment = Segment(groups, FrozenBase(policy, batcher, num_envs, critic_state, td3.critic_layout), algo,
                          replay, None, lambda a: post(a).numpy(), [])  # fmt: skip
        in_loop = []
        for r in range(repeats):
            t0 = time.perf_counter()
            segment.run(steps, seed=r)
            in_loop.append(steps * num_envs / (time.perf_counter() - t0))
        speeds[name] = statistics.median(in_loop)
        for g in groups:
            g.close()
    # Each piece alone, nothing else running, with the threads training gives it.
    rows = num_envs // td3.groups  # the frozen base reads one group's observations per call
    (probe,) = make_env_groups(gym_id, kwargs, rows, 1, end_on_success=True)
    obs = {k: torch.as_tensor(np.asarray(v)) for k, v in probe.reset(seed=0)[0].items()}
    probe.close()
    base = FrozenBase(policy, batcher, rows, critic_state, td3.critic_layout)
    algo.cfg = dataclasses.replace(td3, critic_warmup_updates=0)  # the actor's updates count too
    batch = replay.sample(td3.batch_size, algo.generator)
    base_ms, update_ms = [], []
    with intra_op_threads(collection_threads(num_envs)):
        for _ in range(repeats):
            t0 = time.perf_counter()
            for _ in range(20):
                base.observe(obs)
            base_ms.append((time.perf_counter() - t0) * 1000 / (20 * rows))
            t0 = time.perf_counter()
            for _ in range(10 * td3.policy_delay):  # whole cycles of critic and actor updates
                algo.update(batch)
            update_ms.append((time.perf_counter() - t0) * 1000 / (10 * td3.policy_delay))
    env_ms = 1000 * num_envs / statistics.median(alone)  # each env process on a core of its own
    base_ms, update_ms = statistics.median(base_ms), statistics.median(update_ms)
    cores = min(os.cpu_count() or 1, num_envs + 1)  # the envs and this process: at most that many busy
    return {
        "env_only_steps_per_s": statistics.median(alone),
        "policy_in_loop_one_group_steps_per_s": speeds["one_group"],
        "policy_in_loop_steps_per_s": speeds["groups"],
        "policy_in_loop_training_steps_per_s": speeds["training"],
        "env_groups": td3.groups,
        "updates_per_env_step": td3.updates_per_env_step,
        "td3_flags": list(td3_flags),
        "env_core_ms_per_step": env_ms,
        "frozen_base_core_ms_per_step": base_ms,
        "update_core_ms": update_ms,
        "cores_used": cores,
        # cores / (core-ms of one env step): the ceiling if every core were busy all the time
        "cpu_bound_collection_steps_per_s": min(statistics.median(alone), 1000 * cores / (env_ms + base_ms)),
        "cpu_bound_training_steps_per_s": min(
            statistics.median(alone), 1000 * cores / (env_ms + base_ms + td3.updates_per_env_step * update_ms)
        ),
    }


def residual_run(args: argparse.Namespace, seed: int, settings: str = RESIDUAL) -> dict:
    """One residual TD3 row: fine-tune the shipped policy (resumable at ``--deadline``), then evaluate the BC
    policy and the run's ``best/`` on the same fresh held-out episodes."""
    import statistics

    from fm_il_apps.rl.finetune import BEST, run_summary

    model, prov = shipped_bc_policy(args.task), bc_provenance(args.task)
    out = args.output_dir / f"{settings}_seed{seed}{budget_suffix(args.env_steps)}"
    # the demos the shipped policy learned from, replayed as residuals (made again where outputs/ lacks them,
    # finished where a generation was stopped: also on resume, so a run never goes on with part of them)
    demos = bc_dataset(args.task, run_expert(prov), ROWS[RECIPE].demos)
    complete_demos(args.task, demos, ROWS[RECIPE].demos, expert=run_expert(prov))
    curve = finetune(args, model, seed, out, settings, (f"--td3.demos={demos}",))
    if curve is None:
        raise SystemExit(f"stopped at the deadline; rerun the same command to resume {out}")
    eargs = argparse.Namespace(
        task=args.task, eval_episodes=args.eval_episodes, eval_batch_size=args.eval_batch_size
    )
    bc = evaluate(model, out / "eval_bc", eargs, seed, eval_seed=FINAL_EVAL_SEED)
    final = evaluate(out / BEST, out / "eval_final", eargs, seed, eval_seed=FINAL_EVAL_SEED)
    speeds = [p["update"]["env_steps_per_s"] for p in curve[1:]]
    summary = run_summary(out)
    num_envs = summary["td3"]["num_envs"]
    return {"seed": seed, "settings": settings, "settings_flags": list(SETTINGS[settings]), "expert": run_expert(prov),
            "variant": prov["variant"], "policy": prov["policy"], "frames": prov["frames"],
            "env_steps": curve[-1]["env_steps"], "bc_checkpoint": str(model), "bc_run_dir": prov.get("run_dir"),
            "bc_success_rate": bc["success_rate"], "start": bc, "final": final,
            "chosen_env_steps": summary["best"]["env_steps"], "demos": summary["demos"],
            "curve": curve, "finetune_wall_s": curve[-1]["wall_s"], "num_envs": num_envs,
            "env_steps_per_s_median": statistics.median(speeds) if speeds else None,
            # rows without it ran while the target critics stayed frozen during the critic-only warm-up
            "warmup_targets_follow": True, **({"shared_cpu": args.shared_cpu} if args.shared_cpu else {}),
            "trained_on": trained_split(out / BEST), "run_dir": str(out),
            **loop_speeds(args.task, model, num_envs, command_flags(settings)), "cpu": cpu_model(), "cpu_features": cpu_features()}  # fmt: skip


def speeds_main(tasks: list[str], settings: str, num_envs: int = 2) -> None:
    """``--speeds``: every task's env alone and with its shipped policy in the loop (updates: ``settings``'),
    one run, one JSON."""
    rows = []
    for task in tasks:
        row = {"task": task, "num_envs": num_envs, "settings": settings,
               **loop_speeds(task, shipped_bc_policy(task), num_envs, command_flags(settings))}  # fmt: skip
        row["in_loop_over_env"] = row["policy_in_loop_steps_per_s"] / row["env_only_steps_per_s"]
        rows.append(row)
        print(json.dumps(row))
    write_result("finetune_speeds", {"rows": rows, "cpu": cpu_model(), "cpu_features": cpu_features()})


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default=None, choices=sorted(TASKS))
    p.add_argument("--speeds", action="store_true",
                   help="only measure env steps/s alone and with the shipped policy in the loop (--task, or every task)")  # fmt: skip
    p.add_argument("--variant", default="fm_ma", choices=sorted(VARIANTS))
    p.add_argument("--seeds", nargs="+", type=int, default=[1000, 1001])
    p.add_argument("--settings", nargs="+", default=[RESIDUAL], choices=sorted(SETTINGS))
    p.add_argument("--expert", default=None, choices=EXPERT_KINDS,
                   help="whose demos the BC starting points were trained on (default: the shipped policy's)")  # fmt: skip
    p.add_argument("--env-steps", type=int, default=DEFAULT_ENV_STEPS, help="the fine-tuning budget per seed")
    p.add_argument("--eval-freq", type=int, default=20_000)
    p.add_argument("--periodic-episodes", type=int, default=20,
                   help="residual rows: episodes per split of every periodic evaluation")  # fmt: skip
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--eval-batch-size", type=int, default=5)
    p.add_argument("--output-dir", type=Path, default=None, help="default outputs/bench_finetune/<task>")
    p.add_argument("--force", action="store_true")
    p.add_argument("--replot", action="store_true",
                   help="only redraw finetune_<task>.png from the rows in its JSON (after the plot changes)")  # fmt: skip
    p.add_argument("--shared-cpu", default=None, metavar="WHAT",
                   help="what else ran on the CPU meanwhile (stored in the row; its times are then not comparable)")  # fmt: skip
    p.add_argument(
        "--deadline",
        default=None,
        help="UTC HH:MM or ISO time: stop training (BC or fine-tuning) then (the same command resumes)",
    )
    args = p.parse_args()
    if args.speeds:
        if len(args.settings) != 1 or not is_residual(args.settings[0]):
            p.error("--speeds measures one residual setting's updates: pass one --settings residual_td3...")
        return speeds_main([args.task] if args.task else sorted(TASKS), args.settings[0])
    if args.task is None:
        p.error("--task is required (except with --speeds)")
    if args.replot:
        plot(args.task, saved_runs(args.task), RESULTS / f"finetune_{args.task}.png")
        return
    args.deadline = None if args.deadline is None else parse_deadline(args.deadline, dt.datetime.now(dt.UTC))
    args.output_dir = args.output_dir or Path(f"outputs/bench_finetune/{args.task}")
    args.expert = args.expert or study_expert(args.task)
    runs = saved_runs(args.task)
    for settings in args.settings:
        for seed in args.seeds:
            key = (seed, settings, args.expert, args.env_steps)
            done = any(run_key(r) == key for r in runs)
            if done and not args.force:
                continue
            if is_residual(settings):
                runs = save_run(args.task, key, residual_run(args, seed, settings))
                continue
            if (start := bc_checkpoint(args, seed)) is None:
                print(f"stopped at the deadline; rerun the same command to go on with seed {seed}'s BC run")
                return
            model, bc = start
            out = args.output_dir / (f"{args.variant}_{settings}_seed{seed}{expert_suffix(args.expert)}"
                                     f"{budget_suffix(args.env_steps)}")  # fmt: skip
            curve = finetune(args, model, seed, out, settings)
            if curve is None:
                print(f"stopped at the deadline; rerun the same command to resume {out}")
                return
            ckpts = sorted(d for d in (out / CHECKPOINTS).iterdir() if d.name != "last")
            eargs = argparse.Namespace(
                task=args.task, eval_episodes=args.eval_episodes, eval_batch_size=args.eval_batch_size
            )
            before = evaluate(ckpts[0] / PRETRAINED, out / "eval_start", eargs, seed)
            after = evaluate(ckpts[-1] / PRETRAINED, out / "eval_final", eargs, seed)
            runs = save_run(args.task, key, {"seed": seed, "settings": settings, "settings_flags": list(SETTINGS[settings]),
                         "expert": args.expert,
                         "variant": args.variant, "policy": VARIANTS[args.variant][0],
                         "frames": variant_frames(args.variant, args.task), "env_steps": curve[-1]["env_steps"],
                         **starting_point(model, bc),
                         "start": before, "final": after, "curve": curve,
                         "finetune_wall_s": curve[-1]["wall_s"], "trained_on": trained_split(ckpts[-1] / PRETRAINED),
                         "cpu": cpu_model()})  # fmt: skip


def saved_runs(task: str) -> list[dict]:
    """The rows of ``finetune_<task>.json`` as it is on disk now (none before the first run)."""
    path = RESULTS / f"finetune_{task}.json"
    return json.loads(path.read_text())["runs"] if path.exists() else []


def save_run(task: str, key: tuple, run: dict) -> list[dict]:
    """``run`` into ``finetune_<task>.json`` in place of the row of the same ``key``, read again from disk (a run
    takes an hour: what was written to the file meanwhile stays), and its curves replotted; all the rows."""
    name = f"finetune_{task}"
    runs = sorted(
        [r for r in saved_runs(task) if run_key(r) != key] + [run],
        key=lambda r: (run_expert(r), r["settings"], r["seed"]),
    )
    write_result(name, {"task": task, "recipe": RECIPE, "eval_split": "test", "runs": runs})
    plot(task, runs, RESULTS / f"{name}.png")
    return runs


if __name__ == "__main__":
    main()
