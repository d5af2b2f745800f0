"""ODRL off-dynamics tasks on Gymnasium v5 + MuJoCo.

    >>> import mobody.envs as envs
    >>> env = envs.make("walker2d-friction-0.5")            # target (shifted) robot
    >>> src = envs.make("walker2d-friction-0.5", "source")  # the unchanged robot
    >>> envs.normalized_score("walker2d-friction-0.5", 2100.0)

Importing this module also registers every task with Gymnasium as `mobody/<task>`.
"""

from __future__ import annotations

import numpy as np

from mobody.envs.registry import (
    DOMAINS,
    Task,
    compiled_model,
    get_task,
    make,
    model_xml,
    register_task,
    robot_names,
    tasks,
)
from mobody.envs.termination import termination_fn


def normalized_score(task: str, returns):
    """ODRL's normalized score 100 * (R - random) / (expert - random), elementwise.

    `returns` may be a number (-> float) or an array of episode returns (-> array).
    """
    spec = get_task(task)
    values = np.asarray(returns, dtype=np.float64)
    scores = 100.0 * (values - spec.ref_random) / (spec.ref_expert - spec.ref_random)
    return float(scores) if scores.ndim == 0 else scores


__all__ = [
    "DOMAINS",
    "Task",
    "compiled_model",
    "get_task",
    "make",
    "model_xml",
    "normalized_score",
    "register_task",
    "robot_names",
    "tasks",
    "termination_fn",
]
