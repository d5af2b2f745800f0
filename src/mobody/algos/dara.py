"""DARA (Liu, Zhang & Wang, "DARA: Dynamics-Aware Reward Augmentation in Offline RL", 2022).

IQL (ODRL form, `mobody.algos.iql`) on source + target data, with the source rewards
augmented by a dynamics gap estimated with two domain classifiers (spec `baselines.md` §5):

- q_SAS(domain | s, a, s') and q_SA(domain | s, a), 2-way MLPs (label 0 source, 1 target),
  trained every step with cross-entropy on a separate 128 + 128 draw whose inputs get
  N(0, 1) noise;
- delta_r = log q_SAS(trg) - log q_SA(trg) - log q_SAS(src) + log q_SA(src)
  (= log p_trg(s'|s,a) - log p_src(s'|s,a); the code's sign, the paper's text has a typo),
  clipped to [-10, 10]; source rewards become r + eta * delta_r, eta = 0.1.

DARA trains its classifiers alongside IQL, every step. `pretrain_classifiers` and
`delta_rewards` are the same classifiers trained on their own beforehand and delta_r of every
row of a buffer: MOBODY's static relabelling and REAG's dara transport use them.

Classifier forms (`classifier`): "logits" (default, the clean form: cross-entropy on logits,
delta_r from log-softmax); "odrl_2025" (ODRL: softmax inside the module, so training applies a
second softmax, and delta_r takes log of the softmax); "mobody" (the authors' copy: as
odrl_2025, plus one more softmax at reward time, which shrinks |delta_r|).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable
from typing import Literal

import flax.struct
import jax
import jax.numpy as jnp
import optax

from mobody.algos import iql
from mobody.algos.base import Spec, concat
from mobody.checks import Checked
from mobody.nets import MLP, adam_step

NAME = "dara"


@dataclasses.dataclass(frozen=True)
class Config(Checked):
    iql: iql.Config = iql.Config(temperature=iql.LOCOMOTION_TEMPERATURE)  # ODRL: 3.0 on Adroit too
    """The IQL learner."""
    eta: float = 0.1
    """Weight of delta_r on source rewards."""
    reward_clip: float = 10.0
    """delta_r is clipped to [-clip, clip]."""
    noise_std: float = 1.0
    """Std of the Gaussian noise on classifier inputs (training only)."""
    classifier_hidden_dims: tuple[int, ...] = (256, 256)
    """Hidden widths of both classifiers."""
    classifier_lr: float = 3e-4
    """Classifier learning rate (Adam)."""
    classifier: Literal["logits", "odrl_2025", "mobody"] = "logits"
    """Classifier form: clean logits, or the ODRL / MOBODY-copy double-softmax behaviour."""
    classifier_batch: int = 128
    """Rows per domain in the classifier's draw."""


class State(flax.struct.PyTreeNode):
    iql: iql.State
    sa_params: dict
    sas_params: dict
    classifier_opt: optax.OptState


def _classifiers(config: Config):
    hidden = config.classifier_hidden_dims
    return MLP(hidden, output_dim=2), MLP(hidden, output_dim=2), optax.adam(config.classifier_lr)


def draws(config: Config) -> dict:
    n = config.classifier_batch
    return iql.draws(config.iql) | {"classifier_source": ("source", n), "classifier_target": ("target", n)}


def init(config: Config, spec: Spec, key: jax.Array) -> State:
    sa, sas, tx = _classifiers(config)
    iql_key, sa_key, sas_key = jax.random.split(key, 3)
    sa_params = sa.init(sa_key, jnp.zeros((1, spec.obs_dim + spec.act_dim)))
    sas_params = sas.init(sas_key, jnp.zeros((1, 2 * spec.obs_dim + spec.act_dim)))
    return State(
        iql=iql.init(config.iql, spec, iql_key),
        sa_params=sa_params,
        sas_params=sas_params,
        classifier_opt=tx.init((sa_params, sas_params)),
    )


def _inputs(observations, actions, next_observations):
    sa = jnp.concatenate([observations, actions], -1)
    return sa, jnp.concatenate([sa, next_observations], -1)


def _training_log_probs(config: Config, logits: jax.Array) -> jax.Array:
    """What cross-entropy sees: log-softmax of the logits, or of softmax(logits) (ODRL module)."""
    if config.classifier == "logits":
        return jax.nn.log_softmax(logits)
    return jax.nn.log_softmax(jax.nn.softmax(logits))


