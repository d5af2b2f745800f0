"""The report's tables: the scores of a results directory's records (`collect`), the per-task
table, the paper's Table 1 beside ours, the per-shift-level sums (Figure 5), the aggregates (IQM,
probability of improvement), and a table's Markdown and HTML.
"""

from __future__ import annotations

import dataclasses
import html
import math

import numpy as np

from mobody.bench import stats
from mobody.bench.grid import GRIDS, Cell
from mobody.errors import MobodyError

ALGO_ORDER = ("bosa", "iql", "td3bc", "mopo", "dara", "reag", "srpo", "mobody")
"""Column order of the paper's Table 1 (MOBODY last); other algorithms go before MOBODY."""


def paper_table() -> dict:
    from mobody.bench.experiments import paper_table1

    return paper_table1()


@dataclasses.dataclass
class Results:
    """Scores of the finished cells: scores[algo][task] is an array over seeds."""

    scores: dict[str, dict[str, np.ndarray]]
    curves: dict[str, dict[str, list[list[list[float]]]]]
    seeds: dict[str, dict[str, list[int]]]
    steps: dict[str, set[int]]
    wall: dict[str, list[float]]
    rollouts: dict[str, dict[str, list[list[list[float]]]]] = dataclasses.field(default_factory=dict)
    """rollouts[algo][task]: each seed's [step, uncertainty, penalty, kept] per evaluation (the
    cells that log their model rollouts' means)."""

    @property
    def algos(self) -> list[str]:
        known = [a for a in ALGO_ORDER if a in self.scores and a != "mobody"]
        other = sorted(a for a in self.scores if a not in ALGO_ORDER)
        return known + other + (["mobody"] if "mobody" in self.scores else [])

    @property
    def tasks(self) -> list[str]:
        present = {t for per_task in self.scores.values() for t in per_task}
        order = {t: i for i, t in enumerate(GRIDS["paper-table1"])}
        return sorted(present, key=lambda t: (order.get(t, len(order)), t))


def collect(records: list[dict], metric: str = "final") -> Results:
    if metric not in ("final", "last5"):
        raise MobodyError(f"--metric must be final or last5, not {metric!r}")
    field = "final_score" if metric == "final" else "last5_score"
    grouped: dict[tuple[str, str], list[dict]] = {}
    for record in records:
        cell = Cell(**record["cell"])  # a sweep's point is an algorithm of its own here
        grouped.setdefault((cell.label, cell.task), []).append(record)
    scores, curves, seeds, steps, wall, rollouts = {}, {}, {}, {}, {}, {}
    for (algo, task), group in sorted(grouped.items()):
        if all(r.get("rollout") for r in group):
            rollouts.setdefault(algo, {})[task] = [r["rollout"] for r in group]
        group.sort(key=lambda r: r["cell"]["seed"])
        scores.setdefault(algo, {})[task] = np.array([r[field] for r in group], dtype=np.float64)
        curves.setdefault(algo, {})[task] = [r["curve"] for r in group]
        seeds.setdefault(algo, {})[task] = [r["cell"]["seed"] for r in group]
        steps.setdefault(algo, set()).update(r["steps"] for r in group)
        wall.setdefault(algo, []).extend(r["timings"].get("cell_wall_seconds", math.nan) for r in group)
    return Results(scores, curves, seeds, steps, wall, rollouts)


def _rank_marks(values: dict[str, float]) -> dict[str, str]:
    """best / second for the two highest means of a row (ties share the mark)."""
    finite = sorted({v for v in values.values() if np.isfinite(v)}, reverse=True)
    marks = {}
    for algo, value in values.items():
        if finite and value == finite[0]:
            marks[algo] = "best"
        elif len(finite) > 1 and value == finite[1]:
            marks[algo] = "second"
    return marks


@dataclasses.dataclass
class Table:
    title: str
    header: list[str]
    rows: list[list[str]]
    marks: list[list[str]]  # per cell: "", "best" or "second"
    note: str = ""


