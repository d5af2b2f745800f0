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
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from mobody.algos.registry import ALGORITHMS
from mobody.bench.grid import Cell
from mobody.bench.results import ResultsDir, build_record
from mobody.errors import MobodyError
from mobody.locks import PARENT_ENV
from mobody.train import PRESETS, Run, describe_datasets, fresh_run_dir, has_latent_model, run_datasets

_RUNNING: set[subprocess.Popen] = set()
"""The cells' `mobody train` processes this process is waiting on (stopped on Ctrl-C)."""


@dataclasses.dataclass(frozen=True)
class GridOptions:
    """How every cell of a grid is trained (the parts of `mobody train` a grid fixes)."""

    preset: str = "default"
    """Training preset of `mobody train` (default or smoke)."""
    data_preset: str = "medium"
    """Datasets built for a task that has none (medium, quick or smoke)."""
    data: str | None = None
    """Dataset pair in the store for every task (default: imported if present, else data_preset's)."""
    steps: int | None = None
    eval_every: int | None = None
    eval_episodes: int | None = None
    final_eval_episodes: int | None = None
    settings: tuple[str, ...] = ()
    """`algo.option=value` items for that algorithm's cells (`parse_settings`)."""
    per_seed_models: bool = False
    """Each seed trains its own pretrained models (dynamics, CVAEs, critics): every `*_seed`
    field of a cell's config is set to its seed (the paper's protocol); else all seeds of a task
    share one."""
    fqe_steps: int | None = None
    """Fitted-Q evaluation steps of each cell's final policy on the target data (`offline_value`
    in its record: offline model selection); None or 0: none."""
    model_mse_transitions: int | None = None
    """Target transitions of each MOBODY cell's final policy along which its dynamics model's MSE
    is measured (`model_mse` in its record; the paper's Table 3); None or 0: none."""


def check_settings(settings: tuple[str, ...], algos: list[str]) -> None:
    seen: dict[str, str] = {}
    for item in settings:
        key = item.partition("=")[0]
        option = key.replace("_", "-")
        if option in seen:
            raise MobodyError(f"--set gives {key} twice ({seen[option]!r} and {item!r}): keep one")
        seen[option] = item
        head = key.split(".", 1)[0]
        if "." not in key or head not in algos:
            raise MobodyError(
                f"--set {item!r}: expected ALGO.OPTION=VALUE with ALGO one of the grid's algorithms"
                f" ({', '.join(algos)}), e.g. mobody.dynamics.max-epochs=2"
            )


@dataclasses.dataclass
class Outcome:
    cell: Cell
    status: str  # done (skipped), ran, resumed, failed
    record: dict | None = None
    log_tail: str = ""
    wall_seconds: float = 0.0


BOOL_WORDS = {"true": True, "yes": True, "1": True, "false": False, "no": False, "0": False}