def _reward_log_probs(config: Config, logits: jax.Array) -> jax.Array:
    if config.classifier == "logits":
        return jax.nn.log_softmax(logits)
    probs = jax.nn.softmax(logits)
    if config.classifier == "mobody":
        probs = jax.nn.softmax(probs)
    return jnp.log(probs + 1e-10)


def classifier_loss(
    config: Config, sa_params, sas_params, sa_in, sas_in, labels, weights: jax.Array | None = None
) -> jax.Array:
    """Cross-entropy of both classifiers on (noisy) inputs: CE_SAS + CE_SA, each the mean over
    the rows of nonzero `weight` (default: every row)."""
    sa, sas, _ = _classifiers(config)
    onehot = jax.nn.one_hot(labels, 2)
    weights = jnp.ones(labels.shape, jnp.float32) if weights is None else weights
    total = jnp.maximum(weights.sum(), 1.0)
    ce_sa = -(onehot * _training_log_probs(config, sa.apply(sa_params, sa_in))).sum(-1)
    ce_sas = -(onehot * _training_log_probs(config, sas.apply(sas_params, sas_in))).sum(-1)
    return (weights * ce_sa).sum() / total + (weights * ce_sas).sum() / total


def delta_reward(config: Config, state: State, observations, actions, next_observations) -> jax.Array:
    """delta_r = log p_trg(s'|s,a) - log p_src(s'|s,a) from the classifiers, clipped."""
    sa, sas, _ = _classifiers(config)
    sa_in, sas_in = _inputs(observations, actions, next_observations)
    return delta_from_logits(config, sa.apply(state.sa_params, sa_in), sas.apply(state.sas_params, sas_in))


def delta_from_logits(config: Config, sa_logits: jax.Array, sas_logits: jax.Array) -> jax.Array:
    """log q_SAS(trg) - log q_SA(trg) - log q_SAS(src) + log q_SA(src), clipped (label 1 = target)."""
    log_sa = _reward_log_probs(config, sa_logits)
    log_sas = _reward_log_probs(config, sas_logits)
    delta = log_sas[..., 1] - log_sa[..., 1] - log_sas[..., 0] + log_sa[..., 0]
    return jnp.clip(delta, -config.reward_clip, config.reward_clip)


def classifier_step(config: Config, state: State, source, target, key: jax.Array) -> tuple[State, dict]:
    _, _, tx = _classifiers(config)
    both = concat(source, target)
    sa_in, sas_in = _inputs(both["observations"], both["actions"], both["next_observations"])
    sa_key, sas_key = jax.random.split(key)
    sa_in = sa_in + config.noise_std * jax.random.normal(sa_key, sa_in.shape)
    sas_in = sas_in + config.noise_std * jax.random.normal(sas_key, sas_in.shape)
    labels = jnp.concatenate(
        [jnp.zeros(len(source["rewards"]), jnp.int32), jnp.ones(len(target["rewards"]), jnp.int32)]
    )
    # a terminal row whose next observation is a placeholder (= obs) would teach the classifiers
    # a transition that never happened: such rows do not count (both classifiers, so they see
    # the same (s, a) rows)
    missing = both.get("next_observation_missing")
    weights = None if missing is None else 1.0 - missing

    def loss_fn(params):
        return classifier_loss(config, params[0], params[1], sa_in, sas_in, labels, weights)

    params = (state.sa_params, state.sas_params)
    loss, grads = jax.value_and_grad(loss_fn)(params)
    (sa_params, sas_params), opt = adam_step(tx, grads, state.classifier_opt, params)
    return state.replace(sa_params=sa_params, sas_params=sas_params, classifier_opt=opt), {
        "classifier_loss": loss
    }


def update(config: Config, spec: Spec, state: State, batch: dict, key: jax.Array) -> tuple[State, dict]:
    state, classifier_metrics = classifier_step(
        config, state, batch["classifier_source"], batch["classifier_target"], key
    )
    source = batch["source"]
    delta = delta_reward(
        config, state, source["observations"], source["actions"], source["next_observations"]
    )
    source = source | {"rewards": source["rewards"] + config.eta * delta}
    rl_batch = concat(source, batch["target"])
    iql_state, advantage, value_metrics = iql.value_step(config.iql, spec, state.iql, rl_batch)
    iql_state, actor_metrics = iql.actor_step(config.iql, spec, iql_state, rl_batch, advantage)
    metrics = classifier_metrics | value_metrics | actor_metrics | {"delta_r": delta.mean()}
    return state.replace(iql=iql_state), metrics


