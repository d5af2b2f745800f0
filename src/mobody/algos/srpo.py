"""SRPO (Xue et al., "State Regularized Policy Optimization on Data with Dynamics Shift", NeurIPS 2023).

SRPO regularises the policy's state distribution towards the high-value states pooled across
dynamics: max E[sum_t gamma^t (r + lambda log zeta(s_t) / d_pi(s_t))], with the density ratio
from a discriminator, zeta / d_pi ~ D / (1 - D), i.e. log-ratio = logit D(s) (spec `baselines.md`
§7, paper appendix "SRPO"). The official code sits on MAPLE; the MOBODY paper does not say which
backbone its ODRL runs used, so this follows the spec's recommendation, per step in the official
code's order:

1. The reward bonus lambda * clip(logit D(s), -2.3, 2.3), lambda = 0.1, on every reward of the
   training batch (source and target), from the current state s and D *before* this step's
   update (the official code reads the bonus, then trains D last).
   `bonus_form="srpo_code"` gives the official code's lambda * log(clip(logit, 0.1, 10)).
2. One update of the backbone on the augmented batch: ODRL's IQL (`mobody.algos.iql`: tau 0.7,
   beta 3, 128 + 128 rows) by default, or TD3-BC (`backbone="td3bc"`).
3. Discriminator D(s): MLP 3 x 256, logit output, Adam 1e-3, on real states: by default the
   backbone's own 128 source + 128 target states (`discriminator_states="batch"`; the official
   code draws a separate batch of real states, which has the same distribution here, where the
   backbone's batch is all real rows), `separate_draw` for a draw of its own. Each state is scored
   with min_i Q_i(s, pi(s)) of the backbone's just-updated critics and the mean action of the
   policy before its update (the official code's `act_now`), for *the same states* (the official
   code pairs them with another batch's actions); the lowest half (`low_value_fraction`) is
   labelled 0 (low value), the rest 1; loss = BCE on the low half + BCE on the high half. On the
   batch's states the bonus's forward pass of D is also the loss's, and the policy's actions are
   the backbone actor's own forward pass (XLA merges the identical computation).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import flax.struct
import jax
import jax.numpy as jnp
import optax

from mobody.algos import iql, td3bc
from mobody.algos.base import Spec, concat
from mobody.checks import Checked
from mobody.errors import MobodyError
from mobody.nets import MLP, CriticEnsemble, adam_step

NAME = "srpo"

BACKBONES = {"iql": iql, "td3bc": td3bc}


@dataclasses.dataclass(frozen=True)
class Config(Checked):
    backbone: Literal["iql", "td3bc"] = "iql"
    """The offline learner trained on the augmented rewards."""
    iql: iql.Config = iql.Config(temperature=iql.LOCOMOTION_TEMPERATURE)  # ODRL: 3.0 on Adroit too
    """The IQL backbone (backbone=iql)."""
    td3bc: td3bc.Config = td3bc.Config()
    """The TD3-BC backbone (backbone=td3bc)."""
    bonus_weight: float = 0.1
    """lambda: weight of the state-regularisation bonus (SRPO's rew_reg_eta)."""
    bonus_form: Literal["clipped_logit", "srpo_code"] = "clipped_logit"
    """clipped_logit: lambda clip(logit, -c, c); srpo_code: the official lambda log(clip(logit, 0.1, 10))."""
    logit_clip: float = 2.3
    """c of the clipped-logit bonus (= |log 0.1|, the official code's range)."""
    low_value_fraction: float = 0.5
    """rho: the fraction of the discriminator's states, lowest Q first, labelled low value."""
    discriminator_hidden_dims: tuple[int, ...] = (256, 256, 256)
    """Hidden widths of D(s)."""
    discriminator_lr: float = 1e-3
    """Discriminator learning rate (Adam; SRPO's s_prior_lr)."""
    discriminator_states: Literal["batch", "separate_draw"] = "batch"
    """The real states D trains on: batch, the backbone's (the distribution of the official code's
    separate draw, without its cost); separate_draw, a draw of `discriminator_batch` per domain."""
    discriminator_batch: int = 128
    """Rows per domain in the discriminator's own draw (discriminator_states=separate_draw)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.0 < self.low_value_fraction < 1.0:
            raise MobodyError("srpo.low_value_fraction must be in (0, 1)")
        if self.logit_clip <= 0.0:
            raise MobodyError("srpo.logit_clip must be positive")
        if self.discriminator_batch < 1:
            raise MobodyError("srpo.discriminator_batch must be at least 1")


class State(flax.struct.PyTreeNode):
    backbone: iql.State | td3bc.State
    discriminator_params: dict
    discriminator_opt: optax.OptState


def _backbone(config: Config):
    """(backbone module, its config)."""
    return BACKBONES[config.backbone], getattr(config, config.backbone)


def _discriminator(config: Config):
    return MLP(config.discriminator_hidden_dims, output_dim=1), optax.adam(config.discriminator_lr)


def draws(config: Config) -> dict:
    module, backbone_config = _backbone(config)
    if config.discriminator_states == "batch":
        return module.draws(backbone_config)
    n = config.discriminator_batch
    return module.draws(backbone_config) | {
        "discriminator_source": ("source", n),
        "discriminator_target": ("target", n),
    }


def init(config: Config, spec: Spec, key: jax.Array) -> State:
    module, backbone_config = _backbone(config)
    discriminator, tx = _discriminator(config)
    backbone_key, discriminator_key = jax.random.split(key)
    params = discriminator.init(discriminator_key, jnp.zeros((1, spec.obs_dim)))
    return State(
        backbone=module.init(backbone_config, spec, backbone_key),
        discriminator_params=params,
        discriminator_opt=tx.init(params),
    )


def logits(config: Config, params, observations: jax.Array) -> jax.Array:
    return _discriminator(config)[0].apply(params, observations)[..., 0]


def state_values(
    config: Config, spec: Spec, backbone_state, observations: jax.Array, actions=None
) -> jax.Array:
    """min_i Q_i(s, a) of the backbone's critics, a the policy's deterministic (mean) action for
    the same states unless given."""
    module, backbone_config = _backbone(config)
    if actions is None:
        actions = module.act(backbone_config, spec, backbone_state, observations)
    critic = CriticEnsemble(backbone_config.hidden_dims, 2)
    return critic.apply(backbone_state.critic_params, observations, actions).min(0)


def value_labels(config: Config, values: jax.Array) -> jax.Array:
    """1 (high value) for all but the lowest `low_value_fraction` of the states, 0 for those."""
    low = int(math.floor(config.low_value_fraction * values.shape[0]))
    ranks = jnp.argsort(jnp.argsort(values))
    return (ranks >= low).astype(jnp.float32)


def discriminator_loss(config: Config, params, observations, labels) -> jax.Array:
    """BCE(sigma(logit), 0) over the low states + BCE(sigma(logit), 1) over the high states."""
    return loss_from_logits(logits(config, params, observations), labels)


def loss_from_logits(logit: jax.Array, labels: jax.Array) -> jax.Array:
    low_loss = (jax.nn.softplus(logit) * (1.0 - labels)).sum() / jnp.maximum((1.0 - labels).sum(), 1.0)
    high_loss = (jax.nn.softplus(-logit) * labels).sum() / jnp.maximum(labels.sum(), 1.0)
    return low_loss + high_loss


def bonus(config: Config, params, observations: jax.Array) -> jax.Array:
    """lambda log(zeta(s) / d_pi(s)) estimated from the discriminator's logit."""
    return bonus_from_logits(config, logits(config, params, observations))


def bonus_from_logits(config: Config, logit: jax.Array) -> jax.Array:
    if config.bonus_form == "srpo_code":
        return config.bonus_weight * jnp.log(jnp.clip(logit, 0.1, 10.0))
    return config.bonus_weight * jnp.clip(logit, -config.logit_clip, config.logit_clip)


def discriminator_states(config: Config, batch: dict) -> jax.Array:
    """The real states D trains on this step (see `Config.discriminator_states`)."""
    if config.discriminator_states == "batch":
        return concat(batch["source"], batch["target"])["observations"]
    return concat(batch["discriminator_source"], batch["discriminator_target"])["observations"]


def update(config: Config, spec: Spec, state: State, batch: dict, key: jax.Array) -> tuple[State, dict]:
    module, backbone_config = _backbone(config)
    observations = concat(batch["source"], batch["target"])["observations"]
    # 1. the bonus from D before its update; on the batch's states this forward is also the loss's
    logit, logit_vjp = jax.vjp(lambda p: logits(config, p, observations), state.discriminator_params)
    extra = bonus_from_logits(config, logit)
    n_source = batch["source"]["rewards"].shape[0]
    augmented, metrics = {}, {}
    for name, part in (("source", extra[:n_source]), ("target", extra[n_source:])):
        augmented[name] = batch[name] | {"rewards": batch[name]["rewards"] + part}
        metrics[f"bonus_{name}"] = part.mean()
    states = discriminator_states(config, batch)
    actions = module.act(backbone_config, spec, state.backbone, states)  # the policy before its step
    # 2. the backbone on the augmented rewards
    backbone_state, backbone_metrics = module.update(backbone_config, spec, state.backbone, augmented, key)
    # 3. D on value labels from the updated critics
    values = jax.lax.stop_gradient(state_values(config, spec, backbone_state, states, actions))
    labels = value_labels(config, values)
    if config.discriminator_states == "batch":
        loss, logit_grad = jax.value_and_grad(loss_from_logits)(logit, labels)
        (grads,) = logit_vjp(logit_grad)
    else:
        loss, grads = jax.value_and_grad(lambda p: discriminator_loss(config, p, states, labels))(
            state.discriminator_params
        )
    params, opt = adam_step(
        _discriminator(config)[1], grads, state.discriminator_opt, state.discriminator_params
    )
    new_state = State(backbone=backbone_state, discriminator_params=params, discriminator_opt=opt)
    return new_state, metrics | {"discriminator_loss": loss} | backbone_metrics


def act(config: Config, spec: Spec, state: State, observations: jax.Array) -> jax.Array:
    module, backbone_config = _backbone(config)
    return module.act(backbone_config, spec, state.backbone, observations)
