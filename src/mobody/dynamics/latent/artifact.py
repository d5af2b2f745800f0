"""The latent model as a `mobody.artifacts.Artifact`: cache path, training, (de)serialisation, model.

Used as:

    params, info = load_or_train(Config(), source, target, seed)   # or obtain(LatentArtifact(...), ...)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path

import jax
import jax.numpy as jnp

from mobody.artifacts import Checkpoint, Progress, obtain
from mobody.data.dataset import Dataset
from mobody.dynamics.ensemble import ensemble_summary
from mobody.dynamics.latent.cache import cache_path, load, save
from mobody.dynamics.latent.config import Config, LatentInfo
from mobody.dynamics.latent.inference import LatentDynamics, make_dynamics
from mobody.dynamics.latent.model import LatentModel, Params
from mobody.dynamics.latent.training import check_data, train_latent


@dataclasses.dataclass(frozen=True)
class LatentArtifact:
    """MOBODY's latent ensemble trained on the run's `source` and `target` datasets.

    `config` is the variant-resolved `Config` (`variant_config`); the source is not used (nor
    keyed) when `config.train_domains == "target_only"`.
    """

    config: Config
    seed: int = 0
    label: str = "latent dynamics"
    resumable = True  # `obtain` hands `train` a Checkpoint: a cut-off training resumes

    def _source(self, datasets: Mapping[str, Dataset]) -> Dataset | None:
        return None if self.config.train_domains == "target_only" else datasets.get("source")

    def cache_path(self, datasets: Mapping[str, Dataset]) -> Path:
        return cache_path(self.config, self._source(datasets), datasets["target"], self.seed)

    def check(self, datasets: Mapping[str, Dataset]) -> None:
        check_data(self.config, datasets.get("source"), datasets["target"])

    def train(
        self,
        datasets: Mapping[str, Dataset],
        progress: Progress | None = None,
        checkpoint: Checkpoint | None = None,
    ) -> tuple[Params, LatentInfo]:
        source = datasets.get("source")  # target_only ignores it (but checks its dims, as train_latent)
        target = datasets["target"]
        return train_latent(self.config, source, target, self.seed, progress, checkpoint=checkpoint)

    def save(self, path: Path, trained: tuple[Params, LatentInfo]) -> None:
        save(path, *trained)

    def load(self, path: Path) -> tuple[Params, LatentInfo]:
        return load(path)

    def model(self, trained: tuple[Params, LatentInfo]) -> LatentDynamics:
        return make_dynamics(*trained)

    def describe(self, trained: tuple[Params, LatentInfo]) -> dict:
        return ensemble_summary(trained[1], "target rows, next state")

    def untrained(self, obs_dim: int, act_dim: int, key: jax.Array) -> LatentDynamics:
        """Initial parameters, elites 0..num_elites-1 (speed benchmarks)."""
        model = LatentModel(self.config, obs_dim, act_dim)
        elites = jnp.arange(self.config.num_elites, dtype=jnp.int32)
        return LatentDynamics(params=model.init(key), elites=elites, model=model)


def load_or_train(
    config: Config,
    source: Dataset | None,
    target: Dataset,
    seed: int,
    progress: Progress | None = None,
    retrain: bool = False,
) -> tuple[Params, LatentInfo]:
    """The cached model for these inputs, or train it and cache it (`retrain=True` always trains)."""
    return obtain(LatentArtifact(config, seed), {"source": source, "target": target}, progress, retrain)