def act(config: Config, spec: Spec, state: State, observations: jax.Array) -> jax.Array:
    return iql.act(config.iql, spec, state.iql, observations)


# --- the classifiers trained on their own, before a learner (MOBODY, REAG) ---


def _draw(buffer: dict, rows: int, key: jax.Array) -> dict:
    """`rows` uniformly drawn rows of every field (as `mobody.chunks.make_step` samples a draw)."""
    index = jax.random.randint(key, (rows,), 0, buffer["rewards"].shape[0])
    return {field: array[index] for field, array in buffer.items()}


def _step_keys(key: jax.Array, chunk: int | None) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(source rows, target rows, input noise) keys of one pretraining step (see the schedules of
    `pretrain_classifiers`)."""
    if chunk is None:
        source_key, target_key, noise_key = jax.random.split(key, 3)
    else:  # make_step's split: (sample, update), the sample key split per draw
        sample_key, noise_key = jax.random.split(key)
        source_key, target_key = jax.random.split(sample_key)
    return source_key, target_key, noise_key


def pretrain_classifiers(
    config: Config,
    spec: Spec,
    buffers: dict,
    steps: int,
    init_key: jax.Array,
    train_key: jax.Array,
    chunk: int | None = None,
    progress: Callable[[dict], None] | None = None,
) -> State:
    """DARA's classifiers (initialised as `init(config, spec, init_key)`) trained alone for `steps`
    `classifier_step`s, each on `classifier_batch` rows of `buffers["source"]` and as many of
    `buffers["target"]`. Two key schedules, each its caller's since it was written:

    - `chunk=None` (MOBODY's): one compiled scan; step i's key is `split(train_key, steps)[i]`,
      split in three (source rows, target rows, input noise);
    - `chunk=L` (REAG's): compiled chunks of L steps, the one from step `done` keyed
      `fold_in(train_key, done)` and split over its steps, each step's key split as
      `mobody.chunks.make_step` splits it (sample, update: the sample key split for the source
      and target rows, the update key the noise's); `progress` gets a line after each chunk.
    """
    classifiers = init(config, spec, init_key)
    n = config.classifier_batch
    buffers = {"source": buffers["source"], "target": buffers["target"]}

    @functools.partial(jax.jit, static_argnums=2)
    def train(classifiers, buffers, length: int, key):
        def body(classifiers, k):
            source_key, target_key, noise_key = _step_keys(k, chunk)
            source, target = _draw(buffers["source"], n, source_key), _draw(buffers["target"], n, target_key)
            return classifier_step(config, classifiers, source, target, noise_key)

        classifiers, metrics = jax.lax.scan(body, classifiers, jax.random.split(key, length))
        return classifiers, jax.tree.map(jnp.mean, metrics)

    if chunk is None:
        return train(classifiers, buffers, steps, train_key)[0]
    done, started = 0, time.perf_counter()
    while done < steps:
        length = min(chunk, steps - done)
        classifiers, metrics = train(classifiers, buffers, length, jax.random.fold_in(train_key, done))
        done += length
        if progress is not None:
            progress(
                {
                    "phase": "DARA classifiers",
                    "epoch": math.ceil(done / chunk),
                    "grad_steps": done,
                    "steps_per_second": done / max(time.perf_counter() - started, 1e-9),
                    "summary": f"classifier_loss {float(metrics['classifier_loss']):.4g}",
                }
            )
    return classifiers


def delta_rewards(config: Config, classifiers: State, rows: dict, block: int = 10_000) -> jax.Array:
    """delta_r (float32) of every row of a buffer (`observations`, `actions`, `next_observations`),
    jitted over blocks of `block` rows (a 1M-row dataset in bounded memory)."""

    @jax.jit
    def delta(observations, actions, next_observations):
        return delta_reward(config, classifiers, observations, actions, next_observations)

    fields = (rows["observations"], rows["actions"], rows["next_observations"])
    n = rows["observations"].shape[0]
    return jnp.concatenate([delta(*(a[i : i + block] for a in fields)) for i in range(0, n, block)])
