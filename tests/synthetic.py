"""Small synthetic hopper-shaped datasets (obs 11, act 3) that tests share: imported by name, as
pytest puts this folder on the path."""

from __future__ import annotations

import numpy as np

from mobody.data.dataset import Dataset


def synthetic(n: int, seed: int, episode: int = 50) -> Dataset:
    """n rows of normal observations and rewards, uniform actions, a time limit every `episode`
    rows and at the end, no terminals."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n + 1, 11)).astype(np.float32)
    ends = (np.arange(n) % episode) == episode - 1
    ends[-1] = True
    return Dataset(
        observations=obs[:-1],
        actions=rng.uniform(-1, 1, (n, 3)).astype(np.float32),
        rewards=rng.normal(size=n).astype(np.float32),
        next_observations=obs[1:].copy(),
        terminals=np.zeros(n, bool),
        timeouts=ends,
    )
