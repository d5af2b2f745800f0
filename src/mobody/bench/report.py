"""`mobody bench report`: the paper's tables, figures and aggregate statistics from a results directory.

Writes `report.md`, a self-contained `report.html` (figures inlined) and the figures as PNG and
SVG: the per-task table (normalized target score, mean ± std over seeds, best and second best
marked, column totals), whether MOBODY leads the best other algorithm per task
(`mobody.bench.margin`), the same cells as the paper reports them (Table 1, shipped in
`paper_table1.json`), the dynamics models and the data the runs trained on, the per-shift-level
sums of the paper's Figure 5, learning curves, and the IQM with stratified-bootstrap 95% CIs and
the probability of improvement. The tables are `mobody.bench.tables`,
`mobody.bench.provenance_tables` and `mobody.bench.experiment_tables`, the figures
`mobody.bench.figures`; this module assembles them (their names are importable from here too).
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

from mobody.bench.experiment_tables import experiment_tables, sweep_tables
from mobody.bench.figures import plot_aggregate, plot_curves, plot_figure3, plot_levels, plot_rollouts
from mobody.bench.margin import margin_table
from mobody.bench.model_scores import model_parts_table, model_scores_table
from mobody.bench.provenance_tables import data_table, model_table
from mobody.bench.results import read_scores
from mobody.bench.tables import (
    ALGO_ORDER,
    Results,
    Table,
    aggregate_table,
    collect,
    display_name,
    improvement_table,
    iqm_intervals,
    level_sums,
    level_table,
    paper_comparison_table,
    paper_table,
    per_task_tables,
    score_table,
    score_text,
    to_html,
    to_markdown,
)
from mobody.bench.tuned_tables import figure3_table, tuned_tables
from mobody.data.store import atomic_path
from mobody.errors import MobodyError

__all__ = [
    "ALGO_ORDER",
    "CSS",
    "REPORT_MARK",
    "Results",
    "Table",
    "aggregate_table",
    "collect",
    "display_name",
    "experiment_tables",
    "improvement_table",
    "iqm_intervals",
    "level_sums",
    "level_table",
    "paper_comparison_table",
    "paper_table",
    "plot_aggregate",
    "plot_curves",
    "plot_levels",
    "plot_rollouts",
    "report_dir",
    "score_table",
    "score_text",
    "sweep_tables",
    "to_html",
    "to_markdown",
    "write_report",
]


CSS = """body{font-family:system-ui,sans-serif;margin:2em;max-width:1400px}
table{border-collapse:collapse;margin:0.5em 0;font-size:13px}
td,th{border:1px solid #ccc;padding:3px 7px;text-align:right}td:first-child,th:first-child{text-align:left}
td.best{background:#00bcd4;font-weight:bold}td.second{background:#b2ebf2;font-weight:bold}
.note{color:#555;font-size:12px}img{max-width:100%}"""


ROLLOUTS_CAPTION = (
    "Learning curves beside the model rollouts of each refresh (mean over seeds): uncertainty, penalty,"
    " kept share"
)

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
    intervals = iqm_intervals(results, reps)
    tables = [score_table(results), margin_table(results, reps)]
    tables += [paper_comparison_table(results), level_table(results)]
    scores = read_scores(root)
    model_scores = [model_scores_table(records, scores), model_parts_table(records, scores)]
    tables += per_task_tables(records) + [model_table(records), *model_scores, data_table(records)]
    tables += [aggregate_table(results, intervals, reps), improvement_table(results, reps)]
    tables += sweep_tables(records, metric) + experiment_tables(records, metric)
    tables += tuned_tables(records, metric) + [figure3_table(records, metric)]
    tables = [t for t in tables if t is not None]
    figures = {
        "Learning curves (target-domain evaluations, mean ± std over seeds)": plot_curves(results, out),
        ROLLOUTS_CAPTION: plot_rollouts(results, out),
        "IQM with 95% stratified-bootstrap CIs": plot_aggregate(results, intervals, out),
        "Sum over robots per shift level": plot_levels(results, out),
        "Sums over the kinematic, morphology and manipulation tasks (Figure 3)": plot_figure3(
            records, out, metric
        ),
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