def _is_bool_option(config_class, option: str) -> bool:
    """Whether `option` (e.g. `cvae.steps`, dashes or underscores) names a bool field of the Config."""
    import typing

    cls = config_class
    parts = option.replace("-", "_").split(".")
    for i, part in enumerate(parts):
        fields = {f.name: f for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else {}
        if part not in fields:
            return False
        kind = typing.get_type_hints(cls).get(part)
        if i == len(parts) - 1:
            return kind is bool
        cls = kind
    return False


def parse_settings(algo_name: str, settings: tuple[str, ...]):
    """The algorithm's default Config with this grid's `ALGO.OPTION=VALUE` items for it applied,
    parsed once, on the algorithm's own Config (the same option names as `mobody train --ALGO.*`)."""
    import contextlib
    import io

    import tyro

    config_class = ALGORITHMS[algo_name].Config
    args = []
    for item in settings:
        key, _, value = item.partition("=")
        head, _, option = key.partition(".")
        if head == algo_name:
            if _is_bool_option(config_class, option) and value.lower() in BOOL_WORDS:
                # a flag: tyro spells it --option / --no-option (the last dotted part negated)
                prefix, _, name = option.rpartition(".")
                negated = f"{prefix}.no-{name}" if prefix else f"no-{name}"
                args += [f"--{option}" if BOOL_WORDS[value.lower()] else f"--{negated}"]
            else:
                args += [f"--{option}", value] if value != "" else [f"--{option}"]
    if not args:
        return config_class()
    stderr = io.StringIO()
    try:
        with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(io.StringIO()):
            return tyro.cli(config_class, args=args, default=config_class(), prog=f"--set {algo_name}.*")
    except SystemExit:
        lines = [line.strip(" │╭╮╰╯─") for line in stderr.getvalue().splitlines()]
        message = " ".join(line for line in lines if line and "usage" not in line.lower())
        shown = " ".join(i for i in settings if i.startswith(f"{algo_name}."))
        raise MobodyError(f"bad --set for {algo_name} ({shown}): {message[:400]}") from None
    except (ValueError, MobodyError) as error:  # a Config's own validation
        raise MobodyError(f"bad --set for {algo_name}: {error}") from None


def cell_configs(algos: list[str], options: GridOptions) -> dict[str, object]:
    """Each algorithm's resolved Config for this grid (settings applied, then the preset)."""
    check_settings(options.settings, algos)
    preset = PRESETS[options.preset]
    return {a: preset.algo_config(ALGORITHMS[a], parse_settings(a, options.settings)) for a in algos}


def model_seeded(config, seed: int):
    """`config` with every `*_seed` field (the seed of a pretrained artifact: MOBODY's and MOPO's
    `dynamics_seed`, BOSA's `cvae_seed`, REAG's `returns_seed`) set to `seed`."""
    changes = {f.name: seed for f in dataclasses.fields(config) if f.name.endswith("_seed")}
    return dataclasses.replace(config, **changes)


def configs_of(cells: list[Cell], options: GridOptions):
    """cell -> its resolved Config: the grid's `--set` items and the cell's sweep point parsed on
    the algorithm's Config (every point validated here, before anything runs), then the preset,
    the task's defaults (`for_task`) and the per-seed model seeds. A sweep may not also `--set`
    the option it sweeps."""
    algos = list(dict.fromkeys(c.algo for c in cells))
    check_settings(options.settings, algos)
    preset = PRESETS[options.preset]
    resolved = {}
    for cell in cells:
        key = (cell.algo, cell.variant)
        if key in resolved:
            continue
        own = (i for i in options.settings if i.startswith(f"{cell.algo}."))
        fixed = {i.partition("=")[0].replace("_", "-") for i in own}
        swept = {i.partition("=")[0] for i in cell.settings()}
        if fixed & swept:
            raise MobodyError(f"--set and --sweep both give {', '.join(sorted(fixed & swept))}")
        settings = options.settings + cell.settings()
        resolved[key] = preset.algo_config(ALGORITHMS[cell.algo], parse_settings(cell.algo, settings))

    def config_of(cell: Cell):
        # the task's defaults too (REAG's episode length), as the run resolves them, so the
        # artifacts trained before the cells start have the keys the cells look up
        config = ALGORITHMS[cell.algo].for_task(resolved[(cell.algo, cell.variant)], cell.task)
        return model_seeded(config, cell.seed) if options.per_seed_models else config

    return config_of


def train_config(cell: Cell, options: GridOptions, config):
    """A cell's TrainConfig (`config`: its algorithm's resolved Config)."""
    counts = {name: getattr(options, name) for name in ("steps", "eval_every", "eval_episodes")}
    train = PRESETS[options.preset].train_config(
        cell.seed, final_eval_episodes=options.final_eval_episodes, **counts
    )
    extra = {"fqe_steps": options.fqe_steps, "target_rows": cell.target_rows}
    if has_latent_model(ALGORITHMS[cell.algo], config):  # the MSE is of that model
        extra["model_mse_transitions"] = options.model_mse_transitions
    return dataclasses.replace(train, **{name: value for name, value in extra.items() if value})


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
        with open(pointer, "ab") as log:
            log.write(f"$ {' '.join(command)}\n(one seed group: the output is in {log_path})\n".encode())
    env = dict(os.environ, PYTHONUNBUFFERED="1", COLUMNS="120")
    with open(log_path, "ab") as log:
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


def cell_progress(log_path: Path) -> tuple[int, int] | None:
    """(step, total) from the last `step X/Y` line of a cell's log."""
    for line in reversed(_tail(log_path, 4096).splitlines()):
        if line.startswith("step ") and "/" in line:
            try:
                done, total = line.split()[1].split("/")
                return int(done), int(total)
            except ValueError:
                return None
    return None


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
        if console is not None:
            console.print(f"datasets for {task}", highlight=False)
        bars = phase_bars(console) if console is not None else contextlib.nullcontext(None)
        with bars as reporter:
            datasets = training_pair(task, options.data_preset, name=options.data, reporter=reporter)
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
) -> list[Outcome]:
    """Train every cell not yet done; the outcome of each cell, in grid order.

    Everything is validated (algorithms, settings, backend) before anything is written. A fresh
    cell's run directory (its config.json) is written here, from the resolved configs, and every
    cell then runs as `mobody train --resume` of its directory; with `group_seeds`, the pending
    seeds of one algorithm, variant and task run as one such process (`seed_groups`).
    """
    if not cells:
        raise MobodyError("the grid has no cells")
    if backend not in ("local", "ray"):
        raise MobodyError(f"unknown backend {backend!r} (local or ray)")
    if backend == "ray":
        _import_ray()  # missing: refused before anything is built or written
        if not cpus_per_cell > 0:
            raise MobodyError(f"--cpus-per-cell must be positive, not {cpus_per_cell}")
    if len(set(cells)) != len(cells):
        raise MobodyError("the grid names a cell twice")
    if Path(root).exists() and not Path(root).is_dir():
        raise MobodyError(f"{root} is a file, not a results directory: choose another --out")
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
    data_names, datasets = prepare(pending, config_of, options, console)
    with results.lock():
        results.check_options(options)  # again, now that no other driver can write it
        results.write_options(options)
        data_info = {}  # checksums hash every row: once per task (and target cut), not per cell
        for cell in (c for c in pending if results.state(c) == "fresh"):
            config = config_of(cell)
            train = train_config(cell, options, config)
            rows = run_datasets(datasets[cell.task], train)
            if (cell.task, cell.target_rows) not in data_info:
                data_info[(cell.task, cell.target_rows)] = describe_datasets(rows)
            run_dir = fresh_run_dir(results.run_dir(cell), overwrite=True)
            info = data_info[(cell.task, cell.target_rows)]
            Run(run_dir, cell.algo, cell.task, config, train, rows, info).create()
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

        if backend == "local":
            _run_local(jobs, workers or default_workers(), results, console, finished)
        else:
            _run_ray(jobs, address, cpus_per_cell, console, finished)
    return [outcomes[c] for c in cells]


