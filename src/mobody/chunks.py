"""The compiled training chunk every algorithm runs in: the buffers on the device, one step (sample
the algorithm's `draws`, `update` once), `lax.scan` over a chunk of steps with the periodic phase
inside, and the evaluation policy. Below the algorithms (REAG compiles its CQL critics with it)
and the run engine (`mobody.train`), which adds evaluation, logging and checkpoints around it.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from mobody.algos.base import Spec
from mobody.algos.protocol import from_module
from mobody.data.dataset import Dataset
from mobody.evaluate import EpisodePolicy

BUFFER_FIELDS = ("observations", "actions", "rewards", "next_observations", "terminals")
"""The dataset fields every buffer holds (plus `next_observation_missing`)."""


def buffers_from(datasets: dict[str, Dataset]) -> dict[str, dict[str, jax.Array]]:
    """Device arrays of each named dataset (terminals as float 0/1), with
    `next_observation_missing` (float 0/1; 1 where a terminal row's next observation is a
    placeholder) for the learners that must not read those rows' next observations."""
    buffers = {}
    for name, dataset in datasets.items():
        arrays = {field: getattr(dataset, field) for field in BUFFER_FIELDS}
        arrays["terminals"] = arrays["terminals"].astype(np.float32)
        missing = dataset.next_observation_missing
        arrays["next_observation_missing"] = (
            np.zeros(len(dataset), np.float32) if missing is None else missing.astype(np.float32)
        )
        buffers[name] = {k: jnp.asarray(v) for k, v in arrays.items()}
    return buffers


def make_step(algo, config, spec: Spec) -> Callable:
    """(state, buffers, key) -> (state, metrics): sample the algorithm's draws, update once."""
    algo = from_module(algo, required=("draws", "update"))
    draws = algo.draws(config)

    def sample(buffers, key):
        keys = jax.random.split(key, len(draws))
        batch = {}
        for k, (name, (buffer, size, *window)) in zip(keys, draws.items(), strict=True):
            arrays = buffers[buffer]
            rows = jax.random.randint(k, (size,), 0, arrays["rewards"].shape[0])
            if window:
                batch[name] = windows_at(arrays, rows, window[0])
            else:
                batch[name] = {field: array[rows] for field, array in arrays.items()}
        return batch

    def step(state, buffers, key):
        sample_key, update_key = jax.random.split(key)
        return algo.update(config, spec, state, sample(buffers, sample_key), update_key)

    return step


def windows_at(arrays: dict, starts: jax.Array, length: int) -> dict:
    """The windows of `length` consecutive rows from each start, cut at the end of the start's
    episode (`arrays["episode_last"]`, the index of its last row): every field (rows, length, ...)
    and `mask` (rows, length), 1 on rows of the episode, 0 on the padding after its end (which
    repeats the episode's last row)."""
    last = arrays["episode_last"][starts][:, None]
    index = starts[:, None] + jnp.arange(length)
    mask = index <= last
    index = jnp.minimum(index, last)
    return {field: array[index] for field, array in arrays.items()} | {"mask": mask.astype(jnp.float32)}


def periodic_in_blocks(algo, config, length: int, start: int) -> bool:
    """Whether a chunk of `length` steps from step `start` runs its periodic phase structurally,
    once per block of `period` steps: only when the period divides both (else the chunk would
    refresh at its start, off the period's grid). Chunks of one length compile to two programs."""
    period = from_module(algo, required=("draws", "update")).period(config)
    return period is not None and length % period == 0 and start % period == 0


def make_chunk(
    algo,
    config,
    spec: Spec,
    length: int,
    jit: bool = True,
    seed_axis: str | None = None,
    start: int = 0,
) -> Callable:
    """jit(state, buffers, models, key) -> (state, mean metrics): `length` scanned steps, the i-th
    with key `split(key, length)[i]` (so a chunk equals the same steps done one by one);
    `jit=False` gives the function itself (`SeedGroup` vmaps it over seeds, under the vmap axis
    name `seed_axis`: every seed is at the same step, so whether the periodic phase is due is
    taken once for all of them, and stays a branch instead of becoming a select that would run
    the periodic phase at every step).

    An algorithm with a periodic phase (`period(config)` steps apart, e.g. MOBODY's model
    rollouts) gets `periodic(config, spec, state, buffers, models, key)` before every step whose
    index is a multiple of the period: structurally (a scan of [periodic; inner scan]) when the
    period divides the chunk's length and its first step `start` (`periodic_in_blocks`), else by a
    per-step `lax.cond`.
    """
    algo = from_module(algo, required=("draws", "update"))
    step = make_step(algo, config, spec)
    period = algo.period(config)

    def plain(state, buffers, keys):
        def body(state, step_key):
            return step(state, buffers, step_key)

        return jax.lax.scan(body, state, keys)

    def chunk(state, buffers, models, key):
        keys = jax.random.split(key, length)
        if period is None:
            state, metrics = plain(state, buffers, keys)
        elif periodic_in_blocks(algo, config, length, start):

            def block(state, block_keys):
                periodic_key = jax.random.fold_in(block_keys[0], 1)
                state = algo.periodic(config, spec, state, buffers, models, periodic_key)
                return plain(state, buffers, block_keys)

            state, metrics = jax.lax.scan(
                block, state, keys.reshape(length // period, period, *keys.shape[1:])
            )
            metrics = jax.tree.map(lambda m: m.reshape(length, *m.shape[2:]), metrics)
        else:

            def body(state, step_key):
                due = (algo.step_count(state) % period) == 0
                if seed_axis is not None:  # the same for every seed: unbatched, a real branch
                    due = jax.lax.pmax(due.astype(jnp.int32), seed_axis) > 0
                periodic_key = jax.random.fold_in(step_key, 1)
                state = jax.lax.cond(
                    due,
                    lambda s: algo.periodic(config, spec, s, buffers, models, periodic_key),
                    lambda s: s,
                    state,
                )
                return step(state, buffers, step_key)

            state, metrics = jax.lax.scan(body, state, keys)
        return state, jax.tree.map(jnp.mean, metrics)

    return jax.jit(chunk) if jit else chunk


def episode_policy(algo, config, spec: Spec) -> Callable:
    """state -> the `EpisodePolicy` evaluation runs: the algorithm's `episode_start` and
    `act_in_episode` hooks, each jitted once (a context such as a Decision Transformer's last
    steps stays on the device between calls; for the others it is empty and `act` decides)."""
    algo = from_module(algo)
    start = jax.jit(lambda state, obs: algo.episode_start(config, spec, state, obs))
    step = jax.jit(
        lambda state, context, obs, rewards: algo.act_in_episode(config, spec, state, context, obs, rewards)
    )
    return lambda state: EpisodePolicy(state, start, step)


def all_finite(tree) -> bool:
    leaves = [
        jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)
    ]
    return bool(jnp.all(jnp.stack(leaves))) if leaves else True
