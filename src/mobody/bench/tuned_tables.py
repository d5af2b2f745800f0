"""The paper's headline tables the way its protocol makes them, from a results directory's records:

- **three ways** where the records hold sweeps: each algorithm at its default setting (the cells
  without a variant), at the *oracle* choice per task (the sweep point with the best target
  score: the paper's protocol, which looks at target-environment episodes) and at the *offline*
  choice per task (the point with the best offline value, `DEFAULT_SELECTOR`: no target
  episodes), for Table 1 (the 32 gravity and friction tasks), Table 4 (kinematic and morphology)
  and Table 5 (Adroit), each cell beside the paper's, with our totals, the paper's sums over the
  same tasks and its printed totals;
- **Figure 3's sums** over the kinematic, morphology and manipulation tasks per shift level, ours
  (default settings) beside the paper's sums of the same tasks, as a table and a bar plot.
"""

from __future__ import annotations

import numpy as np

from mobody.bench.experiment_tables import DEFAULT_SELECTOR, SELECTORS, group_value
from mobody.bench.grid import Cell
from mobody.bench.tables import Table, _rank_marks, display_name

PAPER_TABLES = {"Table 1": "paper-table1", "Table 4": "paper-kinematic-morph", "Table 5": "paper-adroit"}
"""The paper's headline tables by their number, as experiments (`mobody.bench.experiments`)."""

MODES = ("default", "oracle", "offline")

GROUPS = {"kinematic": "-kinematic-", "morphology": "-morph-", "manipulation": ("pen-", "door-")}
"""Figure 3's task groups: by a piece of the task's name (manipulation: the Adroit robots)."""


def choices(records: list[dict], field: str, selector: str = DEFAULT_SELECTOR) -> dict:
    """{mode: {algo: {task: (score, variant)}}}: each algorithm's mean score over seeds per task
    at its default setting, its oracle choice and its offline choice (absent where the records
    lack the cells or the offline values)."""
    points: dict[tuple[str, str], dict[tuple, list[dict]]] = {}
    for record in records:
        cell = Cell(**record["cell"])
        if not cell.target_rows:
            points.setdefault((cell.algo, cell.task), {}).setdefault(cell.variant, []).append(record)
    out: dict[str, dict] = {mode: {} for mode in MODES}
    for (algo, task), by_variant in points.items():
        score = {v: float(np.mean([r[field] for r in g])) for v, g in by_variant.items()}
        if () in score:
            out["default"].setdefault(algo, {})[task] = (score[()], ())
        best = max(score, key=score.get)
        out["oracle"].setdefault(algo, {})[task] = (score[best], best)
        values = {v: x for v, group in by_variant.items() if (x := group_value(group, selector)) is not None}
        if len(values) == len(score):
            chosen = max(values, key=values.get)
            out["offline"].setdefault(algo, {})[task] = (score[chosen], chosen)
    return out


def has_sweeps(records: list[dict]) -> bool:
    return any(Cell(**r["cell"]).variant for r in records)


def tuned_tables(records: list[dict], metric: str = "final") -> list[Table]:
    """Tables 1, 4 and 5 at the default, oracle and offline choices (where the records sweep)."""
    from mobody.bench.experiments import EXPERIMENTS

    if not has_sweeps(records):
        return []
    field = "final_score" if metric == "final" else "last5_score"
    chosen = choices(records, field)
    tables = []
    for number, grid in PAPER_TABLES.items():
        experiment = EXPERIMENTS[grid]
        present = {Cell(**r["cell"]).task for r in records}
        tasks = [t for t in experiment.task_names() if t in present]
        if not tasks:
            continue
        algos = [c.algo for c in experiment.columns]
        for mode in MODES:
            if chosen[mode]:  # (no offline values at all: the sweep tables say which option makes them)
                tables.append(_paper_table(number, experiment, mode, chosen[mode], tasks, algos))
    return tables


def printed_totals(experiment) -> dict:
    from mobody.bench.experiments import TABLE1, paper_table1, paper_tables

    if experiment.table == TABLE1:
        return paper_table1()["printed_totals"]
    return paper_tables()[experiment.table].get("printed_totals", {})


