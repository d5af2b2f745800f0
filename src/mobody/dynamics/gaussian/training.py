"""Training the Gaussian ensemble on D_src ∪ D_trg, early-stopped on a pooled holdout (`train_gaussian`)."""

from __future__ import annotations

import functools
import logging
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mobody.data.dataset import Dataset
from mobody.dynamics.fitting import (
    EarlyStopping,
    Progress,
    StepClock,
    batch_indices,
    bootstrap_indices,
    holdout_size,
    num_batches,
    shuffle_rows,
    split_holdout,
    subsample_rows,
    take_improved,
    usable_rows,
)
from mobody.dynamics.gaussian.config import Config, GaussianInfo
from mobody.dynamics.gaussian.inference import GaussianDynamics, make_dynamics
from mobody.dynamics.gaussian.losses import batch_loss
from mobody.dynamics.gaussian.model import GaussianModel, Params, fit_scaler, standardise
from mobody.errors import MobodyError
from mobody.model_files import Checkpoint

log = logging.getLogger(__name__)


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

    Adam runs on each parameter array as it is (not raveled into one vector: XLA then
    concatenates every gradient, which is slow on CPU; see `latent.training.train_passes`).
    Returns the new parameters, optimiser state and mean metrics.
    """
    idx, mask = batch_indices(order, model.config.batch_size)
    tx = optax.adam(model.config.lr)

    def body(carry, xs):
        params, opt_state = carry
        rows, row_mask = xs

        def loss_fn(p):
            return batch_loss(model, p, inputs[rows], targets[rows], row_mask)

        (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), metrics

    (params, opt_state), metrics = jax.lax.scan(body, (params, opt_state), (idx, mask))
    return params, opt_state, jax.tree.map(jnp.mean, metrics)


def init_optimiser(config: Config, params: Params) -> optax.OptState:
    return optax.adam(config.lr).init(params)


@functools.partial(jax.jit, static_argnames="model")
def holdout_mse(model: GaussianModel, params: Params, inputs: jax.Array, targets: jax.Array) -> jax.Array:
    """Per-member MSE of the mean over all outputs [s' - s, r], (E,): the early-stopping metric."""
    mean, _ = model.forward(params, inputs)
    return jnp.mean((mean - targets) ** 2, axis=(1, 2))


def pooled_arrays(
    source: Dataset | None,
    target: Dataset,
    max_source_rows: int | None = None,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray, int, int]:
    """(inputs [s, a], targets [s' - s, r], source rows, target rows) of D_src ∪ D_trg, rows
    with a next observation only, source first; at most `max_source_rows` source rows, a random
    subset drawn with `rng` (`Config.max_source_rows`; no draw when every row fits)."""
    parts = [d for d in (source, target) if d is not None]
    rows = [usable_rows(d) for d in parts]
    if source is not None and max_source_rows is not None:
        rows[0] = subsample_rows(rows[0], max_source_rows, rng)
    obs = np.concatenate([d.observations[r] for d, r in zip(parts, rows, strict=True)])
    act = np.concatenate([d.actions[r] for d, r in zip(parts, rows, strict=True)])
    nxt = np.concatenate([d.next_observations[r] for d, r in zip(parts, rows, strict=True)])
    rew = np.concatenate([d.rewards[r] for d, r in zip(parts, rows, strict=True)])
    inputs = np.concatenate([obs, act], axis=1)
    targets = np.concatenate([nxt - obs, rew[:, None]], axis=1)
    n_source = len(rows[0]) if source is not None else 0
    return inputs, targets, n_source, len(rows[-1])


def check_data(config: Config, source: Dataset | None, target: Dataset) -> None:
    """Refuse (MobodyError) datasets the ensemble cannot train on, before anything is written:
    other dims, or too few pooled rows for the train/holdout split."""
    if source is not None and (source.obs_dim, source.act_dim) != (target.obs_dim, target.act_dim):
        raise MobodyError("source and target datasets have different observation or action dims")
    rows = sum(len(usable_rows(d)) for d in (source, target) if d is not None)
    held = holdout_size(rows, config.holdout_ratio, config.max_holdout)
    if held == 0 or rows - held == 0:
        raise MobodyError(
            f"{rows} transitions are too few for the dynamics model's train/holdout split"
            f" ({config.holdout_ratio:g} held out): use more data"
        )


def train_gaussian(
    config: Config,
    source: Dataset | None,
    target: Dataset,
    seed: int,
    progress: Progress | None = None,
    checkpoint: Checkpoint | None = None,
) -> tuple[GaussianDynamics, GaussianInfo]:
    """Train the ensemble on D_src ∪ D_trg (`source=None`: the target alone).

    `progress`, if given, is called after every epoch with a dict of that epoch's numbers.
    `checkpoint` gets every finished epoch; a training started again with the same arguments
    resumes from its saved epoch and returns what an uninterrupted one returns (timings aside).
    """
    check_data(config, source, target)
    model = GaussianModel(config, target.obs_dim, target.act_dim)
    rng = np.random.default_rng(seed)
    key = jax.random.PRNGKey(seed)
    init_key, key = jax.random.split(key)
    inputs, targets, n_source, n_target = pooled_arrays(source, target, config.max_source_rows, rng)
    train_rows, hold_rows = split_holdout(
        np.arange(len(inputs)), config.holdout_ratio, config.max_holdout, rng
    )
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
    stop_reason = None

    def state():
        return {"params": params, "opt_state": opt_state, "best": best_members, "order": order, "key": key}

    saved = None if checkpoint is None else checkpoint.read()
    restored = None if saved is None else checkpoint.restore(state(), saved[1])
    if restored is not None:
        record = saved[0]
        params, opt_state, best_members, order, key = (
            restored[k] for k in ("params", "opt_state", "best", "order", "key")
        )
        stopping.restore(record["stopping"])
        clock.restore(record["clock"])
        history = [tuple(v) for v in record["val_history"]]
        start -= record["train_seconds"]
        log.warning("gaussian dynamics: resuming after epoch %d (%s)", stopping.epochs, checkpoint.path)
        stop_reason = stopping.stop_reason()  # cut off after its last epoch's checkpoint
    while stop_reason is None:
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
        stop_reason = stopping.stop_reason()
        if checkpoint is not None:
            record = {"stopping": stopping.state(), "clock": clock.state(), "val_history": history,
                      "train_seconds": time.perf_counter() - start}  # fmt: skip
            checkpoint.save(state(), record)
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
