"""Soft Actor-Critic with automatic entropy tuning.

Haarnoja et al., "Soft Actor-Critic Algorithms and Applications" (2018). Used online to train
the behaviour policies that build local datasets (`mobody.data.behavior`) and, later, as the
policy learner of MOPO (`mobody.algos.mopo`). Standard form: twin critics (min for the target),
tanh-Gaussian actor, temperature alpha tuned to a target entropy of -|A|, Polyak-averaged target
critics. Two switches for OfflineRL-Kit's variant (MOPO): `max_alpha` clamps the temperature the
losses use (OfflineRL-Kit clamps it to [0, 1]), and `SAC(..., actor_lr=schedule)` anneals the actor
learning rate. No deliberate deviations.
"""

from __future__ import annotations

import dataclasses
import functools

import flax.struct
import jax
import jax.numpy as jnp
import optax

from mobody.checks import Checked
from mobody.nets import CriticEnsemble, TanhGaussianActor, critic_regression_step, sample_tanh_gaussian


@dataclasses.dataclass(frozen=True)
class Config(Checked):
    hidden_dims: tuple[int, ...] = (256, 256)
    """Hidden layer widths of actor and critics."""
    actor_lr: float = 3e-4
    """Actor learning rate (Adam)."""
    critic_lr: float = 3e-4
    """Critic learning rate (Adam)."""
    alpha_lr: float = 3e-4
    """Temperature learning rate (Adam)."""
    discount: float = 0.99
    """Discount factor gamma."""
    tau: float = 0.005
    """Polyak rate of the target critics."""
    init_temperature: float = 1.0
    """Initial entropy temperature alpha."""
    target_entropy: float | None = None
    """Entropy target; None means -action_dim."""
    num_critics: int = 2
    """Critics in the ensemble; the target uses their minimum."""
    max_alpha: float | None = None
    """Clamp the temperature the losses use to at most this (OfflineRL-Kit: 1); None: no clamp."""


class State(flax.struct.PyTreeNode):
    actor_params: dict
    critic_params: dict
    target_critic_params: dict
    log_alpha: jax.Array
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    alpha_opt: optax.OptState
    step: jax.Array


