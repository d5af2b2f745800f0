"""IQL (Kostrikov, Nair & Levine, "Offline RL with Implicit Q-Learning", 2022) on source + target data.

Follows the ODRL offline-offline form behind the MOBODY paper's numbers (spec `baselines.md`
§2), per step on 128 source + 128 target rows:

1. A = min_i Qbar_i(s, a) - V(s); V loss = mean(|tau - 1[A < 0]| A^2), tau = 0.7.
2. Q loss = sum_i MSE(Q_i(s, a), r + gamma (1 - d) V(s')) with the *updated* V.
3. Polyak update of the target critics.
4. Actor: advantage-weighted regression, weights min(exp(beta A), 100), beta = 3, A from step 1.
   ODRL regresses tanh(mu(s)) onto a with a squared error (`actor_loss="mse"`, default), so the
   log-std head is never trained; `actor_loss="log_likelihood"` uses CORL's -log pi(a|s).
5. Cosine-annealed actor learning rate over the run.

The update is split into `value_step` and `actor_step` so that DARA reuses it unchanged.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Literal

import flax.struct
import jax
import jax.numpy as jnp
import optax

from mobody.algos.base import Batch, Spec, concat, real_draws
from mobody.checks import Checked
from mobody.nets import (
    MLP,
    CriticEnsemble,
    TanhGaussianActor,
    adam_step,
    cosine_adam,
    critic_regression_step,
    soft_update,
    tanh_gaussian_log_prob,
)

NAME = "iql"


@dataclasses.dataclass(frozen=True)
class Config(Checked):
    hidden_dims: tuple[int, ...] = (256, 256)
    """Hidden layer widths of actor, critics and value."""
    actor_lr: float = 3e-4
    """Initial actor learning rate (cosine-annealed to 0 over the run)."""
    critic_lr: float = 3e-4
    """Critic learning rate (Adam)."""
    value_lr: float = 3e-4
    """Value learning rate (Adam)."""
    discount: float = 0.99
    """Discount factor gamma."""
    tau: float = 0.005
    """Polyak rate of the target critics."""
    expectile: float = 0.7
    """Expectile tau of the value loss."""
    temperature: float | None = None
    """Inverse temperature beta of the advantage weights (default: the task's, as in ODRL's
    configs: 3.0 on the locomotion tasks, 0.5 on Adroit)."""
    max_weight: float = 100.0
    """Clip of exp(beta A)."""
    actor_loss: Literal["mse", "log_likelihood"] = "mse"
    """mse: ODRL's weighted squared error on tanh(mu); log_likelihood: CORL's -log pi(a|s)."""
    source_batch: int = 128
    """Source rows per step."""
    target_batch: int = 128
    """Target rows per step."""


class State(flax.struct.PyTreeNode):
    actor_params: dict
    critic_params: dict
    target_critic_params: dict
    value_params: dict
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    value_opt: optax.OptState
    step: jax.Array


def _nets(config: Config, spec: Spec):
    return (
        TanhGaussianActor(config.hidden_dims, spec.act_dim, log_std_min=-20.0, log_std_max=2.0),
        CriticEnsemble(config.hidden_dims, 2),
        MLP(config.hidden_dims, output_dim=1),
        cosine_adam(config.actor_lr, spec.total_steps),
        optax.adam(config.critic_lr),
        optax.adam(config.value_lr),
    )


def actor_network(config: Config, spec: Spec) -> TanhGaussianActor:
    """The actor module (`act` and the actor step apply it; OTDF's and LoDADA's CVAE terms too)."""
    return _nets(config, spec)[0]


def draws(config: Config) -> dict:
    return real_draws(config)


def init(config: Config, spec: Spec, key: jax.Array) -> State:
    actor, critic, value, actor_tx, critic_tx, value_tx = _nets(config, spec)
    actor_key, critic_key, value_key = jax.random.split(key, 3)
    obs, act = jnp.zeros((1, spec.obs_dim)), jnp.zeros((1, spec.act_dim))
    actor_params = actor.init(actor_key, obs)
    critic_params = critic.init(critic_key, obs, act)
    value_params = value.init(value_key, obs)
    return State(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=critic_params,
        value_params=value_params,
        actor_opt=actor_tx.init(actor_params),
        critic_opt=critic_tx.init(critic_params),
        value_opt=value_tx.init(value_params),
        step=jnp.zeros((), jnp.int32),
    )


def expectile_loss(diff: jax.Array, expectile: float) -> jax.Array:
    """mean(|tau - 1[diff < 0]| diff^2)."""
    weight = jnp.where(diff < 0, 1.0 - expectile, expectile)
    return (weight * diff**2).mean()


def value_step(
    config: Config, spec: Spec, state: State, batch: Batch, critic_weights: jax.Array | None = None
) -> tuple[State, jax.Array, dict]:
    """Steps 1-3: V and Q updates and the target critics. Returns the advantage for the actor.
    `critic_weights` (rows,), where given, weight each row's Q regression error (IGDF, OTDF,
    LoDADA); the V step is unweighted."""
    _, critic, value, _, critic_tx, value_tx = _nets(config, spec)
    target_q = critic.apply(state.target_critic_params, batch["observations"], batch["actions"]).min(0)

    def value_loss_fn(params):
        v = value.apply(params, batch["observations"])[..., 0]
        advantage = target_q - v
        return expectile_loss(advantage, config.expectile), (advantage, v.mean())

    (value_loss, (advantage, v_mean)), grads = jax.value_and_grad(value_loss_fn, has_aux=True)(
        state.value_params
    )
    value_params, value_opt = adam_step(value_tx, grads, state.value_opt, state.value_params)

    next_v = value.apply(value_params, batch["next_observations"])[..., 0]
    q_target = batch["rewards"] + config.discount * (1.0 - batch["terminals"]) * next_v

    critic_params, critic_opt, critic_loss, q_mean = critic_regression_step(
        critic,
        critic_tx,
        state.critic_params,
        state.critic_opt,
        batch["observations"],
        batch["actions"],
        q_target,
        critic_weights,
    )
    state = state.replace(
        value_params=value_params,
        value_opt=value_opt,
        critic_params=critic_params,
        critic_opt=critic_opt,
        target_critic_params=soft_update(critic_params, state.target_critic_params, config.tau),
    )
    metrics = {"value_loss": value_loss, "critic_loss": critic_loss, "q": q_mean, "v": v_mean}
    return state, jax.lax.stop_gradient(advantage), metrics


LOCOMOTION_TEMPERATURE, ADROIT_TEMPERATURE = 3.0, 0.5
"""beta in ODRL's config/mujoco/iql and config/adroit/iql files."""


