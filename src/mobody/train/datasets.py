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


MIN_DRAW_ROWS = 10
"""The fewest rows a batch may be drawn from (`--target-rows 1` would train on one transition)."""

MAX_DRAWS_PER_ROW = 100
"""A batch may hold at most this many times the rows it draws from: more is a typo, each row
drawn a hundred times a step, and fills the memory (`--source-batch 100000000`)."""


def check_batches(draws: dict, datasets: dict[str, Dataset]) -> None:
    """Refuse a batch (`algo.draws`) drawn from fewer than `MIN_DRAW_ROWS` rows, or of more than
    `MAX_DRAWS_PER_ROW` times the rows it draws from: its dataset's, or, for a buffer the
    algorithm builds from the data (pooled, windows), all the data's. Writes nothing."""
    total = sum(len(d) for d in datasets.values())
    for batch, draw in draws.items():
        buffer, rows = draw[0], draw[1]
        have = len(datasets[buffer]) if buffer in datasets else total
        if have < MIN_DRAW_ROWS:
            raise MobodyError(
                f"the {batch} batch would be drawn from {have} row(s) of {buffer} data; a run needs at"
                f" least {MIN_DRAW_ROWS} (more --target-rows, or more data)"
            )
        if rows > MAX_DRAWS_PER_ROW * have:
            raise MobodyError(
                f"the {batch} batch of {rows:,} rows is more than {MAX_DRAWS_PER_ROW} times the {have:,}"
                f" rows it draws from ({buffer} data): use a smaller batch"
            )
