"""Benchmark grid runner, report and statistics."""

import importlib.util
import json
import re
import shutil

import numpy as np
import pytest

from mobody.bench import stats
from mobody.bench.grid import GRIDS, Cell, expand, parse_seeds, resolve_tasks
from mobody.bench.report import (
    aggregate_table,
    collect,
    improvement_table,
    iqm_intervals,
    paper_table,
    score_table,
    to_markdown,
    write_report,
)
from mobody.bench.runner import GridOptions, ResultsDir, run_grid
from mobody.cli import main
from mobody.errors import MobodyError

TASK = "hopper-gravity-0.5"


# statistics against hand-computed values


def test_iqm_drops_a_quarter_at_each_end():
    assert stats.iqm([1, 2, 3, 4, 5, 6, 7, 100]) == pytest.approx((3 + 4 + 5 + 6) / 4)
    assert stats.iqm([5.0]) == 5.0
    # n=10: floor(2.5)=2 dropped at each end
    assert stats.iqm(np.arange(10.0)) == pytest.approx(np.mean(np.arange(2, 8)))
    assert stats.iqm_over_tasks({"a": [1, 2], "b": [3, 4, 5, 6, 7, 100]}) == pytest.approx(4.5)


def test_probability_of_improvement_by_hand():
    x = {"a": [3.0, 1.0], "b": [2.0]}
    y = {"a": [2.0, 2.0], "b": [2.0], "c": [9.0]}
    # task a: pairs (3>2, 3>2, 1<2, 1<2) -> 0.5; task b: tie -> 0.5; task c not shared
    assert stats.probability_of_improvement(x, y) == pytest.approx(0.5)
    x = {"a": [3.0, 3.0], "b": [5.0]}
    assert stats.probability_of_improvement(x, y) == pytest.approx((1.0 + 1.0) / 2)
    assert stats.probability_of_improvement(y, x) == pytest.approx(0.0)


def test_stratified_bootstrap_ci():
    constant = {"a": np.full(3, 7.0), "b": np.full(4, 2.0)}
    low, high = stats.stratified_bootstrap_ci(constant, reps=200)
    assert low == high == pytest.approx(stats.iqm_over_tasks(constant))
    rng = np.random.default_rng(0)
    scores = {f"t{i}": rng.normal(i, 1.0, 5) for i in range(6)}
    low, high = stats.stratified_bootstrap_ci(scores, reps=500)
    assert low < stats.iqm_over_tasks(scores) < high
    # resampling stays within each task: a task whose seeds agree never moves
    mean_ci = stats.stratified_bootstrap_ci(
        {"a": np.array([1.0, 1.0]), "b": np.array([0.0, 10.0])},
        statistic=lambda s: float(s["a"].mean()),
        reps=100,
    )
    assert mean_ci == (1.0, 1.0)
    low, high = stats.probability_of_improvement_ci({"a": [1.0, 2.0]}, {"a": [1.5]}, reps=300)
    assert 0.0 <= low <= 0.5 <= high <= 1.0


# grids


def test_named_grids_and_parsing():
    assert len(GRIDS["paper-table1"]) == 32
    assert set(GRIDS["paper-table1"]) == set(paper_table()["cells"])
    assert len(GRIDS["paper-large-shift"]) == 16
    assert len(GRIDS["kinematic-morph"]) == 48 and len(GRIDS["adroit"]) == 12
    assert not set(GRIDS["kinematic-morph"]) & set(GRIDS["adroit"])
    both = resolve_tasks("hopper-friction-0.1,hopper-morph-foot-hard", "paper-large-shift")
    assert len(both) == 17 and both[-1] == "hopper-morph-foot-hard"  # a task in both is kept once
    with pytest.raises(MobodyError, match="twice"):
        resolve_tasks("hopper-gravity-0.5,hopper-gravity-0.5", None)
    cells = expand(["td3bc", "mobody"], ["hopper-gravity-0.5"], parse_seeds("0,1"))
    assert [c.name for c in cells] == [
        "td3bc-hopper-gravity-0.5-s0",
        "mobody-hopper-gravity-0.5-s0",
        "td3bc-hopper-gravity-0.5-s1",
        "mobody-hopper-gravity-0.5-s1",
    ]
    with pytest.raises(MobodyError, match="unknown algorithm"):
        expand(["nosuchalgo"], ["hopper-gravity-0.5"], [0])
    with pytest.raises(MobodyError, match="integers"):
        parse_seeds("0,x")
    with pytest.raises(MobodyError, match="unknown grid"):
        resolve_tasks(None, "paper-table9")


def test_paper_table_totals():
    paper = paper_table()
    for algo, printed in paper["printed_totals"].items():
        total = sum(cells[algo][0] for cells in paper["cells"].values())
        tolerance = 9.1 if algo == "mopo" else 0.02  # the paper's MOPO total is off by 9 (see note)
        assert total == pytest.approx(printed, abs=tolerance)
    assert paper["cells"]["hopper-friction-0.1"]["mobody"] == [51.19, 2.56]


