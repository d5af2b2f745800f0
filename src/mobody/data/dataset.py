"""The offline dataset: transitions as NumPy arrays plus metadata saying where they came from.

Invariants (checked by `mobody.data.validate`):

- rows are transitions (s, a, r, s', terminal, timeout), grouped by episode in order;
- an episode's last row has `terminals` (the robot fell: no bootstrap) or `timeouts` (the
  episode was cut: time limit, file end, or collection stop) set; every other row has
  `next_observations[i] == observations[i + 1]`;
- no transition crosses an episode boundary. Where a file does not hold the next observation
  of a terminal row (ODRL target files), the row is kept for its reward and terminal flag,
  its `next_observations` repeats the observation, and `next_observation_missing` marks it so
  that dynamics learning can leave it out.
"""

from __future__ import annotations

import dataclasses
import hashlib
from typing import Any

import numpy as np

ARRAY_FIELDS = (
    "observations",
    "actions",
    "rewards",
    "next_observations",
    "terminals",
    "timeouts",
    "next_observation_missing",
)
FLOAT_FIELDS = ("observations", "actions", "rewards", "next_observations")
BOOL_FIELDS = ("terminals", "timeouts", "next_observation_missing")


@dataclasses.dataclass
class Dataset:
    observations: np.ndarray  # (N, obs_dim) float32
    actions: np.ndarray  # (N, act_dim) float32
    rewards: np.ndarray  # (N,) float32
    next_observations: np.ndarray  # (N, obs_dim) float32
    terminals: np.ndarray  # (N,) bool: true termination, do not bootstrap
    timeouts: np.ndarray  # (N,) bool: episode cut here, next observation still valid
    next_observation_missing: np.ndarray | None = None  # (N,) bool; None = all False
    metadata: dict[str, Any] = dataclasses.field(default_factory=dict)
    """task, domain, how it was made (`origin`), behaviour-policy return, mobody version..."""

    def __post_init__(self) -> None:
        for name in FLOAT_FIELDS:
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float32))
        if self.next_observation_missing is None:
            self.next_observation_missing = np.zeros(len(self.observations), dtype=bool)
        for name in BOOL_FIELDS:
            setattr(self, name, np.asarray(getattr(self, name)).astype(bool))
        self.rewards = self.rewards.reshape(-1)

    def __len__(self) -> int:
        return len(self.observations)

    @property
    def obs_dim(self) -> int:
        return self.observations.shape[1]

    @property
    def act_dim(self) -> int:
        return self.actions.shape[1]

    @property
    def episode_ends(self) -> np.ndarray:
        """Indices of the last row of each episode."""
        return np.flatnonzero(self.terminals | self.timeouts)

    @property
    def episode_starts(self) -> np.ndarray:
        """Indices of the first row of each episode (row 0 and each row after an episode's end)."""
        starts = np.concatenate([[0], self.episode_ends + 1])
        return starts[starts < len(self)]

    def episode_returns(self) -> np.ndarray:
        """Undiscounted return of each episode (a trailing unfinished episode counts too)."""
        ends = self.episode_ends
        if len(self) and (len(ends) == 0 or ends[-1] != len(self) - 1):
            ends = np.append(ends, len(self) - 1)
        cumulative = np.concatenate([[0.0], np.cumsum(self.rewards, dtype=np.float64)])
        starts = np.concatenate([[0], ends[:-1] + 1])
        return cumulative[ends + 1] - cumulative[starts]

    def episode_lengths(self) -> np.ndarray:
        ends = self.episode_ends
        return np.diff(np.concatenate([[-1], ends]))

    def checksum(self) -> str:
        """sha256 of the arrays (not the metadata): the dataset's identity in run configs."""
        digest = hashlib.sha256()
        for name in ARRAY_FIELDS:
            array = np.ascontiguousarray(getattr(self, name))
            digest.update(name.encode())
            digest.update(str(array.shape).encode())
            digest.update(array.tobytes())
        return digest.hexdigest()

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in ARRAY_FIELDS}

    def first(self, rows: int) -> Dataset:
        """The dataset's first `rows` transitions (a smaller dataset of the same behaviour, its
        episodes intact): the last one kept ends an episode (a timeout unless it is terminal), and
        `metadata["first_rows"]` says how many of how many rows were kept."""
        if not 1 <= rows <= len(self):
            raise ValueError(f"first {rows} rows of a dataset of {len(self)}")
        subset = self.select(np.arange(rows))
        if not subset.terminals[-1]:
            subset.timeouts[-1] = True
        subset.metadata["first_rows"] = [rows, len(self)]
        return subset

    def select(self, rows: np.ndarray) -> Dataset:
        """A dataset of some rows (same metadata)."""
        arrays = {name: getattr(self, name)[rows] for name in ARRAY_FIELDS}
        return Dataset(**arrays, metadata=dict(self.metadata))
