"""Run a policy for whole episodes on several envs in lockstep (one batched policy call per step)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from mobody.envs import make, normalized_score

Policy = Callable[[np.ndarray], np.ndarray]
"""Host policy: observations (n, obs_dim) -> actions (n, act_dim)."""


class VectorRollout:
    """`num_envs` copies of a task's env in one domain; reused across evaluations."""

    def __init__(self, task: str, domain: str, num_envs: int, **env_kwargs):
        if num_envs < 1:
            raise ValueError("num_envs must be at least 1")
        self.task, self.domain = task, domain
        self.envs = [make(task, domain, **env_kwargs) for _ in range(num_envs)]

    def returns(self, policy: Policy, seed: int, episodes: int | None = None) -> np.ndarray:
        """Undiscounted returns of `episodes` (default: one per env) episodes, env i of round k
        seeded with seed + k * num_envs + i."""
        episodes = len(self.envs) if episodes is None else episodes
        results = []
        for first in range(0, episodes, len(self.envs)):
            count = min(len(self.envs), episodes - first)
            results.append(self._round(policy, seed + first, self.envs[:count]))
        return np.concatenate(results)

    @staticmethod
    def _round(policy: Policy, seed: int, envs: list) -> np.ndarray:
        obs = np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(envs)])
        totals = np.zeros(len(envs))
        active = np.ones(len(envs), dtype=bool)
        while active.any():
            actions = np.asarray(policy(obs))  # whole batch: fixed shapes, one compiled policy
            for i in np.flatnonzero(active):
                obs[i], reward, terminated, truncated, _ = envs[i].step(actions[i])
                totals[i] += reward
                if terminated or truncated:
                    active[i] = False
        return totals

    def normalized(self, returns: np.ndarray) -> np.ndarray:
        return normalized_score(self.task, returns)

    def close(self) -> None:
        for env in self.envs:
            env.close()
