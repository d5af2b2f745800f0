"""`mobody bench speed` and `bench cost` print what the targets are measured with."""

from __future__ import annotations

import json

import pytest

from mobody.cli import main


def test_bench_speed_json_line(capsys):
    assert (
        main(["bench", "speed", "--algo", "td3bc", "--task", "hopper-gravity-0.5", "--steps", "20", "--json"])
        == 0
    )
    result = json.loads(capsys.readouterr().out.strip())
    assert {"algo", "obs_dim", "act_dim", "batch", "steps_per_sec"} <= set(result)
    assert (result["obs_dim"], result["act_dim"], result["batch"]) == (11, 3, 256)
    assert result["steps"] == 20 and result["steps_per_sec"] > 0


@pytest.mark.slow  # REAG's windows in bench speed; bench speed stays tested on td3bc
def test_bench_speed_of_reag_windows_on_untrained_labels(capsys):
    argv = ["bench", "speed", "--algo", "reag", "--task", "hopper-gravity-0.5", "--steps", "10", "--json"]
    assert main(argv) == 0
    result = json.loads(capsys.readouterr().out.strip())
    assert result["batch"] == 64 and result["steps"] == 10 and result["steps_per_sec"] > 0


def test_bench_cost_reports_memory_and_eval_share(capsys):
    argv = ["bench", "cost", "--algo", "td3bc", "--task", "hopper-gravity-0.5", "--steps", "10"]
    assert main(argv + ["--source-rows", "3000", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip())
    assert result["source_rows"] == 3000 and result["max_rss_mb"] > 0
    assert 0 < result["eval_share"] < 1


def test_bench_rejects_unknown_algo(capsys):
    assert main(["bench", "speed", "--algo", "sac2"]) == 2
    assert main(["bench", "speed", "--algo", "td3bc", "--all"]) == 2  # --all measures every one
    assert "mobody: error:" in capsys.readouterr().err


def test_bench_speed_sac_and_collect(capsys):
    assert (
        main(["bench", "speed", "--algo", "sac", "--task", "hopper-gravity-0.5", "--steps", "10", "--json"])
        == 0
    )
    assert json.loads(capsys.readouterr().out.strip())["algo"] == "sac"
    argv = [
        "bench",
        "collect",
        "--task",
        "hopper-gravity-0.5",
        "--transitions",
        "500",
        "--num-envs",
        "2",
        "--json",
    ]
    assert main(argv) == 0
    result = json.loads(capsys.readouterr().out.strip())
    assert result["transitions"] == 500 and result["steps_per_sec"] > 0


def test_bench_speed_next_to_a_comparator(tmp_path, capsys):
    # a stand-in for shared/bench/torch_policy_step.py: checks its arguments, prints one JSON line
    script = tmp_path / "comparator.py"
    script.write_text(
        "import json, sys\n"
        "algo, obs, act, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])\n"
        "assert (algo, obs, act) == ('td3bc', 11, 3) and steps >= 200\n"
        "print(json.dumps({'steps_per_sec': 4.0}))\n"
    )
    argv = ["bench", "speed", "--algo", "td3bc", "--task", "hopper-gravity-0.5", "--steps", "20"]
    assert main(argv + ["--torch-script", str(script), "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip())
    assert result["torch_steps_per_sec"] == 4.0
    assert result["ratio"] == result["steps_per_sec"] / 4.0
    script.write_text("raise SystemExit('no torch here')\n")
    assert main(argv + ["--torch-script", str(script)]) == 2
    assert "no torch here" in capsys.readouterr().err


def test_bench_dynamics_json_line(capsys):
    argv = ["bench", "dynamics", "--model", "gaussian", "--task", "hopper-gravity-0.5", "--steps", "3"]
    assert main(argv + ["--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip())
    assert (result["model"], result["obs_dim"], result["act_dim"]) == ("gaussian", 11, 3)
    assert result["steps_per_sec"] > 0
    assert main(["bench", "dynamics", "--model", "gaussian", "--torch-script", "no-such.py"]) == 2


def test_bench_dynamics_runs_each_comparator_form_in_one_go(tmp_path, capsys):
    # a stand-in for the torch scripts: records its call structure in its answer
    script = tmp_path / "comparator.py"
    script.write_text(
        "import json, sys\n"
        "obs, act, steps = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])\n"
        "mode = sys.argv[4] if len(sys.argv) > 4 else 'one'\n"
        "assert (obs, act) == (11, 3) and steps >= 20\n"
        "print(json.dumps({'steps_per_sec': {'lean': 2.0, 'authors': 1.0, 'one': 4.0}[mode]}))\n"
    )
    argv = [
        "bench",
        "dynamics",
        "--task",
        "hopper-gravity-0.5",
        "--steps",
        "3",
        "--torch-script",
        str(script),
    ]
    assert main(argv + ["--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip())
    assert set(result["torch"]) == {"lean", "authors"}
    assert result["torch"]["authors"]["ratio"] == pytest.approx(result["steps_per_sec"] / 1.0)
    assert result["torch"]["lean"]["ratio"] == pytest.approx(result["steps_per_sec"] / 2.0)
    assert main(argv + ["--torch-mode", "authors", "--json"]) == 0
    assert set(json.loads(capsys.readouterr().out.strip())["torch"]) == {"authors"}
    assert main(argv + ["--model", "gaussian", "--json"]) == 0
    gaussian = json.loads(capsys.readouterr().out.strip())
    assert gaussian["torch"]["offlinerl_kit"]["steps_per_sec"] == 4.0
