"""MOPO's Gaussian ensemble network: soft-clamped log-variance, input standardiser."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mobody.dynamics.ensemble import MemberMLP, init_member_blocks
from mobody.dynamics.gaussian.config import Config

Params = dict[str, Any]
"""members (stacked flax variables, leading member axis), max_logvar, min_logvar (each (D,))."""
Scaler = dict[str, jax.Array]
"""mean and std (each (obs_dim + act_dim,)) of the training inputs [s, a]."""


def soft_clamp(x: jax.Array, low: jax.Array, high: jax.Array) -> jax.Array:
    """Clamp into (low, high) with nonzero gradients everywhere (OfflineRL-Kit's soft_clamp)."""
    x = high - jax.nn.softplus(high - x)
    return low + jax.nn.softplus(x - low)


@dataclasses.dataclass(frozen=True)
class GaussianModel:
    """The network of a config at given dims; hashable, so it can be a static jit argument."""

    config: Config
    obs_dim: int
    act_dim: int

    @property
    def input_dim(self) -> int:
        return self.obs_dim + self.act_dim

    @property
    def output_dim(self) -> int:
        """[s' - s, r]."""
        return self.obs_dim + 1

    def member(self) -> MemberMLP:
        return MemberMLP(self.config.hidden_dims, 2 * self.output_dim)

    def init(self, key: jax.Array) -> Params:
        """Member kernels N(0, (1 / (2 sqrt(in)))^2) truncated at +-2, zero biases; the bounds at
        their initial values. Drawn on the host, deterministic in the key."""
        members = init_member_blocks(
            {"members": (self.member(), self.input_dim)}, self.config.num_members, key
        )["members"]
        d = self.output_dim
        return {
            "members": members,
            "max_logvar": jnp.full((d,), self.config.init_max_logvar, jnp.float32),
            "min_logvar": jnp.full((d,), self.config.init_min_logvar, jnp.float32),
        }

    def forward(self, params: Params, inputs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(mean, logvar), each (E, B, D), of standardised inputs: (B, in) go to every member,
        (E, B, in) give each member its own rows."""
        in_axes = (0, 0 if inputs.ndim == 3 else None)
        out = jax.vmap(self.member().apply, in_axes=in_axes)(params["members"], inputs)
        d = self.output_dim
        logvar = soft_clamp(out[..., d:], params["min_logvar"], params["max_logvar"])
        return out[..., :d], logvar

    def kernels(self, params: Params) -> list[jax.Array]:
        """Each layer's stacked kernel (E, in, out), input layer first."""
        layers = params["members"]["params"]
        return [layers[f"Dense_{i}"]["kernel"] for i in range(len(self.config.hidden_dims) + 1)]


def standardise(scaler: Scaler, inputs: jax.Array) -> jax.Array:
    return (inputs - scaler["mean"]) / scaler["std"]


def fit_scaler(inputs: np.ndarray) -> Scaler:
    """Mean and std per input dim (std < 1e-12 -> 1), as OfflineRL-Kit's StandardScaler."""
    mean = inputs.mean(axis=0, dtype=np.float64)
    std = inputs.std(axis=0, dtype=np.float64)
    std[std < 1e-12] = 1.0
    return {"mean": jnp.asarray(mean, jnp.float32), "std": jnp.asarray(std, jnp.float32)}
