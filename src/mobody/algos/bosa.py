"""BOSA (Liu et al., "Beyond OOD State Actions: Supported Cross-Domain Offline RL", AAAI 2024).

ODRL's offline-offline BOSA, the code behind the MOBODY paper's BOSA column (spec
`baselines.md` §6, paper appendix "BOSA"):

1. Pretraining (no RL): a behaviour-policy CVAE pi_beta(a|s) and a 5-member dynamics-CVAE
   ensemble p_trg(s'|s,a), 750 wide, KL weight 0.5, Adam 1e-3 (`mobody.cvae`). They are an
   artifact: trained once per config, data and seed by the engine, cached, frozen for RL.
2. RL, TD3 on the mixed batch (128 target + 128 source rows), per step:
   - y = r + gamma (1 - d) min_i Q'_i(s', clip(pi'(s') + clip(N(0, 0.2), -0.5, 0.5), -1, 1));
   - the dynamics mask m = 1[min_e log p_trg^e(s'|s,a) > log eps'], eps' = 0.01, the
     log-likelihood by the importance-weighted estimate (L = 1 sample); m = 0 on terminal rows
     whose next observation is a placeholder (as everywhere in mobody: never judged as real);
   - critic loss = sum_i mean(0.5 m (Q_i - y)^2) + omega (mean Q_1(s_src, a_src) + mean
     Q_2(s_src, a_src)), omega = 0.1 (masked rows still count in the mean);
   - every 2nd step: actor loss = -mean Q_1(s, pi(s)) / mean|Q_1| (detached) + lambda_policy
     mean(-log pi_beta(pi(s)|s)), lambda_policy = 0.1; then Polyak updates of the target actor
     and critics (only on actor steps).

Switches reproducing ODRL's code as the paper ran it (each a row in docs/fidelity.md):
`odrl_done_bug` bootstraps only on terminal rows (ODRL names `not_done` `done` and uses
1 - done); `cvae.dynamics_data="mixed"` fits the dynamics CVAE on the mixed batch instead of
target data; `odrl_pretrain_count` halves the pretraining (ODRL counts each pretraining call
twice, so its vae_iteration 1e5 is 5e4 calls). The engine's step count is RL steps only.
"""

from __future__ import annotations

import dataclasses
import math

import flax.struct
import jax
import jax.numpy as jnp
import optax

from mobody.algos.base import Spec, concat, init_actor_critic, real_draws
from mobody.checks import Checked
from mobody.cvae import BosaModels, CVAEArtifact, CVAEConfig, init_models
from mobody.errors import MobodyError
from mobody.nets import CriticEnsemble, DeterministicActor, adam_step, soft_update

NAME = "bosa"


@dataclasses.dataclass(frozen=True)
class Config(Checked):
    hidden_dims: tuple[int, ...] = (256, 256)
    """Hidden layer widths of the TD3 actor and critics."""
    actor_lr: float = 3e-4
    """Actor learning rate (Adam)."""
    critic_lr: float = 3e-4
    """Critic learning rate (Adam)."""
    discount: float = 0.99
    """Discount factor gamma."""
    tau: float = 0.005
    """Polyak rate of the target actor and critics (applied on actor steps)."""
    policy_noise: float = 0.2
    """Std of the target-policy smoothing noise (ODRL's expl_noise)."""
    noise_clip: float = 0.5
    """Clip of the smoothing noise."""
    policy_delay: int = 2
    """Critic steps per actor step (ODRL update_interval)."""
    policy_weight: float = 0.1
    """lambda_policy: weight of -log pi_beta(pi(s)|s) in the actor loss."""
    conservative_weight: float = 0.1
    """omega: weight of the mean source Q in the critic loss (ODRL conservation_coef)."""
    dynamics_threshold: float = 0.01
    """eps': a row enters the TD loss when min_e p_trg(s'|s,a) > eps' (compared in logs)."""
    likelihood_samples: int = 1
    """L: latent samples of the importance-weighted log-likelihoods (ODRL num_samples)."""
    odrl_done_bug: bool = False
    """Bootstrap with the terminal flag instead of 1 - terminal, as ODRL's code does."""
    odrl_pretrain_count: bool = False
    """Pretrain for half of cvae.steps, as ODRL's double-counted vae_iteration does."""
    cvae: CVAEConfig = CVAEConfig()
    """The pretrained CVAEs (mobody.cvae)."""
    cvae_seed: int = 0
    """Seed of the CVAE pretraining (the cached CVAEs are shared by runs with the same seed)."""
    source_batch: int = 128
    """Source rows per RL step."""
    target_batch: int = 128
    """Target rows per RL step."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.dynamics_threshold <= 0.0:
            raise MobodyError("bosa.dynamics_threshold must be positive (it is compared as a log)")
        if self.policy_delay < 1 or self.likelihood_samples < 1:
            raise MobodyError("bosa.policy_delay and bosa.likelihood_samples must be at least 1")


class State(flax.struct.PyTreeNode):
    actor_params: dict
    target_actor_params: dict
    critic_params: dict
    target_critic_params: dict
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    cvaes: BosaModels
    """The pretrained CVAEs, frozen (attached by the engine from the cached artifact)."""
    actor_loss: jax.Array
    """The last actor step's loss and -log pi_beta (logged between actor steps)."""
    neg_log_behaviour: jax.Array
    step: jax.Array


