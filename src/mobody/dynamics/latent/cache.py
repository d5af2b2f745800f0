"""The latent model on disk: `data_dir()/dynamics/<sha256>.msgpack`, keyed by what determines it.

The key hashes the model config, both datasets' checksums (`Dataset.checksum()`, arrays only) and
the seed, plus a format number bumped when training code changes results (see
`mobody.model_files`). The source is left out of the key for `train_domains="target_only"`.
"""

from __future__ import annotations

import os
from pathlib import Path

from mobody.data.dataset import Dataset
from mobody.dynamics.latent.config import Config, LatentInfo
from mobody.dynamics.latent.model import Params
from mobody.model_files import content_key, model_path, read_model, write_model

CACHE_FORMAT = 1
"""Part of the key: bump when a code change alters what training produces."""

OPTIONAL_FIELDS = ("max_source_rows", "encoder_form")
"""Config fields added after CACHE_FORMAT 1: left out of the key while None (their old behaviour),
so models cached before they existed keep their keys."""


DECAY_2025_FORM = 2
"""Part of an `encoder_2025` model's key: 2 since the decay has the authors' 1/2 and trains the
other domain's action encoder too (models of the first form keep their old keys, unused)."""


def key_config(config: Config) -> dict:
    """The config as it enters a cache key."""
    values = config.to_dict()
    values = {k: v for k, v in values.items() if not (k in OPTIONAL_FIELDS and v is None)}
    if config.encoder_loss == "decay_2025":
        values["decay_2025_form"] = DECAY_2025_FORM
    return values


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
    return model_path(f"{cache_key(config, source, target, seed)}.msgpack")


def save(path: str | os.PathLike, params: Params, info: LatentInfo) -> None:
    """Write parameters and info to one msgpack file, atomically."""
    write_model(path, CACHE_FORMAT, info.to_dict(), params)


def load(path: str | os.PathLike) -> tuple[Params, LatentInfo]:
    info, params = read_model(path, CACHE_FORMAT)
    return params, LatentInfo.from_dict(info)
