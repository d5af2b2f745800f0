"""`mobody bench report`: the paper's tables, figures and aggregate statistics from a results directory.

Writes `report.md`, a self-contained `report.html` (figures inlined) and the figures as PNG and
SVG: the per-task table (normalized target score, mean ± std over seeds, best and second best
marked, column totals), the same cells as the paper reports them (Table 1, shipped in
`paper_table1.json`), the per-shift-level sums of the paper's Figure 5, learning curves, and the
IQM with stratified-bootstrap 95% CIs and the probability of improvement.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import json
import math
from importlib import resources
from pathlib import Path

import numpy as np

from mobody.bench import stats
from mobody.bench.grid import GRIDS, Cell
from mobody.data.store import atomic_path
from mobody.errors import MobodyError

ALGO_ORDER = ("bosa", "iql", "td3bc", "mopo", "dara", "reag", "srpo", "mobody")
"""Column order of the paper's Table 1 (MOBODY last); other algorithms go before MOBODY."""


def paper_table() -> dict:
    return json.loads(resources.files("mobody.bench").joinpath("paper_table1.json").read_text())


@dataclasses.dataclass
class Results:
    """Scores of the finished cells: scores[algo][task] is an array over seeds."""

    scores: dict[str, dict[str, np.ndarray]]
    curves: dict[str, dict[str, list[list[list[float]]]]]
    seeds: dict[str, dict[str, list[int]]]
    steps: dict[str, set[int]]
    wall: dict[str, list[float]]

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
    scores, curves, seeds, steps, wall = {}, {}, {}, {}, {}
    for (algo, task), group in sorted(grouped.items()):
        group.sort(key=lambda r: r["cell"]["seed"])
        scores.setdefault(algo, {})[task] = np.array([r[field] for r in group], dtype=np.float64)
        curves.setdefault(algo, {})[task] = [r["curve"] for r in group]
        seeds.setdefault(algo, {})[task] = [r["cell"]["seed"] for r in group]
        steps.setdefault(algo, set()).update(r["steps"] for r in group)
        wall.setdefault(algo, []).extend(r["timings"].get("cell_wall_seconds", math.nan) for r in group)
    return Results(scores, curves, seeds, steps, wall)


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
                row.append(score_text(results.scores[algo][task], _mode_n(results)))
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


def _mode_n(results: Results) -> int:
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
            p = stats.probability_of_improvement(results.scores[x], results.scores[y])
            if _one_seed_each(results.scores[x]) and _one_seed_each(results.scores[y]):
                row.append(f"{p:.2f} (1 seed)")
                continue
            low, high = stats.probability_of_improvement_ci(results.scores[x], results.scores[y], reps=reps)
            row.append(f"{p:.2f} [{low:.2f}, {high:.2f}]")
        rows.append(row)
    return Table(
        "Probability of improvement P(row > column)",
        ["", *map(display_name, algos)],
        rows,
        [[""] * (len(algos) + 1) for _ in rows],
        "Averaged over the tasks both have; 95% stratified-bootstrap CIs in brackets.",
    )


def _one_seed_each(per_task: dict) -> bool:
    return all(values.size == 1 for values in per_task.values())


