"""The report's figures (matplotlib, written as PNG and SVG): learning curves, the model
rollouts beside them, the IQM with its CIs, and the per-shift-level sums of the paper's Figure 5.
Each algorithm keeps one colour and line style across a report's figures (`algo_styles`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from mobody.bench.tables import Results, display_name, level_sums


def algo_styles(algos: list[str]) -> dict[str, dict]:
    """One colour and line style per algorithm, the same in every figure of a report (a line
    style too, so that two algorithms drawn on top of each other both stay visible)."""
    import matplotlib

    palette = matplotlib.colormaps["tab10" if len(algos) <= 10 else "tab20"].colors
    dashes = ("-", "--", "-.", ":")
    return {a: {"color": palette[i % len(palette)], "linestyle": dashes[i % 4]} for i, a in enumerate(algos)}


def _draw_curves(ax, results: Results, task: str, styles: dict) -> None:
    """Each algorithm's learning curve on `task`: mean ± std over seeds."""
    for algo in results.algos:
        runs = results.curves[algo].get(task)
        if not runs:
            continue
        length = min(len(r) for r in runs)
        steps = np.array([p[0] for p in runs[0][:length]])
        values = np.array([[p[1] for p in r[:length]] for r in runs])
        mean, std = values.mean(0), values.std(0)
        ax.plot(steps, mean, label=display_name(algo), **styles[algo])
        ax.fill_between(steps, mean - std, mean + std, alpha=0.15, color=styles[algo]["color"])
    ax.set_xlabel("gradient steps", fontsize=8)
    ax.set_ylabel("normalized score", fontsize=8)
    ax.tick_params(labelsize=7)


