"""MOBODY's dynamics losses (spec §3) as pure functions of (params, batch, noise).

A batch holds each member's own rows, (E, B, ...): `observations`, `actions`,
`next_observations`, `rewards` (E, B), and optionally `mask` (B,) (1 = real row, 0 = padding of a
short last batch). Each term is a mean over (rows, features) per member, shape (E,); the totals
sum the members, as the authors' `.mean(dim=(1, 2)).sum()`.

The randomness (one reparameterisation draw per phi_E call, and the noise of the reward loss's
sampled next state) comes in as a `Noise` of standard normals, so every loss is deterministic
given its noise and testable against NumPy; `draw_noise` makes one from a key.

Deviation from the authors' code: a short last batch is kept at full size with padding rows
masked out of every mean, so the means over the real rows are the authors'. The reward loss's
ensemble std is row-wise across members, so padding rows only affect masked-out terms.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mobody.dynamics.latent import LatentModel, Params

Batch = dict[str, jax.Array]


class Noise(NamedTuple):
    """Standard-normal draws, one per phi_E call in a batch loss (the authors call it six times)."""

    recon_s: jax.Array
    """(E, B, d_z) for z_s in the reconstruction of s."""
    recon_next: jax.Array
    """(E, B, d_z) for z_s' in the reconstruction of s'."""
    rep_s: jax.Array
    """(E, B, d_z) for z_s in the representation term."""
    rep_next: jax.Array
    """(E, B, d_z) for the (stop-gradient) target z_s' of the representation term."""
    transition: jax.Array
    """(E, B, d_z) for z_s in the transition loss."""
    reward_latent: jax.Array
    """(E, B, d_z) for z_s in the reward loss's predicted next state."""
    reward_next_obs: jax.Array
    """(E, B, obs_dim) scaled by the ensemble std to sample that next state."""


def draw_noise(key: jax.Array, model: LatentModel, batch_size: int) -> Noise:
    e, dz = model.config.num_members, model.config.latent_dim
    keys = jax.random.split(key, len(Noise._fields))
    shapes = [(e, batch_size, dz)] * 6 + [(e, batch_size, model.obs_dim)]
    return Noise(*(jax.random.normal(k, s) for k, s in zip(keys, shapes)))


def zero_noise(model: LatentModel, batch_size: int) -> Noise:
    """No sampling: z_s = mu everywhere and no reward-loss noise."""
    e, dz = model.config.num_members, model.config.latent_dim
    z = jnp.zeros((e, batch_size, dz))
    return Noise(z, z, z, z, z, z, jnp.zeros((e, batch_size, model.obs_dim)))