def sweep_tables(records: list[dict], metric: str = "final") -> list[Table]:
    """For each swept algorithm: the score (mean over seeds) of every point of its sweep per task,
    the FQE value where the runs have one, and a table of each task's choice, by target score
    (oracle: what the paper did) and by FQE value (offline: from data alone), with the oracle
    score the offline choice gives up (its regret)."""
    field = "final_score" if metric == "final" else "last5_score"
    runs: dict[str, dict[tuple[str, tuple], list[dict]]] = {}
    for record in records:
        cell = Cell(**record["cell"])
        if cell.variant:
            runs.setdefault(cell.algo, {}).setdefault((cell.task, cell.variant), []).append(record)
    tables = []
    for algo, groups in sorted(runs.items()):
        tasks = sorted({task for task, _ in groups})
        variants = sorted({v for _, v in groups}, key=lambda v: [_sort_key(item) for item in v])
        score = {k: float(np.mean([r[field] for r in g])) for k, g in groups.items()}
        value = {}
        for k, g in groups.items():
            found = [r.get("offline_value") for r in g if r.get("offline_value") is not None]
            if len(found) == len(g):
                value[k] = float(np.mean(found))
        oracle = {
            task: max((v for v in variants if (task, v) in score), key=lambda v: score[(task, v)])
            for task in tasks
        }
        rows, marks, choices = [], [], []
        for variant in variants:
            row, mark = [",".join(variant)], [""]
            for task in tasks:
                if (task, variant) not in score:
                    row.append("–")
                    mark.append("")
                    continue
                text = f"{score[(task, variant)]:.2f}"
                if (task, variant) in value:
                    text += f" (FQE {value[(task, variant)]:.1f})"
                row.append(text)
                mark.append("best" if variant == oracle[task] else "")
            rows.append(row)
            marks.append(mark)
        for task in tasks:
            points = [v for v in variants if (task, v) in score]
            best = oracle[task]
            line = [task, ",".join(best), f"{score[(task, best)]:.2f}"]
            offline_points = [v for v in points if (task, v) in value]
            if len(offline_points) == len(points):
                offline = max(points, key=lambda v: value[(task, v)])
                regret = score[(task, best)] - score[(task, offline)]
                line += [",".join(offline), f"{score[(task, offline)]:.2f}", f"{regret:.2f}"]
            else:
                line += ["– (no FQE values: --fqe-steps)", "", ""]
            choices.append(line)
        n_seeds = sorted({len(g) for g in groups.values()})
        seeds = "/".join(map(str, n_seeds))
        tables.append(
            Table(
                f"Sweep of {display_name(algo)}: normalized score per setting ({seeds} seed(s) each)",
                ["setting", *tasks],
                rows,
                marks,
                "best per task marked; FQE: fitted-Q value of the final policy on the target data",
            )
        )
        tables.append(
            Table(
                f"{display_name(algo)}: the setting chosen per task",
                ["task", "oracle choice (best target score)", "its score", "offline choice (best FQE)",
                 "its score", "regret"],
                choices,
                [[""] * len(line) for line in choices],
                "oracle: the paper's protocol (it looks at target-environment scores); offline: chosen"
                " from the target data alone; regret = oracle score - offline choice's score",
            )
        )  # fmt: skip
    return tables


def experiment_tables(records: list[dict], metric: str = "final") -> list[Table]:
    """For each paper experiment (`mobody.bench.experiments`) of which the records hold cells of at
    least two columns: ours (mean ± std over seeds) beside the paper's, per task and column; for
    an experiment with model MSE rows (Table 3), also each cell's one-step model MSE along its
    final policy's target trajectories."""
    from mobody.bench.experiments import EXPERIMENTS, MSE_ROW, paper_tables

    field = "final_score" if metric == "final" else "last5_score"
    scores: dict[tuple[str, str], list[float]] = {}
    mses: dict[tuple[str, str], list[float]] = {}
    walls: dict[tuple[str, str], list[float]] = {}
    for record in records:
        cell = Cell(**record["cell"])
        scores.setdefault((cell.task, cell.label), []).append(record[field])
        if record.get("model_mse"):
            mses.setdefault((cell.task, cell.label), []).append(record["model_mse"]["one_step"])
        wall = record.get("timings", {}).get("cell_wall_seconds")
        if wall is not None:
            walls.setdefault((cell.task, cell.label), []).append(wall)
    tables = []
    for name, experiment in EXPERIMENTS.items():
        if experiment.runtime:
            table = _runtime_table(name, experiment, records, walls)
            if table is not None:
                tables.append(table)
            continue
        tasks = experiment.task_names()
        labels = {column.cell("", 0).label: column.id for column in experiment.columns}
        present = {label for label in labels for task in tasks if (task, label) in scores}
        if len(present) < 2:
            continue
        table = paper_tables()[experiment.table]
        names = table["column_names"]
        header = ["task"] + [names.get(column, column) for column in labels.values()]
        if experiment.transposed:  # the paper's row ids are our columns
            header = ["task"] + [f"{column} target transitions" for column in labels.values()]
        blocks = [("", scores, None, 2)] + (
            [(" (model MSE)", mses, MSE_ROW, 3)] if experiment.model_mse else []
        )
        rows, marks = [], []
        for suffix, values, paper_suffix, digits in blocks:
            for task in tasks:
                if not any((task, label) in values for label in labels):
                    continue
                row = [task + suffix]
                for label, column in labels.items():
                    ours = values.get((task, label))
                    paper = experiment.paper_value(task, column, paper_suffix)
                    text = "–" if ours is None else score_text(np.array(ours), len(ours), digits)
                    if isinstance(paper, list):
                        text += f" (paper {paper[0]:.2f})"
                    row.append(text)
                rows.append(row)
                marks.append([""] * len(row))
        columns_note = "; ".join(f"{names.get(column, column)} = {label}" for label, column in labels.items())
        note = f"`mobody bench run --grid {name}`; {experiment.description}. Columns: {columns_note}"
        if experiment.model_mse:
            note += (
                "; model MSE: one-step next-state MSE (mean over rows and dims) of the cell's dynamics"
                " model along target transitions of its final policy (`model_mse` in its record)"
            )
        tables.append(Table(f"{table['caption'][:90]} (ours, paper in brackets)", header, rows, marks, note))
    return tables


