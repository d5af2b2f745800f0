"""Where datasets and behaviour policies live, and atomic writes.

The data directory is `$MOBODY_DATA` (default `~/.cache/mobody`):

    datasets/<robot>/source-<name>.hdf5     source data (unchanged robot: one per robot)
    datasets/<task>/target-<name>.hdf5      target data (one per task)
    policies/<robot>-source-<name>.msgpack  behaviour policies that made them
    policies/<task>-target-<name>.msgpack
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


def data_dir() -> Path:
    return Path(os.environ.get("MOBODY_DATA", "~/.cache/mobody")).expanduser()


def dataset_path(task: str, robot: str, domain: str, name: str) -> Path:
    """Store path of a dataset: source data belongs to the robot, target data to the task."""
    owner = robot if domain == "source" else task
    return data_dir() / "datasets" / owner / f"{domain}-{name}.hdf5"


def pair_name(target_path: str | os.PathLike) -> str:
    """The name of a dataset pair from its target file's path (the inverse of `dataset_path`)."""
    return Path(target_path).stem.removeprefix("target-")


def policy_path(task: str, robot: str, domain: str, name: str) -> Path:
    owner = robot if domain == "source" else task
    return data_dir() / "policies" / f"{owner}-{domain}-{name}.msgpack"


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`; move it into place only if the block succeeds.

    An interrupted write leaves no file at `path` (only a `.tmp` file that nothing reads).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
