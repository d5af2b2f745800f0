"""The report's headline comparison: does MOBODY lead? Per task, each MOBODY form (the default
cells and each sweep point of MOBODY) against the best of the other algorithms the run has,
beside the paper's margin over the same algorithms, and the forms against the default form.
"""

from __future__ import annotations

import math

import numpy as np

from mobody.bench.grid import target_rows_item
from mobody.bench.tables import (
    Results,
    Table,
    display_name,
    improvement_text,
    paper_table,
    score_text,
    usual_seed_count,
)

SENTENCES_UP_TO = 4
"""The note says in words how this many forms fare at most (a wide sweep's rows say the rest)."""


def is_mobody(label: str) -> bool:
    """MOBODY's default cells (`mobody`) or one of its sweep points (`mobody[...]`)."""
    return label == "mobody" or label.startswith("mobody[")


def _base(label: str) -> str:
    """The algorithm of a label: `mopo` for `mopo[penalty=5]`."""
    return label.partition("[")[0]


def _paired(results: Results, x: str, y: str, task: str) -> tuple[np.ndarray, np.ndarray]:
    """x's and y's scores on the seeds both ran (the same data and model seed)."""
    seeds_x, seeds_y = results.seeds[x][task], results.seeds[y][task]
    shared = sorted(set(seeds_x) & set(seeds_y))
    pick = lambda algo, seeds: np.array([results.scores[algo][task][seeds.index(s)] for s in shared])  # noqa: E731
    return pick(x, seeds_x), pick(y, seeds_y)


def _rivals(results: Results, task: str, form: str) -> dict[str, float]:
    """The other algorithms' mean scores on `task` (with as many target rows as `form`); a mean
    that is not a number (a diverged run) cannot be the best, and is left out."""
    means = {
        a: float(results.scores[a][task].mean())
        for a in results.algos
        if not is_mobody(a) and task in results.scores[a] and target_rows_item(a) == target_rows_item(form)
    }
    return {a: m for a, m in means.items() if math.isfinite(m)}


def _paper_margin(task: str, rivals: list[str]) -> tuple[float, str] | None:
    """The paper's MOBODY minus its best of the same algorithms on `task` (and that algorithm)."""
    cells = paper_table()["cells"].get(task, {})
    listed = sorted({_base(a) for a in rivals} & set(cells) - {"mobody"})
    if "mobody" not in cells or not listed:
        return None
    best = max(listed, key=lambda a: cells[a][0])
    return cells["mobody"][0] - cells[best][0], best


def _signed(value: float) -> str:
    return f"{value:+.2f}" if math.isfinite(value) else "–"


