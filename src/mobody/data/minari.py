"""Minari datasets: episodes (observations T+1, everything else T) flattened into transitions.

Minari stores the final observation of every episode, so no row loses its next observation.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

import mobody
from mobody.data.dataset import Dataset
from mobody.data.validate import (
    DatasetError,
    check_domain,
    check_flag_values,
    clip_action_rows,
    resolve_task,
    validate,
)
from mobody.errors import MobodyError

EPISODE_FIELDS = ("observations", "actions", "rewards", "terminations", "truncations")


def episodes_to_dataset(
    episodes: Iterable[Any], task: str | None = None, domain: str | None = None, clip_actions: bool = False
) -> Dataset:
    """A validated `Dataset` from Minari `EpisodeData` objects or dicts with the same fields.

    An episode that ends neither terminated nor truncated (collection stopped) ends as a timeout.
    `clip_actions` clips the actions into [-1, 1] (the report's `clipped_action_rows`).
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
    if clip_actions:
        dataset.metadata["import"]["clipped_action_rows"] = clip_action_rows(dataset)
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


def _minari():
    try:
        import minari
    except ImportError:
        raise MobodyError("Minari datasets need the minari extra: pip install 'mobody[minari]'") from None
    return minari


EXPORT_ID = re.compile(r"(?:[A-Za-z0-9_-]+/)*[A-Za-z0-9_-]+-v[0-9]+")
"""An id `save_minari` writes: `(namespace/)name-vN`, letters, digits, _ and - only (no `.`, so no
`..` that would leave Minari's dataset folder)."""


def _local_ids(minari) -> list[str]:
    """Minari's local dataset ids; a damaged local folder is a one-line error, not a traceback."""
    try:
        return list(minari.list_local_datasets())
    except Exception as error:  # noqa: BLE001 - Minari reads every local folder's metadata
        message = f"Minari's local datasets cannot be listed ({error}); remove the damaged one"
        raise MobodyError(message) from None


def _check_env_spec(dataset_id: str, saved: dict, task: str | None, domain: str | None) -> None:
    """A dataset mobody exported names its task and domain in its env spec: refuse another
    domain, and another task's target data (source data fits every task of its robot)."""
    from mobody.envs import get_task

    if domain is not None and saved.get("domain", domain) != domain:
        raise MobodyError(
            f"Minari dataset {dataset_id!r} holds {saved['domain']} data (its env spec), not {domain}"
        )
    if task is None or "task" not in saved:
        return
    wanted, held = resolve_task(task), get_task(saved["task"])
    if (held.robot != wanted.robot) if saved.get("domain") == "source" else (held.name != wanted.name):
        raise MobodyError(
            f"Minari dataset {dataset_id!r} holds {held.name} data (its env spec), not {wanted.name}"
        )


def load_minari(
    dataset_id: str, task: str | None = None, domain: str | None = None, clip_actions: bool = False
) -> Dataset:
    """A Minari dataset (local, else downloaded where Minari can) as a validated `Dataset`; needs
    the optional `minari` package. `clip_actions` as in `episodes_to_dataset`."""
    resolve_task(task)  # fail on a bad task or domain before a download
    check_domain(domain)
    minari = _minari()
    try:
        source = minari.load_dataset(dataset_id, download=dataset_id not in _local_ids(minari))
    except Exception as error:  # noqa: BLE001 - Minari raises many kinds (id, network, file)
        raise MobodyError(f"Minari dataset {dataset_id!r}: {error}") from None
    env_spec = getattr(source, "env_spec", None)
    if str(getattr(env_spec, "id", "")).startswith("mobody/"):  # one of ours: kwargs task, domain
        _check_env_spec(dataset_id, dict(getattr(env_spec, "kwargs", None) or {}), task, domain)
    dataset = episodes_to_dataset(source.iterate_episodes(), task, domain, clip_actions)
    dataset.metadata["minari_id"] = dataset_id
    return dataset


def save_minari(dataset: Dataset, dataset_id: str, task: str, domain: str, description: str | None = None):
    """Write `dataset` as the local Minari dataset `dataset_id` (its episodes, with the env spec of
    the task's `domain` robot so Minari can recreate the env); refuses an id that exists."""
    from mobody.envs import make

    spec = resolve_task(task)
    check_domain(domain)
    if not EXPORT_ID.fullmatch(dataset_id):
        raise MobodyError(
            f"Minari id {dataset_id!r}: expected (namespace/)name-vN of letters, digits, _ and -,"
            " e.g. mobody/hopper-friction-0_5-source-v0"
        )
    minari = _minari()
    from minari.data_collector import EpisodeBuffer

    if dataset.next_observation_missing.any():
        raise MobodyError(
            f"{int(dataset.next_observation_missing.sum())} terminal rows have no next observation"
            " (an ODRL target file): a Minari episode needs every one"
        )
    if dataset_id in _local_ids(minari):
        raise MobodyError(f"a local Minari dataset {dataset_id!r} exists: choose another id")
    ends = np.flatnonzero(dataset.terminals | dataset.timeouts)
    if len(dataset) and (len(ends) == 0 or ends[-1] != len(dataset) - 1):
        ends = np.append(ends, len(dataset) - 1)  # an unmarked last row ends its episode (a cut)
    buffers, start = [], 0
    for end in ends:
        rows = slice(start, end + 1)
        observations = np.concatenate([dataset.observations[rows], dataset.next_observations[end : end + 1]])
        truncations = dataset.timeouts[rows].copy()
        truncations[-1] = not dataset.terminals[end]
        buffers.append(
            EpisodeBuffer(
                observations=observations,
                actions=dataset.actions[rows],
                rewards=dataset.rewards[rows],
                terminations=dataset.terminals[rows],
                truncations=truncations,
            )
        )
        start = end + 1
    env = make(spec.name, domain)
    try:
        return minari.create_dataset_from_buffers(
            dataset_id,
            buffers,
            env=env.spec,
            eval_env=env.spec,
            algorithm_name=str(dataset.metadata.get("behavior", {}).get("algorithm", "unknown")),
            author="mobody",
            author_email="none",
            code_permalink=f"mobody {mobody.__version__}",  # the code that made the rows (no URL to give)
            description=description or f"{spec.name} {domain} data exported by mobody",
        )
    except ValueError as error:
        raise MobodyError(f"Minari dataset {dataset_id!r}: {error}") from None
    finally:
        env.close()
