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

PAPER_BASELINES = ("bosa", "iql", "td3bc", "dara", "mopo", "reag", "srpo", "mobody")


@functools.cache
def paper_tables() -> dict:
    return json.loads(resources.files("mobody.bench").joinpath("paper_tables.json").read_text())


@dataclasses.dataclass(frozen=True)
class Experiment:
    table: str
    """Its table in `paper_tables.json`."""
    columns: tuple[tuple[str, tuple[str, ...], str], ...]
    """(algorithm, variant, the table's column id) for each column."""
    tasks: tuple[str, ...] = ()
    """Tasks (default: the table's rows; a row id `TASK:score` counts as TASK)."""
    row_suffix: str = ""
    """The suffix of the table's score rows (`:score` in the dynamics table)."""
    description: str = ""
    runtime: bool = False
    """The table is the paper's runtime one (rows: algorithms; columns: tasks; cells: wall time)."""

    def task_names(self) -> tuple[str, ...]:
        if self.tasks:
            return self.tasks
        table = paper_tables()[self.table]
        if self.runtime:
            return tuple(table["columns"])
        return tuple(dict.fromkeys(row.split(":")[0] for row in table["rows"]))

    def cells(self, seeds: list[int], algos: list[str] | None = None):
        from mobody.bench.grid import Cell

        chosen = [(a, v) for a, v, _ in self.columns if algos is None or a in algos]
        return [Cell(a, t, s, v) for t in self.task_names() for s in seeds for a, v in chosen]

    def paper_value(self, task: str, column: str):
        rows = paper_tables()[self.table]["rows"]
        if self.runtime:
            return rows.get(column, {}).get(task)
        return rows.get(task + self.row_suffix, {}).get(column)


def _plain(algos) -> tuple:
    return tuple((a, (), a) for a in algos)


ABLATION = (
    ("mobody", ("dynamics-model=gaussian",), "a1"),  # A1: a black-box model of the target
    ("mobody", ("learner=cql",), "a2"),  # A2: CQL on MOBODY's data
    ("mobody", ("dynamics-variant=no_cycle",), "a3"),  # A3: no cycle-transition loss
    ("mobody", ("q-weighted=false",), "a4"),  # A4: vanilla BC
    ("mobody", (), "mobody"),
)

EXPERIMENTS: dict[str, Experiment] = {
    "paper-kinematic-morph": Experiment(
        "kinematic_morph", _plain(PAPER_BASELINES), description="appendix: 32 kinematic and morphology tasks"
    ),
    "paper-ablation-walker2d": Experiment("ablation_walker2d", ABLATION, description="A1-A4 on walker2d"),
    "paper-ablation-hopper": Experiment("ablation_hopper", ABLATION, description="A1-A4 on hopper"),
    "paper-dynamics": Experiment(
        "dynamics_comparison",
        (
            ("mobody", ("dynamics-variant=target_only",), "trained_only_on_target_data"),
            ("mobody", ("dynamics-variant=combined",), "combined_data"),
            ("mobody", ("dynamics-variant=pretrain_finetune",), "pretrained_finetune"),
            ("mobody", (), "mobody"),
        ),
        row_suffix=":score",
        description="Table 3: dynamics models (scores; the paper's rollout MSE rows are not measured here)",
    ),
    "paper-iql-weights": Experiment(
        "iql_vs_targetq",
        (("mobody", ("advantage=true",), "iql_weight_for_bc"), ("mobody", (), "mobody")),
        description="IQL-style AWR weights vs target-Q weights in the BC loss",
    ),
    "paper-bc-losses": Experiment(
        "bc_losses",
        (
            ("mobody", ("advantage=true", "use-rollouts=false"), "b1"),
            ("mobody", ("advantage=true",), "b2"),
            ("mobody", ("use-rollouts=false",), "b3"),
            ("mobody", (), "b4"),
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
            ("mobody", (f"bc-coef={bc}", f"penalty={penalty}"), f"bc_{bc}_penalty_{penalty}")
            for bc in ("0.05", "0.1", "1")
            for penalty in ("1", "5", "10")
        ),
        description="the hyperparameter table: MOBODY over bc weight x uncertainty penalty",
    ),
    "paper-runtime": Experiment(
        "runtime",
        _plain(("bosa", "dara", "mopo", "mobody")),
        runtime=True,
        description="wall time per run (the paper's: 1M steps on an A5000 and a 24-core CPU)",
    ),
}
"""The paper's experiments by grid name (the target-transitions table needs target datasets of
other sizes, `data make --target-size`, and is not a grid yet)."""
