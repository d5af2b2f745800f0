"""What every offline algorithm file shares: the env spec, batch helpers, small pure utilities.

An algorithm module (td3bc, iql, dara, ...) defines `Config` (frozen dataclass), `State`
(a flax PyTreeNode), `draws(config)`, `init(config, spec, key)`, `update(config, state, batch,
key)` and `act(config, state, observations)`. The trainer owns sampling, scanning,
evaluation, logging and checkpoints; `draws` tells it which buffers to sample per step:
`{"source": ("source", 128), "target": ("target", 128)}` gives `batch["source"]` with 128 rows
of the source buffer and `batch["target"]` with 128 of the target buffer.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax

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
    return {k: jnp.concatenate([b[k] for b in batches]) for k in batches[0]}


def soft_update(params, target_params, tau: float):
    return optax.incremental_update(params, target_params, tau)


def adam_step(tx: optax.GradientTransformation, grads, opt_state, params):
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


def cosine_adam(lr: float, total_steps: int) -> optax.GradientTransformation:
    """Adam with the learning rate annealed to 0 over the run (PyTorch CosineAnnealingLR)."""
    return optax.adam(optax.cosine_decay_schedule(lr, max(total_steps, 1)))


def critic_regression_step(critic, tx, params, opt_state, observations, actions, target_q):
    """One Adam step of sum_i MSE(Q_i(s, a), y) for a critic ensemble (y already detached).

    Returns (params, opt_state, loss, mean Q): the critic update shared by every algorithm.
    """

    def loss_fn(p):
        q = critic.apply(p, observations, actions)
        return ((q - target_q) ** 2).mean(1).sum(), q.mean()

    (loss, q_mean), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    params, opt_state = adam_step(tx, grads, opt_state, params)
    return params, opt_state, loss, q_mean


def real_draws(config) -> dict:
    """The ODRL batch: `config.source_batch` source rows and `config.target_batch` target rows."""
    return {"source": ("source", config.source_batch), "target": ("target", config.target_batch)}


def init_actor_critic(actor, critic, spec: Spec, key: jax.Array) -> tuple[dict, dict]:
    """Parameters of an actor (obs -> ...) and a critic ensemble ((obs, act) -> Q)."""
    actor_key, critic_key = jax.random.split(key)
    obs, act = jnp.zeros((1, spec.obs_dim)), jnp.zeros((1, spec.act_dim))
    return actor.init(actor_key, obs), critic.init(critic_key, obs, act)
