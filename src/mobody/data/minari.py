"""Minari datasets: episodes (observations T+1, everything else T) flattened into transitions.

Minari stores the final observation of every episode, so no row loses its next observation.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from mobody.data.dataset import Dataset
from mobody.data.validate import DatasetError, check_domain, check_flag_values, resolve_task, validate
from mobody.errors import MobodyError

EPISODE_FIELDS = ("observations", "actions", "rewards", "terminations", "truncations")


def episodes_to_dataset(
    episodes: Iterable[Any], task: str | None = None, domain: str | None = None
) -> Dataset:
    """A validated `Dataset` from Minari `EpisodeData` objects or dicts with the same fields.

    An episode that ends neither terminated nor truncated (collection stopped) ends as a timeout.
    """
    spec = resolve_task(task)
    check_domain(domain)
    parts: dict[str, list[np.ndarray]] = {name: [] for name in ("obs", "next", "act", "rew", "term", "trunc")}
    count = unfinished = 0
    for index, episode in enumerate(episodes):
        fields = _episode_fields(episode, index)
        steps = len(fields["actions"])
        if steps == 0:
            continue
        terminations, truncations = fields["terminations"], fields["truncations"].copy()
        if not (terminations[-1] or truncations[-1]):
            truncations[-1] = True
            unfinished += 1
        observations = fields["observations"]
        parts["obs"].append(observations[:-1])
        parts["next"].append(observations[1:])
        parts["act"].append(fields["actions"])
        parts["rew"].append(fields["rewards"])
        parts["term"].append(terminations)
        parts["trunc"].append(truncations)
        count += 1
    if count == 0:
        raise DatasetError("no episodes with steps")
    dataset = Dataset(*(np.concatenate(parts[key]) for key in ("obs", "act", "rew", "next", "term", "trunc")))
    dataset.metadata = {"origin": "minari", "import": {"episodes": count, "unfinished_episodes": unfinished}}
    if spec is not None:
        dataset.metadata["task"] = spec.name
    if domain is not None:
        dataset.metadata["domain"] = domain
    validate(dataset, spec)
    return dataset


def _episode_fields(episode: Any, index: int) -> dict[str, np.ndarray]:
    raw = {
        name: episode.get(name) if isinstance(episode, Mapping) else getattr(episode, name, None)
        for name in EPISODE_FIELDS
    }
    for name, value in raw.items():
        if value is None:
            raise DatasetError(f"episode {index} has no {name!r}")
        if isinstance(value, Mapping):
            raise DatasetError(f"episode {index}: dict {name} are not supported, only arrays")
    fields = {name: np.asarray(value) for name, value in raw.items()}
    for name, value in fields.items():
        if value.ndim == 0:
            raise DatasetError(f"episode {index}: {name!r} is a scalar, expected one entry per step")
    steps = len(fields["actions"])
    if len(fields["observations"]) != steps + 1:
        raise DatasetError(
            f"episode {index} has {len(fields['observations'])} observations for {steps} actions,"
            f" expected {steps + 1}"
        )
    for name in ("rewards", "terminations", "truncations"):
        if len(fields[name]) != steps:
            raise DatasetError(f"episode {index} has {len(fields[name])} {name} for {steps} actions")
    for name in ("terminations", "truncations"):
        check_flag_values(name, fields[name], f"episode {index}")
        fields[name] = fields[name].astype(bool)
    return fields


def load_minari(dataset_id: str, task: str | None = None, domain: str | None = None) -> Dataset:
    """Download (if needed) and convert a Minari dataset; needs the optional `minari` package."""
    resolve_task(task)  # fail on a bad task or domain before a download
    check_domain(domain)
    try:
        import minari
    except ImportError as error:
        raise MobodyError("install the minari extra: pip install 'mobody[minari]'") from error
    source = minari.load_dataset(dataset_id, download=True)
    dataset = episodes_to_dataset(source.iterate_episodes(), task, domain)
    dataset.metadata["minari_id"] = dataset_id
    return dataset
