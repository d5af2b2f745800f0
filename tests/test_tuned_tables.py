"""The paper's protocol in the report: Tables 1, 4 and 5 at the default, oracle and offline
choices with the paper's totals, Figure 3's sums, the named sweeps and sweeps on paper grids."""

from __future__ import annotations

import pytest

from mobody.bench.experiments import EXPERIMENTS, PAPER_BASELINES, paper_table1, paper_tables
from mobody.bench.grid import NAMED_SWEEPS, Cell, parse_sweeps, with_sweeps
from mobody.bench.tuned_tables import figure3_table, tuned_tables
from mobody.errors import MobodyError

HOPPER, WALKER = "hopper-friction-0.1", "walker2d-gravity-0.1"


def record(algo, task, variant=(), score=0.0, fqe=None, seed=0):
    return {
        "cell": {"algo": algo, "task": task, "seed": seed, "variant": list(variant)},
        "final_score": score,
        "last5_score": score,
        "offline_value": fqe,
    }


def sweep_records():
    out = []
    for task, base in ((HOPPER, 10.0), (WALKER, 20.0)):
        out.append(record("mobody", task, (), base, fqe=1.0))
        out.append(record("mobody", task, ("penalty=1",), base + 5, fqe=0.5))  # the oracle's
        out.append(record("mobody", task, ("penalty=10",), base + 2, fqe=3.0))  # the offline pick
        out.append(record("td3bc", task, (), base - 1, fqe=0.0))
    return out


def test_table_1_three_ways_beside_the_paper_with_its_totals():
    tables = {t.title.split(" (")[0]: t for t in tuned_tables(sweep_records())}
    assert {"Table 1, default choice", "Table 1, oracle choice", "Table 1, offline choice"} <= set(tables)
    default, oracle, offline = (tables[f"Table 1, {m} choice"] for m in ("default", "oracle", "offline"))
    assert default.header[1:] == ["BOSA", "IQL", "TD3-BC", "DARA", "MOPO", "REAG", "SRPO", "MOBODY"]
    column = default.header.index("MOBODY")
    rows = {r[0]: r for r in default.rows}
    paper = paper_table1()["cells"][HOPPER]["mobody"][0]
    assert rows[HOPPER][column] == f"10.00 (paper {paper:.2f})"
    assert rows[HOPPER][default.header.index("BOSA")].startswith("–")  # no BOSA cell this run
    assert {r[0]: r for r in oracle.rows}[HOPPER][column] == f"15.00 [penalty=1] (paper {paper:.2f})"
    assert {r[0]: r for r in offline.rows}[HOPPER][column] == f"12.00 [penalty=10] (paper {paper:.2f})"
    totals = {r[0]: r for r in oracle.rows if r[0].startswith("Total")}
    assert totals["Total (ours)"][column] == "40.00"  # 15 + 25
    same_tasks = sum(paper_table1()["cells"][t]["mobody"][0] for t in (HOPPER, WALKER))
    assert totals["Total (paper, these 2 tasks)"][column] == f"{same_tasks:.2f}"
    assert totals["Total (paper, printed, 32 tasks)"][column] == "1427.26"
    assert tuned_tables([record("mobody", HOPPER, (), 1.0)]) == []  # no sweep: nothing three ways
    # no offline values at all (no --fqe-steps): no offline table, the sweep tables say why
    no_fqe = [r | {"offline_value": None} for r in sweep_records()]
    titles = [t.title.split(" (")[0] for t in tuned_tables(no_fqe)]
    assert titles == ["Table 1, default choice", "Table 1, oracle choice"]


