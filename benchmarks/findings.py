"""Do the paper's findings hold on our ports? Each finding of the paper as a row: our numbers (from the BC
tables, ``benchmarks.bench_ablations`` and the FM-MA weight plots), the paper's, and a verdict.

    .venv/bin/python -m benchmarks.findings

Reads benchmarks/results/ (nothing is trained or evaluated here) and writes benchmarks/results/findings.json,
which ``benchmarks.report`` renders into the README. A comparison's success rates are means over seeds (each
50 held-out episodes) on the task's default expert's demos; a difference counts when it exceeds twice its
standard error, the larger of the seeds' spread (``sqrt(s1^2/k1 + s2^2/k2)``) and the episodes' binomial
error (pooled), so neither three lucky seeds nor one seed's episodes decide alone. A claim that A beats B
holds on a task when A - B > 2 SE; a claim that A is on par with B (or better) holds unless A - B < -2 SE;
a finding holds when it holds on every task it is shown on, partly when on some, and rows without runs say
which command measures them.
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Callable
from dataclasses import dataclass

from benchmarks import common
from benchmarks.bench_ablations import ABLATIONS
from benchmarks.bench_recipe import bc_results, is_recipe_run
from benchmarks.common import RESULTS, run_expert, write_result
from fm_il.experts import default_expert
from fm_il.tasks import task_spec

PAPER = json.loads((RESULTS.parent / "paper_results.json").read_text())
SINGLE_ARM, DUAL_ARM = ("OpenCabinetDoor-v0", "OpenCabinetDrawer-v0"), ("PushChair-v0", "MoveBucket-v0")
MOBILE = SINGLE_ARM + DUAL_ARM


@dataclass(frozen=True)
class Arm:
    """One side of a comparison: the success rates of its runs (one per seed, each over ``n`` episodes)."""

    label: str
    rates: tuple[float, ...]
    n: int

    @property
    def mean(self) -> float:
        return statistics.fmean(self.rates)


def standard_error(a: Arm, b: Arm) -> float:
    """The larger of the seeds' spread and the pooled binomial error of the difference of means."""
    p = (a.mean * len(a.rates) * a.n + b.mean * len(b.rates) * b.n) / (
        len(a.rates) * a.n + len(b.rates) * b.n
    )
    binomial = math.sqrt(max(p * (1 - p), 1e-12) * (1 / (len(a.rates) * a.n) + 1 / (len(b.rates) * b.n)))
    if min(len(a.rates), len(b.rates)) < 2:
        return binomial
    seeds = math.sqrt(
        statistics.variance(a.rates) / len(a.rates) + statistics.variance(b.rates) / len(b.rates)
    )
    return max(seeds, binomial)


def verdict(a: Arm, b: Arm, claim: str) -> str:
    """``claim`` "beats": A - B > 2 SE; "on_par": not A - B < -2 SE. Returns holds / not shown / opposite."""
    diff, se = a.mean - b.mean, standard_error(a, b)
    if claim == "beats":
        return "holds" if diff > 2 * se else ("opposite" if diff < -2 * se else "not shown")
    return "opposite" if diff < -2 * se else "holds"


# ---- where the runs come from ------------------------------------------------------------------------------
def bc_arm(task: str, variant: str) -> Arm | None:
    """The BC table's runs of ``variant`` on the task's default expert's demos, or None without any."""
    path = bc_results(task)
    if not path.exists():
        return None
    expert = default_expert(task)
    runs = [r for r in json.loads(path.read_text())["runs"]
            if r["variant"] == variant and is_recipe_run(task, r, expert) and "success_rate" in r]  # fmt: skip
    return _arm(variant, runs)


def ablation_arm(name: str, task: str, variant: str, plain: bool = False) -> Arm | None:
    """``bench_ablations``' runs (``plain``: an evaluation-only ablation's checkpoints evaluated as trained)."""
    path = common.RESULTS / "ablations.json"
    if not path.exists():
        return None
    expert = default_expert(task)
    runs = [r for r in json.loads(path.read_text())["runs"]
            if (r["ablation"], r["task"], r["variant"], run_expert(r)) == (name, task, variant, expert)]  # fmt: skip
    label = f"{variant} as trained" if plain else f"{variant}, {name.replace('_', ' ')}"
    return _arm(label, [r["plain"] for r in runs] if plain else runs)


def _arm(label: str, runs: list[dict]) -> Arm | None:
    if not runs:
        return None
    return Arm(label, tuple(r["success_rate"] for r in runs), min(r["n_episodes"] for r in runs))


def best_single_frame(task: str) -> Arm | None:
    """The best of the single frames FM-MA mixes (base and hands), by mean on the same runs (which favours it)."""
    frames = [f for f in task_spec(task).frames if f == "base" or f.startswith("ee")]
    arms = [a for f in frames if (a := bc_arm(task, f)) is not None]
    return max(arms, key=lambda a: a.mean) if arms else None


def best_hand(task: str) -> Arm | None:
    arms = [a for f in task_spec(task).frames if f.startswith("ee") and (a := bc_arm(task, f)) is not None]
    return max(arms, key=lambda a: a.mean) if arms else None


