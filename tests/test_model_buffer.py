"""The model buffer is a FIFO: kept rows in order, wrap-around overwrites the oldest."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mobody import model_buffer


def rows(values):
    values = jnp.asarray(values, jnp.float32)
    n = values.shape[0]
    return {
        "observations": jnp.repeat(values[:, None], 2, 1),
        "actions": values[:, None],
        "rewards": values,
        "next_observations": jnp.repeat(values[:, None], 2, 1) + 0.5,
        "terminals": jnp.zeros(n),
    }


def test_fifo_order_filter_and_wraparound():
    buffer = model_buffer.empty(5, obs_dim=2, act_dim=1)
    insert = jax.jit(model_buffer.insert)
    buffer = insert(buffer, rows([1, 2, 3]), jnp.array([True, False, True]))
    assert int(buffer.size) == 2 and int(buffer.pointer) == 2
    np.testing.assert_array_equal(np.asarray(buffer.data["rewards"][:2]), [1, 3])
    buffer = insert(buffer, rows([4, 5, 6, 7]), jnp.array([True, True, True, True]))
    # capacity 5: [1, 3, 4, 5, 6] then 7 overwrites the oldest (1)
    assert int(buffer.size) == 5 and int(buffer.pointer) == 1
    np.testing.assert_array_equal(np.asarray(buffer.data["rewards"]), [7, 3, 4, 5, 6])
    np.testing.assert_array_equal(np.asarray(buffer.data["next_observations"][0]), [7.5, 7.5])
    # nothing kept: nothing changes
    same = insert(buffer, rows([8, 9]), jnp.array([False, False]))
    np.testing.assert_array_equal(np.asarray(same.data["rewards"]), [7, 3, 4, 5, 6])
    assert int(same.pointer) == 1


def test_sample_only_filled_rows():
    buffer = model_buffer.insert(model_buffer.empty(100, 2, 1), rows([3, 4]), jnp.array([True, True]))
    batch = model_buffer.sample(buffer, jax.random.PRNGKey(0), 64)
    assert set(np.asarray(batch["rewards"]).tolist()) <= {3.0, 4.0}
