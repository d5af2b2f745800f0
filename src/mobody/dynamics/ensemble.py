"""Per-member networks shared by both ensembles: Swish MLP blocks, their initialisation, member means.

The members are stacked: every parameter has a leading axis of size E and a block is applied with
`jax.vmap` over it (MOBODY's latent blocks and MOPO's Gaussian network alike).
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

Params = dict[str, Any]
"""Block name -> stacked flax variables (leading member axis)."""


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


def truncated_normal(
    rng: np.random.Generator, shape: tuple[int, ...], std: float, bound: float
) -> np.ndarray:
    """N(0, std^2) restricted to [-bound, bound], by redrawing the values outside."""
    values = rng.normal(0.0, std, size=shape)
    outside = np.abs(values) > bound
    while outside.any():
        values[outside] = rng.normal(0.0, std, size=int(outside.sum()))
        outside = np.abs(values) > bound
    return values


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
        return jnp.asarray(truncated_normal(rng, (e, *leaf.shape), std, 2.0), leaf.dtype)

    params = {}
    for name, (module, in_dim) in blocks.items():
        shapes = jax.eval_shape(module.init, jax.random.PRNGKey(0), jnp.zeros((1, in_dim)))
        params[name] = jax.tree_util.tree_map_with_path(draw, shapes)
    return params


def member_mean(x: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """Mean over every axis but the first (members), counting only rows (axis 1) with mask = 1."""
    axes = tuple(range(1, x.ndim))
    if mask is None:
        return jnp.mean(x, axis=axes)
    weights = jnp.reshape(mask, (1, -1) + (1,) * (x.ndim - 2)).astype(x.dtype)
    per_row = x[0, 0].size if x.ndim > 2 else 1
    return jnp.sum(x * weights, axis=axes) / (jnp.sum(mask) * per_row)


def ensemble_summary(info: Any, holdout: str) -> dict:
    """What a run records of a trained ensemble (a `LatentInfo` or `GaussianInfo`): the elites'
    mean best holdout MSE (`holdout` says over what), each member's, the elites, the epochs and why
    training stopped, its gradient steps and seconds."""
    best = [float(mse) for mse in info.best_holdout_mse]
    return {
        "holdout_mse": float(np.mean([best[member] for member in info.elites])),
        "holdout": holdout,
        "member_holdout_mse": best,
        "elites": [int(member) for member in info.elites],
        "epochs": int(info.epochs),
        "stop_reason": info.stop_reason,
        "grad_steps": int(info.grad_steps),
        "train_seconds": float(info.train_seconds),
    }
