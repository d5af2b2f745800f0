"""Versions of mobody and of the packages its results depend on (saved with every run)."""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import os
import platform
from pathlib import Path

import mobody

TRACKED_PACKAGES = (
    "jax",
    "jaxlib",
    "flax",
    "optax",
    "numpy",
    "gymnasium",
    "mujoco",
    "h5py",
    "orbax-checkpoint",
)


def package_versions() -> dict[str, str]:
    versions = {"mobody": mobody.__version__, "python": platform.python_version()}
    for name in TRACKED_PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def machine() -> dict:
    """What a run's numbers depend on besides the code and the packages: the CPU model, its
    vector extensions, the cores this process may use, JAX's devices and `XLA_FLAGS`. Same seed
    on another CPU, or on the same one with another number of cores visible (`taskset`), gives
    other float32 results: XLA's CPU kernels split their work by the threads they have
    (measured for SAC updates, docs/datasets.md)."""
    model, flags = None, set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            name, _, value = line.partition(":")
            if name.strip() == "model name":
                model = value.strip()
            elif name.strip() == "flags":
                flags = set(value.split())
                break
    except OSError:  # not Linux: the processor name alone
        pass
    import jax

    visible = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    extensions = sorted(f for f in flags if f.startswith(("avx", "amx")) or f in ("fma", "sse4_2"))
    return {
        "cpu": model or platform.processor() or platform.machine(),
        "cpu_extensions": extensions,
        "cores": os.cpu_count(),
        "cores_visible": visible,
        "devices": [f"{d.platform}:{d.device_kind}" for d in jax.devices()],
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def device_lines() -> list[str]:
    """One line per device JAX sees: platform, index, kind and memory where the backend says."""
    import jax

    lines = []
    for device in jax.devices():
        memory = ""
        try:
            stats = device.memory_stats() or {}
        except Exception:  # noqa: BLE001 - a backend without memory statistics (CPU)
            stats = {}
        if stats.get("bytes_limit"):
            memory = f", {stats['bytes_limit'] / 2**30:.1f} GiB"
        lines.append(f"{device.platform}:{device.id} {device.device_kind}{memory}")
    return lines


@functools.lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """sha256 of this mobody's files (every .py and .json of the package, by relative path): two
    processes with the same fingerprint run the same code, whatever its version string says."""
    root = Path(mobody.__file__).parent
    digest = hashlib.sha256()
    for path in sorted(
        p for p in root.rglob("*") if p.suffix in (".py", ".json") and "__pycache__" not in p.parts
    ):
        digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()
