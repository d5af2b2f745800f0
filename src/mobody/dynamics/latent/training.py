"""Training the latent ensemble on source and target data, early-stopped on the target holdout (spec §4).

`train_latent(config, source, target, seed)`:

1. rows whose next observation is missing are left out; each domain is split into training rows
   and a holdout of min(ratio N, cap) rows (caps 1000 source, 500 target);
2. each member draws its own bootstrap of each domain's training rows, once;
3. an epoch (the authors' default `train_together=0` branch) is one pass of source batches (source
   loss, psi_src) and then `target_passes` passes of target batches (target loss, psi_trg), each
   member's rows reshuffled once per epoch (the target passes share that order, as the authors).
   Each block of passes is one jitted `lax.scan` over the pre-shuffled index batches;
4. after each epoch, every member's next-state MSE on the target holdout in inference mode
   (z = mu); a member whose MSE drops by more than 1% of its best gets a snapshot of all its
   blocks; training stops after 5 epochs with no member improving (or at `max_epochs`);
5. the snapshots are restored and the 5 members with the lowest best holdout MSE are the elites.

Adam (lr 1e-3, no weight decay) keeps one state per block. A batch of one domain does not use
the other domain's action encoder; in the authors' torch code that encoder's gradient is then
None and Adam skips it (no update, no moment decay, its own step count), and so does
`train_passes`. (Treating it as a zero gradient instead would keep moving it on momentum for
~10 steps after every target block.)

The variants (`Config.train_domains`): `target_only` runs only the target block; `combined` runs
one pass per epoch over the union of both domains' training rows, all with the target loss and
the target action encoder; `pretrain_finetune` runs a source-only phase (early stopping on the
source holdout), then copies psi_src into psi_trg (separate encoders) and runs a target-only phase
with a fresh optimiser state (early stopping on the target holdout, which picks the elites).

Deliberate deviations from the authors' code (DYN:731-978):

- the short last batch of a pass is padded and masked (losses.py) instead of being a smaller batch;
- holdout split, bootstrap and shuffles use NumPy/JAX generators seeded from `seed`, so a run is
  deterministic for a seed (the authors seed torch globally);
- the source-holdout MSE (logged only, as the authors) is taken after the first block of an epoch;
- no DARA-based source augmentation (`train_with_src_threshold`, off by default in the authors' code).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import time
from typing import Any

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
from mobody.dynamics.latent.config import DOMAINS, Config, LatentInfo
from mobody.dynamics.latent.losses import batch_loss, draw_noise
from mobody.dynamics.latent.model import LatentModel, Params
from mobody.errors import MobodyError
from mobody.model_files import Checkpoint

log = logging.getLogger(__name__)

DATA_FIELDS = ("observations", "actions", "next_observations", "rewards")


def device_arrays(dataset: Dataset, rows: np.ndarray) -> dict[str, jax.Array]:
    return {name: jnp.asarray(getattr(dataset, name)[rows]) for name in DATA_FIELDS}


@functools.partial(jax.jit, static_argnames=("model", "domain"))
def holdout_mse(model: LatentModel, params: Params, data: dict[str, jax.Array], domain: str) -> jax.Array:
    """Per-member next-state MSE in inference mode (z = mu), (E,): the early-stopping metric."""
    prediction = model.predict(params, data["observations"], data["actions"], domain)
    return jnp.mean((prediction - data["next_observations"]) ** 2, axis=(1, 2))


OptState = dict[str, optax.OptState]
"""Adam state per block."""


def init_optimiser(config: Config, params: Params) -> OptState:
    """One Adam state per block (each with its own step count, as torch's per-parameter state)."""
    tx = optax.adam(config.lr)
    return {name: tx.init(block) for name, block in params.items()}


def trained_blocks(model: LatentModel, domain: str) -> tuple[str, ...]:
    """The blocks a domain's batch loss uses: every block but the other domain's action encoder.

    In the authors' code the other encoder's gradient is None on such a batch, and torch's Adam
    skips it: no update and no moment decay. `train_passes` leaves it and its Adam state alone.
    The 2025 code's decay term (`encoder_2025`) covers every layer, so there it is trained too.
    """
    every_layer = model.config.single_action_encoder or model.config.encoder_loss == "decay_2025"
    unused = set() if every_layer else {f"action_{d}" for d in DOMAINS if d != domain}
    return tuple(name for name in model.blocks() if name not in unused)


@functools.partial(jax.jit, static_argnames=("model", "domain", "passes"))
def train_passes(
    model: LatentModel,
    params: Params,
    opt_state: OptState,
    data: dict[str, jax.Array],
    order: jax.Array,
    key: jax.Array,
    domain: str,
    passes: int,
) -> tuple[Params, OptState, dict[str, jax.Array]]:
    """`passes` passes over one domain's rows in each member's order (E, N): one scan of Adam steps.

    Adam runs on each parameter array as it is. (Raveling a block into one vector, for fewer
    fused ops, made XLA concatenate every gradient into that vector: about 40 ms of a 130 ms step
    on an AMD EPYC, docs/benchmarks.md.) Returns the new parameters, optimiser state and the
    per-step metrics averaged.
    """
    bs = model.config.batch_size
    idx, mask = batch_indices(order, bs, passes)
    keys = jax.random.split(key, idx.shape[0])
    tx = optax.adam(model.config.lr)
    names = trained_blocks(model, domain)

    def loss_fn(trained, batch, noise):
        return batch_loss(model, dict(params, **trained), batch, noise, domain)

    def body(carry, xs):
        trained, opts = carry
        rows, row_mask, k = xs
        batch = {name: data[name][rows] for name in DATA_FIELDS}
        batch["mask"] = row_mask
        noise = draw_noise(k, model, bs)
        (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(trained, batch, noise)
        new_trained, new_opts = {}, {}
        for name in names:
            updates, new_opts[name] = tx.update(grads[name], opts[name], trained[name])
            new_trained[name] = optax.apply_updates(trained[name], updates)
        return (new_trained, new_opts), metrics

    carry = ({name: params[name] for name in names}, {name: opt_state[name] for name in names})
    (trained, opts), metrics = jax.lax.scan(body, carry, (idx, mask, keys))
    return dict(params, **trained), dict(opt_state, **opts), jax.tree.map(jnp.mean, metrics)


@dataclasses.dataclass
class _Block:
    """One domain's share of an epoch: its rows on device, each member's order, passes."""

    data: dict[str, jax.Array]
    order: jax.Array
    domain: str
    passes: int


_SCHEDULE_FIELDS = (
    "num_elites",
    "holdout_ratio",
    "max_source_holdout",
    "max_target_holdout",
    "max_epochs_since_update",
    "improvement_threshold",
    "max_epochs",
    "target_passes",
    "max_source_rows",
    "train_domains",
)
"""Config fields that do not enter a pass; the compiled pass is shared across their values."""


def pass_model(model: LatentModel) -> LatentModel:
    """The model with the schedule-only fields canonical: the static argument of the jitted passes."""
    defaults = dataclasses.replace(Config(), num_members=model.config.num_members, num_elites=1)
    config = dataclasses.replace(model.config, **{f: getattr(defaults, f) for f in _SCHEDULE_FIELDS})
    return LatentModel(config, model.obs_dim, model.act_dim)


class _Clock(StepClock):
    """The step clock of the latent ensemble's pass calls."""

    def run(self, model: LatentModel, params, opt_state, block: _Block, key):
        signature = (block.domain, block.passes, block.order.shape)
        steps = block.passes * num_batches(block.order.shape[1], model.config.batch_size)
        return self.time(
            signature,
            steps,
            lambda: train_passes(
                pass_model(model), params, opt_state, block.data, block.order, key, block.domain, block.passes
            ),
        )


@dataclasses.dataclass
class _PhaseResult:
    params: Params
    best: np.ndarray
    epochs: int
    stop_reason: str
    val_history: list[tuple[float, ...]]
    source_history: list[tuple[float, ...]]


@dataclasses.dataclass
class _Resume:
    """A training's checkpoint: where its epochs go, the saved one (if any), and what else its
    record holds (the wall time so far, the finished pretraining's epochs)."""

    checkpoint: Checkpoint
    saved: tuple[dict, Any] | None
    started: float
    extra: dict

    def saved_phase(self) -> str | None:
        return None if self.saved is None else self.saved[0]["phase"]


def _training_state(params, opt_state, best_params, key, blocks: list[_Block]) -> dict:
    """What a checkpoint holds of a phase's arrays (the rest of its record is JSON)."""
    orders = [block.order for block in blocks]
    return {"params": params, "opt_state": opt_state, "best": best_params, "key": key, "orders": orders}


def _fit(
    model: LatentModel,
    params: Params,
    blocks: list[_Block],
    val_data: dict[str, jax.Array],
    val_domain: str,
    source_val: dict[str, jax.Array] | None,
    key: jax.Array,
    clock: _Clock,
    progress: Progress | None,
    phase: str,
    deadline: float | None = None,
    resume: _Resume | None = None,
) -> _PhaseResult:
    """Epochs of `blocks` until early stopping on `val_data` (or `deadline`); returns the restored
    snapshots. With `resume`, every epoch is checkpointed and a saved epoch of this phase is the
    starting point."""
    config = model.config
    opt_state = init_optimiser(config, params)
    stopping = EarlyStopping(
        config.num_members,
        config.improvement_threshold,
        config.max_epochs_since_update,
        config.max_epochs,
        deadline,
    )
    best_params = params
    val_history, source_history = [], []
    stop_reason = None

    def state():
        return _training_state(params, opt_state, best_params, key, blocks)

    restored = None
    if resume is not None and resume.saved_phase() == phase:
        info, raw = resume.saved
        restored = resume.checkpoint.restore(state(), raw)
    if restored is not None:
        params, opt_state, best_params, key = (restored[k] for k in ("params", "opt_state", "best", "key"))
        for block, order in zip(blocks, restored["orders"], strict=True):
            block.order = order
        stopping.restore(info["stopping"])
        clock.restore(info["clock"])
        val_history = [tuple(v) for v in info["val_history"]]
        source_history = [tuple(v) for v in info["source_history"]]
        where = resume.checkpoint.path
        log.warning("latent dynamics: resuming %s after epoch %d (%s)", phase, stopping.epochs, where)
        stop_reason = stopping.stop_reason()  # cut off after its last epoch's checkpoint
    while stop_reason is None:
        epoch = stopping.epochs + 1
        metrics: dict[str, Any] = {}
        for i, block in enumerate(blocks):
            key, shuffle_key, train_key = jax.random.split(key, 3)
            block.order = shuffle_rows(shuffle_key, block.order)
            params, opt_state, block_metrics = clock.run(model, params, opt_state, block, train_key)
            prefix = "combined" if phase == "combined" else block.domain
            metrics.update({f"{prefix}/{k}": float(v) for k, v in block_metrics.items()})
            if i == 0 and source_val is not None:
                source_mse = holdout_mse(pass_model(model), params, source_val, "source")
                source_history.append(tuple(map(float, source_mse)))
        val = np.asarray(holdout_mse(pass_model(model), params, val_data, val_domain), dtype=np.float64)
        val_history.append(tuple(map(float, val)))
        improved = stopping.update(val)
        if improved.any():
            best_params = take_improved(best_params, params, jnp.asarray(improved))
        stop_reason = stopping.stop_reason()
        if resume is not None:
            record = {"phase": phase, "stopping": stopping.state(), "clock": clock.state(),
                      "val_history": val_history, "source_history": source_history,
                      "train_seconds": time.perf_counter() - resume.started, **resume.extra}  # fmt: skip
            resume.checkpoint.save(state(), record)
        if progress is not None:
            progress(
                {
                    "phase": phase,
                    "epoch": epoch,
                    "holdout_mse": val_history[-1],
                    "improved": int(improved.sum()),
                    "epochs_since_update": stopping.since_update,
                    "grad_steps": clock.steps,
                    "steps_per_second": clock.rate,
                    **metrics,
                }
            )
    return _PhaseResult(best_params, stopping.best, stopping.epochs, stop_reason, val_history, source_history)


def finetune_start(config: Config, params: Params) -> Params:
    """pretrain_finetune: the target phase starts from the source model, psi_trg from psi_src."""
    params = dict(params)
    if not config.single_action_encoder:
        params["action_target"] = params["action_source"]
    return params


def check_data(config: Config, source: Dataset | None, target: Dataset) -> None:
    """Refuse (MobodyError) datasets this config cannot train on, before anything is written:
    a missing source, other dims, or too few rows for a domain's train/holdout split."""
    needs_source = config.train_domains != "target_only"
    if needs_source and source is None:
        raise MobodyError(f"train_domains={config.train_domains!r} needs source data")
    if source is not None and (source.obs_dim, source.act_dim) != (target.obs_dim, target.act_dim):
        raise MobodyError("source and target datasets have different observation or action dims")
    domains = [("target", target, config.max_target_holdout, True)]
    if needs_source:  # the source holdout is only logged, except pretrain_finetune's source phase
        domains.append(
            ("source", source, config.max_source_holdout, config.train_domains == "pretrain_finetune")
        )
    for name, data, cap, needs_holdout in domains:
        usable = len(usable_rows(data))
        held = holdout_size(usable, config.holdout_ratio, cap)
        if usable - held == 0 or (needs_holdout and held == 0):
            raise MobodyError(
                f"{len(data)} {name} rows ({usable} with a next observation) are too few for the dynamics"
                f" model's train/holdout split ({config.holdout_ratio:g} held out): use more {name} data"
            )


def train_latent(
    config: Config,
    source: Dataset | None,
    target: Dataset,
    seed: int,
    progress: Progress | None = None,
    deadline: float | None = None,
    checkpoint: Checkpoint | None = None,
) -> tuple[Params, LatentInfo]:
    """Train the ensemble; returns the restored snapshot parameters and a `LatentInfo`.

    `source` may be None only for `train_domains="target_only"`. `progress`, if given, is called
    after every epoch with a dict of that epoch's numbers. `deadline` (a `time.perf_counter()`
    value) ends training after the epoch that passes it (`stop_reason` "time_limit").
    `checkpoint` gets every finished epoch; a training started again with the same arguments
    resumes from its saved epoch and returns what an uninterrupted one returns (timings aside).
    """
    check_data(config, source, target)
    needs_source = config.train_domains != "target_only"
    model = LatentModel(config, target.obs_dim, target.act_dim)
    e = config.num_members
    rng = np.random.default_rng(seed)
    key = jax.random.PRNGKey(seed)
    init_key, key = jax.random.split(key)

    trg_train, trg_hold = split_holdout(
        usable_rows(target), config.holdout_ratio, config.max_target_holdout, rng
    )
    trg_data, trg_val = device_arrays(target, trg_train), device_arrays(target, trg_hold)
    src_hold = np.zeros(0, dtype=np.int64)
    src_val = src_data = None
    if needs_source:
        src_train, src_hold = split_holdout(
            usable_rows(source), config.holdout_ratio, config.max_source_holdout, rng
        )
        src_train = subsample_rows(src_train, config.max_source_rows, rng)
        src_data = device_arrays(source, src_train)
        src_val = device_arrays(source, src_hold) if len(src_hold) else None

    params = pass_model(model).init(init_key)
    clock = _Clock()
    start = time.perf_counter()
    resume = None
    if checkpoint is not None:
        saved = checkpoint.read()
        start -= 0.0 if saved is None else saved[0]["train_seconds"]
        resume = _Resume(checkpoint, saved, start, {})
    pretrain_epochs = 0
    mode = config.train_domains
    if mode == "both":
        blocks = [
            _Block(src_data, bootstrap_indices(rng, e, len(src_train)), "source", 1),
            _Block(trg_data, bootstrap_indices(rng, e, len(trg_train)), "target", config.target_passes),
        ]
    elif mode == "target_only":
        blocks = [_Block(trg_data, bootstrap_indices(rng, e, len(trg_train)), "target", config.target_passes)]
    elif mode == "combined":
        union = {k: jnp.concatenate([src_data[k], trg_data[k]]) for k in DATA_FIELDS}
        blocks = [_Block(union, bootstrap_indices(rng, e, len(src_train) + len(trg_train)), "target", 1)]
    else:  # pretrain_finetune
        key, phase_key = jax.random.split(key)
        pre_block = _Block(src_data, bootstrap_indices(rng, e, len(src_train)), "source", 1)
        blocks = [_Block(trg_data, bootstrap_indices(rng, e, len(trg_train)), "target", config.target_passes)]
        finished = resume is not None and resume.saved_phase() == "finetune"  # the pretraining had
        if finished:  # unless the saved finetuning epoch does not fit: then both phases start over
            template = _training_state(params, init_optimiser(config, params), params, key, blocks)
            finished = resume.checkpoint.restore(template, resume.saved[1]) is not None
            resume.saved = resume.saved if finished else None
        if finished:
            pretrain_epochs = resume.saved[0]["pretrain_epochs"]
        else:
            pre = _fit(
                model, params, [pre_block], src_val, "source", None, phase_key, clock, progress,
                "pretrain", deadline, resume,
            )  # fmt: skip
            params, pretrain_epochs = finetune_start(config, pre.params), pre.epochs
        if resume is not None:
            resume.extra = {"pretrain_epochs": pretrain_epochs}
    phase = {"pretrain_finetune": "finetune"}.get(mode, mode)
    result = _fit(
        model, params, blocks, trg_val, "target", src_val, key, clock, progress, phase, deadline, resume
    )
    elites = tuple(int(i) for i in np.argsort(result.best, kind="stable")[: config.num_elites])
    info = LatentInfo(
        config=config,
        obs_dim=target.obs_dim,
        act_dim=target.act_dim,
        seed=seed,
        elites=elites,
        best_holdout_mse=tuple(map(float, result.best)),
        epochs=result.epochs,
        stop_reason=result.stop_reason,
        grad_steps=clock.steps,
        train_seconds=time.perf_counter() - start,
        steps_per_second=clock.rate,
        target_val_history=tuple(result.val_history),
        source_val_history=tuple(result.source_history),
        source_holdout=tuple(int(i) for i in src_hold),
        target_holdout=tuple(int(i) for i in trg_hold),
        pretrain_epochs=pretrain_epochs,
        target_rows=len(target),
        target_checksum=target.checksum(),
    )
    return result.params, info


def measure_steps_per_second(
    config: Config, obs_dim: int, act_dim: int, num_steps: int = 300, seed: int = 0
) -> float:
    """Ensemble gradient steps per second of one compiled pass on synthetic data (compile excluded)."""
    model = LatentModel(config, obs_dim, act_dim)
    rng = np.random.default_rng(seed)
    rows = num_steps * config.batch_size
    data = {
        "observations": jnp.asarray(rng.normal(size=(rows, obs_dim)), jnp.float32),
        "actions": jnp.asarray(rng.uniform(-1, 1, (rows, act_dim)), jnp.float32),
        "next_observations": jnp.asarray(rng.normal(size=(rows, obs_dim)), jnp.float32),
        "rewards": jnp.asarray(rng.normal(size=rows), jnp.float32),
    }
    params = model.init(jax.random.PRNGKey(seed))
    opt_state = init_optimiser(config, params)
    order = bootstrap_indices(rng, config.num_members, rows)
    key = jax.random.PRNGKey(seed + 1)
    compiled = train_passes.lower(
        pass_model(model), params, opt_state, data, order, key, "source", 1
    ).compile()
    start = time.perf_counter()
    jax.block_until_ready(compiled(params, opt_state, data, order, key))
    return num_steps / (time.perf_counter() - start)
