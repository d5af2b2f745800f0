"""REAG (Liu et al., "Return Augmented Decision Transformer for Off-Dynamics RL", 2024): REAG*_MV.

A Decision Transformer (DT) trained by behaviour cloning on trajectory windows of the source data,
whose return-to-go labels are moved into the target domain's return distribution, and of the
target data with its own returns (spec `baselines.md` §8). REAG has no public code: this is our
reconstruction, each assumption a row of `docs/fidelity.md`, each alternative a switch.

**Return transport** (`transport`), computed once before training by the `returns` artifact
(`mobody.algos.reag_labels`):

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
to go. The critics' values are read as returns over the h steps the row's episode has left in
the data (exact for a constant reward rate): Q h (1 - gamma) / (1 - gamma^h) where the episode
ends in a terminal (the value stops there), Q h (1 - gamma) where a time limit or the data's end
cuts it (the critics bootstrap through the cut). Decided once; `summary` of the artifact records
it with sigma_S, sigma_T and the mean shift of the labels.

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
from typing import Literal

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import optax

from mobody.algos.base import Spec, concat
from mobody.algos.reag_labels import ReturnConfig, ReturnLabels, episode_length
from mobody.checks import Checked, ConfigError
from mobody.errors import MobodyError

NAME = "reag"

CORL_RETURN_TARGETS = {"halfcheetah": 12_000.0, "hopper": 3_600.0, "walker2d": 5_000.0}
"""CORL's DT evaluation targets (the first of each pair), per robot."""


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
