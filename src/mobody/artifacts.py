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
import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import jax
import numpy as np

from mobody.data.dataset import Dataset
from mobody.errors import MobodyError
from mobody.locks import waiting_lock
from mobody.model_files import Checkpoint

log = logging.getLogger(__name__)

Progress = Callable[[dict], None]
"""Called after every epoch (or phase step) of an artifact's training with a dict of its numbers."""


@runtime_checkable
class Artifact(Protocol):
    """A pretrained model: what determines it, where it is cached, how it is trained and used.

    An artifact whose `train` refuses some datasets (too few rows for a holdout, other dims) also
    has `check(datasets)`, raising the same MobodyError: `check_trainable` calls it before a run
    writes anything. One that trains on any rows has none.
    """

    label: str
    """Short name for messages and progress lines, e.g. "latent dynamics"."""

    def cache_path(self, datasets: Mapping[str, Dataset]) -> Path:
        """The file of the trained result: a hash of the config, the datasets' checksums and the seed."""
        ...

    def train(self, datasets: Mapping[str, Dataset], progress: Progress | None = None) -> Any:
        """Train from the run's datasets (`source`, `target`); pure computation, no file I/O.

        An artifact with a class attribute `resumable = True` also takes `checkpoint=` (a
        `Checkpoint`): it saves each finished epoch there and resumes from the saved one.
        """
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


ARTIFACT_SUMMARY = "describe"
"""The optional method `describe(trained) -> dict` (JSON numbers and strings) of an artifact: what
a run records of the model it trained on beside its label and cache file (a dynamics ensemble: its
holdout MSEs, elites, epochs and why training stopped). An artifact without one records only those."""


def train_in_chunks(
    run_chunk: Callable[[Any, jax.Array], tuple[Any, dict]],
    state: Any,
    steps: int,
    key: jax.Array,
    phase: str,
    progress: Progress | None = None,
    chunk: int = 1_000,
) -> tuple[Any, dict]:
    """`steps` training steps of a pretrained piece as compiled chunks of `chunk` steps:
    `run_chunk(state, keys)` runs one (the keys of its steps: `split(fold_in(key, done), length)`)
    and returns the state and its mean metrics. After each chunk, a non-finite metric stops the
    training (MobodyError) and `progress` gets a line. Returns (state, {"steps", last metrics})."""
    done, summary, start = 0, {}, time.perf_counter()
    while done < steps:
        length = min(chunk, steps - done)
        state, metrics = run_chunk(state, jax.random.split(jax.random.fold_in(key, done), length))
        done += length
        summary = {name: float(value) for name, value in metrics.items()}
        if not all(np.isfinite(list(summary.values()))):
            raise MobodyError(f"{phase} diverged by step {done}: {summary}")
        if progress is not None:
            progress(
                {
                    "phase": phase,
                    "epoch": math.ceil(done / chunk),
                    "grad_steps": done,
                    "steps_per_second": done / max(time.perf_counter() - start, 1e-9),
                    "summary": ", ".join(f"{name} {value:.4g}" for name, value in summary.items()),
                }
            )
    return state, {"steps": done, **summary}


def cached(
    path: Path,
    load: Callable,
    train: Callable,
    save: Callable,
    retrain: bool = False,
    label: str = "",
    checkpoint: Checkpoint | None = None,
):
    """`load(path)` if the file exists (and not `retrain`), else `train()` then `save(path, result)`.

    An exclusive lock on `<path>.lock` around the check and the training makes concurrent
    processes that need the same result (grid cells, Ray workers on a shared store) train it
    once: the others wait, then load it. `checkpoint`, the one `train` writes its epochs to, is
    removed once the result is saved.
    """
    with waiting_lock(path.with_suffix(".lock"), label or str(path)):
        if path.exists() and not retrain:
            log.info("%s: loading %s", label, path)
            try:
                return load(path)
            except Exception as error:  # noqa: BLE001 - a torn or damaged file fails in many ways
                # mobody's own content-keyed file: training again rebuilds it (replaced atomically)
                log.warning("%s: %s does not load (%s: %s); training it again", label, path,
                            type(error).__name__, str(error)[:200])  # fmt: skip
        result = train()
        save(path, result)
        log.info("%s: saved %s", label, path)
        if checkpoint is not None:
            checkpoint.remove()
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
    checkpoint = None
    if getattr(artifact, "resumable", False):
        checkpoint = Checkpoint(Checkpoint.beside(path), fresh=retrain, label=artifact.label)

    def train():
        if checkpoint is None:
            return artifact.train(datasets, progress)
        return artifact.train(datasets, progress, checkpoint=checkpoint)

    return cached(path, artifact.load, train, artifact.save, retrain, artifact.label, checkpoint)


def check_trainable(artifacts: Mapping[str, Artifact], datasets: Mapping[str, Dataset]) -> None:
    """Refuse (MobodyError), before anything is written, datasets an artifact cannot train on."""
    for artifact in artifacts.values():
        check = getattr(artifact, "check", None)
        if check is not None:
            check(datasets)


def obtain_models(
    artifacts: Mapping[str, Artifact],
    datasets: Mapping[str, Dataset],
    progress: Callable[[str], Progress | None] | None = None,
) -> tuple[dict[str, Any], dict[str, dict]]:
    """({name: model}, {name: what a run records of it}) for an algorithm's declared artifacts
    (`progress(label)` makes each one's): the record is its label, its cache file's name and what
    its `describe` says (`ARTIFACT_SUMMARY`)."""
    models, described = {}, {}
    for name, artifact in artifacts.items():
        path = artifact.cache_path(datasets)
        trained = obtain(artifact, datasets, progress(artifact.label) if progress else None, path=path)
        models[name] = artifact.model(trained)
        describe = getattr(artifact, ARTIFACT_SUMMARY, None)
        described[name] = {"label": artifact.label, "file": path.name}
        if describe is not None:
            described[name] |= describe(trained)
    return models, described