def _paper_table(number: str, experiment, mode: str, chosen: dict, tasks: list, algos: list) -> Table:
    rows, marks = [], []
    for task in tasks:
        ours = {a: chosen[a][task][0] for a in algos if task in chosen.get(a, {})}
        rank = _rank_marks(ours)
        row, mark = [task], [""]
        for algo in algos:
            paper = experiment.paper_value(task, algo)
            text = "–" if algo not in ours else f"{ours[algo]:.2f}"
            if algo in ours and mode != "default" and chosen[algo][task][1]:
                text += f" [{','.join(chosen[algo][task][1])}]"
            if isinstance(paper, list):
                text += f" (paper {paper[0]:.2f})"
            row.append(text)
            mark.append(rank.get(algo, ""))
        rows.append(row)
        marks.append(mark)
    rows += total_rows(experiment, chosen, tasks, algos)
    marks += [[""] * (len(algos) + 1)] * 3
    how = {
        "default": "each algorithm at its default setting (the cells without a sweep point)",
        "oracle": "each task's best sweep point by target score (the paper's protocol: it looks at"
        " target-environment episodes); the point in brackets",
        "offline": "each task's sweep point with the best offline value"
        f" ({SELECTORS[DEFAULT_SELECTOR]}; no target episodes); the point in brackets",
    }[mode]
    return Table(
        f"{number}, {mode} choice (ours, paper in brackets)",
        ["task", *map(display_name, algos)],
        rows,
        marks,
        f"{how}. Our total counts the tasks this run has (* where a column lacks some); the paper's"
        " sum is over the same tasks, its printed total over all of the table's tasks",
    )


def total_rows(experiment, chosen: dict, tasks: list, algos: list) -> list[list[str]]:
    """Our total, the paper's sum over the same tasks, the paper's printed total."""
    ours, paper_sum = ["Total (ours)"], [f"Total (paper, these {len(tasks)} tasks)"]
    printed_row = [f"Total (paper, printed, {len(experiment.task_names())} tasks)"]
    totals = printed_totals(experiment)
    for algo in algos:
        have = [chosen.get(algo, {}).get(t) for t in tasks]
        found = [h[0] for h in have if h is not None]
        ours.append("–" if not found else f"{sum(found):.2f}" + ("" if len(found) == len(tasks) else " *"))
        values = [experiment.paper_value(t, algo) for t in tasks]
        complete = all(isinstance(v, list) for v in values)
        paper_sum.append(f"{sum(v[0] for v in values):.2f}" if complete else "–")
        printed_row.append("–" if totals.get(algo) is None else f"{totals[algo]:.2f}")
    return [ours, paper_sum, printed_row]


def figure3_sums(
    records: list[dict], field: str
) -> dict[tuple[str, str], dict[str, tuple[float, float | None]]]:
    """{(group, level): {algo: (our sum at default settings, the paper's sum of the same tasks)}}
    over Figure 3's groups; only where an algorithm has every task of the group that the records
    have."""
    from mobody.bench.experiments import EXPERIMENTS

    default = choices(records, field)["default"]
    present = sorted({Cell(**r["cell"]).task for r in records})
    experiments = (EXPERIMENTS["paper-kinematic-morph"], EXPERIMENTS["paper-adroit"])
    sums: dict[tuple[str, str], dict] = {}
    for group, marker in GROUPS.items():
        for level in ("medium", "hard"):
            tasks = [
                t
                for t in present
                if (t.startswith(marker) if isinstance(marker, tuple) else marker in t) and t.endswith(level)
            ]
            if not tasks:
                continue
            for algo, per_task in default.items():
                if not all(t in per_task for t in tasks):
                    continue
                paper = [
                    next((v for e in experiments if isinstance(v := e.paper_value(t, algo), list)), None)
                    for t in tasks
                ]
                paper_total = None if any(p is None for p in paper) else sum(p[0] for p in paper)
                sums.setdefault((group, level), {})[algo] = (sum(per_task[t][0] for t in tasks), paper_total)
    return sums


def figure3_table(records: list[dict], metric: str = "final") -> Table | None:
    field = "final_score" if metric == "final" else "last5_score"
    sums = figure3_sums(records, field)
    if not sums:
        return None
    algos = sorted({a for values in sums.values() for a in values}, key=_algo_order)
    rows, marks = [], []
    for (group, level), values in sums.items():
        rank = _rank_marks({a: v[0] for a, v in values.items()})
        row, mark = [f"{group} {level}"], [""]
        for algo in algos:
            if algo not in values:
                row.append("–")
            else:
                ours, paper = values[algo]
                row.append(f"{ours:.2f}" + ("" if paper is None else f" (paper {paper:.2f})"))
            mark.append(rank.get(algo, ""))
        rows.append(row)
        marks.append(mark)
    return Table(
        "Sums over the kinematic, morphology and manipulation tasks (the paper's Figure 3)",
        ["tasks", *map(display_name, algos)],
        rows,
        marks,
        "Sum of mean normalized scores at the default settings over the group's tasks this run has"
        " (an algorithm only where it has all of them); the paper's sum over the same tasks in brackets",
    )


def _algo_order(algo: str) -> tuple:
    from mobody.bench.tables import ALGO_ORDER

    return (algo == "mobody", ALGO_ORDER.index(algo) if algo in ALGO_ORDER else len(ALGO_ORDER), algo)
