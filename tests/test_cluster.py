"""Grids beyond one machine: GPU shares per cell (local and Ray backends), the cluster contract
checked before any cell starts, and a Ray grid that survives a lost node (slow)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from mobody.bench import backends
from mobody.bench.grid import Cell
from mobody.errors import MobodyError

TASK = "hopper-gravity-2.0"

# a stand-in for `mobody train`: prints the GPU settings its process got, and when it ran
PRINT_ENV = (
    "import os, time; start = time.time(); time.sleep(0.6); "
    "print('env', os.environ.get('CUDA_VISIBLE_DEVICES'), os.environ.get('XLA_PYTHON_CLIENT_MEM_FRACTION'),"
    " start, time.time())"
)


def printing_jobs(tmp_path: Path, count: int) -> dict:
    jobs = {}
    for seed in range(count):
        cell = Cell("td3bc", TASK, seed)
        run_dir = tmp_path / f"run{seed}"
        run_dir.mkdir()
        jobs[(cell,)] = ([sys.executable, "-c", PRINT_ENV], [str(run_dir)], [str(tmp_path / f"log{seed}")])
    return jobs


def seen(tmp_path: Path, count: int) -> list[tuple[str, str, float, float]]:
    out = []
    for seed in range(count):
        line = next(x for x in (tmp_path / f"log{seed}").read_text().splitlines() if x.startswith("env "))
        _, device, fraction, start, end = line.split()
        out.append((device, fraction, float(start), float(end)))
    return out


def most_at_once(intervals: list[tuple[float, float]]) -> int:
    events = sorted([(s, 1) for s, _ in intervals] + [(e, -1) for _, e in intervals])
    now = peak = 0
    for _, step in events:
        now += step
        peak = max(peak, now)
    return peak


def test_gpu_share_settings_and_refusals(monkeypatch):
    assert backends.cell_env(0.0) == {}
    assert backends.cell_env(0.25, "3") == {
        "XLA_PYTHON_CLIENT_MEM_FRACTION": "0.225",
        "CUDA_VISIBLE_DEVICES": "3",
    }
    assert backends.cell_env(1.0) == {"XLA_PYTHON_CLIENT_MEM_FRACTION": "0.9"}
    for bad in (-0.5, 1.5, float("nan"), float("inf")):
        with pytest.raises(MobodyError, match="gpus-per-cell"):
            backends.check_gpus_per_cell(bad)
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "2, 5")
    assert backends.visible_gpus() == ["2", "5"]
    slots = backends.GpuSlots(backends.visible_gpus(), 0.3)
    assert (slots.per_device, slots.size) == (3, 6)
    assert [slots.take() for _ in range(6)] == ["2", "5"] * 3  # round-robin over the devices
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
    with pytest.raises(MobodyError, match="no GPU is visible"):
        backends.GpuSlots(backends.visible_gpus(), 0.5)


def test_a_grid_asking_for_gpus_where_none_is_visible_is_refused_before_writing(tmp_path, monkeypatch):
    from mobody.bench.options import GridOptions
    from mobody.bench.runner import run_grid

    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
    with pytest.raises(MobodyError, match="no GPU is visible"):
        run_grid(tmp_path / "out", [Cell("td3bc", TASK, 0)], GridOptions(preset="smoke"), gpus_per_cell=0.5)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(("share", "fraction", "per_device"), [(0.5, "0.45", 2), (1.0, "0.9", 1)])
def test_local_cells_get_a_device_and_a_memory_limit_matching_their_share(
    tmp_path, monkeypatch, share, fraction, per_device
):
    """What each cell's process reads from its environment: its device among the visible ones and
    its memory fraction; never more processes on one device than its shares."""
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0,1")
    jobs = printing_jobs(tmp_path, 6)
    backends.run_local(jobs, backends.execute, 6, None, lambda cell, answer: None, share)
    rows = seen(tmp_path, 6)
    assert {fraction_seen for _, fraction_seen, _, _ in rows} == {fraction}
    assert sorted({device for device, _, _, _ in rows}) == ["0", "1"]  # both devices get cells
    for device in ("0", "1"):
        on_it = [(start, end) for d, _, start, end in rows if d == device]
        assert most_at_once(on_it) <= per_device  # never more at once than the device's shares
    assert "# environment: CUDA_VISIBLE_DEVICES=" in (tmp_path / "log0").read_text()


def test_ray_cells_get_rays_device_and_the_memory_limit(tmp_path):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, num_gpus=2, include_dashboard=False)  # logical GPUs: Ray sets the devices
    try:
        jobs = printing_jobs(tmp_path, 4)
        answers = []
        backends.run_ray(jobs, backends.execute, None, 0.5, None, lambda c, a: answers.append(a), 0.5)
    finally:
        ray.shutdown()
    rows = seen(tmp_path, 4)
    assert len(answers) == 4
    assert {fraction for _, fraction, _, _ in rows} == {"0.45"}
    assert {device for device, _, _, _ in rows} <= {"0", "1"}


def test_a_node_report_names_what_it_cannot_see_or_run(tmp_path):
    from mobody.bench.cluster import TOKEN_PREFIX, node_report
    from mobody.versions import code_fingerprint

    store, results = tmp_path / "store", tmp_path / "results"
    for root in (store, results):
        root.mkdir()
    (store / (TOKEN_PREFIX + "abc")).write_text("abc")
    paths = {"data store": str(store), "results directory": str(results)}
    report = node_report(paths, "abc", code_fingerprint())
    assert report["problems"] == [f"cannot see the results directory {results}"]
    (results / (TOKEN_PREFIX + "abc")).write_text("abc")
    assert node_report(paths, "abc", code_fingerprint())["problems"] == []
    assert node_report(paths, "abc", "0" * 64)["problems"] == [
        "runs another mobody (its code differs from the driver's)"
    ]


def test_the_cluster_check_passes_a_node_that_sees_everything_and_cleans_up(tmp_path):
    """(The refusal of a node that cannot see the store needs a second node: the slow test below.)"""
    ray = pytest.importorskip("ray")
    from mobody.bench.cluster import TOKEN_PREFIX, check_cluster

    ray.init(num_cpus=1, include_dashboard=False)
    try:
        assert check_cluster(ray, tmp_path / "store", tmp_path / "results") == 1
    finally:
        ray.shutdown()
    leftovers = [p for root in ("store", "results") for p in (tmp_path / root).glob(TOKEN_PREFIX + "*")]
    assert leftovers == []


@pytest.mark.slow
def test_a_two_node_ray_grid_survives_a_lost_node_and_refuses_a_blind_one(tmp_path):
    """`scripts/ray_cluster_check.py` (about 10 minutes on 2 cores): a real head and worker node on
    this machine; the worker node killed mid-grid; a worker node that cannot see the store."""
    pytest.importorskip("ray")
    import subprocess

    script = Path(__file__).parent.parent / "scripts" / "ray_cluster_check.py"
    answer = subprocess.run(
        [sys.executable, str(script), "--work", str(tmp_path / "work")], capture_output=True, text=True
    )
    assert answer.returncode == 0, answer.stdout + answer.stderr[-3000:]
    assert "| lost-node | yes |" in answer.stdout and "| blind-node | yes |" in answer.stdout
