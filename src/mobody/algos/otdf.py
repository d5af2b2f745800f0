"""OTDF (Lyu et al., "Cross-Domain Offline Policy Adaptation with Optimal Transport and Dataset
Constraint", ICLR 2025) on source + target data (spec `newer-methods.md` §2; `dmksjfl/OTDF`).

1. Scores (the `scores` artifact, `mobody.optimal_transport`, once per data and OT config, no
   seed): entropic OT of each 10,000-row chunk of source [s, a, s'] against every target row,
   cosine cost, 100 Sinkhorn iterations; score_i = -sum_j P_ij c_ij.
2. The target-behaviour CVAE (the `cvae` artifact, `mobody.target_cvae`): fitted on target
   (s, a), 10,000 steps; frozen, attached to the state.
3. IQL (ODRL form, `mobody.algos.iql`), per step on 128 source + 128 target rows: the batch's
   source scores min-max normalised to c^ = (c - max c) / (max c - min c + 1e-8) in [-1, 0], the
   top k = floor(128 xi) kept (xi = 0.8: 102), their Q errors weighted by exp(c^), target rows by
   1; V unweighted; actor: advantage-weighted regression of tanh(mu) on a (sum over dims) minus
   lambda mean log p_hat(pi(s) | s) over the N kept + target states (lambda = 0.5, S = 10 latents,
   pi(s) a reparameterised sample of the tanh-Gaussian).

Departures and switches (rows of docs/fidelity.md):
- The reference multiplies its [N] BC term by the [N, 1] advantage weights: the [N, N] mean is
  mean(w) mean(BC), plain BC. Per-row weights by default; `actor_weighting="collapsed"`
  reproduces it.
- The reference's CVAE likelihood omits log p(z) - log q(z | s, a) (and - log S):
  `likelihood="decoder_only"` reproduces it; default the importance-weighted estimate.
- xi = 0.8 as the reference runs (its CLI default overrides the yaml's 0.25).
- An epsilon in the min-max normalisation (the reference divides by zero on equal scores).
- The OT scores in float32, chunk-size bias removed by default (`ot.chunk_mass`; see
  `mobody.optimal_transport`). Stored next observations (the reference's target loader rebuilds
  s' from the next row).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import flax.struct
import jax
import jax.numpy as jnp

from mobody.algos import iql
from mobody.algos.base import Spec, concat
from mobody.checks import Checked
from mobody.errors import MobodyError
from mobody.nets import sample_tanh_gaussian
from mobody.optimal_transport import OTConfig, ScoresArtifact
from mobody.target_cvae import TargetCVAE, TargetCVAEArtifact, TargetCVAEConfig, init_cvae

NAME = "otdf"
NORMALISATION_EPSILON = 1e-8
"""Added to max - min of the per-batch normalisations (equal scores would divide by zero)."""


@dataclasses.dataclass(frozen=True)
class Config(Checked):
    iql: iql.Config = iql.Config(temperature=iql.LOCOMOTION_TEMPERATURE)
    """The IQL learner (its source_batch / target_batch are the rows per step)."""
    keep_fraction: float = 0.8
    """xi: the share of each batch's source rows kept (top floor(source_batch xi) by score)."""
    reg_weight: float = 0.5
    """lambda: weight of -mean log p_hat(pi(s) | s) in the actor loss (reference: 0.5 gravity and
    morph, 0.1 kinematic)."""
    likelihood_samples: int = 10
    """S: latents of the CVAE likelihood estimate."""
    likelihood: Literal["importance", "decoder_only"] = "importance"
    """importance: BOSA's importance-weighted log p_hat; decoder_only: the reference's logsumexp of
    the decoder likelihoods alone (no prior, posterior or - log S)."""
    actor_weighting: Literal["per_row", "collapsed"] = "per_row"
    """per_row: each row's BC term weighted by its exp-advantage; collapsed: the reference's
    broadcast, mean(weights) x mean(BC)."""
    ot: OTConfig = OTConfig()
    """The transport scores."""
    cvae: TargetCVAEConfig = TargetCVAEConfig()
    """The target-behaviour CVAE."""
    cvae_seed: int = 0
    """Seed of the CVAE pretraining (cached per seed)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if kept_rows(self) < 1:
            raise MobodyError(
                f"otdf.keep_fraction {self.keep_fraction} keeps no source row of {self.iql.source_batch}"
            )


class State(flax.struct.PyTreeNode):
    iql: iql.State
    cvae: TargetCVAE
    """The pretrained target-behaviour CVAE, frozen (attached from the cached artifact)."""


def kept_rows(config) -> int:
    """k = floor(source_batch xi)."""
    return math.floor(config.iql.source_batch * config.keep_fraction + 1e-9)


def normalised(scores: jax.Array) -> jax.Array:
    """(c - max c) / (max c - min c + eps): the batch's scores in [-1, 0], its best at 0."""
    return (scores - scores.max()) / (scores.max() - scores.min() + NORMALISATION_EPSILON)