def _legend(fig, axes, width: float, height: float) -> None:
    """One legend for the figure, above its panels, in as many rows as its width needs."""
    found = {}
    for ax in np.ravel(axes):
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            found.setdefault(label, handle)
    if not found:
        return
    column = 0.7 + 0.07 * max(map(len, found))  # inches a legend entry takes at fontsize 8
    ncol = max(1, min(len(found), int(width // column)))
    lines = math.ceil(len(found) / ncol)
    fig.legend(list(found.values()), list(found), loc="upper center", ncol=ncol, frameon=False, fontsize=8)
    fig.tight_layout(rect=(0, 0, 1, 1 - (0.1 + 0.19 * lines) / height))  # room for the legend


def plot_curves(results: Results, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks, styles = results.tasks, algo_styles(results.algos)
    cols = min(4, len(tasks))
    rows = math.ceil(len(tasks) / cols)
    width, height = max(4.0 * cols, 7.0), 3.0 * rows + 0.6
    fig, axes = plt.subplots(rows, cols, figsize=(width, height), squeeze=False)
    for ax, task in zip(axes.ravel(), tasks, strict=False):
        _draw_curves(ax, results, task, styles)
        ax.set_title(task, fontsize=9)
    for ax in axes.ravel()[len(tasks) :]:
        ax.axis("off")
    _legend(fig, axes, width, height)
    return _save(fig, out / "curves")


def plot_rollouts(results: Results, out: Path) -> list[Path]:
    """Per task, beside its learning curves, the model rollouts' mean uncertainty, reward
    penalty and kept share at each evaluation (mean over seeds) of the cells that log them: how
    the policy scored next to what it trained on."""
    algos = [a for a in results.algos if a in results.rollouts]
    if not algos:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    styles = algo_styles(results.algos)
    tasks = [t for t in results.tasks if any(t in results.rollouts[a] for a in algos)]
    names = ("mean uncertainty u (kept rows)", "mean penalty beta*u", "share of rows kept")
    width, height = 16.0, 2.9 * len(tasks) + 0.6
    fig, axes = plt.subplots(len(tasks), 1 + len(names), figsize=(width, height), squeeze=False)
    for row, task in zip(axes, tasks, strict=True):
        _draw_curves(row[0], results, task, styles)
        row[0].set_title(f"{task}: learning curves", fontsize=8)
        drawn = [False] * len(names)
        for algo in algos:
            runs = results.rollouts[algo].get(task)
            if not runs:
                continue
            length = min(len(r) for r in runs)
            points = [[p[: 1 + len(names)] for p in r[:length]] for r in runs]
            values = np.array([[[np.nan if v is None else v for v in p] for p in r] for r in points], float)
            for i, ax in enumerate(row[1:]):
                if np.isfinite(values[:, :, i + 1]).all():
                    mean = values[:, :, i + 1].mean(0)  # a marker per evaluation: one is a point
                    label = display_name(algo)
                    ax.plot(values[0, :, 0], mean, marker="o", markersize=3, label=label, **styles[algo])
                    drawn[i] = True
        for ax, name, any_line in zip(row[1:], names, drawn, strict=True):
            ax.set_title(f"{task}: {name}", fontsize=8)
            ax.set_xlabel("gradient steps", fontsize=8)
            ax.tick_params(labelsize=7)
            if not any_line:  # an empty panel would read as a plotting fault
                note = "no run of this task logs it\n(MOBODY's rollout filter does;\nMOPO keeps every row)"
                ax.text(
                    0.5, 0.5, note, ha="center", va="center", transform=ax.transAxes, fontsize=8, color="0.4"
                )
                ax.set_xticks([])
                ax.set_yticks([])
    _legend(fig, axes, width, height)
    return _save(fig, out / "rollouts")


def plot_aggregate(results: Results, intervals: dict, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    algos, styles = results.algos, algo_styles(results.algos)
    fig, ax = plt.subplots(figsize=(5, 0.5 * len(algos) + 1))
    for i, algo in enumerate(algos):
        value, low, high = intervals[algo]
        ax.plot([low, high], [i, i], linewidth=6, alpha=0.5, color=styles[algo]["color"])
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

    shifts = sorted({s for s, _ in sums}, key=lambda s: s != "gravity")
    fig = _grouped_bars(sums, shifts, results.algos, lambda v: v, "{} shift")
    return _save(fig, out / "levels")


def plot_figure3(records: list[dict], out: Path, metric: str = "final") -> list[Path]:
    """The paper's Figure 3: sums over the kinematic, morphology and manipulation tasks per level."""
    from mobody.bench.tuned_tables import GROUPS, _algo_order, figure3_sums

    sums = figure3_sums(records, "final_score" if metric == "final" else "last5_score")
    if not sums:
        return []
    import matplotlib

    matplotlib.use("Agg")

    groups = [g for g in GROUPS if any(key[0] == g for key in sums)]
    algos = sorted({a for values in sums.values() for a in values}, key=_algo_order)
    fig = _grouped_bars(sums, groups, algos, lambda v: v[0], "{} tasks")
    return _save(fig, out / "figure3")


def _grouped_bars(sums: dict, panels: list, algos: list, height, title: str):
    """One panel per first key of `sums` ((panel, level) -> {algo: value}), a bar per algorithm
    and level; `height(value)` is the bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.2), squeeze=False)
    width = 0.8 / len(algos)
    for ax, panel in zip(axes[0], panels, strict=True):
        levels = [lv for key, lv in sums if key == panel]
        for j, algo in enumerate(algos):
            heights = [height(sums[(panel, lv)][algo]) if algo in sums[(panel, lv)] else 0.0 for lv in levels]
            ax.bar(np.arange(len(levels)) + j * width, heights, width, label=display_name(algo))
        ax.set_xticks(np.arange(len(levels)) + 0.4 - width / 2, levels)
        ax.set_title(title.format(panel))
        ax.set_xlabel("shift level")
        ax.set_ylabel("sum of normalized scores")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    return fig


def _save(fig, stem: Path) -> list[Path]:
    import matplotlib.pyplot as plt

    paths = [stem.with_suffix(".png"), stem.with_suffix(".svg")]
    fig.savefig(paths[0], dpi=110)
    fig.savefig(paths[1])
    plt.close(fig)
    return paths
