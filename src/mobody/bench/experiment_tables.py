"""The report's tables of variants, built from the records themselves: each sweep's score per
setting and its choice per task (oracle and offline, with the regret), and each paper experiment's
cells beside the paper's numbers (`mobody.bench.experiments`).
"""

from __future__ import annotations

import numpy as np

from mobody.bench.grid import Cell
from mobody.bench.tables import Table, display_name, score_text


def sweep_tables(records: list[dict], metric: str = "final", selector: str | None = None) -> list[Table]:
    """For each swept algorithm: the score (mean over seeds) of every point of its sweep per task,
    its offline value (`selector`, default `DEFAULT_SELECTOR`) where the runs have one, a table of
    each task's choice, by target score (oracle: what the paper did) and by that value (offline:
    from data alone), with the oracle score the offline choice gives up (its regret), and how well
    each selector the runs hold ranks the sweep."""
    selector = DEFAULT_SELECTOR if selector is None else selector
    label = SELECTORS[selector]
    field = "final_score" if metric == "final" else "last5_score"
    runs: dict[str, dict[tuple[str, tuple], list[dict]]] = {}
    defaults: dict[str, dict[tuple[str, tuple], list[dict]]] = {}
    for record in records:
        cell = Cell(**record["cell"])
        if cell.variant:
            runs.setdefault(cell.algo, {}).setdefault((cell.task, cell.variant), []).append(record)
        elif not cell.target_rows:  # its default setting, a point of the choice too (`choices`)
            defaults.setdefault(cell.algo, {}).setdefault((cell.task, ()), []).append(record)
    tables = []
    for algo, swept in sorted(runs.items()):
        tasks = sorted({task for task, _ in swept})
        groups = {k: g for k, g in defaults.get(algo, {}).items() if k[0] in tasks} | swept
        variants = sorted({v for _, v in groups}, key=lambda v: [_sort_key(item) for item in v])
        score = {k: float(np.mean([r[field] for r in g])) for k, g in groups.items()}
        value = {k: v for k, g in groups.items() if (v := group_value(g, selector)) is not None}
        oracle = {
            task: max((v for v in variants if (task, v) in score), key=lambda v: score[(task, v)])
            for task in tasks
        }
        rows, marks, choices = [], [], []
        for variant in variants:
            row, mark = [_point_name(variant)], [""]
            for task in tasks:
                if (task, variant) not in score:
                    row.append("–")
                    mark.append("")
                    continue
                text = f"{score[(task, variant)]:.2f}"
                if (task, variant) in value:
                    text += f" ({label}: {value[(task, variant)]:.1f})"
                row.append(text)
                mark.append("best" if variant == oracle[task] else "")
            rows.append(row)
            marks.append(mark)
        for task in tasks:
            points = [v for v in variants if (task, v) in score]
            best = oracle[task]
            line = [task, _point_name(best), f"{score[(task, best)]:.2f}"]
            offline_points = [v for v in points if (task, v) in value]
            if len(offline_points) == len(points):
                offline = max(points, key=lambda v: value[(task, v)])
                regret = score[(task, best)] - score[(task, offline)]
                line += [_point_name(offline), f"{score[(task, offline)]:.2f}", f"{regret:.2f}"]
            else:
                line += [f"– (no {label} values: {SELECTOR_OPTIONS[selector]})", "", ""]
            choices.append(line)
        n_seeds = sorted({len(g) for g in groups.values()})
        seeds = "/".join(map(str, n_seeds))
        tables.append(
            Table(
                f"Sweep of {display_name(algo)}: normalized score per setting ({seeds} seed(s) each)",
                ["setting", *tasks],
                rows,
                marks,
                "best per task marked"
                + (
                    f"; in brackets the final policy's offline value ({label}), from the target data alone"
                    if value
                    else ""
                ),
            )
        )
        tables.append(
            Table(
                f"{display_name(algo)}: the setting chosen per task",
                ["task", "oracle choice (best target score)", "its score",
                 f"offline choice (best {label})", "its score", "regret"],
                choices,
                [[""] * len(line) for line in choices],
                "oracle: the paper's protocol (it looks at target-environment scores); offline: chosen"
                " from the target data alone; regret = oracle score - offline choice's score",
            )
        )  # fmt: skip
        selection = selector_table(algo, groups, tasks, score, field)
        if selection is not None:
            tables.append(selection)
    return tables


def _point_name(variant: tuple) -> str:
    """A sweep point as the report names it; `()` is the algorithm at its defaults."""
    return ",".join(variant) or "(defaults)"


