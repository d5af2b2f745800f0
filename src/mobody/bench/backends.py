"""Running a grid's jobs: each job is one `mobody train --resume` process of its cells' run
directories (one cell, or a seed group's: one job, one unit of scheduling), run to the end by
`execute`; the local backend runs `workers` of them at once in threads, the Ray backend submits
each as a task that reserves `cpus_per_cell` CPUs (and `gpus_per_cell` GPUs), retried from its
last checkpoint when its worker or node dies. Both hand each job's answers (per cell its record,
or its log's tail) to the driver as the job ends.

GPUs: a job with a share F of a GPU gets `XLA_PYTHON_CLIENT_MEM_FRACTION` = 0.9 F (JAX then
preallocates that part of the device and no more, so 1 / F processes fit on one GPU); the local
backend also picks its device (`CUDA_VISIBLE_DEVICES`), floor(1 / F) jobs per visible GPU, and Ray
picks it for its tasks.
"""

from __future__ import annotations

import concurrent.futures
import math
import os
import queue
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from mobody.bench.grid import Cell
from mobody.bench.results import build_record
from mobody.bench.watch import score_text, watch
from mobody.errors import MobodyError
from mobody.locks import PARENT_ENV, open_append, wait_for_release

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


GPU_MEMORY_SHARE = 0.9
"""Of a job's share of a GPU, the part its JAX process preallocates (the rest: CUDA's contexts)."""

CELL_RETRIES = 3
"""Ray: times a job is run again (from its checkpoints) after its worker process or node dies."""

LOCK_RELEASE_SECONDS = 120.0
"""How long a job waits for its run directories' locks: a retried job's killed predecessor may
still be stopping (it holds them until its process is gone)."""


def check_gpus_per_cell(gpus_per_cell: float) -> None:
    if not (math.isfinite(gpus_per_cell) and 0.0 <= gpus_per_cell <= 1.0):
        raise MobodyError(
            f"--gpus-per-cell must be in [0, 1] (a share of one GPU: a cell runs on one device),"
            f" not {gpus_per_cell}"
        )


def cell_env(gpus_per_cell: float, device: str | None = None) -> dict[str, str]:
    """The environment a job's process gets for its share of a GPU (nothing without one)."""
    if gpus_per_cell <= 0.0:
        return {}
    env = {"XLA_PYTHON_CLIENT_MEM_FRACTION": f"{GPU_MEMORY_SHARE * gpus_per_cell:.4g}"}
    if device is not None:
        env["CUDA_VISIBLE_DEVICES"] = device
    return env


def visible_gpus() -> list[str]:
    """The GPUs this machine's processes may use: `CUDA_VISIBLE_DEVICES` where it is set, else
    those `nvidia-smi` lists (asked without starting JAX, which would take memory on each)."""
    given = os.environ.get("CUDA_VISIBLE_DEVICES")
    if given is not None:
        return [d.strip() for d in given.split(",") if d.strip() and d.strip() != "-1"]
    if shutil.which("nvidia-smi") is None:
        return []
    try:
        listed = subprocess.run(
            ["nvidia-smi", "--query-gpu=index", "--format=csv,noheader"],
            capture_output=True, text=True, timeout=30, check=True,
        ).stdout  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return []
    return [line.strip() for line in listed.splitlines() if line.strip()]


class GpuSlots:
    """The local backend's GPU shares: floor(1 / gpus_per_cell) jobs at once on each device,
    handed out round-robin (device 0, 1, ..., then 0 again)."""

    def __init__(self, devices: list[str], gpus_per_cell: float) -> None:
        if not devices:
            raise MobodyError(
                "--gpus-per-cell: no GPU is visible here (CUDA_VISIBLE_DEVICES is unset or empty, and"
                " nvidia-smi lists none)"
            )
        self.per_device = max(1, math.floor(1.0 / gpus_per_cell + 1e-9))
        self.size = self.per_device * len(devices)
        self._free: queue.Queue[str] = queue.Queue()
        for _ in range(self.per_device):
            for device in devices:
                self._free.put(device)

    def take(self) -> str:
        return self._free.get()

    def give_back(self, device: str) -> None:
        self._free.put(device)


