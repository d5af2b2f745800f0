"""The Gaussian ensemble's training loss: NLL, weight decay and the log-variance bound term."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mobody.dynamics.ensemble import member_mean
from mobody.dynamics.gaussian.model import GaussianModel, Params


def gaussian_nll(
    mean: jax.Array, logvar: jax.Array, targets: jax.Array, mask: jax.Array | None = None
) -> jax.Array:
    """mean((mu - y)^2 exp(-logvar)) + mean(logvar) over rows and dims, per member (E,).

    The Gaussian negative log-likelihood up to 1/2 and a constant, as OfflineRL-Kit trains it.
    """
    return member_mean((mean - targets) ** 2 * jnp.exp(-logvar), mask) + member_mean(logvar, mask)


def weight_decay(model: GaussianModel, params: Params) -> jax.Array:
    """sum_l w_l * 0.5 * sum(W_l^2) over every member's kernels (biases are not decayed)."""
    return sum(
        w * 0.5 * jnp.sum(kernel**2)
        for w, kernel in zip(model.config.weight_decays, model.kernels(params), strict=True)
    )


def logvar_bound_loss(model: GaussianModel, params: Params) -> jax.Array:
    """coef * (sum max_logvar - sum min_logvar): keeps the soft bounds tight."""
    coef = model.config.logvar_bound_coef
    return coef * (jnp.sum(params["max_logvar"]) - jnp.sum(params["min_logvar"]))


def batch_loss(
    model: GaussianModel, params: Params, inputs: jax.Array, targets: jax.Array, mask: jax.Array | None = None
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The training loss of one batch of per-member rows (E, B, ...), and its parts."""
    mean, logvar = model.forward(params, inputs)
    nll = gaussian_nll(mean, logvar, targets, mask)
    decay, bounds = weight_decay(model, params), logvar_bound_loss(model, params)
    loss = jnp.sum(nll) + decay + bounds
    mse = member_mean((mean - targets) ** 2, mask)
    return loss, {"loss": loss, "nll": jnp.sum(nll), "mse": jnp.mean(mse), "decay": decay, "bounds": bounds}
