"""SRPO (Xue et al., "State Regularized Policy Optimization on Data with Dynamics Shift", NeurIPS 2023).

SRPO regularises the policy's state distribution towards the high-value states pooled across
dynamics: max E[sum_t gamma^t (r + lambda log zeta(s_t) / d_pi(s_t))], with the density ratio
from a discriminator, zeta / d_pi ~ D / (1 - D), i.e. log-ratio = logit D(s) (spec `baselines.md`
§7, paper appendix "SRPO"). The official code sits on MAPLE; the MOBODY paper does not say which
backbone its ODRL runs used, so this follows the spec's recommendation, per step:

1. Discriminator D(s): MLP 3 x 256, logit output, Adam 1e-3, trained on a separate draw of real
   states (128 source + 128 target). Each state is scored with min_i Q_i(s, pi(s)) of the
   backbone's current critics and the policy's mean action for *the same states* (the official
   code pairs them with another batch's actions); the lowest half (`low_value_fraction`) is
   labelled 0 (low value), the rest 1; loss = BCE on the low half + BCE on the high half.
2. The reward bonus lambda * clip(logit D(s), -2.3, 2.3), lambda = 0.1, on every reward of the
   training batch (source and target), from the current state s and the just-updated D.
   `bonus_form="srpo_code"` gives the official code's lambda * log(clip(logit, 0.1, 10)).
3. One update of the backbone on the augmented batch: ODRL's IQL (`mobody.algos.iql`: tau 0.7,
   beta 3, 128 + 128 rows) by default, or TD3-BC (`backbone="td3bc"`).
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
    discriminator_batch: int = 128
    """Rows per domain in the discriminator's draw of real states."""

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


def state_values(config: Config, spec: Spec, backbone_state, observations: jax.Array) -> jax.Array:
    """min_i Q_i(s, pi(s)) with the policy's deterministic (mean) action for the same states."""
    module, backbone_config = _backbone(config)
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
    logit = logits(config, params, observations)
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


def discriminator_step(config: Config, spec: Spec, state: State, source, target) -> tuple[State, dict]:
    _, tx = _discriminator(config)
    observations = concat(source, target)["observations"]
    values = jax.lax.stop_gradient(state_values(config, spec, state.backbone, observations))
    labels = value_labels(config, values)
    loss, grads = jax.value_and_grad(lambda p: discriminator_loss(config, p, observations, labels))(
        state.discriminator_params
    )
    params, opt = adam_step(tx, grads, state.discriminator_opt, state.discriminator_params)
    return state.replace(discriminator_params=params, discriminator_opt=opt), {"discriminator_loss": loss}


def update(config: Config, spec: Spec, state: State, batch: dict, key: jax.Array) -> tuple[State, dict]:
    module, backbone_config = _backbone(config)
    state, metrics = discriminator_step(
        config, spec, state, batch["discriminator_source"], batch["discriminator_target"]
    )
    augmented = {}
    for name in ("source", "target"):
        rows = batch[name]
        extra = bonus(config, state.discriminator_params, rows["observations"])
        augmented[name] = rows | {"rewards": rows["rewards"] + extra}
        metrics[f"bonus_{name}"] = extra.mean()
    backbone_state, backbone_metrics = module.update(backbone_config, spec, state.backbone, augmented, key)
    return state.replace(backbone=backbone_state), metrics | backbone_metrics


def act(config: Config, spec: Spec, state: State, observations: jax.Array) -> jax.Array:
    module, backbone_config = _backbone(config)
    return module.act(backbone_config, spec, state.backbone, observations)