def cvae_config(config: Config) -> CVAEConfig:
    """The CVAE config actually pretrained (ODRL's count halves the steps)."""
    if config.odrl_pretrain_count:
        return dataclasses.replace(config.cvae, steps=config.cvae.steps // 2)
    return config.cvae


def _nets(config: Config, spec: Spec):
    return (
        DeterministicActor(config.hidden_dims, spec.act_dim),
        CriticEnsemble(config.hidden_dims, 2),
        optax.adam(config.actor_lr),
        optax.adam(config.critic_lr),
    )


def draws(config: Config) -> dict:
    return real_draws(config)


def artifacts(config: Config) -> dict:
    return {"cvaes": CVAEArtifact(cvae_config(config), config.cvae_seed)}


def init(config: Config, spec: Spec, key: jax.Array) -> State:
    actor, critic, actor_tx, critic_tx = _nets(config, spec)
    net_key, cvae_key = jax.random.split(key)
    actor_params, critic_params = init_actor_critic(actor, critic, spec, net_key)
    return State(
        actor_params=actor_params,
        target_actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=critic_params,
        actor_opt=actor_tx.init(actor_params),
        critic_opt=critic_tx.init(critic_params),
        cvaes=init_models(cvae_config(config), spec.obs_dim, spec.act_dim, cvae_key),
        actor_loss=jnp.zeros(()),
        neg_log_behaviour=jnp.zeros(()),
        step=jnp.zeros((), jnp.int32),
    )


def attach(config: Config, spec: Spec, state: State, models: dict) -> State:
    return state.replace(cvaes=models["cvaes"])


def dynamics_mask(config: Config, cvaes: BosaModels, batch: dict, key: jax.Array) -> jax.Array:
    """1 where min over members of log p_trg(s'|s,a) > log eps' (float, (rows,)); 0 on a terminal
    row whose next observation is a placeholder (`next_observation_missing`): the support of a
    transition that never happened cannot be judged, so the row stays out of the TD term."""
    log_likelihood = cvaes.dynamics_log_likelihood(
        batch["observations"], batch["actions"], batch["next_observations"], key, config.likelihood_samples
    )
    mask = (log_likelihood.min(0) > math.log(config.dynamics_threshold)).astype(jnp.float32)
    missing = batch.get("next_observation_missing")
    return mask if missing is None else mask * (1.0 - missing)


def td_target(config: Config, spec: Spec, state: State, batch: dict, key: jax.Array) -> jax.Array:
    actor, critic, _, _ = _nets(config, spec)
    next_actions = actor.apply(state.target_actor_params, batch["next_observations"])
    noise = jnp.clip(
        config.policy_noise * jax.random.normal(key, next_actions.shape),
        -config.noise_clip,
        config.noise_clip,
    )
    next_actions = jnp.clip(next_actions + noise, -1.0, 1.0)
    next_q = critic.apply(state.target_critic_params, batch["next_observations"], next_actions).min(0)
    bootstrap = batch["terminals"] if config.odrl_done_bug else 1.0 - batch["terminals"]
    return batch["rewards"] + config.discount * bootstrap * next_q


def critic_loss(config: Config, spec: Spec, params, mixed: dict, source: dict, target_q, mask):
    """sum_i mean(0.5 m (Q_i - y)^2) + omega sum_i mean Q_i(s_src, a_src): (loss, parts)."""
    _, critic, _, _ = _nets(config, spec)
    q = critic.apply(params, mixed["observations"], mixed["actions"])
    td = (0.5 * mask * (q - target_q) ** 2).mean(1).sum()
    conservative = critic.apply(params, source["observations"], source["actions"]).mean(1).sum()
    return td + config.conservative_weight * conservative, (td, conservative, q.mean())


def actor_loss(config: Config, spec: Spec, params, critic_params, cvaes: BosaModels, observations, key):
    """-mean Q_1(s, pi(s)) / mean|Q_1| + lambda mean(-log pi_beta(pi(s)|s)): (loss, -log pi_beta)."""
    actor, critic, _, _ = _nets(config, spec)
    pi = actor.apply(params, observations)
    q = critic.apply(critic_params, observations, pi)[0]
    neg_log_behaviour = -cvaes.behaviour_log_likelihood(observations, pi, key, config.likelihood_samples)
    scale = jax.lax.stop_gradient(jnp.abs(q).mean())
    return -q.mean() / scale + config.policy_weight * neg_log_behaviour.mean(), neg_log_behaviour.mean()


def update(config: Config, spec: Spec, state: State, batch: dict, key: jax.Array) -> tuple[State, dict]:
    actor, critic, actor_tx, critic_tx = _nets(config, spec)
    source = batch["source"]
    mixed = concat(batch["target"], source)  # ODRL's order: target rows first
    noise_key, mask_key, actor_key = jax.random.split(key, 3)
    target_q = jax.lax.stop_gradient(td_target(config, spec, state, mixed, noise_key))
    mask = dynamics_mask(config, state.cvaes, mixed, mask_key)

    (loss, (td, conservative, q_mean)), grads = jax.value_and_grad(
        lambda p: critic_loss(config, spec, p, mixed, source, target_q, mask), has_aux=True
    )(state.critic_params)
    critic_params, critic_opt = adam_step(critic_tx, grads, state.critic_opt, state.critic_params)
    state = state.replace(critic_params=critic_params, critic_opt=critic_opt)

    def actor_step(state: State) -> State:
        (loss, neg_log_behaviour), grads = jax.value_and_grad(
            lambda p: actor_loss(
                config, spec, p, state.critic_params, state.cvaes, mixed["observations"], actor_key
            ),
            has_aux=True,
        )(state.actor_params)
        actor_params, actor_opt = adam_step(actor_tx, grads, state.actor_opt, state.actor_params)
        return state.replace(
            actor_params=actor_params,
            actor_opt=actor_opt,
            target_actor_params=soft_update(actor_params, state.target_actor_params, config.tau),
            target_critic_params=soft_update(state.critic_params, state.target_critic_params, config.tau),
            actor_loss=loss,
            neg_log_behaviour=neg_log_behaviour,
        )

    # a real branch (not a mask): off-steps skip the behaviour CVAE's forward and backward
    state = jax.lax.cond(state.step % config.policy_delay == 0, actor_step, lambda s: s, state)
    metrics = {
        "critic_loss": loss,
        "critic_td_loss": td,
        "critic_conservative": conservative,
        "q": q_mean,
        "mask_ratio": mask.mean(),
        "actor_loss": state.actor_loss,
        "neg_log_behaviour": state.neg_log_behaviour,
    }
    return state.replace(step=state.step + 1), metrics


def act(config: Config, spec: Spec, state: State, observations: jax.Array) -> jax.Array:
    return _nets(config, spec)[0].apply(state.actor_params, observations)


def smoke(config: Config) -> Config:
    """Tiny networks and a few hundred pretraining steps (tests and smoke runs)."""
    tiny_cvae = dataclasses.replace(config.cvae, hidden_dim=32, ensemble=2, steps=200)
    return dataclasses.replace(config, hidden_dims=(32, 32), cvae=tiny_cvae)
