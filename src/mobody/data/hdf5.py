"""HDF5 datasets: mobody's own files and imports of D4RL and ODRL files.

Three layouts (all with `observations`, `actions`, `rewards`, `terminals` at the file root):

- `mobody`: what `save_hdf5` writes. The D4RL layout plus `next_observation_missing` and a JSON
  `mobody_metadata` root attribute holding the checksum, so D4RL tools can read the files too.
- `d4rl`: rows are transitions with their own `next_observations`. Every row is kept; episode
  ends the file does not mark (time limits without a `timeouts` key) show as a next observation
  that is not the next row's observation, and become timeouts.
- `odrl`: no `next_observations`; the next row holds the next observation, except at an episode
  end. ODRL's own loader pairs every row with the next row across episode ends; we never do.
  A timeout row's next observation is not in the file, so the row is dropped and the row before
  ends the episode as a timeout. A terminal row is kept for its reward and terminal flag, with
  its next observation marked missing. Without a `timeouts` key, time-limit ends are inferred
  from `max_episode_steps`, as `d4rl.qlearning_dataset` does: by default the episode length of
  the task robot's D4RL/ODRL files (`Robot.imported_episode_steps`: pen 100, door 200,
  locomotion 1000), 1000 without a task. D4RL's Adroit v0 files (`pen-human-v0`, ...) and ODRL's
  Adroit target files take this path; their `infos/*` and `metadata/*` groups are not read.

Every load returns a validated `Dataset` whose `metadata["import"]` reports what was changed.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

import mobody
from mobody.data.dataset import ARRAY_FIELDS, BOOL_FIELDS, FLOAT_FIELDS, Dataset
from mobody.data.store import atomic_path
from mobody.data.validate import (
    ANT_PADDED_OBS_DIM,
    DatasetError,
    check_domain,
    check_flag_values,
    clip_action_rows,
    resolve_task,
    unmarked_boundaries,
    validate,
)
from mobody.envs.robots import EPISODE_STEPS

if TYPE_CHECKING:
    from mobody.envs import Task

LAYOUTS = ("auto", "d4rl", "odrl", "mobody")
METADATA_ATTR = "mobody_metadata"
REQUIRED_KEYS = ("observations", "actions", "rewards", "terminals")
ANT_OBS_DIM = 27
TWO_D_FIELDS = ("observations", "actions", "next_observations")


def save_hdf5(dataset: Dataset, path: str | os.PathLike) -> Path:
    """Validate and write `dataset` (mobody layout); the file appears only once it is complete.

    Sets `metadata["checksum"]` and `metadata["size"]` first, so the caller's dataset carries the
    identity that run configs refer to.
    """
    validate(dataset, source=path)
    dataset.metadata["checksum"] = dataset.checksum()
    dataset.metadata["size"] = len(dataset)
    text = json.dumps(dataset.metadata, default=_json_value, sort_keys=True)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        for name, array in dataset.arrays().items():
            f.create_dataset(name, data=array)
        f.attrs[METADATA_ATTR] = text
        for key in ("task", "domain", "checksum"):
            if dataset.metadata.get(key) is not None:
                f.attrs[key] = str(dataset.metadata[key])
        f.attrs["mobody_version"] = mobody.__version__
    return Path(path)


def load_hdf5(
    path: str | os.PathLike,
    layout: str = "auto",
    *,
    max_episode_steps: int | None = None,
    ant_obs_dim: int | None = None,
    task: str | None = None,
    domain: str | None = None,
    clip_actions: bool = False,
) -> Dataset:
    """Read a mobody, D4RL or ODRL file into a validated `Dataset` (see the module docstring).

    `layout="auto"` picks mobody for files with `mobody_metadata`, else d4rl when the file has
    `next_observations`, else odrl. `task` checks the dims (and for ant tasks drops the 84
    all-zero contact columns of 111-dim files unless `ant_obs_dim=111`); `task` and `domain` are
    recorded in the metadata of imported files. A mobody file is returned exactly as saved.

    `max_episode_steps` is the episode length from which an odrl-layout file without `timeouts`
    gets its time-limit ends; `None` takes the task robot's `imported_episode_steps` (pen 100,
    door 200, locomotion 1000), or 1000 without a task; an explicit value wins. The import report
    records the value used (`max_episode_steps`, None when the file has `timeouts`).

    `clip_actions` clips a D4RL/ODRL file's actions into [-1, 1] (else rows outside are refused);
    the report records how many rows it changed (`clipped_action_rows`).
    """
    if layout not in LAYOUTS:
        raise DatasetError(f"layout must be one of {', '.join(LAYOUTS)}, not {layout!r}")
    spec = resolve_task(task)
    check_domain(domain)
    max_episode_steps = _episode_steps(max_episode_steps, spec)
    slice_ant = _wants_ant_slice(spec, ant_obs_dim)
    source = os.fspath(path)
    if not Path(path).is_file():
        raise DatasetError("a directory, not an HDF5 file" if Path(path).is_dir() else "no such file", source)
    try:
        with h5py.File(path, "r") as f:
            layout = _pick_layout(f, layout, source)
            if layout == "mobody":
                if clip_actions:
                    raise DatasetError("a mobody file is never clipped: its actions are its own", source)
                dataset = _load_mobody(f, source)
                validate(dataset, spec, source, domain)
                return dataset
            optional = ("timeouts", "next_observation_missing") if layout == "d4rl" else ("timeouts",)
            required = REQUIRED_KEYS + (("next_observations",) if layout == "d4rl" else ())
            raw = _read_arrays(f, source, required, optional)
    except OSError as error:
        raise DatasetError(f"not an HDF5 file or unreadable ({error})", source) from error

    sliced = slice_ant and raw["observations"].shape[1] == ANT_PADDED_OBS_DIM
    if sliced:
        _drop_zero_contact_columns(raw, source)
    if layout == "d4rl":
        dataset, report = _from_d4rl(raw)
    else:
        dataset, report = _from_odrl(raw, max_episode_steps)
    dataset.metadata = {
        "origin": "imported",
        "source_file": str(Path(path).resolve()),
        "import": {
            "layout": layout,
            "rows_in_file": len(raw["observations"]),
            "transitions": len(dataset),
            **report,
            "obs_sliced": sliced,
        },
    }
    if clip_actions:
        dataset.metadata["import"]["clipped_action_rows"] = clip_action_rows(dataset, source)
    if spec is not None:
        dataset.metadata["task"] = spec.name
    if domain is not None:
        dataset.metadata["domain"] = domain
    validate(dataset, spec, source, domain)
    return dataset


def _json_value(value: Any) -> Any:
    """NumPy scalars and arrays in metadata (returns, seeds) are stored as plain JSON values."""
    if isinstance(value, np.generic | np.ndarray):
        return value.tolist()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"metadata value {value!r} of type {type(value).__name__} is not JSON-serializable")


def _episode_steps(max_episode_steps: int | None, spec: Task | None) -> int:
    """The explicit value, else the episode length of the task robot's D4RL/ODRL files."""
    if max_episode_steps is None:
        return EPISODE_STEPS if spec is None else spec.robot_spec.imported_episode_steps  # no task: 1000
    if isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, int | np.integer):
        raise DatasetError(f"max_episode_steps must be a whole number, not {max_episode_steps!r}")
    if max_episode_steps < 1:
        raise DatasetError(f"max_episode_steps must be at least 1, not {max_episode_steps}")
    return int(max_episode_steps)