def member_mean(x: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """Mean over every axis but the first (members), counting only rows (axis 1) with mask = 1."""
    axes = tuple(range(1, x.ndim))
    if mask is None:
        return jnp.mean(x, axis=axes)
    weights = jnp.reshape(mask, (1, -1) + (1,) * (x.ndim - 2)).astype(x.dtype)
    per_row = x[0, 0].size if x.ndim > 2 else 1
    return jnp.sum(x * weights, axis=axes) / (jnp.sum(mask) * per_row)


def reparameterise(mu: jax.Array, logvar: jax.Array, eps: jax.Array) -> jax.Array:
    return mu + jnp.exp(0.5 * logvar) * eps


def kl_to_standard_normal(mu: jax.Array, logvar: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """-1/2 mean_{rows, latent}(1 + logvar - mu^2 - e^logvar) per member (E,)."""
    return -0.5 * member_mean(1.0 + logvar - mu**2 - jnp.exp(logvar), mask)


def transition_loss(model: LatentModel, params: Params, batch: Batch, noise: Noise, domain: str) -> jax.Array:
    """MSE(phi_T(z_s + psi_d(z_s, a)), s') per member, z_s sampled."""
    mu, logvar = model.encode(params, batch["observations"])
    z = reparameterise(mu, logvar, noise.transition)
    prediction = model.decode(params, model.next_latent(params, z, batch["actions"], domain))
    return member_mean((prediction - batch["next_observations"]) ** 2, batch.get("mask"))


def encoder_loss(
    model: LatentModel, params: Params, batch: Batch, noise: Noise, domain: str
) -> dict[str, jax.Array]:
    """The encoder loss E_d and its parts, each (E,).

    total = w_rec (rec(s) + rec(s')) + w_kl (KL(s) + KL(s')) + MSE(z_s + psi_d(z_s, a), sg(z_s')),
    with rec(x) = MSE(phi_T(z_x), x) and every z a fresh reparameterised sample (training mode).
    """
    config, mask = model.config, batch.get("mask")
    obs, next_obs = batch["observations"], batch["next_observations"]
    mu_s, logvar_s = model.encode(params, obs)
    mu_n, logvar_n = model.encode(params, next_obs)
    recon_s = member_mean((model.decode(params, reparameterise(mu_s, logvar_s, noise.recon_s)) - obs) ** 2, mask)
    recon_n = model.decode(params, reparameterise(mu_n, logvar_n, noise.recon_next))
    recon_next = member_mean((recon_n - next_obs) ** 2, mask)
    kl_s = kl_to_standard_normal(mu_s, logvar_s, mask)
    kl_next = kl_to_standard_normal(mu_n, logvar_n, mask)
    z_s = reparameterise(mu_s, logvar_s, noise.rep_s)
    predicted = model.next_latent(params, z_s, batch["actions"], domain)
    target = jax.lax.stop_gradient(reparameterise(mu_n, logvar_n, noise.rep_next))
    representation = member_mean((predicted - target) ** 2, mask)
    total = (
        config.reconstruction_weight * (recon_s + recon_next)
        + config.kl_weight * (kl_s + kl_next)
        + representation
    )
    return {
        "recon_s": recon_s,
        "recon_next": recon_next,
        "kl_s": kl_s,
        "kl_next": kl_next,
        "representation": representation,
        "total": total,
    }


def sampled_next_state(
    model: LatentModel, params: Params, batch: Batch, noise: Noise, domain: str
) -> jax.Array:
    """s'_fake = prediction_k + eps * std_members(prediction), not detached (the authors' DYN:353)."""
    mu, logvar = model.encode(params, batch["observations"])
    z = reparameterise(mu, logvar, noise.reward_latent)
    prediction = model.decode(params, model.next_latent(params, z, batch["actions"], domain))
    std = jnp.std(prediction, axis=0, ddof=1, keepdims=True)
    return prediction + noise.reward_next_obs * std


def reward_loss(
    model: LatentModel, params: Params, batch: Batch, noise: Noise, domain: str
) -> dict[str, jax.Array]:
    """MSE(r(s, a, s'_fake), r) + MSE(r(s, a, s'), r) per member (no 1/2 factors, no domain weight)."""
    mask, obs, act = batch.get("mask"), batch["observations"], batch["actions"]
    fake_next = sampled_next_state(model, params, batch, noise, domain)
    predicted = member_mean((model.reward(params, obs, act, fake_next) - batch["rewards"]) ** 2, mask)
    true = member_mean((model.reward(params, obs, act, batch["next_observations"]) - batch["rewards"]) ** 2, mask)
    return {"predicted": predicted, "true": true, "total": predicted + true}


def batch_loss(
    model: LatentModel, params: Params, batch: Batch, noise: Noise, domain: str
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The loss of one domain's batch: sum_k [T_k + w_E(d) E_k + w_R(d) R_k], and its parts summed.

    Source: T + 1 E + 0.01 R; target: T + 5 E + 1 R. With `cycle_loss=False` the whole E term is
    left out (the authors' `--no_vae 1`).
    """
    config = model.config
    transition = transition_loss(model, params, batch, noise, domain)
    reward = reward_loss(model, params, batch, noise, domain)
    loss = jnp.sum(transition) + config.reward_weight(domain) * jnp.sum(reward["total"])
    metrics = {
        "transition": jnp.sum(transition),
        "reward": jnp.sum(reward["total"]),
        "reward_predicted": jnp.sum(reward["predicted"]),
        "reward_true": jnp.sum(reward["true"]),
    }
    if config.cycle_loss:
        encoder = encoder_loss(model, params, batch, noise, domain)
        loss = loss + config.encoder_weight(domain) * jnp.sum(encoder["total"])
        metrics.update({f"encoder_{k}" if k != "total" else "encoder": jnp.sum(v) for k, v in encoder.items()})
    metrics["loss"] = loss
    return loss, metrics