def for_task(config: Config, task: str) -> Config:
    """The task's temperature where none was given."""
    if config.temperature is not None:
        return config
    from mobody.envs import get_task
    from mobody.envs.robots import ADROIT_ROBOTS

    adroit = get_task(task).robot in ADROIT_ROBOTS
    return dataclasses.replace(config, temperature=ADROIT_TEMPERATURE if adroit else LOCOMOTION_TEMPERATURE)


def temperature(config: Config) -> float:
    """The resolved temperature (`for_task`); the locomotion one where no task resolved it
    (benchmarks, and the IQL inside DARA and SRPO, which ODRL runs at 3.0 on every task)."""
    return LOCOMOTION_TEMPERATURE if config.temperature is None else config.temperature


def actor_step(
    config: Config,
    spec: Spec,
    state: State,
    batch: Batch,
    advantage: jax.Array,
    collapse_weights: bool = False,
    extra_loss: Callable[[dict], tuple[jax.Array, dict]] | None = None,
):
    """Step 4: advantage-weighted regression of the actor onto the data actions.

    `collapse_weights`: the [N, 1] x [N] broadcast of OTDF's and LoDADA's reference code, whose
    mean over [N, N] is mean(weights) mean(per-row loss): the advantage weighting cancels.
    `extra_loss(actor_params) -> (loss, metrics)` is added to the actor loss (their CVAE term)."""
    actor, _, _, actor_tx, _, _ = _nets(config, spec)
    weights = jnp.minimum(jnp.exp(temperature(config) * advantage), config.max_weight)

    def actor_loss_fn(params):
        mean, log_std = actor.apply(params, batch["observations"])
        if config.actor_loss == "mse":
            per_row = ((jnp.tanh(mean) - batch["actions"]) ** 2).sum(-1)
        else:
            per_row = -tanh_gaussian_log_prob(mean, log_std, batch["actions"])
        loss = weights.mean() * per_row.mean() if collapse_weights else (weights * per_row).mean()
        if extra_loss is None:
            return loss, {}
        extra, metrics = extra_loss(params)
        return loss + extra, metrics

    (actor_loss, extra_metrics), grads = jax.value_and_grad(actor_loss_fn, has_aux=True)(state.actor_params)
    actor_params, actor_opt = adam_step(actor_tx, grads, state.actor_opt, state.actor_params)
    state = state.replace(actor_params=actor_params, actor_opt=actor_opt, step=state.step + 1)
    return state, {"actor_loss": actor_loss, "weight": weights.mean()} | extra_metrics


def update(config: Config, spec: Spec, state: State, batch: dict, key: jax.Array) -> tuple[State, dict]:
    del key  # deterministic given the batch
    batch = concat(batch["source"], batch["target"])
    state, advantage, value_metrics = value_step(config, spec, state, batch)
    state, actor_metrics = actor_step(config, spec, state, batch, advantage)
    return state, value_metrics | actor_metrics


def act(config: Config, spec: Spec, state: State, observations: jax.Array) -> jax.Array:
    actor = _nets(config, spec)[0]
    mean, _ = actor.apply(state.actor_params, observations)
    return jnp.tanh(mean)
