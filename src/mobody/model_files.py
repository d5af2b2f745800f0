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
import logging
import os
from pathlib import Path
from typing import Any

import flax.serialization
import jax
import numpy as np

from mobody.data.store import atomic_path, content_key, data_dir

__all__ = ["Checkpoint", "content_key", "model_path", "pair_model_path", "read_model", "write_model"]

log = logging.getLogger(__name__)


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


CHECKPOINT_FORMAT = 1
"""Format number of the `.partial` files; a file of another number is not resumed from."""


class Checkpoint:
    """The last finished epoch of a training that may be cut off, in `<cache file>.partial`.

    A long training (a dynamics ensemble on 1M rows takes hours on a CPU; a behaviour policy's
    SAC saves itself at each evaluation, `mobody.data.behavior`) writes its whole state here after
    every epoch, atomically: parameters, optimiser state, snapshots, row orders, the
    random key and its bookkeeping. Started again with the same inputs (the same cache path: the
    same config, datasets and seed), it resumes at the next epoch and ends with the model an
    uninterrupted training gives. Its owner removes the file once the result is saved (`cached`
    for a model, `mobody.data.make` for a behaviour policy); only this file is ever written or
    removed. `fresh=True` (a retrain) ignores an existing file.
    """

    def __init__(self, path: Path, fresh: bool = False, label: str = "") -> None:
        self.path, self.fresh, self.label = Path(path), fresh, label

    @staticmethod
    def beside(cache_file: Path) -> Path:
        return cache_file.with_name(cache_file.name + ".partial")

    def save(self, state: Any, info: dict) -> None:
        """Write `state` (a pytree of arrays, optax states included) and a JSON-able `info`
        (atomically, in the format of the model files: `model_files.write_model`)."""
        write_model(self.path, CHECKPOINT_FORMAT, info, flax.serialization.to_state_dict(state))

    def read(self) -> tuple[dict, Any] | None:
        """(info, raw state) of the saved epoch, or None (no file, a retrain, or an unreadable file:
        that one is overwritten by the next epoch's save)."""
        if self.fresh or not self.path.exists():
            return None
        try:
            return read_model(self.path, CHECKPOINT_FORMAT)
        except Exception as error:  # a damaged file must not stop a training that can start over
            log.warning("%s: not resuming from %s (%s); starting over", self.label, self.path, error)
            return None

    def restore(self, template: Any, raw: Any) -> Any | None:
        """The saved state in the structure of `template`, as device arrays; None (with a warning:
        the training starts over) when it does not fit, e.g. a file of an older layout."""
        try:
            state = flax.serialization.from_state_dict(template, raw)

            def fit(t, v):
                t, v = np.asarray(t), np.asarray(v)
                if t.shape != v.shape or t.dtype != v.dtype:
                    raise ValueError(f"an array of {v.shape} {v.dtype} where {t.shape} {t.dtype} goes")
                return jax.numpy.asarray(v)

            return jax.tree.map(fit, template, state)
        except Exception as error:
            log.warning("%s: not resuming from %s (%s); starting over", self.label, self.path, error)
            return None

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)
