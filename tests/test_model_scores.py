"""`mobody bench models`: every dynamics model of a grid scored on the same new target rows, kept in
the results directory, carried by `bench merge`, shown by the report, and the same numbers as
`mobody dynamics eval --behaviour-transitions` gives one model."""

from __future__ import annotations

import json

import pytest

from mobody.bench.grid import Cell
from mobody.bench.results import SCORES_FILE
from mobody.bench.runner import GridOptions, run_grid
from mobody.cli import main

TASK = "hopper-gravity-0.5"


def test_a_grids_models_are_scored_once_on_the_same_rows_kept_merged_and_reported(
    tmp_path, monkeypatch, capsys
):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    root = tmp_path / "results"
    cells = [Cell("mobody", TASK, 0), Cell("mopo", TASK, 0)]
    outcomes = run_grid(root, cells, GridOptions(preset="smoke", data_preset="smoke"), workers=1)
    assert [o.status for o in outcomes] == ["ran"] * 2, [o.log_tail for o in outcomes]
    capsys.readouterr()

    argv = ["bench", "models", str(root), "--transitions", "200", "--horizon", "3"]
    assert main(argv) == 0
    assert "2 models scored now, 0 before" in capsys.readouterr().out
    scores = json.loads((root / SCORES_FILE).read_text())["models"]
    assert sorted(e["kind"] for e in scores.values()) == ["gaussian", "latent"]
    assert len({e["rows_checksum"] for e in scores.values()}) == 1  # the same rows for both
    for entry in scores.values():
        assert (entry["transitions"], entry["seed"], entry["horizon"]) == (200, 0, 3)
        for mode in ("sample", "elite_mean"):
            assert entry[mode]["one_step"] > 0 and entry[mode]["rollout"] > 0
        # where its error is: on the same target rows (the elites' mean above) and new source rows
        target, source = entry["parts"]["target"], entry["parts"]["source"]
        assert target["rows_checksum"] == entry["rows_checksum"]
        assert target["model"] == pytest.approx(entry["elite_mean"]["one_step"], rel=1e-5)
        assert source["rows_checksum"] != target["rows_checksum"] and source["no_change"] > 0
        assert ("reconstruction" in target) == (entry["kind"] == "latent")
    assert len({e["parts"]["source"]["rows_checksum"] for e in scores.values()}) == 1
    # the numbers `dynamics eval` gives the model file
    latent_file = next(name for name, e in scores.items() if e["kind"] == "latent")
    model = tmp_path / "store" / "dynamics" / latent_file
    eval_argv = ["dynamics", "eval", str(model), "--task", TASK, "--preset", "smoke", "--horizon", "3"]
    assert main([*eval_argv, "--behaviour-transitions", "200", "--mode", "elite_mean", "--json"]) == 0
    one = json.loads(capsys.readouterr().out.strip())
    assert one["behaviour_transitions_checksum"] == scores[latent_file]["rows_checksum"]
    assert one["behaviour_one_step_mse"] == pytest.approx(scores[latent_file]["elite_mean"]["one_step"])
    assert one["behaviour_rollout_mse"] == pytest.approx(scores[latent_file]["elite_mean"]["rollout"])

    # scored once per settings: again, nothing to do; an entry without `parts` (scored by an
    # older mobody) is scored again
    assert main(argv) == 0
    assert "0 models scored now, 2 before" in capsys.readouterr().out
    older = json.loads((root / SCORES_FILE).read_text())
    del older["models"][latent_file]["parts"]
    (root / SCORES_FILE).write_text(json.dumps(older))
    assert main(argv) == 0
    assert "1 models scored now, 1 before" in capsys.readouterr().out
    assert json.loads((root / SCORES_FILE).read_text())["models"] == scores
    # the scores travel with the records, and the report shows them
    assert main(["bench", "merge", str(root), str(tmp_path / "kept")]) == 0
    assert json.loads((tmp_path / "kept" / SCORES_FILE).read_text())["models"] == scores
    assert main(["bench", "report", str(tmp_path / "kept")]) == 0
    report = (tmp_path / "kept" / "report" / "report.md").read_text()
    assert "### Dynamics models on the same new target rows" in report
    latent_mse = scores[latent_file]["elite_mean"]
    assert f"{latent_mse['one_step']:.4g} / {latent_mse['rollout']:.4g}" in report
    assert "### Where the dynamics models' error is" in report
    latent_parts = scores[latent_file]["parts"]
    reconstruction = latent_parts["target"]["reconstruction"]
    assert f"| {latent_parts['source']['source_action_encoder']:.4g} |" in report  # its source rows
    assert f"| {reconstruction:.4g} |" in report
    # a model gone from the store keeps its scores (scored on another machine, say)
    model.unlink()
    assert main([*argv, "--seed", "1"]) == 0
    out = capsys.readouterr().out
    assert f"{latent_file}: not in this store" in out and "1 models scored now, 1 before" in out
    kept = json.loads((root / SCORES_FILE).read_text())["models"]
    assert kept[latent_file]["seed"] == 0 and {e["seed"] for e in kept.values()} == {0, 1}
    # a damaged scores file is refused by name, and nothing is written
    (root / SCORES_FILE).write_text("{not json")
    assert main(argv) == 2
    assert f"{root / SCORES_FILE}: damaged" in capsys.readouterr().err
    assert (root / SCORES_FILE).read_text() == "{not json"
    assert main(["bench", "models", str(tmp_path / "nowhere")]) == 2
    assert "no finished runs" in capsys.readouterr().err
