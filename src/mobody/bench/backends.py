"""Running a grid's jobs: each job is one `mobody train --resume` process of its cells' run
directories (one cell, or a seed group's), run to the end by `execute`; the local backend runs
`workers` of them at once in threads, the Ray backend submits each as a task that reserves
`cpus_per_cell` CPUs. Both hand each job's answers (per cell its record, or its log's tail) to the
driver as the job ends.
"""

from __future__ import annotations

import concurrent.futures
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from mobody.bench.grid import Cell
from mobody.bench.results import build_record
from mobody.bench.watch import score_text, watch
from mobody.errors import MobodyError
from mobody.locks import PARENT_ENV, open_append

_RUNNING: set[subprocess.Popen] = set()
"""The cells' `mobody train` processes this process is waiting on (stopped on Ctrl-C)."""


def seed_groups(cells: list[Cell], group_seeds: bool) -> list[tuple[Cell, ...]]:
    """The cells of each `mobody train` process, in grid order: one cell each, or with
    `group_seeds` every seed of one algorithm, variant, task and target cut together (a
    `SeedGroup`: the chunk vmapped over the seeds, one compilation for all of them)."""
    if not group_seeds:
        return [(cell,) for cell in cells]
    groups: dict[tuple, list[Cell]] = {}
    for cell in cells:
        groups.setdefault((cell.algo, cell.variant, cell.task, cell.target_rows), []).append(cell)
    return [tuple(group) for group in groups.values()]


def train_command(run_dirs: list[Path], data_name: str) -> list[str]:
    """A job's process: `mobody train --resume` of the run directories the runner wrote (several:
    one seed group)."""
    return [sys.executable, "-m", "mobody.cli", "train", "--resume", *map(str, run_dirs), "--data", data_name]


def execute(cells: tuple[Cell, ...], command: list[str], run_dirs: list[str], logs: list[str]) -> list[dict]:
    """Run one job's `mobody train` to the end; per cell its record, or the tail of the log on
    failure. The output goes to the first cell's log; a seed group's other logs point to it.

    Runs wherever it is called: a local worker thread or a Ray worker node.
    """
    start = time.perf_counter()
    log_path = logs[0]
    for path in logs:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
    for pointer in logs[1:]:
        with open_append(pointer, binary=True) as log:
            log.write(f"$ {' '.join(command)}\n(one seed group: the output is in {log_path})\n".encode())
    env = dict(os.environ, PYTHONUNBUFFERED="1", COLUMNS="120")
    with open_append(log_path, binary=True) as log:
        log.write(f"$ {' '.join(command)}\n".encode())
        log.flush()
        # the cell dies with this process (`mobody.cli.follow_parent`): a driver killed with -9
        # leaves no cell training unsupervised; the cell resumes on the next `bench run`
        env[PARENT_ENV] = str(os.getpid())
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env)
        _RUNNING.add(process)
        try:
            rc = process.wait()
        finally:
            _RUNNING.discard(process)
    wall = time.perf_counter() - start
    answers = []
    for cell, run_dir in zip(cells, run_dirs, strict=True):
        if rc == 0 and (Path(run_dir) / "result.json").exists():
            answers.append({"rc": 0, "record": build_record(cell, Path(run_dir), wall), "wall": wall})
        else:
            answers.append({"rc": rc, "record": None, "log_tail": _tail(log_path, 1500), "wall": wall})
    return answers


def _tail(path: str | os.PathLike, size: int) -> str:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - size))
            return f.read().decode(errors="replace")
    except OSError:
        return ""


def default_workers() -> int:
    """Cells at once on this machine: one per two cores (each JAX process also uses a second thread)."""
    return max(1, (os.cpu_count() or 1) // 2)


def run_local(jobs: dict, run_job, workers: int, console, on_finish) -> None:
    """Run every job (group -> `execute`'s arguments after the group) with `run_job` (`execute`),
    `workers` at once; `on_finish(cell, answer)` for each cell as its job ends. Ctrl-C: queued jobs
    never start, running ones get SIGINT."""
    finished = {}
    with concurrent.futures.ThreadPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(run_job, group, *job): group for group, job in jobs.items()}
        try:
            if console is None:
                for future in concurrent.futures.as_completed(futures):
                    finished[futures[future]] = future.result()
                    _each_cell(futures[future], finished[futures[future]], on_finish)
            else:

                def run_dirs_of(group: tuple[Cell, ...]) -> list[Path]:
                    return [Path(run_dir) for run_dir in jobs[group][1]]

                def on_done(group: tuple[Cell, ...], answers: list[dict]) -> None:
                    _each_cell(group, answers, on_finish)

                watch(futures, finished, run_dirs_of, console, on_done)
        except KeyboardInterrupt:
            # queued cells never start; running ones stop (their checkpoints stay for a resume)
            for future in futures:
                future.cancel()
            for process in list(_RUNNING):
                process.send_signal(signal.SIGINT)
            raise


def _each_cell(group: tuple[Cell, ...], answers: list[dict], on_finish) -> None:
    for cell, answer in zip(group, answers, strict=True):
        on_finish(cell, answer)


def import_ray():
    try:
        import ray
    except ImportError:
        raise MobodyError("the ray backend needs Ray: pip install 'mobody[ray]'") from None
    return ray


def run_ray(jobs: dict, run_job, address: str | None, cpus_per_cell: float, console, on_finish) -> None:
    """Submit every job as a Ray task of `run_job` (`execute`) reserving `cpus_per_cell` CPUs;
    `on_finish(cell, answer)` for each cell as its task returns."""
    ray = import_ray()
    if not ray.is_initialized():
        ray.init(address=address, log_to_driver=False)
    remote = ray.remote(num_cpus=cpus_per_cell)(run_job)
    futures = {remote.remote(group, *job): group for group, job in jobs.items()}
    cells, done = sum(len(group) for group in jobs), 0
    while futures:
        ready, _ = ray.wait(list(futures), num_returns=1)
        group = futures.pop(ready[0])
        answers = ray.get(ready[0])
        _each_cell(group, answers, on_finish)
        for cell, answer in zip(group, answers, strict=True):
            done += 1
            if console is not None:
                console.print(f"[{done}/{cells}] {cell.name}: {score_text(answer)}", highlight=False)