def test_report_marks_best_and_second_and_totals():
    def record(algo, task, seed, score):
        cell = {"algo": algo, "task": task, "seed": seed}
        return {"cell": cell, "final_score": score, "last5_score": score, "steps": 10, "curve": [[0, 0.0]],
                "timings": {}}  # fmt: skip

    records = [
        record("td3bc", "hopper-gravity-0.5", 0, 10.0),
        record("td3bc", "hopper-gravity-0.5", 1, 20.0),
        record("iql", "hopper-gravity-0.5", 0, 30.0),
        record("mobody", "hopper-gravity-0.5", 0, 40.0),
        record("mobody", "walker2d-gravity-0.1", 0, 5.0),
    ]
    table = score_table(collect(records))
    assert table.header == ["task", "IQL", "TD3-BC", "MOBODY"]
    # rows in the paper's order (walker2d before hopper)
    assert [row[0] for row in table.rows] == ["walker2d-gravity-0.1", "hopper-gravity-0.5", "Total"]
    assert table.marks[1] == ["", "second", "", "best"]
    assert table.rows[1][2].startswith("15.00 ± 5.00")
    assert table.rows[-1] == ["Total", "30.00 *", "15.00 *", "45.00"]
    text = to_markdown(table)
    # a cell of one seed has no spread: it says so instead of "± 0.00"
    assert "**40.00 (1 seed)" in text and "_30.00 (1 seed)" in text and "± 0.00" not in text
    results = collect(records)
    rows = {row[0]: row for row in aggregate_table(results, iqm_intervals(results, reps=20), 20).rows}
    assert rows["IQL"][2] == "– (1 seed per task)" and rows["TD3-BC"][2].startswith("[")
    improvement = {row[0]: row for row in improvement_table(results, reps=20).rows}
    assert improvement["IQL"][3].endswith("(1 seed)")  # IQL vs MOBODY: one seed each


