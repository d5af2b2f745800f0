"""The latent ensemble's settings (`Config`, the paper's variants) and training record (`LatentInfo`)."""

from __future__ import annotations

import dataclasses
from typing import Any

from mobody.checks import Checked, ConfigError

DOMAINS = ("source", "target")
TRAIN_DOMAINS = ("both", "target_only", "combined", "pretrain_finetune")
ENCODER_FORMS = ("full", "none", "representation_only", "decay_2025")


@dataclasses.dataclass(frozen=True)
class Config(Checked):
    """Dynamics-model settings. The defaults are the authors' code (spec §2-§4, §10.1)."""

    num_members: int = 7
    """Ensemble size E."""
    num_elites: int = 5
    """Members with the lowest target-holdout MSE that `step` samples from."""
    latent_dim: int = 16
    """Latent size d_z of z_s and of the action effect."""
    encoder_hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the state encoder phi_E (output 2 d_z: mu and logvar)."""
    action_encoder_hidden: tuple[int, ...] = (32,)
    """Hidden widths of the action encoders psi (output 2 d_z, first d_z used)."""
    transition_hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the transition/decoder phi_T (latent -> next state)."""
    reward_hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the reward model r(s, a, s') (output mean and logvar)."""
    lr: float = 1e-3
    """Adam learning rate (no weight decay: the authors' decay loss is never added)."""
    batch_size: int = 256
    """Rows per member per gradient step."""
    holdout_ratio: float = 0.2
    """Fraction of each domain held out for validation, before the caps below."""
    max_source_holdout: int = 1000
    """Cap on the source holdout size."""
    max_target_holdout: int = 500
    """Cap on the target holdout size (early stopping and elites use it)."""
    max_epochs_since_update: int = 5
    """Stop after this many consecutive epochs in which no member improved."""
    improvement_threshold: float = 0.01
    """A member improves when its holdout MSE drops by more than this fraction of its best."""
    max_epochs: int | None = None
    """Optional cap on epochs per training phase (None: early stopping only, as the authors)."""
    target_passes: int = 3
    """Passes over the target training set per epoch, after the one source pass."""
    max_source_rows: int | None = None
    """Optional cap on source training rows: a random subset of this size, drawn once after the
    holdout split (None: all rows, as the authors). A compute budget, for CPUs on which one epoch
    over 1M rows takes minutes; the policy phase still uses every source row."""
    reconstruction_weight: float = 100.0
    """Weight of the cycle reconstruction MSE of s and s' inside the encoder loss."""
    kl_weight: float = 0.05
    """Weight of the KL of q(z|s) and q(z|s') to N(0, I) inside the encoder loss."""
    source_encoder_weight: float = 1.0
    """Weight of the encoder loss on source batches."""
    target_encoder_weight: float = 5.0
    """Weight of the encoder loss on target batches."""
    source_reward_weight: float = 0.01
    """Weight of the reward loss on source batches."""
    target_reward_weight: float = 1.0
    """Weight of the reward loss on target batches."""
    single_action_encoder: bool = False
    """One action encoder psi for both domains (Table 3 baselines) instead of psi_src and psi_trg."""
    cycle_loss: bool = True
    """False drops the whole encoder loss (reconstruction, KL and representation), as `--no_vae 1`."""
    encoder_form: str | None = None
    """What the encoder loss is (None: `full` if `cycle_loss`, else `none`): `full` reconstruction
    + KL + representation (the authors' HEAD); `representation_only` (ablation A3 as the paper
    states it: the cycle terms dropped, the representation loss kept); `decay_2025` (the code
    published with the paper, spec D24: the encoder loss is replaced by 0.01 x 5e-5 x the sum of
    every kernel's squared norm, so the encoder learns only through the transition and reward)."""
    train_domains: str = "both"
    """both (MOBODY), target_only (A1), combined (union of both) or pretrain_finetune (Table 3)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.num_members < 2:
            raise ConfigError("num_members must be >= 2 (the ensemble std needs two members)")
        if not 1 <= self.num_elites <= self.num_members:
            raise ConfigError(f"num_elites must be in [1, {self.num_members}], got {self.num_elites}")
        if self.train_domains not in TRAIN_DOMAINS:
            raise ConfigError(f"train_domains must be one of {TRAIN_DOMAINS}, got {self.train_domains!r}")
        if self.batch_size < 1 or self.target_passes < 1:
            raise ConfigError("batch_size and target_passes must be >= 1")
        if self.encoder_form is not None and self.encoder_form not in ENCODER_FORMS:
            raise ConfigError(f"encoder_form must be one of {ENCODER_FORMS}, got {self.encoder_form!r}")
        if self.encoder_form not in (None, "none") and not self.cycle_loss:
            raise ConfigError("cycle_loss=False drops the encoder loss; leave encoder_form unset")
        if self.max_source_rows is not None and self.max_source_rows < 1:
            raise ConfigError(f"max_source_rows must be >= 1 or None, got {self.max_source_rows}")

    @property
    def encoder_loss(self) -> str:
        """The encoder loss in effect: full, none, representation_only or decay_2025."""
        if self.encoder_form is not None:
            return self.encoder_form
        return "full" if self.cycle_loss else "none"

    def encoder_weight(self, domain: str) -> float:
        return self.target_encoder_weight if domain == "target" else self.source_encoder_weight

    def reward_weight(self, domain: str) -> float:
        return self.target_reward_weight if domain == "target" else self.source_reward_weight

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> Config:
        """Inverse of `to_dict` (JSON turns tuples into lists)."""
        fields = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items() if k in fields})


VARIANTS = (
    "mobody",
    "no_cycle",
    "no_cycle_paper",
    "encoder_2025",
    "target_only",
    "combined",
    "pretrain_finetune",
)
"""The names `variant_config` knows."""


def variant_config(name: str, base: Config | None = None) -> Config:
    """The paper's dynamics variants as configs.

    `mobody` (the default), `no_cycle` (ablation A3 as the code runs it, `--no_vae 1`: the whole
    encoder loss dropped), `no_cycle_paper` (A3 as the paper states it: reconstruction and KL
    dropped, the representation loss kept), `encoder_2025` (the code published with the paper,
    spec D24: the encoder loss replaced by a tiny weight decay), `target_only` (A1 and Table 3),
    `combined` and `pretrain_finetune` (Table 3). The Table-3 baselines share MOBODY's architecture
    "but use a single action encoder and omit the cycle-transition loss" (paper §5.3).
    """
    base = base or Config()
    if name == "mobody":
        return base
    if name == "no_cycle":
        return dataclasses.replace(base, cycle_loss=False)
    if name == "no_cycle_paper":
        return dataclasses.replace(base, encoder_form="representation_only")
    if name == "encoder_2025":
        return dataclasses.replace(base, encoder_form="decay_2025")
    if name in ("target_only", "combined", "pretrain_finetune"):
        return dataclasses.replace(base, train_domains=name, single_action_encoder=True, cycle_loss=False)
    raise ConfigError(f"unknown dynamics variant {name!r}; choose from {', '.join(VARIANTS)}")


@dataclasses.dataclass(frozen=True)
class LatentInfo:
    """What training produced besides the parameters: elites, validation history, speed."""

    config: Config
    obs_dim: int
    act_dim: int
    seed: int
    elites: tuple[int, ...]
    """Members `step` samples from, best first."""
    best_holdout_mse: tuple[float, ...]
    """Per member: best target-holdout next-state MSE (that of the restored snapshot)."""
    epochs: int
    """Epochs of the final phase (the only phase unless pretrain_finetune)."""
    stop_reason: str
    """early_stop or max_epochs."""
    grad_steps: int
    """Ensemble gradient steps in all (each updates every member)."""
    train_seconds: float
    steps_per_second: float
    """Ensemble gradient steps per second, over the pass calls that did not compile."""
    target_val_history: tuple[tuple[float, ...], ...]
    """Per epoch, per member target-holdout MSE (final phase)."""
    source_val_history: tuple[tuple[float, ...], ...]
    """Per epoch, per member source-holdout MSE (logged only; empty without source data)."""
    source_holdout: tuple[int, ...]
    """Dataset rows of the source holdout."""
    target_holdout: tuple[int, ...]
    """Dataset rows of the target holdout."""
    pretrain_epochs: int = 0
    """Epochs of the source phase of pretrain_finetune."""
    target_rows: int = 0
    """Rows of the target dataset it was trained on (0: a file from before this was recorded)."""
    target_checksum: str = ""
    """`Dataset.checksum` of that target dataset: `mobody dynamics eval` refuses other target data."""

    def trained_target(self, target):
        """The target data the model was trained on, from `target` (a `Dataset`): `target` itself,
        or its first `target_rows` when it was trained on a `--target-rows` cut of it; None if it
        was trained on other data. A file without a checksum (written before it was recorded):
        `target`, when its holdout rows lie inside."""
        if not self.target_checksum:
            inside = not self.target_holdout or max(self.target_holdout) < len(target)
            return target if inside else None
        if self.target_rows > len(target):
            return None
        trained_on = target if self.target_rows == len(target) else target.first(self.target_rows)
        return trained_on if trained_on.checksum() == self.target_checksum else None

    def to_dict(self) -> dict[str, Any]:
        values = dataclasses.asdict(self)
        values["config"] = self.config.to_dict()
        return values

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> LatentInfo:
        values = dict(values)
        values["config"] = Config.from_dict(values["config"])
        for name in ("elites", "best_holdout_mse", "source_holdout", "target_holdout"):
            values[name] = tuple(values[name])
        for name in ("target_val_history", "source_val_history"):
            values[name] = tuple(tuple(row) for row in values[name])
        return cls(**values)
