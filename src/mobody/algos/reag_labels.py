"""REAG's return labels (the `returns` artifact of `mobody.algos.reag`): each dataset's episodes
and returns-to-go, the source ones moved to the target domain by the chosen `transport` (see
`mobody.algos.reag`'s module doc): the CQL critics of mv / mean_shift and their unit conversion,
DARA's classifiers of the dara transport (`mobody.algos.dara.pretrain_classifiers`), the label
file's cache identity. Computed once before training, cached per config, datasets and seed.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from mobody.algos import cql, dara
from mobody.algos.base import Spec
from mobody.checks import Checked
from mobody.chunks import buffers_from, make_chunk
from mobody.data.dataset import Dataset
from mobody.envs.robots import EPISODE_STEPS
from mobody.errors import MobodyError
from mobody.model_files import pair_model_path, read_model, write_model

CACHE_FORMAT = 2
"""Part of the cache key: 2 since the unit conversion reads each episode's length from the data."""


@dataclasses.dataclass(frozen=True)
class ReturnConfig(Checked):
    """What determines the return labels (the `returns` artifact): the transport and its models."""

    transport: Literal["mv", "mean_shift", "global_mv", "dara", "none"] = "mv"
    """How source returns-to-go are moved to the target domain (see the module doc)."""
    cql: cql.Config = cql.Config(domain="source")
    """The critics (OfflineRL-Kit CQL, 256 rows per step from one dataset; `domain` is set per
    critic)."""
    source_critic_steps: int = 1_000_000
    """CQL steps of the source critic."""
    target_critic_steps: int = 100_000
    """CQL steps of the target critic at most (it stops early)."""
    critic_eval_every: int = 2_000
    """Steps between the target critic's holdout checks."""
    critic_patience: int = 5
    """Holdout checks without improvement before the target critic stops (the best is kept)."""
    holdout_fraction: float = 0.1
    """Target rows held out for the target critic's early stopping."""
    dara: dara.Config = dara.Config()
    """DARA's classifiers and eta (transport dara)."""
    dara_steps: int = 100_000
    """Classifier steps of the dara transport."""
    episode_len: int | None = None
    """Episode length of the task (the timestep embedding's range). None: the task's own, filled
    in when the run starts (1000; Adroit 200). The labels do not depend on it: the critics' unit
    conversion reads each episode's length from the data."""


def episode_length(returns: ReturnConfig) -> int:
    """The resolved episode length (`for_task`); 1000 where no task resolved it (benchmarks)."""
    return EPISODE_STEPS if returns.episode_len is None else returns.episode_len


# --- episodes and returns ---


