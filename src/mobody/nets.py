"""Networks shared by the algorithms: MLPs, critic ensembles (vmapped), actors, and the optimiser
steps every learner uses (Adam step, Polyak update, critic regression)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class MLP(nn.Module):
    hidden_dims: Sequence[int]
    output_dim: int | None = None
    activation: Callable[[jax.Array], jax.Array] = nn.relu

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden_dims:
            x = self.activation(nn.Dense(width)(x))
        if self.output_dim is not None:
            x = nn.Dense(self.output_dim)(x)
        return x


class Critic(nn.Module):
    """Q(s, a) -> (...,)."""

    hidden_dims: Sequence[int]

    @nn.compact
    def __call__(self, observations: jax.Array, actions: jax.Array) -> jax.Array:
        x = jnp.concatenate([observations, actions], axis=-1)
        return MLP(self.hidden_dims, output_dim=1)(x)[..., 0]


class CriticEnsemble(nn.Module):
    """`num` independent critics evaluated in one vmapped call -> (num, ...)."""

    hidden_dims: Sequence[int]
    num: int = 2

    @nn.compact
    def __call__(self, observations: jax.Array, actions: jax.Array) -> jax.Array:
        ensemble = nn.vmap(
            Critic,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num,
        )
        return ensemble(self.hidden_dims)(observations, actions)


class DeterministicActor(nn.Module):
    """a = tanh(MLP(s))."""

    hidden_dims: Sequence[int]
    action_dim: int

    @nn.compact
    def __call__(self, observations: jax.Array) -> jax.Array:
        return jnp.tanh(MLP(self.hidden_dims, output_dim=self.action_dim)(observations))


class TanhGaussianActor(nn.Module):
    """pi(a|s) = tanh(N(mean(s), std(s))): returns (mean, log_std) of the pre-tanh Gaussian."""

    hidden_dims: Sequence[int]
    action_dim: int
    log_std_min: float = LOG_STD_MIN
    log_std_max: float = LOG_STD_MAX

    @nn.compact
    def __call__(self, observations: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = MLP(self.hidden_dims)(observations)
        mean = nn.Dense(self.action_dim)(x)
        log_std = jnp.clip(nn.Dense(self.action_dim)(x), self.log_std_min, self.log_std_max)
        return mean, log_std


def sample_tanh_gaussian(mean: jax.Array, log_std: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """A reparameterised sample a = tanh(u) and its log-probability (summed over action dims)."""
    noise = jax.random.normal(key, mean.shape, mean.dtype)
    pre_tanh = mean + jnp.exp(log_std) * noise
    gaussian_log_prob = -0.5 * (noise**2 + jnp.log(2 * jnp.pi)) - log_std
    # log(1 - tanh(u)^2), in a form that is stable for large |u|
    log_det = 2.0 * (jnp.log(2.0) - pre_tanh - jax.nn.softplus(-2.0 * pre_tanh))
    return jnp.tanh(pre_tanh), jnp.sum(gaussian_log_prob - log_det, axis=-1)


def tanh_gaussian_log_prob(mean: jax.Array, log_std: jax.Array, actions: jax.Array) -> jax.Array:
    """log pi(a|s) of given actions in (-1, 1) under tanh(N(mean, std)) (summed over dims)."""
    actions = jnp.clip(actions, -1.0 + 1e-5, 1.0 - 1e-5)
    pre_tanh = jnp.arctanh(actions)
    z = (pre_tanh - mean) * jnp.exp(-log_std)
    gaussian_log_prob = -0.5 * (z**2 + jnp.log(2 * jnp.pi)) - log_std
    return jnp.sum(gaussian_log_prob - jnp.log1p(-(actions**2)), axis=-1)


# --- optimiser steps ---


def soft_update(params, target_params, tau: float):
    return optax.incremental_update(params, target_params, tau)


def adam_step(tx: optax.GradientTransformation, grads, opt_state, params):
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


def cosine_adam(lr: float, total_steps: int) -> optax.GradientTransformation:
    """Adam with the learning rate annealed to 0 over the run (PyTorch CosineAnnealingLR)."""
    return optax.adam(optax.cosine_decay_schedule(lr, max(total_steps, 1)))


def critic_regression_step(critic, tx, params, opt_state, observations, actions, target_q, weights=None):
    """One Adam step of sum_i MSE(Q_i(s, a), y) for a critic ensemble (y already detached);
    `weights` (rows,), where given, weight each row's squared error: sum_i mean(w (Q_i - y)^2).

    Returns (params, opt_state, loss, mean Q): the critic update shared by every algorithm.
    """
    weights = 1.0 if weights is None else weights

    def loss_fn(p):
        q = critic.apply(p, observations, actions)
        return (weights * (q - target_q) ** 2).mean(1).sum(), q.mean()

    (loss, q_mean), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    params, opt_state = adam_step(tx, grads, opt_state, params)
    return params, opt_state, loss, q_mean