def test_a_report_plots_the_model_rollouts_of_the_cells_that_log_them(tmp_path):
    """MOBODY's refresh means (uncertainty, penalty, kept share) and MOPO's (no kept share) are
    each cell's `rollout` series: build_record reads them from metrics.jsonl, collect keeps them
    per seed, and the report draws them beside the learning curves."""
    from mobody.bench.figures import plot_rollouts
    from mobody.bench.results import build_record

    run = tmp_path / "run"
    run.mkdir()
    lines = [{"step": 0, "eval_score": 1.0}, {"step": 5, "eval_score": 2.0, "rollout_uncertainty": 0.5,
             "rollout_penalty": 2.5, "rollout_kept": 0.9}]  # fmt: skip
    (run / "metrics.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    config = {"algo": "mobody", "task": "hopper-gravity-0.5", "algo_config": {}, "train": {}, "data": {}}
    (run / "config.json").write_text(json.dumps(config))
    result = {"final_score": 3.0, "last5_score": 2.0, "final_returns": [1.0], "steps": 5, "timings": {}}
    (run / "result.json").write_text(json.dumps(result))
    record = build_record(Cell("mobody", "hopper-gravity-0.5", 0), run, 1.0)
    assert record["rollout"] == [[5, 0.5, 2.5, 0.9]] and record["curve"] == [[0, 1.0], [5, 2.0]]
    mopo = dict(
        record, cell={"algo": "mopo", "task": "hopper-gravity-0.5", "seed": 0}, rollout=[[5, 0.4, 0.4, None]]
    )
    plain = dict(record, cell={"algo": "td3bc", "task": "hopper-gravity-0.5", "seed": 0})
    del plain["rollout"]
    results = collect([record, mopo, plain])
    assert set(results.rollouts) == {"mobody", "mopo"}
    paths = plot_rollouts(results, tmp_path)
    assert [p.name for p in paths] == ["rollouts.png", "rollouts.svg"] and paths[0].stat().st_size > 0
    assert plot_rollouts(collect([plain]), tmp_path / "none") == []


def test_provenance_tables_show_each_seeds_model_and_each_dataset():
    from mobody.bench.provenance_tables import data_table, model_table

    def record(algo, seed, mse=None, checksum="abc", target_rows=0):
        cell = {"algo": algo, "task": TASK, "seed": seed, "target_rows": target_rows}
        found = {"cell": cell, "config": {"data": {}}}
        found["config"]["data"]["target"] = {"checksum": checksum, "size": 500}
        found["config"]["data"]["source"] = {"checksum": "src", "size": 1_000_000}
        found["config"]["algo_config"] = {"dynamics": {"max_source_rows": 100_000}}
        level = {"episodes": 4, "mean_return": 10.0, "behaviour_normalized": 52.0, "in_band": True}
        found["data_levels"] = {"target": level | {"band": [40.0, 60.0], "normalized": 48.5}}
        if mse is not None:
            model = {"label": "latent dynamics", "holdout": "target rows", "holdout_mse": mse}
            found["models"] = {"dynamics": model | {"epochs": 30, "stop_reason": "early_stop"}}
        return found

    records = [record("mobody", 0, 0.5), record("mobody", 2, 1.5, "def"), record("td3bc", 0)]
    table = model_table(records)
    assert table.header[-3:] == ["seed 0", "seed 2", "mean"]
    rows = "100,000 of 1,000,000 source + 500 target rows"  # the subset each model drew, said
    assert table.rows == [[TASK, "MOBODY", "latent dynamics", rows, "target rows", "0.5 (30 ep, early stop)",
                           "1.5 (30 ep, early stop)", "1"]]  # fmt: skip
    fewer = record("mobody", 0, 0.7, target_rows=200)  # the target-data-size experiment's cell:
    fewer["config"]["data"]["target"] |= {"size": 200, "first_rows_of": 500}  # as the runner records it
    fewer["config"]["algo_config"] = {"dynamics": {"max_source_rows": None}}  # every source row
    (row,) = model_table([fewer]).rows
    assert row[1] == "mobody[target-rows=200]"
    assert row[3] == "1,000,000 source + the first 200 of 500 target rows"
    del fewer["config"]["data"]["source"]  # a record without its data's sizes
    assert model_table([fewer]).rows[0][3] == "–"
    rows = data_table(records).rows  # one row per dataset: two target datasets here
    assert [(row[2], row[-1]) for row in rows] == [("abc", "2"), ("def", "1")]
    assert rows[0][5:9] == ["52.0", "[40.0, 60.0]", "in", "48.5"]
    imported = record("iql", 0, checksum="fff")  # data without a behaviour record, and a damaged entry
    imported["data_levels"] = {"target": {"episodes": 4, "mean_return": 12.5}, "source": "?"}
    assert data_table([imported]).rows == [
        [TASK, "target", "fff", "500", "4", "–", "–", "", "12.5 (return)", "1"]
    ]
    # a level with its complete episodes: their mean ± standard error, and whether the band is far
    low = record("iql", 0, checksum="ggg")
    low["data_levels"]["target"] |= {"complete_normalized": 14.9, "complete_se": 2.6, "data_at_level": False}
    assert data_table([low]).rows[0][8] == "14.9 ± 2.6 NOT at level"
    older = [{k: v for k, v in r.items() if k not in ("models", "data_levels")} for r in records]
    assert model_table(older) is None and data_table(older) is None


def test_a_small_grid_has_a_table_per_task_with_both_scores_beside_the_paper():
    from mobody.bench.tables import PER_TASK_TABLES_UP_TO, per_task_tables

    def record(algo, task, seed, final, last5):
        cell = {"algo": algo, "task": task, "seed": seed}
        return {
            "cell": cell,
            "final_score": final,
            "last5_score": last5,
            "steps": 100,
            "curve": [],
            "timings": {},
        }

    records = [record("mobody", TASK, s, 10.0 + s, 5.0) for s in (0, 1)]
    records += [record("td3bc", TASK, s, 20.0 + s, 6.0) for s in (0, 1)]
    (table,) = per_task_tables(records)
    paper = paper_table()["cells"][TASK]
    assert table.title == TASK and table.rows == [
        ["TD3-BC", "20.50 ± 0.50", "6.00 ± 0.00", f"{paper['td3bc'][0]:.2f} ± {paper['td3bc'][1]:.2f}"],
        ["MOBODY", "10.50 ± 0.50", "5.00 ± 0.00", f"{paper['mobody'][0]:.2f} ± {paper['mobody'][1]:.2f}"],
    ]
    assert [m[1] for m in table.marks] == ["best", "second"]
    wide = [record("td3bc", f"hopper-gravity-{g}", 0, 1.0, 1.0) for g in ("0.1", "0.5", "2.0", "5.0")]
    wide += [record("td3bc", f"walker2d-gravity-{g}", 0, 1.0, 1.0) for g in ("0.1", "0.5", "2.0")]
    assert len(wide) > PER_TASK_TABLES_UP_TO and per_task_tables(wide) == []


def test_bench_merge_copies_finished_cells_and_refuses_what_would_mix(tmp_path, capsys):
    from mobody.bench.results import merge_results
    from mobody.locks import exclusive_lock

    def results_dir(root, options, scores):
        root.mkdir()
        (root / "grid.json").write_text(json.dumps({"format": 1, "options": options}))
        for seed, score in scores.items():
            cell = {"algo": "td3bc", "task": TASK, "seed": seed}
            record = {"cell": cell, "final_score": score, "last5_score": score, "final_returns": [score]}
            record |= {"steps": 10, "curve": [[10, score]], "config": {}, "timings": {}}
            ResultsDir(root).write_record(record)
        return root

    here = results_dir(tmp_path / "here", {"steps": 10}, {0: 1.0, 1: 2.0})
    home = tmp_path / "home"
    assert main(["bench", "merge", str(here), str(home)]) == 0
    assert "2 finished cells merged, 0 already there" in " ".join(capsys.readouterr().out.split())
    assert json.loads((home / "grid.json").read_text()) == json.loads((here / "grid.json").read_text())
    assert [r["final_score"] for r in ResultsDir(home).records()] == [1.0, 2.0]
    assert merge_results(here, home) == (0, 2)
    assert merge_results(results_dir(tmp_path / "more", {"steps": 10}, {2: 3.0}), home) == (1, 0)
    before = sorted(p.name for p in (home / "records").iterdir())

    refused = {
        "another record": results_dir(tmp_path / "other", {"steps": 10}, {0: 9.0, 5: 1.0}),
        "other options": results_dir(tmp_path / "longer", {"steps": 20}, {7: 1.0}),
    }
    for message, source in refused.items():
        with pytest.raises(MobodyError, match=message):
            merge_results(source, home)
    damaged = results_dir(tmp_path / "damaged", {"steps": 10}, {8: 1.0})
    (damaged / "records" / "bad.json").write_text("{")
    with pytest.raises(MobodyError, match="bad.json: damaged record"):
        merge_results(damaged, home)
    renamed = results_dir(tmp_path / "renamed", {"steps": 10}, {8: 1.0})
    (renamed / "records" / f"td3bc-{TASK}-s8.json").rename(renamed / "records" / f"td3bc-{TASK}-s9.json")
    with pytest.raises(MobodyError, match="under another name"):
        merge_results(renamed, home)
    assert sorted(p.name for p in (home / "records").iterdir()) == before  # nothing written
    with exclusive_lock(home / ".lock", "a driver"), pytest.raises(MobodyError):
        merge_results(results_dir(tmp_path / "later", {"steps": 10}, {9: 1.0}), home)
    assert sorted(p.name for p in (home / "records").iterdir()) == before
    mine = tmp_path / "mine"  # a directory of the user's is never written into
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    with pytest.raises(MobodyError, match="not a mobody results directory"):
        merge_results(here, mine)
    with pytest.raises(MobodyError, match="no grid.json"):
        merge_results(mine / "nothing", home)
    assert [p.name for p in mine.iterdir()] == ["notes.txt"]


def test_the_campaign_status_script_counts_cells_and_names_the_campaigns_policies(
    tmp_path, capsys, monkeypatch
):
    import importlib.util
    from pathlib import Path

    script = Path(__file__).resolve().parent.parent / "scripts" / "cpu_campaign_status.py"
    spec = importlib.util.spec_from_file_location("cpu_campaign_status", script)
    status = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(status)
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "unused"))
    kept = tmp_path / "kept"
    (kept / "records").mkdir(parents=True)
    (kept / "records" / "a.json").write_text("{}")
    assert status.main(["--root", str(tmp_path / "campaign"), "--keep", str(kept)]) == 0
    out = capsys.readouterr().out
    assert "cells (results" in out and ": 0 / 54" in out and f"cells (kept, {kept}): 1 / 54" in out
    assert (
        "hopper-friction-0.1 target policy (hopper-friction-0.1-target-medium-s0-42f1b974.msgpack): shipped"
        in out
    )
    assert not (tmp_path / "campaign").exists()  # it only reads
    # a block a copy of the loop holds (its claim file locked), one finished, a model training
    import fcntl

    import flax.serialization

    blocks = tmp_path / "campaign" / "results" / "blocks"
    blocks.mkdir(parents=True)
    (blocks / "ant-gravity-5.0-s0.done").write_text("commands\n")
    (blocks / "ant-gravity-5.0-s0.claim").touch()
    stopping = {"best": [0.5, 0.1, 0.2, 0.3, 0.4, 0.9, 0.8], "since_update": 2, "epochs": 40}
    info = json.dumps({"stopping": stopping, "val_history": [[1.0]] * 40})
    (tmp_path / "campaign" / "store" / "dynamics").mkdir(parents=True)
    partial = tmp_path / "campaign" / "store" / "dynamics" / "gaussian-abc.msgpack.partial"
    partial.write_bytes(flax.serialization.msgpack_serialize({"info": info}))
    # a finished model: one in the store, one that only a kept cell's record names (its machine gone)
    (partial.parent / "gaussian-done.msgpack").write_bytes(b"")
    models = {"dynamics": {"file": "latent-gone.msgpack", "holdout_mse": 0.1}}
    (kept / "records" / "b.json").write_text(json.dumps({"models": models}))
    with open(blocks / "hopper-friction-0.1-s1.claim", "a") as claim:
        fcntl.flock(claim, fcntl.LOCK_EX)
        assert status.main(["--root", str(tmp_path / "campaign"), "--keep", str(kept)]) == 0
    out = capsys.readouterr().out
    assert "block hopper-friction-0.1-s1: 0 / 6 cells finished; held by a copy of the loop" in out
    assert (
        "dynamics models finished: 2 / 27 (1 in this store, 1 used by finished cells,"
        " 1 of those no longer in this store)" in out
    )
    # a cell that trained is under way; one with only the config.json the grid writes up front is not
    runs = blocks / "walker2d-gravity-0.1-s0" / "runs"
    for cell, files in (("iql-walker2d-gravity-0.1-s0", ("config.json", "metrics.jsonl")),
                        ("mopo-walker2d-gravity-0.1-s0", ("config.json",))):  # fmt: skip
        (runs / cell).mkdir(parents=True)
        for name in files:
            (runs / cell / name).write_text("{}")
    assert status.main(["--root", str(tmp_path / "campaign"), "--keep", str(kept)]) == 0
    out = capsys.readouterr().out
    assert (
        "block walker2d-gravity-0.1-s0: 0 / 6 cells finished, under way: iql-walker2d-gravity-0.1-s0\n" in out
    )
    assert "block ant-gravity-5.0-s0: 0 / 6 cells finished; finished (.done)" in out
    assert (
        "training: MOPO's Gaussian ensemble gaussian-abc.msgpack…, epoch 40, best holdout MSE 0.3"
        " (elites' mean), 2 epoch(s) without a 1% gain (5 end it)" in out
    )
    assert "ant-gravity-5.0-s0: 0 / 6 cells finished; held" not in out  # its claim is free
    # the campaign's own script: the same data make options per task, and the pairs they name
    from mobody.cli.data import DataMake
    from mobody.data.make import dataset_name

    loop = (script.parent / "cpu_campaign.sh").read_text()
    made = {task: words.split() for task, words in re.findall(r'^  \[([\w.-]+)\]="([^"]+)"$', loop, re.M)}
    options = GridOptions(data=re.search(r"^DATA=(\S+)$", loop, re.M).group(1))
    assert list(made) == list(status.MAKE)
    for task, words in made.items():
        given = {k.removeprefix("--").replace("-", "_"): int(v) if v.isdigit() else v
                 for k, v in zip(words[::2], words[1::2], strict=True)}  # fmt: skip
        assert given == status.MAKE[task]
        assert options.data_for(task) == dataset_name("medium", 0, DataMake(task, **given).make_config())


