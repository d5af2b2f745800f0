"""`mobody bench run`: train every cell of a grid, resumably, locally or on a Ray cluster.

The results directory's layout is `mobody.bench.results`. A cell with a record is done and
skipped; any other cell runs as `mobody train --resume` of its run directory: the runner
resolves each algorithm's config once (its `--set` items parsed on the algorithm's own Config,
then the preset), writes a fresh cell's config.json itself, and an interrupted cell continues
from its last checkpoint (which reproduces an uninterrupted run). Datasets, and the pretrained
artifacts the algorithms declare (dynamics models), are built once per task by the driver
before any cell starts (they are cached in the data store, keyed by content), so cells only
load them.

Each cell is one `mobody train` subprocess, or with `group_seeds` each seed group (the pending
seeds of one algorithm, variant and task: `mobody train --resume D1 D2 D3`, the chunk vmapped
over the seeds). The local backend runs `workers` of these jobs at once; the Ray backend submits
each as a task that needs `cpus_per_cell` CPUs, so the same grid spreads over a cluster. Ray
workers return the records to the driver, which writes them; with a shared file system (or
`$MOBODY_DATA` on one) workers also reuse the driver's datasets and models, otherwise they
rebuild them (deterministically, so with the same checksums).

The parts: `mobody.bench.options` (GridOptions, each cell's resolved configs), `mobody.bench.settings`
(the `--set` items read on an algorithm's Config), `mobody.bench.backends` (the jobs' processes,
local and Ray), `mobody.bench.watch` (the progress bars, from each cell's run directory); this
module validates a grid, prepares its datasets and models, writes the fresh cells' run directories
and runs the jobs (the parts' names are importable from here too).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from mobody.algos.registry import ALGORITHMS
from mobody.bench.backends import (
    GpuSlots,
    check_gpus_per_cell,
    default_workers,
    execute,
    import_ray,
    run_local,
    run_ray,
    seed_groups,
    train_command,
    visible_gpus,
)
from mobody.bench.grid import Cell
from mobody.bench.options import (
    GridOptions,
    cell_configs,
    check_settings,
    configs_of,
    model_seeded,
    train_config,
)
from mobody.bench.results import ResultsDir, check_results_dir
from mobody.bench.settings import parse_settings
from mobody.bench.watch import cell_progress
from mobody.errors import MobodyError
from mobody.train import Run, describe_datasets, fresh_run_dir, run_datasets

__all__ = [
    "GridOptions",
    "Outcome",
    "ResultsDir",
    "cell_configs",
    "cell_progress",
    "check_settings",
    "configs_of",
    "default_workers",
    "execute",
    "model_seeded",
    "parse_settings",
    "prepare",
    "run_grid",
    "seed_groups",
    "train_command",
    "train_config",
]


@dataclasses.dataclass
class Outcome:
    cell: Cell
    status: str  # done (skipped), ran, resumed, failed
    record: dict | None = None
    log_tail: str = ""
    wall_seconds: float = 0.0


def headed(reporter, task: str, console):
    """`reporter`, saying "datasets for TASK" before its first report: data found in the store
    prints nothing (a refusal that follows stays one line)."""
    if reporter is None:
        return None
    said = []

    def report(*args) -> None:
        if not said:
            said.append(True)
            console.print(f"datasets for {task}", highlight=False)
        reporter(*args)

    return report


def prepare(
    cells: list[Cell], config_of, options: GridOptions, console=None
) -> tuple[dict[str, str], dict[str, dict]]:
    """Build (or find) each task's datasets and every artifact its cells need (on the rows each
    cell trains on), once; the dataset pair names and the datasets of each task."""
    import contextlib

    from mobody.artifacts import check_trainable, obtain
    from mobody.data.pairs import training_pair
    from mobody.data.store import pair_name
    from mobody.progress import epoch_lines, phase_bars

    names, datasets_of = {}, {}
    done: set[Path] = set()
    for task in dict.fromkeys(c.task for c in cells):
        bars = phase_bars(console) if console is not None else contextlib.nullcontext(None)
        with bars as reporter:
            reporter = headed(reporter, task, console)
            datasets = training_pair(
                task, options.data_preset, name=options.data_for(task), reporter=reporter
            )
        names[task] = pair_name(datasets["target"].metadata["path"])
        datasets_of[task] = datasets
        task_cells = [c for c in cells if c.task == task]
        rows_of = {}
        for cell in task_cells:  # every cell's data checked before any (long) model training
            rows_of[cell] = run_datasets(datasets, train_config(cell, options, config_of(cell)))
            check_trainable(ALGORITHMS[cell.algo].artifacts(config_of(cell)), rows_of[cell])
        for cell in task_cells:
            rows = rows_of[cell]
            for artifact in ALGORITHMS[cell.algo].artifacts(config_of(cell)).values():
                path = artifact.cache_path(rows)
                if path in done:
                    continue
                label = f"{artifact.label} for {task}"
                if console is not None:
                    console.print(f"{label} (trained once, then cached)", highlight=False)
                progress = epoch_lines(console, label) if console is not None else None
                obtain(artifact, rows, progress, path=path)
                done.add(path)
    return names, datasets_of


def precheck(cell: Cell, config, train) -> None:
    """Refuse a cell whose configs cannot run whatever its data: too few target rows to draw a
    batch from, or a state and batch beyond the device's memory."""
    from mobody.algos.base import Spec
    from mobody.envs import get_task
    from mobody.train.datasets import MIN_DRAW_ROWS
    from mobody.train.memory import check_fits

    if train.target_rows is not None and train.target_rows < MIN_DRAW_ROWS:
        raise MobodyError(
            f"--target-rows {train.target_rows}: a run draws its batches from at least {MIN_DRAW_ROWS}"
        )
    robot = get_task(cell.task).robot_spec
    check_fits(
        ALGORITHMS[cell.algo], config, Spec(robot.obs_dim, robot.act_dim, train.steps, cell.task), cell.algo
    )


