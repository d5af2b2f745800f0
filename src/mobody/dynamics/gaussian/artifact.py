"""The Gaussian model as a `mobody.artifacts.Artifact`: cache path, training, (de)serialisation, model.

Used as:

    dynamics, info = load_or_train(Config(), source, target, seed)   # or obtain(GaussianArtifact(...), ...)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path

import jax

from mobody.artifacts import Checkpoint, Progress, obtain
from mobody.data.dataset import Dataset
from mobody.dynamics.ensemble import ensemble_summary
from mobody.dynamics.gaussian.cache import cache_path, load, save
from mobody.dynamics.gaussian.config import Config, GaussianInfo
from mobody.dynamics.gaussian.inference import GaussianDynamics, untrained_dynamics
from mobody.dynamics.gaussian.training import check_data, train_gaussian


@dataclasses.dataclass(frozen=True)
class GaussianArtifact:
    """MOPO's Gaussian ensemble trained on the run's `source` and `target` datasets, pooled (no
    `source`, or `target_only`: the target alone, as MOBODY's A1 with a black-box model)."""

    config: Config
    seed: int = 0
    label: str = "gaussian dynamics"
    target_only: bool = False
    resumable = True  # `obtain` hands `train` a Checkpoint: a cut-off training resumes

    def _source(self, datasets: Mapping[str, Dataset]) -> Dataset | None:
        return None if self.target_only else datasets.get("source")

    def cache_path(self, datasets: Mapping[str, Dataset]) -> Path:
        return cache_path(self.config, self._source(datasets), datasets["target"], self.seed)

    def check(self, datasets: Mapping[str, Dataset]) -> None:
        check_data(self.config, self._source(datasets), datasets["target"])

    def train(
        self,
        datasets: Mapping[str, Dataset],
        progress: Progress | None = None,
        checkpoint: Checkpoint | None = None,
    ) -> tuple[GaussianDynamics, GaussianInfo]:
        source, target = self._source(datasets), datasets["target"]
        return train_gaussian(self.config, source, target, self.seed, progress, checkpoint)

    def save(self, path: Path, trained: tuple[GaussianDynamics, GaussianInfo]) -> None:
        save(path, *trained)

    def load(self, path: Path) -> tuple[GaussianDynamics, GaussianInfo]:
        return load(path)

    def model(self, trained: tuple[GaussianDynamics, GaussianInfo]) -> GaussianDynamics:
        return trained[0]

    def describe(self, trained: tuple[GaussianDynamics, GaussianInfo]) -> dict:
        return ensemble_summary(trained[1], "pooled source+target rows, [s' - s, r]")

    def untrained(self, obs_dim: int, act_dim: int, key: jax.Array) -> GaussianDynamics:
        return untrained_dynamics(self.config, obs_dim, act_dim, key)


def load_or_train(
    config: Config,
    source: Dataset | None,
    target: Dataset,
    seed: int,
    progress: Progress | None = None,
    retrain: bool = False,
) -> tuple[GaussianDynamics, GaussianInfo]:
    """The cached model for these inputs, or train it and cache it (`retrain=True` always trains)."""
    return obtain(GaussianArtifact(config, seed), {"source": source, "target": target}, progress, retrain)
