"""MOBODY (Guo, Yang, Xu, Liu, ICLR 2026): model-based off-dynamics offline RL, policy phase.

Follows the authors' code (spec `mobody.md` §6-§8, §10), which produced the paper's numbers:

- **setup** (once, deterministic in the seed): the latent target-dynamics model of
  `mobody.dynamics` (trained or loaded from its cache); DARA classifiers trained for 5,000
  steps on 128 + 128 noisy rows, then every source reward relabelled once, r <- r + eta dr.
- **every `rollout_period` steps, inside the compiled chunk**: with the current deterministic
  actor, rollouts of the *target* model from 50,000 source states and 2,000 target states
  (lengths 1 / 1), plus the 50,000 source (s, a) pairs relabelled by the target model
  (`relabel_source_pairs`, not in the paper); rewards r~ = r^ - beta u; rows with u > 10
  dropped; terminated branches stop; everything goes to a FIFO model buffer (1M).
- **every step**: 128 relabelled source + 128 target + 64 model rows; clipped double-Q critic
  with the *current* actor for the next action (no target actor, no noise, no delay); actor
  loss -lambda mean Q(s, pi(s)) over all 320 rows (lambda = 2.5 / mean|Q|) + bc_coef * the
  target-Q-weighted BC over the 256 real rows, w = min(100, exp(3 Q(s, a) / mean|Q(s, a)|)).

Defaults follow the README command of the authors (penalty_type dara, beta 5, bc_coef 1,
rollout lengths 1/1); the code's own default beta is 0.1. Variants: `q_weighted=False` (A4,
vanilla BC), `use_rollouts=False` (no model data), `advantage=True` (IQL-style AWR weights; with
and without rollouts these are the paper's B-comparisons), the dynamics variants of
`mobody.dynamics.variant_config` via `dynamics_variant` (A1 target-only, A3 no cycle loss, the
Table-3 alternatives). Deviations are listed in docs/fidelity.md.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import flax.struct
import jax
import jax.numpy as jnp
import optax

from mobody import model_buffer
from mobody.algos import cql as cql_algo
from mobody.algos import dara
from mobody.algos.base import Spec, concat, init_actor_critic, real_draws
from mobody.algos.iql import expectile_loss
from mobody.checks import Checked, ConfigError
from mobody.dynamics import gaussian as gaussian_dynamics
from mobody.dynamics import latent, termination
from mobody.envs import get_task
from mobody.nets import (
    MLP,
    CriticEnsemble,
    DeterministicActor,
    adam_step,
    critic_regression_step,
    soft_update,
)

NAME = "mobody"


@dataclasses.dataclass(frozen=True)
class Config(Checked):
    hidden_dims: tuple[int, ...] = (256, 256)
    """Hidden widths of actor and critics."""
    actor_lr: float = 3e-4
    """Actor learning rate (Adam, no schedule)."""
    critic_lr: float = 3e-4
    """Critic learning rate (Adam)."""
    discount: float = 0.99
    """Discount factor gamma."""
    tau: float = 0.005
    """Polyak rate of the target critics."""
    alpha: float = 2.5
    """nu in lambda = nu / mean|Q(s, pi(s))|."""
    bc_coef: float = 1.0
    """Weight of the Q-weighted BC term (paper grid 0.05, 0.1, 1, 2)."""
    q_weighted: bool = True
    """Target-Q-weighted BC; False gives vanilla BC (ablation A4)."""
    bc_temperature: float = 3.0
    """Temperature of the BC weights exp(T Q / mean|Q|)."""
    bc_max_weight: float = 100.0
    """Clamp of the BC weights."""
    advantage: bool = False
    """IQL-style AWR weights exp(T (Q(s, a) - V(s))) with V trained by expectile and a V-based
    critic target (the authors' --advantage 1; the paper's B-variants)."""
    expectile: float = 0.7
    """Expectile of the V loss (advantage only)."""
    source_batch: int = 128
    """Source rows per step."""
    target_batch: int = 128
    """Target rows per step."""
    model_batch: int = 64
    """Model rows per step (0: no model data in the batch)."""
    use_dara: bool = True
    """Relabel source rewards with DARA's delta_r once before training (penalty_type dara)."""
    dara: dara.Config = dara.Config(classifier="mobody")
    """Classifier settings; `classifier="mobody"` is the authors' double softmax."""
    dara_steps: int = 5_000
    """Classifier training steps before the relabelling."""
    use_rollouts: bool = True
    """Generate model data; False trains on real data only."""
    rollout_period: int = 5_000
    """Steps between refreshes of the model data."""
    source_starts: int = 50_000
    """Source states each refresh starts rollouts from (and source pairs it relabels)."""
    target_starts: int = 2_000
    """Target states each refresh starts rollouts from."""
    rollout_length: int | None = None
    """The paper's one rollout length (its grid: 1, 2 or 3): sets both lengths below (the code's
    form); None: each as given."""
    source_rollout_length: int = 1
    """Model steps of rollouts from source states."""
    target_rollout_length: int = 1
    """Model steps of rollouts from target states."""
    relabel_source_pairs: bool = True
    """Push the source (s, a) pairs through the target model too (authors' code, not the paper)."""
    penalty: float = 5.0
    """beta in r~ = r^ - beta u (the authors' README uses 5; their code default is 0.1)."""
    uncertainty_filter: float = 10.0
    """Model rows with uncertainty above this are dropped."""
    model_buffer_size: int = 1_000_000
    """Capacity of the FIFO model buffer."""
    dynamics: latent.Config = latent.Config()
    """The latent dynamics model (see docs/dynamics.md)."""
    dynamics_variant: Literal[latent.VARIANTS] = "mobody"
    """mobody, no_cycle / no_cycle_paper (A3 as the code / the paper has it), encoder_2025 (the
    published code's encoder loss), target_only (A1), combined or pretrain_finetune (Table 3)."""
    dynamics_model: Literal["latent", "gaussian"] = "latent"
    """latent: MOBODY's model (`dynamics`, `dynamics_variant`); gaussian: A1 with a black-box
    model, MOPO's Gaussian ensemble (`gaussian`) trained on the target data only, its aleatoric
    uncertainty in the penalty and the filter."""
    gaussian: gaussian_dynamics.Config = gaussian_dynamics.Config()
    """The Gaussian ensemble of `dynamics_model=gaussian` (MOPO's settings, see docs/mopo.md)."""
    dynamics_seed: int = 0
    """Seed of dynamics training (the model is cached per config, data and seed)."""
    learner: Literal["q_weighted_bc", "cql"] = "q_weighted_bc"
    """The policy learner on MOBODY's data (DARA-relabelled source, target, model rows):
    q_weighted_bc, MOBODY's own (TD3-BC critics, target-Q-weighted BC actor); cql, the paper's
    ablation A2 (`cql`'s settings; its rollouts use the CQL policy's tanh(mean))."""
    cql: cql_algo.Config = cql_algo.Config()
    """CQL's settings for `learner=cql` (its batch and domain fields are not used: the rows are
    MOBODY's source_batch + target_batch real rows and model_batch model rows)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.rollout_length is not None:  # the paper's one length is both of the code's
            if {self.source_rollout_length, self.target_rollout_length} - {1, self.rollout_length}:
                raise ConfigError("give mobody.rollout-length or the two rollout lengths, not both")
            object.__setattr__(self, "source_rollout_length", self.rollout_length)
            object.__setattr__(self, "target_rollout_length", self.rollout_length)


class State(flax.struct.PyTreeNode):
    actor_params: dict
    critic_params: dict
    target_critic_params: dict
    value_params: dict
    """Empty unless `advantage`."""
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    value_opt: optax.OptState
    buffer: model_buffer.ModelBuffer
    step: jax.Array
    cql: cql_algo.State | None = None
    """The CQL learner's state (`learner=cql`, ablation A2); None for MOBODY's own learner."""
    refresh: dict | None = None
    """What the last model-data refresh made (`refresh_stats`), logged every step as
    `rollout_uncertainty`, `rollout_penalty`, `rollout_kept` and `rollout_uncertainty_all`."""


REFRESH_STATS = ("uncertainty", "penalty", "kept", "uncertainty_all")
"""A refresh's means: u over the model rows it kept, beta * that u (the mean reward penalty of
those rows), the share of the rows it offered that the uncertainty filter kept, and u over every
row it offered (the filter's input)."""


def refresh_stats(penalty: float, tally: dict) -> dict:
    """`REFRESH_STATS` from a refresh's sums (`offered`, `kept` rows; `u_kept`, `u_offered`)."""
    kept_u = tally["u_kept"] / jnp.maximum(tally["kept"], 1.0)
    return {
        "uncertainty": kept_u,
        "penalty": penalty * kept_u,
        "kept": tally["kept"] / jnp.maximum(tally["offered"], 1.0),
        "uncertainty_all": tally["u_offered"] / jnp.maximum(tally["offered"], 1.0),
    }


def _nets(config: Config, spec: Spec):
    return (
        DeterministicActor(config.hidden_dims, spec.act_dim),
        CriticEnsemble(config.hidden_dims, 2),
        optax.adam(config.actor_lr),
        optax.adam(config.critic_lr),
    )


def _value(config: Config):
    return MLP(config.hidden_dims, output_dim=1), optax.adam(config.critic_lr)


def draws(config: Config) -> dict:
    return real_draws(config)


def period(config: Config) -> int | None:
    return config.rollout_period if config.use_rollouts else None


def step_count(state: State) -> jax.Array:
    return state.step


def init(config: Config, spec: Spec, key: jax.Array) -> State:
    actor, critic, actor_tx, critic_tx = _nets(config, spec)
    actor_params, critic_params = init_actor_critic(actor, critic, spec, key)
    value, value_tx = _value(config)
    value_params = (
        value.init(jax.random.fold_in(key, 2), jnp.zeros((1, spec.obs_dim))) if config.advantage else {}
    )
    capacity = config.model_buffer_size if config.use_rollouts else 1
    return State(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=critic_params,
        value_params=value_params,
        actor_opt=actor_tx.init(actor_params),
        critic_opt=critic_tx.init(critic_params),
        value_opt=value_tx.init(value_params),
        buffer=model_buffer.empty(capacity, spec.obs_dim, spec.act_dim),
        step=jnp.zeros((), jnp.int32),
        cql=cql_algo.init(config.cql, spec, jax.random.fold_in(key, 3)) if config.learner == "cql" else None,
        refresh={name: jnp.zeros(()) for name in REFRESH_STATS},
    )


# --- setup: dynamics model and the static DARA relabelling ---


def dynamics_config(config: Config) -> latent.Config:
    return latent.variant_config(config.dynamics_variant, config.dynamics)


def artifacts(config: Config) -> dict:
    """The latent target-dynamics model (`mobody.dynamics.latent`), when rollouts are on; the
    engine trains it once per config, data and `dynamics_seed`, and caches it."""
    if not config.use_rollouts:
        return {}
    if config.dynamics_model == "gaussian":
        artifact = gaussian_dynamics.GaussianArtifact(
            config.gaussian, config.dynamics_seed, label="gaussian target dynamics", target_only=True
        )
        return {"dynamics": artifact}
    return {"dynamics": latent.LatentArtifact(dynamics_config(config), config.dynamics_seed)}


def setup(config: Config, spec: Spec, buffers: dict, models: dict, key: jax.Array) -> dict:
    """The static DARA relabelling of every source reward (penalty_type dara)."""
    if not config.use_dara:
        return buffers
    source = dict(buffers["source"]) | {"rewards": relabel_source_rewards(config, spec, buffers, key)}
    return dict(buffers) | {"source": source}


def relabel_source_rewards(config: Config, spec: Spec, buffers: dict, key: jax.Array) -> jax.Array:
    """Train the DARA classifiers for `dara_steps`, then r_src + eta * delta_r for every source row."""
    classifiers = dara.pretrain_classifiers(
        config.dara, spec, buffers, config.dara_steps, key, jax.random.fold_in(key, 1)
    )
    source = buffers["source"]
    return source["rewards"] + config.dara.eta * dara.delta_rewards(config.dara, classifiers, source)


# --- periodic: model rollouts into the FIFO buffer ---


def uncertainty_drops_last_dim(robot: str) -> bool:
    """Whether the uncertainty keeps the authors' `[..., :-1]` slice (bug B3). Their Ant has 111
    observation dims whose last 84 are zero contact forces, so the slice dropped a zero column and
    their uncertainty used all 27 real dims; ours has those 27 only, where the slice would drop a
    real joint velocity: for Ant the uncertainty uses every dim (what theirs effectively did)."""
    return robot != "ant"


def periodic(config: Config, spec: Spec, state: State, buffers: dict, models: dict, key: jax.Array) -> State:
    """Refresh the model data (spec §7) with the current deterministic actor."""
    dynamics = models["dynamics"]
    robot = get_task(spec.task).robot
    done_fn = termination(robot)
    drop_last_dim = uncertainty_drops_last_dim(robot)
    source_key, target_key, rollout_key = jax.random.split(key, 3)
    source, target = buffers["source"], buffers["target"]
    source_rows = jax.random.randint(source_key, (config.source_starts,), 0, source["rewards"].shape[0])
    target_rows = jax.random.randint(target_key, (config.target_starts,), 0, target["rewards"].shape[0])
    buffer = state.buffer

    def model_steps(obs, actions, k):
        """[(next_obs, reward, uncertainty, done)] per action set (latent: phi_E(obs) once)."""
        if config.dynamics_model == "gaussian":
            keys = jax.random.split(k, len(actions))
            results = [
                gaussian_dynamics.step(dynamics, obs, a, ki, penalty=config.penalty)
                for a, ki in zip(actions, keys, strict=True)
            ]
        else:
            results = latent.step_actions(
                dynamics, obs, actions, k, penalty=config.penalty, drop_last_dim=drop_last_dim
            )
        return [(next_obs, reward, u, done_fn(next_obs)) for next_obs, reward, u in results]

    def insert(buffer, tally, obs, act, outcome, offered, keep):
        """The rows `keep` of those `offered` into the buffer, and their sums into `tally`."""
        next_obs, reward, uncertainty, done = outcome
        rows = {"observations": obs, "actions": act, "rewards": reward, "next_observations": next_obs}
        buffer = model_buffer.insert(buffer, rows | {"terminals": done.astype(jnp.float32)}, keep)
        tally = {
            "offered": tally["offered"] + offered.sum(),
            "kept": tally["kept"] + keep.sum(),
            "u_kept": tally["u_kept"] + jnp.where(keep, uncertainty, 0.0).sum(),
            "u_offered": tally["u_offered"] + jnp.where(offered, uncertainty, 0.0).sum(),
        }
        return buffer, tally

    def rollout(buffer, tally, obs, length, k, first=None):
        """`first`: the (actions, outcome) of step 0 when already computed."""
        alive = jnp.ones(obs.shape[0], bool)
        for t in range(length):  # lengths are small static ints (1-3)
            if t == 0 and first is not None:
                act, outcome = first
            else:
                act = policy(config, spec, state, obs)
                (outcome,) = model_steps(obs, (act,), jax.random.fold_in(k, t))
            next_obs, _, uncertainty, done = outcome
            keep = alive & (uncertainty <= config.uncertainty_filter)
            buffer, tally = insert(buffer, tally, obs, act, outcome, alive, keep)
            alive, obs = alive & ~done, next_obs
        return buffer, tally

    k_source, k_target, k_first = jax.random.split(rollout_key, 3)
    # the source rollouts' first step and the relabelled source pairs start from the same states:
    # one model call for both (their rows still enter the buffer in the authors' order)
    source_obs = source["observations"][source_rows]
    first_actions = []
    if config.source_rollout_length > 0:
        first_actions.append(policy(config, spec, state, source_obs))
    if config.relabel_source_pairs:
        first_actions.append(source["actions"][source_rows])
    outcomes = model_steps(source_obs, tuple(first_actions), k_first) if first_actions else []
    first = (first_actions[0], outcomes[0]) if config.source_rollout_length > 0 else None
    tally = {name: jnp.zeros(()) for name in ("offered", "kept", "u_kept", "u_offered")}
    buffer, tally = rollout(buffer, tally, source_obs, config.source_rollout_length, k_source, first)
    target_obs = target["observations"][target_rows]
    buffer, tally = rollout(buffer, tally, target_obs, config.target_rollout_length, k_target)
    if config.relabel_source_pairs:
        pairs = outcomes[-1]
        everyone = jnp.ones(config.source_starts, bool)
        keep = pairs[2] < config.uncertainty_filter
        buffer, tally = insert(buffer, tally, source_obs, first_actions[-1], pairs, everyone, keep)
    return state.replace(buffer=buffer, refresh=refresh_stats(config.penalty, tally))


# --- the per-step update ---


def q_weights(config: Config, q_data: jax.Array) -> jax.Array:
    """w = min(max_weight, exp(T * Q(s, a) / mean|Q(s, a)|)), detached (1 when not q_weighted)."""
    if not config.q_weighted:
        return jnp.ones_like(q_data)
    scaled = config.bc_temperature * q_data / jnp.abs(q_data).mean()
    return jax.lax.stop_gradient(jnp.minimum(jnp.exp(scaled), config.bc_max_weight))


def policy(config: Config, spec: Spec, state: State, observations: jax.Array) -> jax.Array:
    """The deterministic policy (evaluation and rollouts): MOBODY's actor, or A2's CQL policy."""
    if config.learner == "cql":
        return cql_algo.act(config.cql, spec, state.cql, observations)
    return _nets(config, spec)[0].apply(state.actor_params, observations)


def update(config: Config, spec: Spec, state: State, batch: dict, key: jax.Array) -> tuple[State, dict]:
    actor, critic, actor_tx, critic_tx = _nets(config, spec)
    real = concat(batch["source"], batch["target"])
    if config.use_rollouts and config.model_batch > 0:
        everything = concat(real, model_buffer.sample(state.buffer, key, config.model_batch))
    else:
        everything = real
    model_metrics = {
        "model_rows": state.buffer.size.astype(jnp.float32),
        "empty_model_buffer": float(config.use_rollouts and config.model_batch > 0)
        * model_buffer.is_empty(state.buffer).astype(jnp.float32),
    }
    if config.use_rollouts:
        model_metrics |= {f"rollout_{name}": state.refresh[name] for name in REFRESH_STATS}
    if config.learner == "cql":  # ablation A2: CQL on MOBODY's rows
        learned, metrics = cql_algo.learn(config.cql, spec, state.cql, everything, jax.random.fold_in(key, 1))
        return state.replace(cql=learned, step=state.step + 1), metrics | model_metrics

    value, value_tx = _value(config)
    value_params, value_opt, value_loss = state.value_params, state.value_opt, jnp.zeros(())
    if config.advantage:
        # IQL-style: V by expectile regression onto min Qbar(s, a); the critic bootstraps from V(s')
        data_q = critic.apply(
            state.target_critic_params, everything["observations"], everything["actions"]
        ).min(0)

        def value_loss_fn(params):
            v = value.apply(params, everything["observations"])[..., 0]
            return expectile_loss(data_q - v, config.expectile)

        value_loss, grads = jax.value_and_grad(value_loss_fn)(state.value_params)
        value_params, value_opt = adam_step(value_tx, grads, state.value_opt, state.value_params)
        next_q = value.apply(value_params, everything["next_observations"])[..., 0]
    else:
        next_actions = actor.apply(state.actor_params, everything["next_observations"])
        next_q = critic.apply(state.target_critic_params, everything["next_observations"], next_actions).min(
            0
        )
    target_q = everything["rewards"] + config.discount * (1.0 - everything["terminals"]) * next_q
    target_q = jax.lax.stop_gradient(target_q)

    critic_params, critic_opt, critic_loss, q_mean = critic_regression_step(
        critic,
        critic_tx,
        state.critic_params,
        state.critic_opt,
        everything["observations"],
        everything["actions"],
        target_q,
    )

    # BC weights from the updated (frozen) critics on the dataset actions of the real rows
    q_data = critic.apply(critic_params, real["observations"], real["actions"]).min(0)
    if config.advantage:
        advantage = q_data - value.apply(value_params, real["observations"])[..., 0]
        weights = jax.lax.stop_gradient(
            jnp.minimum(jnp.exp(config.bc_temperature * advantage), config.bc_max_weight)
        )
    else:
        weights = q_weights(config, q_data)
    n_real = real["rewards"].shape[0]

    def actor_loss_fn(params):
        pi = actor.apply(params, everything["observations"])
        q = critic.apply(critic_params, everything["observations"], pi).min(0)
        lam = config.alpha / jax.lax.stop_gradient(jnp.abs(q).mean())
        bc = (weights[:, None] * (pi[:n_real] - real["actions"]) ** 2).mean()
        return -lam * q.mean() + config.bc_coef * bc, bc

    (actor_loss, bc_loss), grads = jax.value_and_grad(actor_loss_fn, has_aux=True)(state.actor_params)
    actor_params, actor_opt = adam_step(actor_tx, grads, state.actor_opt, state.actor_params)
    new_state = state.replace(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=soft_update(critic_params, state.target_critic_params, config.tau),
        value_params=value_params,
        actor_opt=actor_opt,
        critic_opt=critic_opt,
        value_opt=value_opt,
        step=state.step + 1,
    )
    metrics = {
        "critic_loss": critic_loss,
        "actor_loss": actor_loss,
        "bc_loss": bc_loss,
        "q": q_mean,
        "bc_row_weight": weights.mean(),
        "value_loss": value_loss,
    } | model_metrics
    return new_state, metrics


def act(config: Config, spec: Spec, state: State, observations: jax.Array) -> jax.Array:
    return policy(config, spec, state, observations)


def smoke(config: Config) -> Config:
    """A tiny configuration for tests and smoke runs (minutes -> seconds)."""
    tiny_dynamics = dataclasses.replace(
        config.dynamics,
        encoder_hidden=(16,),
        action_encoder_hidden=(8,),
        transition_hidden=(16,),
        reward_hidden=(16,),
        max_epochs=1,
        num_members=3,
        num_elites=2,
    )
    return dataclasses.replace(
        config,
        hidden_dims=(32, 32),
        dara=dataclasses.replace(config.dara, classifier_hidden_dims=(16,)),
        dara_steps=20,
        rollout_period=100,
        source_starts=300,
        target_starts=50,
        model_buffer_size=5_000,
        dynamics=tiny_dynamics,
        gaussian=gaussian_dynamics.smoke_config(config.gaussian),
        cql=cql_algo.smoke(config.cql),
    )
