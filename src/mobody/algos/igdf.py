"""IGDF (Wen et al., "Contrastive Representation for Data Filtering in Cross-Domain Offline RL",
ICML 2024) on source + target data, in ODRL's offline-offline form (spec `newer-methods.md` §1).

1. Pretraining (the `encoders` artifact, trained once per config, data and `encoder_seed`, cached):
   phi(s, a): (|S| + |A|) -> 256 -> 256 -> 64 and psi(s'): |S| -> 256 -> 256 -> 64; each step draws
   128 target rows and the next observations of 127 source rows; the logits of target row i are
   [phi_i . psi(s'_i), phi_i . psi(s'_src,1..127)] (128 x 128), the label 1 in column 0, and the
   loss is the binary cross-entropy over all entries; 7,000 Adam steps, lr 3e-4. psi runs once on
   the 127 unique negatives (the reference expands them per row: the same loss, 128x the cost).
2. Scores: h = cos(phi(s, a), psi(s')) of every source row, once in `setup` with the frozen
   encoders (the reference scores each sampled batch with the same frozen network: equal).
   Training uses raw dot products and scoring the cosine, as both references do.
3. IQL (ODRL form, `mobody.algos.iql`), per step on 128 source + 128 target rows: the source rows
   with the top k = floor(128 xi) scores of the batch are kept (xi = 0.75: 96), their Q-regression
   errors weighted by exp(alpha h) (alpha = 1), target rows by 1; V and actor losses unweighted.

Departures and switches (rows of docs/fidelity.md):
- ODRL's IGDF never calls its pretraining (its filter runs on a random network): pretraining
  runs here; `odrl_skip_pretraining` reproduces the random encoders.
- The authors' critic weights collapse to their batch mean (an [N, 1] x [N] broadcast):
  `critic_weighting="collapsed"` reproduces that; the default weights each row (ODRL).
- Pretraining draws only rows with a real next observation (a terminal row's placeholder is no
  transition to contrast).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from mobody.algos import iql
from mobody.algos.base import Spec, concat
from mobody.artifacts import Progress, train_in_chunks
from mobody.checks import Checked
from mobody.data.dataset import Dataset
from mobody.errors import MobodyError
from mobody.model_files import pair_model_path, read_model, write_model
from mobody.nets import MLP, adam_step

NAME = "igdf"
CACHE_FORMAT = 1
"""Part of the encoders' cache key: bump when a code change alters what pretraining produces."""


