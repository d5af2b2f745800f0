"""The Gaussian ensemble's settings (`Config`) and what training records (`GaussianInfo`)."""

from __future__ import annotations

import dataclasses
from typing import Any

from mobody.checks import Checked, ConfigError


@dataclasses.dataclass(frozen=True)
class Config(Checked):
    """Gaussian-ensemble settings: OfflineRL-Kit's, with the MOBODY paper's 3 x 256 network."""

    num_members: int = 7
    """Ensemble size E."""
    num_elites: int = 5
    """Members with the lowest holdout MSE that `step` samples from."""
    hidden_dims: tuple[int, ...] = (256, 256, 256)
    """Hidden widths (the paper's "Transition (256, 256, 256)"; OfflineRL-Kit: 4 x 200)."""
    weight_decays: tuple[float, ...] = (2.5e-5, 5e-5, 7.5e-5, 1e-4)
    """L2 weight of each layer's kernels (one per hidden layer plus the output layer)."""
    lr: float = 1e-3
    """Adam learning rate."""
    batch_size: int = 256
    """Rows per member per gradient step."""
    holdout_ratio: float = 0.2
    """Fraction of the pooled rows held out for validation, before the cap."""
    max_holdout: int = 1000
    """Cap on the holdout size."""
    max_epochs_since_update: int = 5
    """Stop after this many consecutive epochs in which no member improved."""
    improvement_threshold: float = 0.01
    """A member improves when its holdout MSE drops by more than this fraction of its best."""
    max_epochs: int | None = None
    """Optional cap on training epochs (None: early stopping only, as OfflineRL-Kit)."""
    logvar_bound_coef: float = 0.01
    """Weight of sum(max_logvar) - sum(min_logvar) in the loss."""
    init_max_logvar: float = 0.5
    """Initial value of the learnable upper log-variance bound."""
    init_min_logvar: float = -10.0
    """Initial value of the learnable lower log-variance bound."""
    max_source_rows: int | None = None
    """Optional cap on the source rows the ensemble trains on: a random subset of this size, drawn
    once before the pooled holdout split (None: all rows, as OfflineRL-Kit). The compute budget of
    MOBODY's `dynamics.max_source_rows` for MOPO; the policy phase still uses every source row."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.num_members < 1 or not 1 <= self.num_elites <= self.num_members:
            raise ConfigError(
                f"need 1 <= num_elites <= num_members, got {self.num_elites}, {self.num_members}"
            )
        if len(self.weight_decays) != len(self.hidden_dims) + 1:
            raise ConfigError(
                f"weight_decays needs one value per hidden layer plus the output layer"
                f" ({len(self.hidden_dims) + 1}), got {len(self.weight_decays)}"
            )
        if self.batch_size < 1:
            raise ConfigError("batch_size must be >= 1")

    def to_dict(self) -> dict[str, Any]:
        values = dataclasses.asdict(self)
        if values["max_source_rows"] is None:  # added later: absent while unset, so old keys hold
            del values["max_source_rows"]
        return values

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> Config:
        """Inverse of `to_dict` (JSON turns tuples into lists)."""
        fields = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items() if k in fields})


@dataclasses.dataclass(frozen=True)
class GaussianInfo:
    """What training produced besides the parameters: elites, validation history, speed."""

    config: Config
    obs_dim: int
    act_dim: int
    seed: int
    elites: tuple[int, ...]
    """Members `step` samples from, best first."""
    best_holdout_mse: tuple[float, ...]
    """Per member: best holdout MSE (that of the restored snapshot)."""
    epochs: int
    stop_reason: str
    """early_stop or max_epochs."""
    grad_steps: int
    """Ensemble gradient steps in all (each updates every member)."""
    train_seconds: float
    steps_per_second: float
    """Ensemble gradient steps per second, over the epochs that did not compile."""
    val_history: tuple[tuple[float, ...], ...]
    """Per epoch, per member holdout MSE."""
    source_rows: int
    """Source rows in the pooled data (those with a next observation)."""
    target_rows: int
    """Target rows in the pooled data (after the source rows)."""
    holdout: tuple[int, ...]
    """Pooled rows (source first, then target) of the holdout."""

    def to_dict(self) -> dict[str, Any]:
        values = dataclasses.asdict(self)
        values["config"] = self.config.to_dict()
        return values

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> GaussianInfo:
        values = dict(values)
        values["config"] = Config.from_dict(values["config"])
        for name in ("elites", "best_holdout_mse", "holdout"):
            values[name] = tuple(values[name])
        values["val_history"] = tuple(tuple(row) for row in values["val_history"])
        return cls(**values)


def smoke_config(config: Config) -> Config:
    """A tiny ensemble for tests and smoke runs (MOPO's and MOBODY's A1 `smoke`)."""
    return dataclasses.replace(
        config,
        hidden_dims=(16, 16),
        weight_decays=(2.5e-5, 5e-5, 1e-4),
        num_members=3,
        num_elites=2,
        max_epochs=2,
    )