def default_workers() -> int:
    """Cells at once on this machine: one per two cores (each JAX process also uses a second thread)."""
    return max(1, (os.cpu_count() or 1) // 2)


def _run_local(jobs: dict, workers: int, results: ResultsDir, console, on_finish) -> None:
    finished = {}
    with concurrent.futures.ThreadPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(execute, group, *job): group for group, job in jobs.items()}
        try:
            if console is None:
                for future in concurrent.futures.as_completed(futures):
                    finished[futures[future]] = future.result()
                    _each_cell(futures[future], finished[futures[future]], on_finish)
            else:
                _watch(futures, finished, results, console, on_finish)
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


def _job_name(group: tuple[Cell, ...]) -> str:
    if len(group) == 1:
        return group[0].name
    return f"{group[0].name.removesuffix(f'-s{group[0].seed}')}-s{','.join(str(c.seed) for c in group)}"


def _watch(futures: dict, finished: dict, results: ResultsDir, console, on_finish) -> None:
    """Progress bars (the grid, and each running job from its log) until every job is done."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    columns = (TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[info]}"))
    cells = sum(len(group) for group in futures.values())
    with Progress(*columns, TimeElapsedColumn(), console=console) as progress:
        overall = progress.add_task(f"grid ({cells} cells)", total=cells, info="")
        bars: dict[tuple[Cell, ...], int] = {}
        while len(finished) < len(futures):
            for future, group in futures.items():
                if group in finished:
                    continue
                if future.done():
                    finished[group] = future.result()
                    _each_cell(group, finished[group], on_finish)
                    if group in bars:
                        progress.remove_task(bars.pop(group))
                    for cell, answer in zip(group, finished[group], strict=True):
                        console.print(f"{cell.name}: {_score_text(answer)}", highlight=False)
                    progress.advance(overall, len(group))
                elif future.running():
                    seen = cell_progress(results.log_path(group[0]))
                    if group not in bars:
                        bars[group] = progress.add_task(f"  {_job_name(group)}", total=None, info="starting")
                    if seen is not None:
                        info = f"{seen[0]}/{seen[1]}"
                        progress.update(bars[group], completed=seen[0], total=seen[1], info=info)
            time.sleep(0.5)


def _score_text(answer: dict) -> str:
    record = answer["record"]
    return f"score {record['final_score']:.1f}" if record is not None else "FAILED"


def _import_ray():
    try:
        import ray
    except ImportError:
        raise MobodyError("the ray backend needs Ray: pip install 'mobody[ray]'") from None
    return ray


def _run_ray(jobs: dict, address: str | None, cpus_per_cell: float, console, on_finish) -> None:
    ray = _import_ray()
    if not ray.is_initialized():
        ray.init(address=address, log_to_driver=False)
    remote = ray.remote(num_cpus=cpus_per_cell)(execute)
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
                console.print(f"[{done}/{cells}] {cell.name}: {_score_text(answer)}", highlight=False)
