"""The paper's experiments as named grids: which cells each runs, and the paper table it fills.

Each experiment is tasks x (algorithm, variant) cells, a variant being the `OPTION=VALUE` items
that make the paper's column (A1: MOBODY with a black-box Gaussian model, ...); its numbers are
in `paper_tables.json` (transcribed from the paper's LaTeX, irregularities in each table's note).
`mobody bench run --grid NAME` runs one; `mobody bench report` prints ours beside the paper's for
every experiment a results directory holds cells of.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from importlib import resources
from typing import NamedTuple

from mobody.bench.grid import GRIDS

TABLE1_TASKS = GRIDS["paper-table1"]
PAPER_BASELINES = ("bosa", "iql", "td3bc", "dara", "mopo", "reag", "srpo", "mobody")


@functools.cache
def paper_tables() -> dict:
    return json.loads(resources.files("mobody.bench").joinpath("paper_tables.json").read_text())


@functools.cache
def paper_table1() -> dict:
    """The paper's Table 1 (`paper_table1.json`): cells[task][algo] = [mean, std], printed totals."""
    return json.loads(resources.files("mobody.bench").joinpath("paper_table1.json").read_text())


TABLE1 = "table1"
"""The `table` of the Table 1 experiment (its numbers are `paper_table1()`, its report table the
main per-task comparison of `mobody.bench.tables`)."""


class Column(NamedTuple):
    """One column of an experiment: the cells of an algorithm at one variant."""

    algo: str
    variant: tuple[str, ...]
    """`OPTION=VALUE` items of the algorithm (A1: `dynamics-model=gaussian`, ...)."""
    id: str
    """The column's id in the paper table (a row id where the table is `transposed`)."""
    target_rows: int = 0
    """The cells train on the first this many target transitions (0: all)."""

    def cell(self, task: str, seed: int):
        from mobody.bench.grid import Cell

        return Cell(self.algo, task, seed, self.variant, self.target_rows)


MSE_ROW = ":mse"
"""The suffix of a table's rows of model MSE (Table 3: MSE along the MOBODY policy's trajectories)."""

MODEL_MSE_TRANSITIONS = 10_000
"""Target transitions of each cell's final policy the model MSE is measured along (the grid's
default for an experiment with MSE rows)."""


@dataclasses.dataclass(frozen=True)
class Experiment:
    table: str
    """Its table in `paper_tables.json` ("": none, an experiment beyond the paper's)."""
    columns: tuple[Column, ...]
    tasks: tuple[str, ...] = ()
    """Tasks (default: the table's rows; a row id `TASK:score` counts as TASK)."""
    row_suffix: str = ""
    """The suffix of the table's score rows (`:score` in the dynamics table)."""
    description: str = ""
    runtime: bool = False
    """The table is the paper's runtime one (rows: algorithms; columns: tasks; cells: wall time)."""
    transposed: bool = False
    """The paper prints our columns as its rows and our tasks as its columns (the target-data
    table: a row per data size)."""
    model_mse: bool = False
    """The table also has `TASK:mse` rows: the dynamics model's MSE along the final policy's
    target-domain trajectories, measured at the end of each cell (`--model-mse-transitions`)."""

    def paper_table(self) -> dict:
        """Its table in `paper_tables.json`; {} for an experiment the paper has no table of there
        (Table 1's numbers are `paper_table1()`)."""
        return paper_tables()[self.table] if self.table and self.table != TABLE1 else {}

    def task_names(self) -> tuple[str, ...]:
        if self.tasks:
            return self.tasks
        if self.table == TABLE1:
            return tuple(paper_table1()["cells"])
        table = paper_tables()[self.table]
        if self.runtime or self.transposed:
            return tuple(table["columns"])
        return tuple(dict.fromkeys(row.split(":")[0] for row in table["rows"]))

    def cells(self, seeds: list[int], algos: list[str] | None = None):
        chosen = [c for c in self.columns if algos is None or c.algo in algos]
        return [column.cell(t, s) for t in self.task_names() for s in seeds for column in chosen]

    def paper_value(self, task: str, column: str, suffix: str | None = None):
        """The paper's [mean, std] (or runtime text) of one task and column; `suffix` picks a
        block of rows (default `row_suffix`, the scores)."""
        if self.table == TABLE1:
            return paper_table1()["cells"].get(task, {}).get(column)
        rows = self.paper_table().get("rows", {})
        if self.runtime or self.transposed:
            return rows.get(column, {}).get(task)
        return rows.get(task + (self.row_suffix if suffix is None else suffix), {}).get(column)