def test_figure_3_sums_the_kinematic_morphology_and_manipulation_tasks():
    km = paper_tables()["kinematic_morph"]["rows"]
    adroit = paper_tables()["adroit"]["rows"]
    kin = [t for t in km if "-kinematic-" in t and t.endswith("-hard")][:2]
    records = [record("mobody", t, (), 10.0) for t in kin] + [record("iql", t, (), 4.0) for t in kin]
    records += [record("mobody", "pen-broken-joint-medium", (), 7.0)]
    table = figure3_table(records)
    rows = {r[0]: r for r in table.rows}
    mobody = table.header.index("MOBODY")
    paper_kin = sum(km[t]["mobody"][0] for t in kin)
    assert rows["kinematic hard"][mobody] == f"20.00 (paper {paper_kin:.2f})"
    assert rows["kinematic hard"][table.header.index("IQL")].startswith("8.00")
    assert (
        rows["manipulation medium"][mobody]
        == f"7.00 (paper {adroit['pen-broken-joint-medium']['mobody'][0]:.2f})"
    )
    assert figure3_table([record("mobody", HOPPER, (), 1.0)]) is None


def test_named_sweeps_and_sweeps_on_a_paper_grid():
    tuning = parse_sweeps(("paper-tuning",), ["mobody", "td3bc", "iql"])
    assert len(tuning["mobody"]) == 4 * 3 * 3 and len(tuning["td3bc"]) == 3 and "iql" not in tuning
    assert ("bc-coef=0.05", "penalty=1", "rollout-length=1") in tuning["mobody"]
    assert parse_sweeps(("rule-of-thumb",), ["mobody"]) == {"mobody": [("bc-coef=0.1", "penalty=5")]}
    with pytest.raises(MobodyError, match="runs none of them"):
        parse_sweeps(("rule-of-thumb",), ["td3bc"])
    assert set(NAMED_SWEEPS) == {"paper-tuning", "rule-of-thumb"}
    table1 = EXPERIMENTS["paper-table1"]
    assert [c.algo for c in table1.columns] == list(PAPER_BASELINES) and len(table1.task_names()) == 32
    cells = table1.cells([0], ["mobody", "iql"])[:2]  # the first task's IQL and MOBODY cells
    swept = with_sweeps(cells, parse_sweeps(("mobody.penalty=1,5",), ["mobody", "iql"]))
    assert [c.label for c in swept] == ["iql", "mobody", "mobody[penalty=1]", "mobody[penalty=5]"]
    ablation = [Cell("mobody", HOPPER, 0, ("dynamics-variant=no_cycle",))]
    assert with_sweeps(ablation, {"mobody": [("penalty=1",)]})[1].variant == (
        "dynamics-variant=no_cycle",
        "penalty=1",
    )
    with pytest.raises(MobodyError, match="sets that option itself"):
        with_sweeps(ablation, {"mobody": [("dynamics-variant=mobody",)]})


def test_mobodys_one_rollout_length_sets_both():
    from mobody.algos import mobody

    config = mobody.Config(rollout_length=3)
    assert (config.source_rollout_length, config.target_rollout_length) == (3, 3)
    assert mobody.Config().rollout_length is None and mobody.Config().source_rollout_length == 1
    with pytest.raises(MobodyError, match="not both"):
        mobody.Config(rollout_length=2, target_rollout_length=3)


def test_a_smoke_table_1_grid_with_a_sweep_reports_three_ways(tmp_path, monkeypatch):
    """`--grid paper-table1` on one task with a sweep: the report prints Table 1 at the default,
    oracle and offline choices, and how well FQE ranks the sweep."""
    from mobody.bench.results import ResultsDir
    from mobody.cli import main

    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    out = tmp_path / "table1"
    argv = ["bench", "run", "--grid", "paper-table1", "--algos", "td3bc", "--tasks", "hopper-gravity-2.0"]
    argv += ["--seeds", "0", "--preset", "smoke", "--steps", "100", "--eval-every", "50", "--fqe-steps", "30"]
    assert main(argv + ["--sweep", "td3bc.bc-weight=0.5,2", "--out", str(out)]) == 0
    labels = sorted(Cell(**r["cell"]).label for r in ResultsDir(out).records())
    assert labels == ["td3bc", "td3bc[bc-weight=0.5]", "td3bc[bc-weight=2]"]
    report = (out / "report" / "report.md").read_text()
    for mode in ("default", "oracle", "offline"):
        assert f"Table 1, {mode} choice" in report
    assert "Total (paper, printed, 32 tasks)" in report and "779.14" in report  # TD3-BC's printed total
    assert "how well each offline selector ranks the sweep" in report
