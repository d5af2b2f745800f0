"""The report's headline comparison (`mobody.bench.margin`) against hand-computed values."""

import pytest

from mobody.bench.margin import is_mobody, margin_table
from mobody.bench.tables import collect


def _records(scores: dict[tuple[str, str], list[float]]) -> list[dict]:
    """Finished-cell records: (label, task) -> a score per seed 0, 1, ...; a label `algo[k=v]`
    is that algorithm's sweep point."""
    records = []
    for (label, task), values in scores.items():
        algo, _, items = label.partition("[")
        variant = items.rstrip("]").split(",") if items else []
        for seed, value in enumerate(values):
            cell = {"algo": algo, "task": task, "seed": seed, "variant": variant}
            records.append(
                {"cell": cell, "final_score": value, "last5_score": value, "curve": [[0, value]], "steps": 10}
                | {"timings": {}}
            )
    return records


HOPPER, WALKER = "hopper-friction-0.1", "walker2d-gravity-0.1"
VARIANT = "mobody[dynamics-variant=encoder_2025]"


def test_each_form_against_the_best_other_algorithm_by_hand():
    results = collect(
        _records(
            {
                ("iql", HOPPER): [10.0, 12.0, 14.0],
                ("td3bc", HOPPER): [20.0, 22.0, 24.0],  # hopper's best other (mean 22)
                ("mobody", HOPPER): [25.0, 21.0, 30.0],
                (VARIANT, HOPPER): [26.0, 23.0, 27.0],
                ("iql", WALKER): [5.0, 5.0, 5.0],
                ("mobody", WALKER): [3.0, 3.0, 3.0],
            }
        )
    )
    assert VARIANT in results.algos  # the sweep point's label, as the report names it
    table = margin_table(results, reps=50)
    rows = {(row[0], row[1]): row for row in table.rows}
    hopper = rows[(HOPPER, "MOBODY")]
    assert hopper[3].startswith("TD3-BC 22.00")
    assert hopper[4] == "+3.33"  # 25.33 - 22
    assert hopper[5] == "+27.03 (over IQL)"  # the paper: 51.19 - 24.16, over the same algorithms
    assert hopper[6] == "2 / 3"  # 25 > 20, 21 < 22, 30 > 24: the same seed's runs
    assert hopper[7].startswith(f"{7 / 9:.2f} [")  # 7 of the 9 seed pairs
    walker = rows[(WALKER, "MOBODY")]
    assert walker[4] == "-2.00" and walker[6] == "0 / 3" and walker[7].startswith("0.00")
    assert walker[5] == "+49.81 (over IQL)"  # walker2d-gravity-0.1: 65.85 - 16.04
    pooled = rows[("all 2 tasks", "MOBODY")]
    assert pooled[2] == "leads on 1 of 2" and pooled[4] == "+0.67 (mean)" and pooled[6] == "2 / 6"
    assert pooled[5] == f"{(27.03 + 49.81) / 2:+.2f} (mean)"
    variant = rows[(HOPPER, VARIANT)]
    assert variant[8] == "+0.00 ± 2.16 (better on 2 / 3 seeds)"  # +1, +2, -3 against the default
    assert rows[(HOPPER, "MOBODY")][8] == "–"
    assert ("all 1 tasks", VARIANT) not in rows  # one task: its row says it all
    # the note says it in words (no cell is marked: the margin's sign says who leads)
    assert all(mark == "" for marks in table.marks for mark in marks)
    assert table.note.startswith("MOBODY leads on 1 of 2 tasks (mean margin +0.67, largest +3.33).")
    assert f"{VARIANT} leads on its one task (margin +3.33)." in table.note  # 25.33 - 22


def test_no_table_without_both_sides_and_unknown_tasks_have_no_paper_margin():
    assert margin_table(collect(_records({("iql", HOPPER): [1.0]}))) is None
    assert margin_table(collect(_records({("mobody", HOPPER): [1.0]}))) is None
    # a task only MOBODY ran is left out; one the paper lacks has no paper margin
    results = collect(
        _records(
            {
                ("mobody", "hopper-gravity-0.5"): [1.0],
                ("mobody", "ant-morph-x"): [4.0],
                ("dara", "ant-morph-x"): [2.0],
                ("dara", "walker2d-gravity-0.1"): [2.0],
            }
        )  # fmt: skip
    )
    table = margin_table(results, reps=20)
    assert [row[0] for row in table.rows] == ["ant-morph-x"]
    assert table.rows[0][5] == "–" and table.rows[0][7] == "1.00 (1 seed)"
    assert "against MOBODY's default form" not in table.header


@pytest.mark.parametrize(
    "label, expected", [("mobody", True), ("mobody[penalty=5]", True), ("mopo", False), ("mobodyx", False)]
)
def test_which_labels_are_mobody_forms(label, expected):
    assert is_mobody(label) is expected


def test_diverged_runs_fewer_target_rows_and_swept_rivals():
    """A rival whose mean is not a number cannot be the best (nor hide the real best); a form's
    own NaN mean shows no margin and no sum counts it; a form on fewer target rows meets only
    rivals with as many; a swept rival's paper margin is its algorithm's."""
    nan = float("nan")
    results = collect(
        _records(
            {
                ("bosa", HOPPER): [nan, 1.0, 2.0],  # first in the table's order, diverged
                ("td3bc", HOPPER): [50.0, 50.0, 50.0],
                ("mobody", HOPPER): [40.0, 41.0, 42.0],
                ("mobody", WALKER): [nan, 1.0, 1.0],
                ("iql", WALKER): [2.0, 2.0, 2.0],
                ("mobody[target-rows=500]", HOPPER): [30.0, 30.0, 30.0],
                ("iql[target-rows=500]", HOPPER): [10.0, 10.0, 10.0],
                ("mopo[penalty=5]", WALKER): [3.0, 3.0, 3.0],
            }
        )
    )
    rows = {(row[0], row[1]): row for row in margin_table(results, reps=20).rows}
    hopper = rows[(HOPPER, "MOBODY")]
    assert hopper[3].startswith("TD3-BC 50.00") and hopper[4] == "-9.00"
    walker = rows[(WALKER, "MOBODY")]
    assert walker[3].startswith("mopo[penalty=5] 3.00") and walker[4] == "–"
    assert walker[5] == "+23.87 (over MOPO)"  # a swept rival counts as its algorithm: 65.85 - 41.98
    assert ("all 2 tasks", "MOBODY") not in rows  # the walker margin is not a number: one task counts
    fewer = rows[(HOPPER, "mobody[target-rows=500]")]
    assert fewer[3].startswith("iql[target-rows=500] 10.00") and fewer[4] == "+20.00"
    assert fewer[8] == "–"  # no default form on 500 target rows to compare with
