"""`mobody bench run`: train every cell of a grid, resumably, locally or on a Ray cluster.

A results directory holds

    grid.json               the options every cell is trained with (checked on a rerun)
    runs/<cell>/            the cell's run directory (config.json, metrics.jsonl, checkpoints, result.json)
    logs/<cell>.log         the cell's `mobody train` output
    records/<cell>.json     one record per finished cell: config, versions, scores, curve, timings

A cell with a record is done and skipped; a cell whose run directory has a config.json was
interrupted and is resumed from its last checkpoint (`mobody train --resume`, which reproduces
an uninterrupted run); anything else starts fresh. Datasets, and the dynamics models of
model-based algorithms, are built once per task by the driver before any cell starts (they
are cached in the data store, keyed by content), so cells only load them.

Each cell is one `mobody train` subprocess. The local backend runs `workers` of them at once;
the Ray backend submits each as a task that needs `cpus_per_cell` CPUs, so the same grid
spreads over a cluster. Ray workers return the record to the driver, which writes it; with a
shared file system (or `$MOBODY_DATA` on one) workers also reuse the driver's datasets and
models, otherwise they rebuild them (deterministically, so with the same checksums).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from mobody.bench.grid import Cell
from mobody.data.store import atomic_path
from mobody.errors import MobodyError

GRID_FORMAT = 1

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
    """`algo.option=value` items, passed as `--algo.option value` to that algorithm's cells."""

    def overrides(self) -> list[str]:
        args = []
        for name in ("steps", "eval_every", "eval_episodes", "final_eval_episodes"):
            value = getattr(self, name)
            if value is not None:
                args += [f"--{name.replace('_', '-')}", str(value)]
        return args

    def algo_args(self, algo: str) -> list[str]:
        args = []
        for item in self.settings:
            key, _, value = item.partition("=")
            if key.split(".", 1)[0] == algo:
                args += [f"--{key}", value] if value != "" else [f"--{key}"]
        return args


def check_settings(settings: tuple[str, ...], algos: list[str]) -> None:
    for item in settings:
        key = item.partition("=")[0]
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


class ResultsDir:
    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    def run_dir(self, cell: Cell) -> Path:
        return self.root / "runs" / cell.name

    def log_path(self, cell: Cell) -> Path:
        return self.root / "logs" / f"{cell.name}.log"

    def record_path(self, cell: Cell) -> Path:
        return self.root / "records" / f"{cell.name}.json"

    def records(self) -> list[dict]:
        directory = self.root / "records"
        if not directory.is_dir():
            return []
        return [json.loads(p.read_text()) for p in sorted(directory.glob("*.json"))]

    def state(self, cell: Cell) -> str:
        """done, resume or fresh."""
        if self.record_path(cell).exists():
            return "done"
        if (self.run_dir(cell) / "config.json").exists():
            return "resume"
        return "fresh"

    def write_record(self, record: dict) -> None:
        cell = Cell(**record["cell"])
        with atomic_path(self.record_path(cell)) as tmp:
            tmp.write_text(json.dumps(record, indent=1))

    def check_options(self, options: GridOptions) -> None:
        """Write grid.json, or check that a rerun trains with the same options."""
        path = self.root / "grid.json"
        wanted = {"format": GRID_FORMAT, "options": dataclasses.asdict(options)}
        wanted["options"]["settings"] = list(options.settings)
        if path.exists():
            saved = json.loads(path.read_text())
            if saved != wanted:
                differ = [
                    k for k in wanted["options"] if saved.get("options", {}).get(k) != wanted["options"][k]
                ]
                raise MobodyError(
                    f"{self.root} holds a grid trained with other options ({', '.join(differ) or 'format'});"
                    " rerun with the same options, or use another results directory"
                )
            return
        self.root.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            tmp.write_text(json.dumps(wanted, indent=1))


def train_command(cell: Cell, state: str, options: GridOptions, run_dir: Path, data_name: str) -> list[str]:
    common = ["--preset", options.preset, "--data", data_name]
    if state == "resume":
        args = ["--resume", str(run_dir), *common]
    else:
        identity = ["--algo", cell.algo, "--task", cell.task, "--seed", str(cell.seed), "--out", str(run_dir)]
        args = [*identity, "--overwrite", *common, *options.overrides(), *options.algo_args(cell.algo)]
    return [sys.executable, "-m", "mobody.cli", "train", *args]


