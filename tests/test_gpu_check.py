"""The GPU check's CPU rehearsal: every phase of scripts/gpu_check.py at smoke sizes."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "gpu_check.py"


def load_script():
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow  # the GPU script's CPU rehearsal: 100 s, run before a GPU session
def test_the_gpu_check_stops_on_time_then_continues_to_the_end(tmp_path, monkeypatch):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "user-store"))  # never written by the check
    gpu_check = load_script()
    out, runs = tmp_path / "out", tmp_path / "runs"
    base = [str(out), "--smoke", "--task", "hopper-gravity-0.5", "--seeds", "0,1", "--steps", "300"]
    base += ["--eval-every", "100", "--runs", str(runs), "--store", str(tmp_path / "store")]
    # a budget already spent: one dynamics epoch, one policy chunk, then a report
    assert gpu_check.main(base + ["--budget-s", "0.001"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["machine"]["backend"] == "cpu" and report["phases"]["data"]["rows"]["target"] == 500
    dynamics = report["phases"]["dynamics"]
    assert dynamics["status"] == "trained" and dynamics["epochs"] == 1  # smoke: 1 epoch at most anyway
    policy = report["phases"]["policy"]
    assert policy["finished"] is False and policy["steps_done"] == 100 and policy["seeds"] == [0, 1]
    assert "lower bound" in policy["rate_basis"] and policy["steps_per_second_per_seed"] > 0
    assert (runs / "s1" / "checkpoints" / "100").is_dir()
    assert "stopped on time" in (out / "report.md").read_text()
    # a second try continues the runs (and loads the model): to the end, with a rate and a forecast
    assert gpu_check.main(base + ["--budget-s", "600"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["phases"]["dynamics"]["status"] == "cached"
    policy = report["phases"]["policy"]
    assert policy["finished"] is True and policy["steps_done"] == 300
    assert policy["steps_per_second_per_seed"] > 0 and policy["hours_for_all_steps"] > 0
    assert policy["rate_basis"] == "steps 200-300"
    assert set(policy["final_score"]) == {"s0", "s1"}
    lines = (out / "metrics-s1.jsonl").read_text().splitlines()
    assert [json.loads(line)["step"] for line in lines] == [0, 100, 200, 300]
    assert (tmp_path / "store" / "dynamics").is_dir() and not (tmp_path / "user-store").exists()


def test_early_stopping_ends_at_its_deadline():
    import time

    import numpy as np

    from mobody.dynamics.fitting import EarlyStopping

    stopping = EarlyStopping(2, 0.01, 5, None, deadline=time.perf_counter() + 3600)
    stopping.update(np.array([1.0, 1.0]))
    assert stopping.stop_reason() is None
    stopping.deadline = time.perf_counter() - 1
    assert stopping.stop_reason() == "time_limit"
    stopping.since_update = 5
    assert stopping.stop_reason() == "early_stop"  # a real stop is named as such