class SAC:
    """Networks and optimizers (static) for one config and env spec; methods are pure in `State`."""

    def __init__(
        self, config: Config, obs_dim: int, act_dim: int, actor_lr: float | optax.Schedule | None = None
    ):
        """`actor_lr` overrides `config.actor_lr` with a constant or a schedule (of the update count)."""
        self.config, self.obs_dim, self.act_dim = config, obs_dim, act_dim
        self.actor = TanhGaussianActor(config.hidden_dims, act_dim)
        self.critic = CriticEnsemble(config.hidden_dims, config.num_critics)
        self.actor_tx = optax.adam(config.actor_lr if actor_lr is None else actor_lr)
        self.critic_tx = optax.adam(config.critic_lr)
        self.alpha_tx = optax.adam(config.alpha_lr)
        self.target_entropy = -float(act_dim) if config.target_entropy is None else config.target_entropy

    def init(self, key: jax.Array) -> State:
        actor_key, critic_key = jax.random.split(key)
        obs, act = jnp.zeros((1, self.obs_dim)), jnp.zeros((1, self.act_dim))
        actor_params = self.actor.init(actor_key, obs)
        critic_params = self.critic.init(critic_key, obs, act)
        log_alpha = jnp.log(jnp.asarray(self.config.init_temperature, jnp.float32))
        return State(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=critic_params,
            log_alpha=log_alpha,
            actor_opt=self.actor_tx.init(actor_params),
            critic_opt=self.critic_tx.init(critic_params),
            alpha_opt=self.alpha_tx.init(log_alpha),
            step=jnp.zeros((), jnp.int32),
        )

    def temperature(self, log_alpha: jax.Array) -> jax.Array:
        """alpha = exp(log_alpha), clamped to `max_alpha` when set (log_alpha itself is not)."""
        alpha = jnp.exp(log_alpha)
        return alpha if self.config.max_alpha is None else jnp.minimum(alpha, self.config.max_alpha)

    def sample_actions(self, actor_params: dict, observations: jax.Array, key: jax.Array):
        mean, log_std = self.actor.apply(actor_params, observations)
        return sample_tanh_gaussian(mean, log_std, key)

    @functools.partial(jax.jit, static_argnums=0)
    def act(self, actor_params: dict, observations: jax.Array, key: jax.Array, deterministic: bool = False):
        """Actions for a batch of observations: sampled, or tanh(mean) when deterministic."""
        mean, log_std = self.actor.apply(actor_params, observations)
        sampled, _ = sample_tanh_gaussian(mean, log_std, key)
        return jnp.where(deterministic, jnp.tanh(mean), sampled)

    def actor_and_temperature_step(
        self, state: State, critic_params, observations: jax.Array, key: jax.Array
    ):
        """One Adam step of the actor on alpha log pi(a|s) - min_i Q_i(s, a), a ~ pi (Q from
        `critic_params`), then of the temperature toward the target entropy.

        Returns ((actor_params, actor_opt, log_alpha, alpha_opt), metrics). SAC runs it after
        its critic step; CQL (OfflineRL-Kit's order) before."""
        alpha = self.temperature(state.log_alpha)

        def actor_loss_fn(params):
            actions, log_prob = self.sample_actions(params, observations, key)
            q = self.critic.apply(critic_params, observations, actions).min(0)
            return (alpha * log_prob - q).mean(), log_prob.mean()

        (actor_loss, log_prob_mean), grads = jax.value_and_grad(actor_loss_fn, has_aux=True)(
            state.actor_params
        )
        updates, actor_opt = self.actor_tx.update(grads, state.actor_opt, state.actor_params)
        actor_params = optax.apply_updates(state.actor_params, updates)

        # temperature: keep the policy's entropy near the target
        entropy_gap = jax.lax.stop_gradient(-log_prob_mean - self.target_entropy)

        def alpha_loss_fn(log_alpha):
            return log_alpha * entropy_gap

        alpha_loss, grad = jax.value_and_grad(alpha_loss_fn)(state.log_alpha)
        updates, alpha_opt = self.alpha_tx.update(grad, state.alpha_opt, state.log_alpha)
        log_alpha = optax.apply_updates(state.log_alpha, updates)
        metrics = {"actor_loss": actor_loss, "alpha_loss": alpha_loss, "entropy": -log_prob_mean}
        return (actor_params, actor_opt, log_alpha, alpha_opt), metrics

    def update(self, state: State, batch: dict, key: jax.Array) -> tuple[State, dict]:
        """One gradient step on critics, actor and temperature. `batch` holds observations,
        actions, rewards, next_observations and terminals (1 = no bootstrap)."""
        config = self.config
        critic_key, actor_key = jax.random.split(key)
        alpha = self.temperature(state.log_alpha)

        # critics: r + gamma (1 - d) (min_i Q'_i(s', a') - alpha log pi(a'|s'))
        next_actions, next_log_prob = self.sample_actions(
            state.actor_params, batch["next_observations"], critic_key
        )
        next_q = self.critic.apply(state.target_critic_params, batch["next_observations"], next_actions).min(
            0
        )
        not_done = 1.0 - batch["terminals"]
        target_q = batch["rewards"] + config.discount * not_done * (next_q - alpha * next_log_prob)
        target_q = jax.lax.stop_gradient(target_q)

        obs, actions = batch["observations"], batch["actions"]
        critic_params, critic_opt, critic_loss, q_mean = critic_regression_step(
            self.critic, self.critic_tx, state.critic_params, state.critic_opt, obs, actions, target_q
        )

        (actor_params, actor_opt, log_alpha, alpha_opt), policy_metrics = self.actor_and_temperature_step(
            state, critic_params, batch["observations"], actor_key
        )

        target_critic_params = optax.incremental_update(critic_params, state.target_critic_params, config.tau)
        new_state = State(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=target_critic_params,
            log_alpha=log_alpha,
            actor_opt=actor_opt,
            critic_opt=critic_opt,
            alpha_opt=alpha_opt,
            step=state.step + 1,
        )
        return new_state, {"critic_loss": critic_loss, "alpha": alpha, "q": q_mean} | policy_metrics


def replay_update_chunk(agent: SAC, batch_size: int, steps: int):
    """jit(state, buffer, size, key): `steps` scanned SAC updates, each on `batch_size` rows drawn
    uniformly from buffer rows [0, size) (online training from a growing replay buffer)."""

    def run(state, buffer, size, key):
        def one(state, key):
            sample_key, update_key = jax.random.split(key)
            rows = jax.random.randint(sample_key, (batch_size,), 0, size)
            batch = {k: v[rows] for k, v in buffer.items()}
            return agent.update(state, batch, update_key)

        state, metrics = jax.lax.scan(one, state, jax.random.split(key, steps))
        return state, jax.tree.map(jnp.mean, metrics)

    return jax.jit(run)
