"""Benchmark grids: algorithms x tasks x seeds, and the named grids of the paper's tables."""

from __future__ import annotations

import dataclasses
import itertools
import re

from mobody.checks import check_seed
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
    # the 12 Adroit tasks (pen, door; broken joint, shrunken fingers; all three levels)
    "adroit": tuple(t for t in tasks() if t.startswith(("pen-", "door-"))),
}


TARGET_ROWS_ITEM = "target-rows="
"""How a cell's label names its `target_rows` (`mobody[target-rows=500]`)."""


def target_rows_item(label: str) -> str:
    """A label's `target-rows=N` item, "" for cells on all the target data."""
    items = label.partition("[")[2].rstrip("]").split(",")
    return next((item for item in items if item.startswith(TARGET_ROWS_ITEM)), "")


@dataclasses.dataclass(frozen=True, order=True)
class Cell:
    """One training run of a grid: an algorithm (with the option values of one point of a
    sweep, if any), a task and a seed."""

    algo: str
    task: str
    seed: int
    variant: tuple[str, ...] = ()
    """`OPTION=VALUE` items of the algorithm for this cell (a sweep's point), in sweep order."""
    target_rows: int = 0
    """Train on the first this many target transitions (`mobody train --target-rows`); 0: all."""

    def __post_init__(self):
        object.__setattr__(self, "variant", tuple(self.variant))  # a record's JSON list

    def _items(self) -> tuple[str, ...]:
        rows = (f"{TARGET_ROWS_ITEM}{self.target_rows}",) if self.target_rows else ()
        return (*self.variant, *rows)

    @property
    def label(self) -> str:
        """The algorithm as the report names it: `mobody`, `mobody[penalty=5,bc-coef=0.1]` or
        `mobody[target-rows=500]`."""
        items = self._items()
        return f"{self.algo}[{','.join(items)}]" if items else self.algo

    @property
    def name(self) -> str:
        algo = "_".join((self.algo, *self._items()))
        return f"{algo}-{self.task}-s{self.seed}"

    def settings(self) -> tuple[str, ...]:
        """The variant as `--set` items (`ALGO.OPTION=VALUE`)."""
        return tuple(f"{self.algo}.{item}" for item in self.variant)


SWEEP_VALUE = re.compile(r"[A-Za-z0-9._+-]+")
"""A sweep value: a number or a word, `_` allowed (`encoder_2025`); it becomes part of the cell's
directory name."""


NAMED_SWEEPS: dict[str, tuple[str, ...]] = {
    # the paper's tuning grid (its hyperparameter table and appendix text): MOBODY's BC weight x
    # MOPO-style penalty x rollout length, MOPO's penalty x rollout length, TD3-BC's BC weight
    "paper-tuning": (
        "mobody.bc-coef=0.05,0.1,1,2", "mobody.penalty=1,5,10", "mobody.rollout-length=1,2,3",
        "mopo.penalty=1,5,10", "mopo.rollout-length=1,2,3", "td3bc.bc-weight=0.05,0.1,1",
    ),
    # the paper's "rule of thumb" (BC weight 0.1, MOPO penalty 5): one point
    "rule-of-thumb": ("mobody.bc-coef=0.1", "mobody.penalty=5"),
}  # fmt: skip
"""`--sweep NAME`: the items of a named sweep, for the grid's algorithms it covers."""


def named_sweep_items(items: tuple[str, ...], algos: list[str]) -> list[str]:
    """The items with each named sweep replaced by its items for the grid's algorithms."""
    out = []
    for item in items:
        if item not in NAMED_SWEEPS:
            out.append(item)
            continue
        covered = [x for x in NAMED_SWEEPS[item] if x.partition(".")[0] in algos]
        if not covered:
            swept = sorted({x.partition(".")[0] for x in NAMED_SWEEPS[item]})
            raise MobodyError(f"--sweep {item} sweeps {', '.join(swept)}: the grid runs none of them")
        out += covered
    return out


def parse_sweeps(items: tuple[str, ...], algos: list[str]) -> dict[str, list[tuple[str, ...]]]:
    """`ALGO.OPTION=V1,V2,...` items (or a named sweep, `NAMED_SWEEPS`) -> {algo: every point of
    its sweep (the product of its options' values), each a tuple of `OPTION=VALUE`}; an algorithm
    without a sweep is absent."""
    options: dict[str, list[tuple[str, list[str]]]] = {}
    for item in named_sweep_items(items, algos):
        key, sep, values_text = item.partition("=")
        head, dot, option = key.partition(".")
        if not sep or not dot or not option:
            raise MobodyError(f"--sweep {item!r}: expected ALGO.OPTION=V1,V2,... e.g. mobody.penalty=1,5,10")
        if head not in algos:
            known = ", ".join(algos)
            raise MobodyError(f"--sweep {item!r}: {head!r} is not one of the grid's algorithms ({known})")
        values = parse_names(values_text, f"sweep {key}")
        bad = [v for v in values if not SWEEP_VALUE.fullmatch(v)]
        if bad:
            raise MobodyError(f"--sweep {item!r}: {bad[0]!r} is not a number or a word")
        option = option.replace("_", "-")
        if any(option == known for known, _ in options.get(head, [])):
            raise MobodyError(f"--sweep names {head}.{option} twice")
        options.setdefault(head, []).append((option, values))
    return {
        algo: [tuple(f"{o}={v}" for (o, _), v in zip(pairs, point, strict=True)) for point in
               itertools.product(*(values for _, values in pairs))]
        for algo, pairs in options.items()
    }  # fmt: skip


def parse_names(text: str, what: str) -> list[str]:
    names = [part.strip() for part in text.split(",")]
    if not any(names):
        raise MobodyError(f"--{what} is empty")
    if not all(names):
        raise MobodyError(f"--{what} has an empty item ({text!r}): separate the values by single commas")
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
    for seed in seeds:
        check_seed(seed, "--seeds")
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


def with_sweeps(cells: list[Cell], sweeps: dict) -> list[Cell]:
    """An experiment's cells and, after each cell of a swept algorithm, that cell at each point of
    the sweep (its variant plus the point's items): the experiment's columns stay, the sweep adds
    to them. A sweep of an option the column itself sets is refused."""
    out = []
    for cell in cells:
        out.append(cell)
        fixed = {item.partition("=")[0] for item in cell.variant}
        for point in sweeps.get(cell.algo, []):
            clash = fixed & {item.partition("=")[0] for item in point}
            if clash:
                raise MobodyError(
                    f"--sweep {cell.algo}.{sorted(clash)[0]}: the column {cell.label} sets that option itself"
                )
            out.append(dataclasses.replace(cell, variant=(*cell.variant, *point)))
    return out


def expand(
    algos: list[str],
    task_names: list[str],
    seeds: list[int],
    sweeps: dict | None = None,
    target_rows: int = 0,
) -> list[Cell]:
    """Every cell (each algorithm at each point of its sweep, on the first `target_rows` target
    transitions if given), task-major so the cells sharing a dataset run close together."""
    from mobody.algos.registry import ALGORITHMS

    unknown = [a for a in algos if a not in ALGORITHMS]
    if unknown:
        raise MobodyError(f"unknown algorithm {unknown[0]!r}; choose from {', '.join(ALGORITHMS)}")
    points = {a: (sweeps or {}).get(a, [()]) for a in algos}
    return [
        Cell(a, t, s, v, target_rows) for t in task_names for s in seeds for a in algos for v in points[a]
    ]