# the runner end to end (smoke preset: tiny networks, data and budget)


@pytest.fixture()
def store(tmp_path, monkeypatch):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    return tmp_path


def test_grid_runs_resumes_and_reports(store):
    root = store / "results"
    cells = [Cell("td3bc", TASK, 0), Cell("mobody", TASK, 0)]
    options = GridOptions(preset="smoke", data_preset="smoke")
    outcomes = run_grid(root, cells, options, workers=2)
    assert [o.status for o in outcomes] == ["ran", "ran"], [o.log_tail for o in outcomes]
    results = ResultsDir(root)
    first = results.record_path(cells[0]).read_text()
    uninterrupted = json.loads(results.record_path(cells[1]).read_text())
    assert uninterrupted["config"]["data"]["source"]["checksum"]
    machine = uninterrupted["config"]["machine"]  # what its numbers depend on besides code and packages
    assert 1 <= machine["cores_visible"] <= machine["cores"] and machine["cpu"]
    assert [p[0] for p in uninterrupted["curve"]] == [0, 100, 200]
    # each record names the model it trained on and the level of its data
    (model,) = uninterrupted["models"].values()
    assert model["label"] == "latent dynamics" and model["file"].endswith(".msgpack")
    assert model["holdout_mse"] == pytest.approx(
        np.mean([model["member_holdout_mse"][e] for e in model["elites"]])
    )
    assert model["stop_reason"] in ("early_stop", "max_epochs") and model["epochs"] >= 1
    td3bc = json.loads(first)
    assert "models" not in td3bc and td3bc["data_levels"]["target"]["episodes"] >= 1
    for level in uninterrupted["data_levels"].values():
        low, high = level["band"]
        assert np.isfinite(level["normalized"]) and level["in_band"] == (
            low <= level["behaviour_normalized"] <= high
        )

    # interrupt the MOBODY cell after its first checkpoint: drop what came after it
    run_dir = results.run_dir(cells[1])
    results.record_path(cells[1]).unlink()
    (run_dir / "result.json").unlink()
    shutil.rmtree(run_dir / "checkpoints" / "200")
    metrics = (run_dir / "metrics.jsonl").read_text().splitlines()
    (run_dir / "metrics.jsonl").write_text("\n".join(metrics[:2]) + "\n")

    outcomes = run_grid(root, cells, options, workers=1)
    assert [o.status for o in outcomes] == ["done", "resumed"], [o.log_tail for o in outcomes]
    assert results.record_path(cells[0]).read_text() == first  # the finished cell was not recomputed
    resumed = json.loads(results.record_path(cells[1]).read_text())
    assert resumed["final_returns"] == uninterrupted["final_returns"]
    assert resumed["curve"] == uninterrupted["curve"]
    log = results.log_path(cells[1]).read_text()
    assert "--resume" in log

    written = write_report(root, reps=50)
    markdown = written["markdown"].read_text()
    assert f"| {TASK} |" in markdown and "| Total |" in markdown
    assert "TD3-BC" in markdown and "MOBODY" in markdown and "IQM" in markdown
    assert "P(row > column)" in markdown and "(ours" in markdown
    assert "### Does MOBODY lead?" in markdown and f"| {TASK} | MOBODY |" in markdown
    assert (
        "### Dynamics models the runs trained on" in markdown and "### Data the runs trained on" in markdown
    )
    page = written["html"].read_text()
    assert "data:image/png;base64," in page and 'class="best"' in page
    assert all(p.exists() for p in written["figures"])
    mine = store / "mine"  # a directory of the user's: never written into
    mine.mkdir()
    (mine / "report.md").write_text("my notes")
    with pytest.raises(MobodyError, match="no mobody report wrote"):
        write_report(root, mine, reps=50)
    assert [p.name for p in mine.iterdir()] == ["report.md"]
    assert (mine / "report.md").read_text() == "my notes"
    with pytest.raises(MobodyError, match="is a file"):
        write_report(root, mine / "report.md", reps=50)
    own = write_report(root, store / "own", reps=50)["markdown"]
    assert write_report(root, store / "own", reps=50)["markdown"].read_text() == own.read_text()

    # a rerun with other options is refused rather than mixing results
    with pytest.raises(MobodyError, match="other options"):
        run_grid(root, cells, GridOptions(preset="smoke", data_preset="smoke", train={"steps": 300}))


