"""A run's training settings (`TrainConfig`), the presets of `mobody train --preset`, and configs to
and from JSON (config.json)."""

from __future__ import annotations

import dataclasses
import typing

from mobody.checks import Checked, ConfigError


@dataclasses.dataclass(frozen=True)
class TrainConfig(Checked):
    steps: int = 1_000_000
    """Gradient steps."""
    eval_every: int = 5_000
    """Evaluate (and checkpoint) every this many steps; also the length of one compiled chunk."""
    eval_episodes: int = 10
    """Target-domain episodes per evaluation."""
    final_eval_episodes: int = 50
    """Episodes of the final evaluation (their returns are saved)."""
    seed: int = 0
    """Seed of initialisation, sampling and evaluation (not of the data: every seed of a task trains
    on the same pair, `mobody.data.pairs`)."""
    keep_checkpoints: int = 2
    """Checkpoints kept in the run directory."""
    source_eval: bool = False
    """Also evaluate in the source domain at every evaluation (`source_eval_return`,
    `source_eval_score` in metrics.jsonl; the score uses the task's reference returns too)."""
    logger: typing.Literal["none", "tensorboard", "wandb"] = "none"
    """Also log metrics to TensorBoard (tensorboardX) or Weights & Biases."""
    fqe_steps: int = 0
    """Fitted-Q evaluation of the final policy on the target data, this many steps
    (`offline_value` in result.json: a value from data alone, for offline model selection; the
    values at the data's episode starts and over its states in `offline_values`)."""
    fqe_holdout_fraction: float = 0.0
    """Share of the target data's episodes FQE is not fitted on, in [0, 1); its values are then
    read at their states (0: fitted and read on all rows)."""
    model_value_horizon: int = 0
    """At the end, the final policy's discounted return in this many steps of the learned target
    model, from the target data's episode starts and from 1,000 of its states, with the ensemble's
    disagreement (`offline_values.model_start`, `.model`: a second offline selector; algorithms
    with MOBODY's latent model only)."""
    target_rows: int | None = None
    """Train on the first this many target transitions only (the paper's target-data-size
    table; None: all of them). Pretrained models are trained on the same rows."""
    model_mse_transitions: int = 0
    """At the end, collect this many target-domain transitions with the final policy and record
    the dynamics model's MSE along them (`model_mse` in result.json: the paper's Table 3 measure;
    algorithms with MOBODY's latent model only)."""
    model_mse_horizon: int = 5
    """Rollout length of that MSE (the model stepped open-loop with the policy's actions)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.fqe_holdout_fraction >= 1.0:
            raise ConfigError(
                "fqe-holdout-fraction must be below 1 (some episodes fit FQE),"
                f" not {self.fqe_holdout_fraction}"
            )


@dataclasses.dataclass(frozen=True)
class Preset:
    """`mobody train --preset`: how the algorithm config is shrunk, the training settings, the data."""

    smoke: bool
    """Apply the algorithm's `smoke` hook (tiny networks and phases)."""
    train: TrainConfig
    data: str
    """Dataset preset built when the task has none (`mobody data make --preset`)."""

    def algo_config(self, algo, config):
        """The algorithm config a run of this preset trains: with `smoke`, the algorithm's smoke
        config, except that every option given (a field that differs from the default config,
        nested configs field by field) keeps its given value."""
        if not self.smoke:
            return config
        default = algo.Config()
        return given_over(algo.smoke(default), default, config)

    def train_config(self, **given) -> TrainConfig:
        """The preset's training settings with the given ones (TrainConfig's fields, checked by
        its own rules)."""
        return dataclasses.replace(self.train, **given)


def given_over(base, default, given):
    """`base` with each field in which `given` differs from `default` taken from `given`
    (nested dataclass configs compared field by field)."""
    changes = {}
    for field in dataclasses.fields(given):
        if not field.init:
            continue
        value, unchanged, into = (getattr(c, field.name) for c in (given, default, base))
        configs = (value, unchanged, into)
        nested = all(dataclasses.is_dataclass(c) and not isinstance(c, type) for c in configs)
        if nested and type(value) is type(unchanged) is type(into):
            changes[field.name] = given_over(into, unchanged, value)
        elif value != unchanged:
            changes[field.name] = value
    return dataclasses.replace(base, **changes)


PRESETS: dict[str, Preset] = {
    "default": Preset(False, TrainConfig(), "medium"),
    "smoke": Preset(
        True, TrainConfig(steps=200, eval_every=100, eval_episodes=2, final_eval_episodes=2), "smoke"
    ),
}


def to_jsonable(config) -> dict:
    return dataclasses.asdict(config)
