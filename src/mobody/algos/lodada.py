"""LoDADA (Xia, Yang & Xu, 2026, arXiv 2602.21072) on source + target data (spec
`newer-methods.md` §3; `panxulab/LoDADA`).

1. The source filter (the `filter` artifact, `mobody.algos.lodada_filter`): KMeans over the target
   next states, a domain classifier per cluster, per-row divergences d; the source rows kept once,
   at the dataset level, 90/80/70% by the cluster's divergence tier.
2. The target-behaviour CVAE (the `cvae` artifact, `mobody.target_cvae`), as OTDF's.
3. IQL (ODRL form), per step on 128 kept source rows + 128 target rows, all of them: the batch's
   d min-max normalised, d^ = (d - max d) / (max d - min d + 1e-8) in [-1, 0]; source critic
   weights exp(-alpha (d^ + 1)) in [e^-alpha, 1], target 1; V unweighted; the actor as OTDF's
   (`otdf.weighted_iql_step`): AWR minus lambda mean log p_hat(pi(s) | s).

Per-task K, lambda, alpha, delta from the reference's 32 gravity/friction configs (`TASK_SETTINGS`;
other tasks: `DEFAULT_SETTINGS`), filled in by `for_task` where not given.

Departures and switches (rows of docs/fidelity.md):
- The reference's weights are exp(-alpha d^) in [1, e^alpha]: source rows outweigh target rows by
  up to e^alpha. Default: the same relative weights, at most 1; `weight_range="reference"`.
- The actor's [N] x [N, 1] broadcast (`actor_weighting="collapsed"`) and its CVAE estimate
  (`likelihood="decoder_only"`), as in OTDF.
- An epsilon in the normalisation (the reference divides by zero on equal d).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp

from mobody.algos import iql, otdf
from mobody.algos.base import Spec, concat
from mobody.algos.lodada_filter import FilterArtifact, FilterConfig
from mobody.checks import Checked
from mobody.errors import MobodyError
from mobody.target_cvae import TargetCVAEArtifact, TargetCVAEConfig, init_cvae

NAME = "lodada"

# (K, lambda, alpha, delta) per task: panxulab/LoDADA@c5d915a configs/mujoco_gravity_friction
TASK_SETTINGS: dict[str, tuple[int, float, float, float]] = {
    "halfcheetah-gravity-0.1": (50, 1.0, 1.0, 5.0), "halfcheetah-gravity-0.5": (30, 0.5, 1.0, 1.5),
    "halfcheetah-gravity-2.0": (30, 0.1, 3.0, 1.5), "halfcheetah-gravity-5.0": (20, 1.0, 1.0, 1.5),
    "halfcheetah-friction-0.1": (30, 0.1, 1.0, 1.5), "halfcheetah-friction-0.5": (30, 0.1, 1.0, 1.5),
    "halfcheetah-friction-2.0": (50, 0.1, 1.0, 1.5), "halfcheetah-friction-5.0": (50, 0.1, 1.0, 1.5),
    "hopper-gravity-0.1": (50, 0.1, 1.0, 5.0), "hopper-gravity-0.5": (50, 1.0, 1.0, 1.5),
    "hopper-gravity-2.0": (50, 1.0, 1.0, 1.5), "hopper-gravity-5.0": (30, 1.0, 1.0, 5.0),
    "hopper-friction-0.1": (30, 0.5, 1.0, 1.5), "hopper-friction-0.5": (50, 0.1, 1.0, 1.5),
    "hopper-friction-2.0": (30, 1.0, 3.0, 5.0), "hopper-friction-5.0": (50, 1.0, 1.0, 5.0),
    "walker2d-gravity-0.1": (30, 2.0, 1.0, 5.0), "walker2d-gravity-0.5": (30, 0.5, 1.0, 1.5),
    "walker2d-gravity-2.0": (50, 0.5, 1.0, 1.5), "walker2d-gravity-5.0": (50, 0.5, 1.0, 1.5),
    "walker2d-friction-0.1": (50, 0.5, 1.0, 1.5), "walker2d-friction-0.5": (50, 0.1, 1.0, 1.5),
    "walker2d-friction-2.0": (30, 0.1, 1.0, 1.5), "walker2d-friction-5.0": (50, 0.1, 1.0, 1.5),
    "ant-gravity-0.1": (50, 0.5, 1.0, 5.0), "ant-gravity-0.5": (50, 0.5, 1.0, 1.5),
    "ant-gravity-2.0": (50, 0.1, 1.0, 1.5), "ant-gravity-5.0": (30, 0.5, 1.0, 1.5),
    "ant-friction-0.1": (30, 0.1, 1.0, 1.5), "ant-friction-0.5": (30, 0.1, 1.0, 1.5),
    "ant-friction-2.0": (30, 1.0, 1.0, 1.5), "ant-friction-5.0": (50, 1.0, 3.0, 1.5),
}  # fmt: skip
DEFAULT_SETTINGS = (50, 0.1, 1.0, 1.5)
"""(K, lambda, alpha, delta) of a task the reference has no config for (its most common values)."""


@dataclasses.dataclass(frozen=True)
class Config(Checked):
    iql: iql.Config = iql.Config(temperature=iql.LOCOMOTION_TEMPERATURE)
    """The IQL learner (its source_batch / target_batch are the rows per step)."""
    clusters: int | None = None
    """K: KMeans clusters of the target next states (default: the task's, `TASK_SETTINGS`)."""
    reg_weight: float | None = None
    """lambda: weight of -mean log p_hat(pi(s) | s) in the actor loss (default: the task's)."""
    divergence_weight: float | None = None
    """alpha: source critic weights exp(-alpha (d^ + 1)) (default: the task's)."""
    diameter_threshold: float | None = None
    """delta: the radius drop of the filter (default: the task's)."""
    weight_range: Literal["at_most_one", "reference"] = "at_most_one"
    """at_most_one: source weights in [e^-alpha, 1]; reference: exp(-alpha d^) in [1, e^alpha]."""
    likelihood_samples: int = 10
    """S: latents of the CVAE likelihood estimate."""
    likelihood: Literal["importance", "decoder_only"] = "importance"
    """importance: BOSA's importance-weighted log p_hat; decoder_only: the reference's estimate."""
    actor_weighting: Literal["per_row", "collapsed"] = "per_row"
    """per_row: each row's BC term weighted; collapsed: the reference's broadcast."""
    filter: FilterConfig = FilterConfig()
    """The source filter (its clusters and diameter_threshold are replaced by the fields above)."""
    filter_seed: int = 0
    """Seed of the classifiers' initialisation and draws (cached per seed)."""
    cvae: TargetCVAEConfig = TargetCVAEConfig()
    """The target-behaviour CVAE."""
    cvae_seed: int = 0
    """Seed of the CVAE pretraining (cached per seed)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if (self.filter.clusters, self.filter.diameter_threshold) != (
            FilterConfig.clusters,
            FilterConfig.diameter_threshold,
        ):
            raise MobodyError("set LoDADA's K and delta as lodada.clusters and lodada.diameter_threshold")
        for name in ("reg_weight", "divergence_weight", "diameter_threshold"):
            value = getattr(self, name)
            if value is not None and value < 0:
                raise MobodyError(f"lodada.{name} must not be negative, not {value}")


State = otdf.State


def settings(config: Config) -> tuple[int, float, float, float]:
    """(K, lambda, alpha, delta): the given ones, else `DEFAULT_SETTINGS`'."""
    given = (config.clusters, config.reg_weight, config.divergence_weight, config.diameter_threshold)
    return tuple(d if g is None else g for g, d in zip(given, DEFAULT_SETTINGS, strict=True))


def for_task(config: Config, task: str) -> Config:
    """The task's K, lambda, alpha, delta where not given."""
    task_values = TASK_SETTINGS.get(task, DEFAULT_SETTINGS)
    names = ("clusters", "reg_weight", "divergence_weight", "diameter_threshold")
    return dataclasses.replace(
        config,
        **{
            n: v if getattr(config, n) is None else getattr(config, n)
            for n, v in zip(names, task_values, strict=True)
        },
    )


def filter_config(config: Config) -> FilterConfig:
    clusters, _, _, delta = settings(config)
    return dataclasses.replace(config.filter, clusters=clusters, diameter_threshold=delta)


def draws(config: Config) -> dict:
    return iql.draws(config.iql)


def artifacts(config: Config) -> dict:
    return {
        "filter": FilterArtifact(filter_config(config), config.filter_seed),
        "cvae": TargetCVAEArtifact(config.cvae, config.cvae_seed),
    }


def setup(config: Config, spec: Spec, buffers: dict, models: dict, key: jax.Array) -> dict:
    """The kept source rows only, each with its divergence as `score` (untrained: every row, 0)."""
    kept = models["filter"]
    if kept["index"].shape[0] == 0:
        return otdf.with_source_scores(buffers, kept["divergence"], "LoDADA's divergences")
    n = buffers["source"]["rewards"].shape[0]
    if int(kept["index"].max()) >= n:
        raise MobodyError(f"LoDADA's filter keeps row {int(kept['index'].max())} of a source of {n} rows")
    source = {k: v[kept["index"]] for k, v in buffers["source"].items()}
    return dict(buffers) | {"source": source | {"score": kept["divergence"]}}


def init(config: Config, spec: Spec, key: jax.Array) -> State:
    iql_key, cvae_key = jax.random.split(key)
    return State(
        iql.init(config.iql, spec, iql_key), init_cvae(config.cvae, spec.obs_dim, spec.act_dim, cvae_key)
    )


def attach(config: Config, spec: Spec, state: State, models: dict) -> State:
    return state.replace(cvae=models["cvae"])


# --- the per-step update ---


def critic_weights(config: Config, divergence: jax.Array, target_rows: int) -> jax.Array:
    """[source weights; target weights (1)]: exp(-alpha (d^ + 1)), or the reference's exp(-alpha d^)."""
    alpha = settings(config)[2]
    d_hat = otdf.normalised(divergence)
    shift = 1.0 if config.weight_range == "at_most_one" else 0.0
    return jnp.concatenate([jnp.exp(-alpha * (d_hat + shift)), jnp.ones(target_rows)])


def _actor_config(config: Config) -> otdf.Config:
    """What `otdf.weighted_iql_step` reads, with the resolved lambda."""
    return otdf.Config(
        iql=config.iql,
        reg_weight=settings(config)[1],
        likelihood_samples=config.likelihood_samples,
        likelihood=config.likelihood,
        actor_weighting=config.actor_weighting,
    )


def update(config: Config, spec: Spec, state: State, batch: dict, key: jax.Array) -> tuple[State, dict]:
    source, target = batch["source"], batch["target"]
    weights = critic_weights(config, source["score"], target["rewards"].shape[0])
    state, metrics = otdf.weighted_iql_step(
        _actor_config(config), spec, state, concat(source, target), weights, key
    )
    return state, metrics | {"divergence": source["score"].mean()}


def act(config: Config, spec: Spec, state: State, observations: jax.Array) -> jax.Array:
    return iql.act(config.iql, spec, state.iql, observations)


def smoke(config: Config) -> Config:
    """Tiny networks, few clusters and epochs, a few hundred CVAE steps (tests and smoke runs)."""
    tiny_filter = dataclasses.replace(
        config.filter, classifier_hidden_dims=(32, 32), classifier_epochs=5, kmeans_init=2
    )
    return dataclasses.replace(
        config,
        iql=dataclasses.replace(config.iql, hidden_dims=(32, 32)),
        clusters=5 if config.clusters is None else config.clusters,
        filter=tiny_filter,
        cvae=dataclasses.replace(config.cvae, hidden_dim=32, pretrain_steps=200),
    )
