"""A run's checkpoints (orbax, `checkpoints/<step>`) and the seconds saved with each (`timings.json`):
saving both, restoring the newest checkpoint that restores, and setting damaged ones aside."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import flax.serialization
import jax
import numpy as np
import orbax.checkpoint as ocp

from mobody.data.store import atomic_path
from mobody.errors import MobodyError
from mobody.train.rundir import FRESH_TIMINGS, TIMINGS_FILE, deferred_interrupt, read_run_config, warn


def restore_newest(manager: ocp.CheckpointManager, run_dir: Path, state):
    """(state, step) of the newest checkpoint that restores. One that does not is either
    damaged (truncated, edited: its files do not read) or of another layout (saved by code
    whose state had other fields or shapes). A damaged one is moved to `corrupt-checkpoints/`
    with a warning and the one before is used; when none is left, training starts again from
    step 0 (it reproduces the lost steps exactly). Another layout is never touched: the run
    is refused, naming the versions that started it."""
    steps = sorted(manager.all_steps(), reverse=True)
    damaged = []
    for step in steps:
        try:
            restored = manager.restore(step, args=ocp.args.StandardRestore(state))
        except Exception as error:  # noqa: BLE001 - orbax raises many kinds for a damaged file
            if _other_layout(manager, step, state):
                started = read_run_config(run_dir).get("versions", {})
                raise MobodyError(
                    f"{run_dir / 'checkpoints' / str(step)}: saved with another state layout"
                    f" than this code's (the run was started with mobody {started.get('mobody', '?')});"
                    " resume it with that version"
                ) from None
            damaged.append((step, error))
            continue
        _set_aside_all(manager, run_dir, damaged)
        return restored, step
    if damaged:
        _set_aside_all(manager, run_dir, damaged)
        warn(f"no checkpoint of {run_dir} restores; training again from step 0")
    return state, 0


def _other_layout(manager: ocp.CheckpointManager, step: int, state) -> bool:
    """Whether checkpoint `step` reads as a state of other fields or shapes (False when its
    metadata itself does not read: that is damage)."""
    try:
        saved = {(leaf.name, tuple(leaf.shape)) for leaf in jax.tree.leaves(manager.item_metadata(step))}
    except Exception:  # noqa: BLE001
        return False
    if not saved:  # no metadata read (damage): not a layout
        return False
    flat = jax.tree_util.tree_flatten_with_path(flax.serialization.to_state_dict(state))[0]
    ours = {(".".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path), tuple(_shape(leaf)))
            for path, leaf in flat}  # fmt: skip
    return saved != ours


def _shape(leaf) -> tuple:
    return tuple(leaf.shape) if hasattr(leaf, "shape") else np.shape(leaf)


def check_resumable(run_dir: Path, template) -> None:
    """Before a resumed run does any work (the lock, a compilation): its metrics.jsonl reads (a
    damaged line is named), `checkpoints/` is a directory, and its newest checkpoint is not of
    another state layout (`template`: the state's shapes, e.g. from `jax.eval_shape`)."""
    from mobody.locks import check_lock
    from mobody.train.rundir import RUN_LOCK, read_metrics

    check_lock(run_dir / RUN_LOCK)
    metrics = run_dir / "metrics.jsonl"
    if metrics.is_symlink() or (metrics.exists() and not metrics.is_file()):
        raise MobodyError(f"{metrics} is not a regular file")
    if metrics.exists():
        read_metrics(metrics)
    directory = run_dir / "checkpoints"
    if directory.is_symlink() or (directory.exists() and not directory.is_dir()):
        raise MobodyError(f"{directory} is not a directory of checkpoints")
    if not directory.is_dir():
        return
    manager = ocp.CheckpointManager(
        directory.absolute(),
        options=ocp.CheckpointManagerOptions(create=False),
        item_handlers=ocp.StandardCheckpointHandler(),  # so that its metadata reads
    )
    try:
        step = manager.latest_step()
        if step is not None and _other_layout(manager, step, template):
            started = read_run_config(run_dir).get("versions", {})
            raise MobodyError(
                f"{directory / str(step)}: saved with another state layout than this code's (the run was"
                f" started with mobody {started.get('mobody', '?')}); resume it with that version"
            )
    finally:
        manager.close()


def _set_aside_all(manager: ocp.CheckpointManager, run_dir: Path, failed: list) -> None:
    for bad_step, error in failed:
        _set_aside(run_dir, bad_step, error)
    if failed:
        manager.reload()


def _set_aside(run_dir: Path, step: int, error: Exception) -> None:
    bad = run_dir / "checkpoints" / str(step)
    aside = run_dir / "corrupt-checkpoints" / f"{step}-{int(time.time())}"
    aside.parent.mkdir(exist_ok=True)
    if bad.exists():
        bad.rename(aside)
    warn(f"checkpoint {bad} does not restore ({type(error).__name__}); moved to {aside}")


def saved_timings(run_dir: Path, step: int) -> dict:
    """The time spent up to checkpoint `step` (`timings.json`, written with every checkpoint),
    so that a resumed run's result counts every session's seconds; zeros where it does not
    read or belongs to another step (a checkpoint set aside, a kill between the two writes)."""
    try:
        saved = json.loads((run_dir / TIMINGS_FILE).read_text())
    except (OSError, ValueError):
        return dict(FRESH_TIMINGS)
    if not isinstance(saved, dict) or saved.get("step") != step:
        return dict(FRESH_TIMINGS)
    kept = {k: float(saved[k]) for k in FRESH_TIMINGS if isinstance(saved.get(k), int | float)}
    return dict(FRESH_TIMINGS) | {k: v for k, v in kept.items() if math.isfinite(v)}


def save(manager: ocp.CheckpointManager, run_dir: Path, step: int, state, timings: dict) -> None:
    """Checkpoint `step` of `state`, then the seconds spent up to it (`timings.json`), a Ctrl-C
    held back until both are whole."""
    with deferred_interrupt():
        manager.save(step, args=ocp.args.StandardSave(state))
        with atomic_path(run_dir / TIMINGS_FILE) as tmp:
            kept = {k: v for k, v in timings.items() if k in FRESH_TIMINGS}
            tmp.write_text(json.dumps({"step": step, **kept}))