@pytest.mark.slow  # --group-seeds in a grid; SeedGroup itself is test_seed_group's
def test_grouped_seeds_train_as_one_program_each_with_its_own_record(store):
    from mobody.bench.runner import seed_groups

    root = store / "grouped"
    cells = [Cell("td3bc", TASK, 0), Cell("iql", TASK, 0), Cell("td3bc", TASK, 1), Cell("iql", TASK, 1)]
    assert seed_groups(cells, True) == [(cells[0], cells[2]), (cells[1], cells[3])]
    assert seed_groups(cells, False) == [(c,) for c in cells]
    options = GridOptions(preset="smoke", data_preset="smoke")
    outcomes = run_grid(root, cells[::2], options, workers=1, group_seeds=True)
    assert [o.status for o in outcomes] == ["ran", "ran"], [o.log_tail for o in outcomes]
    results = ResultsDir(root)
    records = [json.loads(results.record_path(c).read_text()) for c in cells[::2]]
    assert [r["config"]["train"]["seed"] for r in records] == [0, 1]
    assert [r["timings"]["vmapped_seeds"] for r in records] == [2, 2]
    assert records[0]["final_returns"] != records[1]["final_returns"]  # two seeds, not one twice
    assert [p[0] for p in records[1]["curve"]] == [0, 100, 200]
    log = results.log_path(cells[0]).read_text()
    assert f"--resume {results.run_dir(cells[0])} {results.run_dir(cells[2])}" in log
    assert str(results.log_path(cells[0])) in results.log_path(cells[2]).read_text()

    # seed 1 interrupted after its first checkpoint: a rerun resumes it (a group of one)
    run_dir = results.run_dir(cells[2])
    results.record_path(cells[2]).unlink()
    (run_dir / "result.json").unlink()
    shutil.rmtree(run_dir / "checkpoints" / "200")
    metrics = (run_dir / "metrics.jsonl").read_text().splitlines()
    (run_dir / "metrics.jsonl").write_text("\n".join(metrics[:2]) + "\n")
    outcomes = run_grid(root, cells[::2], options, workers=1, group_seeds=True)
    assert [o.status for o in outcomes] == ["done", "resumed"], [o.log_tail for o in outcomes]
    resumed = json.loads(results.record_path(cells[2]).read_text())
    assert [p[0] for p in resumed["curve"]] == [0, 100, 200]
    assert np.allclose(resumed["final_returns"], records[1]["final_returns"], rtol=1e-3)


