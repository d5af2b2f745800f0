"""What every offline algorithm file shares: the env spec and batch helpers.

The hooks an algorithm module defines are stated once, in `mobody.algos.protocol.Algorithm`.
Optimiser helpers (`adam_step`, `soft_update`, `critic_regression_step`, `cosine_adam`) live
with the networks in `mobody.nets`, where SAC (`mobody.sac`) uses them too.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

Batch = dict[str, jax.Array]
"""observations, actions, rewards, next_observations, terminals (float 0/1)."""


@dataclasses.dataclass(frozen=True)
class Spec:
    obs_dim: int
    act_dim: int
    total_steps: int
    """Gradient steps of the whole run (cosine schedules span it)."""
    task: str = ""
    """The task (model-based algorithms pick the robot's termination rule from it)."""


def concat(*batches: Batch) -> Batch:
    """The rows of every batch, field by field; a field only some batches have (real rows'
    `next_observation_missing`, which model rows lack) is left out."""
    return {k: jnp.concatenate([b[k] for b in batches]) for k in batches[0] if all(k in b for b in batches)}


def real_draws(config) -> dict:
    """The ODRL batch: `config.source_batch` source rows and `config.target_batch` target rows."""
    return {"source": ("source", config.source_batch), "target": ("target", config.target_batch)}


def init_actor_critic(actor, critic, spec: Spec, key: jax.Array) -> tuple[dict, dict]:
    """Parameters of an actor (obs -> ...) and a critic ensemble ((obs, act) -> Q)."""
    actor_key, critic_key = jax.random.split(key)
    obs, act = jnp.zeros((1, spec.obs_dim)), jnp.zeros((1, spec.act_dim))
    return actor.init(actor_key, obs), critic.init(critic_key, obs, act)
