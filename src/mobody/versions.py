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
