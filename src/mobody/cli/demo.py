"""`mobody demo`: one task, MOBODY and a baseline at a small budget, next to the paper."""

from __future__ import annotations

import dataclasses
import json
from typing import Literal

from rich.table import Table

from mobody.algos.registry import ALGORITHMS
from mobody.cli.bench import grid_options, print_outcomes
from mobody.cli.common import console, err_console
from mobody.data.make import PRESETS as DATA_PRESETS
from mobody.errors import MobodyError

DEMO_TASK = "halfcheetah-gravity-5.0"

BaselineName = Literal[tuple(name for name in ALGORITHMS if name != "mobody")]
"""Every registered algorithm but MOBODY."""

DataPreset = Literal[tuple(DATA_PRESETS)]


@dataclasses.dataclass(frozen=True)
class Demo:
    """Build medium-level datasets for one task, train MOBODY and two baselines at a small budget,
    compare them."""

    task: str = DEMO_TASK
    """Task (a large gravity shift by default; its behaviour policies ship with mobody)."""
    baselines: tuple[BaselineName, ...] = ("td3bc", "dara")
    """The baselines trained next to MOBODY."""
    steps: int = 20_000
    """Gradient steps per algorithm."""
    out: str = "mobody-demo"
    """Results directory (rerunning the demo reuses what is finished)."""
    dynamics_epochs: int = 20
    """Epochs of MOBODY's dynamics training (a cap; the full method trains to early stopping).
    20 took the target-holdout MSE from 3.2 (4 epochs) to 1.3 on the default task, in 5.6 min."""
    data_preset: DataPreset = "demo"
    """demo: medium-level behaviour policies (shipped for the default task, else trained: about an
    hour on 2 cores), 50k source + 5k target rows; quick: SAC trained for minutes, a lower level."""
    workers: int | None = None
    """Cells at once (default: one per two CPU cores)."""

    def run(self) -> int:
        import time

        from mobody.bench.grid import expand
        from mobody.bench.report import write_report
        from mobody.bench.results import ResultsDir
        from mobody.bench.runner import run_grid
        from mobody.data.make import has_shipped_policies, make_datasets
        from mobody.data.summary import behaviour_level
        from mobody.envs import get_task
        from mobody.progress import phase_bars

        if self.workers is not None and self.workers < 1:  # refused before any data is made
            raise MobodyError(f"--workers must be at least 1, not {self.workers}")
        from pathlib import Path

        from mobody.bench.results import check_results_dir

        check_results_dir(Path(self.out))
        if self.steps < 1_000 or self.dynamics_epochs < 1:
            raise MobodyError("--steps must be at least 1,000 and --dynamics-epochs at least 1")
        baselines = list(dict.fromkeys(self.baselines))
        if not baselines:
            raise MobodyError("--baselines needs at least one algorithm")
        start = time.perf_counter()
        task = get_task(self.task).name
        data = DATA_PRESETS[self.data_preset]
        err_console.print(
            f"mobody demo: MOBODY, {', '.join(baselines)} on {task}, {self.steps} steps each; data:"
            f" {data.source_size // 1000}k source + {data.target_size // 1000}k target transitions"
            f" ({self.data_preset} preset, collected on the first run)",
            highlight=False,
        )
        if self.data_preset == "demo" and not has_shipped_policies(task, self.data_preset):
            err_console.print(
                f"[bold yellow]note:[/] no behaviour policies ship for {task}: training medium-level"
                " SAC policies first (about an hour on 2 cores; --data-preset quick takes minutes,"
                " at a lower level)",
                highlight=False,
                markup=True,
            )
        with phase_bars(err_console) as reporter:
            made = make_datasets(task, self.data_preset, 0, reporter=reporter)
        levels = {
            domain: behaviour_level(dataset.metadata) or "no behaviour record"
            for domain, dataset in (("source", made.source), ("target", made.target))
        }
        counts = {"steps": self.steps, "eval_every": max(1_000, self.steps // 4), "eval_episodes": 5}
        options = grid_options(
            "default", self.data_preset, None, (f"mobody.dynamics.max-epochs={self.dynamics_epochs}",),
            counts | {"final_eval_episodes": 10},
        )  # fmt: skip
        outcomes = run_grid(
            self.out, expand([*baselines, "mobody"], [task], [0]), options, "local", self.workers,
            console=err_console,
        )  # fmt: skip
        status = print_outcomes(outcomes)
        if status:
            return status
        written = write_report(self.out, reps=200)
        results = ResultsDir(self.out)
        console.print(
            f"\nnormalized target score after {self.steps} steps (10 final episodes; the paper's 1M-step"
            " numbers for comparison):",
            highlight=False,
        )
        from mobody.bench.report import paper_table

        paper = paper_table()["cells"].get(task, {})
        table = Table()
        for column in ("algorithm", "final score", "last evaluations", "paper (1M steps)", "wall"):
            table.add_column(column)
        for outcome in outcomes:
            record = outcome.record or json.loads(results.record_path(outcome.cell).read_text())
            reference = paper.get(outcome.cell.algo)
            table.add_row(
                outcome.cell.algo,
                f"{record['final_score']:.1f}",
                f"{record['last5_score']:.1f}",
                f"{reference[0]:.1f} ± {reference[1]:.1f}" if reference else "–",
                f"{record['timings']['cell_wall_seconds']:.0f} s",
            )
        console.print(table)
        for domain, level in levels.items():
            console.print(f"{domain} data: {level}", highlight=False)
        console.print(
            f"report: {written['html']}\ntotal time {time.perf_counter() - start:.0f} s", highlight=False
        )
        return 0