# ---- the findings ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Comparison:
    task: str
    a: Arm | None
    b: Arm | None
    claim: str  # "beats" or "on_par"
    paper: str  # the paper's numbers for it, quoted ("-" where the notes give none)


@dataclass(frozen=True)
class Finding:
    claim: str
    comparisons: Callable[[], list[Comparison | dict]]  # Comparisons, or records made already
    measure: str  # the command that measures its missing runs
    note: str = ""


def _paper(section: str, task: str, a: str, b: str) -> str:
    row = PAPER[section].get(task, {})
    return f"{row[a]} vs {row[b]}" if a in row and b in row else "-"


def _ee_vs_base() -> list[Comparison]:
    return [Comparison(t, bc_arm(t, "ee"), bc_arm(t, "base"), "beats", _paper("bc", t, "ee", "base"))
            for t in SINGLE_ARM]  # fmt: skip


def _fm_ma_vs_hand() -> list[Comparison]:
    return [Comparison(t, bc_arm(t, "fm_ma"), best_hand(t), "beats", _paper("bc", t, "fm_ma", "ee"))
            for t in DUAL_ARM]  # fmt: skip


def _fm_ma_vs_best_single(tasks: tuple[str, ...], claim: str) -> Callable[[], list[Comparison]]:
    def comparisons() -> list[Comparison]:
        out = []
        for t in tasks:
            row = PAPER["bc"].get(t, {})
            best = max(("base", "ee"), key=lambda k: float(row[k].split()[0])) if row else None
            out.append(Comparison(t, bc_arm(t, "fm_ma"), best_single_frame(t), claim,
                                  _paper("bc", t, "fm_ma", best) if best else "-"))  # fmt: skip
        return out

    return comparisons


def _target_helps() -> list[Comparison]:
    return [Comparison(t, bc_arm(t, "fm_ma_target"), bc_arm(t, "fm_ma"), "beats",
                       _paper("rl", t, "fm_ma_target", "fm_ma") + " (RL)") for t in ("PushChair-v0", "PickObject-v0")]  # fmt: skip


def _robot_points() -> list[Comparison]:
    out = []
    for task, variants in ABLATIONS["no_robot_points"].runs.items():
        base, hand = variants
        # the hand: without robot points on par with (not worse than) with them; the base: hurt by it
        out.append(
            Comparison(task, ablation_arm("no_robot_points", task, hand), bc_arm(task, hand), "on_par", "-")
        )
        out.append(
            Comparison(task, bc_arm(task, base), ablation_arm("no_robot_points", task, base), "beats", "-")
        )
    return out


def _ablation_on_par(name: str) -> Callable[[], list[Comparison]]:
    """An ablation that the paper finds changes little: our ablated runs on par with the BC table's."""

    def comparisons() -> list[Comparison]:
        return [Comparison(t, ablation_arm(name, t, v), bc_arm(t, v), "on_par", "-")
                for t, variants in ABLATIONS[name].runs.items() for v in variants]  # fmt: skip

    return comparisons


def _sparse_conv_trend() -> list[Comparison]:
    t = "OpenCabinetDrawer-v0"
    return [
        Comparison(
            t, ablation_arm("sparse_conv", t, "ee"), ablation_arm("sparse_conv", t, "base"), "beats", "-"
        )
    ]


def _argmax_mixing() -> list[Comparison]:
    out = []
    for t in ABLATIONS["argmax_mixing"].runs:
        paper = PAPER["rl"].get(t, {}).get("fm_ma"), PAPER["rl_fm_ma_argmax_mixing"].get(t)
        quoted = f"{paper[0]} vs {paper[1]} (RL)" if None not in paper else "-"
        out.append(Comparison(t, ablation_arm("argmax_mixing", t, "fm_ma", plain=True),
                              ablation_arm("argmax_mixing", t, "fm_ma"), "beats", quoted))  # fmt: skip
    return out


def weights_record(task: str) -> dict:
    """FM-MA's mixing weights along one held-out episode (``benchmarks.plot_fm_weights``): the mean weight of
    each frame while approaching (the steps before the episode's first stage) and while manipulating (from
    it on), averaged over the action's dimensions. Holds when the base frame outweighs every hand while
    approaching and a hand outweighs the base while manipulating."""
    import numpy as np

    path = common.RESULTS / f"fm_ma_weights_{task}.json"
    record = {"task": task, "claim": "weights", "paper": "-"}
    if not path.exists() or "stages" not in (w := json.loads(path.read_text())):
        return record | {"verdict": "not measured"}
    weights, frames = np.asarray(w["weights"]), w["frames"]
    first = min((s for s in w["stages"].values() if s is not None), default=None)
    if first is None or not 0 < first < len(weights):
        return record | {
            "verdict": "not measured",
            "text": "the episode reached no stage after its first step",
        }
    phases = {"approaching": weights[:first].mean((0, 2)), "manipulating": weights[first:].mean((0, 2))}
    base, hands = frames.index("base"), [i for i, f in enumerate(frames) if f.startswith("ee")]
    approach = all(phases["approaching"][base] > phases["approaching"][h] for h in hands)
    manipulate = any(phases["manipulating"][h] > phases["manipulating"][base] for h in hands)
    text = "; ".join(f"{name}: " + ", ".join(f"{f} {m[i]:.2f}" for i, f in enumerate(frames))
                     for name, m in phases.items())  # fmt: skip
    verdict = "holds" if approach and manipulate else ("partly" if approach or manipulate else "opposite")
    return record | {"verdict": verdict, "text": f"{text} (seed {w['seed']}, {w['n_steps']} steps)",
                     "phases": {k: dict(zip(frames, map(float, v), strict=True)) for k, v in phases.items()}}  # fmt: skip


