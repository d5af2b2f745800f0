"""Benchmark grids: algorithms x tasks x seeds, and the named grids of the paper's tables."""

from __future__ import annotations

import dataclasses

from mobody.envs import get_task, tasks
from mobody.errors import MobodyError

PAPER_ROBOTS = ("halfcheetah", "ant", "walker2d", "hopper")
PAPER_LEVELS = ("0.1", "0.5", "2.0", "5.0")

GRIDS: dict[str, tuple[str, ...]] = {
    # Table 1: the 32 gravity/friction tasks, in the paper's row order
    "paper-table1": tuple(
        f"{robot}-{shift}-{level}"
        for robot in PAPER_ROBOTS
        for shift in ("gravity", "friction")
        for level in PAPER_LEVELS
    ),
    # the extreme levels of Table 1, where the paper reports MOBODY's largest gains
    "paper-large-shift": tuple(
        f"{robot}-{shift}-{level}"
        for robot in PAPER_ROBOTS
        for shift in ("gravity", "friction")
        for level in ("0.1", "5.0")
    ),
    # the kinematic and morphology shifts of the appendix table (all three levels)
    "kinematic-morph": tuple(t for t in tasks() if "-kinematic-" in t or "-morph-" in t),
}


@dataclasses.dataclass(frozen=True, order=True)
class Cell:
    """One training run of a grid."""

    algo: str
    task: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.algo}-{self.task}-s{self.seed}"


def parse_names(text: str, what: str) -> list[str]:
    names = [part.strip() for part in text.split(",") if part.strip()]
    if not names:
        raise MobodyError(f"--{what} is empty")
    if len(set(names)) != len(names):
        raise MobodyError(f"--{what} names something twice: {text}")
    return names


def parse_seeds(text: str) -> list[int]:
    seeds = []
    for part in parse_names(text, "seeds"):
        try:
            seeds.append(int(part))
        except ValueError:
            raise MobodyError(f"--seeds takes integers separated by commas, not {part!r}") from None
    if any(s < 0 for s in seeds):
        raise MobodyError("seeds must be non-negative")
    return seeds


def resolve_tasks(text: str | None, grid: str | None) -> list[str]:
    """Canonical task names from `--tasks` and/or a named `--grid`, in order, without repeats."""
    names: list[str] = []
    if grid is not None:
        if grid not in GRIDS:
            raise MobodyError(f"unknown grid {grid!r}; named grids: {', '.join(GRIDS)}")
        names += GRIDS[grid]
    if text is not None:
        names += parse_names(text, "tasks")
    if not names:
        raise MobodyError("give --tasks and/or --grid")
    resolved = [get_task(name).name for name in names]
    return list(dict.fromkeys(resolved))


def expand(algos: list[str], task_names: list[str], seeds: list[int]) -> list[Cell]:
    """Every cell, task-major so the cells sharing a dataset run close together."""
    from mobody.algos import ALGORITHMS

    unknown = [a for a in algos if a not in ALGORITHMS]
    if unknown:
        raise MobodyError(f"unknown algorithm {unknown[0]!r}; choose from {', '.join(ALGORITHMS)}")
    return [Cell(a, t, s) for t in task_names for s in seeds for a in algos]
