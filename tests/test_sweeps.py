"""Sweeps of a grid, per-seed pretrained models, FQE and the oracle / offline choices."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

from mobody.bench.grid import Cell, expand, parse_sweeps
from mobody.bench.report import sweep_tables, to_markdown
from mobody.bench.results import ResultsDir, read_record
from mobody.bench.runner import GridOptions, configs_of, model_seeded
from mobody.cli import main
from mobody.errors import MobodyError
from mobody.offline_eval import FQEConfig, fqe_value

TASK = "hopper-gravity-0.5"


def test_a_sweep_is_the_product_of_its_options_values():
    sweeps = parse_sweeps(
        ("mobody.penalty=1,5,10", "mobody.bc_coef=0.05,0.1", "mopo.penalty=1,5"), ["mobody", "mopo", "iql"]
    )
    assert len(sweeps["mobody"]) == 6 and ("penalty=5", "bc-coef=0.1") in sweeps["mobody"]
    assert sweeps["mopo"] == [("penalty=1",), ("penalty=5",)] and "iql" not in sweeps
    cells = expand(["iql", "mobody"], [TASK], [0, 1], sweeps)
    assert len(cells) == 2 * (1 + 6) and len({c.name for c in cells}) == len(cells)
    cell = Cell("mobody", TASK, 1, ("penalty=5", "bc-coef=0.1"))
    assert cell.name == f"mobody_penalty=5_bc-coef=0.1-{TASK}-s1"
    assert cell.label == "mobody[penalty=5,bc-coef=0.1]"
    assert cell.settings() == ("mobody.penalty=5", "mobody.bc-coef=0.1")
    assert Cell(**json.loads(json.dumps(cell.__dict__))) == cell  # a record's JSON round-trips
    # a word with an underscore (the published code's encoder loss) is a sweep value
    assert parse_sweeps(("mobody.dynamics-variant=mobody,encoder_2025",), ["mobody"])["mobody"][1] == (
        "dynamics-variant=encoder_2025",
    )
    for bad, message in [
        (("mobody.penalty",), "expected ALGO.OPTION"),
        (("td3bc.alpha=1,2",), "not one of the grid's algorithms"),
        (("mobody.penalty=1,a/b",), "not a number or a word"),
        (("mobody.penalty=1,1",), "twice"),
        (("mobody.penalty=1", "mobody.penalty=2"), "twice"),
    ]:
        with pytest.raises(MobodyError, match=message):
            parse_sweeps(bad, ["mobody"])


def test_every_point_is_validated_and_seeds_its_own_models_when_asked():
    cells = expand(["mobody"], [TASK], [0, 2], parse_sweeps(("mobody.penalty=1,10",), ["mobody"]))
    config_of = configs_of(cells, GridOptions(settings=("mobody.bc-coef=0.5",)))
    assert [config_of(c).penalty for c in cells] == [1.0, 10.0, 1.0, 10.0]
    assert {config_of(c).bc_coef for c in cells} == {0.5}
    assert {config_of(c).dynamics_seed for c in cells} == {0}  # shared model by default
    per_seed = configs_of(cells, GridOptions(per_seed_models=True))
    assert [per_seed(c).dynamics_seed for c in cells] == [0, 0, 2, 2]
    from mobody.algos import reag

    assert model_seeded(reag.Config(), 7).returns_seed == 7
    # a --set item of an algorithm the grid does not run is checked and unused (a campaign runs
    # its algorithms in several calls with one grid's options)
    both = GridOptions(settings=("mobody.bc-coef=0.5", "mopo.dynamics.max-source-rows=7"))
    assert configs_of(cells, both)(cells[0]).bc_coef == 0.5
    for bad, message in [
        (("mopo.no-such-option=1",), "no-such-option"),
        (("nosuchalgo.penalty=1",), "ALGO an algorithm"),
        (("mopo.dynamics.max-source-rows=-1",), "max-source-rows must be at least 1"),
    ]:
        with pytest.raises(MobodyError, match=message):
            configs_of(cells, GridOptions(settings=bad))
    with pytest.raises(MobodyError, match="both give mobody.penalty"):
        configs_of(cells, GridOptions(settings=("mobody.penalty=3",)))
    bad = expand(["mobody"], [TASK], [0], parse_sweeps(("mobody.penalty=1,-2",), ["mobody"]))
    with pytest.raises(MobodyError, match="penalty"):
        configs_of(bad, GridOptions())  # a negative penalty is refused before anything runs


def test_fqe_ranks_policies_by_their_value_on_the_data():
    # one-step rewards -a^2 on uniformly logged actions; a constant policy c is worth
    # -c^2 / (1 - gamma) from every state
    rng = np.random.default_rng(0)
    n = 4_000
    rows = {
        "observations": rng.normal(size=(n, 3)),
        "actions": rng.uniform(-1, 1, (n, 1)),
        "next_observations": rng.normal(size=(n, 3)),
        "terminals": np.zeros(n),
    }
    rows["rewards"] = -(rows["actions"][:, 0] ** 2)
    config = FQEConfig(steps=3_000, hidden_dims=(64, 64), discount=0.5, tau=0.05, lr=1e-3)
    values = {}
    for c in (0.2, 0.8):
        values[c] = fqe_value(lambda obs, c=c: jnp.full((obs.shape[0], 1), c), rows, config)["value"]
        assert values[c] == pytest.approx(-(c**2) / 0.5, abs=0.12)
    assert values[0.2] > values[0.8]


def record(algo, variant, seed, score, value=None):
    return {
        "cell": {"algo": algo, "task": TASK, "seed": seed, "variant": list(variant)},
        "final_score": score,
        "last5_score": score,
        "offline_value": value,
    }


def test_the_oracle_and_offline_choices_and_the_regret():
    records = [
        record("mopo", ("penalty=1",), 0, 10.0, 5.0),
        record("mopo", ("penalty=1",), 1, 20.0, 7.0),
        record("mopo", ("penalty=5",), 0, 30.0, 1.0),
        record("mopo", ("penalty=5",), 1, 40.0, 1.0),
        record("mopo", ("penalty=10",), 0, 25.0, 2.0),
        record("mopo", ("penalty=10",), 1, 25.0, 2.0),
        record("iql", (), 0, 50.0),  # not swept: no sweep table
    ]
    sweep, choice, _selection = sweep_tables(records, selector="fqe")
    assert [row[0] for row in sweep.rows] == ["penalty=1", "penalty=5", "penalty=10"]  # numeric order
    assert sweep.rows[1][1] == "35.00 (FQE, all states: 1.0)" and sweep.marks[1][1] == "best"
    assert choice.header[3] == "offline choice (best FQE, all states)"
    # oracle: penalty 5 (35); offline: penalty 1 (FQE 6) scores 15, a regret of 20
    assert choice.rows == [[TASK, "penalty=5", "35.00", "penalty=1", "15.00", "20.00"]]
    text = to_markdown(choice)
    assert "oracle choice" in text and "regret" in text
    # without FQE values the offline column says how to get them
    no_fqe = [r | {"offline_value": None} for r in records]
    assert "--fqe-steps" in sweep_tables(no_fqe, selector="fqe")[1].rows[0][3]
    # another selector: its values, its name, and the option that makes them
    model = [r | {"offline_values": {"model_start": -r["offline_value"]}} for r in records[:-1]]
    sweep, choice, _ = sweep_tables(model, selector="model_start")
    assert sweep.rows[1][1] == "35.00 (model, start states: -1.0)"
    assert choice.rows == [[TASK, "penalty=5", "35.00", "penalty=5", "35.00", "0.00"]]
    assert "--model-value-horizon" in sweep_tables(records, selector="model_start")[1].rows[0][3]
    # the swept algorithm's cells at its defaults are a point of the sweep too (as in Table 1's
    # oracle choice): a row of their own, first, and chosen when best
    with_defaults = records + [record("mopo", (), 0, 60.0, 0.5), record("mopo", (), 1, 70.0, 0.5)]
    sweep, choice, _ = sweep_tables(with_defaults, selector="fqe")
    assert [row[0] for row in sweep.rows] == ["(defaults)", "penalty=1", "penalty=5", "penalty=10"]
    assert sweep.marks[0][1] == "best" and sweep.rows[0][1] == "65.00 (FQE, all states: 0.5)"
    assert choice.rows == [[TASK, "(defaults)", "65.00", "penalty=1", "15.00", "50.00"]]


def test_records_without_a_variant_still_read(tmp_path):
    path = tmp_path / "old.json"
    old = {"cell": {"algo": "td3bc", "task": TASK, "seed": 0}, "final_score": 1.0, "last5_score": 1.0}
    old |= {"final_returns": [], "steps": 10, "curve": [], "config": {}}
    path.write_text(json.dumps(old))
    assert Cell(**read_record(path)["cell"]).variant == ()
    path.write_text(json.dumps(old | {"cell": old["cell"] | {"colour": "red"}}))
    with pytest.raises(MobodyError, match="damaged record"):
        read_record(path)


@pytest.mark.slow  # a sweep grid twice; grids resume in test_bench_grid, sweeps expand in unit tests
def test_a_smoke_sweep_end_to_end_then_a_wider_one_runs_only_the_new_points(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    out = tmp_path / "sweep"
    argv = ["bench", "run", "--algos", "td3bc", "--tasks", TASK, "--seeds", "0", "--preset", "smoke"]
    argv += ["--out", str(out), "--fqe-steps", "50"]
    assert main(argv + ["--sweep", "td3bc.alpha=1,4"]) == 0
    records = ResultsDir(out).records()
    assert sorted(tuple(r["cell"]["variant"]) for r in records) == [("alpha=1",), ("alpha=4",)]
    assert all(np.isfinite(r["offline_value"]) for r in records)
    assert all(r["config"]["algo_config"]["alpha"] in (1.0, 4.0) for r in records)
    report = (out / "report" / "report.md").read_text()
    assert "Sweep of TD3-BC" in report and "the setting chosen per task" in report
    capsys.readouterr()
    assert main(argv + ["--sweep", "td3bc.alpha=1,4,8"]) == 0
    grid = capsys.readouterr().out
    assert grid.count("done before") == 2 and len(ResultsDir(out).records()) == 3
    # grid.json of a grid without the new options is unchanged by them
    saved = json.loads((out / "grid.json").read_text())["options"]
    assert saved["fqe_steps"] == 50 and "per_seed_models" not in saved


def test_every_paper_experiment_names_real_tasks_and_valid_variants():
    from mobody.bench.experiments import EXPERIMENTS, TABLE1, paper_table1, paper_tables
    from mobody.envs import get_task

    assert {"paper-ablation-walker2d", "paper-dynamics", "paper-hparams", "paper-kinematic-morph"} <= set(
        EXPERIMENTS
    )
    for name, experiment in EXPERIMENTS.items():
        if experiment.table == TABLE1:
            assert {column.id for column in experiment.columns} <= set(paper_table1()["algorithms"]), name
        elif experiment.table:  # beyond-paper has no paper table
            table = paper_tables()[experiment.table]
            known = table["rows"] if experiment.runtime or experiment.transposed else table["columns"]
            assert {column.id for column in experiment.columns} <= set(known), name
        for task in experiment.task_names():
            get_task(task)
        cells = experiment.cells([0, 1])
        assert len(cells) == 2 * len(experiment.task_names()) * len(experiment.columns)
        config_of = configs_of(cells, GridOptions(per_seed_models=True))  # every variant parses
        seeded = [c for c in cells if c.algo == "mobody"]
        assert all(config_of(c).dynamics_seed == c.seed for c in seeded)
    kinematic = EXPERIMENTS["paper-kinematic-morph"].task_names()
    assert len(kinematic) == 32 and all(t.endswith(("-medium", "-hard")) for t in kinematic)
    beyond = EXPERIMENTS["beyond-paper"]
    assert len(beyond.task_names()) == 32 and {c.algo for c in beyond.cells([0])} == {
        "iql", "dara", "igdf", "otdf", "lodada", "mobody"
    }  # fmt: skip
    ablation = {c.label for c in EXPERIMENTS["paper-ablation-hopper"].cells([0])}
    assert "mobody[learner=cql]" in ablation and "mobody[q-weighted=false]" in ablation


def test_the_report_puts_an_experiment_beside_the_paper():
    from mobody.bench.experiments import EXPERIMENTS
    from mobody.bench.report import experiment_tables

    experiment = EXPERIMENTS["paper-ablation-walker2d"]
    task = experiment.task_names()[0]
    records = []
    for variant in (column.variant for column in experiment.columns[:2]):
        for seed in (0, 1):
            cell = {"algo": "mobody", "task": task, "seed": seed, "variant": list(variant)}
            records.append(record("mobody", variant, seed, 10.0 + seed) | {"cell": cell})
    (table,) = experiment_tables(records)
    assert table.header[:3] == ["task", "A1", "A2"]
    paper = experiment.paper_value(task, "a1")[0]
    assert table.rows[0][1] == f"10.50 ± 0.50 (paper {paper:.2f})" and table.rows[0][3].startswith("–")
    assert experiment_tables(records[:2]) == []  # one column only: nothing to compare


def test_the_beyond_paper_report_has_a_column_per_method():
    from mobody.bench.experiments import EXPERIMENTS
    from mobody.bench.report import experiment_tables

    task = EXPERIMENTS["beyond-paper"].task_names()[0]
    records = []
    for algo, score in (("igdf", 20.0), ("otdf", 30.0), ("lodada", 40.0)):
        cell = {"algo": algo, "task": task, "seed": 0, "variant": []}
        records.append(record(algo, (), 0, score) | {"cell": cell})
    (table,) = experiment_tables(records)
    assert table.header == ["task", "IQL", "DARA", "IGDF", "OTDF", "LoDADA", "MOBODY"]
    assert table.rows[0][3:6] == ["20.00 (1 seed)", "30.00 (1 seed)", "40.00 (1 seed)"]
    assert "paper" not in table.rows[0][3] and "beyond-paper" in table.note
    # the title is the description's headline, never cut mid-word
    assert table.title.endswith("beside the newer IGDF, OTDF and LoDADA")
    # Table 1's algorithms alone (a campaign's IQL, DARA and MOBODY): nothing beyond the main table
    table1_only = [record(a, (), 0, 10.0) | {"cell": {"algo": a, "task": task, "seed": 0, "variant": []}}
                   for a in ("iql", "dara", "mobody")]  # fmt: skip
    assert experiment_tables(table1_only) == []
    # ... but on other tasks (Table 4's) the same algorithms are that experiment's comparison
    kinematic = EXPERIMENTS["paper-kinematic-morph"].task_names()[0]
    elsewhere = [r | {"cell": r["cell"] | {"task": kinematic}} for r in table1_only]
    (table,) = experiment_tables(elsewhere)
    assert "kinematic" in table.note


def test_a_long_title_is_cut_at_a_word_boundary():
    from mobody.bench.experiment_tables import headline

    assert headline("short (a note)") == "short"
    long = "word " * 40
    cut = headline(long, limit=23)
    assert cut == "word word word word …" and len(cut) <= 23 + 2


def test_an_experiment_grid_refuses_other_tasks_and_sweeps_of_what_a_column_sets(
    tmp_path, monkeypatch, capsys
):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    base = ["bench", "run", "--grid", "paper-ablation-hopper", "--out", str(tmp_path / "r")]
    assert main(base + ["--tasks", "walker2d-gravity-0.5"]) == 2
    assert main(base + ["--sweep", "mobody.dynamics-variant=mobody,no_cycle"]) == 2
    assert main(base + ["--sweep", "td3bc.bc-weight=1,2"]) == 2
    assert main(base + ["--algos", "td3bc"]) == 2
    err = capsys.readouterr().err
    assert "has no task walker2d-gravity-0.5" in err and "sets that option itself" in err
    assert "'td3bc' is not one of the grid's algorithms" in err and "runs mobody, not td3bc" in err
    assert not (tmp_path / "r").exists()


@pytest.mark.slow  # a whole experiment grid: grids run in test_bench_grid, its tables are tested on records
def test_a_smoke_experiment_grid_on_one_task_reports_beside_the_paper(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    out = tmp_path / "iql-weights"
    argv = ["bench", "run", "--grid", "paper-iql-weights", "--tasks", "halfcheetah-gravity-0.5"]
    assert main(argv + ["--seeds", "0", "--preset", "smoke", "--out", str(out)]) == 0
    labels = sorted(Cell(**r["cell"]).label for r in ResultsDir(out).records())
    assert labels == ["mobody", "mobody[advantage=true]"]
    advantage = [r for r in ResultsDir(out).records() if r["cell"]["variant"]][0]
    assert advantage["config"]["algo_config"]["advantage"] is True
    assert advantage["config"]["algo_config"]["dynamics_seed"] == 0  # per-seed models for a named grid
    assert json.loads((out / "grid.json").read_text())["options"]["per_seed_models"] is True
    report = (out / "report" / "report.md").read_text()
    assert "IQL weight for BC" in report and "(paper 45.13)" in report and "(paper 47.18)" in report


def test_the_runtime_table_sets_our_wall_times_beside_the_papers():
    from mobody.bench.experiments import EXPERIMENTS
    from mobody.bench.report import experiment_tables

    records = []
    for algo, minutes in (("dara", 3.0), ("mobody", 6.0), ("mobody", 8.0)):
        entry = record(algo, (), len(records), 1.0) | {"timings": {"cell_wall_seconds": minutes * 60}}
        entry["cell"]["task"], entry["steps"] = "walker2d-gravity-0.5", 20_000
        records.append(entry)
    (table,) = [t for t in experiment_tables(records) if t.title.startswith("Running time")]
    assert EXPERIMENTS["paper-runtime"].task_names() == ("walker2d-gravity-0.5", "halfcheetah-gravity-0.5")
    rows = {row[0]: row[1:] for row in table.rows}
    assert rows["MOBODY"][0] == "7.0 min for 20,000 steps (paper ~2.5 hours for 1M)"
    assert rows["DARA"][1] == "– (paper ~2.5 hours for 1M)" and rows["BOSA"][0].startswith("–")


# --- the target-data-size table and Table 3's model MSE ---


def test_the_first_rows_of_a_collection_are_the_smaller_collection():
    """`--target-rows N` trains on what `data make --target-size N` would collect: a collection
    takes episodes in a fixed order, so its first N rows are the collection of N rows."""
    from mobody.data.collect import collect

    weights = np.linspace(-1.0, 1.0, 11 * 3, dtype=np.float32).reshape(11, 3)
    policy = lambda obs: np.tanh(obs @ weights)  # noqa: E731 - deterministic
    large = collect(TASK, "target", policy, 700, num_envs=4, seed=3)
    small = collect(TASK, "target", policy, 300, num_envs=4, seed=3)
    cut = large.first(300)
    for name, array in small.arrays().items():
        np.testing.assert_array_equal(getattr(cut, name), array, err_msg=name)
    assert cut.metadata["first_rows"] == [300, 700] and cut.timeouts[-1] | cut.terminals[-1]
    assert len(large.first(700)) == 700
    with pytest.raises(ValueError):
        large.first(701)


@pytest.mark.slow  # --target-rows through a grid, with Table 3's MSE; 66 s
def test_a_run_on_the_first_target_rows_measures_its_model_along_its_policy(tmp_path, monkeypatch):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    out = tmp_path / "results"
    argv = ["bench", "run", "--algos", "mobody", "--tasks", TASK, "--seeds", "0", "--preset", "smoke"]
    argv += ["--target-rows", "300", "--model-mse-transitions", "120", "--out", str(out), "--no-report"]
    assert main(argv) == 0
    (entry,) = ResultsDir(out).records()
    cell = Cell(**entry["cell"])
    assert cell.target_rows == 300 and cell.name == f"mobody_target-rows=300-{TASK}-s0"
    assert cell.label == "mobody[target-rows=300]"
    data = entry["config"]["data"]["target"]
    assert data["size"] == 300 and data["first_rows_of"] == 500
    mse = entry["model_mse"]
    assert mse["transitions"] == 120 and mse["horizon"] == 5 and mse["rollout_starts"] > 0
    assert np.isfinite(mse["one_step"]) and mse["one_step"] > 0 and np.isfinite(mse["rollout"])
    # the model was trained on the 300 rows: its cache key is not the full data's
    from mobody.algos import mobody as mobody_algo
    from mobody.data.pairs import training_pair
    from mobody.dynamics import latent
    from mobody.train import TrainConfig, from_dict, run_datasets

    full = training_pair(TASK, "smoke")
    config = from_dict(mobody_algo.Config, entry["config"]["algo_config"])
    artifact = latent.LatentArtifact(mobody_algo.dynamics_config(config), config.dynamics_seed)
    cut = run_datasets(full, from_dict(TrainConfig, entry["config"]["train"]))
    assert artifact.cache_path(cut).exists() and not artifact.cache_path(full).exists()
    # a td3bc cell has no latent model: the grid leaves its MSE off instead of refusing it
    from mobody.algos import td3bc
    from mobody.bench.runner import train_config

    td3 = train_config(
        Cell("td3bc", TASK, 0), GridOptions(train={"model_mse_transitions": 100}), td3bc.Config()
    )
    assert td3.model_mse_transitions == 0
    gaussian = mobody_algo.Config(dynamics_model="gaussian")
    assert (
        train_config(
            Cell("mobody", TASK, 0), GridOptions(train={"model_mse_transitions": 9}), gaussian
        ).model_mse_transitions
        == 0
    )


def test_bad_target_rows_and_model_mse_requests_are_refused_before_writing(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    run = ["train", "--task", TASK, "--preset", "smoke", "--out", str(tmp_path / "run")]
    assert main(run + ["--algo", "td3bc", "--target-rows", "501"]) == 2
    assert main(run + ["--algo", "td3bc", "--model-mse-transitions", "50"]) == 2
    assert main(run + ["--algo", "td3bc", "--target-rows", "0"]) == 2
    grid = [
        "bench",
        "run",
        "--algos",
        "td3bc",
        "--tasks",
        TASK,
        "--preset",
        "smoke",
        "--out",
        str(tmp_path / "r"),
    ]
    assert main(grid + ["--target-rows", "501"]) == 2
    assert (
        main(
            [
                "bench",
                "run",
                "--grid",
                "paper-target-transitions",
                "--target-rows",
                "5",
                "--out",
                str(tmp_path / "r"),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "the target dataset has only 500 transitions" in err and "no latent dynamics model" in err
    assert "target-rows must be at least 1" in err and "fixes the target data" in err
    assert not (tmp_path / "run").exists() and not (tmp_path / "r" / "grid.json").exists()


def test_the_report_prints_the_target_data_table_and_table_3s_mse_rows():
    from mobody.bench.experiments import EXPERIMENTS
    from mobody.bench.report import experiment_tables

    sizes = EXPERIMENTS["paper-target-transitions"]
    assert [c.label for c in sizes.cells([0])][:4] == [
        f"mobody[target-rows={n}]" for n in (5000, 2000, 1000, 500)
    ]
    task = sizes.task_names()[0]
    records = []
    for rows, score in ((5000, 40.0), (500, 30.0)):
        cell = {"algo": "mobody", "task": task, "seed": 0, "variant": [], "target_rows": rows}
        records.append(record("mobody", (), 0, score) | {"cell": cell})
    dynamics = EXPERIMENTS["paper-dynamics"]
    walker = dynamics.task_names()[0]
    for variant, mse in (("dynamics-variant=combined", 2.5), (None, 1.5)):
        cell = {"algo": "mobody", "task": walker, "seed": 0, "variant": [variant] if variant else []}
        along = {"one_step": mse, "rollout": mse * 6, "horizon": 5}
        entry = record("mobody", (), 0, 50.0) | {"cell": cell, "model_mse": along}
        records.append(entry)
    tables = {t.title: t for t in experiment_tables(records)}
    (size_table,) = [t for title, t in tables.items() if "target transitions" in title]
    assert size_table.header == ["task"] + [f"{n} target transitions" for n in (5000, 2000, 1000, 500)]
    paper = sizes.paper_value(task, "500")[0]
    assert size_table.rows[0][0] == task and size_table.rows[0][4] == f"30.00 (1 seed) (paper {paper:.2f})"
    (mse_table,) = [t for title, t in tables.items() if "dynamics learning" in title]
    rows = {row[0]: row for row in mse_table.rows}
    paper_mse = dynamics.paper_value(walker, "mobody", ":mse")[0]
    assert rows[f"{walker} (model MSE, 1 step)"][4] == f"1.500 (1 seed) (paper {paper_mse:.2f})"
    assert rows[f"{walker} (model MSE, 5-step rollout)"][4] == f"9.000 (1 seed) (paper {paper_mse:.2f})"
    assert list(rows).index(f"{walker} (model MSE, 1 step)") < list(rows).index(
        f"{walker} (model MSE, 5-step rollout)"
    )
    assert rows[walker][2].startswith("50.00 (1 seed) (paper")


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(__import__("mobody.bench.experiments").bench.experiments.EXPERIMENTS))
def test_every_experiment_grid_runs_in_smoke_and_reports_beside_the_paper(name, tmp_path, monkeypatch):
    """Each paper experiment end to end on its first task, one seed, smoke sizes (45 cells in all:
    about 20 minutes on 2 cores, so not in CI; CI runs paper-iql-weights end to end above)."""
    from mobody.bench.experiments import EXPERIMENTS, paper_tables

    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    experiment = EXPERIMENTS[name]
    task = experiment.task_names()[0]
    out = tmp_path / name
    argv = ["bench", "run", "--grid", name, "--tasks", task, "--seeds", "0", "--preset", "smoke"]
    rows = max(column.target_rows for column in experiment.columns)
    if rows:  # smoke data has 500 target rows: make a smoke pair with enough of them
        import dataclasses

        from mobody.data.make import PRESETS, dataset_name

        assert main(["data", "make", task, "--preset", "smoke", "--target-size", str(rows)]) == 0
        argv += ["--data", dataset_name("smoke", 0, dataclasses.replace(PRESETS["smoke"], target_size=rows))]
    assert main(argv + ["--out", str(out)]) == 0
    records = ResultsDir(out).records()
    assert sorted(Cell(**r["cell"]).label for r in records) == sorted(
        column.cell(task, 0).label for column in experiment.columns
    )
    report = (out / "report" / "report.md").read_text()
    if experiment.runtime:
        title = "Running time per run"
    elif experiment.table == "table1":
        title = "The paper's numbers for the same tasks"
    else:
        title = paper_tables()[experiment.table]["caption"][:90]
    assert title in report and "(paper " in report
    if experiment.model_mse:
        assert all(r["model_mse"]["transitions"] == 10_000 for r in records)
        assert f"{task} (model MSE, 1 step)" in report and f"{task} (model MSE, 5-step rollout)" in report


def test_grid_configs_resolve_the_tasks_defaults_as_the_run_does():
    from mobody.algos.registry import ALGORITHMS

    cells = expand(["reag"], ["pen-broken-joint-hard", "hopper-gravity-2.0"], [0])
    config_of = configs_of(cells, GridOptions())
    lengths = {c.task: config_of(c).returns.episode_len for c in cells}
    assert lengths == {"pen-broken-joint-hard": 200, "hopper-gravity-2.0": 1000}
    for cell in cells:  # the cache keys the runner trains under are those the run looks up
        config = config_of(cell)
        assert ALGORITHMS["reag"].for_task(config, cell.task) == config
