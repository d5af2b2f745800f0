"""Using a trained Gaussian ensemble: the jittable `step` with MOPO's aleatoric penalty."""

from __future__ import annotations

from typing import NamedTuple

import flax.struct
import jax
import jax.numpy as jnp

from mobody.dynamics.gaussian.config import Config, GaussianInfo
from mobody.dynamics.gaussian.model import GaussianModel, Params, Scaler, standardise


class GaussianDynamics(flax.struct.PyTreeNode):
    """A trained model for `step`: parameters, input standardiser and elites, plus the network."""

    params: Params
    scaler: Scaler
    elites: jax.Array
    """(num_elites,) int32 member indices."""
    model: GaussianModel = flax.struct.field(pytree_node=False)


def make_dynamics(params: Params, scaler: Scaler, info: GaussianInfo) -> GaussianDynamics:
    model = GaussianModel(info.config, info.obs_dim, info.act_dim)
    return GaussianDynamics(
        params=jax.tree.map(jnp.asarray, params),
        scaler=jax.tree.map(jnp.asarray, scaler),
        elites=jnp.asarray(info.elites, dtype=jnp.int32),
        model=model,
    )


def untrained_dynamics(config: Config, obs_dim: int, act_dim: int, key: jax.Array) -> GaussianDynamics:
    """A freshly initialised model with an identity standardiser (speed benchmarks, tests)."""
    model = GaussianModel(config, obs_dim, act_dim)
    identity = {"mean": jnp.zeros(model.input_dim), "std": jnp.ones(model.input_dim)}
    elites = jnp.arange(config.num_elites, dtype=jnp.int32)
    return GaussianDynamics(params=model.init(key), scaler=identity, elites=elites, model=model)


class StepDetails(NamedTuple):
    """Everything `step` computes, for tests and diagnostics."""

    mean: jax.Array
    """(E, B, D) every member's mean of [s', r] (absolute next state)."""
    std: jax.Array
    """(E, B, D) every member's std, exp(logvar / 2)."""
    member: jax.Array
    """(B,) the elite each row sampled from."""
    noise: jax.Array
    """(B, D) the standard-normal draw."""
    next_obs: jax.Array
    """(B, obs) the sampled next state."""
    raw_reward: jax.Array
    """(B,) the sampled reward."""
    uncertainty: jax.Array
    """(B,) max_k ||std_k||_2."""
    reward: jax.Array
    """(B,) raw_reward - penalty * uncertainty."""


def aleatoric_uncertainty(std: jax.Array) -> jax.Array:
    """MOPO's penalty u = max over all members of ||sigma_k||_2, (E, B, D) -> (B,)."""
    return jnp.max(jnp.linalg.norm(std, axis=-1), axis=0)


def step_details(
    dynamics: GaussianDynamics, obs: jax.Array, act: jax.Array, key: jax.Array, *, penalty: float
) -> StepDetails:
    """`step` with its intermediate values."""
    inputs = standardise(dynamics.scaler, jnp.concatenate([obs, act], axis=-1))
    mean, logvar = dynamics.model.forward(dynamics.params, inputs)
    mean = jnp.concatenate([mean[..., :-1] + obs, mean[..., -1:]], axis=-1)
    std = jnp.exp(0.5 * logvar)
    member_key, noise_key = jax.random.split(key)
    rows = jnp.arange(obs.shape[0])
    member = dynamics.elites[jax.random.randint(member_key, rows.shape, 0, dynamics.elites.shape[0])]
    noise = jax.random.normal(noise_key, mean.shape[1:], mean.dtype)
    sample = mean[member, rows] + std[member, rows] * noise
    uncertainty = aleatoric_uncertainty(std)
    raw_reward = sample[:, -1]
    reward = raw_reward - penalty * uncertainty
    return StepDetails(mean, std, member, noise, sample[:, :-1], raw_reward, uncertainty, reward)


def step(
    dynamics: GaussianDynamics, obs: jax.Array, act: jax.Array, key: jax.Array, *, penalty: float
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One model step for (B, obs) states and (B, act) actions -> (next_obs, penalised reward, u).

    Jittable; `penalty=0` gives the raw sampled reward.
    """
    details = step_details(dynamics, obs, act, key, penalty=penalty)
    return details.next_obs, details.reward, details.uncertainty


def predict(dynamics: GaussianDynamics, obs, act, key, mode: str) -> jax.Array:
    """Next states (B, obs): `sample`, what `step` returns (an elite's Gaussian sample);
    `elite_mean`, the mean of the elites' predicted means. For `mobody.dynamics.scoring`'s MSEs."""
    if mode == "sample":
        return step(dynamics, obs, act, key, penalty=0.0)[0]
    if mode == "elite_mean":
        inputs = standardise(dynamics.scaler, jnp.concatenate([obs, act], axis=-1))
        mean, _ = dynamics.model.forward(dynamics.params, inputs)
        return obs + jnp.mean(mean[dynamics.elites, :, :-1], axis=0)
    raise ValueError(f"mode must be 'sample' or 'elite_mean', got {mode!r}")
