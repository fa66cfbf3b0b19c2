"""bench_speed times what this CPU runs: the bf16 rows only where it has bf16 matmuls."""

import pytest

from benchmarks.bench_speed import CONFIGS, configs_to_run, is_bf16


def test_without_bf16_matmuls_the_default_leaves_the_bf16_rows_out():
    assert configs_to_run(None, bf16=True) == list(CONFIGS)
    without = configs_to_run(None, bf16=False)
    assert without == [name for name in CONFIGS if not name.startswith("bf16_")]
    assert "fast_fm_ma_3frames" in without and not any(is_bf16(name) for name in without)


def test_asking_for_a_bf16_row_on_a_cpu_without_bf16_names_the_problem():
    with pytest.raises(ValueError, match=r"bf16_1frame.*need bf16 matmuls"):
        configs_to_run(["fast_1frame", "bf16_1frame"], bf16=False)
    assert configs_to_run(["bf16_1frame"], bf16=True) == ["bf16_1frame"]
