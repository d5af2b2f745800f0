"""`mobody demo`: one task, MOBODY and a baseline at a small budget, next to the paper."""

from __future__ import annotations

import dataclasses
import json
from typing import Literal

from rich.table import Table

from mobody.algos import ALGORITHMS
from mobody.cli.bench import grid_options, print_outcomes
from mobody.cli.common import console, err_console
from mobody.errors import MobodyError

DEMO_TASK = "halfcheetah-gravity-5.0"

BaselineName = Literal[tuple(name for name in ALGORITHMS if name != "mobody")]
"""Every registered algorithm but MOBODY."""


@dataclasses.dataclass(frozen=True)
class Demo:
    """Build quick datasets for one task, train MOBODY and a baseline at a small budget, compare them."""

    task: str = DEMO_TASK
    """Task (a large gravity shift by default)."""
    baseline: BaselineName = "td3bc"
    """The baseline trained next to MOBODY."""
    steps: int = 20_000
    """Gradient steps per algorithm."""
    out: str = "mobody-demo"
    """Results directory (rerunning the demo reuses what is finished)."""
    dynamics_epochs: int = 20
    """Epochs of MOBODY's dynamics training (a cap; the full method trains to early stopping).
    20 took the target-holdout MSE from 3.2 (4 epochs) to 1.3 on the default task, in 5.6 min."""
    workers: int | None = None
    """Cells at once (default: one per two CPU cores)."""

    def run(self) -> int:
        import time

        from mobody.bench.grid import expand
        from mobody.bench.report import write_report
        from mobody.bench.results import ResultsDir
        from mobody.bench.runner import run_grid
        from mobody.envs import get_task

        if self.steps < 1_000 or self.dynamics_epochs < 1:
            raise MobodyError("--steps must be at least 1,000 and --dynamics-epochs at least 1")
        start = time.perf_counter()
        task = get_task(self.task).name
        err_console.print(
            f"mobody demo: {self.baseline} and MOBODY on {task}, {self.steps} steps each, on quick datasets"
            " (50k source + 5k target transitions, built locally on the first run)",
            highlight=False,
        )
        options = grid_options(
            "default", "quick", None, self.steps, max(1_000, self.steps // 4), 5, 10,
            (f"mobody.dynamics.max-epochs={self.dynamics_epochs}",),
        )  # fmt: skip
        outcomes = run_grid(
            self.out, expand([self.baseline, "mobody"], [task], [0]), options, "local", self.workers,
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
        console.print(
            f"report: {written['html']}\ntotal time {time.perf_counter() - start:.0f} s", highlight=False
        )
        return 0
