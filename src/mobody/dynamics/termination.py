"""Termination of model rollouts, for both wings: the env's rule, optionally with a divergence guard.

The divergence guard of the authors' halfcheetah and walker2d termination functions (|s'| >= 100
in any dim ends the episode) is an option of `termination`; on by default for those robots. The
guard treats NaN as diverged (the authors' halfcheetah rule would not end on NaN).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

DIVERGENCE_BOUND = 100.0
GUARDED_ROBOTS = frozenset({"halfcheetah", "walker2d"})
"""Robots whose authors' termination function ends the episode when any |s'_i| >= 100."""


def termination(
    robot_or_task: str, divergence_guard: bool | None = None, bound: float = DIVERGENCE_BOUND
) -> Callable[[jax.Array], jax.Array]:
    """Jittable `done(next_obs) -> bool` for model rollouts: the env rule, optionally with |s'| >= bound.

    `divergence_guard=None` follows the authors' termination functions: on for halfcheetah and
    walker2d, off for hopper (its rule already bounds obs[1:]) and ant.
    """
    from mobody.envs.registry import get_task, robot_names
    from mobody.envs.termination import termination_fn

    robot = robot_or_task if robot_or_task in robot_names() else get_task(robot_or_task).robot
    rule = termination_fn(robot, "jax")
    guard = robot in GUARDED_ROBOTS if divergence_guard is None else divergence_guard
    if not guard:
        return rule

    def done(next_obs: jax.Array) -> jax.Array:
        inside = jnp.all(jnp.abs(next_obs) < bound, axis=-1)
        return jnp.logical_or(rule(next_obs), jnp.logical_not(inside))

    return done