def test_bench_run_cli_errors(store, capsys):
    assert main(["bench", "run", "--algos", "td3bc", "--tasks", "hopper-gravity-9"]) == 2
    assert main(["bench", "run", "--algos", "nosuchalgo", "--tasks", TASK]) == 2
    assert main(["bench", "run", "--algos", "td3bc", "--tasks", TASK, "--set", "nosuch.expectile=0.9"]) == 2
    # an algorithm the grid does not run may be named, but its items are still checked
    assert main(["bench", "run", "--algos", "td3bc", "--tasks", TASK, "--set", "iql.no-such-option=1"]) == 2
    out = str(store / "r")
    assert main(["bench", "run", "--algos", "td3bc", "--tasks", TASK, "--out", out,
                 "--set", "td3bc.no-such-option=1", "--preset", "smoke"]) == 2  # fmt: skip
    assert main(["bench", "report", str(store / "nowhere")]) == 2
    err = capsys.readouterr().err
    assert err.count("mobody: error:") == 6
    assert "no-such-option" in err and "ALGO an algorithm" in err


def test_data_names_a_pair_for_every_task_or_per_task(store, capsys):
    other = "hopper-friction-0.5"
    assert GridOptions(data="mine").data == "mine" and GridOptions(data="mine").data_for(TASK) == "mine"
    spelled = GridOptions(data=f" {TASK}=a , mine,{other}=b")
    assert spelled.data == f"mine,{other}=b,{TASK}=a"  # one spelling: the same grid.json either way
    assert GridOptions(data=spelled.data) == spelled
    assert (spelled.data_for(TASK), spelled.data_for(other), spelled.data_for("ant-gravity-5.0")) == (
        "a",
        "b",
        "mine",
    )
    assert GridOptions(data=f"{TASK}=a").data_for(other) is None  # the default pair
    refused = [("a,b", "two names for every task"), (f"{TASK}=a,{TASK}=b", f"two names for {TASK}")]
    refused += [
        ("a,,b", "an empty item"),
        ("x/y", "bad dataset name"),
        ("hopper-gravity-9=a", "gravity-9"),
        ("=a", "names no task"),
    ]
    for bad, why in refused:
        with pytest.raises(MobodyError, match=why):
            GridOptions(data=bad)
    out = str(store / "r")
    assert main(["bench", "run", "--algos", "td3bc", "--tasks", TASK, "--out", out, "--data", "a,b"]) == 2
    assert "two names for every task" in capsys.readouterr().err and not (store / "r").exists()

    # each task's cells train on its own pair
    from mobody.bench.options import configs_of
    from mobody.bench.runner import prepare
    from mobody.data.make import make_datasets

    make_datasets(TASK, preset="smoke", seed=1)  # smoke-s1
    make_datasets(other, preset="smoke", seed=0)
    cells = [Cell("td3bc", TASK, 0), Cell("td3bc", other, 0)]
    options = GridOptions(preset="smoke", data_preset="smoke", data=f"{TASK}=smoke-s1,smoke-s0")
    names, _ = prepare(cells, configs_of(cells, options), options)
    assert names == {TASK: "smoke-s1", other: "smoke-s0"}


