"""MOPO's Gaussian ensemble dynamics model (spec `baselines.md` §4), following OfflineRL-Kit.

Per member k of E (default 7): a Swish MLP on the standardised input [s, a] (3 x 256 in the MOBODY
paper's MOPO; OfflineRL-Kit's default is 4 x 200) whose output is the mean and the log-variance of
a diagonal Gaussian over [s' - s, r]. The log-variance is soft-clamped between learnable bounds
shared by the members (max init 0.5, min init -10):

    logvar = max_lv - softplus(max_lv - raw);   logvar = min_lv + softplus(logvar - min_lv).

Training (`train_gaussian`), on the rows of D_src and D_trg that have a next observation, pooled:

1. a holdout of min(20% N, 1000) pooled rows; the input standardiser (mean, std with std < 1e-12
   set to 1) is fitted on the training rows; targets are not normalised;
2. each member draws one bootstrap of the training rows; every epoch reshuffles each member's
   rows and makes one pass of batches of 256, each an Adam step (lr 1e-3) on

       sum_k [ mean((mu_k - y)^2 exp(-logvar_k)) + mean(logvar_k) ]
       + sum_l w_l * 0.5 * ||W_l||^2 + 0.01 * (sum max_lv - sum min_lv),

   the decay over every member's kernel of layer l (biases and bounds are not decayed);
3. after each epoch, each member's holdout MSE of the mean over all output dims; a member that
   improves by more than 1% of its best gets a snapshot; stop after 5 epochs with no
   improvement (or at `max_epochs`); the snapshots are restored (the shared log-variance bounds
   keep their last values, as OfflineRL-Kit) and the 5 best members are the elites.

A model step (`step`) samples one random elite's Gaussian per row; the penalty is MOPO's
"aleatoric" u = max over *all* members of ||sigma_k||_2 (sigma over every output, reward included),
and the returned reward is r - penalty * u.

Deliberate deviations from OfflineRL-Kit (also in docs/fidelity.md): the short last batch of a
pass is padded and masked (same means as a smaller batch); only the chosen elite's noise is drawn
(OfflineRL-Kit samples every member and keeps one: the same distribution); holdout, bootstrap
and shuffles come from generators seeded by `seed`, and each epoch shuffles before its pass
(OfflineRL-Kit's first epoch uses the unshuffled bootstrap, also uniform); `max_epochs` may cap
training for affordable runs (None, the default, is early stopping only).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
import time
from pathlib import Path
from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from mobody.data.dataset import Dataset
from mobody.data.store import data_dir
from mobody.dynamics.cache import cached, content_key, read_model, write_model
from mobody.dynamics.latent import MemberMLP, init_member_blocks
from mobody.dynamics.losses import member_mean
from mobody.dynamics.training import (
    EarlyStopping,
    Progress,
    StepClock,
    batch_indices,
    bootstrap_indices,
    num_batches,
    shuffle_rows,
    split_holdout,
    take_improved,
    usable_rows,
)

Params = dict[str, Any]
"""members (stacked flax variables, leading member axis), max_logvar, min_logvar (each (D,))."""
Scaler = dict[str, jax.Array]
"""mean and std (each (obs_dim + act_dim,)) of the training inputs [s, a]."""

CACHE_FORMAT = 1
"""Part of the cache key: bump when a code change alters what training produces."""

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class Config:
    """Gaussian-ensemble settings: OfflineRL-Kit's, with the MOBODY paper's 3 x 256 network."""

    num_members: int = 7
    """Ensemble size E."""
    num_elites: int = 5
    """Members with the lowest holdout MSE that `step` samples from."""
    hidden_dims: tuple[int, ...] = (256, 256, 256)
    """Hidden widths (the paper's "Transition (256, 256, 256)"; OfflineRL-Kit: 4 x 200)."""
    weight_decays: tuple[float, ...] = (2.5e-5, 5e-5, 7.5e-5, 1e-4)
    """L2 weight of each layer's kernels (one per hidden layer plus the output layer)."""
    lr: float = 1e-3
    """Adam learning rate."""
    batch_size: int = 256
    """Rows per member per gradient step."""
    holdout_ratio: float = 0.2
    """Fraction of the pooled rows held out for validation, before the cap."""
    max_holdout: int = 1000
    """Cap on the holdout size."""
    max_epochs_since_update: int = 5
    """Stop after this many consecutive epochs in which no member improved."""
    improvement_threshold: float = 0.01
    """A member improves when its holdout MSE drops by more than this fraction of its best."""
    max_epochs: int | None = None
    """Optional cap on training epochs (None: early stopping only, as OfflineRL-Kit)."""
    logvar_bound_coef: float = 0.01
    """Weight of sum(max_logvar) - sum(min_logvar) in the loss."""
    init_max_logvar: float = 0.5
    """Initial value of the learnable upper log-variance bound."""
    init_min_logvar: float = -10.0
    """Initial value of the learnable lower log-variance bound."""

    def __post_init__(self) -> None:
        if self.num_members < 1 or not 1 <= self.num_elites <= self.num_members:
            raise ValueError(
                f"need 1 <= num_elites <= num_members, got {self.num_elites}, {self.num_members}"
            )
        if len(self.weight_decays) != len(self.hidden_dims) + 1:
            raise ValueError(
                f"weight_decays needs one value per hidden layer plus the output layer"
                f" ({len(self.hidden_dims) + 1}), got {len(self.weight_decays)}"
            )
        if self.batch_size < 1:
            raise ValueError("batch_size must be >= 1")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> Config:
        """Inverse of `to_dict` (JSON turns tuples into lists)."""
        fields = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items() if k in fields})