def parse_train(args: list[str]):
    """The `mobody train` command these arguments make, or a MobodyError naming what is wrong."""
    import contextlib
    import io

    import tyro

    from mobody.cli import Train

    stderr = io.StringIO()
    try:
        with contextlib.redirect_stderr(stderr):
            return tyro.cli(Train, args=args)
    except SystemExit:
        lines = [line.strip(" │╭╮╰╯─") for line in stderr.getvalue().splitlines()]
        message = " ".join(line for line in lines if line and "usage" not in line.lower())
        raise MobodyError(f"bad training options {' '.join(args)}: {message[:400]}") from None


def build_record(cell: Cell, run_dir: Path, wall_seconds: float) -> dict:
    config = json.loads((run_dir / "config.json").read_text())
    result = json.loads((run_dir / "result.json").read_text())
    curve = []
    metrics = run_dir / "metrics.jsonl"
    if metrics.exists():
        for line in metrics.read_text().splitlines():
            entry = json.loads(line)
            curve.append([entry["step"], entry["eval_score"]])
    return {
        "cell": dataclasses.asdict(cell),
        "final_score": result["final_score"],
        "last5_score": result["last5_score"],
        "final_returns": result["final_returns"],
        "steps": result["steps"],
        "curve": curve,
        "timings": result["timings"] | {"cell_wall_seconds": wall_seconds},
        "host": socket.gethostname(),
        "config": config,
    }


def execute(cell: Cell, command: list[str], run_dir: str, log_path: str) -> dict:
    """Run one cell's `mobody train` to the end; its record, or the tail of its log on failure.

    Runs wherever it is called: a local worker thread or a Ray worker node.
    """
    start = time.perf_counter()
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONUNBUFFERED="1", COLUMNS="120")
    with open(log_path, "ab") as log:
        log.write(f"$ {' '.join(command)}\n".encode())
        log.flush()
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env)
        _RUNNING.add(process)
        try:
            rc = process.wait()
        finally:
            _RUNNING.discard(process)
    wall = time.perf_counter() - start
    if rc == 0 and (Path(run_dir) / "result.json").exists():
        return {"rc": 0, "record": build_record(cell, Path(run_dir), wall), "wall": wall}
    return {"rc": rc, "record": None, "log_tail": _tail(log_path, 1500), "wall": wall}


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


def prepare(cells: list[Cell], options: GridOptions, console=None) -> dict[str, str]:
    """Build (or find) each task's datasets and each cell's models once; the dataset pair names."""
    import contextlib

    from mobody.algos import ALGORITHMS
    from mobody.data.make import training_datasets
    from mobody.progress import epoch_lines, phase_bars

    names = {}
    prepared = set()
    for task in dict.fromkeys(c.task for c in cells):
        if console is not None:
            console.print(f"datasets for {task}", highlight=False)
        bars = phase_bars(console) if console is not None else contextlib.nullcontext(None)
        with bars as reporter:
            datasets = training_datasets(task, options.data_preset, 0, options.data, reporter=reporter)
        names[task] = Path(datasets["target"].metadata["path"]).stem.removeprefix("target-")
        for cell in (c for c in cells if c.task == task):
            module = ALGORITHMS[cell.algo]
            if not hasattr(module, "prepare"):
                continue
            train = parse_train(_fresh_args(cell, options, names[task]))
            config = _resolved_algo_config(train, cell.algo)
            key = (cell.algo, task, repr(config))
            if key not in prepared:
                label = f"{cell.algo} dynamics for {task}"
                if console is not None:
                    console.print(f"{label} (trained once, then cached)", highlight=False)
                module.prepare(config, datasets, epoch_lines(console, label) if console is not None else None)
                prepared.add(key)
    return names


def _fresh_args(cell: Cell, options: GridOptions, data_name: str) -> list[str]:
    return train_command(cell, "fresh", options, Path("unused"), data_name)[4:]


def _resolved_algo_config(train, algo: str):
    from mobody.train import PRESETS

    shrink = PRESETS[train.preset][0]
    return shrink(getattr(train, algo))


