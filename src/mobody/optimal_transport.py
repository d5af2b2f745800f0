"""Entropic optimal transport (Sinkhorn) and OTDF's per-row deviation scores of the source rows
against the target rows, as a cached `Artifact` (spec `newer-methods.md` §2.3).

The problem OTDF solves (its `make_otdf_cost.py` on ott-jax 0.4.5), per contiguous chunk of
`chunk_rows` = 10,000 source rows against every target row:

- features x = [s, a, s'], raw; cost c(x, y) = 1 - x.y / (|x| |y| + 1e-8) (cosine), scaled by its
  maximum over the chunk's cost matrix (ott's `scale_cost="max_cost"`);
- uniform marginals; epsilon = 0.05 mean(scaled cost) (ott 0.4.5's default: passed explicitly,
  since ott 0.6 changed it to 0.05 std);
- 100 Sinkhorn iterations from zero potentials (its threshold 1e-9 is never reached), each
  updating g, then f with the new g (ott's order);
- score_i = -sum_j P_ij c_ij: the coupling of the scaled problem, the unscaled cost.

The solver here is our own (`sinkhorn`): the first iteration in the log domain, the others in
scaling form on the coupling it gives (an exact reparametrisation of the same iterations, stable
in float32), so that an iteration is two matrix-vector products, where ott's log-domain form
computes 2 x 5e7 exponentials per iteration of a 10,000 x 5,000 chunk. `tests/test_newer.py`
checks its coupling and scores against ott-jax's log-domain Sinkhorn on a small problem, and
its marginals. `docs/benchmarks.md` has the
time of the 1M-row scoring.

Departures (rows of docs/fidelity.md): float32 features (the reference casts to float16); a
source size that is a multiple of the chunk gives no empty last chunk; `chunk_mass="per_row"`
(default) multiplies each chunk's scores by its rows, so a row's score is its expected matched
cost whatever its chunk's size (the reference's mass 1/n_chunk makes the rows of the smaller last
chunk score up to n/n_last times more negative: `chunk_mass="reference"`).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from mobody.artifacts import Progress
from mobody.checks import Checked
from mobody.data.dataset import Dataset
from mobody.errors import MobodyError
from mobody.model_files import pair_model_path, read_model, write_model

CACHE_FORMAT = 1
"""Part of the scores' cache key: bump when a code change alters the scores."""