def _wants_ant_slice(spec: Task | None, ant_obs_dim: int | None) -> bool:
    if ant_obs_dim is not None:
        if ant_obs_dim not in (ANT_OBS_DIM, ANT_PADDED_OBS_DIM):
            raise DatasetError(
                f"ant_obs_dim must be {ANT_OBS_DIM} or {ANT_PADDED_OBS_DIM}, not {ant_obs_dim!r}"
            )
        if spec is not None and spec.robot != "ant":
            raise DatasetError(f"ant_obs_dim applies to ant tasks only, not {spec.name}")
        return ant_obs_dim == ANT_OBS_DIM
    return spec is not None and spec.robot == "ant"


def _pick_layout(f: h5py.File, layout: str, source: str) -> str:
    if layout == "auto":
        if METADATA_ATTR in f.attrs:
            return "mobody"
        return "d4rl" if "next_observations" in f else "odrl"
    if layout == "mobody" and METADATA_ATTR not in f.attrs:
        raise DatasetError(
            f"not a mobody file (no {METADATA_ATTR!r} attribute); use layout d4rl or odrl", source
        )
    return layout


def _load_mobody(f: h5py.File, source: str) -> Dataset:
    try:
        metadata = json.loads(f.attrs[METADATA_ATTR])
    except (TypeError, ValueError) as error:
        raise DatasetError(f"{METADATA_ATTR!r} is not valid JSON ({error})", source) from error
    if not isinstance(metadata, dict):
        raise DatasetError(f"{METADATA_ATTR!r} is not a JSON object", source)
    dataset = Dataset(**_read_arrays(f, source, ARRAY_FIELDS, ()), metadata=metadata)
    if metadata.get("checksum") != dataset.checksum():
        raise DatasetError("checksum mismatch: modified or corrupt", source)
    return dataset


