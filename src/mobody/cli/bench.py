"""`mobody bench run / report`: grids of runs and their report."""

from __future__ import annotations

import dataclasses
from typing import Annotated, Literal, Union

import tyro
from rich.table import Table
from rich.text import Text

from mobody.bench.experiments import EXPERIMENTS, MODEL_MSE_TRANSITIONS
from mobody.bench.grid import GRIDS
from mobody.bench.options import CELL_TRAIN_FIELDS
from mobody.cli.common import console, err_console, given_settings, settings_options, subcommand
from mobody.cli.measure import BenchCollect, BenchCost, BenchDynamics, BenchSpeed
from mobody.data.make import PRESETS as DATA_PRESETS
from mobody.errors import MobodyError
from mobody.train import PRESETS, TrainConfig


def grid_options(preset, data_preset, data, settings, train: dict | None = None):
    """The `GridOptions` of a grid command (`train`: the TrainConfig fields it gives every cell)."""
    from mobody.bench.runner import GridOptions

    return GridOptions(
        preset=preset,
        data_preset=data_preset or ("smoke" if preset == "smoke" else "medium"),
        data=data,
        settings=tuple(settings),
        train=train or {},
    )


def print_outcomes(outcomes) -> int:
    table = Table(title="grid")
    for column in ("cell", "status", "final score", "last 5", "wall"):
        table.add_column(column)
    failed = []
    for outcome in outcomes:
        record = outcome.record
        if record is None and outcome.status == "done":
            table.add_row(outcome.cell.name, "done before", "", "", "")
            continue
        if record is None:
            failed.append(outcome)
            failed_text = Text("failed", style="red")
            table.add_row(outcome.cell.name, failed_text, "", "", f"{outcome.wall_seconds:.0f} s")
            continue
        table.add_row(
            outcome.cell.name,
            outcome.status,
            f"{record['final_score']:.1f}",
            f"{record['last5_score']:.1f}",
            f"{outcome.wall_seconds:.0f} s",
        )
    console.print(table)
    for outcome in failed:
        err_console.print(
            Text(f"{outcome.cell.name} failed", style="red"), f"; end of its log:\n{outcome.log_tail}",
            sep="", highlight=False,
        )  # fmt: skip
    return 1 if failed else 0