def test_ray_backend(store):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        outcomes = run_grid(
            store / "ray", [Cell("td3bc", TASK, 0)], GridOptions(preset="smoke", data_preset="smoke"), "ray"
        )
    finally:
        ray.shutdown()
    assert outcomes[0].status == "ran"
    assert ResultsDir(store / "ray").record_path(outcomes[0].cell).exists()


def test_refused_grid_writes_nothing(store):
    root = store / "refused"
    cells = [Cell("td3bc", TASK, 0)]
    with pytest.raises(MobodyError, match="no-such-option"):
        run_grid(
            root,
            cells,
            GridOptions(preset="smoke", data_preset="smoke", settings=("td3bc.no-such-option=1",)),
        )
    with pytest.raises(MobodyError, match="backend"):
        run_grid(root, cells, GridOptions(preset="smoke", data_preset="smoke"), backend="slurm")
    if importlib.util.find_spec("ray") is None:  # refused before any dataset is built
        with pytest.raises(MobodyError, match="needs Ray"):
            run_grid(root, cells, GridOptions(preset="smoke", data_preset="smoke"), backend="ray")
    assert not root.exists() and not (store / "store").exists()


def test_settings_are_parsed_once_on_the_algorithms_own_config():
    from mobody.bench.runner import cell_configs

    options = GridOptions(settings=("mobody.dynamics.max-epochs=3", "mobody.penalty=1", "iql.expectile=0.9"))
    configs = cell_configs(["mobody", "iql"], options)
    assert configs["mobody"].dynamics.max_epochs == 3 and configs["mobody"].penalty == 1.0
    assert configs["iql"].expectile == 0.9
    assert set(cell_configs(["td3bc"], options)) == {"td3bc"}  # others' items: checked, unused
    with pytest.raises(MobodyError, match="ALGO.OPTION"):
        cell_configs(["td3bc"], GridOptions(settings=("nosuch.penalty=1",)))  # no such algorithm
    with pytest.raises(MobodyError, match="twice"):
        cell_configs(["td3bc"], GridOptions(settings=("td3bc.discount=0.9", "td3bc.discount=0.8")))


