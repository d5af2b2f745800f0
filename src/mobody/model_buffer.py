"""A fixed-capacity FIFO buffer of model-generated transitions that lives inside jitted code.

Rollouts produce a fixed number of candidate rows of which only some are kept (the
uncertainty filter, terminated branches); `insert` writes the kept rows, in order, at the
write pointer with wrap-around, overwriting the oldest. Shapes never change, so the buffer can
sit in an algorithm's state, be checkpointed with it and be sampled inside `lax.scan`.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

FIELDS = ("observations", "actions", "rewards", "next_observations", "terminals")


class ModelBuffer(flax.struct.PyTreeNode):
    data: dict
    pointer: jax.Array  # next row to write
    size: jax.Array  # rows filled (<= capacity)

    @property
    def capacity(self) -> int:
        return self.data["rewards"].shape[0]


def empty(capacity: int, obs_dim: int, act_dim: int) -> ModelBuffer:
    data = {
        "observations": jnp.zeros((capacity, obs_dim), jnp.float32),
        "actions": jnp.zeros((capacity, act_dim), jnp.float32),
        "rewards": jnp.zeros((capacity,), jnp.float32),
        "next_observations": jnp.zeros((capacity, obs_dim), jnp.float32),
        "terminals": jnp.zeros((capacity,), jnp.float32),
    }
    return ModelBuffer(data=data, pointer=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def insert(buffer: ModelBuffer, rows: dict, keep: jax.Array) -> ModelBuffer:
    """Append the rows where `keep` is true (in their order), overwriting the oldest rows."""
    capacity = buffer.capacity
    count = keep.shape[0]
    if count > capacity:
        raise ValueError(f"{count} candidate rows do not fit a buffer of {capacity}")
    order = jnp.argsort(~keep, stable=True)  # kept rows first, in order
    kept = jnp.sum(keep.astype(jnp.int32))
    valid = jnp.arange(count) < kept
    positions = (buffer.pointer + jnp.arange(count)) % capacity
    # rows past `kept` write to a scratch position that is restored: point them at themselves
    data = {}
    for name in FIELDS:
        new = rows[name][order]
        old = buffer.data[name][positions]
        mask = valid.reshape((-1,) + (1,) * (new.ndim - 1))
        data[name] = buffer.data[name].at[positions].set(jnp.where(mask, new, old))
    return ModelBuffer(
        data=data,
        pointer=(buffer.pointer + kept) % capacity,
        size=jnp.minimum(buffer.size + kept, capacity),
    )


def sample(buffer: ModelBuffer, key: jax.Array, batch: int) -> dict:
    """Uniform rows of the filled part. An empty buffer has no rows to give: its sample is NaN
    (never rows of zeros a learner would silently train on), and `is_empty` says why; the
    engine stops such a run with that reason (the `empty_model_buffer` metric)."""
    rows = jax.random.randint(key, (batch,), 0, jnp.maximum(buffer.size, 1))
    empty = is_empty(buffer)
    return {name: jnp.where(empty, jnp.nan, buffer.data[name][rows]) for name in FIELDS}


def is_empty(buffer: ModelBuffer) -> jax.Array:
    return buffer.size == 0