SELECTORS = {
    "fqe_start": "FQE, start states",
    "fqe": "FQE, all states",
    "model_start": "model, start states",
    "model": "model, all states",
}
"""The offline selectors a record may hold (`offline_values` in result.json), by key."""

SELECTOR_OPTIONS = {
    "fqe_start": "--fqe-steps",
    "fqe": "--fqe-steps",
    "model_start": "--model-value-horizon",
    "model": "--model-value-horizon",
}
"""The `bench run` option that makes each selector's values."""

DEFAULT_SELECTOR = "fqe"
"""The offline value the report's offline choices maximise (sweep tables, Tables 1, 4 and 5).

FQE over all target states ranked MOBODY's sweeps best of the four in the one measurement so far
(docs/benchmarks.md, 3 tasks x 6 points, one seed, 20k steps): mean Spearman rho 0.45 and mean
regret 7.51 against the final scores (FQE at the start states: -0.03, 10.66; the model's value:
-0.31, 8.22 and -0.43, 11.37). None beat a random pick there (expected regret 6.98): the report
prints that column beside the selectors."""


def selector_values(record: dict) -> dict[str, float]:
    """A record's offline values by selector (a record from before `offline_values`: its FQE)."""
    values = dict(record.get("offline_values") or {})
    if "fqe" not in values and record.get("offline_value") is not None:
        values["fqe"] = record["offline_value"]
    return {k: float(values[k]) for k in SELECTORS if values.get(k) is not None}


def group_value(records: list[dict], selector: str) -> float | None:
    """The mean of `selector`'s values over `records` (one sweep point's seeds), None unless every
    record holds one."""
    found = [selector_values(r).get(selector) for r in records]
    return float(np.mean(found)) if all(v is not None for v in found) else None


def selector_table(algo: str, groups: dict, tasks: list, score: dict, field: str) -> Table | None:
    """How well each offline selector the records hold ranks the sweep's points per task: Spearman's
    rank correlation of its values with the target scores and the regret of its choice, beside the
    expected regret of a point picked at random."""
    from mobody.bench.stats import spearman

    values: dict[str, dict[tuple, float]] = {}
    for key, group in groups.items():
        for name in SELECTORS:
            if (value := group_value(group, name)) is not None:
                values.setdefault(name, {})[key] = value
    if not values:
        return None
    names = [n for n in SELECTORS if n in values]
    rows, correlations, regrets = [], {n: [] for n in names}, {n: [] for n in names}
    chance = []  # what a selector has to beat: the expected regret of a point picked at random
    for task in tasks:
        points = [key for key in score if key[0] == task]
        best = max(score[k] for k in points)
        chance.append(best - float(np.mean([score[k] for k in points])))
        row = [task, str(len(points)), f"{chance[-1]:.2f}"]
        for name in names:
            if not all(k in values[name] for k in points):
                row.append("–")
                continue
            rho = spearman([values[name][k] for k in points], [score[k] for k in points])
            regret = best - score[max(points, key=lambda k: values[name][k])]
            correlations[name].append(rho)
            regrets[name].append(regret)
            row.append(f"ρ {rho:.2f}, regret {regret:.2f}")
        rows.append(row)
    mean_row = ["mean over tasks", "", f"{np.mean(chance):.2f}"]
    for name in names:
        defined = [r for r in correlations[name] if np.isfinite(r)]
        rho = float(np.mean(defined)) if defined else float("nan")
        mean_row.append(f"ρ {rho:.2f}, regret {np.mean(regrets[name]):.2f}" if regrets[name] else "–")
    rows.append(mean_row)
    return Table(
        f"{display_name(algo)}: how well each offline selector ranks the sweep",
        ["task", "points", "random pick: regret", *(SELECTORS[n] for n in names)],
        rows,
        [[""] * len(r) for r in rows],
        "ρ: Spearman's rank correlation between the selector's values and the target scores"
        f" ({field}) over the task's sweep points (1: the same order); regret: best score - the score"
        " of the point the selector picks; random pick: the expected regret of a point drawn uniformly"
        " (what a selector must beat). No target episodes are used by any selector",
    )


def headline(text: str, limit: int = 100) -> str:
    """A table's title from a caption or description: the text before its first parenthesis, cut
    at a word boundary with an ellipsis when longer than `limit` (never mid-word)."""
    text = text.split(" (", 1)[0].strip()
    if len(text) <= limit:
        return text
    return text[: text.rfind(" ", 0, limit)].rstrip(",;:") + " …"


