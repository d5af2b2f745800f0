"""Fitting an ensemble, shared by both wings: holdout split, bootstraps, batches, snapshots, stopping.

MOBODY's latent ensemble (`latent.training`) and MOPO's Gaussian ensemble (`gaussian.training`)
follow the same recipe, as their reference codes do: a random holdout, one bootstrap of the
training rows per member, each member's rows reshuffled every epoch and cut into (padded, masked)
batches, a per-member snapshot whenever a member's holdout metric improves by more than a
threshold, and early stopping after a number of epochs without improvement.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mobody.artifacts import Progress
from mobody.data.dataset import Dataset

INITIAL_BEST = 1e10
"""The authors' initial 'best' holdout loss: the first finite epoch always improves."""

__all__ = [
    "INITIAL_BEST",
    "EarlyStopping",
    "Progress",
    "StepClock",
    "batch_indices",
    "bootstrap_indices",
    "num_batches",
    "shuffle_rows",
    "split_holdout",
    "subsample_rows",
    "take_improved",
    "usable_rows",
]


def holdout_size(rows: int, ratio: float, cap: int) -> int:
    """How many of `rows` rows `split_holdout` holds out: min(int(ratio N), cap)."""
    return min(int(rows * ratio), cap)


def split_holdout(
    rows: np.ndarray, ratio: float, cap: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """(training rows, holdout rows): a random holdout of `holdout_size` rows."""
    size = holdout_size(len(rows), ratio, cap)
    perm = rng.permutation(len(rows))
    return rows[perm[size:]], rows[perm[:size]]


def usable_rows(dataset: Dataset) -> np.ndarray:
    """Rows with a real next observation (the others cannot teach a transition)."""
    return np.flatnonzero(~dataset.next_observation_missing)


def subsample_rows(rows: np.ndarray, limit: int | None, rng: np.random.Generator) -> np.ndarray:
    """`rows`, or a random subset of `limit` of them in dataset order (`Config.max_source_rows`)."""
    if limit is None or len(rows) <= limit:
        return rows
    return np.sort(rng.choice(rows, size=limit, replace=False))


def bootstrap_indices(rng: np.random.Generator, members: int, rows: int) -> jax.Array:
    """Each member's bootstrap: `rows` indices drawn with replacement (E, rows)."""
    return jnp.asarray(rng.integers(0, rows, size=(members, rows)), dtype=jnp.int32)


@jax.jit
def shuffle_rows(key: jax.Array, order: jax.Array) -> jax.Array:
    """An independent permutation of each member's row order (E, N), by sorting random keys.

    The authors' `shuffle_rows` (argsort of uniforms); one sort compiles much faster than
    `jax.random.permutation`.
    """
    keys = jax.random.bits(key, order.shape, jnp.uint32)
    return jnp.take_along_axis(order, jnp.argsort(keys, axis=1), axis=1)


def num_batches(rows: int, batch_size: int) -> int:
    return math.ceil(rows / batch_size)


def batch_indices(order: jax.Array, batch_size: int, passes: int = 1) -> tuple[jax.Array, jax.Array]:
    """Each member's rows (E, N) cut into batches: indices (S, E, batch) and row mask (S, batch).

    S = passes * ceil(N / batch). The short last batch of a pass is padded (index 0) and masked
    (0), so masked means over its real rows equal those of a smaller batch.
    """
    e, n = order.shape
    nb = num_batches(n, batch_size)
    idx = jnp.pad(order, ((0, 0), (0, nb * batch_size - n))).reshape(e, nb, batch_size).transpose(1, 0, 2)
    mask = (jnp.arange(nb * batch_size) < n).reshape(nb, batch_size).astype(jnp.float32)
    return jnp.tile(idx, (passes, 1, 1)), jnp.tile(mask, (passes, 1))


@jax.jit
def take_improved(best: Any, params: Any, improved: jax.Array) -> Any:
    """Snapshot: members with improved=True take their current parameters, the others keep best."""

    def pick(b, p):
        return jnp.where(improved.reshape((-1,) + (1,) * (p.ndim - 1)), p, b)

    return jax.tree.map(pick, best, params)


class StepClock:
    """Counts gradient steps and times the compiled calls; a signature's first call (which
    compiled) is kept out of the rate."""

    def __init__(self) -> None:
        self.seen: set = set()
        self.steps = 0
        self.seconds = 0.0
        self.timed_steps = 0
        self.timed_seconds = 0.0

    def time(self, signature: Any, steps: int, call: Callable[[], Any]) -> Any:
        """Run `call()` (which does `steps` gradient steps), wait for its result, count it."""
        start = time.perf_counter()
        out = call()
        jax.block_until_ready(out)
        seconds = time.perf_counter() - start
        self.steps += steps
        self.seconds += seconds
        if signature in self.seen:
            self.timed_steps += steps
            self.timed_seconds += seconds
        self.seen.add(signature)
        return out

    def state(self) -> dict:
        """The counts a resumed training carries on (`Checkpoint`); compiled signatures are not."""
        return {k: getattr(self, k) for k in ("steps", "seconds", "timed_steps", "timed_seconds")}

    def restore(self, state: dict) -> None:
        for k, v in state.items():
            setattr(self, k, v)

    @property
    def rate(self) -> float:
        if self.timed_steps:
            return self.timed_steps / self.timed_seconds
        return self.steps / self.seconds if self.seconds else 0.0


class EarlyStopping:
    """Per-member best holdout metric with the authors' rule (shared by MOBODY's latent ensemble
    and MOPO's Gaussian ensemble, whose reference codes use the same one): a member improves when
    its metric drops by more than `threshold` of its best; stop after `patience` epochs in which
    no member improved, or at `max_epochs`."""

    def __init__(
        self,
        members: int,
        threshold: float,
        patience: int,
        max_epochs: int | None,
        deadline: float | None = None,
    ) -> None:
        """`deadline`: a `time.perf_counter()` value after which the epoch in progress is the last
        (a wall-clock budget, e.g. a GPU lease; not part of any config)."""
        self.best = np.full(members, INITIAL_BEST)
        self.threshold, self.patience, self.max_epochs = threshold, patience, max_epochs
        self.deadline = deadline
        self.since_update = 0
        self.epochs = 0

    def update(self, metric: np.ndarray) -> np.ndarray:
        """Record one epoch's per-member metric; returns which members improved (to snapshot)."""
        self.epochs += 1
        with np.errstate(invalid="ignore"):
            improved = (self.best - metric) / self.best > self.threshold
        self.best = np.where(improved, metric, self.best)
        self.since_update = 0 if improved.any() else self.since_update + 1
        return improved

    def state(self) -> dict:
        """Its bookkeeping as JSON-able values (`Checkpoint`); the deadline is the new process's."""
        return {"best": self.best.tolist(), "since_update": self.since_update, "epochs": self.epochs}

    def restore(self, state: dict) -> None:
        self.best = np.asarray(state["best"], dtype=np.float64)
        self.since_update, self.epochs = int(state["since_update"]), int(state["epochs"])

    def stop_reason(self) -> str | None:
        """early_stop, max_epochs, time_limit, or None to go on."""
        if self.since_update >= self.patience:
            return "early_stop"
        if self.max_epochs is not None and self.epochs >= self.max_epochs:
            return "max_epochs"
        if self.deadline is not None and time.perf_counter() >= self.deadline:
            return "time_limit"
        return None

    def elites(self, count: int) -> tuple[int, ...]:
        """The `count` members with the lowest best metric, best first (ties: lower index)."""
        return tuple(int(i) for i in np.argsort(self.best, kind="stable")[:count])