def soft_clamp(x: jax.Array, low: jax.Array, high: jax.Array) -> jax.Array:
    """Clamp into (low, high) with nonzero gradients everywhere (OfflineRL-Kit's soft_clamp)."""
    x = high - jax.nn.softplus(high - x)
    return low + jax.nn.softplus(x - low)


@dataclasses.dataclass(frozen=True)
class GaussianModel:
    """The network of a config at given dims; hashable, so it can be a static jit argument."""

    config: Config
    obs_dim: int
    act_dim: int

    @property
    def input_dim(self) -> int:
        return self.obs_dim + self.act_dim

    @property
    def output_dim(self) -> int:
        """[s' - s, r]."""
        return self.obs_dim + 1

    def member(self) -> MemberMLP:
        return MemberMLP(self.config.hidden_dims, 2 * self.output_dim)

    def init(self, key: jax.Array) -> Params:
        """Member kernels N(0, (1 / (2 sqrt(in)))^2) truncated at +-2, zero biases; the bounds at
        their initial values. Drawn on the host, deterministic in the key."""
        members = init_member_blocks(
            {"members": (self.member(), self.input_dim)}, self.config.num_members, key
        )["members"]
        d = self.output_dim
        return {
            "members": members,
            "max_logvar": jnp.full((d,), self.config.init_max_logvar, jnp.float32),
            "min_logvar": jnp.full((d,), self.config.init_min_logvar, jnp.float32),
        }

    def forward(self, params: Params, inputs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(mean, logvar), each (E, B, D), of standardised inputs: (B, in) go to every member,
        (E, B, in) give each member its own rows."""
        in_axes = (0, 0 if inputs.ndim == 3 else None)
        out = jax.vmap(self.member().apply, in_axes=in_axes)(params["members"], inputs)
        d = self.output_dim
        logvar = soft_clamp(out[..., d:], params["min_logvar"], params["max_logvar"])
        return out[..., :d], logvar

    def kernels(self, params: Params) -> list[jax.Array]:
        """Each layer's stacked kernel (E, in, out), input layer first."""
        layers = params["members"]["params"]
        return [layers[f"Dense_{i}"]["kernel"] for i in range(len(self.config.hidden_dims) + 1)]


def standardise(scaler: Scaler, inputs: jax.Array) -> jax.Array:
    return (inputs - scaler["mean"]) / scaler["std"]


def fit_scaler(inputs: np.ndarray) -> Scaler:
    """Mean and std per input dim (std < 1e-12 -> 1), as OfflineRL-Kit's StandardScaler."""
    mean = inputs.mean(axis=0, dtype=np.float64)
    std = inputs.std(axis=0, dtype=np.float64)
    std[std < 1e-12] = 1.0
    return {"mean": jnp.asarray(mean, jnp.float32), "std": jnp.asarray(std, jnp.float32)}


# --- losses ---


def gaussian_nll(
    mean: jax.Array, logvar: jax.Array, targets: jax.Array, mask: jax.Array | None = None
) -> jax.Array:
    """mean((mu - y)^2 exp(-logvar)) + mean(logvar) over rows and dims, per member (E,).

    The Gaussian negative log-likelihood up to 1/2 and a constant, as OfflineRL-Kit trains it.
    """
    return member_mean((mean - targets) ** 2 * jnp.exp(-logvar), mask) + member_mean(logvar, mask)


def weight_decay(model: GaussianModel, params: Params) -> jax.Array:
    """sum_l w_l * 0.5 * sum(W_l^2) over every member's kernels (biases are not decayed)."""
    return sum(
        w * 0.5 * jnp.sum(kernel**2)
        for w, kernel in zip(model.config.weight_decays, model.kernels(params), strict=True)
    )


def logvar_bound_loss(model: GaussianModel, params: Params) -> jax.Array:
    """coef * (sum max_logvar - sum min_logvar): keeps the soft bounds tight."""
    coef = model.config.logvar_bound_coef
    return coef * (jnp.sum(params["max_logvar"]) - jnp.sum(params["min_logvar"]))


def batch_loss(
    model: GaussianModel, params: Params, inputs: jax.Array, targets: jax.Array, mask: jax.Array | None = None
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The training loss of one batch of per-member rows (E, B, ...), and its parts."""
    mean, logvar = model.forward(params, inputs)
    nll = gaussian_nll(mean, logvar, targets, mask)
    decay, bounds = weight_decay(model, params), logvar_bound_loss(model, params)
    loss = jnp.sum(nll) + decay + bounds
    mse = member_mean((mean - targets) ** 2, mask)
    return loss, {"loss": loss, "nll": jnp.sum(nll), "mse": jnp.mean(mse), "decay": decay, "bounds": bounds}


# --- training ---


@functools.partial(jax.jit, static_argnames="model")
def train_epoch(
    model: GaussianModel,
    params: Params,
    opt_state: optax.OptState,
    inputs: jax.Array,
    targets: jax.Array,
    order: jax.Array,
) -> tuple[Params, optax.OptState, dict[str, jax.Array]]:
    """One pass over each member's rows in its order (E, N): a scan of Adam steps.

    Adam runs on all parameters raveled into one vector (elementwise, so the same update as
    per-leaf Adam in fewer ops). Returns the new parameters, optimiser state and mean metrics.
    """
    idx, mask = batch_indices(order, model.config.batch_size)
    flat, unravel = ravel_pytree(params)
    tx = optax.adam(model.config.lr)

    def body(carry, xs):
        flat, opt_state = carry
        rows, row_mask = xs
        loss_fn = functools.partial(_flat_loss, model, unravel, inputs[rows], targets[rows], row_mask)
        (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(flat)
        updates, opt_state = tx.update(grads, opt_state, flat)
        return (flat + updates, opt_state), metrics

    (flat, opt_state), metrics = jax.lax.scan(body, (flat, opt_state), (idx, mask))
    return unravel(flat), opt_state, jax.tree.map(jnp.mean, metrics)


def _flat_loss(model, unravel, inputs, targets, mask, flat):
    return batch_loss(model, unravel(flat), inputs, targets, mask)


def init_optimiser(config: Config, params: Params) -> optax.OptState:
    return optax.adam(config.lr).init(ravel_pytree(params)[0])


@functools.partial(jax.jit, static_argnames="model")
def holdout_mse(model: GaussianModel, params: Params, inputs: jax.Array, targets: jax.Array) -> jax.Array:
    """Per-member MSE of the mean over all outputs [s' - s, r], (E,): the early-stopping metric."""
    mean, _ = model.forward(params, inputs)
    return jnp.mean((mean - targets) ** 2, axis=(1, 2))


class GaussianDynamics(flax.struct.PyTreeNode):
    """A trained model for `step`: parameters, input standardiser and elites, plus the network."""

    params: Params
    scaler: Scaler
    elites: jax.Array
    """(num_elites,) int32 member indices."""
    model: GaussianModel = flax.struct.field(pytree_node=False)


@dataclasses.dataclass(frozen=True)
class GaussianInfo:
    """What training produced besides the parameters: elites, validation history, speed."""

    config: Config
    obs_dim: int
    act_dim: int
    seed: int
    elites: tuple[int, ...]
    """Members `step` samples from, best first."""
    best_holdout_mse: tuple[float, ...]
    """Per member: best holdout MSE (that of the restored snapshot)."""
    epochs: int
    stop_reason: str
    """early_stop or max_epochs."""
    grad_steps: int
    """Ensemble gradient steps in all (each updates every member)."""
    train_seconds: float
    steps_per_second: float
    """Ensemble gradient steps per second, over the epochs that did not compile."""
    val_history: tuple[tuple[float, ...], ...]
    """Per epoch, per member holdout MSE."""
    source_rows: int
    """Source rows in the pooled data (those with a next observation)."""
    target_rows: int
    """Target rows in the pooled data (after the source rows)."""
    holdout: tuple[int, ...]
    """Pooled rows (source first, then target) of the holdout."""

    def to_dict(self) -> dict[str, Any]:
        values = dataclasses.asdict(self)
        values["config"] = self.config.to_dict()
        return values

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> GaussianInfo:
        values = dict(values)
        values["config"] = Config.from_dict(values["config"])
        for name in ("elites", "best_holdout_mse", "holdout"):
            values[name] = tuple(values[name])
        values["val_history"] = tuple(tuple(row) for row in values["val_history"])
        return cls(**values)


def pooled_arrays(source: Dataset | None, target: Dataset) -> tuple[np.ndarray, np.ndarray, int, int]:
    """(inputs [s, a], targets [s' - s, r], source rows, target rows) of D_src ∪ D_trg, rows
    with a next observation only, source first."""
    parts = [d for d in (source, target) if d is not None]
    rows = [usable_rows(d) for d in parts]
    obs = np.concatenate([d.observations[r] for d, r in zip(parts, rows, strict=True)])
    act = np.concatenate([d.actions[r] for d, r in zip(parts, rows, strict=True)])
    nxt = np.concatenate([d.next_observations[r] for d, r in zip(parts, rows, strict=True)])
    rew = np.concatenate([d.rewards[r] for d, r in zip(parts, rows, strict=True)])
    inputs = np.concatenate([obs, act], axis=1)
    targets = np.concatenate([nxt - obs, rew[:, None]], axis=1)
    n_source = len(rows[0]) if source is not None else 0
    return inputs, targets, n_source, len(rows[-1])


def train_gaussian(
    config: Config,
    source: Dataset | None,
    target: Dataset,
    seed: int,
    progress: Progress | None = None,
) -> tuple[GaussianDynamics, GaussianInfo]:
    """Train the ensemble on D_src ∪ D_trg (`source=None`: the target alone).

    `progress`, if given, is called after every epoch with a dict of that epoch's numbers.
    """
    if source is not None and (source.obs_dim, source.act_dim) != (target.obs_dim, target.act_dim):
        raise ValueError("source and target datasets have different observation or action dims")
    model = GaussianModel(config, target.obs_dim, target.act_dim)
    rng = np.random.default_rng(seed)
    key = jax.random.PRNGKey(seed)
    init_key, key = jax.random.split(key)
    inputs, targets, n_source, n_target = pooled_arrays(source, target)
    train_rows, hold_rows = split_holdout(
        np.arange(len(inputs)), config.holdout_ratio, config.max_holdout, rng
    )
    if len(train_rows) == 0 or len(hold_rows) == 0:
        raise ValueError(f"too few transitions for a holdout split ({len(inputs)} rows)")
    scaler = fit_scaler(inputs[train_rows])
    train_in = standardise(scaler, jnp.asarray(inputs[train_rows]))
    train_out = jnp.asarray(targets[train_rows])
    hold_in = standardise(scaler, jnp.asarray(inputs[hold_rows]))
    hold_out = jnp.asarray(targets[hold_rows])
    del inputs, targets

    params = model.init(init_key)
    opt_state = init_optimiser(config, params)
    order = bootstrap_indices(rng, config.num_members, len(train_rows))
    stopping = EarlyStopping(
        config.num_members, config.improvement_threshold, config.max_epochs_since_update, config.max_epochs
    )
    best_members = params["members"]
    clock = StepClock()
    steps = num_batches(len(train_rows), config.batch_size)
    history: list[tuple[float, ...]] = []
    start = time.perf_counter()
    while True:
        key, shuffle_key = jax.random.split(key)
        order = shuffle_rows(shuffle_key, order)
        params, opt_state, metrics = clock.time(
            order.shape,
            steps,
            lambda: train_epoch(model, params, opt_state, train_in, train_out, order),  # noqa: B023
        )
        val = np.asarray(holdout_mse(model, params, hold_in, hold_out), dtype=np.float64)
        history.append(tuple(map(float, val)))
        improved = stopping.update(val)
        if improved.any():
            best_members = take_improved(best_members, params["members"], jnp.asarray(improved))
        if progress is not None:
            progress(
                {
                    "epoch": stopping.epochs,
                    "holdout_mse": history[-1],
                    "improved": int(improved.sum()),
                    "epochs_since_update": stopping.since_update,
                    "grad_steps": clock.steps,
                    "steps_per_second": clock.rate,
                    **{k: float(v) for k, v in metrics.items()},
                }
            )
        stop_reason = stopping.stop_reason()
        if stop_reason is not None:
            break
    params = dict(params, members=best_members)
    elites = stopping.elites(config.num_elites)
    info = GaussianInfo(
        config=config,
        obs_dim=target.obs_dim,
        act_dim=target.act_dim,
        seed=seed,
        elites=elites,
        best_holdout_mse=tuple(map(float, stopping.best)),
        epochs=stopping.epochs,
        stop_reason=stop_reason,
        grad_steps=clock.steps,
        train_seconds=time.perf_counter() - start,
        steps_per_second=clock.rate,
        val_history=tuple(history),
        source_rows=n_source,
        target_rows=n_target,
        holdout=tuple(int(i) for i in hold_rows),
    )
    return make_dynamics(params, scaler, info), info


def make_dynamics(params: Params, scaler: Scaler, info: GaussianInfo) -> GaussianDynamics:
    model = GaussianModel(info.config, info.obs_dim, info.act_dim)
    return GaussianDynamics(
        params=jax.tree.map(jnp.asarray, params),
        scaler=jax.tree.map(jnp.asarray, scaler),
        elites=jnp.asarray(info.elites, dtype=jnp.int32),
        model=model,
    )


def untrained_dynamics(config: Config, obs_dim: int, act_dim: int, key: jax.Array) -> GaussianDynamics:
    """A freshly initialised model with an identity standardiser (speed benchmarks, tests)."""
    model = GaussianModel(config, obs_dim, act_dim)
    identity = {"mean": jnp.zeros(model.input_dim), "std": jnp.ones(model.input_dim)}
    elites = jnp.arange(config.num_elites, dtype=jnp.int32)
    return GaussianDynamics(params=model.init(key), scaler=identity, elites=elites, model=model)


# --- the model step ---


class StepDetails(NamedTuple):
    """Everything `step` computes, for tests and diagnostics."""

    mean: jax.Array
    """(E, B, D) every member's mean of [s', r] (absolute next state)."""
    std: jax.Array
    """(E, B, D) every member's std, exp(logvar / 2)."""
    member: jax.Array
    """(B,) the elite each row sampled from."""
    noise: jax.Array
    """(B, D) the standard-normal draw."""
    next_obs: jax.Array
    """(B, obs) the sampled next state."""
    raw_reward: jax.Array
    """(B,) the sampled reward."""
    uncertainty: jax.Array
    """(B,) max_k ||std_k||_2."""
    reward: jax.Array
    """(B,) raw_reward - penalty * uncertainty."""


def aleatoric_uncertainty(std: jax.Array) -> jax.Array:
    """MOPO's penalty u = max over all members of ||sigma_k||_2, (E, B, D) -> (B,)."""
    return jnp.max(jnp.linalg.norm(std, axis=-1), axis=0)


def step_details(
    dynamics: GaussianDynamics, obs: jax.Array, act: jax.Array, key: jax.Array, *, penalty: float
) -> StepDetails:
    """`step` with its intermediate values."""
    inputs = standardise(dynamics.scaler, jnp.concatenate([obs, act], axis=-1))
    mean, logvar = dynamics.model.forward(dynamics.params, inputs)
    mean = jnp.concatenate([mean[..., :-1] + obs, mean[..., -1:]], axis=-1)
    std = jnp.exp(0.5 * logvar)
    member_key, noise_key = jax.random.split(key)
    rows = jnp.arange(obs.shape[0])
    member = dynamics.elites[jax.random.randint(member_key, rows.shape, 0, dynamics.elites.shape[0])]
    noise = jax.random.normal(noise_key, mean.shape[1:], mean.dtype)
    sample = mean[member, rows] + std[member, rows] * noise
    uncertainty = aleatoric_uncertainty(std)
    raw_reward = sample[:, -1]
    reward = raw_reward - penalty * uncertainty
    return StepDetails(mean, std, member, noise, sample[:, :-1], raw_reward, uncertainty, reward)


def step(
    dynamics: GaussianDynamics, obs: jax.Array, act: jax.Array, key: jax.Array, *, penalty: float
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One model step for (B, obs) states and (B, act) actions -> (next_obs, penalised reward, u).

    Jittable; `penalty=0` gives the raw sampled reward.
    """
    details = step_details(dynamics, obs, act, key, penalty=penalty)
    return details.next_obs, details.reward, details.uncertainty


# --- cache ---


def cache_key(config: Config, source: Dataset | None, target: Dataset, seed: int) -> str:
    """sha256 of the model kind, config, datasets' checksums, seed and cache format."""
    identity = {
        "model": "mopo-gaussian",
        "format": CACHE_FORMAT,
        "config": config.to_dict(),
        "source": None if source is None else source.checksum(),
        "target": target.checksum(),
        "seed": int(seed),
    }
    return content_key(identity)


def cache_path(config: Config, source: Dataset | None, target: Dataset, seed: int) -> Path:
    return data_dir() / "dynamics" / f"gaussian-{cache_key(config, source, target, seed)}.msgpack"


def save(path: str | os.PathLike, dynamics: GaussianDynamics, info: GaussianInfo) -> None:
    write_model(path, CACHE_FORMAT, info.to_dict(), {"params": dynamics.params, "scaler": dynamics.scaler})


def load(path: str | os.PathLike) -> tuple[GaussianDynamics, GaussianInfo]:
    values, arrays = read_model(path, CACHE_FORMAT)
    info = GaussianInfo.from_dict(values)
    return make_dynamics(arrays["params"], arrays["scaler"], info), info


def load_or_train(
    config: Config,
    source: Dataset | None,
    target: Dataset,
    seed: int,
    progress: Progress | None = None,
    retrain: bool = False,
) -> tuple[GaussianDynamics, GaussianInfo]:
    """The cached model for these inputs, or train it and cache it (`retrain=True` always trains)."""

    def train():
        return train_gaussian(config, source, target, seed, progress)

    return cached(cache_path(config, source, target, seed), load, train, save, retrain, "gaussian dynamics")


def measure_steps_per_second(
    config: Config, obs_dim: int, act_dim: int, num_steps: int = 300, seed: int = 0
) -> float:
    """Ensemble gradient steps per second of one compiled epoch on synthetic data (compile excluded)."""
    model = GaussianModel(config, obs_dim, act_dim)
    rng = np.random.default_rng(seed)
    rows = num_steps * config.batch_size
    inputs = jnp.asarray(rng.normal(size=(rows, model.input_dim)), jnp.float32)
    targets = jnp.asarray(rng.normal(size=(rows, model.output_dim)), jnp.float32)
    params = model.init(jax.random.PRNGKey(seed))
    opt_state = init_optimiser(config, params)
    order = bootstrap_indices(rng, config.num_members, rows)
    compiled = train_epoch.lower(model, params, opt_state, inputs, targets, order).compile()
    start = time.perf_counter()
    jax.block_until_ready(compiled(params, opt_state, inputs, targets, order))
    return num_steps / (time.perf_counter() - start)
