"""A grid's progress on the console: the grid's bar, and one per running job read from its cells'
run directories (never from the text a cell prints, so a changed log line cannot break it).

A cell's step is the last `step` of its `metrics.jsonl` (a line per evaluation, the first at step
0); its total is `train.steps` of its `config.json`, which the runner writes before the cell
starts. A cell that has written no metrics yet is at step 0; a torn last line (a line being
written) is skipped by `mobody.train.read_metrics`; a missing or damaged file shows no numbers
rather than stopping the grid.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from pathlib import Path

from mobody.bench.grid import Cell
from mobody.errors import MobodyError
from mobody.train import read_metrics, read_run_config


@contextlib.contextmanager
def _quiet(logger: logging.Logger):
    """`logger`'s warnings held back: a line half written when polled is no news."""
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def cell_progress(run_dir: str | os.PathLike) -> tuple[int, int] | None:
    """(step, total) of a cell from its run directory; None where its config.json or metrics.jsonl
    cannot be read (absent, damaged)."""
    run_dir = Path(run_dir)
    try:
        total = read_run_config(run_dir)["train"]["steps"]
        if not isinstance(total, int) or isinstance(total, bool):
            return None
        metrics = run_dir / "metrics.jsonl"
        if not metrics.exists():
            return 0, total
        with _quiet(logging.getLogger(read_metrics.__module__)):
            entries = read_metrics(metrics)
    except (OSError, MobodyError, KeyError, TypeError, ValueError):
        return None
    return (entries[-1]["step"] if entries else 0), total


def group_progress(run_dirs: list[Path]) -> tuple[int, int] | None:
    """(step, total) of a job: its least advanced cell (a seed group's seeds train together)."""
    seen = [p for p in map(cell_progress, run_dirs) if p is not None]
    return min(seen) if seen else None


def job_name(group: tuple[Cell, ...]) -> str:
    if len(group) == 1:
        return group[0].name
    return f"{group[0].name.removesuffix(f'-s{group[0].seed}')}-s{','.join(str(c.seed) for c in group)}"


def score_text(answer: dict) -> str:
    record = answer["record"]
    return f"score {record['final_score']:.1f}" if record is not None else "FAILED"


def watch(futures: dict, finished: dict, run_dirs_of, console, on_done) -> None:
    """Progress bars (the grid, and each running job from its run directories) until every job
    is done; `on_done(group, answers)` as each job ends, `run_dirs_of(group)` its run directories."""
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
                    on_done(group, finished[group])
                    if group in bars:
                        progress.remove_task(bars.pop(group))
                    for cell, answer in zip(group, finished[group], strict=True):
                        console.print(f"{cell.name}: {score_text(answer)}", highlight=False)
                    progress.advance(overall, len(group))
                elif future.running():
                    seen = group_progress(run_dirs_of(group))
                    if group not in bars:
                        bars[group] = progress.add_task(f"  {job_name(group)}", total=None, info="starting")
                    if seen is not None:
                        info = f"{seen[0]}/{seen[1]}"
                        progress.update(bars[group], completed=seen[0], total=seen[1], info=info)
            time.sleep(0.5)
