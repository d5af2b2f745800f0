"""The file format of every trained model (dynamics ensembles, BOSA's CVAEs, REAG's return labels) on
disk: `data_dir()/dynamics/<name>.msgpack`, keyed by what determines them.

Each wing's key (`latent.cache`, `gaussian.cache`) hashes its model config, the datasets'
checksums (`Dataset.checksum()`, arrays only) and the seed, plus a format number bumped when
training code changes results. The authors cache one model per task under
`pretrained_dynamics/<env>/...` (T:841-880) and reload it regardless of the settings; keying by
content means a changed config or dataset trains a new model instead. Files are written
atomically (`atomic_path`), so an interrupted save leaves no file. The lock that makes concurrent
users train a model once is `mobody.artifacts.cached`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import flax.serialization
import jax
import numpy as np

from mobody.data.store import atomic_path, content_key, data_dir

__all__ = ["content_key", "model_path", "pair_model_path", "read_model", "write_model"]


def model_path(name: str) -> Path:
    """Where the dynamics model file `name` lives: `data_dir()/dynamics/name`."""
    return data_dir() / "dynamics" / name


def pair_model_path(model: str, cache_format: int, config: dict, datasets, seed: int | None) -> Path:
    """The cache file of a model trained on a run's `source` and `target` datasets:
    `<model>-<sha256 of the model, format, config, both checksums and seed>.msgpack`."""
    identity = {
        "model": model,
        "format": cache_format,
        "config": config,
        "source": datasets["source"].checksum(),
        "target": datasets["target"].checksum(),
        "seed": seed,
    }
    return model_path(f"{model}-{content_key(identity)}.msgpack")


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