def run_grid(
    root: str | os.PathLike,
    cells: list[Cell],
    options: GridOptions,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    cpus_per_cell: float = 1.0,
    console=None,
) -> list[Outcome]:
    """Train every cell not yet done; the outcome of each cell, in grid order."""
    if not cells:
        raise MobodyError("the grid has no cells")
    results = ResultsDir(root)
    results.check_options(options)
    for algo in dict.fromkeys(c.algo for c in cells):  # bad options fail here, not in every cell
        first = next(c for c in cells if c.algo == algo)
        parse_train(_fresh_args(first, options, "check"))
    states = {cell: results.state(cell) for cell in cells}
    outcomes = {cell: Outcome(cell, "done") for cell, state in states.items() if state == "done"}
    pending = [cell for cell in cells if states[cell] != "done"]
    if not pending:
        return [outcomes[c] for c in cells]
    data_names = prepare(pending, options, console)
    jobs = {
        cell: (
            train_command(cell, states[cell], options, results.run_dir(cell), data_names[cell.task]),
            str(results.run_dir(cell)),
            str(results.log_path(cell)),
        )
        for cell in pending
    }
    if backend == "local":
        finished = _run_local(jobs, workers or default_workers(), results, console)
    elif backend == "ray":
        finished = _run_ray(jobs, address, cpus_per_cell, console)
    else:
        raise MobodyError(f"unknown backend {backend!r} (local or ray)")
    for cell, answer in finished.items():
        if answer["record"] is not None:
            results.write_record(answer["record"])
            status_word = "resumed" if states[cell] == "resume" else "ran"
            outcomes[cell] = Outcome(cell, status_word, answer["record"], wall_seconds=answer["wall"])
        else:
            outcomes[cell] = Outcome(cell, "failed", None, answer.get("log_tail", ""), answer["wall"])
    return [outcomes[c] for c in cells]


def default_workers() -> int:
    """Cells at once on this machine: one per two cores (each JAX process also uses a second thread)."""
    return max(1, (os.cpu_count() or 1) // 2)


def _run_local(jobs: dict, workers: int, results: ResultsDir, console) -> dict:
    finished = {}
    with concurrent.futures.ThreadPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(execute, cell, *job): cell for cell, job in jobs.items()}
        try:
            if console is None:
                for future in concurrent.futures.as_completed(futures):
                    finished[futures[future]] = future.result()
            else:
                _watch(futures, finished, results, console)
        except KeyboardInterrupt:
            # queued cells never start; running ones stop (their checkpoints stay for a resume)
            for future in futures:
                future.cancel()
            for process in list(_RUNNING):
                process.send_signal(signal.SIGINT)
            raise
    return finished


def _watch(futures: dict, finished: dict, results: ResultsDir, console) -> None:
    """Progress bars (the grid, and each running cell from its log) until every cell is done."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    columns = (TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[info]}"))
    with Progress(*columns, TimeElapsedColumn(), console=console) as progress:
        overall = progress.add_task(f"grid ({len(futures)} cells)", total=len(futures), info="")
        bars: dict[Cell, int] = {}
        while len(finished) < len(futures):
            for future, cell in futures.items():
                if cell in finished:
                    continue
                if future.done():
                    finished[cell] = future.result()
                    if cell in bars:
                        progress.remove_task(bars.pop(cell))
                    console.print(f"{cell.name}: {_score_text(finished[cell])}", highlight=False)
                    progress.advance(overall)
                elif future.running():
                    seen = cell_progress(results.log_path(cell))
                    if cell not in bars:
                        bars[cell] = progress.add_task(f"  {cell.name}", total=None, info="starting")
                    if seen is not None:
                        info = f"{seen[0]}/{seen[1]}"
                        progress.update(bars[cell], completed=seen[0], total=seen[1], info=info)
            time.sleep(0.5)


def _score_text(answer: dict) -> str:
    record = answer["record"]
    return f"score {record['final_score']:.1f}" if record is not None else "FAILED"


def _run_ray(jobs: dict, address: str | None, cpus_per_cell: float, console) -> dict:
    try:
        import ray
    except ImportError:
        raise MobodyError("the ray backend needs Ray: pip install 'mobody[ray]'") from None
    if not ray.is_initialized():
        ray.init(address=address, log_to_driver=False)
    remote = ray.remote(num_cpus=cpus_per_cell)(execute)
    futures = {remote.remote(cell, *job): cell for cell, job in jobs.items()}
    finished = {}
    while futures:
        ready, _ = ray.wait(list(futures), num_returns=1)
        cell = futures.pop(ready[0])
        finished[cell] = ray.get(ready[0])
        if console is not None:
            text = f"[{len(finished)}/{len(jobs)}] {cell.name}: {_score_text(finished[cell])}"
            console.print(text, highlight=False)
    return finished