FINDINGS: dict[str, Finding] = {
    "ee_beats_base": Finding("end effector >> robot base on single-arm mobile tasks", _ee_vs_base,
                             "python -m benchmarks.bench_task_bc --task <task>"),
    "one_hand_not_enough": Finding("a single hand frame is not enough on dual-arm tasks (FM-MA beats the better hand)",
                                   _fm_ma_vs_hand, "python -m benchmarks.bench_task_bc --task <task>"),
    "fm_on_par_single_arm": Finding("FM-MA on par with the best single frame on single-arm tasks",
                                    _fm_ma_vs_best_single(SINGLE_ARM, "on_par"),
                                    "python -m benchmarks.bench_task_bc --task <task>",
                                    "the best single frame is chosen on the same runs"),
    "fm_beats_single_dual_arm": Finding("FM-MA far better than the best single frame on dual-arm tasks",
                                        _fm_ma_vs_best_single(DUAL_ARM, "beats"),
                                        "python -m benchmarks.bench_task_bc --task <task>",
                                        "the best single frame is chosen on the same runs"),
    "target_helps": Finding("adding the target frame helps FM-MA", _target_helps,
                            "python -m benchmarks.bench_task_bc --task <task> --variants fm_ma_target",
                            "the paper's numbers are RL; ours BC"),
    "robot_points": Finding("removing robot points leaves the end-effector frame unchanged and hurts the base frame",
                            _robot_points, "python -m benchmarks.bench_ablations --ablations no_robot_points",
                            "per task two rows: the hand without vs with robot points (on par), the base with vs "
                            "without (beats)"),
    "camera_on_base": Finding("FM-MA with the camera rig on the base instead of the head: on par",
                              _ablation_on_par("camera_on_base"),
                              "python -m benchmarks.bench_ablations --ablations camera_on_base",
                              "the notes quote no number for it"),
    "learned_se3": Finding("a learned SE(3) in front of PointNet barely helps (on par)", _ablation_on_par("learned_se3"),
                           "python -m benchmarks.bench_ablations --ablations learned_se3"),
    "argmax_mixing": Finding("arg-max mixing (MW) is far worse than softmax mixing", _argmax_mixing,
                             "python -m benchmarks.bench_ablations --ablations argmax_mixing",
                             "paired: the same checkpoints evaluated both ways"),
    "sparse_conv": Finding("the trend holds with the sparse-convolution backbone (end effector beats base)",
                           _sparse_conv_trend, "python -m benchmarks.bench_ablations --ablations sparse_conv",
                           "one seed per row"),
    "weights": Finding("FM-MA's weights: the base frame while approaching, the hands while manipulating",
                       lambda: [weights_record(t) for t in MOBILE],
                       "python -m benchmarks.plot_fm_weights --task <task> --policy-path <its FM-MA>",
                       "the shipped policy of each task, one held-out episode; weights averaged over the action"),
}  # fmt: skip


def comparison_record(c: Comparison) -> dict:
    record = {"task": c.task, "claim": c.claim, "paper": c.paper}
    for side, arm in (("a", c.a), ("b", c.b)):
        record[side] = None if arm is None else {"label": arm.label, "rates": list(arm.rates), "n": arm.n,
                                                 "mean": arm.mean}  # fmt: skip
    if c.a is None or c.b is None:
        return record | {"verdict": "not measured"}
    return record | {
        "diff": c.a.mean - c.b.mean,
        "se": standard_error(c.a, c.b),
        "verdict": verdict(c.a, c.b, c.claim),
    }


def overall(records: list[dict]) -> str:
    measured = [r["verdict"] for r in records if r["verdict"] != "not measured"]
    if not measured:
        return "not measured yet"
    held, opposite = sum(v == "holds" for v in measured), sum(v == "opposite" for v in measured)
    if held == len(measured):
        out = "holds"
    elif held or "partly" in measured:
        out = "partly"
    else:
        out = "does not hold" if opposite else "not shown (within the noise)"
    return out + (" (some rows not measured yet)" if len(measured) < len(records) else "")


def findings() -> dict:
    rows = {}
    for name, f in FINDINGS.items():
        records = [c if isinstance(c, dict) else comparison_record(c) for c in f.comparisons()]
        rows[name] = {"claim": f.claim, "verdict": overall(records), "comparisons": records, "measure": f.measure,
                      "note": f.note}  # fmt: skip
    return rows


def main() -> None:
    write_result("findings", {"command": "python -m benchmarks.findings", "findings": findings()})


if __name__ == "__main__":
    main()
