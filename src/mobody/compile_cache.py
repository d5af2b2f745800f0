"""JAX's persistent compilation cache for mobody's commands: a program compiled once (a training
chunk, a rollout, an evaluation) is loaded from disk by every later process that compiles the
same program, such as the other cells and seeds of a grid, a resumed run, or the next command.

`$MOBODY_COMPILE_CACHE` picks the directory (`off` disables it); by default it is
`$XDG_CACHE_HOME/mobody-compile` (`~/.cache/mobody-compile`), outside the data store. Programs
are kept under a subdirectory named for this machine's CPU and jaxlib version, so machines that
share a home directory never load each other's code. JAX keys every entry by the program, the
XLA flags and the backend; under the size cap (`MAX_BYTES`) it locks the directory for
concurrent processes and evicts the least recently used entries. It writes an entry in place: one
a kill cut short is read, refused with a warning and compiled again by every later process until
the directory is deleted. The cache never changes a result: an entry is the executable the same
compilation would produce.

`mobody.cli.main` calls `enable()`; library users keep JAX's own settings unless they call it.
"""

from __future__ import annotations

import hashlib
import logging
import os
import platform
import tempfile
from pathlib import Path

ENV = "MOBODY_COMPILE_CACHE"
OFF = ("off", "0", "false", "no", "none")
MAX_BYTES = 1 << 30
"""The cache's size limit (1 GiB), kept by JAX's least-recently-used eviction. That reads every
entry's access time on each write (0.15 s at 1,000 entries, 0.46 s at 5,000 on a 2-core CPU), so
the cache keeps only programs worth it (`MIN_COMPILE_SECONDS`); reads cost under a millisecond."""
MIN_COMPILE_SECONDS = 0.5
"""Programs that compile faster are compiled again: a run's training chunks, rollouts, dynamics
passes and evaluation policy take seconds each; the many small array operations take
milliseconds, and as files they would make every write slower."""

_log = logging.getLogger(__name__)


def machine_key() -> str:
    """What a compiled CPU program depends on beyond JAX's own key: the instruction set."""
    import jaxlib

    flags = ""
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            flags = next((line for line in cpuinfo if line.startswith(("flags", "Features"))), "")
    except OSError:
        pass
    cpu = " ".join(sorted(flags.split()))
    identity = "|".join((platform.machine(), platform.processor(), cpu, jaxlib.__version__))
    return f"jaxlib-{jaxlib.__version__}-{hashlib.sha256(identity.encode()).hexdigest()[:12]}"


def cache_dir() -> Path | None:
    """The directory the cache would use, or None where `$MOBODY_COMPILE_CACHE` turns it off."""
    value = os.environ.get(ENV)
    if value is not None and value.strip().lower() in OFF + ("",):
        return None
    if value:
        root = Path(value).expanduser()
    else:
        root = Path(os.environ.get("XDG_CACHE_HOME") or "~/.cache").expanduser() / "mobody-compile"
    return root / machine_key()


def _writable(directory: Path) -> bool:
    """Whether `directory` is, or can be made, a writable directory: probed in it or its nearest
    existing parent with a directory made and removed at once (JAX makes the cache directory
    itself, at its first compilation)."""
    existing = next(p for p in (directory, *directory.parents) if p.exists())
    if not existing.is_dir():
        return False
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".mobody-probe-", dir=existing))
    except OSError:
        return False
    return True


def enable() -> Path | None:
    """Turn the cache on (idempotent); the directory, or None where it is off or cannot be written
    (a run never fails for its cache). A directory JAX was already given is kept."""
    import jax

    given = jax.config.jax_compilation_cache_dir
    if given:
        return Path(given)
    directory = cache_dir()
    if directory is None:
        return None
    if not _writable(directory):
        _log.info("compile cache off: %s cannot be written", directory)
        return None
    jax.config.update("jax_compilation_cache_dir", str(directory))
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:  # a user's JAX setting wins
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    try:
        import filelock  # noqa: F401 - JAX locks the directory and evicts entries only with it
    except ImportError:
        return directory
    if "JAX_COMPILATION_CACHE_MAX_SIZE" not in os.environ:
        jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    return directory
