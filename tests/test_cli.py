"""The `mobody` command: output a person can read, one-line errors with exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from mobody.cli import main


def test_envs_list(capsys):
    assert main(["envs", "list"]) == 0
    out = capsys.readouterr().out
    assert "92 ODRL tasks" in out
    assert "walker2d-kinematic-thighjnt-hard" in out and "ant-morph-halflegs-easy" in out
    assert "door-shrink-finger-hard" in out


def test_envs_list_filters(capsys):
    assert main(["envs", "list", "--robot", "hopper", "--shift", "friction"]) == 0
    out = capsys.readouterr().out
    assert "4 ODRL tasks" in out and "hopper-friction-0.1" in out and "walker2d" not in out
    assert main(["envs", "list", "--robot", "cheetah"]) == 2
    assert main(["envs", "list", "--robot", "pen"]) == 0
    assert "6 ODRL tasks" in capsys.readouterr().out


def test_envs_show_an_adroit_task(capsys):
    assert main(["envs", "show", "pen-broken-joint-hard"]) == 0
    out = capsys.readouterr().out
    assert "robot pen (obs 45, act 24)" in out and "FFJ2" in out and "jnt_range" in out


def test_envs_show_lists_changed_parameters(capsys):
    assert main(["envs", "show", "hopper-kinematic-legjnt-medium"]) == 0
    out = capsys.readouterr().out
    assert "jnt_range" in out and "leg_joint" in out and "-75 0 deg" in out
    assert main(["envs", "show", "ant-gravity-0.1", "--xml"]) == 0
    assert 'gravity="0 0 -0.981"' in capsys.readouterr().out


def test_envs_check_subset(capsys):
    assert (
        main(["envs", "check", "--tasks", "hopper-friction-0.1", "hopper-friction-0.5", "--steps", "5"]) == 0
    )
    out = capsys.readouterr().out
    assert "2/2 tasks built" in out
    assert "warning" in out and "hopper-friction-0.1 and hopper-friction-0.5" in out


@pytest.mark.parametrize(
    "argv",
    [
        ["envs", "show", "walker-friction-0.5"],
        ["envs", "check", "--tasks", "nope"],
        ["envs", "check", "--steps", "0"],
    ],
)
def test_bad_input_is_one_line_exit_2(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("mobody: error:") and "\n" not in err and "Traceback" not in err


def test_console_script_runs():
    result = subprocess.run(
        [sys.executable, "-m", "mobody.cli", "envs", "show", "hopper-gravity-O.5"],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2
    assert "did you mean hopper-gravity-0.5" in result.stderr
    assert "Traceback" not in result.stderr


def test_brackets_the_user_typed_print_as_typed(capsys, tmp_path):
    # rich markup is off for messages: "[/b]" is part of a name, not a tag (it was a MarkupError)
    assert main(["envs", "show", "x[/nope]"]) == 2
    assert main(["data", "inspect", str(tmp_path / "[/b]missing.hdf5")]) == 2
    assert main(["envs", "show", "foo[red]bar"]) == 2
    err = capsys.readouterr().err
    assert "unknown task 'x[/nope]'" in err and "[/b]missing.hdf5: no such file" in err
    assert "'foo[red]bar'" in err and "Traceback" not in err
    assert main(["data", "inspect", str(tmp_path)]) == 2
    assert "a directory, not an HDF5 file" in capsys.readouterr().err


def test_seeds_out_of_range_are_refused_before_anything_is_written(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    task, big, out = "hopper-friction-0.5", "99999999999999999999999", str(tmp_path / "r")
    assert main(["data", "make", task, "--preset", "smoke", "--seed", "-3"]) == 2
    assert main(["dynamics", "train", "--task", task, "--preset", "smoke", "--seed", "-1"]) == 2
    assert main(["train", "--algo", "td3bc", "--task", task, "--seed", big, "--out", out]) == 2
    assert main(["train", "--algo", "td3bc", "--task", task, "--seeds", f"0,{big}", "--out", out]) == 2
    err = capsys.readouterr().err
    assert err.count("mobody: error:") == 4 and "Traceback" not in err and "1,000,000,000" in err
    assert not (tmp_path / "store").exists() and not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    ("command", "metavar"),
    [
        (["data", "make"], "TASK"),
        (["data", "import"], "FILE"),
        (["data", "inspect"], "FILE"),
        (["data", "validate"], "FILE"),
        (["envs", "show"], "TASK"),
        (["bench", "report"], "RESULTS"),
        (["dynamics", "eval"], "MODEL_OR_RUN"),
    ],
)
def test_positional_arguments_are_named_and_explained_in_help(capsys, command, metavar):
    with pytest.raises(SystemExit):
        main([*command, "--help"])
    text = capsys.readouterr().out
    usage = text.splitlines()[0].split()
    assert metavar in usage and "STR" not in usage  # named for what it is, not its type
    assert "command." not in text  # tyro's field path, shown when a positional has no help text


def test_overwrite_keeps_the_old_run_when_the_new_one_is_refused(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    run = tmp_path / "run"
    run.mkdir()
    old = json.dumps({"algo": "td3bc", "task": "hopper-friction-0.5", "algo_config": {}, "train": {}})
    (run / "config.json").write_text(old)
    (run / "metrics.jsonl").write_text("")
    base = ["train", "--algo", "mobody", "--task", "hopper-friction-0.5", "--preset", "smoke", "--overwrite"]
    # 3 target rows leave MOBODY's dynamics model no holdout: refused after the data is built,
    # before the previous run is removed
    assert main([*base, "--target-rows", "3", "--out", str(run)]) == 2
    assert "too few for the dynamics model's train/holdout split" in capsys.readouterr().err
    assert (run / "config.json").read_text() == old and (run / "metrics.jsonl").exists()
    assert main([*base, "--target-rows", "3", "--seeds", "0,1", "--out", str(tmp_path / "group")]) == 2
    assert not (tmp_path / "group").exists()  # no seed's directory is made
    blocked = tmp_path / "file"
    blocked.write_text("mine")
    assert (
        main(["train", "--algo", "td3bc", "--task", "hopper-friction-0.5", "--out", str(blocked / "r")]) == 2
    )
    assert "cannot be made" in capsys.readouterr().err and blocked.read_text() == "mine"


def test_a_runs_seed_does_not_choose_its_data(capsys, tmp_path, monkeypatch):
    """Every seed of a task trains on the preset's pair of data seed 0 (`mobody.data.pairs`): a
    seed changes initialisation and sampling, not the data; other data is trained on by name."""
    from pathlib import Path

    store = tmp_path / "store"
    monkeypatch.setenv("MOBODY_DATA", str(store))
    task = "hopper-friction-0.5"
    base = ["train", "--algo", "td3bc", "--task", task, "--preset", "smoke", "--steps", "100", "--seed", "3"]

    def trained_on(run: str) -> str:
        return Path(json.loads((tmp_path / run / "config.json").read_text())["data"]["target"]["path"]).name

    assert main([*base, "--out", str(tmp_path / "s3")]) == 0
    assert trained_on("s3") == "target-smoke-s0.hdf5"
    assert not list(store.rglob("*smoke-s3*"))  # no data of the run's own seed is built
    assert main([*base, "--data", "smoke-s3", "--out", str(tmp_path / "missing")]) == 2
    assert "no dataset pair named 'smoke-s3'" in capsys.readouterr().err
    assert main(["data", "make", task, "--preset", "smoke", "--seed", "3"]) == 0
    assert main([*base, "--data", "smoke-s3", "--out", str(tmp_path / "named")]) == 0
    assert trained_on("named") == "target-smoke-s3.hdf5"