@dataclasses.dataclass(frozen=True)
class EncoderConfig(Checked):
    """What determines the contrastive encoders (the `encoders` artifact)."""

    hidden_dims: tuple[int, ...] = (256, 256)
    """Hidden widths of phi(s, a) and psi(s')."""
    repr_dim: int = 64
    """Representation size of both encoders."""
    pretrain_steps: int = 7_000
    """Contrastive pretraining steps (0: the random encoders ODRL's filter runs on)."""
    batch: int = 128
    """Target rows per pretraining step (their own next observation is the positive; batch - 1
    source next observations are the negatives)."""
    lr: float = 3e-4
    """Adam learning rate of the pretraining."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.batch < 2:
            raise MobodyError("igdf.encoder.batch must be at least 2 (one positive, one negative)")


@dataclasses.dataclass(frozen=True)
class Config(Checked):
    iql: iql.Config = iql.Config(temperature=iql.LOCOMOTION_TEMPERATURE)  # ODRL's IGDF: 3.0
    """The IQL learner (its source_batch / target_batch are the rows per step)."""
    keep_fraction: float = 0.75
    """xi: the share of each batch's source rows kept (the top floor(source_batch xi) by score)."""
    importance_weight: float = 1.0
    """alpha: kept source rows weigh exp(alpha h) in the critic loss."""
    critic_weighting: Literal["per_row", "collapsed"] = "per_row"
    """per_row: each row's Q error weighted (ODRL); collapsed: every row by the batch's mean
    weight (the authors' broadcast bug, which leaves only the filter)."""
    odrl_skip_pretraining: bool = False
    """Score with randomly initialised encoders, as ODRL's IGDF does (it never pretrains them)."""
    encoder: EncoderConfig = EncoderConfig()
    """The contrastive encoders."""
    encoder_seed: int = 0
    """Seed of the encoders' initialisation and pretraining (cached per seed)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if kept_rows(self) < 1:
            raise MobodyError(
                f"igdf.keep_fraction {self.keep_fraction} keeps no source row of {self.iql.source_batch}"
                " (0 < keep_fraction <= 1, at least one row)"
            )


def kept_rows(config: Config) -> int:
    """k = floor(source_batch xi): source rows kept per step."""
    return math.floor(config.iql.source_batch * config.keep_fraction + 1e-9)


def encoder_config(config: Config) -> EncoderConfig:
    """The encoders actually used (ODRL's skipped pretraining: 0 steps)."""
    return (
        dataclasses.replace(config.encoder, pretrain_steps=0)
        if config.odrl_skip_pretraining
        else config.encoder
    )


State = iql.State


# --- the contrastive encoders (an artifact) ---


class Encoders(flax.struct.PyTreeNode):
    """phi(s, a) and psi(s') parameters, frozen after pretraining."""

    sa_params: dict
    next_params: dict
    config: EncoderConfig = flax.struct.field(pytree_node=False)

    def embed(self, observations, actions, next_observations) -> tuple[jax.Array, jax.Array]:
        phi, psi = _encoder_nets(self.config)
        sa = jnp.concatenate([observations, actions], -1)
        return phi.apply(self.sa_params, sa), psi.apply(self.next_params, next_observations)


def _encoder_nets(config: EncoderConfig) -> tuple[MLP, MLP]:
    return MLP(config.hidden_dims, config.repr_dim), MLP(config.hidden_dims, config.repr_dim)


def init_encoders(config: EncoderConfig, obs_dim: int, act_dim: int, key: jax.Array) -> Encoders:
    phi, psi = _encoder_nets(config)
    sa_key, next_key = jax.random.split(key)
    return Encoders(
        phi.init(sa_key, jnp.zeros((1, obs_dim + act_dim))),
        psi.init(next_key, jnp.zeros((1, obs_dim))),
        config,
    )


def contrastive_logits(encoders: Encoders, target: dict, negatives: jax.Array) -> jax.Array:
    """(B, 1 + M): column 0 phi(s_i, a_i) . psi(s'_i), then phi(s_i, a_i) . psi(negative_j)."""
    phi, psi = _encoder_nets(encoders.config)
    sa = jnp.concatenate([target["observations"], target["actions"]], -1)
    anchor = phi.apply(encoders.sa_params, sa)
    positive = psi.apply(encoders.next_params, target["next_observations"])
    negative = psi.apply(encoders.next_params, negatives)
    return jnp.concatenate([(anchor * positive).sum(-1, keepdims=True), anchor @ negative.T], -1)


def contrastive_loss(encoders: Encoders, target: dict, negatives: jax.Array) -> jax.Array:
    """Binary cross-entropy with logits, label 1 in column 0, the mean over every entry."""
    logits = contrastive_logits(encoders, target, negatives)
    labels = jnp.zeros_like(logits).at[:, 0].set(1.0)
    return optax.sigmoid_binary_cross_entropy(logits, labels).mean()


def scores(encoders: Encoders, observations, actions, next_observations) -> jax.Array:
    """h = cos(phi(s, a), psi(s')) per row."""
    phi, psi = encoders.embed(observations, actions, next_observations)
    norms = jnp.linalg.norm(phi, axis=-1) * jnp.linalg.norm(psi, axis=-1)
    return (phi * psi).sum(-1) / jnp.maximum(norms, 1e-8)


def block_scores(encoders: Encoders, rows: dict, block: int = 10_000) -> jax.Array:
    """`scores` of every row of a buffer, jitted over blocks (a 1M-row dataset in bounded memory)."""
    score = jax.jit(scores)
    fields = (rows["observations"], rows["actions"], rows["next_observations"])
    n = rows["observations"].shape[0]
    return jnp.concatenate([score(encoders, *(a[i : i + block] for a in fields)) for i in range(0, n, block)])


def _real_rows(dataset: Dataset) -> dict:
    usable = np.flatnonzero(~dataset.next_observation_missing)
    return {
        f: jnp.asarray(getattr(dataset, f)[usable]) for f in ("observations", "actions", "next_observations")
    }


def check_data(source: Dataset, target: Dataset) -> None:
    if source.obs_dim != target.obs_dim or source.act_dim != target.act_dim:
        raise MobodyError("IGDF's encoders need source and target data of the same dims")
    if np.all(source.next_observation_missing) or np.all(target.next_observation_missing):
        raise MobodyError("IGDF's encoders need rows with a real next observation in both datasets")


@functools.partial(jax.jit, static_argnums=0)
def _pretrain_chunk(config: EncoderConfig, data: dict, state: tuple, keys: jax.Array):
    tx = optax.adam(config.lr)

    def body(state, key):
        encoders, opt = state
        target_key, source_key = jax.random.split(key)
        t = jax.random.randint(target_key, (config.batch,), 0, data["target"]["observations"].shape[0])
        s = jax.random.randint(source_key, (config.batch - 1,), 0, data["source"]["observations"].shape[0])
        target = {k: v[t] for k, v in data["target"].items()}
        negatives = data["source"]["next_observations"][s]
        loss, grads = jax.value_and_grad(contrastive_loss)(encoders, target, negatives)
        encoders, opt = adam_step(tx, grads, opt, encoders)
        return (encoders, opt), loss

    state, losses = jax.lax.scan(body, state, keys)
    return state, {"contrastive_loss": losses.mean()}


def pretrain(
    config: EncoderConfig, source: Dataset, target: Dataset, seed: int, progress: Progress | None = None
) -> tuple[Encoders, dict]:
    """The encoders after `config.pretrain_steps` contrastive steps, and the last chunk's mean loss."""
    check_data(source, target)
    data = {"source": _real_rows(source), "target": _real_rows(target)}
    init_key, train_key = jax.random.split(jax.random.PRNGKey(seed))
    encoders = init_encoders(config, target.obs_dim, target.act_dim, init_key)
    state = (encoders, optax.adam(config.lr).init(encoders))
    state, summary = train_in_chunks(
        lambda state, keys: _pretrain_chunk(config, data, state, keys),
        state, config.pretrain_steps, train_key, "IGDF encoders", progress,
    )  # fmt: skip
    return state[0], summary


@dataclasses.dataclass(frozen=True)
class EncoderArtifact:
    """IGDF's contrastive encoders on the run's `source` and `target` datasets."""

    config: EncoderConfig
    seed: int = 0
    label: str = "IGDF encoders"

    def cache_path(self, datasets: Mapping[str, Dataset]) -> Path:
        return pair_model_path(
            "igdf-encoders", CACHE_FORMAT, dataclasses.asdict(self.config), datasets, int(self.seed)
        )

    def check(self, datasets: Mapping[str, Dataset]) -> None:
        check_data(datasets["source"], datasets["target"])

    def train(self, datasets: Mapping[str, Dataset], progress: Progress | None = None):
        return pretrain(self.config, datasets["source"], datasets["target"], self.seed, progress)

    def save(self, path: Path, trained: tuple[Encoders, dict]) -> None:
        encoders, summary = trained
        write_model(path, CACHE_FORMAT, summary, {"sa": encoders.sa_params, "next": encoders.next_params})

    def load(self, path: Path) -> tuple[Encoders, dict]:
        summary, arrays = read_model(path, CACHE_FORMAT)
        return Encoders(arrays["sa"], arrays["next"], self.config), summary

    def model(self, trained: tuple[Encoders, dict]) -> Encoders:
        return trained[0]

    def untrained(self, obs_dim: int, act_dim: int, key: jax.Array) -> Encoders:
        return init_encoders(self.config, obs_dim, act_dim, key)


# --- setup ---


def draws(config: Config) -> dict:
    return iql.draws(config.iql)


def artifacts(config: Config) -> dict:
    return {"encoders": EncoderArtifact(encoder_config(config), config.encoder_seed)}


def setup(config: Config, spec: Spec, buffers: dict, models: dict, key: jax.Array) -> dict:
    """The score h of every source row (the frozen encoders), as the source buffer's `score`."""
    source = dict(buffers["source"]) | {"score": block_scores(models["encoders"], buffers["source"])}
    return dict(buffers) | {"source": source}


def init(config: Config, spec: Spec, key: jax.Array) -> State:
    return iql.init(config.iql, spec, key)


# --- the per-step update ---


def filter_and_weigh(config: Config, source: dict, target: dict) -> tuple[dict, jax.Array]:
    """[kept source rows (the batch's top k by score); target rows] and their critic weights:
    exp(alpha h) on kept source rows, 1 on target rows (all rows the batch mean when collapsed)."""
    score, kept = jax.lax.top_k(source["score"], kept_rows(config))
    rows = concat({k: v[kept] for k, v in source.items()}, target)
    weights = jnp.concatenate(
        [jnp.exp(config.importance_weight * score), jnp.ones(target["rewards"].shape[0])]
    )
    if config.critic_weighting == "collapsed":
        weights = jnp.full_like(weights, weights.mean())
    return rows, weights


def update(config: Config, spec: Spec, state: State, batch: dict, key: jax.Array) -> tuple[State, dict]:
    del key  # deterministic given the batch
    rows, weights = filter_and_weigh(config, batch["source"], batch["target"])
    state, advantage, value_metrics = iql.value_step(config.iql, spec, state, rows, weights)
    state, actor_metrics = iql.actor_step(config.iql, spec, state, rows, advantage)
    kept_score = jax.lax.top_k(batch["source"]["score"], kept_rows(config))[0]
    metrics = {"source_score": batch["source"]["score"].mean(), "kept_score": kept_score.mean()}
    return state, value_metrics | actor_metrics | metrics | {"critic_weight": weights.mean()}


def act(config: Config, spec: Spec, state: State, observations: jax.Array) -> jax.Array:
    return iql.act(config.iql, spec, state, observations)


def smoke(config: Config) -> Config:
    """Tiny networks and a few hundred pretraining steps (tests and smoke runs)."""
    tiny = dataclasses.replace(config.encoder, hidden_dims=(32, 32), repr_dim=16, pretrain_steps=200)
    return dataclasses.replace(
        config, iql=dataclasses.replace(config.iql, hidden_dims=(32, 32)), encoder=tiny
    )