def score_table(results: Results) -> Table:
    algos, rows, marks = results.algos, [], []
    for task in results.tasks:
        means = {a: float(results.scores[a][task].mean()) for a in algos if task in results.scores[a]}
        rank = _rank_marks(means)
        row, mark = [task], [""]
        for algo in algos:
            if task in results.scores[algo]:
                row.append(score_text(results.scores[algo][task], usual_seed_count(results)))
            else:
                row.append("–")
            mark.append(rank.get(algo, ""))
        rows.append(row)
        marks.append(mark)
    totals = {a: sum(float(v.mean()) for v in results.scores[a].values()) for a in algos}
    incomplete = {a for a in algos if len(results.scores[a]) < len(results.tasks)}
    rank = _rank_marks({a: totals[a] for a in algos if a not in incomplete})
    rows.append(["Total"] + [f"{totals[a]:.2f}" + (" *" if a in incomplete else "") for a in algos])
    marks.append([""] + [rank.get(a, "") for a in algos])
    steps = sorted(set().union(*results.steps.values()))
    note = (
        f"Normalized target-domain score, mean ± std over seeds; {', '.join(map(str, steps))} gradient steps."
        + (" * = total over fewer tasks (not ranked)." if incomplete else "")
    )
    return Table(
        "Normalized score per task (this run)", ["task", *map(display_name, algos)], rows, marks, note
    )


def score_text(values: np.ndarray, usual_n: int, digits: int = 2) -> str:
    """mean ± std over seeds; one seed has no spread to show, so it says "1 seed" instead of
    "± 0.00"; a seed count other than the table's usual one is spelled out."""
    if values.size == 1:
        return f"{values.mean():.{digits}f} (1 seed)"
    return f"{values.mean():.{digits}f} ± {values.std():.{digits}f}" + (
        f" (n={values.size})" if values.size != usual_n else ""
    )


def usual_seed_count(results: Results) -> int:
    sizes = [v.size for per_task in results.scores.values() for v in per_task.values()]
    return max(set(sizes), key=sizes.count)


def paper_comparison_table(results: Results) -> Table | None:
    paper = paper_table()
    tasks = [t for t in results.tasks if t in paper["cells"]]
    if not tasks:
        return None
    columns = [a for a in results.algos if a in paper["algorithms"]]
    columns += [a for a in ALGO_ORDER if a not in columns]  # the paper's every column, MOBODY too
    columns = sorted(columns, key=ALGO_ORDER.index)
    rows, marks = [], []
    for task in tasks:
        cells = paper["cells"][task]
        rank = _rank_marks({a: cells[a][0] for a in columns})
        row, mark = [task], [""]
        for algo in columns:
            ours = results.scores.get(algo, {}).get(task)
            text = f"{cells[algo][0]:.2f} ± {cells[algo][1]:.2f}"
            if ours is not None:
                text += f" (ours {ours.mean():.2f})"
            row.append(text)
            mark.append(rank.get(algo, ""))
        rows.append(row)
        marks.append(mark)
    sums = ["Total (these tasks)"]
    for algo in columns:
        text = f"{sum(paper['cells'][t][algo][0] for t in tasks):.2f}"
        ours = [results.scores.get(algo, {}).get(t) for t in tasks]
        if all(o is not None for o in ours):
            text += f" (ours {sum(float(o.mean()) for o in ours):.2f})"
        sums.append(text)
    printed = [f"Total (printed, {len(paper['cells'])} tasks)"]
    printed += [f"{paper['printed_totals'][a]:.2f}" for a in columns]
    rows += [sums, printed]
    marks += [[""] * len(sums)] * 2
    return Table(
        "The paper's numbers for the same tasks (Table 1; ours in brackets where this run has the cell)",
        ["task", *map(display_name, columns)],
        rows,
        marks,
        paper["source"],
    )