def execute(
    cells: tuple[Cell, ...],
    command: list[str],
    run_dirs: list[str],
    logs: list[str],
    env_extra: dict | None = None,
) -> list[dict]:
    """Run one job's `mobody train` to the end; per cell its record, or the tail of the log on
    failure. The output goes to the first cell's log; a seed group's other logs point to it.
    `env_extra` (a GPU share's settings) goes into the process's environment and its log.

    Runs wherever it is called: a local worker thread or a Ray worker node.
    """
    start = time.perf_counter()
    for run_dir in run_dirs:  # a retried job: its killed predecessor lets go of the run first
        wait_for_release(Path(run_dir) / ".lock", LOCK_RELEASE_SECONDS)
    log_path = logs[0]
    for path in logs:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
    for pointer in logs[1:]:
        with open_append(pointer, binary=True) as log:
            log.write(f"$ {' '.join(command)}\n(one seed group: the output is in {log_path})\n".encode())
    env = dict(os.environ, PYTHONUNBUFFERED="1", COLUMNS="120") | (env_extra or {})
    with open_append(log_path, binary=True) as log:
        log.write(f"$ {' '.join(command)}\n".encode())
        if env_extra:
            log.write(
                f"# environment: {' '.join(f'{k}={v}' for k, v in sorted(env_extra.items()))}\n".encode()
            )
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


def run_local(jobs: dict, run_job, workers: int, console, on_finish, gpus_per_cell: float = 0.0) -> None:
    """Run every job (group -> `execute`'s arguments after the group) with `run_job` (`execute`),
    `workers` at once (with `gpus_per_cell`, each on a free share of a visible GPU: at most as
    many at once as there are shares); `on_finish(cell, answer)` for each cell as its job ends.
    Ctrl-C: queued jobs never start, running ones get SIGINT."""
    finished = {}
    slots = GpuSlots(visible_gpus(), gpus_per_cell) if gpus_per_cell > 0 else None

    def job(group, *arguments):
        if slots is None:
            return run_job(group, *arguments)
        device = slots.take()
        try:
            return run_job(group, *arguments, cell_env(gpus_per_cell, device))
        finally:
            slots.give_back(device)

    with concurrent.futures.ThreadPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(job, group, *arguments): group for group, arguments in jobs.items()}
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


def run_ray(
    jobs: dict,
    run_job,
    address: str | None,
    cpus_per_cell: float,
    console,
    on_finish,
    gpus_per_cell: float = 0.0,
    results_root: Path | None = None,
) -> None:
    """Submit every job as a Ray task of `run_job` (`execute`) reserving `cpus_per_cell` CPUs and
    `gpus_per_cell` GPUs (Ray sets the task's `CUDA_VISIBLE_DEVICES`), run again from its
    checkpoints up to `CELL_RETRIES` times when its worker or node dies; `on_finish(cell, answer)`
    for each cell as its task returns. First every node is checked against the cluster contract
    (`mobody.bench.cluster`: the driver's code, store and `results_root`); every cell uses the
    driver's store path."""
    from mobody.bench.cluster import check_cluster
    from mobody.data.store import data_dir

    ray = import_ray()
    if not ray.is_initialized():
        ray.init(address=address, log_to_driver=False)
    if results_root is not None:
        nodes = check_cluster(ray, data_dir(), Path(results_root))
        if console is not None:
            console.print(f"cluster check: {nodes} node(s) run this mobody and see the store and results")
    resources = {"num_cpus": cpus_per_cell} | ({"num_gpus": gpus_per_cell} if gpus_per_cell > 0 else {})
    remote = ray.remote(max_retries=CELL_RETRIES, retry_exceptions=False, **resources)(run_job)
    env = cell_env(gpus_per_cell) | {"MOBODY_DATA": str(data_dir())}
    futures = {remote.remote(group, *job, env): group for group, job in jobs.items()}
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