def margin_table(results: Results, reps: int = 2000) -> Table | None:
    """A row per (MOBODY form, task), then one per form over all its tasks: its score, the best
    other algorithm of the task (by mean), the margin between them, the paper's margin over the
    same algorithms, on how many seeds the form beat that algorithm's run on the same seed, the
    probability of improvement with its stratified-bootstrap CI, and a sweep point's difference
    from the default form on shared seeds. None without a MOBODY form and another algorithm."""
    forms = [a for a in results.algos if is_mobody(a)]
    forms = sorted(forms, key=lambda a: a != "mobody")  # the default form first
    if not forms or not any(not is_mobody(a) for a in results.algos):
        return None
    usual_n = usual_seed_count(results)
    variants = len(forms) > 1
    rows, summary = [], []
    for form in forms:
        margins, paper_margins, ahead, shared_seeds, ours, best_of = [], [], 0, 0, {}, {}
        for task in results.tasks:
            rivals = _rivals(results, task, form)
            if task not in results.scores[form] or not rivals:
                continue
            best = max(rivals, key=rivals.get)
            ours_here = results.scores[form][task]
            margin = float(ours_here.mean()) - rivals[best]
            x, y = _paired(results, form, best, task)
            ahead += int((x > y).sum())
            shared_seeds += x.size
            paper = _paper_margin(task, list(rivals))
            if math.isfinite(margin):  # (a form's diverged run: its row shows it, no sum counts it)
                margins.append(margin)
                ours[task], best_of[task] = results.scores[form][task], results.scores[best][task]
                if paper is not None:
                    paper_margins.append(paper[0])
            row = [
                task,
                display_name(form),
                score_text(results.scores[form][task], usual_n),
                f"{display_name(best)} {score_text(results.scores[best][task], usual_n)}",
                _signed(margin),
                "–" if paper is None else f"{_signed(paper[0])} (over {display_name(paper[1])})",
                f"{int((x > y).sum())} / {x.size}" if x.size else "– (no seed in common)",
                improvement_text({task: ours_here}, {task: results.scores[best][task]}, reps),
            ]
            if variants:
                row.append(_against_default(results, form, task))
            rows.append(row)
        if not margins:
            continue
        lead = sum(m > 0 for m in margins)
        summary.append(_sentence(form, margins, lead))
        if len(margins) == 1:
            continue  # its one task's row says it all
        row = [
            f"all {len(margins)} tasks",
            display_name(form),
            f"leads on {lead} of {len(margins)}",
            "",
            f"{_signed(float(np.mean(margins)))} (mean)",
            f"{_signed(float(np.mean(paper_margins)))} (mean)" if len(paper_margins) == len(margins) else "–",
            f"{ahead} / {shared_seeds}",
            improvement_text(ours, best_of, reps),
        ]
        if variants:
            row.append(_against_default(results, form, None))
        rows.append(row)
    if not rows:
        return None
    header = ["task", "MOBODY form", "score", "best other (by mean)", "margin", "paper's margin",
              "seeds ahead", "P(form > best other)"]  # fmt: skip
    if variants:
        header.append("against MOBODY's default form")
    said = summary[:SENTENCES_UP_TO]
    if len(summary) > len(said):
        said.append(f"({len(summary) - len(said)} more forms in the table.)")
    note = (
        " ".join(said) + " Margin: the form's mean minus the best other algorithm's mean on that task, chosen"
        " after the fact (which favours it), among the algorithms with as many target rows; the"
        " paper's: its MOBODY minus its best of the same algorithms (Table 1, 1M steps). Seeds"
        " ahead: seeds on which the form's run beat that algorithm's run on the same seed. P: over"
        " all seed pairs, 95% stratified-bootstrap CI in brackets"
    )
    if variants:
        note += "; against the default form: the mean ± std of the paired differences on shared seeds"
    note += "."
    marks = [[""] * len(row) for row in rows]  # (the margin's sign says who leads)
    return Table("Does MOBODY lead? Each form against the best other algorithm", header, rows, marks, note)


def _against_default(results: Results, form: str, task: str | None) -> str:
    """The form minus the default form on shared seeds, for one task or pooled over tasks."""
    if form == "mobody" or "mobody" not in results.scores or target_rows_item(form):
        return "–"  # (a form on fewer target rows has no default form on as many)
    tasks = [task] if task else [t for t in results.tasks if t in results.scores[form]]
    diffs = []
    for t in tasks:
        if t in results.scores["mobody"]:
            x, y = _paired(results, form, "mobody", t)
            diffs.extend(x - y)
    if not diffs:
        return "–"
    diffs = np.array(diffs)
    better = int((diffs > 0).sum())
    spread = f" ± {diffs.std():.2f}" if diffs.size > 1 else ""
    return f"{diffs.mean():+.2f}{spread} (better on {better} / {diffs.size} seeds)"


def _sentence(form: str, margins: list[float], lead: int) -> str:
    name, n = display_name(form), len(margins)
    if n == 1:
        verb = "leads" if lead else "does not lead"
        return f"{name} {verb} on its one task (margin {_signed(margins[0])})."
    mean = _signed(float(np.mean(margins)))
    if lead == 0:
        return f"{name} leads on none of its {n} tasks (mean margin {mean})."
    return f"{name} leads on {lead} of {n} tasks (mean margin {mean}, largest {_signed(max(margins))})."