def level_sums(results: Results) -> dict[tuple[str, str], dict[str, float]]:
    """Figure 5: for gravity/friction tasks, the sum over robots of each algorithm's mean score
    per (shift, level); only (shift, level) groups where an algorithm has every robot this run has."""
    groups: dict[tuple[str, str], dict[str, float]] = {}
    for task in results.tasks:
        parts = task.split("-")
        if len(parts) != 3 or parts[1] not in ("gravity", "friction"):
            continue
        key = (parts[1], parts[2])
        for algo in results.algos:
            if task in results.scores[algo]:
                groups.setdefault(key, {}).setdefault(algo, 0.0)
                groups[key][algo] += float(results.scores[algo][task].mean())
    return dict(sorted(groups.items(), key=lambda kv: (kv[0][0] != "gravity", float(kv[0][1]))))


def level_table(results: Results) -> Table | None:
    sums = level_sums(results)
    if not sums:
        return None
    paper = paper_table()["cells"]
    tasks = results.tasks
    algos = results.algos
    rows, marks = [], []
    for (shift, level), values in sums.items():
        members = [t for t in tasks if t.split("-")[1:] == [shift, level]]
        paper_sum = {a: sum(paper[t][a][0] for t in members if t in paper and a in paper[t]) for a in algos}
        rank = _rank_marks(values)
        row, mark = [f"{shift} {level} ({len(members)} task{'s' if len(members) > 1 else ''})"], [""]
        for algo in algos:
            if algo in values:
                text = f"{values[algo]:.2f}"
                if all(t in paper and algo in paper[t] for t in members):
                    text += f" (paper {paper_sum[algo]:.2f})"
                row.append(text)
            else:
                row.append("–")
            mark.append(rank.get(algo, ""))
        rows.append(row)
        marks.append(mark)
    return Table(
        "Sum over robots per shift level (the paper's Figure 5)",
        ["shift level", *map(display_name, algos)],
        rows,
        marks,
        "Sums of mean normalized scores over the robots this run has at that level;"
        " the paper's sum over the same tasks in brackets.",
    )


def iqm_intervals(results: Results, reps: int = 2000) -> dict[str, tuple[float, float, float]]:
    """algo -> (IQM, CI low, CI high); computed once for the table and the figure."""
    return {
        algo: (stats.iqm_over_tasks(per_task), *stats.stratified_bootstrap_ci(per_task, reps=reps))
        for algo, per_task in ((a, results.scores[a]) for a in results.algos)
    }


def aggregate_table(results: Results, intervals: dict, reps: int) -> Table:
    rows = []
    for algo in results.algos:
        per_task = results.scores[algo]
        value, low, high = intervals[algo]
        mean = float(np.mean(np.concatenate(list(per_task.values()))))
        runs = sum(v.size for v in per_task.values())
        # resampling the seeds of one-seed tasks gives the same scores: no interval to show
        interval = f"[{low:.2f}, {high:.2f}]" if runs > len(per_task) else "– (1 seed per task)"
        rows.append(
            [
                display_name(algo),
                f"{value:.2f}",
                interval,
                f"{mean:.2f}",
                f"{len(per_task)} / {runs}",
            ]
        )
    return Table(
        "Aggregate over tasks and seeds",
        ["algorithm", "IQM", "95% CI (stratified bootstrap)", "mean", "tasks / runs"],
        rows,
        [[""] * 5 for _ in rows],
        f"IQM of all (task, seed) scores pooled; CIs from {reps} stratified-bootstrap resamples"
        " of the seeds within each task.",
    )


def improvement_table(results: Results, reps: int = 2000) -> Table | None:
    algos = results.algos
    if len(algos) < 2:
        return None
    rows = []
    for x in algos:
        row = [display_name(x)]
        for y in algos:
            if x == y or not set(results.scores[x]) & set(results.scores[y]):
                row.append("–")
                continue
            row.append(improvement_text(results.scores[x], results.scores[y], reps))
        rows.append(row)
    return Table(
        "Probability of improvement P(row > column)",
        ["", *map(display_name, algos)],
        rows,
        [[""] * (len(algos) + 1) for _ in rows],
        "Averaged over the tasks both have; 95% stratified-bootstrap CIs in brackets.",
    )