def draws(config: Config) -> dict:
    return iql.draws(config.iql)


def artifacts(config: Config) -> dict:
    return {"scores": ScoresArtifact(config.ot), "cvae": TargetCVAEArtifact(config.cvae, config.cvae_seed)}


def with_source_scores(buffers: dict, scores: jax.Array, name: str = "scores") -> dict:
    """The buffers with `scores` (one per source row) as the source buffer's `score`; untrained
    (empty) scores give every row 0."""
    n = buffers["source"]["rewards"].shape[0]
    if scores.shape[0] == 0:
        scores = jnp.zeros(n, jnp.float32)
    elif scores.shape[0] != n:
        raise MobodyError(f"{name} hold {scores.shape[0]} rows, the source data {n}")
    return dict(buffers) | {"source": dict(buffers["source"]) | {"score": scores}}


def setup(config: Config, spec: Spec, buffers: dict, models: dict, key: jax.Array) -> dict:
    return with_source_scores(buffers, models["scores"], "OTDF's transport scores")


def init(config: Config, spec: Spec, key: jax.Array) -> State:
    iql_key, cvae_key = jax.random.split(key)
    return State(
        iql.init(config.iql, spec, iql_key), init_cvae(config.cvae, spec.obs_dim, spec.act_dim, cvae_key)
    )


def attach(config: Config, spec: Spec, state: State, models: dict) -> State:
    return state.replace(cvae=models["cvae"])


# --- the per-step update ---


def filter_and_weigh(config: Config, source: dict, target: dict) -> tuple[dict, jax.Array]:
    """[kept source rows (the batch's top k by score); target rows] and their critic weights:
    exp(c^) on kept source rows, 1 on target rows."""
    top, kept = jax.lax.top_k(normalised(source["score"]), kept_rows(config))
    rows = concat({k: v[kept] for k, v in source.items()}, target)
    return rows, jnp.concatenate([jnp.exp(top), jnp.ones(target["rewards"].shape[0])])


def cvae_term(config, spec: Spec, cvae: TargetCVAE, observations: jax.Array, key: jax.Array):
    """extra_loss(actor params) for `iql.actor_step`: -lambda mean log p_hat(pi(s) | s) with pi(s)
    a reparameterised tanh-Gaussian sample (OTDF's and LoDADA's dataset constraint)."""
    actor = iql.actor_network(config.iql, spec)
    sample_key, latent_key = jax.random.split(key)

    def loss(params):
        mean, log_std = actor.apply(params, observations)
        actions, _ = sample_tanh_gaussian(mean, log_std, sample_key)
        log_p = cvae.log_likelihood(
            observations, actions, latent_key, config.likelihood_samples, config.likelihood == "importance"
        )
        return -config.reg_weight * log_p.mean(), {"target_log_likelihood": log_p.mean()}

    return loss


def weighted_iql_step(config, spec: Spec, state, rows: dict, weights: jax.Array, key: jax.Array):
    """The IQL step of OTDF and LoDADA: weighted Q, unweighted V, the actor with the CVAE term."""
    iql_state, advantage, value_metrics = iql.value_step(config.iql, spec, state.iql, rows, weights)
    iql_state, actor_metrics = iql.actor_step(
        config.iql,
        spec,
        iql_state,
        rows,
        advantage,
        collapse_weights=config.actor_weighting == "collapsed",
        extra_loss=cvae_term(config, spec, state.cvae, rows["observations"], key),
    )
    metrics = value_metrics | actor_metrics | {"critic_weight": weights.mean()}
    return state.replace(iql=iql_state), metrics


def update(config: Config, spec: Spec, state: State, batch: dict, key: jax.Array) -> tuple[State, dict]:
    rows, weights = filter_and_weigh(config, batch["source"], batch["target"])
    state, metrics = weighted_iql_step(config, spec, state, rows, weights, key)
    return state, metrics | {"source_score": batch["source"]["score"].mean()}


def act(config: Config, spec: Spec, state: State, observations: jax.Array) -> jax.Array:
    return iql.act(config.iql, spec, state.iql, observations)


def smoke(config: Config) -> Config:
    """Tiny networks, a few hundred CVAE steps (tests and smoke runs)."""
    return dataclasses.replace(
        config,
        iql=dataclasses.replace(config.iql, hidden_dims=(32, 32)),
        cvae=dataclasses.replace(config.cvae, hidden_dim=32, pretrain_steps=200),
    )