@dataclasses.dataclass(frozen=True)
class BenchRunOptions:
    """Train a grid of algorithms x tasks x seeds, resumably (finished cells are skipped)."""

    algos: str | None = None
    """Algorithms, comma-separated (default: mobody,mopo,dara,iql,td3bc; with a paper experiment
    --grid, its own; given there, only these of its columns run)."""
    tasks: str | None = None
    """Tasks, comma-separated (and/or --grid; with a paper experiment, a subset of its tasks)."""
    grid: Literal[tuple(dict.fromkeys((*GRIDS, *EXPERIMENTS)))] | None = None
    """A named task set: paper-table1 (the 32 gravity/friction tasks), paper-large-shift (their
    levels 0.1 and 5.0), kinematic-morph (the appendix shifts), adroit (the 12 pen/door tasks); or a
    paper experiment, which also fixes the algorithms and variants: paper-kinematic-morph,
    paper-adroit (the appendix's 8 Adroit tasks), paper-ablation-walker2d,
    paper-ablation-hopper (A1-A4), paper-dynamics (Table 3), paper-iql-weights, paper-bc-losses
    (B1-B4), paper-hparams (bc x penalty), paper-target-transitions, paper-runtime."""
    seeds: str = "0,1,2"
    """Seeds, comma-separated."""
    out: str = "results"
    """Results directory (rerun with the same options to resume)."""
    preset: Literal[tuple(PRESETS)] = "default"
    """Training preset of every cell (`mobody train --preset`)."""
    data_preset: Literal[tuple(DATA_PRESETS)] | None = None
    """Datasets built for tasks that have none (default: medium; smoke with --preset smoke)."""
    data: str | None = None
    """Dataset pair in the store: NAME for every task, or TASK=NAME items (and one NAME for the
    other tasks), comma-separated (default: imported if present, else data-preset's)."""
    settings: Annotated[tuple[str, ...], tyro.conf.arg(name="set")] = ()
    """ALGO.OPTION=VALUE items for that algorithm's cells, e.g. mobody.dynamics.max-epochs=2 (an
    algorithm the grid does not run may be named: checked, unused)."""
    sweep: tuple[str, ...] = ()
    """ALGO.OPTION=V1,V2,... items: that algorithm runs at every combination of its swept values
    (e.g. mobody.penalty=1,5,10 mobody.bc-coef=0.05,0.1), or a named sweep: paper-tuning (the
    paper's grid for mobody, mopo and td3bc), rule-of-thumb (mobody at bc-coef 0.1, penalty 5).
    On a paper --grid the sweep adds to that algorithm's columns. The report prints the sweep
    table, each task's choice by target score (oracle) and by offline value (--fqe-steps), and
    the paper's tables three ways (default, oracle, offline)."""
    per_seed_models: bool | None = None
    """Each seed trains its own dynamics model (and other pretrained models), as the paper's runs
    do (default: yes for a named --grid, no otherwise: all seeds of a task share one)."""
    backend: Literal["local", "ray"] = "local"
    """local: subprocesses on this machine; ray: Ray tasks (pip install 'mobody[ray]')."""
    workers: int | None = None
    """Cells at once with the local backend (default: one per two CPU cores)."""
    address: str | None = None
    """Ray cluster address (default: start or join a local Ray instance)."""
    cpus_per_cell: float = 1.0
    """CPUs each Ray task reserves."""
    gpus_per_cell: float = 0.0
    """Share of one GPU each cell (or seed group) gets, e.g. 0.25 for four per GPU: its JAX
    process preallocates 0.9 of that share of the device's memory; the local backend spreads the
    cells over the visible GPUs (CUDA_VISIBLE_DEVICES, else nvidia-smi's), Ray places them."""
    group_seeds: bool = False
    """Train the seeds of each algorithm, variant and task as one process, the chunk vmapped over
    them (`mobody train --seeds`: one compilation for all, what fills a GPU); scores equal
    separate runs' to float rounding. A cell's record says how many seeds it shared its program
    with (timings.vmapped_seeds)."""
    report: bool = True
    """Write the report (`mobody bench report`) when the grid is done."""

    # the training settings (`--steps`, `--eval-every`, ...) are TrainConfig's fields, added below

    def settings_given(self) -> dict:
        """The TrainConfig fields these options give every cell (the rest are the preset's)."""
        return given_settings(self, TrainConfig)

    def run(self) -> int:
        from mobody.bench.grid import (
            expand,
            parse_names,
            parse_seeds,
            parse_sweeps,
            resolve_tasks,
            with_sweeps,
        )
        from mobody.bench.runner import run_grid

        if self.workers is not None and self.workers < 1:
            raise MobodyError("--workers must be at least 1")
        train = self.settings_given()
        target_rows = train.pop("target_rows", None)
        if self.grid in EXPERIMENTS:
            experiment = EXPERIMENTS[self.grid]
            if target_rows is not None:
                raise MobodyError(f"--grid {self.grid} fixes the target data: no --target-rows")
            if experiment.model_mse:
                train.setdefault("model_mse_transitions", MODEL_MSE_TRANSITIONS)
            algos = None if self.algos is None else parse_names(self.algos, "algos")
            columns = {column.algo for column in experiment.columns}
            if algos is not None and set(algos) - columns:
                raise MobodyError(f"--grid {self.grid} runs {', '.join(sorted(columns))}, not {self.algos}")
            cells = experiment.cells(parse_seeds(self.seeds), algos)
            if self.tasks is not None:  # a subset of the experiment's tasks
                chosen = resolve_tasks(self.tasks, None)
                outside = [t for t in chosen if t not in experiment.task_names()]
                if outside:
                    raise MobodyError(f"--grid {self.grid} has no task {outside[0]}")
                cells = [c for c in cells if c.task in chosen]
            if not cells:
                raise MobodyError(f"--algos leaves no cell of --grid {self.grid}")
            cells = with_sweeps(cells, parse_sweeps(self.sweep, sorted({c.algo for c in cells})))
        else:
            algos = parse_names(self.algos or "mobody,mopo,dara,iql,td3bc", "algos")
            sweeps = parse_sweeps(self.sweep, algos)
            tasks = resolve_tasks(self.tasks, self.grid)
            cells = expand(algos, tasks, parse_seeds(self.seeds), sweeps, target_rows or 0)
        options = grid_options(self.preset, self.data_preset, self.data, self.settings, train)
        per_seed = self.grid is not None if self.per_seed_models is None else self.per_seed_models
        options = dataclasses.replace(options, per_seed_models=per_seed)
        outcomes = run_grid(
            self.out,
            cells,
            options,
            self.backend,
            self.workers,
            self.address,
            self.cpus_per_cell,
            err_console,
            self.group_seeds,
            self.gpus_per_cell,
        )
        status = print_outcomes(outcomes)
        if self.report and any(o.record is not None or o.status == "done" for o in outcomes):
            from mobody.bench.report import write_report

            written = write_report(self.out)
            console.print(f"report: {written['html']} ({written['markdown']})", highlight=False)
        return status


