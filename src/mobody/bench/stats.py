"""Aggregate statistics over tasks and seeds (Agarwal et al. 2021, "Deep RL at the edge of the
statistical precipice"): interquartile mean, stratified-bootstrap confidence intervals and the
probability of improvement. Scores come as {task: array of per-seed scores}.
"""

from __future__ import annotations

import numpy as np


def iqm(values) -> float:
    """Interquartile mean: the mean of the middle 50% after dropping floor(n/4) values at each end
    (scipy.stats.trim_mean(x, 0.25), as rliable uses)."""
    x = np.sort(np.asarray(values, dtype=np.float64).ravel())
    if x.size == 0:
        raise ValueError("iqm of no values")
    cut = int(0.25 * x.size)
    return float(x[cut : x.size - cut].mean())


def iqm_over_tasks(scores: dict[str, np.ndarray]) -> float:
    """IQM of every (task, seed) score pooled."""
    return iqm(np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in scores.values()]))


def stratified_bootstrap_ci(
    scores: dict[str, np.ndarray],
    statistic=iqm_over_tasks,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile CI of `statistic` when the seeds of each task are resampled with replacement,
    task by task (the strata), as rliable's StratifiedBootstrap."""
    rng = np.random.default_rng(seed)
    arrays = {t: np.asarray(v, dtype=np.float64).ravel() for t, v in scores.items()}
    draws = np.empty(reps)
    for i in range(reps):
        resampled = {t: v[rng.integers(0, v.size, v.size)] for t, v in arrays.items()}
        draws[i] = statistic(resampled)
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(draws, [alpha, 1.0 - alpha])
    return float(low), float(high)


def probability_of_improvement(x: dict[str, np.ndarray], y: dict[str, np.ndarray]) -> float:
    """P(X > Y): over the tasks both have, the mean of P(x_i > y_j) over all seed pairs, ties
    counting one half (the Mann-Whitney U statistic / (n m), averaged over tasks)."""
    shared = [t for t in x if t in y]
    if not shared:
        raise ValueError("no task has scores for both")
    per_task = []
    for task in shared:
        a = np.asarray(x[task], dtype=np.float64).ravel()[:, None]
        b = np.asarray(y[task], dtype=np.float64).ravel()[None, :]
        per_task.append(float(np.mean((a > b) + 0.5 * (a == b))))
    return float(np.mean(per_task))


def probability_of_improvement_ci(
    x: dict[str, np.ndarray], y: dict[str, np.ndarray], reps: int = 2000, seed: int = 0
) -> tuple[float, float]:
    """Stratified-bootstrap 95% CI of P(X > Y): both algorithms' seeds resampled within each task."""
    rng = np.random.default_rng(seed)
    shared = [t for t in x if t in y]
    xa = {t: np.asarray(x[t], dtype=np.float64).ravel() for t in shared}
    ya = {t: np.asarray(y[t], dtype=np.float64).ravel() for t in shared}
    draws = np.empty(reps)
    for i in range(reps):
        draws[i] = probability_of_improvement(
            {t: v[rng.integers(0, v.size, v.size)] for t, v in xa.items()},
            {t: v[rng.integers(0, v.size, v.size)] for t, v in ya.items()},
        )
    low, high = np.quantile(draws, [0.025, 0.975])
    return float(low), float(high)


def ranks(values) -> np.ndarray:
    """Ranks 1..n of `values`, ties given their mean rank."""
    values = np.asarray(values, np.float64)
    order = np.argsort(values, kind="stable")
    ranked = np.empty(len(values))
    ranked[order] = np.arange(1, len(values) + 1)
    for value in np.unique(values):
        tied = values == value
        ranked[tied] = ranked[tied].mean()
    return ranked


def spearman(x, y) -> float:
    """Spearman's rank correlation of two equal-length sequences (NaN when either is constant or
    has fewer than 2 values)."""
    if len(x) < 2:
        return float("nan")
    rx, ry = ranks(x), ranks(y)
    if rx.std() == 0 or ry.std() == 0:
        return float("nan")
    return float(np.corrcoef(rx, ry)[0, 1])