def experiment_tables(records: list[dict], metric: str = "final") -> list[Table]:
    """For each paper experiment (`mobody.bench.experiments`) of which the records hold cells of at
    least two columns (on Table 1's tasks, one of them not a Table 1 algorithm at its defaults):
    ours (mean ± std over seeds) beside the paper's, per task and column; for an experiment with
    model MSE rows (Table 3), also each cell's model MSE along its final policy's target
    trajectories, one row per horizon (one step, and each rollout length)."""
    from mobody.bench.experiments import EXPERIMENTS, MSE_ROW, TABLE1

    field = "final_score" if metric == "final" else "last5_score"
    scores: dict[tuple[str, str], list[float]] = {}
    mses: dict[int, dict[tuple[str, str], list[float]]] = {}  # horizon -> cell -> values
    walls: dict[tuple[str, str], list[float]] = {}
    for record in records:
        cell = Cell(**record["cell"])
        scores.setdefault((cell.task, cell.label), []).append(record[field])
        for horizon, value in model_mses(record.get("model_mse")):
            mses.setdefault(horizon, {}).setdefault((cell.task, cell.label), []).append(value)
        wall = record.get("timings", {}).get("cell_wall_seconds")
        if wall is not None:
            walls.setdefault((cell.task, cell.label), []).append(wall)
    # Table 1's algorithms at their defaults on its tasks: an experiment on those tasks whose
    # present columns are all among them (the beyond-paper table's IQL, DARA and MOBODY) adds
    # nothing to the main comparison (`tables.paper_comparison_table`)
    table1 = [e for e in EXPERIMENTS.values() if e.table == TABLE1]
    table1_labels = {c.cell("", 0).label for e in table1 for c in e.columns}
    table1_tasks = {t for e in table1 for t in e.task_names()}
    tables = []
    for name, experiment in EXPERIMENTS.items():
        if experiment.table == TABLE1:  # the report's main comparison (`tables.paper_comparison_table`)
            continue
        if experiment.runtime:
            table = _runtime_table(name, experiment, records, walls)
            if table is not None:
                tables.append(table)
            continue
        tasks = experiment.task_names()
        labels = {column.cell("", 0).label: column.id for column in experiment.columns}
        present = {label for label in labels for task in tasks if (task, label) in scores}
        if len(present) < 2 or (set(tasks) <= table1_tasks and present <= table1_labels):
            continue
        table = experiment.paper_table()
        names = table.get("column_names") or {c.id: display_name(c.algo) for c in experiment.columns}
        header = ["task"] + [names.get(column, column) for column in labels.values()]
        if experiment.transposed:  # the paper's row ids are our columns
            header = ["task"] + [f"{column} target transitions" for column in labels.values()]
        blocks = [("", scores, None, 2)]
        if experiment.model_mse:  # the paper's one MSE row (no horizon given) beside each of ours
            blocks += [(f" (model MSE, {mse_label(h)})", mses[h], MSE_ROW, 3) for h in sorted(mses)]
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
        printed = table.get("printed_totals")
        if printed and not experiment.transposed:  # Tables 4 and 5 print a total per column
            rows.append([f"Total (paper, printed, {len(tasks)} tasks)"] + [
                "–" if printed.get(column) is None else f"{printed[column]:.2f}" for column in labels.values()
            ])  # fmt: skip
            marks.append([""] * len(rows[-1]))
        columns_note = "; ".join(f"{names.get(column, column)} = {label}" for label, column in labels.items())
        note = f"`mobody bench run --grid {name}`; {experiment.description}. Columns: {columns_note}"
        if experiment.model_mse:
            note += (
                "; model MSE: next-state MSE (mean over rows and dims) of the cell's dynamics model"
                " along target transitions of its final policy (`model_mse` in its record), one step"
                ' and each open-loop rollout horizon the records hold; the paper\'s "rollout MSE"'
                " gives no horizon, so its number stands beside each"
            )
        title = headline(experiment.description)
        if table:
            title = f"{headline(table['caption'])} (ours, paper in brackets)"
        tables.append(Table(title, header, rows, marks, note))
    return tables


def model_mses(model_mse: dict | None) -> list[tuple[int, float]]:
    """(horizon, MSE) pairs of a record's `model_mse`: the one-step error (horizon 1) and the
    open-loop rollout's at its horizon."""
    if not model_mse:
        return []
    pairs = [(1, float(model_mse["one_step"]))]
    if model_mse.get("rollout") is not None and model_mse.get("horizon"):
        pairs.append((int(model_mse["horizon"]), float(model_mse["rollout"])))
    return pairs


def mse_label(horizon: int) -> str:
    return "1 step" if horizon == 1 else f"{horizon}-step rollout"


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
