"""Where datasets and behaviour policies live, and atomic writes.

The data directory is `$MOBODY_DATA` (default `~/.cache/mobody`):

    datasets/<robot>/source-<name>.hdf5     source data (unchanged robot: one per robot)
    datasets/<task>/target-<name>.hdf5      target data (one per task)
    policies/<robot>-source-<name>.msgpack  behaviour policies that made them
    policies/<task>-target-<name>.msgpack
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import tempfile
from collections.abc import Iterator
from pathlib import Path

from mobody.errors import MobodyError

NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}")
"""A store entry's name: letters, digits, '.', '_', '-' (no separator, no '..'), 100 at most."""

MADE_NAME_PATTERN = re.compile(r"(medium|demo|quick|smoke)-s\d+(-[0-9a-f]{8})?")
"""Names `mobody data make` gives (`make.dataset_name`): reserved for it."""


def data_dir() -> Path:
    """The store (`$MOBODY_DATA`, default ~/.cache/mobody): refused when it names something that is
    not a directory (a regular file, a dangling link) or is set but empty."""
    given = os.environ.get("MOBODY_DATA")
    if given is not None and not given.strip():
        raise MobodyError("MOBODY_DATA is set but empty: unset it or name the data store's directory")
    path = Path(given or "~/.cache/mobody").expanduser()
    if path.is_symlink() and not path.exists():
        raise MobodyError(f"MOBODY_DATA={path} is a link to nothing: name the data store's directory")
    if path.exists() and not path.is_dir():
        raise MobodyError(f"MOBODY_DATA={path} is not a directory: name the data store's directory")
    return path


def check_name(name: str) -> str:
    """`name` if it is a valid store entry name (`NAME_PATTERN`), else a MobodyError."""
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name) or ".." in name:
        raise MobodyError(
            f"bad dataset name {name!r}: use letters, digits, '.', '_' and '-' (no '/' or '..'),"
            " at most 100 characters"
        )
    return name


def dataset_path(task: str, robot: str, domain: str, name: str) -> Path:
    """Store path of a dataset: source data belongs to the robot, target data to the task."""
    check_name(name)
    owner = robot if domain == "source" else task
    return data_dir() / "datasets" / owner / f"{domain}-{name}.hdf5"


def pair_name(target_path: str | os.PathLike) -> str:
    """The name of a dataset pair from its target file's path (the inverse of `dataset_path`)."""
    return Path(target_path).stem.removeprefix("target-")


def policy_path(task: str, robot: str, domain: str, name: str) -> Path:
    check_name(name)
    owner = robot if domain == "source" else task
    return policy_file(f"{owner}-{domain}-{name}.msgpack")


def policy_file(file_name: str) -> Path:
    """Store path of the behaviour-policy file `file_name` (what a dataset's metadata records)."""
    if Path(file_name).name != file_name or file_name in ("", ".", ".."):
        raise MobodyError(f"{file_name!r} is not a policy file name")
    return data_dir() / "policies" / file_name


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`; move it into place only if the block succeeds.

    An interrupted write leaves no file at `path` (only a `.tmp` file that nothing reads). The
    file gets the mode a plain `open` would give (0666 less the umask), not mkstemp's 0600, so a
    shared store stays readable by its group.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def content_key(identity: dict) -> str:
    """sha256 of a JSON-able description of what determines a stored result (a model, a build)."""
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()


def read_json_object(path: str | os.PathLike, what: str) -> dict:
    """The JSON object in `path`, or a one-line MobodyError naming the file when it does not read
    or is not an object (a torn write, an editor)."""
    try:
        value = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise MobodyError(f"{path}: damaged {what} ({' '.join(str(error).split())[:120]})") from None
    if not isinstance(value, dict):
        raise MobodyError(f"{path}: damaged {what} (not a JSON object)")
    return value


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def entry_lock(path: str | os.PathLike):
    """The lock of a store entry (`<dir>/.<file name>.lock`): makers of the same entry wait for
    each other, so it is made once (`mobody.locks.waiting_lock`)."""
    from mobody.locks import waiting_lock

    path = Path(path)
    return waiting_lock(path.parent / f".{path.name}.lock", str(path))
