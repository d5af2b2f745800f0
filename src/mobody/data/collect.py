"""Collect a dataset of exactly `size` transitions with a policy on several envs in lockstep.

The dataset is what one env run episode after episode would give (D4RL's and ODRL's sequential
rollouts "until N transitions are reached"): its episodes are taken in a fixed order that does not
depend on their lengths, the k-th episode of every env before any env's (k+1)-th (env 0, 1, ...),
until they hold `size` rows; the last one is cut to fit and its last row gets `timeouts=True` (its
next observation is real, so nothing crosses a boundary). Rows stay grouped by episode. Episodes
after those are discarded.

(Taking episodes as they finish instead, as mobody did before 2026-12-24, favours short ones: with
16 envs and 5,000 rows each env runs about 300 steps, so the kept episodes were mostly early
falls and a hopper or walker2d target dataset sat about 10 normalized points below its policy.)
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from mobody.data.dataset import Dataset
from mobody.envs import get_task, make
from mobody.evaluate import Policy

EPISODE_ORDER = "round_robin"
"""`metadata["collection"]["order"]` of data collected in the order above; data without it was
collected in the order episodes finished (before 2026-12-24)."""


class _Episode:
    def __init__(self, obs_dim: int, act_dim: int, steps: int):
        self.observations = np.empty((steps, obs_dim), np.float32)
        self.actions = np.empty((steps, act_dim), np.float32)
        self.rewards = np.empty(steps, np.float32)
        self.next_observations = np.empty((steps, obs_dim), np.float32)
        self.length = 0

    def rows(self, terminated: bool) -> dict[str, np.ndarray]:
        n = self.length
        terminals = np.zeros(n, bool)
        timeouts = np.zeros(n, bool)
        if terminated:
            terminals[-1] = True
        else:
            timeouts[-1] = True
        return {
            "observations": self.observations[:n].copy(),
            "actions": self.actions[:n].copy(),
            "rewards": self.rewards[:n].copy(),
            "next_observations": self.next_observations[:n].copy(),
            "terminals": terminals,
            "timeouts": timeouts,
        }


def collect(
    task: str,
    domain: str,
    policy: Policy,
    size: int,
    num_envs: int = 16,
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
    **env_kwargs,
) -> Dataset:
    """`size` transitions of `policy` in one domain of a task (see module doc)."""
    if size < 1:
        raise ValueError("size must be at least 1")
    start = time.perf_counter()
    envs = [make(task, domain, **env_kwargs) for _ in range(num_envs)]
    obs = np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(envs)]).astype(np.float32)
    obs_dim, act_dim = obs.shape[1], envs[0].action_space.shape[0]
    episode_steps = get_task(task).robot_spec.episode_steps
    running = [_Episode(obs_dim, act_dim, episode_steps) for _ in envs]
    counts = [0] * num_envs  # each env's episodes finished so far
    # episode k of env i is episode k * num_envs + i of the dataset's order
    finished: dict[int, tuple[dict[str, np.ndarray], float]] = {}
    taken: list[tuple[dict[str, np.ndarray], float]] = []  # the order's finished prefix
    rows = 0
    while rows < size:
        actions = np.asarray(policy(obs), dtype=np.float32)
        for i, env in enumerate(envs):
            next_obs, reward, terminated, truncated, _ = env.step(actions[i])
            episode = running[i]
            t = episode.length
            episode.observations[t], episode.actions[t] = obs[i], actions[i]
            episode.rewards[t], episode.next_observations[t] = reward, next_obs
            episode.length += 1
            obs[i] = next_obs
            if terminated or truncated:
                episode_return = float(episode.rewards[: episode.length].sum())
                finished[counts[i] * num_envs + i] = (episode.rows(terminated), episode_return)
                counts[i] += 1
                episode.length = 0
                obs[i] = env.reset()[0]
        while rows < size and len(taken) in finished:  # the prefix grows in order only
            taken.append(finished.pop(len(taken)))
            rows += len(taken[-1][0]["rewards"])
            if progress is not None:
                progress(min(rows, size))
    for env in envs:
        env.close()
    arrays = {k: np.concatenate([e[k] for e, _ in taken])[:size] for k in taken[0][0]}
    if not (arrays["terminals"][-1] or arrays["timeouts"][-1]):
        arrays["timeouts"][-1] = True  # the cut: the next observation is still the real one
    returns = [r for _, r in taken]
    metadata = {
        "task": task,
        "domain": domain,
        "collection": {
            "episodes": len(taken),
            "num_envs": num_envs,
            "seed": seed,
            "order": EPISODE_ORDER,
            "episode_return_mean": float(np.mean(returns)),
            "episode_return_std": float(np.std(returns)),
            "seconds": time.perf_counter() - start,
        },
    }
    return Dataset(**arrays, metadata=metadata)
