"""Whether a run's configuration can fit in memory at all, decided before anything is written.

The estimate is a lower bound: the bytes of the training state (parameters and optimiser
moments, from `jax.eval_shape` of the algorithm's `init`: nothing is allocated) and of one step's
widest activations (every batch row times the widest layer). A configuration whose lower bound
exceeds the memory the device has (a GPU's limit, the host's available memory for the CPU) can
never run, and is refused with one line before the run directory is written.
"""

from __future__ import annotations

import math
import os

import jax

from mobody.errors import MobodyError


def available_bytes() -> int | None:
    """The memory the default device can hold (None when unknown)."""
    device = jax.devices()[0]
    if device.platform != "cpu":
        stats = device.memory_stats() or {}
        return stats.get("bytes_limit")
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError):
        return None


def lower_bound_bytes(algo, config, spec) -> int:
    """Bytes a step of `algo` with `config` needs at least: its state and its widest activations."""
    shapes = jax.eval_shape(lambda: algo.init(config, spec, jax.random.PRNGKey(0)))
    leaves = jax.tree.leaves(shapes)
    state = sum(math.prod(leaf.shape) * leaf.dtype.itemsize for leaf in leaves)
    widest = max((leaf.shape[-1] for leaf in leaves if len(leaf.shape) >= 2), default=1)
    rows = 0
    for draw in algo.draws(config).values():
        rows += draw[1] * (draw[2] if len(draw) > 2 else 1)
    return state + rows * widest * 4


def check_fits(algo, config, spec, name: str) -> None:
    """Refuse a configuration that cannot fit in the device's memory (`lower_bound_bytes`)."""
    need, have = lower_bound_bytes(algo, config, spec), available_bytes()
    if have is not None and need > have:
        raise MobodyError(
            f"{name} with these options needs at least {need / 2**30:.1f} GiB (its networks, optimiser"
            f" state and one batch's activations), more than the {have / 2**30:.1f} GiB this device"
            " has: use smaller networks or batches"
        )
