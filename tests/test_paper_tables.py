"""`paper_tables.json`: the paper's other numeric tables, transcribed from its LaTeX source."""

from __future__ import annotations

import json
from importlib import resources

import pytest

from mobody.envs import get_task

REQUIRED = {"label", "caption", "source", "columns", "column_names", "rows", "note"}
TABLES = {
    "kinematic_morph",
    "adroit",
    "ablation_walker2d",
    "ablation_hopper",
    "dynamics_comparison",
    "bc_losses",
    "iql_vs_targetq",
    "target_transitions",
    "policy_hparams",
    "runtime",
}
# tables whose row ids are mobody task names
TASK_ROWS = [
    "kinematic_morph",
    "adroit",
    "ablation_walker2d",
    "ablation_hopper",
    "policy_hparams",
    "iql_vs_targetq",
]
# (table, column) whose cells do not sum to the printed total; each is explained in that table's note
TOTAL_MISMATCHES = {("kinematic_morph", "reag"): (971.64, 917.67)}


@pytest.fixture(scope="module")
def tables():
    text = resources.files("mobody.bench").joinpath("paper_tables.json").read_text(encoding="utf-8")
    return json.loads(text)


def test_every_table_present_with_required_keys(tables):
    assert set(tables) == TABLES
    for tid, t in tables.items():
        assert set(t) >= REQUIRED, tid
        assert t["source"].startswith("Guo, Yang, Xu, Liu, MOBODY (ICLR 2026), "), tid
        assert t["note"] and t["caption"] and t["label"], tid
        assert list(t["column_names"]) == t["columns"], tid
        assert len(set(t["columns"])) == len(t["columns"]), tid


def test_cells_are_within_columns_and_well_formed(tables):
    for tid, t in tables.items():
        for rid, row in t["rows"].items():
            assert set(row) <= set(t["columns"]), (tid, rid)
            for value in row.values():
                if isinstance(value, list):
                    assert len(value) == 2 and all(isinstance(x, (int, float)) for x in value), (tid, rid)
                    assert value[1] >= 0, (tid, rid)
                else:
                    assert isinstance(value, (int, float, str)), (tid, rid)


def test_row_counts(tables):
    counts = {tid: len(t["rows"]) for tid, t in tables.items()}
    assert counts == {
        "kinematic_morph": 32,
        "adroit": 8,
        "ablation_walker2d": 8,
        "ablation_hopper": 8,
        "dynamics_comparison": 8,
        "bc_losses": 0,  # a figure, no numbers printed
        "iql_vs_targetq": 8,
        "target_transitions": 4,
        "policy_hparams": 5,
        "runtime": 4,
    }


@pytest.mark.parametrize("tid", TASK_ROWS)
def test_task_row_ids_are_registered_tasks(tables, tid):
    for rid in tables[tid]["rows"]:
        assert get_task(rid).name == rid


def test_other_task_ids_are_registered_tasks(tables):
    for rid in tables["dynamics_comparison"]["rows"]:
        task, kind = rid.split(":")
        assert kind in ("mse", "score")
        get_task(task)
    for tid in ("target_transitions", "runtime"):
        for column in tables[tid]["columns"]:
            get_task(column)


def test_adroit_row_ids(tables):
    names = {
        f"{env}-{shift}-{level}"
        for env in ("pen", "door")
        for shift in ("broken-joint", "shrink-finger")
        for level in ("medium", "hard")
    }
    assert set(tables["adroit"]["rows"]) == names


def test_printed_totals_match_cell_sums(tables):
    seen = set()
    for tid, t in tables.items():
        for column, total in t.get("printed_totals", {}).items():
            cells = sum(row[column][0] for row in t["rows"].values())
            if (tid, column) in TOTAL_MISMATCHES:
                expected_sum, printed = TOTAL_MISMATCHES[tid, column]
                assert cells == pytest.approx(expected_sum, abs=0.005) and total == printed
                assert f"{expected_sum:.2f}" in t["note"] and f"{printed:.2f}" in t["note"]
                seen.add((tid, column))
            else:
                assert cells == pytest.approx(total, abs=0.02), (tid, column, cells, total)
    assert seen == set(TOTAL_MISMATCHES)


def test_spot_cells(tables):
    km = tables["kinematic_morph"]["rows"]
    assert km["ant-kinematic-anklejnt-hard"]["mobody"] == [76.97, 8.36]
    assert km["halfcheetah-morph-torso-medium"]["srpo"] == [-0.16, 0.05]
    assert tables["adroit"]["rows"]["door-broken-joint-medium"]["td3bc"] == [-0.23, 0.01]
    assert tables["ablation_hopper"]["rows"]["hopper-friction-0.1"]["a4"] == [20.07, 10.32]
    assert tables["dynamics_comparison"]["rows"]["ant-gravity-0.5:mse"]["combined_data"] == [1.53, 0.39]
    assert tables["target_transitions"]["rows"]["500"]["halfcheetah-gravity-2.0"] == [26.78, 6.31]
    ph = tables["policy_hparams"]["rows"]["walker2d-kinematic-footjnt-hard"]
    assert ph["bc_0.1_penalty_10"] == [43.13, 15.51]
    assert tables["runtime"]["rows"]["bosa"]["halfcheetah-gravity-0.5"] == "~3.5 hours"
