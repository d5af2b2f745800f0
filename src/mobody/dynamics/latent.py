"""MOBODY's latent ensemble dynamics model (spec `mobody.md` §2): blocks, config, ensemble apply.

Per member k of E (default 7), all blocks Swish MLPs:

- state encoder phi_E: s -> (mu, logvar) of a d_z = 16 latent, z_s = mu + exp(logvar/2) eps in
  training, z_s = mu at inference;
- action encoders psi_src, psi_trg: (z_s, a) -> 2 d_z, of which the first d_z are used; the next
  latent is z_s + psi_d(z_s, a);
- transition/decoder phi_T: z -> s' (absolute next state). phi_T(phi_E(s)) is the "cycle"
  reconstruction of s;
- reward r(s, a, s'): -> (mean, logvar); only the mean is used.

The members are stacked: every parameter has a leading axis of size E and the blocks are applied
with `jax.vmap` over it. A 2-D input (B, d) goes to every member, a 3-D input (E, B, d) gives each
member its own rows (the authors' EnsembleLinear convention).

Deliberate deviations from the authors' code (MOD, DYN):

- no StandardScaler: the authors' scaler is forced to identity, so none is kept (same results);
- the unused action decoders, logvar bounds, weight-decay bookkeeping and the `saved_*`
  snapshot parameters are not built (no effect on results);
- the reward head's logvar is returned raw (the authors soft-clamp it, but never use it).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

Params = dict[str, Any]
"""Block name -> stacked flax variables (leading member axis)."""

DOMAINS = ("source", "target")
TRAIN_DOMAINS = ("both", "target_only", "combined", "pretrain_finetune")


@dataclasses.dataclass(frozen=True)
class Config:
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
    train_domains: str = "both"
    """both (MOBODY), target_only (A1), combined (union of both) or pretrain_finetune (Table 3)."""

    def __post_init__(self) -> None:
        if self.num_members < 2:
            raise ValueError("num_members must be >= 2 (the ensemble std needs two members)")
        if not 1 <= self.num_elites <= self.num_members:
            raise ValueError(f"num_elites must be in [1, {self.num_members}], got {self.num_elites}")
        if self.train_domains not in TRAIN_DOMAINS:
            raise ValueError(f"train_domains must be one of {TRAIN_DOMAINS}, got {self.train_domains!r}")
        if self.batch_size < 1 or self.target_passes < 1:
            raise ValueError("batch_size and target_passes must be >= 1")
        if self.max_source_rows is not None and self.max_source_rows < 1:
            raise ValueError(f"max_source_rows must be >= 1 or None, got {self.max_source_rows}")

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


def variant_config(name: str, base: Config | None = None) -> Config:
    """The paper's dynamics variants as configs.

    `mobody` (the default), `no_cycle` (ablation A3, `--no_vae 1`), `target_only` (A1 and Table 3),
    `combined` and `pretrain_finetune` (Table 3). The Table-3 baselines share MOBODY's architecture
    "but use a single action encoder and omit the cycle-transition loss" (paper §5.3).
    """
    base = base or Config()
    if name == "mobody":
        return base
    if name == "no_cycle":
        return dataclasses.replace(base, cycle_loss=False)
    if name in ("target_only", "combined", "pretrain_finetune"):
        return dataclasses.replace(base, train_domains=name, single_action_encoder=True, cycle_loss=False)
    raise ValueError(f"unknown variant {name!r}")


def swish(x: jax.Array) -> jax.Array:
    return x * jax.nn.sigmoid(x)


def ensemble_kernel_init(key: jax.Array, shape: tuple[int, ...], dtype: Any = jnp.float32) -> jax.Array:
    """N(0, s^2) with s = 1 / (2 sqrt(in_dim)), truncated at +-2 (PyTorch trunc_normal_ bounds)."""
    std = 1.0 / (2.0 * math.sqrt(shape[0]))
    return std * jax.random.truncated_normal(key, -2.0 / std, 2.0 / std, shape, dtype)


class MemberMLP(nn.Module):
    """One member's block: Dense layers with Swish between them, zero biases."""

    hidden_dims: tuple[int, ...]
    output_dim: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        dense = dict(kernel_init=ensemble_kernel_init, bias_init=nn.initializers.zeros)
        for width in self.hidden_dims:
            x = swish(nn.Dense(width, **dense)(x))
        return nn.Dense(self.output_dim, **dense)(x)


