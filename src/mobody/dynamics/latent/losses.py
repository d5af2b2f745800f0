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

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mobody.dynamics.ensemble import member_mean
from mobody.dynamics.latent.model import LatentModel, Params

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
    """Independent standard normals for every field, from one draw (one RNG op compiles fast)."""
    e, dz = model.config.num_members, model.config.latent_dim
    sizes = [dz] * 6 + [model.obs_dim]
    flat = jax.random.normal(key, (e, batch_size, sum(sizes)))
    bounds = [0, *itertools.accumulate(sizes)]
    return Noise(*(flat[..., lo:hi] for lo, hi in itertools.pairwise(bounds)))


def zero_noise(model: LatentModel, batch_size: int) -> Noise:
    """No sampling: z_s = mu everywhere and no reward-loss noise."""
    e, dz = model.config.num_members, model.config.latent_dim
    z = jnp.zeros((e, batch_size, dz))
    return Noise(z, z, z, z, z, z, jnp.zeros((e, batch_size, model.obs_dim)))


def reparameterise(mu: jax.Array, logvar: jax.Array, eps: jax.Array) -> jax.Array:
    return mu + jnp.exp(0.5 * logvar) * eps


def kl_to_standard_normal(mu: jax.Array, logvar: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """-1/2 mean_{rows, latent}(1 + logvar - mu^2 - e^logvar) per member (E,)."""
    return -0.5 * member_mean(1.0 + logvar - mu**2 - jnp.exp(logvar), mask)


def loss_terms(
    model: LatentModel, params: Params, batch: Batch, noise: Noise, domain: str, with_encoder: bool = True
) -> dict[str, jax.Array]:
    """Every per-member term of one domain's batch loss, each (E,).

    - transition: MSE(phi_T(z_s + psi_d(z_s, a)), s'), z_s sampled;
    - recon_s, recon_next: MSE(phi_T(z_x), x) for x = s, s';
    - kl_s, kl_next: KL(q(z|x) || N(0, I)) averaged over rows and latent dims;
    - representation: MSE(z_s + psi_d(z_s, a), stopgrad(z_s')), both z sampled;
    - encoder = w_rec (recon_s + recon_next) + w_kl (kl_s + kl_next) + representation;
    - reward_predicted: MSE(r(s, a, s'_fake), r), with s'_fake = prediction_k + eps * std_members,
      not detached (the authors' DYN:353), so its gradient reaches phi_E, psi_d and phi_T;
    - reward_true: MSE(r(s, a, s'), r); reward = reward_predicted + reward_true (no 1/2 factors).

    Every z is its own reparameterised draw (the authors call phi_E six times per batch). phi_E of
    s and of s' is computed once and the draws share it (mu and logvar are deterministic); every
    other block is called once per term, as the authors do. (Stacking all terms' inputs into one
    call per block was measured 25-30% slower on CPU: the concatenations and slices cost more in
    the backward pass than the larger matmuls save.)
    """
    config, mask = model.config, batch.get("mask")
    obs, act, next_obs = batch["observations"], batch["actions"], batch["next_observations"]
    mu_s, logvar_s = model.encode(params, obs)

    def sample_s(eps):
        return reparameterise(mu_s, logvar_s, eps)

    prediction = model.decode(params, model.next_latent(params, sample_s(noise.transition), act, domain))
    terms = {"transition": member_mean((prediction - next_obs) ** 2, mask)}

    reward_prediction = model.decode(
        params, model.next_latent(params, sample_s(noise.reward_latent), act, domain)
    )
    std = jnp.std(reward_prediction, axis=0, ddof=1, keepdims=True)
    fake_next = reward_prediction + noise.reward_next_obs * std
    terms["reward_predicted"] = member_mean(
        (model.reward(params, obs, act, fake_next) - batch["rewards"]) ** 2, mask
    )
    terms["reward_true"] = member_mean(
        (model.reward(params, obs, act, next_obs) - batch["rewards"]) ** 2, mask
    )
    terms["reward"] = terms["reward_predicted"] + terms["reward_true"]

    if with_encoder:
        mu_n, logvar_n = model.encode(params, next_obs)
        recon_next = model.decode(params, reparameterise(mu_n, logvar_n, noise.recon_next))
        terms["recon_s"] = member_mean((model.decode(params, sample_s(noise.recon_s)) - obs) ** 2, mask)
        terms["recon_next"] = member_mean((recon_next - next_obs) ** 2, mask)
        terms["kl_s"] = kl_to_standard_normal(mu_s, logvar_s, mask)
        terms["kl_next"] = kl_to_standard_normal(mu_n, logvar_n, mask)
        represented = model.next_latent(params, sample_s(noise.rep_s), act, domain)
        target = jax.lax.stop_gradient(reparameterise(mu_n, logvar_n, noise.rep_next))
        terms["representation"] = member_mean((represented - target) ** 2, mask)
        terms["encoder"] = (
            config.reconstruction_weight * (terms["recon_s"] + terms["recon_next"])
            + config.kl_weight * (terms["kl_s"] + terms["kl_next"])
            + terms["representation"]
        )
    return terms


LAYER_DECAY = 5e-5
"""The weight decay every layer of the authors' model stores (MOD:93)."""

DECAY_2025_WEIGHT = 0.01
"""The factor of `0.01 * self.model.get_decay_loss()` in the code published with the paper (D24)."""


def decay_loss(params: Params) -> jax.Array:
    """sum over every kernel of LAYER_DECAY * ||W||^2 / 2, per member (E,): the authors'
    `get_decay_loss` (`weight_decay * 0.5 * (W**2).sum()`, MOD:415; spec D24 omits the 1/2)."""
    kernels = [
        leaf
        for path, leaf in jax.tree_util.tree_leaves_with_path(params)
        if getattr(path[-1], "key", None) == "kernel"
    ]
    return LAYER_DECAY * 0.5 * sum(jnp.sum(k**2, axis=tuple(range(1, k.ndim))) for k in kernels)


def batch_loss(
    model: LatentModel, params: Params, batch: Batch, noise: Noise, domain: str
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The loss of one domain's batch: sum_k [T_k + w_E(d) E_k + w_R(d) R_k], and every term summed.

    Source: T + 1 E + 0.01 R; target: T + 5 E + 1 R. E is `config.encoder_loss`: the full
    encoder loss; none (`cycle_loss=False`, the authors' `--no_vae 1`); the representation term
    alone (A3 as the paper states it); or 0.01 x the decay loss (the 2025 code, D24).
    """
    config = model.config
    form = config.encoder_loss
    terms = loss_terms(
        model, params, batch, noise, domain, with_encoder=form in ("full", "representation_only")
    )
    loss = jnp.sum(terms["transition"]) + config.reward_weight(domain) * jnp.sum(terms["reward"])
    if form != "none":
        encoder = {
            "full": lambda: terms["encoder"],
            "representation_only": lambda: terms["representation"],
            "decay_2025": lambda: DECAY_2025_WEIGHT * decay_loss(params),
        }[form]()
        terms["encoder"] = encoder
        loss = loss + config.encoder_weight(domain) * jnp.sum(encoder)
    metrics = {name: jnp.sum(value) for name, value in terms.items()}
    metrics["loss"] = loss
    return loss, metrics
