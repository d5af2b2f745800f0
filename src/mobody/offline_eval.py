"""Offline policy evaluation: a policy's value from the target data alone, no target episodes.

Fitted-Q evaluation (FQE; Le, Voloshin & Yue 2019): a critic regressed on the target dataset
towards r + gamma (1 - d) Q'(s', pi(s')), with the policy's deterministic actions at s'
(computed once: the policy is fixed) and Polyak targets. The policy's value is the critic's
mean min-Q(s, pi(s)) at the data's episode start states (`value_start`: the policy's expected
discounted return from the start distribution, what its target score measures) and over all the
data's states (`value`). It ranks settings of a sweep without touching the target robot
(`mobody bench report`'s offline selection); its number is a discounted value, comparable only
between policies of one task.

**Backups.** A Polyak target moving at rate tau carries about steps x tau Bellman backups. The
value of gamma = 0.99 reaches 1 / (1 - gamma) = 100 steps ahead, and gamma^300 = 0.049: so by
default tau is chosen for `backups` = 300 (three horizons), tau = 300 / steps (0.03 at 10,000
steps), where the earlier fixed tau = 0.005 gave 50 backups, half a horizon.

**Held-out fit.** With `holdout_fraction` > 0, whole episodes of the data (that fraction of them,
at least one, drawn by `seed`) are kept out of the regression, and the values are read at their
states: the critic is not judged on the rows it was fitted to.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mobody.checks import Checked
from mobody.errors import MobodyError
from mobody.nets import CriticEnsemble, critic_regression_step, soft_update


@dataclasses.dataclass(frozen=True)
class FQEConfig(Checked):
    steps: int = 10_000
    """Critic updates."""
    hidden_dims: tuple[int, ...] = (256, 256)
    """Critic widths (two critics, the min is the value)."""
    lr: float = 3e-4
    """Adam learning rate."""
    batch_size: int = 256
    """Rows per update."""
    discount: float = 0.99
    """Discount of the value."""
    backups: int = 300
    """Bellman backups the Polyak target carries (steps x tau); 300 = three horizons of gamma 0.99."""
    tau: float | None = None
    """Polyak rate of the target critics (None: backups / steps, at most 1)."""
    holdout_fraction: float = 0.0
    """Episodes kept out of the fit, the values read at their states (0: fit and read on all rows)."""
    seed: int = 0
    """Seed of initialisation, sampling and the held-out episodes."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.0 <= self.holdout_fraction < 1.0:
            raise MobodyError(f"fqe holdout_fraction must be in [0, 1), not {self.holdout_fraction}")

    def polyak_rate(self) -> float:
        return min(1.0, self.backups / self.steps) if self.tau is None else self.tau


def episode_split(starts: np.ndarray, rows: int, fraction: float, seed: int) -> np.ndarray:
    """A boolean mask of the rows of the held-out episodes: `fraction` of the episodes beginning
    at `starts` (at least one, and at least one kept), drawn by `seed`."""
    starts = np.asarray(starts, np.int64)
    episodes = len(starts)
    if episodes < 2:
        raise MobodyError("FQE on held-out episodes needs at least 2 episodes in the target data")
    count = min(max(1, round(fraction * episodes)), episodes - 1)
    held = np.random.default_rng(seed).choice(episodes, count, replace=False)
    episode_of_row = np.searchsorted(starts, np.arange(rows), side="right") - 1
    return np.isin(episode_of_row, held)


def fqe_value(policy, rows: dict, config: FQEConfig = FQEConfig(), starts=None) -> dict:
    """{"value": mean min-Q(s, pi(s)) over the states, "value_start": the same at the episode
    starts (`starts`: their row indices; None: row 0 only), "td_loss": the last updates' mean}
    for `policy` (jittable observations -> actions) on `rows` (observations, actions, rewards,
    next_observations, terminals; device or host arrays)."""
    rows = {k: jnp.asarray(v, jnp.float32) for k, v in rows.items()}
    n = rows["rewards"].shape[0]
    starts = np.zeros(1, np.int64) if starts is None else np.asarray(starts, np.int64)
    read = np.ones(n, bool)
    fit_rows = np.arange(n)
    if config.holdout_fraction > 0:
        read = episode_split(starts, n, config.holdout_fraction, config.seed)
        fit_rows = np.flatnonzero(~read)
    act = jax.jit(policy)
    next_actions = act(rows["next_observations"])
    critic = CriticEnsemble(config.hidden_dims, 2)
    tx = optax.adam(config.lr)
    init_key, train_key = jax.random.split(jax.random.PRNGKey(config.seed))
    params = critic.init(init_key, rows["observations"][:1], rows["actions"][:1])
    state = (params, params, tx.init(params))
    fit_index = jnp.asarray(fit_rows)
    tau = config.polyak_rate()

    def step(state, key):
        params, target, opt = state
        index = fit_index[jax.random.randint(key, (config.batch_size,), 0, fit_index.shape[0])]
        batch = {k: v[index] for k, v in rows.items()}
        next_q = critic.apply(target, batch["next_observations"], next_actions[index]).min(0)
        y = jax.lax.stop_gradient(batch["rewards"] + config.discount * (1.0 - batch["terminals"]) * next_q)
        params, opt, loss, _ = critic_regression_step(
            critic, tx, params, opt, batch["observations"], batch["actions"], y
        )
        return (params, soft_update(params, target, tau), opt), loss / 2  # per critic

    run = jax.jit(lambda state, keys: jax.lax.scan(step, state, keys))
    (params, _, _), losses = run(state, jax.random.split(train_key, config.steps))

    def value_at(index: np.ndarray) -> float:
        observations = rows["observations"][jnp.asarray(index)]
        return float(critic.apply(params, observations, act(observations)).min(0).mean())

    read_starts = starts[read[starts]]
    tail = np.asarray(losses)[-max(1, config.steps // 10) :]
    return {
        "value": value_at(np.flatnonzero(read)),
        "value_start": value_at(read_starts),
        "start_states": len(read_starts),
        "td_loss": float(tail.mean()),
    }
