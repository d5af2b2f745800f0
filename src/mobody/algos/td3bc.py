"""TD3+BC (Fujimoto & Gu, "A Minimalist Approach to Offline RL", 2021) on source + target data.

Follows the ODRL offline-offline form the MOBODY paper's numbers come from (spec
`baselines.md` §3): deterministic tanh actor, twin critics with Polyak targets, **no target
actor, no target-policy noise, actor updated every step**, lambda = alpha / mean|min Q(s, pi(s))|,
BC weight `bc_weight` (ODRL 1; MOBODY's CLI exposes it, the paper tunes {0.05, 0.1, 1}).
`canonical_td3=True` gives CORL's TD3+BC machinery instead: a target actor, policy noise 0.2
clipped at 0.5, actor and targets updated every 2nd step, lambda from Q1.
Batches: 128 source + 128 target rows, concatenated. States are not normalized (as ODRL).
"""

from __future__ import annotations

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp
import optax

from mobody.algos.base import Batch, Spec, concat, init_actor_critic, real_draws
from mobody.checks import Checked
from mobody.nets import CriticEnsemble, DeterministicActor, adam_step, critic_regression_step, soft_update

NAME = "td3bc"


@dataclasses.dataclass(frozen=True)
class Config(Checked):
    hidden_dims: tuple[int, ...] = (256, 256)
    """Hidden layer widths of actor and critics."""
    actor_lr: float = 3e-4
    """Actor learning rate (Adam)."""
    critic_lr: float = 3e-4
    """Critic learning rate (Adam)."""
    discount: float = 0.99
    """Discount factor gamma."""
    tau: float = 0.005
    """Polyak rate of the target networks."""
    alpha: float = 2.5
    """nu in lambda = nu / mean|Q(s, pi(s))|."""
    bc_weight: float = 1.0
    """Weight of the behaviour-cloning MSE (ODRL 1; the paper's grid is 0.05, 0.1, 1)."""
    canonical_td3: bool = False
    """CORL machinery: target actor, target-policy noise, delayed actor updates."""
    policy_noise: float = 0.2
    """Target-policy smoothing noise (canonical_td3 only)."""
    noise_clip: float = 0.5
    """Clip of the smoothing noise (canonical_td3 only)."""
    policy_delay: int = 2
    """Critic steps per actor step (canonical_td3 only)."""
    source_batch: int = 128
    """Source rows per step."""
    target_batch: int = 128
    """Target rows per step."""


class State(flax.struct.PyTreeNode):
    actor_params: dict
    target_actor_params: dict
    critic_params: dict
    target_critic_params: dict
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    step: jax.Array


def _nets(config: Config, spec: Spec):
    actor = DeterministicActor(config.hidden_dims, spec.act_dim)
    return (
        actor,
        CriticEnsemble(config.hidden_dims, 2),
        optax.adam(config.actor_lr),
        optax.adam(config.critic_lr),
    )


def draws(config: Config) -> dict:
    return real_draws(config)


def init(config: Config, spec: Spec, key: jax.Array) -> State:
    actor, critic, actor_tx, critic_tx = _nets(config, spec)
    actor_params, critic_params = init_actor_critic(actor, critic, spec, key)
    return State(
        actor_params=actor_params,
        target_actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=critic_params,
        actor_opt=actor_tx.init(actor_params),
        critic_opt=critic_tx.init(critic_params),
        step=jnp.zeros((), jnp.int32),
    )


def td_target(config: Config, spec: Spec, state: State, batch: Batch, key: jax.Array) -> jax.Array:
    """y = r + gamma (1 - d) min_i Q'_i(s', pi(s')) (pi' and smoothing noise when canonical)."""
    actor, critic, _, _ = _nets(config, spec)
    if config.canonical_td3:
        next_actions = actor.apply(state.target_actor_params, batch["next_observations"])
        noise = jnp.clip(
            config.policy_noise * jax.random.normal(key, next_actions.shape),
            -config.noise_clip,
            config.noise_clip,
        )
        next_actions = jnp.clip(next_actions + noise, -1.0, 1.0)
    else:
        next_actions = actor.apply(state.actor_params, batch["next_observations"])
    next_q = critic.apply(state.target_critic_params, batch["next_observations"], next_actions).min(0)
    return batch["rewards"] + config.discount * (1.0 - batch["terminals"]) * next_q


def update(config: Config, spec: Spec, state: State, batch: dict, key: jax.Array) -> tuple[State, dict]:
    actor, critic, actor_tx, critic_tx = _nets(config, spec)
    batch = concat(batch["source"], batch["target"])
    target_q = jax.lax.stop_gradient(td_target(config, spec, state, batch, key))

    critic_params, critic_opt, critic_loss, q_mean = critic_regression_step(
        critic,
        critic_tx,
        state.critic_params,
        state.critic_opt,
        batch["observations"],
        batch["actions"],
        target_q,
    )

    def actor_loss_fn(params):
        pi = actor.apply(params, batch["observations"])
        qs = critic.apply(critic_params, batch["observations"], pi)
        q = qs[0] if config.canonical_td3 else qs.min(0)
        lam = config.alpha / jax.lax.stop_gradient(jnp.abs(q).mean())
        bc = ((pi - batch["actions"]) ** 2).mean()
        return -lam * q.mean() + config.bc_weight * bc, bc

    (actor_loss, bc_loss), grads = jax.value_and_grad(actor_loss_fn, has_aux=True)(state.actor_params)
    actor_params, actor_opt = adam_step(actor_tx, grads, state.actor_opt, state.actor_params)

    # canonical TD3: actor and targets move every `policy_delay` steps (a mask, not a branch)
    if config.canonical_td3:
        move = (state.step % config.policy_delay) == 0
        actor_params, actor_opt = jax.tree.map(
            lambda new, old: jnp.where(move, new, old),
            (actor_params, actor_opt),
            (state.actor_params, state.actor_opt),
        )
        tau = jnp.where(move, config.tau, 0.0)
    else:
        tau = config.tau
    new_state = State(
        actor_params=actor_params,
        target_actor_params=soft_update(actor_params, state.target_actor_params, tau),
        critic_params=critic_params,
        target_critic_params=soft_update(critic_params, state.target_critic_params, tau),
        actor_opt=actor_opt,
        critic_opt=critic_opt,
        step=state.step + 1,
    )
    return new_state, {"critic_loss": critic_loss, "actor_loss": actor_loss, "bc_loss": bc_loss, "q": q_mean}


def act(config: Config, spec: Spec, state: State, observations: jax.Array) -> jax.Array:
    actor, _, _, _ = _nets(config, spec)
    return actor.apply(state.actor_params, observations)
