"""The recipe study's rows: PickObject's BC table on each expert's demos is the recipe row for that expert."""

import dataclasses
from pathlib import Path

import pytest

from benchmarks.bench_recipe import RECIPE, ROWS, bc_dataset, recipe_row
from benchmarks.common import task_dataset_root
from fm_il.experts import EXPERT_KINDS


@pytest.mark.parametrize("expert", EXPERT_KINDS)
def test_every_expert_has_a_recipe_row_that_differs_from_the_recipe_only_in_its_demos(expert):
    row = ROWS[recipe_row(expert)]
    assert row.expert == expert
    same = {"description": "", "builds_on": None, "expert": "scripted"}
    assert dataclasses.replace(row, **same) == dataclasses.replace(ROWS[RECIPE], **same)
    assert bc_dataset("PickObject-v0", expert) == Path(row.dataset)


def test_each_experts_demos_have_their_own_folder_and_other_tasks_keep_theirs():
    assert (
        ROWS[recipe_row("scripted")].dataset == "outputs/datasets/pick_object_100"
    )  # the name it always had
    assert ROWS[recipe_row("rl")].dataset == "outputs/datasets/pick_object_100_rl"
    assert bc_dataset("OpenCabinetDoor-v0", "rl") == task_dataset_root("OpenCabinetDoor-v0", 100, "rl")
    with pytest.raises(ValueError, match="'dagger' expert"):
        recipe_row("dagger")


def test_durations_are_estimated_from_the_runs_with_the_rows_budget_older_ones_at_every_core():
    import os

    from benchmarks.bench_recipe import same_budget

    row = ROWS[recipe_row("rl")]
    runs = [{"steps": row.steps, "batch_size": row.batch_size, "threads": 1},
            {"steps": row.steps, "batch_size": row.batch_size}, {"steps": 6000, "batch_size": row.batch_size}]  # fmt: skip
    assert [r["threads"] for r in same_budget(runs, row)] == [1, os.cpu_count()]