def _read_arrays(
    f: h5py.File, source: str, required: tuple[str, ...], optional: tuple[str, ...]
) -> dict[str, np.ndarray]:
    """The named root arrays, shape-checked, floats as float32 and 0/1 flags as bool."""
    missing = [name for name in required if name not in f]
    if missing:
        present = ", ".join(sorted(f.keys())) or "nothing"
        raise DatasetError(f"missing required key {missing[0]!r} (the file has: {present})", source)
    arrays = {}
    for name in required + tuple(name for name in optional if name in f):
        if not isinstance(f[name], h5py.Dataset):
            raise DatasetError(f"{name!r} is a group, expected an array", source)
        array = np.asarray(f[name][()])
        if array.dtype.kind not in "biuf":
            raise DatasetError(f"{name!r} has dtype {array.dtype}, expected numbers", source)
        if name in FLOAT_FIELDS and array.dtype.kind == "b":
            raise DatasetError(f"{name!r} has dtype bool, expected real numbers", source)
        if name == "rewards" and array.ndim == 2 and array.shape[1] == 1:
            array = array[:, 0]
        ndim = 2 if name in TWO_D_FIELDS else 1
        if array.ndim != ndim:
            raise DatasetError(f"{name!r} has shape {array.shape}, expected {ndim}-D", source)
        if name in BOOL_FIELDS:
            check_flag_values(name, array, source)
            array = array.astype(bool)
        elif name in FLOAT_FIELDS:
            array = array.astype(np.float32, copy=False)
        arrays[name] = array
    lengths = {name: len(array) for name, array in arrays.items()}
    if len(set(lengths.values())) > 1:
        listed = ", ".join(f"{name} {length}" for name, length in lengths.items())
        raise DatasetError(f"arrays have different lengths ({listed})", source)
    if lengths["observations"] == 0:
        raise DatasetError("the file has no rows", source)
    if (
        "next_observations" in arrays
        and arrays["next_observations"].shape[1] != arrays["observations"].shape[1]
    ):
        raise DatasetError(
            f"'next_observations' has {arrays['next_observations'].shape[1]} columns,"
            f" 'observations' has {arrays['observations'].shape[1]}",
            source,
        )
    return arrays


