"""REAG (Liu et al., "Return Augmented Decision Transformer for Off-Dynamics RL", 2024): REAG*_MV.

A Decision Transformer (DT) trained by behaviour cloning on trajectory windows of the source data,
whose return-to-go labels are moved into the target domain's return distribution, and of the
target data with its own returns (spec `baselines.md` §8). REAG has no public code: this is our
reconstruction, each assumption a row of `docs/fidelity.md`, each alternative a switch.

**Return transport** (`transport`), computed once before training by the `returns` artifact:

- `mv` (REAG*_MV, the default): psi(g) = mu_T(x) + (sigma_T / sigma_S) (g - mu_S(x)), x = (s, a),
  with mu_d = min of the twin critics of CQL trained on dataset d alone (OfflineRL-Kit settings;
  the target one stopped early on a held-out tenth of the target rows, by its Bellman error),
  and sigma_d = the std of the residuals g - mu_d(x) over dataset d;
- `mean_shift`: g + mu_T(x) - mu_S(x);
- `global_mv`: m_T + (s_T / s_S) (g - m_S) with the mean and std of each dataset's returns-to-go
  (no critics);
- `dara` (REAG*_Dara): the return-to-go of r + eta * delta_r, delta_r from DARA's two domain
  classifiers pretrained on both datasets (`mobody.algos.dara`);
- `none`: the source returns-to-go as they are (a plain DT on both datasets).

**Units.** A CQL value is discounted (gamma 0.99) but a DT conditions on the undiscounted return
to go. The critics' values are read as returns over the steps left: Q * h (1 - gamma) / (1 -
gamma^h), h = episode_len - t (exact for a constant reward rate). Decided once; `summary` of the
artifact records it with sigma_S, sigma_T and the mean shift of the labels.

**DT** (CORL's settings): embed 128, 3 layers, 1 head, context 20, dropout 0.1 (embeddings,
attention, residuals), tokens (R_t, s_t, a_t) with an absolute-timestep embedding, pre-LN blocks,
tanh action head on the state tokens, squared action error with padding zeroed and averaged over
every position, padded ones included (CORL's form); AdamW lr 1e-4,
weight decay 1e-4, linear warm-up 10k steps, grad clip 0.25; return-to-go scaled by 0.001,
states normalised by the mean and std of both datasets. Windows never cross an episode's end
(`terminals` / `timeouts`, and the file's last row): a window starting near the end is padded and
masked. They start at a uniformly drawn row of the source and target data together (= episodes
drawn in proportion to their length, CORL); `target_fraction` fixes the target share instead.

**Evaluation** conditions on `return_target` (the target task's reference maximum by default),
recorded as the `return_target` metric; all episodes roll at once, the context on the device.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from mobody.algos import cql, dara
from mobody.algos.base import Spec, concat
from mobody.checks import Checked, ConfigError
from mobody.chunks import buffers_from, make_chunk
from mobody.data.dataset import Dataset
from mobody.envs.robots import EPISODE_STEPS
from mobody.errors import MobodyError
from mobody.model_files import pair_model_path, read_model, write_model

NAME = "reag"

CORL_RETURN_TARGETS = {"halfcheetah": 12_000.0, "hopper": 3_600.0, "walker2d": 5_000.0}
"""CORL's DT evaluation targets (the first of each pair), per robot."""

CACHE_FORMAT = 1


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
    """Episode length of the task (the horizon of the unit conversion; the timestep embedding's
    range). None: the task's own, filled in when the run starts (1000; Adroit 200)."""


