"""What a run measures from data alone at its end, for offline model selection (no target
episodes): FQE of the final policy on the target data (`mobody.offline_eval`), and, with MOBODY's
latent model, the policy's discounted return in rollouts of the learned target model. Each is read
at the target data's episode start states (what the target score measures) and over its states.
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from mobody.chunks import buffers_from
from mobody.data.dataset import Dataset
from mobody.dynamics import latent, scoring
from mobody.envs import termination_fn
from mobody.offline_eval import FQEConfig, fqe_value

MODEL_VALUE_STATES = 1_000
"""Data states (at random) the model value over all states starts from."""


def fqe_values(act, target: Dataset, steps: int, holdout: float, seed: int) -> dict:
    """{"fqe": value over the states, "fqe_start": at the episode starts, ...} of FQE."""
    rows = buffers_from({"target": target})["target"]
    config = FQEConfig(steps=steps, holdout_fraction=holdout, seed=seed)
    found = fqe_value(act, rows, config, starts=target.episode_starts)
    return {
        "fqe": found["value"],
        "fqe_start": found["value_start"],
        "fqe_start_states": found["start_states"],
        "fqe_td_loss": found["td_loss"],
    }


def model_values(act, dynamics, task: str, target: Dataset, horizon: int, discount: float, seed: int) -> dict:
    """{"model_start": the policy's value in the model from the episode starts, "model": from up
    to MODEL_VALUE_STATES data states, and each one's ensemble disagreement}."""
    done = termination_fn(task, "jax")
    key = jax.random.PRNGKey(seed + 3_000_000)
    rng = np.random.default_rng(seed)
    some = rng.choice(len(target), min(MODEL_VALUE_STATES, len(target)), replace=False)
    policy = functools.partial(_as_array, act)
    starts = latent.policy_value(
        dynamics, policy, target.observations[target.episode_starts], horizon, discount, done, key
    )
    spread = latent.policy_value(
        dynamics,
        policy,
        target.observations[np.sort(some)],
        horizon,
        discount,
        done,
        jax.random.fold_in(key, 1),
    )
    return {
        "model_start": starts["value"],
        "model_start_disagreement": starts["disagreement"],
        "model": spread["value"],
        "model_disagreement": spread["disagreement"],
        "model_horizon": horizon,
    }


def _as_array(act, observations):
    return jnp.asarray(act(observations), jnp.float32)


def policy_model_mse(act, models: dict, task: str, train) -> dict:
    """The latent dynamics model's MSE along target transitions of the final policy (`act`,
    jitted) and its seconds; `train` the run's TrainConfig."""
    start = time.perf_counter()
    dynamics = next(m for m in models.values() if isinstance(m, latent.LatentDynamics))
    policy = lambda obs: np.asarray(act(jnp.asarray(obs, jnp.float32)))  # noqa: E731
    key = jax.random.PRNGKey(train.seed + 2_000_000)
    along = scoring.policy_mse(
        dynamics, task, policy, train.model_mse_transitions, train.model_mse_horizon, key,
        seed=train.seed + 2_000_000,
    )  # fmt: skip
    return along | {"seconds": time.perf_counter() - start}
