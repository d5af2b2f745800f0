"""Pretrained artifacts: models an algorithm needs before its first update, trained once and cached.

A dynamics model (MOBODY's latent ensemble, MOPO's Gaussian ensemble) is the artifact of today;
BOSA's CVAEs and REAG's critics are the next. An algorithm *declares* what it needs
(`Algorithm.artifacts(config) -> {name: Artifact}`); the engine (`mobody.train`, and the grid
runner once per task) calls `obtain` for each, which loads the cached result or trains and caches
it, and hands the jittable models to the algorithm's `setup` / `periodic`. Algorithms never touch
files.

An `Artifact` is a frozen description (its config and seed) that knows its content-keyed cache
path, how to train from the run's datasets, how to (de)serialise the result and how to turn it into
the model the algorithm uses. Its `train` is pure computation; all file I/O is `obtain`'s.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import jax

from mobody.data.dataset import Dataset
from mobody.locks import waiting_lock

log = logging.getLogger(__name__)

Progress = Callable[[dict], None]
"""Called after every epoch (or phase step) of an artifact's training with a dict of its numbers."""


@runtime_checkable
class Artifact(Protocol):
    """A pretrained model: what determines it, where it is cached, how it is trained and used."""

    label: str
    """Short name for messages and progress lines, e.g. "latent dynamics"."""

    def cache_path(self, datasets: Mapping[str, Dataset]) -> Path:
        """The file of the trained result: a hash of the config, the datasets' checksums and the seed."""
        ...

    def train(self, datasets: Mapping[str, Dataset], progress: Progress | None = None) -> Any:
        """Train from the run's datasets (`source`, `target`); pure computation, no file I/O."""
        ...

    def save(self, path: Path, trained: Any) -> None:
        """Write a `train` result to `path` atomically."""
        ...

    def load(self, path: Path) -> Any:
        """Read a result written by `save`."""
        ...

    def model(self, trained: Any) -> Any:
        """The jittable pytree the algorithm receives (e.g. a `LatentDynamics`)."""
        ...

    def untrained(self, obs_dim: int, act_dim: int, key: jax.Array) -> Any:
        """A model of the right shapes with initial parameters (speed benchmarks: a step costs the
        same whatever the model has learned)."""
        ...


def cached(
    path: Path, load: Callable, train: Callable, save: Callable, retrain: bool = False, label: str = ""
):
    """`load(path)` if the file exists (and not `retrain`), else `train()` then `save(path, result)`.

    An exclusive lock on `<path>.lock` around the check and the training makes concurrent
    processes that need the same result (grid cells, Ray workers on a shared store) train it
    once: the others wait, then load it.
    """
    with waiting_lock(path.with_suffix(".lock"), label or str(path)):
        if path.exists() and not retrain:
            log.info("%s: loading %s", label, path)
            return load(path)
        result = train()
        save(path, result)
        log.info("%s: saved %s", label, path)
        return result


def obtain(
    artifact: Artifact,
    datasets: Mapping[str, Dataset],
    progress: Progress | None = None,
    retrain: bool = False,
    path: Path | None = None,
) -> Any:
    """The trained result of `artifact` on `datasets`: loaded from its cache, or trained and cached.

    `path` (from `artifact.cache_path(datasets)`) may be passed when the caller already has it:
    the key hashes the datasets, which costs a second on a 1M-row source dataset.
    """
    path = artifact.cache_path(datasets) if path is None else path

    def train():
        return artifact.train(datasets, progress)

    return cached(path, artifact.load, train, artifact.save, retrain, artifact.label)


def obtain_models(
    artifacts: Mapping[str, Artifact],
    datasets: Mapping[str, Dataset],
    progress: Callable[[str], Progress | None] | None = None,
) -> dict[str, Any]:
    """{name: model} for an algorithm's declared artifacts (`progress(label)` makes each one's)."""
    return {
        name: artifact.model(obtain(artifact, datasets, progress(artifact.label) if progress else None))
        for name, artifact in artifacts.items()
    }
