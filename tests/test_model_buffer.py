"""The model buffer is a FIFO: kept rows in order, wrap-around overwrites the oldest."""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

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


def test_an_empty_buffer_gives_no_rows_to_train_on():
    """Sampling before any row was kept gives NaN (never silent zeros), and the engine stops the
    run with the reason (the `empty_model_buffer` metric)."""
    buffer = model_buffer.empty(8, 3, 2)
    assert bool(model_buffer.is_empty(buffer))
    rows = model_buffer.sample(buffer, jax.random.PRNGKey(0), 4)
    assert all(np.isnan(np.asarray(v)).all() for v in rows.values())
    kept = {name: jnp.ones((2,) + v.shape[1:]) for name, v in buffer.data.items()}
    filled = model_buffer.insert(buffer, kept, jnp.array([True, False]))
    assert not bool(model_buffer.is_empty(filled))
    assert all(
        np.isfinite(np.asarray(v)).all()
        for v in model_buffer.sample(filled, jax.random.PRNGKey(0), 4).values()
    )


def test_the_engine_names_an_empty_model_buffer(tmp_path, monkeypatch):
    import dataclasses

    from mobody.algos import mobody
    from mobody.train import Run, TrainConfig, TrainingDiverged

    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    sys.path.insert(0, str(Path(__file__).parent))
    from test_train import DATA, TASK

    # a filter nothing passes: every refresh keeps no row
    config = dataclasses.replace(mobody.smoke(mobody.Config()), uncertainty_filter=0.0, use_dara=False)
    train = TrainConfig(steps=20, eval_every=10, eval_episodes=1, final_eval_episodes=1)
    with pytest.raises(TrainingDiverged, match="empty model buffer"):
        Run(tmp_path / "run", "mobody", TASK, config, train, DATA).run()
