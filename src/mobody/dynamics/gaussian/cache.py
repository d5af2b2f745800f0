"""The Gaussian model on disk: `data_dir()/dynamics/gaussian-<sha256>.msgpack`, keyed by its inputs."""

from __future__ import annotations

import os
from pathlib import Path

from mobody.data.dataset import Dataset
from mobody.dynamics.gaussian.config import Config, GaussianInfo
from mobody.dynamics.gaussian.inference import GaussianDynamics, make_dynamics
from mobody.model_files import content_key, model_path, read_model, write_model

CACHE_FORMAT = 1
"""Part of the cache key: bump when a code change alters what training produces."""


def cache_key(config: Config, source: Dataset | None, target: Dataset, seed: int) -> str:
    """sha256 of the model kind, config, datasets' checksums, seed and cache format."""
    identity = {
        "model": "mopo-gaussian",
        "format": CACHE_FORMAT,
        "config": config.to_dict(),
        "source": None if source is None else source.checksum(),
        "target": target.checksum(),
        "seed": int(seed),
    }
    return content_key(identity)


def cache_path(config: Config, source: Dataset | None, target: Dataset, seed: int) -> Path:
    return model_path(f"gaussian-{cache_key(config, source, target, seed)}.msgpack")


def save(path: str | os.PathLike, dynamics: GaussianDynamics, info: GaussianInfo) -> None:
    write_model(path, CACHE_FORMAT, info.to_dict(), {"params": dynamics.params, "scaler": dynamics.scaler})


def load(path: str | os.PathLike) -> tuple[GaussianDynamics, GaussianInfo]:
    values, arrays = read_model(path, CACHE_FORMAT)
    info = GaussianInfo.from_dict(values)
    return make_dynamics(arrays["params"], arrays["scaler"], info), info
