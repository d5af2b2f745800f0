"""Termination rules of the locomotion robots, as functions of the next observation.

Each rule is written once against an array module `xp` (NumPy or `jax.numpy`), so the model
rollouts (JAX, inside jit) and the tests (NumPy) use the same definition. They reproduce the
v5 environments' `terminated` (= not healthy) from the observation alone:

- HalfCheetah never terminates.
- Hopper: healthy iff all(-100 < obs[1:] < 100) and 0.7 < obs[0] < inf and -0.2 < obs[1] < 0.2.
- Walker2d: healthy iff 0.8 < obs[0] < 2.0 and -1 < obs[1] < 1.
- Ant: healthy iff obs is finite and 0.2 <= obs[0] <= 1.0.
- Pen: terminates when the pen is dropped, pen z = obs[26] < 0.075 (ODRL/D4RL).
- Door never terminates.

Known limit (documented in docs/fidelity.md): the Hopper env checks the state range on the
*unclipped* joint velocities, while the observation clips them to +-10, so a state whose
velocity exceeds 100 in magnitude is terminal in the env but not here. ODRL/MOPO-style
termination functions share this limit; random and learned policies do not reach it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import numpy as np

Array = Any
TerminationFn = Callable[[Array], Array]


def _inside(x, low, high, xp):
    return xp.logical_and(low < x, x < high)


def halfcheetah_terminated(next_obs: Array, xp=np) -> Array:
    return xp.zeros(next_obs.shape[:-1], dtype=bool)


def hopper_terminated(next_obs: Array, xp=np) -> Array:
    z, angle = next_obs[..., 0], next_obs[..., 1]
    healthy_state = xp.all(_inside(next_obs[..., 1:], -100.0, 100.0, xp), axis=-1)
    healthy = healthy_state & _inside(z, 0.7, np.inf, xp) & _inside(angle, -0.2, 0.2, xp)  # env: z < inf
    return xp.logical_not(healthy)


def walker2d_terminated(next_obs: Array, xp=np) -> Array:
    z, angle = next_obs[..., 0], next_obs[..., 1]
    healthy = _inside(z, 0.8, 2.0, xp) & _inside(angle, -1.0, 1.0, xp)
    return xp.logical_not(healthy)


def ant_terminated(next_obs: Array, xp=np) -> Array:
    z = next_obs[..., 0]
    finite = xp.all(xp.isfinite(next_obs), axis=-1)
    healthy = finite & (z >= 0.2) & (z <= 1.0)
    return xp.logical_not(healthy)


def pen_terminated(next_obs: Array, xp=np) -> Array:
    from mobody.envs.adroit import PEN_DROP_HEIGHT, PEN_Z_INDEX

    return next_obs[..., PEN_Z_INDEX] < PEN_DROP_HEIGHT


def never_terminated(next_obs: Array, xp=np) -> Array:
    return xp.zeros(next_obs.shape[:-1], dtype=bool)


RULES: dict[str, Callable[..., Array]] = {
    "halfcheetah": halfcheetah_terminated,
    "hopper": hopper_terminated,
    "walker2d": walker2d_terminated,
    "ant": ant_terminated,
    "pen": pen_terminated,
    "door": never_terminated,
}


def termination_fn(robot_or_task: str, backend: str = "numpy") -> TerminationFn:
    """`fn(next_obs[..., obs_dim]) -> bool[...]` for a robot or task, in NumPy or JAX."""
    from mobody.envs.registry import get_task, robot_names

    robot = robot_or_task if robot_or_task in robot_names() else get_task(robot_or_task).robot
    if backend == "numpy":
        xp = np
    elif backend == "jax":
        import jax.numpy as xp
    else:
        raise ValueError(f"backend must be 'numpy' or 'jax', not {backend!r}")
    return functools.partial(RULES[robot], xp=xp)