def _runtime_table(name, experiment, records, walls) -> Table | None:
    """Our mean wall time per run (and its steps) beside the paper's, algorithms as rows."""
    from mobody.bench.experiments import paper_tables

    tasks = experiment.task_names()
    algos = [column.algo for column in experiment.columns]
    if sum((task, algo) in walls for task in tasks for algo in algos) < 2:
        return None
    steps = {(r["cell"]["task"], r["cell"]["algo"]): r.get("steps") for r in records}
    rows = []
    for algo in algos:
        row = [display_name(algo)]
        for task in tasks:
            paper = experiment.paper_value(task, algo) or "–"
            wall = walls.get((task, algo))
            ours = "–" if wall is None else f"{np.mean(wall) / 60:.1f} min for {steps[(task, algo)]:,} steps"
            row.append(f"{ours} (paper {paper} for 1M)")
        rows.append(row)
    table = paper_tables()[experiment.table]
    header = ["algorithm"] + [table["column_names"].get(t, t) for t in tasks]
    note = f"`mobody bench run --grid {name}`; {experiment.description}; ours: each cell's wall time here"
    marks = [[""] * len(row) for row in rows]
    return Table("Running time per run (ours, paper in brackets)", header, rows, marks, note)


def _sort_key(item: str):
    """`penalty=5` sorts by option, then numerically when the value is a number."""
    option, _, value = item.partition("=")
    try:
        return (option, 0, float(value), "")
    except ValueError:
        return (option, 1, 0.0, value)


def display_name(algo: str) -> str:
    return paper_table()["algorithms"].get(algo, algo)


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


