"""CQL (Kumar et al., "Conservative Q-Learning for Offline RL", NeurIPS 2020) on source + target data.

OfflineRL-Kit's CQL (spec `baselines.md` §8, the critics REAG's return transport uses), on the
ODRL batch of 128 source + 128 target rows:

- a SAC actor (tanh Gaussian) with automatic entropy tuning (target -|A|, alpha lr 1e-4), actor lr
  1e-4, twin critics 3 x 256 with lr 3e-4, Polyak targets (tau 0.005);
- per step, in OfflineRL-Kit's order: the actor step, the temperature step, then the critics on
  the **deterministic backup** y = r + gamma (1 - d) min_i Q'_i(s', a'), a' ~ pi(s') (no entropy
  term), plus the conservative term of each critic

      cql_weight * [ temperature * mean_rows logsumexp_j(Q(s, a_j) / temperature) - mean Q(s, a_data) ]

  over 3 x 10 sampled actions a_j per state: uniform in [-1, 1]^|A| (minus their log density
  |A| log 0.5), the current policy's at s and the policy's at s' (both minus their detached
  log-probabilities, both valued at s). All 30 are evaluated in one batched critic call. The
  logsumexp runs over all 30 per state (`logsumexp="over_samples"`: standard CQL, as CORL and
  ODRL do). OfflineRL-Kit's code discards the result of its `reshape`, so its logsumexp runs over
  the 3 kinds for each (state, repeat) and then averages: `logsumexp="over_kinds"` (the same
  Q-values, another gradient). REAG's critics and MOBODY's A2 inherit the choice.
- no Lagrange version, no max-Q backup (OfflineRL-Kit's defaults).

`domain` trains on one dataset only (REAG's separate source and target critics). Evaluation is
the deterministic policy tanh(mean).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import jax
import jax.numpy as jnp

from mobody import sac
from mobody.algos.base import Spec, concat, real_draws
from mobody.checks import Checked
from mobody.nets import adam_step, soft_update

NAME = "cql"

State = sac.State
"""The SAC state: actor, twin critics and their targets, log alpha, optimiser states, step."""


@dataclasses.dataclass(frozen=True)
class Config(Checked):
    sac: sac.Config = sac.Config(hidden_dims=(256, 256, 256), actor_lr=1e-4, critic_lr=3e-4, alpha_lr=1e-4)
    """Actor, critics and temperature (OfflineRL-Kit: 3 x 256, actor lr 1e-4, critic lr 3e-4,
    alpha lr 1e-4, initial alpha 1)."""
    cql_weight: float = 5.0
    """Weight of the conservative term (OfflineRL-Kit's `cql_weight`)."""
    temperature: float = 1.0
    """Temperature of the logsumexp over sampled actions."""
    logsumexp: Literal["over_samples", "over_kinds"] = "over_samples"
    """over_samples: over all 3 x num_repeat_actions sampled actions of a state (standard CQL);
    over_kinds: over the 3 kinds (random, pi(s), pi(s')) of each repeat, then the mean over the
    repeats (what OfflineRL-Kit's code computes)."""
    num_repeat_actions: int = 10
    """Sampled actions per kind (random, pi(s), pi(s')) and state."""
    deterministic_backup: bool = True
    """The TD target without the entropy term (OfflineRL-Kit's default); False adds -alpha log pi."""
    domain: Literal["both", "source", "target"] = "both"
    """Rows per step from both datasets (source_batch + target_batch), or all of them from one."""
    source_batch: int = 128
    """Source rows per step (domain both)."""
    target_batch: int = 128
    """Target rows per step (domain both)."""


def _agent(config: Config, spec: Spec) -> sac.SAC:
    return sac.SAC(config.sac, spec.obs_dim, spec.act_dim)


def draws(config: Config) -> dict:
    if config.domain == "both":
        return real_draws(config)
    return {config.domain: (config.domain, config.source_batch + config.target_batch)}


def init(config: Config, spec: Spec, key: jax.Array) -> State:
    return _agent(config, spec).init(key)


def conservative_term(
    q_data: jax.Array,
    q_sampled: jax.Array,
    log_density: jax.Array,
    weight: float,
    temperature: float,
    kinds: int | None = None,
) -> jax.Array:
    """weight * [temperature * mean logsumexp((Q_j - log mu_j) / temperature) - mean Q_data] per
    critic: `q_data` (C, B), `q_sampled` and `log_density` (C or 1, B, J) -> (C,). The logsumexp
    runs over all J samples of a row, or, with `kinds` K (the J samples laid out as K kinds of
    J / K repeats each), over the K kinds of each repeat, the mean then over rows and repeats."""
    values = (q_sampled - log_density) / temperature
    if kinds is not None:
        values = values.reshape(*values.shape[:-1], kinds, values.shape[-1] // kinds)
        soft_max = temperature * jax.scipy.special.logsumexp(values, axis=-2).mean((-2, -1))
    else:
        soft_max = temperature * jax.scipy.special.logsumexp(values, axis=-1).mean(-1)
    return weight * (soft_max - q_data.mean(-1))


KINDS = 3
"""Kinds of sampled actions: uniform, pi(s), pi(s')."""


def sampled_actions(agent: sac.SAC, actor_params, obs, next_obs, key, repeats: int):
    """(actions (B, 3R, A), log densities (B, 3R)): R uniform, R from pi(s), R from pi(s')."""
    rows, act_dim = obs.shape[0], agent.act_dim
    uniform_key, pi_key, next_key = jax.random.split(key, 3)
    uniform = jax.random.uniform(uniform_key, (rows, repeats, act_dim), minval=-1.0, maxval=1.0)
    repeated = jnp.repeat(obs[:, None], repeats, axis=1)
    repeated_next = jnp.repeat(next_obs[:, None], repeats, axis=1)
    pi_actions, pi_log = agent.sample_actions(actor_params, repeated, pi_key)
    next_actions, next_log = agent.sample_actions(actor_params, repeated_next, next_key)
    actions = jnp.concatenate([uniform, pi_actions, next_actions], axis=1)
    uniform_log = jnp.full((rows, repeats), act_dim * math.log(0.5))
    log_density = jnp.concatenate([uniform_log, pi_log, next_log], axis=1)
    return actions, jax.lax.stop_gradient(log_density)


def update(config: Config, spec: Spec, state: State, batch: dict, key: jax.Array) -> tuple[State, dict]:
    return learn(config, spec, state, concat(*(batch[name] for name in draws(config))), key)


def learn(config: Config, spec: Spec, state: State, batch: dict, key: jax.Array) -> tuple[State, dict]:
    """One CQL step on a batch of rows (observations, actions, rewards, next_observations,
    terminals): `update` on the drawn rows, and MOBODY's A2 on its real + model rows."""
    agent = _agent(config, spec)
    obs, actions = batch["observations"], batch["actions"]
    actor_key, target_key, sample_key = jax.random.split(key, 3)
    # 1-2. actor, then temperature, on the current critics (OfflineRL-Kit's order: the critics
    # then use the new actor and alpha)
    (actor_params, actor_opt, log_alpha, alpha_opt), policy_metrics = agent.actor_and_temperature_step(
        state, state.critic_params, obs, actor_key
    )
    alpha = agent.temperature(log_alpha)

    # 3. critics: TD target (deterministic backup) with the updated actor
    next_actions, next_log_prob = agent.sample_actions(actor_params, batch["next_observations"], target_key)
    next_q = agent.critic.apply(state.target_critic_params, batch["next_observations"], next_actions).min(0)
    if not config.deterministic_backup:
        next_q = next_q - alpha * next_log_prob
    target_q = jax.lax.stop_gradient(
        batch["rewards"] + config.sac.discount * (1.0 - batch["terminals"]) * next_q
    )
    sampled, log_density = sampled_actions(
        agent, actor_params, obs, batch["next_observations"], sample_key, config.num_repeat_actions
    )
    rows, count = sampled.shape[:2]
    sampled_obs = jnp.repeat(obs[:, None], count, axis=1).reshape(rows * count, -1)

    def critic_loss_fn(params):
        q_data = agent.critic.apply(params, obs, actions)  # (C, B)
        q_sampled = agent.critic.apply(params, sampled_obs, sampled.reshape(rows * count, -1))
        q_sampled = q_sampled.reshape(q_data.shape[0], rows, count)
        bellman = ((q_data - target_q) ** 2).mean(-1)
        kinds = KINDS if config.logsumexp == "over_kinds" else None
        conservative = conservative_term(
            q_data, q_sampled, log_density[None], config.cql_weight, config.temperature, kinds
        )
        return (bellman + conservative).sum(), (bellman.sum(), conservative.mean(), q_data.mean())

    (critic_loss, (bellman, conservative, q_mean)), grads = jax.value_and_grad(critic_loss_fn, has_aux=True)(
        state.critic_params
    )
    critic_params, critic_opt = adam_step(agent.critic_tx, grads, state.critic_opt, state.critic_params)
    new_state = State(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=soft_update(critic_params, state.target_critic_params, config.sac.tau),
        log_alpha=log_alpha,
        actor_opt=actor_opt,
        critic_opt=critic_opt,
        alpha_opt=alpha_opt,
        step=state.step + 1,
    )
    metrics = {
        "critic_loss": critic_loss,
        "bellman_loss": bellman,
        "conservative_loss": conservative,
        "alpha": alpha,
        "q": q_mean,
    } | policy_metrics
    return new_state, metrics


def act(config: Config, spec: Spec, state: State, observations: jax.Array) -> jax.Array:
    """The deterministic policy tanh(mean) (evaluation; MOBODY-A2's rollouts)."""
    mean, _ = _agent(config, spec).actor.apply(state.actor_params, observations)
    return jnp.tanh(mean)


def smoke(config: Config) -> Config:
    """A tiny configuration for tests and smoke runs."""
    return dataclasses.replace(
        config, sac=dataclasses.replace(config.sac, hidden_dims=(32, 32)), num_repeat_actions=3
    )
