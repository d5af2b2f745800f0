"""Versions of mobody and of the packages its results depend on (saved with every run)."""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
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
