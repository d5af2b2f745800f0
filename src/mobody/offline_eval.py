"""Offline policy evaluation: a policy's value from the target data alone, no target episodes.

Fitted-Q evaluation (FQE; Le, Voloshin & Yue 2019): a critic regressed on the target dataset
towards r + gamma (1 - d) Q'(s', pi(s')), with the policy's deterministic actions at s'
(computed once: the policy is fixed), Polyak targets, then the policy's value is the critic's
mean Q(s, pi(s)) over the target data's states. It ranks settings of a sweep without touching
the target robot (`mobody bench report`'s offline selection); its number is a discounted value,
comparable only between policies of one task.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mobody.checks import Checked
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
    tau: float = 0.005
    """Polyak rate of the target critics."""
    seed: int = 0
    """Seed of initialisation and sampling."""


def fqe_value(policy, rows: dict, config: FQEConfig = FQEConfig()) -> dict:
    """{"value": mean min-Q(s, pi(s)) over the rows' states, "td_loss": the last updates' mean}
    for `policy` (jittable observations -> actions) on `rows` (observations, actions, rewards,
    next_observations, terminals; device or host arrays)."""
    rows = {k: jnp.asarray(v, jnp.float32) for k, v in rows.items()}
    observations, n = rows["observations"], rows["rewards"].shape[0]
    act = jax.jit(policy)
    next_actions = act(rows["next_observations"])
    actions_now = act(observations)
    critic = CriticEnsemble(config.hidden_dims, 2)
    tx = optax.adam(config.lr)
    init_key, train_key = jax.random.split(jax.random.PRNGKey(config.seed))
    params = critic.init(init_key, observations[:1], rows["actions"][:1])
    state = (params, params, tx.init(params))

    def step(state, key):
        params, target, opt = state
        index = jax.random.randint(key, (config.batch_size,), 0, n)
        batch = {k: v[index] for k, v in rows.items()}
        next_q = critic.apply(target, batch["next_observations"], next_actions[index]).min(0)
        y = jax.lax.stop_gradient(batch["rewards"] + config.discount * (1.0 - batch["terminals"]) * next_q)
        params, opt, loss, _ = critic_regression_step(
            critic, tx, params, opt, batch["observations"], batch["actions"], y
        )
        return (params, soft_update(params, target, config.tau), opt), loss / 2  # per critic

    run = jax.jit(lambda state, keys: jax.lax.scan(step, state, keys))
    (params, _, _), losses = run(state, jax.random.split(train_key, config.steps))
    value = critic.apply(params, observations, actions_now).min(0).mean()
    tail = np.asarray(losses)[-max(1, config.steps // 10) :]
    return {"value": float(value), "td_loss": float(tail.mean())}