@dataclasses.dataclass(frozen=True)
class LatentModel:
    """The blocks of a config at given dims; hashable, so it can be a static jit argument."""

    config: Config
    obs_dim: int
    act_dim: int

    def blocks(self) -> dict[str, tuple[MemberMLP, int]]:
        """Block name -> (module, input dim)."""
        c, dz = self.config, self.config.latent_dim
        action = (MemberMLP(c.action_encoder_hidden, 2 * dz), dz + self.act_dim)
        blocks = {"encoder": (MemberMLP(c.encoder_hidden, 2 * dz), self.obs_dim)}
        if c.single_action_encoder:
            blocks["action"] = action
        else:
            blocks["action_source"] = action
            blocks["action_target"] = action
        blocks["transition"] = (MemberMLP(c.transition_hidden, self.obs_dim), dz)
        blocks["reward"] = (MemberMLP(c.reward_hidden, 2), 2 * self.obs_dim + self.act_dim)
        return blocks

    def action_block(self, domain: str) -> str:
        """Parameter key of the action encoder a domain uses."""
        if domain not in DOMAINS:
            raise ValueError(f"domain must be one of {DOMAINS}, got {domain!r}")
        return "action" if self.config.single_action_encoder else f"action_{domain}"

    def init(self, key: jax.Array) -> Params:
        """Independent initialisation of every block of every member.

        Drawn on the host from a concrete key (not traceable inside jit); deterministic in the key.
        """
        return _init(self, key)

    def apply_block(self, params: Params, name: str, x: jax.Array) -> jax.Array:
        """Block `name` of every member: (B, d) is broadcast, (E, B, d) is per member -> (E, B, out)."""
        module = self.blocks()[name][0]
        return jax.vmap(module.apply, in_axes=(0, 0 if x.ndim == 3 else None))(params[name], x)

    def _members(self, x: jax.Array) -> jax.Array:
        e = self.config.num_members
        return x if x.ndim == 3 else jnp.broadcast_to(x, (e, *x.shape))

    def encode(self, params: Params, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """phi_E: (mu, logvar), each (E, B, d_z). logvar is not clamped (as the authors)."""
        out = self.apply_block(params, "encoder", obs)
        return out[..., : self.config.latent_dim], out[..., self.config.latent_dim :]

    def action_effect(self, params: Params, z: jax.Array, act: jax.Array, domain: str) -> jax.Array:
        """psi_d(z, a): the first d_z outputs (the authors discard the "logvar" half)."""
        x = jnp.concatenate([self._members(z), self._members(act)], axis=-1)
        return self.apply_block(params, self.action_block(domain), x)[..., : self.config.latent_dim]

    def decode(self, params: Params, z: jax.Array) -> jax.Array:
        """phi_T: latent -> absolute state, (E, B, obs_dim)."""
        return self.apply_block(params, "transition", z)

    def next_latent(self, params: Params, z: jax.Array, act: jax.Array, domain: str) -> jax.Array:
        return z + self.action_effect(params, z, act, domain)

    def reward(self, params: Params, obs: jax.Array, act: jax.Array, next_obs: jax.Array) -> jax.Array:
        """Every member's reward mean r(s, a, s') -> (E, B)."""
        if obs.ndim == act.ndim == next_obs.ndim == 2:
            x = jnp.concatenate([obs, act, next_obs], axis=-1)
        else:
            x = jnp.concatenate([self._members(obs), self._members(act), self._members(next_obs)], axis=-1)
        return self.apply_block(params, "reward", x)[..., 0]

    def predict(self, params: Params, obs: jax.Array, act: jax.Array, domain: str = "target") -> jax.Array:
        """Inference-mode next state of every member (z_s = mu): (E, B, obs_dim)."""
        mu, _ = self.encode(params, obs)
        return self.decode(params, self.next_latent(params, mu, act, domain))


def _truncated_normal(
    rng: np.random.Generator, shape: tuple[int, ...], std: float, bound: float
) -> np.ndarray:
    """N(0, std^2) restricted to [-bound, bound], by redrawing the values outside."""
    values = rng.normal(0.0, std, size=shape)
    outside = np.abs(values) > bound
    while outside.any():
        values[outside] = rng.normal(0.0, std, size=int(outside.sum()))
        outside = np.abs(values) > bound
    return values


def _init(model: LatentModel, key: jax.Array) -> Params:
    return init_member_blocks(model.blocks(), model.config.num_members, key)


def init_member_blocks(blocks: dict[str, tuple[nn.Module, int]], members: int, key: jax.Array) -> Params:
    """Stacked parameters of `members` copies of each block (name -> (module, input dim)).

    Drawn on the host (compiling dozens of truncated normals is slow on CPU). Kernels: N(0, s^2),
    s = 1 / (2 sqrt(in_dim)), truncated at +-2 (PyTorch `trunc_normal_` with its default absolute
    bounds, as the EnsembleLinear of the authors' code and of OfflineRL-Kit); biases 0.
    """
    raw = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    rng = np.random.default_rng(np.asarray(raw, dtype=np.uint32).ravel().tolist())
    e = members

    def draw(path, leaf):
        if getattr(path[-1], "key", None) == "bias":
            return jnp.zeros((e, *leaf.shape), leaf.dtype)
        std = 1.0 / (2.0 * math.sqrt(leaf.shape[0]))
        return jnp.asarray(_truncated_normal(rng, (e, *leaf.shape), std, 2.0), leaf.dtype)

    params = {}
    for name, (module, in_dim) in blocks.items():
        shapes = jax.eval_shape(module.init, jax.random.PRNGKey(0), jnp.zeros((1, in_dim)))
        params[name] = jax.tree_util.tree_map_with_path(draw, shapes)
    return params
