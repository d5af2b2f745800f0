"""Advisory file locks (`flock`) on what two mobody processes can share.

- `waiting_lock`: a store entry (a dataset, a behaviour policy, a cached model): a second process
  waits, says that it waits, then finds the entry made and loads it instead of making it again.
- `exclusive_lock`: a run directory or a grid's results directory: a second process is refused at
  once with a one-line error (training the same run twice would make both wrong).

A lock file holds the pid of its holder (for the messages). Locks die with their process, so a
killed process never leaves a stale lock behind.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import sys
from collections.abc import Iterator
from pathlib import Path

from mobody.errors import MobodyError

PARENT_ENV = "MOBODY_PARENT_PID"
"""Set for a grid cell's process: the pid of the driver it must not outlive (`mobody.cli.follow_parent`)."""


def _holder(handle) -> str:
    handle.seek(0)
    pid = handle.read().strip()
    return f" (pid {pid})" if pid.isdigit() else ""


def _claim(handle) -> None:
    handle.seek(0)
    handle.truncate()
    handle.write(str(os.getpid()))
    handle.flush()


def _open(lock_path: Path):
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    return open(lock_path, "a+")


@contextlib.contextmanager
def _locked(lock_path: str | os.PathLike, when_held) -> Iterator[None]:
    """Hold an exclusive lock on `lock_path`; `when_held(handle)` runs while another process has
    it (it raises, or returns once the lock is ours)."""
    with _open(Path(lock_path)) as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            when_held(handle)
        _claim(handle)
        yield


def waiting_lock(lock_path: str | os.PathLike, what: str):
    """Hold an exclusive lock on `lock_path`, waiting for another holder (and saying so on stderr)."""

    def wait(handle) -> None:
        holder = _holder(handle)
        print(f"mobody: waiting for another mobody process{holder} making {what}", file=sys.stderr)
        fcntl.flock(handle, fcntl.LOCK_EX)

    return _locked(lock_path, wait)


def exclusive_lock(lock_path: str | os.PathLike, what: str):
    """Hold an exclusive lock on `lock_path`, or raise MobodyError at once if another process has it."""

    def refuse(handle) -> None:
        raise MobodyError(f"{what} is in use by another mobody process{_holder(handle)}; wait for it to end")

    return _locked(lock_path, refuse)


def wait_for_release(lock_path: str | os.PathLike, timeout: float) -> None:
    """Return once no process holds `lock_path` (or it does not exist), after at most `timeout`
    seconds (then the caller's own locking refuses as usual). Takes and drops the lock at once."""
    import time

    path = Path(lock_path)
    deadline = time.monotonic() + timeout
    while path.is_file() and not path.is_symlink():
        with open(path, "rb") as handle:
            try:
                fcntl.flock(handle, fcntl.LOCK_SH | fcntl.LOCK_NB)
                return
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    return
        time.sleep(0.5)