def run_grid(
    root: str | os.PathLike,
    cells: list[Cell],
    options: GridOptions,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    cpus_per_cell: float = 1.0,
    console=None,
    group_seeds: bool = False,
    gpus_per_cell: float = 0.0,
) -> list[Outcome]:
    """Train every cell not yet done; the outcome of each cell, in grid order.

    Everything is validated (algorithms, settings, backend) before anything is written. A fresh
    cell's run directory (its config.json) is written here, from the resolved configs, and every
    cell then runs as `mobody train --resume` of its directory; with `group_seeds`, the pending
    seeds of one algorithm, variant and task run as one such process (`seed_groups`). With
    `gpus_per_cell`, each process gets that share of a GPU (`mobody.bench.backends`); the local
    backend then runs as many at once as the visible GPUs have shares, unless `workers` says fewer.
    """
    if not cells:
        raise MobodyError("the grid has no cells")
    if backend not in ("local", "ray"):
        raise MobodyError(f"unknown backend {backend!r} (local or ray)")
    if backend == "ray":
        import_ray()  # missing: refused before anything is built or written
        if not cpus_per_cell > 0:
            raise MobodyError(f"--cpus-per-cell must be positive, not {cpus_per_cell}")
    check_gpus_per_cell(gpus_per_cell)
    gpu_slots = None
    if gpus_per_cell > 0 and backend == "local":
        gpu_slots = GpuSlots(visible_gpus(), gpus_per_cell).size  # no GPU here: refused now
    if len(set(cells)) != len(cells):
        raise MobodyError("the grid names a cell twice")
    if workers is not None and workers < 1:
        raise MobodyError(f"--workers must be at least 1, not {workers}")
    check_results_dir(Path(root))
    config_of = configs_of(cells, options)
    results = ResultsDir(root)
    results.check_options(options)
    if results.root.exists():
        with results.lock():  # another driver on this directory: refused before any work
            pass
    states = {cell: results.state(cell) for cell in cells}
    outcomes = {cell: Outcome(cell, "done") for cell, state in states.items() if state == "done"}
    pending = [cell for cell in cells if states[cell] != "done"]
    if not pending:
        return [outcomes[c] for c in cells]
    for cell in pending:  # what the configs alone refuse, before any data is built
        precheck(cell, config_of(cell), train_config(cell, options, config_of(cell)))
    data_names, datasets = prepare(pending, config_of, options, console)
    data_info = {}  # checksums hash every row: once per task (and target cut), not per cell
    fresh = {}
    for cell in (c for c in pending if states[c] == "fresh"):  # every run checked before any is written
        config = config_of(cell)
        train = train_config(cell, options, config)
        rows = run_datasets(datasets[cell.task], train)
        if (cell.task, cell.target_rows) not in data_info:
            data_info[(cell.task, cell.target_rows)] = describe_datasets(rows)
        info = data_info[(cell.task, cell.target_rows)]
        fresh[cell] = Run(results.run_dir(cell), cell.algo, cell.task, config, train, rows, info)
    with results.lock():
        results.check_options(options)  # again, now that no other driver can write it
        results.write_options(options)
        for cell, run in fresh.items():
            if results.state(cell) == "fresh":
                fresh_run_dir(results.run_dir(cell), overwrite=True)
                run.create()
        jobs = {
            group: (
                train_command([results.run_dir(c) for c in group], data_names[group[0].task]),
                [str(results.run_dir(c)) for c in group],
                [str(results.log_path(c)) for c in group],
            )
            for group in seed_groups(pending, group_seeds)
        }

        def finished(cell: Cell, answer: dict) -> None:
            """Record a cell the moment it ends (a killed driver keeps every finished cell)."""
            if answer["record"] is not None:
                results.write_record(answer["record"])
                status_word = "resumed" if states[cell] == "resume" else "ran"
                outcomes[cell] = Outcome(cell, status_word, answer["record"], wall_seconds=answer["wall"])
            else:
                outcomes[cell] = Outcome(cell, "failed", None, answer.get("log_tail", ""), answer["wall"])

        # `execute` as this module has it (a test may stand in for it here)
        if backend == "local":
            run_local(
                jobs, execute, workers or gpu_slots or default_workers(), console, finished, gpus_per_cell
            )
        else:
            run_ray(jobs, execute, address, cpus_per_cell, console, finished, gpus_per_cell, results.root)
    return [outcomes[c] for c in cells]