def test_boolean_settings_take_a_value_or_none():
    from mobody.bench.runner import parse_settings

    assert parse_settings("bosa", ("bosa.odrl-done-bug=True",)).odrl_done_bug is True
    assert parse_settings("bosa", ("bosa.odrl-done-bug",)).odrl_done_bug is True
    assert parse_settings("mobody", ("mobody.use_dara=false",)).use_dara is False
    nested = parse_settings("srpo", ("srpo.td3bc.canonical-td3=yes", "srpo.backbone=td3bc"))
    assert nested.td3bc.canonical_td3 is True and nested.backbone == "td3bc"
    with pytest.raises(MobodyError, match="bad --set"):
        parse_settings("bosa", ("bosa.odrl-done-bug=maybe",))


def test_a_cells_progress_is_read_from_its_run_directory(tmp_path, caplog):
    from mobody.bench.runner import cell_progress
    from mobody.bench.watch import group_progress

    run_dir = tmp_path / "run"
    assert cell_progress(run_dir) is None  # nothing written yet: no numbers, no error
    run_dir.mkdir()
    config = {"algo": "td3bc", "task": TASK, "algo_config": {}, "train": {"steps": 300}, "data": {}}
    (run_dir / "config.json").write_text(json.dumps(config))
    assert cell_progress(run_dir) == (0, 300)  # no metrics.jsonl yet: step 0
    metrics = run_dir / "metrics.jsonl"
    metrics.write_text("")
    assert cell_progress(run_dir) == (0, 300)
    metrics.write_text('{"step": 0, "eval_score": 1.0}\n{"step": 100, "eval_score": 2.0}\n{"step": 2')
    with caplog.at_level("WARNING"):
        assert cell_progress(run_dir) == (100, 300)  # a line being written is skipped, quietly
    assert not caplog.records
    (run_dir / "log.txt").write_text("step 250/300 printed text is not read\n")
    other = tmp_path / "other"
    other.mkdir()
    (other / "config.json").write_text(json.dumps(config))
    (other / "metrics.jsonl").write_text('{"step": 0}\n{"step": 200}\n')
    assert group_progress([run_dir, other]) == (100, 300)  # a seed group: its least advanced seed
    metrics.write_text('{"step": 0}\nnot json\n{"step": 200}\n')  # damaged
    assert cell_progress(run_dir) is None
    assert group_progress([run_dir, other]) == (200, 300)
    (other / "config.json").write_text("{torn")
    assert cell_progress(other) is None and group_progress([run_dir, other]) is None
    config["train"] = {"steps": "many"}
    (run_dir / "config.json").write_text(json.dumps(config))
    assert cell_progress(run_dir) is None


def test_settings_are_read_by_the_fields_types():
    from mobody.bench.runner import parse_settings

    config = parse_settings(
        "mobody",
        ("mobody.dynamics.max-source-rows=50000", "mobody.dynamics.max_epochs=None", "mobody.no-use-dara",
         "mobody.hidden-dims=64,64", "mobody.dynamics-model=gaussian", "mobody.dynamics.encoder-form=none",
         "mobody.use-rollouts=FALSE", "mobody.penalty=2"),
    )  # fmt: skip
    assert config.dynamics.max_source_rows == 50000 and config.dynamics.max_epochs is None
    assert config.use_dara is False and config.use_rollouts is False and config.penalty == 2.0
    assert config.hidden_dims == (64, 64) and config.dynamics_model == "gaussian"
    assert config.dynamics.encoder_form == "none"  # a str, not None
    assert parse_settings("srpo", ("srpo.td3bc.no-canonical-td3",)).td3bc.canonical_td3 is False
    decays = parse_settings("mopo", ("mopo.dynamics.weight-decays=0.1,0.2,0.3,0.4",)).dynamics.weight_decays
    assert decays == (0.1, 0.2, 0.3, 0.4)
    for items, message in [
        (("mobody.dynamcs.max-epochs=3",), "no option dynamcs.max-epochs; closest: dynamics.max-epochs"),
        (("mobody.penalty=x",), "penalty=x: expected a number"),
        (("mobody.penalty",), "penalty needs a value"),
        (("mobody.dynamics.max-epochs=1.5",), "expected an integer or None"),
        (("mobody.dynamics-model=foo",), "expected one of latent, gaussian"),
        (("mobody.hidden-dims=64,a",), "each an integer"),
        (("mobody.use-dara=false", "mobody.no-use-dara"), "use-dara is given twice"),
        (("mobody.no-use-dara=true",), "takes no value"),
        (("mobody.dynamics=3",), "a group of options"),
        (("mobody.penalty.x=3",), "no option penalty.x"),
        (("mobody.dynamics.max-epochs=0",), "max-epochs must be at least 1"),  # the Config's own check
    ]:
        with pytest.raises(MobodyError, match=f"^bad --set for mobody: .*{message}") as error:
            parse_settings("mobody", items)
        assert "\n" not in str(error.value)
