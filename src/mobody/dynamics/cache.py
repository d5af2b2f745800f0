"""Trained dynamics models on disk: `data_dir()/dynamics/<sha256>.msgpack`, keyed by what determines them.

The key hashes the model config, both datasets' checksums (`Dataset.checksum()`, arrays only) and
the seed, plus a format number bumped when training code changes results. The authors cache one
model per task under `pretrained_dynamics/<env>/...` (T:841-880) and reload it regardless of the
settings; keying by content means a changed config or dataset trains a new model instead.
Files are written atomically (`atomic_path`), so an interrupted save leaves no file.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path

import flax.serialization
import jax
import numpy as np

from mobody.data.dataset import Dataset
from mobody.data.store import atomic_path, data_dir
from mobody.dynamics.latent import Config, Params
from mobody.dynamics.training import DynamicsInfo, Progress, train_dynamics

CACHE_FORMAT = 1
"""Part of the key: bump when a code change alters what training produces."""

log = logging.getLogger(__name__)


def content_key(identity: dict) -> str:
    """sha256 of a JSON-able description of what determines a model."""
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()


OPTIONAL_FIELDS = ("max_source_rows",)
"""Config fields added after CACHE_FORMAT 1: left out of the key while None (their old behaviour),
so models cached before they existed keep their keys."""


def key_config(config: Config) -> dict:
    """The config as it enters a cache key."""
    values = config.to_dict()
    return {k: v for k, v in values.items() if not (k in OPTIONAL_FIELDS and v is None)}


def cache_key(config: Config, source: Dataset | None, target: Dataset, seed: int) -> str:
    """sha256 of the config, the datasets' checksums, the seed and the cache format."""
    identity = {
        "format": CACHE_FORMAT,
        "config": key_config(config),
        "source": None if source is None or config.train_domains == "target_only" else source.checksum(),
        "target": target.checksum(),
        "seed": int(seed),
    }
    return content_key(identity)


def cache_path(config: Config, source: Dataset | None, target: Dataset, seed: int) -> Path:
    return data_dir() / "dynamics" / f"{cache_key(config, source, target, seed)}.msgpack"


def write_model(path: str | os.PathLike, cache_format: int, info: dict, arrays: dict) -> None:
    """One msgpack file of a format number, a JSON-able info dict and a pytree of arrays, atomically."""
    state = {"format": cache_format, "info": json.dumps(info), "params": jax.tree.map(np.asarray, arrays)}
    with atomic_path(path) as tmp:
        tmp.write_bytes(flax.serialization.msgpack_serialize(state))


def read_model(path: str | os.PathLike, cache_format: int) -> tuple[dict, dict]:
    """(info dict, arrays) of a `write_model` file; a different format number is refused."""
    state = flax.serialization.msgpack_restore(Path(path).read_bytes())
    if state.get("format") != cache_format:
        raise ValueError(f"{path}: dynamics cache format {state.get('format')}, expected {cache_format}")
    return json.loads(state["info"]), jax.tree.map(jax.numpy.asarray, state["params"])


def save(path: str | os.PathLike, params: Params, info: DynamicsInfo) -> None:
    """Write parameters and info to one msgpack file, atomically."""
    write_model(path, CACHE_FORMAT, info.to_dict(), params)


def load(path: str | os.PathLike) -> tuple[Params, DynamicsInfo]:
    info, params = read_model(path, CACHE_FORMAT)
    return params, DynamicsInfo.from_dict(info)


def cached(path: Path, load, train, save, retrain: bool = False, label: str = "dynamics"):
    """`load(path)` if the file exists (and not `retrain`), else `train()`, `save(path, *result)`.

    An exclusive lock on `<path>.lock` around the check and the training makes concurrent
    processes that need the same model (grid cells, Ray workers on a shared store) train it once:
    the others wait, then load it.
    """
    import fcntl

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if path.exists() and not retrain:
            log.info("%s: loading %s", label, path)
            return load(path)
        result = train()
        save(path, *result)
        log.info("%s: saved %s", label, path)
        return result


def load_or_train(
    config: Config,
    source: Dataset | None,
    target: Dataset,
    seed: int,
    progress: Progress | None = None,
    retrain: bool = False,
) -> tuple[Params, DynamicsInfo]:
    """The cached model for these inputs, or train it and cache it (`retrain=True` always trains)."""

    def train():
        return train_dynamics(config, source, target, seed, progress)

    return cached(cache_path(config, source, target, seed), load, train, save, retrain)
