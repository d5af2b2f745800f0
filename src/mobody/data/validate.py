"""Checks that a dataset keeps the invariants of `mobody.data.dataset`, with one-line errors.

Every loader runs `validate` before returning, so training code can trust a `Dataset`: no NaN,
actions in the robots' [-1, 1] box, and no transition that crosses an episode boundary.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

import numpy as np

from mobody.data.dataset import BOOL_FIELDS, FLOAT_FIELDS, Dataset
from mobody.errors import MobodyError

if TYPE_CHECKING:
    from mobody.envs import Task

ACTION_BOUND = 1.0
ACTION_TOLERANCE = 1e-6
ANT_PADDED_OBS_DIM = 111
"""D4RL/ODRL ant files: the 27-dim observation plus 84 contact-force columns (all zero)."""


class DatasetError(MobodyError):
    """Bad dataset contents or file; the message is one line, prefixed by the file when known."""

    def __init__(self, problem: str, source: str | os.PathLike | None = None):
        problem = " ".join(problem.split())  # the CLI prints one line
        super().__init__(problem if source is None else f"{os.fspath(source)}: {problem}")


def resolve_task(task: str | Task | None) -> Task | None:
    """The registered task (imported lazily: reading data should not need MuJoCo)."""
    if task is None or not isinstance(task, str):
        return task
    from mobody.envs import get_task

    return get_task(task)


def check_domain(domain: str | None) -> None:
    if domain is None:
        return
    from mobody.envs import DOMAINS

    if domain not in DOMAINS:
        raise MobodyError(f"domain must be one of {', '.join(DOMAINS)}, not {domain!r}")


def check_flag_values(name: str, values: np.ndarray, source: str | os.PathLike | None = None) -> None:
    """Raw flag arrays (before conversion to bool) must hold only 0 and 1."""
    if values.dtype == bool:
        return
    bad = np.flatnonzero((values != 0) & (values != 1))
    if len(bad):
        value = values[bad[0]].item()
        raise DatasetError(
            f"{name!r} must be 0/1 flags but row {bad[0]} is {value!r} ({len(bad)} such rows)",
            source,
        )


def validate(
    dataset: Dataset,
    task: str | Task | None = None,
    source: str | os.PathLike | None = None,
    domain: str | None = None,
) -> None:
    """Raise `DatasetError` naming the first broken invariant; `source` names the file in messages.

    With `task` (and `domain`), the data must also be for that task's robot (dims, and the robot,
    task and domain its metadata records, when it records them; see `check_identity`)."""
    _check_structure(dataset, source)
    if task is not None:
        _check_task_dims(dataset, resolve_task(task), source)
        check_identity(dataset, resolve_task(task), domain, source)
    for name in FLOAT_FIELDS:
        _check_finite(name, getattr(dataset, name), source)
    _check_action_bounds(dataset.actions, source)
    _check_episodes(dataset, source)


def _check_structure(dataset: Dataset, source: str | os.PathLike | None) -> None:
    expected_ndim = {"observations": 2, "actions": 2, "next_observations": 2}
    fields = FLOAT_FIELDS + BOOL_FIELDS
    if dataset.next_observation_missing is None:
        fields = tuple(name for name in fields if name != "next_observation_missing")
    for name in fields:
        array = getattr(dataset, name)
        if not isinstance(array, np.ndarray):
            raise DatasetError(f"{name!r} is a {type(array).__name__}, expected a NumPy array", source)
        dtype = np.float32 if name in FLOAT_FIELDS else np.bool_
        if array.dtype != dtype:
            raise DatasetError(f"{name!r} has dtype {array.dtype}, expected {np.dtype(dtype)}", source)
        ndim = expected_ndim.get(name, 1)
        if array.ndim != ndim:
            raise DatasetError(f"{name!r} has shape {array.shape}, expected {ndim}-D", source)
        if ndim == 2 and array.shape[1] == 0:
            raise DatasetError(f"{name!r} has no columns", source)
    if dataset.next_observations.shape[1] != dataset.observations.shape[1]:
        raise DatasetError(
            f"'next_observations' has {dataset.next_observations.shape[1]} columns,"
            f" 'observations' has {dataset.observations.shape[1]}",
            source,
        )
    lengths = {name: len(getattr(dataset, name)) for name in fields}
    if len(set(lengths.values())) > 1:
        listed = ", ".join(f"{name} {length}" for name, length in lengths.items())
        raise DatasetError(f"arrays have different lengths ({listed})", source)
    if len(dataset) == 0:
        raise DatasetError("dataset is empty (no transitions)", source)


def _check_task_dims(dataset: Dataset, task: Task, source: str | os.PathLike | None) -> None:
    spec = task.robot_spec
    obs_dims = (spec.obs_dim, ANT_PADDED_OBS_DIM) if task.robot == "ant" else (spec.obs_dim,)
    if dataset.obs_dim not in obs_dims:
        expected = " or ".join(str(dim) for dim in obs_dims)
        raise DatasetError(
            f"'observations' has {dataset.obs_dim} columns, task {task.name} expects {expected}", source
        )
    if dataset.act_dim != spec.act_dim:
        raise DatasetError(
            f"'actions' has {dataset.act_dim} columns, task {task.name} expects {spec.act_dim}", source
        )


def check_identity(
    dataset: Dataset, task: Task, domain: str | None, source: str | os.PathLike | None = None
) -> None:
    """What the metadata says the data is must fit `task` (and `domain`): the same robot; for
    target data, the same task (another task's target data has other dynamics). Two robots can
    share dims (HalfCheetah and Walker2d: 17 / 6), so dims alone cannot tell them apart."""
    meta = dataset.metadata or {}
    recorded_task = meta.get("task")
    robot = meta.get("robot")
    if robot is None and isinstance(recorded_task, str):
        try:
            robot = resolve_task(recorded_task).robot
        except MobodyError:  # a task this version does not know: nothing to compare
            robot = None
    if robot is not None and robot != task.robot:
        raise DatasetError(
            f"the file's metadata says it is {robot} data, not {task.robot} ({task.name})", source
        )
    recorded_domain = meta.get("domain")
    if domain is not None and recorded_domain is not None and recorded_domain != domain:
        raise DatasetError(f"the file's metadata says it is {recorded_domain} data, not {domain}", source)
    if (domain or recorded_domain) == "target" and recorded_task not in (None, task.name):
        raise DatasetError(f"the file holds target data of {recorded_task}, not of {task.name}", source)


MAX_VALUE = 1e6
"""The largest magnitude a data value may have: no quantity of a simulated robot comes near, and
beyond it the squares and sums training takes of a batch (variances, MSEs, normalisation) leave
float32 (1e30 squared is inf)."""


def _check_finite(name: str, array: np.ndarray, source: str | os.PathLike | None) -> None:
    finite = np.isfinite(array)
    if not finite.all():
        bad = np.flatnonzero(~finite.reshape(len(array), -1).all(axis=1))
        raise DatasetError(f"{name!r} has NaN or inf at row {bad[0]} ({len(bad)} such rows)", source)
    huge = np.abs(array) > MAX_VALUE
    if huge.any():
        bad = np.flatnonzero(huge.reshape(len(array), -1).any(axis=1))
        value = array.reshape(len(array), -1)[bad[0]][huge.reshape(len(array), -1)[bad[0]]][0]
        raise DatasetError(
            f"{name!r} has {float(value):.3g} at row {bad[0]} ({len(bad)} such rows): beyond {MAX_VALUE:.0e},"
            " no robot's quantity, and squares of it leave float32",
            source,
        )


def clip_action_rows(dataset: Dataset, source: str | os.PathLike | None = None) -> int:
    """Clip the actions into [-1, 1] in place (D4RL's unclipped Adroit files, e.g. pen-cloned, go
    beyond them); the number of rows that had an action outside. Misshapen or non-finite data is
    refused first, as `validate` would (a NaN or inf action is never made a bound)."""
    _check_structure(dataset, source)
    _check_finite("actions", dataset.actions, source)
    outside = int((np.abs(dataset.actions).max(axis=1) > ACTION_BOUND).sum())
    np.clip(dataset.actions, -ACTION_BOUND, ACTION_BOUND, out=dataset.actions)
    return outside


def _check_action_bounds(actions: np.ndarray, source: str | os.PathLike | None) -> None:
    outside = np.abs(actions).max(axis=1) > ACTION_BOUND + ACTION_TOLERANCE
    if outside.any():
        bad = np.flatnonzero(outside)
        raise DatasetError(
            f"'actions' outside [-1, 1] at row {bad[0]} (max |a| {np.abs(actions[bad[0]]).max():.6g};"
            f" {len(bad)} such rows; `mobody data import --clip-actions` clips them)",
            source,
        )


def unmarked_boundaries(
    observations: np.ndarray, next_observations: np.ndarray, ends: np.ndarray
) -> np.ndarray:
    """Rows that are not episode ends yet whose next observation is not the next row's observation."""
    differs = (next_observations[:-1] != observations[1:]).any(axis=1)
    return np.flatnonzero(differs & ~ends[:-1])


def _check_episodes(dataset: Dataset, source: str | os.PathLike | None) -> None:
    ends = dataset.terminals | dataset.timeouts
    if not ends[-1]:
        raise DatasetError(
            f"the last row ({len(dataset) - 1}) is not an episode end (no terminal or timeout)", source
        )
    if dataset.next_observation_missing is not None:
        bad = np.flatnonzero(dataset.next_observation_missing & ~dataset.terminals)
        if len(bad):
            raise DatasetError(
                f"row {bad[0]} has next_observation_missing set but is not terminal ({len(bad)} such rows)",
                source,
            )
    bad = unmarked_boundaries(dataset.observations, dataset.next_observations, ends)
    if len(bad):
        raise DatasetError(
            f"row {bad[0]}: next_observations differs from observations[{bad[0] + 1}] but the row is neither"
            f" terminal nor timeout (an unmarked episode boundary; {len(bad)} such rows)",
            source,
        )
