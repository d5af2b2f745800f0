"""Run a policy for whole episodes on several envs in lockstep (one batched policy call per step)."""

from __future__ import annotations

from collections.abc import Callable

import jax.numpy as jnp
import numpy as np

from mobody.envs import make, normalized_score

Policy = Callable[[np.ndarray], np.ndarray]
"""Host policy: observations (n, obs_dim) -> actions (n, act_dim)."""


class EpisodePolicy:
    """A host policy with a per-episode context, for a round of episodes run in lockstep:
    `start(observations)` at the reset, then per step `policy(observations) -> actions` and
    `observe(rewards)`. `start_fn(state, obs) -> context` and `step_fn(state, context, obs,
    rewards since the last call) -> (context, actions)` are jitted; the context never leaves the
    device."""

    def __init__(self, state, start_fn: Callable, step_fn: Callable):
        self.state, self.start_fn, self.step_fn = state, start_fn, step_fn
        self.context, self.rewards = None, None

    def start(self, observations: np.ndarray) -> None:
        self.context = self.start_fn(self.state, jnp.asarray(observations, jnp.float32))
        self.rewards = np.zeros(len(observations), np.float32)

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        if self.context is None:
            raise RuntimeError("EpisodePolicy.start must be called before the first step")
        obs = jnp.asarray(observations, jnp.float32)
        self.context, actions = self.step_fn(self.state, self.context, obs, jnp.asarray(self.rewards))
        self.rewards = np.zeros_like(self.rewards)
        return np.asarray(actions)

    def observe(self, rewards: np.ndarray) -> None:
        self.rewards = np.asarray(rewards, np.float32)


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
    def _round(policy: Policy | EpisodePolicy, seed: int, envs: list) -> np.ndarray:
        obs = np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(envs)])
        totals = np.zeros(len(envs))
        active = np.ones(len(envs), dtype=bool)
        in_episode = isinstance(policy, EpisodePolicy)
        if in_episode:
            policy.start(obs)
        while active.any():
            actions = np.asarray(policy(obs))  # whole batch: fixed shapes, one compiled policy
            rewards = np.zeros(len(envs))
            for i in np.flatnonzero(active):
                obs[i], rewards[i], terminated, truncated, _ = envs[i].step(actions[i])
                totals[i] += rewards[i]
                if terminated or truncated:
                    active[i] = False
            if in_episode:
                policy.observe(rewards)
        return totals

    def normalized(self, returns: np.ndarray) -> np.ndarray:
        return normalized_score(self.task, returns)

    def close(self) -> None:
        for env in self.envs:
            env.close()