NEWER_METHODS = ("iql", "dara", "igdf", "otdf", "lodada", "mobody")
"""The `beyond-paper` grid's columns: the paper's IQL backbone, DARA and MOBODY beside IGDF
(ICML 2024), OTDF (ICLR 2025) and LoDADA (2026)."""


def _plain(algos) -> tuple:
    return tuple(Column(a, (), a) for a in algos)


ABLATION = (
    Column("mobody", ("dynamics-model=gaussian",), "a1"),  # A1: a black-box model of the target
    Column("mobody", ("learner=cql",), "a2"),  # A2: CQL on MOBODY's data
    Column("mobody", ("dynamics-variant=no_cycle",), "a3"),  # A3: no cycle-transition loss
    Column("mobody", ("q-weighted=false",), "a4"),  # A4: vanilla BC
    Column("mobody", (), "mobody"),
)

EXPERIMENTS: dict[str, Experiment] = {
    "paper-table1": Experiment(
        TABLE1,
        _plain(PAPER_BASELINES),
        description="Table 1: the 32 gravity and friction tasks, eight columns",
    ),
    "beyond-paper": Experiment(
        "",
        _plain(NEWER_METHODS),
        tasks=TABLE1_TASKS,
        description="Table 1's 32 gravity/friction tasks: IQL, DARA and MOBODY beside the newer IGDF, OTDF"
        " and LoDADA (no paper numbers: the paper predates them)",
    ),
    "paper-kinematic-morph": Experiment(
        "kinematic_morph", _plain(PAPER_BASELINES), description="appendix: 32 kinematic and morphology tasks"
    ),
    "paper-adroit": Experiment(
        "adroit", _plain(PAPER_BASELINES), description="appendix: 8 Adroit pen and door tasks (medium, hard)"
    ),
    "paper-ablation-walker2d": Experiment("ablation_walker2d", ABLATION, description="A1-A4 on walker2d"),
    "paper-ablation-hopper": Experiment("ablation_hopper", ABLATION, description="A1-A4 on hopper"),
    "paper-dynamics": Experiment(
        "dynamics_comparison",
        (
            Column("mobody", ("dynamics-variant=target_only",), "trained_only_on_target_data"),
            Column("mobody", ("dynamics-variant=combined",), "combined_data"),
            Column("mobody", ("dynamics-variant=pretrain_finetune",), "pretrained_finetune"),
            Column("mobody", (), "mobody"),
        ),
        row_suffix=":score",
        model_mse=True,
        description="Table 3: dynamics models, their scores and each model's MSE (one step, and the"
        " open-loop rollout) along its final policy's target trajectories",
    ),
    "paper-iql-weights": Experiment(
        "iql_vs_targetq",
        (Column("mobody", ("advantage=true",), "iql_weight_for_bc"), Column("mobody", (), "mobody")),
        description="IQL-style AWR weights vs target-Q weights in the BC loss",
    ),
    "paper-bc-losses": Experiment(
        "bc_losses",
        (
            Column("mobody", ("advantage=true", "use-rollouts=false"), "b1"),
            Column("mobody", ("advantage=true",), "b2"),
            Column("mobody", ("use-rollouts=false",), "b3"),
            Column("mobody", (), "b4"),
        ),
        tasks=(
            "halfcheetah-gravity-0.5",
            "halfcheetah-gravity-2.0",
            "halfcheetah-friction-0.5",
            "halfcheetah-friction-2.0",
        ),  # fmt: skip
        description="B1-B4 (a figure in the paper: no numbers to compare)",
    ),
    "paper-hparams": Experiment(
        "policy_hparams",
        tuple(
            Column("mobody", (f"bc-coef={bc}", f"penalty={penalty}"), f"bc_{bc}_penalty_{penalty}")
            for bc in ("0.05", "0.1", "1")
            for penalty in ("1", "5", "10")
        ),
        description="the hyperparameter table: MOBODY over bc weight x uncertainty penalty",
    ),
    "paper-target-transitions": Experiment(
        "target_transitions",
        tuple(Column("mobody", (), size, int(size)) for size in ("5000", "2000", "1000", "500")),
        transposed=True,
        description="MOBODY on the first 5000, 2000, 1000 and 500 target transitions (`--target-rows`)",
    ),
    "paper-runtime": Experiment(
        "runtime",
        _plain(("bosa", "dara", "mopo", "mobody")),
        runtime=True,
        description="wall time per run (the paper's: 1M steps on an A5000 and a 24-core CPU)",
    ),
}
"""The paper's experiments by grid name."""