def improvement_text(x: dict, y: dict, reps: int) -> str:
    """P(X > Y) over the tasks both have ({task: scores over seeds}), with its stratified-bootstrap
    95% CI; one seed each has no interval to resample."""
    p = stats.probability_of_improvement(x, y)
    if _one_seed_each(x) and _one_seed_each(y):
        return f"{p:.2f} (1 seed)"
    low, high = stats.probability_of_improvement_ci(x, y, reps=reps)
    return f"{p:.2f} [{low:.2f}, {high:.2f}]"


def _one_seed_each(per_task: dict) -> bool:
    return all(values.size == 1 for values in per_task.values())


NEWER_NAMES = {"igdf": "IGDF", "otdf": "OTDF", "lodada": "LoDADA"}
"""Display names of the methods newer than the paper (`--grid beyond-paper`)."""


def display_name(algo: str) -> str:
    return paper_table()["algorithms"].get(algo, NEWER_NAMES.get(algo, algo))


# rendering


def to_markdown(table: Table) -> str:
    def cell(text: str, mark: str) -> str:
        return f"**{text}**" if mark == "best" else f"_{text}_" if mark == "second" else text

    lines = [f"### {table.title}", "", "| " + " | ".join(table.header) + " |"]
    lines.append("|" + "---|" * len(table.header))
    for row, marks in zip(table.rows, table.marks, strict=True):
        lines.append("| " + " | ".join(cell(t, m) for t, m in zip(row, marks, strict=True)) + " |")
    if table.note:
        lines += ["", table.note]
    return "\n".join(lines) + "\n"


def to_html(table: Table) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in table.header)
    body = "".join(
        "<tr>"
        + "".join(
            f'<td class="{m}">{html.escape(t)}</td>' if m else f"<td>{html.escape(t)}</td>"
            for t, m in zip(row, marks, strict=True)
        )
        + "</tr>"
        for row, marks in zip(table.rows, table.marks, strict=True)
    )
    note = f"<p class='note'>{html.escape(table.note)}</p>" if table.note else ""
    return f"<h3>{html.escape(table.title)}</h3><table><tr>{head}</tr>{body}</table>{note}"


PER_TASK_TABLES_UP_TO = 6
"""A report of at most this many tasks also has one table per task (`per_task_tables`)."""


def per_task_tables(records: list[dict]) -> list[Table]:
    """One table per task, an algorithm (or sweep point) per row: both scores (the final
    evaluation and the mean of the last five evaluations, each mean ± std over seeds) beside the
    paper's Table 1 cell, best and second best marked by the final score. Only for grids of at
    most `PER_TASK_TABLES_UP_TO` tasks: a wide grid has the per-task table's row instead."""
    final, last5 = collect(records, "final"), collect(records, "last5")
    if len(final.tasks) > PER_TASK_TABLES_UP_TO:
        return []
    paper, usual_n = paper_table(), usual_seed_count(final)
    tables = []
    for task in final.tasks:
        algos = [a for a in final.algos if task in final.scores[a]]
        rank = _rank_marks({a: float(final.scores[a][task].mean()) for a in algos})
        rows, marks = [], []
        for algo in algos:
            cell = paper["cells"].get(task, {}).get(algo)
            rows.append(
                [
                    display_name(algo),
                    score_text(final.scores[algo][task], usual_n),
                    score_text(last5.scores[algo][task], usual_n),
                    f"{cell[0]:.2f} ± {cell[1]:.2f}" if cell else "–",
                ]
            )
            marks.append(["", rank.get(algo, ""), "", ""])
        steps = sorted(set().union(*(final.steps[a] for a in algos)))
        note = (
            f"Normalized target score, mean ± std over seeds, {', '.join(map(str, steps))} gradient steps;"
            " final: the 50-episode evaluation at the end; last 5: the mean of the last five"
            " evaluations of training. The paper: 1M steps, 3 seeds."
        )
        header = ["algorithm", "final", "last 5 evaluations", "paper (Table 1)"]
        tables.append(Table(f"{task}", header, rows, marks, note))
    return tables
