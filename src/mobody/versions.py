"""Versions of mobody and of the packages its results depend on (saved with every run)."""

from __future__ import annotations

import importlib.metadata
import platform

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
