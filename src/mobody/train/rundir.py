"""A run directory: its files (config.json, metrics.jsonl, timings.json, checkpoints/), reading them
back, and making or replacing one (`fresh_run_dir`) without touching what a run did not write."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import typing
from pathlib import Path

from mobody.algos.registry import ALGORITHMS
from mobody.checks import from_dict
from mobody.data.dataset import Dataset
from mobody.data.store import read_json_object
from mobody.errors import MobodyError
from mobody.locks import check_lock, exclusive_lock
from mobody.train.config import TrainConfig
from mobody.train.datasets import run_datasets
from mobody.train.owned import remove_owned, survey

log = logging.getLogger(__name__)


def git_revision() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True, timeout=5
        )
        return out.stdout.strip() if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def read_run_config(run_dir: str | os.PathLike) -> dict:
    """A run directory's config.json, checked: one-line MobodyErrors name the file when it is
    missing, not JSON (a partial write, an editor), or lacks what a run records."""
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise MobodyError(f"{run_dir}: not a run directory (no config.json)")
    saved = read_json_object(path, "config.json")
    missing = [k for k in ("algo", "task", "algo_config", "train", "data") if k not in saved]
    if missing:
        raise MobodyError(f"{path}: not a mobody run config (missing {', '.join(missing)})")
    if saved["algo"] not in ALGORITHMS:
        raise MobodyError(f"{path}: unknown algorithm {saved['algo']!r}")
    if not isinstance(saved["data"], dict):
        raise MobodyError(f"{path}: damaged 'data' entry")
    return saved


def read_metrics(path: str | os.PathLike) -> list[dict]:
    """The lines of a metrics.jsonl. A torn last line (the process died while writing it) is
    dropped; a damaged line anywhere else is a MobodyError naming the file and line."""
    lines = Path(path).read_text(errors="replace").splitlines()
    entries = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            entry = json.loads(line)
            if not isinstance(entry, dict) or not isinstance(entry.get("step"), int):
                raise ValueError("no integer 'step'")
        except ValueError as error:
            if number == len(lines):
                log.warning("%s: dropped a torn last line", path)
                break
            raise MobodyError(f"{path}: line {number} is damaged ({error})") from None
        entries.append(entry)
    return entries


@contextlib.contextmanager
def deferred_interrupt():
    """Hold back SIGINT (Ctrl-C) while a file is written, then raise it: the write is never torn
    and orbax never sees the interrupt in its threads. Outside the main thread it does nothing."""
    if threading.current_thread() is not threading.main_thread() or (
        signal.getsignal(signal.SIGINT) is signal.SIG_IGN  # a process told to ignore Ctrl-C
    ):
        yield
        return
    caught = []
    previous = signal.signal(signal.SIGINT, lambda number, frame: caught.append(number))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught:
        raise KeyboardInterrupt


def warn(message: str) -> None:
    print(f"mobody: warning: {message}", file=sys.stderr)


RUN_LOCK = ".lock"
"""A run directory's lock file: one process trains in a run directory at a time."""

TIMINGS_FILE = "timings.json"
"""A run's seconds so far, written with every checkpoint (a resumed run adds to them)."""

FRESH_TIMINGS = {"train_seconds": 0.0, "eval_seconds": 0.0, "compile_seconds": 0.0}


def _foreign_entries(path: Path) -> list[str]:
    """What in run directory `path` a run does not write, at every depth (relative paths)."""
    return survey(path)[0]


def _is_run_config(path: Path) -> bool:
    """A config.json that mobody wrote (`Run.resolved_config`), not any file of that name."""
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(saved, dict) and {"algo", "task", "algo_config", "train"} <= set(saved)


def check_run_dir(path: Path, overwrite: bool) -> bool:
    """Refuse `path` as a new run's directory unless it is absent (and can be made), empty, or
    (with `overwrite`) a previous run; whether there is a previous run to remove. Leaves nothing
    behind (an absent path's parent is probed with a directory made and removed at once)."""
    path = Path(path)
    if path.is_symlink():
        raise MobodyError(f"{path} is a symbolic link; give the directory it points to as --out")
    if path.exists() and not path.is_dir():
        raise MobodyError(f"{path} is a file, not a run directory")
    if not path.exists():  # made only after the data is built: refuse now what could not be made
        parent = next(p for p in path.absolute().parents if p.exists())
        try:  # a directory made and removed at once: permissions, read-only and special file systems
            os.rmdir(tempfile.mkdtemp(prefix=".mobody-probe-", dir=parent))
        except OSError as error:
            raise MobodyError(
                f"{path} cannot be made: {parent} is not a writable directory ({error.strerror})"
            ) from None
    check_lock(path / RUN_LOCK)  # the lock a run takes: never a link or a user's file
    if path.exists() and any(entry.name != RUN_LOCK for entry in path.iterdir()):
        foreign = _foreign_entries(path)
        if foreign or not _is_run_config(path / "config.json"):
            shown = ", ".join(foreign[:5]) or "no mobody config.json"
            raise MobodyError(
                f"{path} is not a mobody run directory ({shown}); mobody writes runs only into an empty"
                " or new directory, or replaces a run (--overwrite): choose another --out"
            )
        if not overwrite:
            raise MobodyError(f"{path} already holds a run; use --resume {path} to continue or --overwrite")
        return True
    return False


def fresh_run_dir(path: Path, overwrite: bool) -> Path:
    """`path`, empty or absent, for a new run. With `overwrite`, a previous *run* there is removed;
    a directory holding anything a run does not write is never touched."""
    path = Path(path)
    if check_run_dir(path, overwrite):
        with exclusive_lock(path / RUN_LOCK, f"run directory {path}"):  # never under a live run
            check_run_dir(path, overwrite)  # again under the lock: nothing was added since
            remove_owned(path, keep=(RUN_LOCK,))  # only what a run wrote, checked at every depth
    path.mkdir(parents=True, exist_ok=True)  # `check_run_dir` probed that it can be made
    return path


def saved_run(run_dir: Path, datasets: dict[str, Dataset]) -> tuple[dict, typing.Any, TrainConfig, dict]:
    """A run directory's (config.json, algorithm config, TrainConfig, the datasets it trained on:
    `datasets` cut as it cut them), checked: one-line MobodyErrors for damaged configs and for
    datasets other than the run's (their checksums)."""
    saved = read_run_config(run_dir)
    config_path = Path(run_dir) / "config.json"
    try:
        algo_config = from_dict(ALGORITHMS[saved["algo"]].Config, saved["algo_config"])
        train_config = from_dict(TrainConfig, saved["train"])
    except (TypeError, ValueError, AttributeError, MobodyError) as error:
        raise MobodyError(f"{config_path}: damaged configs ({error})") from None
    datasets = run_datasets(datasets, train_config)
    for name, dataset in datasets.items():
        if dataset.checksum() != saved["data"].get(name, {}).get("checksum"):
            raise MobodyError(
                f"{run_dir}: the {name} dataset is not the one the run trained on (checksum): it"
                " changed since, or it is another pair (--data, --preset)"
            )
    return saved, algo_config, train_config, datasets