def episode_index(terminals: np.ndarray, timeouts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(episode_last, timestep) per row: the index of the last row of the row's episode, and the
    row's step within its episode. An episode ends at a terminal or timeout row, and at the last
    row of the data (the target's incomplete last episode)."""
    n = len(terminals)
    ends = np.asarray(terminals, bool) | np.asarray(timeouts, bool)
    ends[-1] = True
    end_index = np.where(ends, np.arange(n), n)
    episode_last = np.minimum.accumulate(end_index[::-1])[::-1]
    starts = np.concatenate([[True], ends[:-1]])
    first = np.maximum.accumulate(np.where(starts, np.arange(n), 0))
    return episode_last.astype(np.int32), (np.arange(n) - first).astype(np.int32)


def returns_to_go(rewards: np.ndarray, episode_last: np.ndarray) -> np.ndarray:
    """The undiscounted sum of each row's rewards to its episode's end (float64 sums)."""
    rewards = np.asarray(rewards, np.float64)
    suffix = np.concatenate([np.cumsum(rewards[::-1])[::-1], [0.0]])
    return suffix[: len(rewards)] - suffix[episode_last + 1]


def horizons(terminals: np.ndarray, episode_last: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(steps, terminates) per row: the rows from it to its episode's last row, both counted (the
    steps its return-to-go sums), and whether that episode ends in a terminal row."""
    steps = np.asarray(episode_last, np.int64) - np.arange(len(episode_last)) + 1
    return steps.astype(np.float64), np.asarray(terminals, bool)[episode_last]


def as_return(q: np.ndarray, steps: np.ndarray, terminates: np.ndarray, discount: float) -> np.ndarray:
    """A discounted value read as the undiscounted return over the `steps` h its episode has left in
    the data (exact for a constant reward rate r): an episode that ends in a terminal row has a
    value truncated there, Q = r (1 - gamma^h) / (1 - gamma), so Q h (1 - gamma) / (1 - gamma^h);
    one cut by a time limit or the data's end is bootstrapped through the cut (the critics never
    see it), Q = r / (1 - gamma), so Q h (1 - gamma)."""
    h = np.maximum(np.asarray(steps, np.float64), 1.0)
    horizon = np.where(np.asarray(terminates, bool), 1.0 - discount**h, 1.0)
    return np.asarray(q, np.float64) * h * (1.0 - discount) / horizon


def transport(form: str, g, mu_source, mu_target, sigma_source: float, sigma_target: float):
    """psi(g) of the source returns-to-go `g` given the per-row target and source means."""
    if form == "mean_shift":
        return g + mu_target - mu_source
    return mu_target + (sigma_target / max(sigma_source, 1e-8)) * (g - mu_source)


# --- the return labels (an artifact: trained once per config and datasets, cached) ---


@dataclasses.dataclass(frozen=True)
class ReturnLabels:
    """REAG's return labels of the run's source and target datasets, with what made them."""

    config: ReturnConfig
    seed: int = 0
    label: str = "REAG return labels"

    def cache_path(self, datasets: Mapping[str, Dataset]) -> Path:

        uses_seed = self.config.transport not in ("global_mv", "none")
        config = _label_identity(self.config)
        return pair_model_path(
            "reag-returns", CACHE_FORMAT, config, datasets, int(self.seed) if uses_seed else None
        )

    def train(self, datasets: Mapping[str, Dataset], progress=None) -> tuple[dict, dict]:
        return make_labels(self.config, datasets["source"], datasets["target"], self.seed, progress)

    def save(self, path: Path, trained: tuple[dict, dict]) -> None:

        labels, summary = trained
        write_model(path, CACHE_FORMAT, summary, labels)

    def load(self, path: Path) -> tuple[dict, dict]:

        summary, labels = read_model(path, CACHE_FORMAT)
        return labels, summary

    def model(self, trained: tuple[dict, dict]) -> dict:
        return trained[0]

    def untrained(self, obs_dim: int, act_dim: int, key: jax.Array) -> dict:
        """Labels of no rows: `setup` then cuts the buffers into 1000-step episodes with zero
        returns (speed benchmarks: a step costs the same whatever the labels say)."""
        empty = {
            "rtg": jnp.zeros(0),
            "timestep": jnp.zeros(0, jnp.int32),
            "episode_last": jnp.zeros(0, jnp.int32),
        }
        labels = {"source": empty, "target": empty}
        return labels | {"obs_mean": jnp.zeros(obs_dim), "obs_std": jnp.ones(obs_dim)}


def _label_identity(config: ReturnConfig) -> dict:
    """Only what the chosen transport uses (a DT-only change never retrains the critics)."""
    fields = dataclasses.asdict(config)
    unused = []
    if config.transport not in ("mv", "mean_shift"):
        unused += ["cql", "source_critic_steps", "target_critic_steps", "critic_eval_every"]
        unused += ["critic_patience", "holdout_fraction"]
    if config.transport != "dara":
        unused += ["dara", "dara_steps"]
    unused.append("episode_len")  # the DT's, not the labels'
    return {name: value for name, value in fields.items() if name not in unused}


def make_labels(
    config: ReturnConfig, source: Dataset, target: Dataset, seed: int = 0, progress=None
) -> tuple[dict, dict]:
    """({source: {rtg, timestep, episode_last}, target: ..., obs_mean, obs_std}, summary)."""
    start = time.perf_counter()
    domains = {}
    for name, data in (("source", source), ("target", target)):
        last, timestep = episode_index(data.terminals, data.timeouts)
        domains[name] = {"episode_last": last, "timestep": timestep, "rtg": returns_to_go(data.rewards, last)}
    g_source, g_target = domains["source"]["rtg"], domains["target"]["rtg"]
    summary: dict = {"transport": config.transport}
    if config.transport in ("mv", "mean_shift"):
        q = _critic_values(config, source, target, domains, seed, progress, summary)
        sigma_s = float(np.std(g_source - q["source_on_source"]))
        sigma_t = float(np.std(g_target - q["target_on_target"]))
        relabelled = transport(
            config.transport, g_source, q["source_on_source"], q["target_on_source"], sigma_s, sigma_t
        )
        summary |= {"sigma_source": sigma_s, "sigma_target": sigma_t}
        summary["q_units"] = (
            "critic values read as the undiscounted return over the h steps the row's episode has"
            " left in the data: Q h (1 - gamma) / (1 - gamma^h) where the episode ends in a"
            " terminal, Q h (1 - gamma) where a time limit or the data's end cuts it"
        )
    elif config.transport == "global_mv":
        m_s, s_s, m_t, s_t = g_source.mean(), g_source.std(), g_target.mean(), g_target.std()
        relabelled = transport("mv", g_source, m_s, m_t, float(s_s), float(s_t))
        summary |= {"source_mean": float(m_s), "source_std": float(s_s)}
        summary |= {"target_mean": float(m_t), "target_std": float(s_t)}
    elif config.transport == "dara":
        delta = _dara_delta(config, source, target, seed, progress, summary)
        rewards = np.asarray(source.rewards, np.float64) + config.dara.eta * delta
        relabelled = returns_to_go(rewards, domains["source"]["episode_last"])
        summary["mean_delta_r"] = float(delta.mean())
    else:
        relabelled = g_source
    summary["mean_shift"] = float(np.mean(relabelled - g_source))
    summary["source_rtg_mean"], summary["target_rtg_mean"] = float(g_source.mean()), float(g_target.mean())
    summary["seconds"] = time.perf_counter() - start
    domains["source"]["rtg"] = relabelled
    observations = np.concatenate([source.observations, target.observations]).astype(np.float64)
    labels = {
        name: {k: jnp.asarray(v, jnp.float32 if k == "rtg" else jnp.int32) for k, v in d.items()}
        for name, d in domains.items()
    }
    labels["obs_mean"] = jnp.asarray(observations.mean(0), jnp.float32)
    labels["obs_std"] = jnp.asarray(observations.std(0) + 1e-6, jnp.float32)
    if not np.all(np.isfinite(relabelled)):
        raise MobodyError(f"REAG's {config.transport} return transport gave non-finite labels: {summary}")
    return labels, summary


def _one_domain_buffers(data: Dataset) -> dict:

    return buffers_from({"only": data})["only"]


def _train_cql(config: ReturnConfig, data: dict, holdout, steps: int, label: str, seed: int, progress):
    """CQL on one buffer for `steps` steps (early stopping on `holdout`'s Bellman error when given):
    (critic params, steps done, best holdout error or None)."""

    cfg = dataclasses.replace(config.cql, domain="source")
    spec = Spec(data["observations"].shape[1], data["actions"].shape[1], steps)
    state = cql.init(cfg, spec, jax.random.PRNGKey(seed))
    length = min(config.critic_eval_every, steps)
    chunk = make_chunk(cql, cfg, spec, length)
    key = jax.random.PRNGKey(seed + 1)
    best, best_params, since_best, done = math.inf, state.critic_params, 0, 0
    started = time.perf_counter()
    while done < steps:
        if steps - done < length:  # the last, shorter chunk
            chunk = make_chunk(cql, cfg, spec, steps - done)
        state, metrics = chunk(state, {"source": data}, {}, jax.random.fold_in(key, done))
        done = int(state.step)
        error = None
        if holdout is not None:
            error = float(_bellman_error(cfg, spec, state, holdout))
            if error < best:
                best, best_params, since_best = error, state.critic_params, 0
            else:
                since_best += 1
        if progress is not None:
            losses = ", ".join(f"{k} {float(v):.4g}" for k, v in metrics.items() if k in ("critic_loss", "q"))
            progress(
                {
                    "phase": label,
                    "epoch": math.ceil(done / length),
                    "grad_steps": done,
                    "steps_per_second": done / max(time.perf_counter() - started, 1e-9),
                    "summary": losses + ("" if error is None else f", holdout Bellman {error:.4g}"),
                }
            )
        if holdout is not None and since_best >= config.critic_patience:
            break
    if holdout is None:
        return state.critic_params, done, None
    return best_params, done, best


def _bellman_error(cfg: cql.Config, spec: Spec, state, rows: dict) -> jax.Array:
    """Mean squared TD error of the critics on held-out rows, with the deterministic policy."""
    agent = cql._agent(cfg, spec)
    next_actions = cql.act(cfg, spec, state, rows["next_observations"])
    next_q = agent.critic.apply(state.target_critic_params, rows["next_observations"], next_actions).min(0)
    target = rows["rewards"] + cfg.sac.discount * (1.0 - rows["terminals"]) * next_q
    q = agent.critic.apply(state.critic_params, rows["observations"], rows["actions"])
    return ((q - target) ** 2).mean()


def _critic_values(config, source: Dataset, target: Dataset, domains: dict, seed, progress, summary) -> dict:
    """Per-row critic values, read as returns: the source critic and the target critic on the
    source rows, the target critic on the target rows."""
    order = np.random.default_rng(seed).permutation(len(target))
    count = min(max(1, round(len(target) * config.holdout_fraction)), len(target) - 1)
    held, kept = np.sort(order[:count]), np.sort(order[count:])
    target_buffer = _one_domain_buffers(target)
    train_rows = {k: v[kept] for k, v in target_buffer.items()}
    holdout_rows = {k: v[held] for k, v in target_buffer.items()}
    source_buffer = _one_domain_buffers(source)
    source_params, source_steps, _ = _train_cql(
        config, source_buffer, None, config.source_critic_steps, "source critic", seed, progress
    )
    target_params, target_steps, best = _train_cql(
        config, train_rows, holdout_rows, config.target_critic_steps, "target critic", seed, progress
    )
    summary |= {"source_critic_steps": source_steps, "target_critic_steps": target_steps}
    summary["target_critic_holdout_bellman"] = best
    spec = Spec(source.obs_dim, source.act_dim, 1)
    critic = cql._agent(config.cql, spec).critic
    discount = config.cql.sac.discount

    def values(params, buffer, data: Dataset, episode_last):
        q = _in_chunks(
            lambda o, a: critic.apply(params, o, a).min(0), buffer["observations"], buffer["actions"]
        )
        return as_return(q, *horizons(data.terminals, episode_last), discount)

    last_source, last_target = domains["source"]["episode_last"], domains["target"]["episode_last"]
    return {
        "source_on_source": values(source_params, source_buffer, source, last_source),
        "target_on_source": values(target_params, source_buffer, source, last_source),
        "target_on_target": values(target_params, target_buffer, target, last_target),
    }


def _in_chunks(function, *arrays, rows: int = 8_192) -> np.ndarray:
    """jit(function) over row blocks of `arrays` (a 1M-row dataset in bounded memory), as float64."""
    apply = jax.jit(function)
    blocks = [apply(*(a[i : i + rows] for a in arrays)) for i in range(0, len(arrays[0]), rows)]
    return np.concatenate([np.asarray(b) for b in blocks]).astype(np.float64)


def _dara_delta(
    config: ReturnConfig, source: Dataset, target: Dataset, seed, progress, summary
) -> np.ndarray:
    """delta_r on every source row from DARA's classifiers, pretrained on both datasets."""
    spec = Spec(source.obs_dim, source.act_dim, config.dara_steps)
    buffers = buffers_from({"source": source, "target": target})
    classifiers = dara.pretrain_classifiers(
        config.dara, spec, buffers, config.dara_steps, jax.random.PRNGKey(seed), jax.random.PRNGKey(seed + 2),
        chunk=min(config.dara_steps, 5_000), progress=progress,
    )  # fmt: skip
    summary["dara_steps"] = config.dara_steps
    delta = dara.delta_rewards(config.dara, classifiers, buffers["source"], block=8_192)
    return np.asarray(delta, np.float64)