def _drop_zero_contact_columns(raw: dict[str, np.ndarray], source: str) -> None:
    """111-dim ant files pad the 27-dim observation with contact forces, zero under MuJoCo >= 2."""
    for name in ("observations", "next_observations"):
        if name not in raw:
            continue
        nonzero = np.flatnonzero((raw[name][:, ANT_OBS_DIM:] != 0).any(axis=1))
        if len(nonzero):
            raise DatasetError(
                f"{name!r} columns {ANT_OBS_DIM}-{ANT_PADDED_OBS_DIM - 1} (ant contact forces) are not"
                f" all zero (row {nonzero[0]}); pass ant_obs_dim={ANT_PADDED_OBS_DIM} to keep them",
                source,
            )
        raw[name] = np.ascontiguousarray(raw[name][:, :ANT_OBS_DIM])


def _from_d4rl(raw: dict[str, np.ndarray]) -> tuple[Dataset, dict[str, Any]]:
    terminals = raw["terminals"]
    timeouts = raw["timeouts"].copy() if "timeouts" in raw else np.zeros_like(terminals)
    boundaries = unmarked_boundaries(raw["observations"], raw["next_observations"], terminals | timeouts)
    timeouts[boundaries] = True
    ends_mid_episode = not (terminals[-1] or timeouts[-1])
    timeouts[-1] = timeouts[-1] or ends_mid_episode  # its next observation is in the file
    missing = raw.get("next_observation_missing")
    dataset = Dataset(
        raw["observations"],
        raw["actions"],
        raw["rewards"],
        raw["next_observations"],
        terminals,
        timeouts,
        missing,
    )
    report = {
        "dropped": {"timeout_without_next_obs": 0, "file_end": 0},
        "terminal_without_next_obs": 0 if missing is None else int(missing.sum()),
        "unmarked_boundaries": len(boundaries),
        "timeouts_inferred": False,
        "inferred_timeouts": 0,
        "max_episode_steps": None,
        "ends_mid_episode": ends_mid_episode,
    }
    return dataset, report


def _inferred_timeouts(terminals: np.ndarray, max_episode_steps: int) -> np.ndarray:
    """Rows that are step `max_episode_steps - 1` of their episode, counting from the last end."""
    rows = np.arange(len(terminals))
    begins = np.zeros(len(terminals), dtype=bool)
    begins[0] = True
    begins[1:] = terminals[:-1]
    # Steps since the last terminal; episodes cut at the time limit in between are whole multiples.
    steps = rows - np.maximum.accumulate(np.where(begins, rows, 0))
    return ((steps + 1) % max_episode_steps == 0) & ~terminals


def _from_odrl(raw: dict[str, np.ndarray], max_episode_steps: int) -> tuple[Dataset, dict[str, Any]]:
    observations, terminals = raw["observations"], raw["terminals"]
    inferred = "timeouts" not in raw
    timeouts = _inferred_timeouts(terminals, max_episode_steps) if inferred else raw["timeouts"]
    timeouts = timeouts & ~terminals  # a terminal row is kept, whatever its timeout flag
    ends = terminals | timeouts
    ends_mid_episode = not ends[-1]
    dropped = timeouts.copy()  # rows whose next observation is not in the file
    dropped[-1] |= ends_mid_episode
    cut = np.zeros_like(dropped)  # the row before a dropped row now ends its episode
    cut[:-1] = dropped[1:] & ~ends[:-1]
    next_observations = np.concatenate([observations[1:], observations[-1:]])
    next_observations[terminals] = observations[terminals]
    keep = ~dropped
    dataset = Dataset(
        observations[keep],
        raw["actions"][keep],
        raw["rewards"][keep],
        next_observations[keep],
        terminals[keep],
        cut[keep],
        terminals[keep],
    )
    report = {
        "dropped": {"timeout_without_next_obs": int(timeouts.sum()), "file_end": int(ends_mid_episode)},
        "terminal_without_next_obs": int(terminals.sum()),
        "unmarked_boundaries": None,  # not detectable without next_observations
        "timeouts_inferred": inferred,
        "inferred_timeouts": int(timeouts.sum()) if inferred else 0,
        "max_episode_steps": max_episode_steps if inferred else None,
        "ends_mid_episode": ends_mid_episode,
    }
    return dataset, report
