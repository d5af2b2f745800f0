"""A dataset at a glance: sizes, episode statistics and value ranges, as plain JSON values."""

from __future__ import annotations

from typing import Any

import numpy as np

from mobody.data.dataset import Dataset
from mobody.data.validate import DatasetError


def summarize(dataset: Dataset) -> dict[str, Any]:
    """Statistics to print and to log with runs; std is over episodes (ddof 0).

    A trailing episode without an end flag (an unvalidated dataset) still counts as an episode.
    """
    if len(dataset) == 0:
        raise DatasetError("cannot summarize an empty dataset")
    returns = dataset.episode_returns()
    ends = dataset.episode_ends
    if len(ends) == 0 or ends[-1] != len(dataset) - 1:
        ends = np.append(ends, len(dataset) - 1)
    lengths = np.diff(np.concatenate([[-1], ends]))
    return {
        "size": len(dataset),
        "obs_dim": dataset.obs_dim,
        "act_dim": dataset.act_dim,
        "episodes": len(returns),
        "episode_return": {
            "mean": float(returns.mean()),
            "std": float(returns.std()),
            "min": float(returns.min()),
            "max": float(returns.max()),
        },
        "episode_length": {
            "mean": float(lengths.mean()),
            "min": int(lengths.min()),
            "max": int(lengths.max()),
        },
        "terminals": int(dataset.terminals.sum()),
        "timeouts": int(dataset.timeouts.sum()),
        "next_observation_missing": int(dataset.next_observation_missing.sum()),
        "obs_min": dataset.observations.min(axis=0).tolist(),
        "obs_max": dataset.observations.max(axis=0).tolist(),
        "action_min": dataset.actions.min(axis=0).tolist(),
        "action_max": dataset.actions.max(axis=0).tolist(),
        "reward": {
            "min": float(dataset.rewards.min()),
            "max": float(dataset.rewards.max()),
            "mean": float(dataset.rewards.mean(dtype=np.float64)),
        },
    }


def _normalizer(behavior: dict):
    """Return -> normalized score with the behaviour record's reference returns, or None."""
    random, expert = behavior.get("reference_returns", (None, None))
    if None in (random, expert) or expert == random:
        return None
    return lambda value: 100.0 * (value - random) / (expert - random)


def _behavior(metadata: dict) -> dict | None:
    behavior = metadata.get("behavior") if isinstance(metadata, dict) else None
    return behavior if isinstance(behavior, dict) and "return" in behavior else None


def behaviour_level(metadata: dict) -> str | None:
    """One line on the behaviour policy of a made dataset: its normalized level, the band it was
    built for and whether it reached it (None for data without a behaviour record)."""
    behavior = _behavior(metadata)
    if behavior is None:
        return None
    low, high = behavior.get("accepted_returns", (None, None))
    normalized = _normalizer(behavior)
    if None in (low, high) or normalized is None:
        return f"behaviour return {behavior['return']:.1f}"
    verdict = "in its band" if behavior.get("in_band") else "MISSED its band"
    continued = behavior.get("continued_env_steps", 0)
    notes = [f"{continued} of them a continuation" if continued else ""]
    notes.append("policy shipped with mobody" if behavior.get("actor_only") else "")
    reason = behavior.get("shipped_outside_band")
    notes.append(f"shipped outside its band: {reason}" if reason else "")
    notes = "; ".join(note for note in notes if note)
    return (
        f"behaviour policy at normalized {normalized(behavior['return']):.1f}, {verdict}"
        f" [{normalized(low):.1f}, {normalized(high):.1f}] after {behavior.get('trained_env_steps', 0)}"
        " env steps of training" + (f" ({notes})" if notes else "")
    )


def complete_episode_returns(dataset: Dataset) -> np.ndarray:
    """Returns of the episodes that ran to their end: a termination, or the task's time limit
    (when the metadata names a task). An episode the collection cut off counts only partly and
    would pull the mean down, so it is left out."""
    ends = dataset.episode_ends
    returns = dataset.episode_returns()[: len(ends)]  # (a trailing episode without an end flag: out)
    complete = dataset.terminals[ends].astype(bool)
    task = dataset.metadata.get("task") if isinstance(dataset.metadata, dict) else None
    if isinstance(task, str):
        from mobody.envs import get_task

        try:
            complete |= dataset.episode_lengths() >= get_task(task).robot_spec.episode_steps
        except Exception:  # an imported dataset of a task this mobody does not know
            complete |= dataset.timeouts[ends].astype(bool)
    else:
        complete |= dataset.timeouts[ends].astype(bool)
    return returns[complete]


LEVEL_SE = 3.0
"""How many standard errors a dataset's mean episode return may lie from its behaviour policy's
band before `data_level` says the data is not at that level."""


def data_level(dataset: Dataset) -> dict[str, Any]:
    """What a run records of a dataset's level: its episodes and their mean return and, for made
    data, its behaviour policy's evaluated return, whether that was in the band it was built for,
    and both normalized with the build's reference returns (with the band). With a band: the
    complete episodes' normalized mean and standard error, and `data_at_level`, whether the band
    lies within `LEVEL_SE` standard errors of it (a data mean is a sample of a noisy policy's
    episodes, 9-19 of them in a 5,000-row target dataset; with one complete episode there is no
    standard error, `None`, and nothing to judge by: at level)."""
    returns = dataset.episode_returns()
    level: dict[str, Any] = {
        "episodes": int(len(returns)),
        "mean_return": float(returns.mean()) if len(returns) else None,
    }
    behavior = _behavior(dataset.metadata)
    if behavior is None:
        return level
    level |= {"behaviour_return": float(behavior["return"]), "in_band": bool(behavior.get("in_band"))}
    normalized = _normalizer(behavior)
    if normalized is not None:
        level["behaviour_normalized"] = normalized(behavior["return"])
        if level["mean_return"] is not None:
            level["normalized"] = normalized(level["mean_return"])
        low, high = behavior.get("accepted_returns", (None, None))
        if None not in (low, high):
            level["band"] = [normalized(low), normalized(high)]
            complete = normalized(complete_episode_returns(dataset))
            if len(complete):
                mean = float(complete.mean())
                se = (
                    float(complete.std(ddof=1) / np.sqrt(len(complete)))
                    if len(complete) > 1
                    else float("inf")
                )
                level |= {"complete_episodes": int(len(complete)), "complete_normalized": mean}
                level["complete_se"] = se if np.isfinite(se) else None  # one episode: no spread to judge by
                band_low, band_high = level["band"]
                level["data_at_level"] = bool(band_low - LEVEL_SE * se <= mean <= band_high + LEVEL_SE * se)
    return level


def level_text(level: dict, short: bool = False) -> str:
    """The data's own level as `data_level` gives it: '8 complete episodes at normalized 39.9 ±
    6.4 (standard error)' (short: '39.9 ± 6.4 (8 episodes)')."""
    se = level.get("complete_se")
    spread = f" ± {se:.1f}" if isinstance(se, int | float) else ""
    mean, n = level["complete_normalized"], level["complete_episodes"]
    if short:
        return f"{mean:.1f}{spread} ({n} episodes)"
    return f"{n} complete episodes at normalized {mean:.1f}{spread}" + (" (standard error)" if spread else "")
