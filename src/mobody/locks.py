"""Advisory file locks (`flock`) on what two mobody processes can share.

- `waiting_lock`: a store entry (a dataset, a behaviour policy, a cached model): a second process
  waits, says that it waits, then finds the entry made and loads it instead of making it again.
- `exclusive_lock`: a run directory or a grid's results directory: a second process is refused at
  once with a one-line error (training the same run twice would make both wrong).

A lock file holds the pid of its holder (for the messages), written over the first bytes
(`PID_WIDTH`, never truncated). It is opened without following a symlink (`O_NOFOLLOW`) and only
as a regular file of one link whose content is a pid or nothing: a lock path that is a link to,
or a hard link of, a file elsewhere, or a file that is not a lock, is refused, never written.
Locks die with their process, so a killed process never leaves a stale lock behind.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import re
import stat
import sys
from collections.abc import Iterator
from pathlib import Path

from mobody.errors import MobodyError

PARENT_ENV = "MOBODY_PARENT_PID"
"""Set for a grid cell's process: the pid of the driver it must not outlive (`mobody.cli.follow_parent`)."""


PID_WIDTH = 20
"""The bytes a holder's pid (space-padded) takes at the start of a lock file."""

_LOCK_CONTENT = re.compile(rb"\s*\d*\s*")


def _holder(handle) -> str:
    pid = os.pread(handle.fileno(), 64, 0).decode(errors="replace").strip()
    return f" (pid {pid})" if pid.isdigit() else ""


def _claim(handle) -> None:
    """Write our pid over the first `PID_WIDTH` bytes: the file is never truncated."""
    os.pwrite(handle.fileno(), f"{os.getpid():<{PID_WIDTH}}".encode(), 0)


def open_no_follow(path: str | os.PathLike, flags: int, mode: int = 0o666) -> int:
    """`os.open` of `path` that never follows a symlink at its last component (`O_NOFOLLOW`) and
    opens only a regular file: a MobodyError names the path otherwise."""
    try:
        fd = os.open(path, flags | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0), mode)
    except OSError as error:
        if error.errno == errno.ELOOP or os.path.islink(path):
            raise MobodyError(f"{path} is a symbolic link; mobody never writes through one") from None
        raise
    info = os.fstat(fd)
    if not stat.S_ISREG(info.st_mode) or info.st_nlink != 1:
        os.close(fd)
        what = "a hard link of another file" if stat.S_ISREG(info.st_mode) else "not a regular file"
        raise MobodyError(f"{path} is {what}; mobody writes only its own regular files")
    return fd


def open_append(path: str | os.PathLike, binary: bool = False):
    """`path` opened to append (made if absent) without following a symlink (`open_no_follow`)."""
    fd = open_no_follow(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT)
    return os.fdopen(fd, "ab" if binary else "a")


def check_lock(lock_path: str | os.PathLike) -> None:
    """Refuse, before any work, a lock path `_open` would refuse (a link, a hard link, not a lock);
    reads only."""
    path = Path(lock_path)
    if path.is_symlink():
        raise MobodyError(f"{path} is a symbolic link; mobody never writes through one")
    if not path.exists():
        return
    info = path.stat()
    if not stat.S_ISREG(info.st_mode) or info.st_nlink != 1:
        what = "a hard link of another file" if stat.S_ISREG(info.st_mode) else "not a regular file"
        raise MobodyError(f"{path} is {what}; mobody writes only its own regular files")
    with open(path, "rb") as handle:
        if info.st_size > 64 or not _LOCK_CONTENT.fullmatch(handle.read(256)):
            raise MobodyError(f"{path} is not a mobody lock file (it holds other content); move it away")


def _open(lock_path: Path):
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    fd = open_no_follow(lock_path, os.O_RDWR | os.O_CREAT)
    if os.fstat(fd).st_size > 64 or not _LOCK_CONTENT.fullmatch(os.pread(fd, 256, 0)):
        os.close(fd)
        raise MobodyError(f"{lock_path} is not a mobody lock file (it holds other content); move it away")
    return os.fdopen(fd, "r+b")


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