def plot_curves(results: Results, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = results.tasks
    cols = min(4, len(tasks))
    rows = math.ceil(len(tasks) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3 * rows), squeeze=False)
    for ax, task in zip(axes.ravel(), tasks, strict=False):
        for algo in results.algos:
            runs = results.curves[algo].get(task)
            if not runs:
                continue
            length = min(len(r) for r in runs)
            steps = np.array([p[0] for p in runs[0][:length]])
            values = np.array([[p[1] for p in r[:length]] for r in runs])
            mean, std = values.mean(0), values.std(0)
            (line,) = ax.plot(steps, mean, label=display_name(algo))
            ax.fill_between(steps, mean - std, mean + std, alpha=0.2, color=line.get_color())
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("gradient steps", fontsize=8)
        ax.set_ylabel("normalized score", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[len(tasks) :]:
        ax.axis("off")
    handles, labels = axes.ravel()[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", ncol=len(labels), frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.4 / (3 * rows)))  # room for the legend
    return _save(fig, out / "curves")


def plot_aggregate(results: Results, intervals: dict, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    algos = results.algos
    fig, ax = plt.subplots(figsize=(5, 0.5 * len(algos) + 1))
    for i, algo in enumerate(algos):
        value, low, high = intervals[algo]
        ax.plot([low, high], [i, i], linewidth=6, alpha=0.5)
        ax.plot([value], [i], "k|", markersize=14)
    ax.set_yticks(range(len(algos)), [display_name(a) for a in algos])
    ax.set_xlabel("IQM normalized score (95% CI)")
    fig.tight_layout()
    return _save(fig, out / "iqm")


def plot_levels(results: Results, out: Path) -> list[Path]:
    sums = level_sums(results)
    if not sums:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shifts = sorted({s for s, _ in sums}, key=lambda s: s != "gravity")
    fig, axes = plt.subplots(1, len(shifts), figsize=(5 * len(shifts), 3.2), squeeze=False)
    algos = results.algos
    width = 0.8 / len(algos)
    for ax, shift in zip(axes[0], shifts, strict=True):
        levels = [lv for s, lv in sums if s == shift]
        for j, algo in enumerate(algos):
            heights = [sums[(shift, lv)].get(algo, 0.0) for lv in levels]
            ax.bar(np.arange(len(levels)) + j * width, heights, width, label=display_name(algo))
        ax.set_xticks(np.arange(len(levels)) + 0.4 - width / 2, levels)
        ax.set_title(f"{shift} shift")
        ax.set_xlabel("shift level")
        ax.set_ylabel("sum of normalized scores")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, out / "levels")


def _save(fig, stem: Path) -> list[Path]:
    import matplotlib.pyplot as plt

    paths = [stem.with_suffix(".png"), stem.with_suffix(".svg")]
    fig.savefig(paths[0], dpi=110)
    fig.savefig(paths[1])
    plt.close(fig)
    return paths


CSS = """body{font-family:system-ui,sans-serif;margin:2em;max-width:1400px}
table{border-collapse:collapse;margin:0.5em 0;font-size:13px}
td,th{border:1px solid #ccc;padding:3px 7px;text-align:right}td:first-child,th:first-child{text-align:left}
td.best{background:#00bcd4;font-weight:bold}td.second{background:#b2ebf2;font-weight:bold}
.note{color:#555;font-size:12px}img{max-width:100%}"""


REPORT_MARK = ".mobody-report"
"""The file that marks a directory as one `write_report` made (so it may write there again)."""


def report_dir(out: Path, default: bool) -> Path:
    """`out`, made if absent and marked as a report directory. A directory that already holds
    files and is not one (nor the results directory's own `report/`, `default`) is refused: its
    report.md or figures may be the user's."""
    if out.exists() and not out.is_dir():
        raise MobodyError(f"{out} is a file, not a report directory: choose another --out")
    if out.is_dir() and not default and not (out / REPORT_MARK).exists() and any(out.iterdir()):
        raise MobodyError(
            f"{out} holds files that no mobody report wrote; choose an empty or new --out directory"
        )
    out.mkdir(parents=True, exist_ok=True)
    (out / REPORT_MARK).touch()
    return out


def write_report(
    results_dir: str | Path, out: str | Path | None = None, metric: str = "final", reps: int = 2000
) -> dict:
    """Write the report files; their paths and the main table."""
    from mobody.bench.results import ResultsDir

    root = Path(results_dir)
    if not root.is_dir():
        raise MobodyError(f"{root}: no such results directory")
    records = ResultsDir(root).records()
    if not records:
        raise MobodyError(
            f"{root}: no finished runs (records/*.json); run `mobody bench run --out {root}` first"
        )
    results = collect(records, metric)
    out = report_dir(Path(out) if out is not None else root / "report", default=out is None)
    tables = [score_table(results), paper_comparison_table(results), level_table(results)]
    intervals = iqm_intervals(results, reps)
    tables += [aggregate_table(results, intervals, reps), improvement_table(results, reps)]
    tables += sweep_tables(records, metric) + experiment_tables(records, metric)
    tables = [t for t in tables if t is not None]
    figures = {
        "Learning curves (target-domain evaluations, mean ± std over seeds)": plot_curves(results, out),
        "IQM with 95% stratified-bootstrap CIs": plot_aggregate(results, intervals, out),
        "Sum over robots per shift level": plot_levels(results, out),
    }
    figures = {k: v for k, v in figures.items() if v}
    title = f"mobody benchmark report: {root}"
    markdown = [f"# {title}", "", f"{len(records)} runs; score: {metric} evaluation.", ""]
    markdown += [to_markdown(t) for t in tables]
    markdown += [f"![{caption}]({paths[0].name})\n" for caption, paths in figures.items()]
    with atomic_path(out / "report.md") as tmp:
        tmp.write_text("\n".join(markdown))
    images = "".join(
        f"<h3>{html.escape(caption)}</h3><img alt='{html.escape(caption)}' src='data:image/png;base64,"
        f"{base64.b64encode(paths[0].read_bytes()).decode()}'>"
        for caption, paths in figures.items()
    )
    page = (
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        f"<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1>"
        f"<p>{len(records)} runs; score: {metric} evaluation. Best and second best per row are marked.</p>"
        + "".join(to_html(t) for t in tables)
        + images
        + "</body></html>"
    )
    with atomic_path(out / "report.html") as tmp:
        tmp.write_text(page)
    return {
        "markdown": out / "report.md",
        "html": out / "report.html",
        "figures": [p for paths in figures.values() for p in paths],
        "table": tables[0],
        "results": results,
    }
