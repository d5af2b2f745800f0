"""Which rows a run trains on, and what its config.json records of them."""

from __future__ import annotations

from mobody.data.dataset import Dataset
from mobody.dynamics.latent import LatentArtifact
from mobody.errors import MobodyError
from mobody.train.config import TrainConfig


def run_datasets(datasets: dict[str, Dataset], train: TrainConfig) -> dict[str, Dataset]:
    """The datasets a run trains on: the pair it was given, the target cut to its first
    `target_rows` (idempotent: a cut pair is returned as it is)."""
    rows = train.target_rows
    target = datasets.get("target")
    if rows is None or target is None or len(target) == rows:
        return datasets
    if rows > len(target):
        raise MobodyError(f"--target-rows {rows}: the target dataset has only {len(target)} transitions")
    return dict(datasets) | {"target": target.first(rows)}


def describe_datasets(datasets: dict[str, Dataset]) -> dict:
    """What config.json records of each dataset: checksum (hashes every array), size, store path."""
    described = {}
    for name, d in datasets.items():
        described[name] = {"checksum": d.checksum(), "size": len(d), "path": d.metadata.get("path")}
        if "first_rows" in d.metadata:  # `target_rows`: the first rows of the file at `path`
            described[name]["first_rows_of"] = d.metadata["first_rows"][1]
    return described


def has_latent_model(algo, config) -> bool:
    """Whether the algorithm with this config trains on MOBODY's latent dynamics model."""
    return any(isinstance(a, LatentArtifact) for a in algo.artifacts(config).values())
