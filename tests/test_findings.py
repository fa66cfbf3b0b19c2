"""The findings table's statistics and verdicts, on made-up arms and on the committed BC tables."""

import json
import statistics

import pytest

from benchmarks import common, findings
from benchmarks.findings import Arm, bc_arm, overall, standard_error, verdict, weights_record


def test_a_difference_counts_beyond_twice_its_standard_error():
    a, b = Arm("a", (0.8, 0.82, 0.78), 50), Arm("b", (0.5, 0.52, 0.48), 50)
    se = standard_error(a, b)
    assert se == pytest.approx(max(0.02 * (2 / 3) ** 0.5,
                                   (0.65 * 0.35 * (1 / 150 + 1 / 150)) ** 0.5))  # fmt: skip
    assert verdict(a, b, "beats") == "holds" and verdict(b, a, "beats") == "opposite"
    assert verdict(b, a, "on_par") == "opposite" and verdict(a, b, "on_par") == "holds"
    close = Arm("c", (0.79, 0.83, 0.8), 50)
    assert verdict(close, a, "beats") == "not shown" and verdict(close, a, "on_par") == "holds"
    # three seeds that agree by chance do not make the episodes' noise go away
    lucky = Arm("l", (0.6, 0.6, 0.6), 50), Arm("m", (0.5, 0.5, 0.5), 50)
    assert standard_error(*lucky) == pytest.approx((0.55 * 0.45 * (2 / 150)) ** 0.5)
    one_seed = Arm("s", (0.9,), 50), Arm("t", (0.6,), 50)
    assert standard_error(*one_seed) == pytest.approx((0.75 * 0.25 * (2 / 50)) ** 0.5)


def test_a_finding_holds_where_every_task_holds():
    rows = lambda *vs: [{"verdict": v} for v in vs]  # noqa: E731
    assert overall(rows("holds", "holds")) == "holds"
    assert overall(rows("holds", "not shown")) == "partly"
    assert overall(rows("opposite", "not shown")) == "does not hold"
    assert overall(rows("not shown")) == "not shown (within the noise)"
    assert overall(rows("holds", "not measured")) == "holds (some rows not measured yet)"
    assert overall(rows("not measured")) == "not measured yet"


def test_the_bc_rows_are_the_tables_runs():
    path = common.RESULTS / "bc_OpenCabinetDoor-v0.json"
    runs = [r for r in json.loads(path.read_text())["runs"] if r["variant"] == "ee"]
    arm = bc_arm("OpenCabinetDoor-v0", "ee")
    assert sorted(arm.rates) == sorted(r["success_rate"] for r in runs) and len(arm.rates) == 3
    assert arm.mean == pytest.approx(statistics.fmean(r["success_rate"] for r in runs))
    record = next(
        c for c in findings.findings()["ee_beats_base"]["comparisons"] if c["task"] == "OpenCabinetDoor-v0"
    )
    assert record["a"]["rates"] == list(arm.rates) and record["b"]["label"] == "base"


def test_the_weights_verdict_reads_the_phases(tmp_path, monkeypatch):
    monkeypatch.setattr(common, "RESULTS", tmp_path)
    base_first = [[[0.6] * 2, [0.4] * 2]] * 3 + [[[0.3] * 2, [0.7] * 2]] * 5  # 3 steps approaching, then 5
    record = {"frames": ["base", "ee"], "weights": base_first, "stages": {"reach": 3, "grasp": None},
              "seed": 1, "n_steps": 8}  # fmt: skip
    (tmp_path / "fm_ma_weights_OpenCabinetDrawer-v0.json").write_text(json.dumps(record))
    out = weights_record("OpenCabinetDrawer-v0")
    assert out["verdict"] == "holds" and out["phases"]["approaching"]["base"] == pytest.approx(0.6)
    hands_first = record | {"weights": [[[0.3] * 2, [0.7] * 2]] * 8}
    (tmp_path / "fm_ma_weights_OpenCabinetDrawer-v0.json").write_text(json.dumps(hands_first))
    assert weights_record("OpenCabinetDrawer-v0")["verdict"] == "partly"  # hands throughout
    assert weights_record("PushChair-v0")["verdict"] == "not measured"