@dataclasses.dataclass(frozen=True)
class OTConfig(Checked):
    """What determines OTDF's source-row scores (the `scores` artifact)."""

    chunk_rows: int = 10_000
    """Source rows per transport problem (each against every target row; the reference's 10,000)."""
    iterations: int = 100
    """Sinkhorn iterations (g then f, each one; the reference's 100, its threshold never met)."""
    epsilon_scale: float = 0.05
    """epsilon = epsilon_scale x the mean of the max-scaled cost (ott-jax 0.4.5's default)."""
    chunk_mass: Literal["per_row", "reference"] = "per_row"
    """per_row: each chunk's scores times its rows (a row's expected matched cost); reference: as
    solved, mass 1/rows per row (the smaller last chunk's rows score more negative)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.epsilon_scale <= 0:
            raise MobodyError("otdf.ot.epsilon_scale must be positive")


def cosine_cost(x: jax.Array, y: jax.Array) -> jax.Array:
    """1 - x.y / (|x| |y| + 1e-8), (n, m) (ott's `costs.Cosine`)."""
    norms = jnp.linalg.norm(x, axis=-1)[:, None] * jnp.linalg.norm(y, axis=-1)[None, :]
    return 1.0 - (x @ y.T) / (norms + 1e-8)


def sinkhorn(cost: jax.Array, epsilon: jax.Array, iterations: int) -> jax.Array:
    """The coupling P (n, m) of the entropic OT problem with cost `cost`, uniform marginals, after
    `iterations` Sinkhorn iterations (g, then f with the new g) from zero potentials.

    The first iteration runs in the log domain (f = 0: g_1, then f_1); the others in scaling form
    on the kernel K_ij = exp((f_1,i + g_1,j - c_ij) / eps) (the coupling after one iteration: its
    rows sum to a, so u and v stay near 1 in float32): v = b / u K, u = a / K v, P = u K v."""
    n, m = cost.shape
    a, b = jnp.full((n,), 1.0 / n, cost.dtype), jnp.full((m,), 1.0 / m, cost.dtype)
    g = epsilon * jnp.log(b) - epsilon * jax.nn.logsumexp(-cost / epsilon, axis=0)
    f = epsilon * jnp.log(a) - epsilon * jax.nn.logsumexp((g[None, :] - cost) / epsilon, axis=1)
    kernel = jnp.exp((f[:, None] + g[None, :] - cost) / epsilon)

    def iteration(carry, _):
        u, _ = carry
        v = b / (u @ kernel)  # not kernel.T @ u: XLA:CPU runs that one 5x slower here
        return (a / (kernel @ v), v), None

    ones = (jnp.ones((n,), cost.dtype), jnp.ones((m,), cost.dtype))
    (u, v), _ = jax.lax.scan(iteration, ones, None, length=iterations - 1)
    return u[:, None] * kernel * v[None, :]


@functools.partial(jax.jit, static_argnames=("iterations", "epsilon_scale"))
def chunk_scores(source: jax.Array, target: jax.Array, iterations: int, epsilon_scale: float) -> jax.Array:
    """-sum_j P_ij c_ij of each source feature row against every target row (one chunk)."""
    cost = cosine_cost(source, target)
    scaled = cost / cost.max()
    plan = sinkhorn(scaled, epsilon_scale * scaled.mean(), iterations)
    return -(plan * cost).sum(1)


def features(dataset: Dataset) -> np.ndarray:
    """[s, a, s'] per row, float32."""
    parts = (dataset.observations, dataset.actions, dataset.next_observations)
    return np.concatenate([np.asarray(p, np.float32) for p in parts], -1)


def ot_scores(
    config: OTConfig, source: Dataset, target: Dataset, progress: Progress | None = None
) -> np.ndarray:
    """OTDF's score of every source row (float32), contiguous chunks against the whole target."""
    check_data(source, target)
    x, y = features(source), jnp.asarray(features(target))
    n, out, start = len(x), [], time.perf_counter()
    for begin in range(0, n, config.chunk_rows):
        chunk = x[begin : begin + config.chunk_rows]
        score = np.asarray(chunk_scores(jnp.asarray(chunk), y, config.iterations, config.epsilon_scale))
        out.append(score * len(chunk) if config.chunk_mass == "per_row" else score)
        if progress is not None:
            done = begin + len(chunk)
            progress(
                {
                    "phase": "OTDF transport",
                    "epoch": len(out),
                    "grad_steps": done,
                    "steps_per_second": done / max(time.perf_counter() - start, 1e-9),
                    "summary": f"{done}/{n} source rows scored",
                }
            )
    scores = np.concatenate(out) if out else np.zeros(0, np.float32)
    if not np.all(np.isfinite(scores)):
        raise MobodyError("OTDF's transport scores are not finite (a feature row of zeros?)")
    return scores.astype(np.float32)


def check_data(source: Dataset, target: Dataset) -> None:
    if source.obs_dim != target.obs_dim or source.act_dim != target.act_dim:
        raise MobodyError("OTDF's transport needs source and target data of the same dims")
    if len(source) == 0 or len(target) == 0:
        raise MobodyError("OTDF's transport needs source and target rows; a dataset is empty")


@dataclasses.dataclass(frozen=True)
class ScoresArtifact:
    """OTDF's per-row scores of the run's source rows against its target rows (no seed: the
    transport is deterministic)."""

    config: OTConfig
    label: str = "OTDF transport scores"

    def cache_path(self, datasets: Mapping[str, Dataset]) -> Path:
        return pair_model_path("otdf-scores", CACHE_FORMAT, dataclasses.asdict(self.config), datasets, None)

    def check(self, datasets: Mapping[str, Dataset]) -> None:
        check_data(datasets["source"], datasets["target"])

    def train(self, datasets: Mapping[str, Dataset], progress: Progress | None = None) -> np.ndarray:
        return ot_scores(self.config, datasets["source"], datasets["target"], progress)

    def save(self, path: Path, trained: np.ndarray) -> None:
        write_model(path, CACHE_FORMAT, {"rows": len(trained)}, {"scores": trained})

    def load(self, path: Path) -> np.ndarray:
        return np.asarray(read_model(path, CACHE_FORMAT)[1]["scores"])

    def model(self, trained) -> jax.Array:
        return jnp.asarray(trained)

    def untrained(self, obs_dim: int, act_dim: int, key: jax.Array) -> jax.Array:
        """No scores (setup gives every row 0: a benchmark step costs the same)."""
        return jnp.zeros(0, jnp.float32)