@dataclasses.dataclass(frozen=True)
class Config(Checked):
    returns: ReturnConfig = ReturnConfig()
    """The return labels (transport, critics)."""
    returns_seed: int = 0
    """Seed of the return labels' critics and classifiers (a pretrained artifact's seed)."""
    embed_dim: int = 128
    """Token embedding width."""
    num_layers: int = 3
    """Transformer blocks."""
    num_heads: int = 1
    """Attention heads."""
    context_len: int = 20
    """Steps per window (3 tokens each)."""
    dropout: float = 0.1
    """Dropout on embeddings, attention weights and residual branches."""
    lr: float = 1e-4
    """AdamW learning rate (after warm-up)."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    warmup_steps: int = 10_000
    """Linear learning-rate warm-up."""
    grad_clip: float = 0.25
    """Global gradient-norm clip."""
    rtg_scale: float = 0.001
    """Returns-to-go are multiplied by this before they enter the network."""
    batch_size: int = 64
    """Windows per step."""
    target_fraction: float | None = None
    """Share of windows from the target data (None: windows start at a uniformly drawn row of both
    datasets, i.e. in proportion to their sizes)."""
    return_target: Literal["reference_max", "corl"] = "reference_max"
    """Evaluation return target: the target task's reference maximum, or CORL's per-robot one."""
    return_value: float | None = None
    """An explicit evaluation return target (overrides `return_target`)."""

    def __post_init__(self):
        super().__post_init__()
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"reag.dropout must be in [0, 1), got {self.dropout}")
        if self.embed_dim % self.num_heads:
            raise ConfigError(f"reag.embed_dim ({self.embed_dim}) must be a multiple of num_heads")
        if self.target_fraction is not None and round(self.batch_size * self.target_fraction) in (
            0,
            self.batch_size,
        ):
            raise ConfigError("reag.target_fraction must leave at least one window of each dataset")


class State(flax.struct.PyTreeNode):
    dt_params: dict
    opt: optax.OptState
    obs_mean: jax.Array
    """State normalisation (set by `attach` from the return labels)."""
    obs_std: jax.Array
    step: jax.Array


# --- the network ---


class DecisionTransformer(nn.Module):
    act_dim: int
    embed_dim: int
    num_layers: int
    num_heads: int
    max_timestep: int
    dropout: float

    @nn.compact
    def __call__(self, observations, actions, returns_to_go, timesteps, deterministic: bool = True):
        """Actions predicted at every state token: observations (B, K, S), actions (B, K, A),
        returns_to_go (B, K), timesteps (B, K) int -> (B, K, A). Causal: the prediction at step t
        sees R_<=t, s_<=t and a_<t only."""
        init = nn.initializers.normal(0.02)
        rows, steps = observations.shape[:2]
        time_embedding = nn.Embed(self.max_timestep, self.embed_dim, embedding_init=init)(timesteps)
        tokens = [
            nn.Dense(self.embed_dim, kernel_init=init, name="embed_return")(returns_to_go[..., None]),
            nn.Dense(self.embed_dim, kernel_init=init, name="embed_state")(observations),
            nn.Dense(self.embed_dim, kernel_init=init, name="embed_action")(actions),
        ]
        x = jnp.stack([t + time_embedding for t in tokens], axis=2).reshape(rows, 3 * steps, self.embed_dim)
        x = nn.Dropout(self.dropout)(nn.LayerNorm()(x), deterministic)
        mask = nn.make_causal_mask(jnp.ones((rows, 3 * steps)))
        for _ in range(self.num_layers):
            h = nn.LayerNorm()(x)
            h = nn.MultiHeadDotProductAttention(
                num_heads=self.num_heads,
                dropout_rate=self.dropout,
                broadcast_dropout=False,
                kernel_init=init,
                out_kernel_init=init,
            )(h, h, mask=mask, deterministic=deterministic)
            x = x + nn.Dropout(self.dropout)(h, deterministic)
            h = nn.Dense(4 * self.embed_dim, kernel_init=init)(nn.LayerNorm()(x))
            h = nn.Dense(self.embed_dim, kernel_init=init)(nn.gelu(h, approximate=False))
            x = x + nn.Dropout(self.dropout)(h, deterministic)
        state_tokens = nn.LayerNorm()(x)[:, 1::3]
        return jnp.tanh(nn.Dense(self.act_dim, kernel_init=init, name="action_head")(state_tokens))


def episode_length(returns: ReturnConfig) -> int:
    """The resolved episode length (`for_task`); 1000 where no task resolved it (benchmarks)."""
    return EPISODE_STEPS if returns.episode_len is None else returns.episode_len


def for_task(config: Config, task: str) -> Config:
    """The task's episode length where none was given (the locomotion tasks keep 1000, and with
    it every cache key of labels made before the field could be left unset)."""
    if config.returns.episode_len is not None:
        return config
    from mobody.envs import get_task

    steps = get_task(task).robot_spec.episode_steps
    return dataclasses.replace(config, returns=dataclasses.replace(config.returns, episode_len=steps))


def _network(config: Config, spec: Spec) -> DecisionTransformer:
    return DecisionTransformer(
        act_dim=spec.act_dim,
        embed_dim=config.embed_dim,
        num_layers=config.num_layers,
        num_heads=config.num_heads,
        max_timestep=episode_length(config.returns) + config.context_len,
        dropout=config.dropout,
    )


def _optimizer(config: Config) -> optax.GradientTransformation:
    warmup = optax.linear_schedule(config.lr / config.warmup_steps, config.lr, config.warmup_steps - 1)
    schedule = optax.join_schedules([warmup, optax.constant_schedule(config.lr)], [config.warmup_steps - 1])
    return optax.chain(
        optax.clip_by_global_norm(config.grad_clip),
        optax.adamw(schedule, b1=0.9, b2=0.999, weight_decay=config.weight_decay),
    )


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


def as_return(q: np.ndarray, timestep: np.ndarray, discount: float, episode_len: int) -> np.ndarray:
    """A discounted value read as the undiscounted return over the h = episode_len - t steps left:
    Q h (1 - gamma) / (1 - gamma^h) (exact for a constant reward rate)."""
    h = np.maximum(episode_len - np.asarray(timestep, np.float64), 1.0)
    return np.asarray(q, np.float64) * h * (1.0 - discount) / (1.0 - discount**h)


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
            "Q h (1 - gamma) / (1 - gamma^h), h = episode_len - t: critic values read as the"
            " undiscounted return over the steps left"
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

    def values(params, buffer, timestep):
        q = _in_chunks(
            lambda o, a: critic.apply(params, o, a).min(0), buffer["observations"], buffer["actions"]
        )
        return as_return(q, timestep, discount, episode_length(config))

    t_source, t_target = domains["source"]["timestep"], domains["target"]["timestep"]
    return {
        "source_on_source": values(source_params, source_buffer, t_source),
        "target_on_source": values(target_params, source_buffer, t_source),
        "target_on_target": values(target_params, target_buffer, t_target),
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
    import types

    cfg = config.dara
    spec = Spec(source.obs_dim, source.act_dim, config.dara_steps)
    n = cfg.classifier_batch

    def update(c, s, state, batch, key):
        return dara.classifier_step(c, state, batch["source"], batch["target"], key)

    classifiers = types.SimpleNamespace(
        draws=lambda c: {"source": ("source", n), "target": ("target", n)}, update=update
    )
    buffers = buffers_from({"source": source, "target": target})
    state = dara.init(cfg, spec, jax.random.PRNGKey(seed))
    done, length, started = 0, min(config.dara_steps, 5_000), time.perf_counter()
    key = jax.random.PRNGKey(seed + 2)
    while done < config.dara_steps:
        length = min(length, config.dara_steps - done)
        state, metrics = make_chunk(classifiers, cfg, spec, length)(
            state, buffers, {}, jax.random.fold_in(key, done)
        )
        done += length
        if progress is not None:
            progress(
                {
                    "phase": "DARA classifiers",
                    "epoch": done // length,
                    "grad_steps": done,
                    "steps_per_second": done / max(time.perf_counter() - started, 1e-9),
                    "summary": f"classifier_loss {float(metrics['classifier_loss']):.4g}",
                }
            )
    summary["dara_steps"] = done
    rows = buffers["source"]
    return _in_chunks(
        lambda o, a, o2: dara.delta_reward(cfg, state, o, a, o2),
        rows["observations"], rows["actions"], rows["next_observations"],
    )  # fmt: skip


# --- the algorithm hooks ---


def artifacts(config: Config) -> dict:
    return {"returns": ReturnLabels(config.returns, config.returns_seed)}


def _window_counts(config: Config) -> dict:
    if config.target_fraction is None:
        return {"windows": config.batch_size}
    target = round(config.batch_size * config.target_fraction)
    return {"source_windows": config.batch_size - target, "target_windows": target}


def draws(config: Config) -> dict:
    return {name: (name, rows, config.context_len) for name, rows in _window_counts(config).items()}


def setup(config: Config, spec: Spec, buffers: dict, models: dict, key: jax.Array) -> dict:
    """Window buffers: normalised observations, actions, scaled returns-to-go, timesteps and the
    index of each row's episode end, for both datasets pooled (or each on its own)."""
    labels = models["returns"]

    def windows(name: str, offset: int = 0) -> dict:
        rows, label = buffers[name], labels[name]
        n = rows["rewards"].shape[0]
        if label["rtg"].shape[0] == 0:  # untrained labels
            index = jnp.arange(n, dtype=jnp.int32)
            length = episode_length(config.returns)
            last = jnp.minimum((index // length + 1) * length - 1, n - 1)
            label = {"rtg": jnp.zeros(n), "timestep": index % length, "episode_last": last}
        elif label["rtg"].shape[0] != n:
            raise MobodyError(f"REAG's {name} labels have {label['rtg'].shape[0]} rows, the data {n}")
        return {
            "observations": (rows["observations"] - labels["obs_mean"]) / labels["obs_std"],
            "actions": rows["actions"],
            "rewards": rows["rewards"],
            "rtg": label["rtg"] * config.rtg_scale,
            "timesteps": jnp.minimum(
                label["timestep"], episode_length(config.returns) + config.context_len - 1
            ),
            "episode_last": label["episode_last"] + offset,
        }

    if config.target_fraction is None:
        source = windows("source")
        pooled = concat(source, windows("target", offset=source["rewards"].shape[0]))
        return {"windows": pooled}
    return {"source_windows": windows("source"), "target_windows": windows("target")}


def init(config: Config, spec: Spec, key: jax.Array) -> State:
    k = config.context_len
    params = _network(config, spec).init(
        key, jnp.zeros((1, k, spec.obs_dim)), jnp.zeros((1, k, spec.act_dim)), jnp.zeros((1, k)),
        jnp.zeros((1, k), jnp.int32),
    )  # fmt: skip
    return State(
        dt_params=params,
        opt=_optimizer(config).init(params),
        obs_mean=jnp.zeros(spec.obs_dim),
        obs_std=jnp.ones(spec.obs_dim),
        step=jnp.zeros((), jnp.int32),
    )


def attach(config: Config, spec: Spec, state: State, models: dict) -> State:
    labels = models["returns"]
    return state.replace(obs_mean=labels["obs_mean"], obs_std=labels["obs_std"])


def loss(config: Config, spec: Spec, params, windows: dict, key: jax.Array | None) -> jax.Array:
    """CORL's objective: squared action error at every position, padding zeroed, mean over all."""
    predicted = _network(config, spec).apply(
        params,
        windows["observations"],
        windows["actions"],
        windows["rtg"],
        windows["timesteps"],
        deterministic=key is None,
        rngs=None if key is None else {"dropout": key},
    )
    return (((predicted - windows["actions"]) ** 2) * windows["mask"][..., None]).mean()


def update(config: Config, spec: Spec, state: State, batch: dict, key: jax.Array) -> tuple[State, dict]:
    windows = concat(*(batch[name] for name in draws(config)))
    value, grads = jax.value_and_grad(lambda p: loss(config, spec, p, windows, key))(state.dt_params)
    updates, opt = _optimizer(config).update(grads, state.opt, state.dt_params)
    metrics = {"action_loss": value, "window_fill": windows["mask"].mean()}
    if spec.task or config.return_value is not None:  # recorded with the run's metrics
        metrics["return_target"] = jnp.asarray(evaluation_return(config, spec.task))
    params = optax.apply_updates(state.dt_params, updates)
    return state.replace(dt_params=params, opt=opt, step=state.step + 1), metrics


def evaluation_return(config: Config, task: str) -> float:
    """The return the evaluation conditions on (see `return_target`)."""
    if config.return_value is not None:
        return float(config.return_value)
    from mobody.envs import get_task

    spec = get_task(task)
    if config.return_target == "reference_max":
        return float(spec.ref_expert)
    if spec.robot not in CORL_RETURN_TARGETS:
        raise MobodyError(
            f"CORL has no DT return target for {spec.robot}; use --reag.return-target reference_max"
            " or --reag.return-value"
        )
    return CORL_RETURN_TARGETS[spec.robot]


def episode_start(config: Config, spec: Spec, state: State, observations: jax.Array) -> dict:
    n, k = observations.shape[0], config.context_len
    return {
        "observations": jnp.zeros((n, k, spec.obs_dim)),
        "actions": jnp.zeros((n, k, spec.act_dim)),
        "rtg": jnp.zeros((n, k)),
        "timesteps": jnp.zeros((n, k), jnp.int32),
        "length": jnp.zeros((n,), jnp.int32),
        "last_rtg": jnp.full((n,), evaluation_return(config, spec.task) * config.rtg_scale),
    }


def act_in_episode(config: Config, spec: Spec, state: State, context: dict, observations, rewards):
    """Append the step (return-to-go less the last rewards, the normalised observation) to each
    episode's window (shifted left once full), predict at its position, keep the action."""
    k = config.context_len
    length = context["length"]
    rtg = jnp.where(length > 0, context["last_rtg"] - rewards * config.rtg_scale, context["last_rtg"])
    full = (length >= k)[:, None]

    def shifted(array):
        mask = full.reshape(full.shape + (1,) * (array.ndim - 2))
        return jnp.where(mask, jnp.roll(array, -1, axis=1), array)

    rows, at = jnp.arange(observations.shape[0]), jnp.minimum(length, k - 1)
    normalised = (observations - state.obs_mean) / state.obs_std
    window = {name: shifted(context[name]) for name in ("observations", "actions", "rtg", "timesteps")}
    window["observations"] = window["observations"].at[rows, at].set(normalised)
    window["actions"] = window["actions"].at[rows, at].set(0.0)
    window["rtg"] = window["rtg"].at[rows, at].set(rtg)
    last_time = episode_length(config.returns) + k - 1
    window["timesteps"] = window["timesteps"].at[rows, at].set(jnp.minimum(length, last_time))
    predicted = _network(config, spec).apply(
        state.dt_params, window["observations"], window["actions"], window["rtg"], window["timesteps"]
    )[rows, at]
    window["actions"] = window["actions"].at[rows, at].set(predicted)
    return window | {"length": length + 1, "last_rtg": rtg}, predicted


def act(config: Config, spec: Spec, state: State, observations: jax.Array) -> jax.Array:
    """A context-free action (the first step of an episode); evaluation uses `act_in_episode`."""
    context = episode_start(config, spec, state, observations)
    return act_in_episode(config, spec, state, context, observations, jnp.zeros(observations.shape[0]))[1]


def smoke(config: Config) -> Config:
    """A tiny DT and tiny critics for tests and smoke runs."""
    critics = dataclasses.replace(
        config.returns.cql, sac=dataclasses.replace(config.returns.cql.sac, hidden_dims=(32, 32))
    )
    returns = dataclasses.replace(
        config.returns,
        cql=dataclasses.replace(critics, num_repeat_actions=3),
        source_critic_steps=200,
        target_critic_steps=200,
        critic_eval_every=50,
        dara=dataclasses.replace(config.returns.dara, classifier_hidden_dims=(32, 32)),
        dara_steps=100,
    )
    return dataclasses.replace(
        config, returns=returns, embed_dim=32, num_layers=1, context_len=5, warmup_steps=10, batch_size=16
    )