BenchRun = dataclasses.make_dataclass(
    "BenchRun", settings_options(TrainConfig, PRESETS, skip=CELL_TRAIN_FIELDS[:1]), bases=(BenchRunOptions,),
    frozen=True,
)  # fmt: skip
BenchRun.__doc__ = BenchRunOptions.__doc__
BenchRun.__module__ = __name__


@dataclasses.dataclass(frozen=True)
class BenchReport:
    """Tables, figures and aggregate statistics of a results directory, as Markdown and HTML."""

    results: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="RESULTS")]
    """Results directory of `mobody bench run`."""
    out: str | None = None
    """Where to write the report (default RESULTS/report)."""
    metric: Literal["final", "last5"] = "final"
    """final: the final evaluation (50 episodes); last5: the mean of the last 5 evaluations."""
    reps: int = 2000
    """Bootstrap resamples of the confidence intervals."""

    def run(self) -> int:
        from mobody.bench.report import to_markdown, write_report

        if self.reps < 10:
            raise MobodyError("--reps must be at least 10")
        written = write_report(self.results, self.out, self.metric, self.reps)
        console.print(to_markdown(written["table"]), highlight=False, markup=False)
        console.print(f"report: {written['html']}\nmarkdown: {written['markdown']}", highlight=False)
        return 0


@dataclasses.dataclass(frozen=True)
class BenchMerge:
    """Copy the finished cells of one results directory into another (of the same grid, or new).

    For a grid that ran on another machine, or results that must outlive the machine they ran
    on: `bench run --out INTO` then skips the merged cells and `bench report INTO` shows them.
    Only grid.json and the records travel (not run directories, checkpoints or logs); nothing is
    written unless the options match and no cell has a different record there."""

    source: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="FROM")]
    """Results directory to copy the finished cells of."""
    into: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="INTO")]
    """Results directory to copy them into (created if missing)."""

    def run(self) -> int:
        from mobody.bench.results import merge_results

        copied, there = merge_results(self.source, self.into)
        console.print(f"{self.into}: {copied} finished cells merged, {there} already there", highlight=False)
        return 0


@dataclasses.dataclass(frozen=True)
class BenchModels:
    """Score every dynamics model a results directory's runs trained on, on the same new target rows.

    Per task, new target-domain transitions of the policy that collected its target data (no
    model trained on them); each model in this store that is not yet scored at these settings gets
    its next-state MSE one step ahead and along open-loop rollouts (sampled, and the elites' mean)
    in DIR/model-scores.json, which `bench report` shows beside the model table and `bench merge`
    carries. So MOBODY's latent models and MOPO's Gaussian ones compare, which their holdout MSEs
    do not."""

    results: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="DIR")]
    """Results directory of a `mobody bench run`."""
    transitions: int = 5000
    """New target transitions per task."""
    seed: int = 0
    """Seed of the new episodes (and of the models' sampling noise)."""
    horizon: int = 5
    """Rollout length of the rollout MSE."""

    def run(self) -> int:
        from mobody.bench.model_scores import score_models
        from mobody.bench.results import SCORES_FILE
        from mobody.checks import check_seed

        check_seed(self.seed)
        report = lambda line: console.print(line, highlight=False, soft_wrap=True)  # noqa: E731
        scores, fresh = score_models(self.results, self.transitions, self.seed, self.horizon, report)
        kept = len(scores["models"]) - fresh
        line = f"{self.results}/{SCORES_FILE}: {fresh} models scored now, {kept} before"
        console.print(line, highlight=False, soft_wrap=True)
        return 0


@dataclasses.dataclass(frozen=True)
class Bench:
    """Benchmarks: grids of runs and their report, throughput, cost."""

    command: Union[
        subcommand(BenchRun, "run"),
        subcommand(BenchReport, "report"),
        subcommand(BenchMerge, "merge"),
        subcommand(BenchModels, "models"),
        subcommand(BenchSpeed, "speed"),
        subcommand(BenchDynamics, "dynamics"),
        subcommand(BenchCost, "cost"),
        subcommand(BenchCollect, "collect"),
    ]

    def run(self) -> int:
        return self.command.run()
